//! The controller registry: turns a name and options into a controller, for the CLI and the experiments.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use crate::clock::Deadline;
use crate::control::{Controller, Greedy, RandomController};
use crate::core::Task;
use crate::gnn::{GnnController, SHIPPED_MODELS, ShippedModel, load_kernel_dir};
use crate::routing::{OpenLoopExpert, Quota, QuotaFactory, RecedingHorizonExpert, SolverOptions};

/// Names accepted by [`build_controller`].
pub const CONTROLLER_NAMES: &[&str] =
    &["greedy", "greedy-claim", "random", "expert", "expert-open-loop", "gnn"];

/// What to build: a controller name and its options.
#[derive(Debug, Clone, Default)]
pub struct ControllerSpec {
    /// One of [`CONTROLLER_NAMES`].
    pub name: String,
    /// Greedy: search radius in hops (None = unlimited). Expert: lookahead H (default 19).
    pub k: Option<u32>,
    /// Seed of randomised controllers and of the expert's search.
    pub seed: u64,
    /// The expert's search options (its seed is replaced by `seed`).
    pub solver: SolverOptions,
    /// Bounds each expert solve.
    pub time_limit: Option<Duration>,
    /// GNN: a shipped model's name (see `models/README.md`) or a model directory (`config.json`,
    /// `model.safetensors`); when absent, the task's default shipped model.
    pub model: Option<String>,
    /// The task the controller will run (picks the default model).
    pub task: Task,
}

/// Builds the controller `spec` names.
pub fn build_controller(spec: &ControllerSpec) -> Result<Box<dyn Controller>, String> {
    let (k, seed) = (spec.k, spec.seed);
    let solver = SolverOptions { seed, ..spec.solver };
    let quota: Option<QuotaFactory> = spec.time_limit.map(|limit| {
        Arc::new(move || Box::new(Deadline::new(Some(limit))) as Box<dyn Quota>) as QuotaFactory
    });
    match spec.name.as_str() {
        "gnn" => {
            let task = match spec.task {
                Task::Coverage => "coverage",
                Task::Exploration { .. } => "exploration",
            };
            let (name, kernel) = match spec.model.as_deref() {
                None => {
                    let m = ShippedModel::default_for(task);
                    (m.name.to_string(), m.kernel())
                }
                Some(name) => match ShippedModel::named(name) {
                    Some(m) => (m.name.to_string(), m.kernel()),
                    None if Path::new(name).is_dir() => (name.to_string(), load_kernel_dir(Path::new(name))),
                    None => {
                        let known: Vec<&str> = SHIPPED_MODELS.iter().map(|m| m.name).collect();
                        return Err(format!(
                            "--model {name}: neither a shipped model ({}) nor a model directory",
                            known.join(", ")
                        ));
                    }
                },
            };
            let kernel = kernel.map_err(|e| e.to_string())?.with_threads(spec.solver.threads.max(1));
            Ok(Box::new(GnnController::new(format!("gnn({name})"), kernel)))
        }
        "expert" => {
            let expert =
                RecedingHorizonExpert::new(k.unwrap_or(RecedingHorizonExpert::DEFAULT_LOOKAHEAD), solver);
            Ok(match quota {
                Some(q) => Box::new(expert.with_quota(q)),
                None => Box::new(expert),
            })
        }
        "expert-open-loop" => {
            let expert = OpenLoopExpert::new(solver);
            Ok(match quota {
                Some(q) => Box::new(expert.with_quota(q)),
                None => Box::new(expert),
            })
        }
        "greedy" => Ok(Box::new(Greedy::new(k))),
        "greedy-claim" => Ok(Box::new(Greedy::with_claims(k))),
        "random" => Ok(Box::new(RandomController::new(seed))),
        other => Err(format!("unknown controller `{other}` (known: {})", CONTROLLER_NAMES.join(", "))),
    }
}
