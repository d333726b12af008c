//! Evaluation: running controllers on scenarios, the independent checker, summary statistics.

pub mod checker;
pub mod experiment;
pub mod plan_checker;
pub mod runner;
pub mod stats;

pub use crate::registry::{ControllerSpec, build_controller};
pub use checker::{CheckError, CheckedEpisode, check_episode};
pub use plan_checker::{PlanError, check_plan};
pub use runner::{EpisodeResult, EpisodeTrace, EvalError, EvalReport, evaluate, run_episode};
pub use stats::Summary;
