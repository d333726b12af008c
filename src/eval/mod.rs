//! Evaluation: running controllers on scenarios, the independent checker, summary statistics.

pub mod checker;
pub mod experiment;
pub mod plan_checker;
pub mod runner;
pub mod stats;

pub use crate::registry::{ControllerSpec, build_controller};
pub use checker::{CheckError, CheckedContinuous, CheckedEpisode, check_continuous, check_episode};
pub use plan_checker::{PlanError, check_plan, check_timed_plan};
pub use runner::{
    ContinuousTrace, EpisodeResult, EpisodeTrace, EvalError, EvalReport, Time, evaluate, evaluate_in,
    run_continuous_episode, run_episode,
};
pub use stats::Summary;
