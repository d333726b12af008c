//! The controller registry: turns a controller kind and its options into a controller, for the CLI, the
//! experiments and the service's simulated missions alike (it sits below both `eval` and `service`).

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use crate::clock::Deadline;
use crate::control::{Controller, ControllerKind, Greedy, RandomController};
use crate::core::Task;
use crate::gnn::{GnnController, Kernel, SHIPPED_MODELS, ShippedModel, load_kernel_dir};
use crate::routing::{OpenLoopExpert, Quota, QuotaFactory, RecedingHorizonExpert, SolverOptions};

/// What to build: a controller kind and its options.
#[derive(Debug, Clone, Default)]
pub struct ControllerSpec {
    /// Which controller.
    pub kind: ControllerKind,
    /// Greedy and greedy-claim: the search radius in hops (None: unlimited).
    pub greedy_radius: Option<u32>,
    /// The receding-horizon expert: its lookahead H in moves (None: 19).
    pub lookahead: Option<u32>,
    /// Seed of randomised controllers and of the expert's search.
    pub seed: u64,
    /// The expert's search options (its seed is replaced by `seed`).
    pub solver: SolverOptions,
    /// Bounds each expert solve.
    pub time_limit: Option<Duration>,
    /// GNN: a shipped model's name (see `models/README.md`) or a model directory (`config.json`,
    /// `model.safetensors`); when absent, the task's default shipped model.
    pub model: Option<String>,
    /// GNN: weights already loaded (the service's models), named by `model`; used instead of loading.
    pub kernel: Option<Kernel>,
    /// The task the controller will run (picks the default model).
    pub task: Task,
}

/// Builds the controller `spec` describes.
pub fn build_controller(spec: &ControllerSpec) -> Result<Box<dyn Controller>, String> {
    let seed = spec.seed;
    let solver = SolverOptions { seed, ..spec.solver };
    let quota: Option<QuotaFactory> = spec.time_limit.map(|limit| {
        Arc::new(move || Box::new(Deadline::new(Some(limit))) as Box<dyn Quota>) as QuotaFactory
    });
    match spec.kind {
        ControllerKind::Gnn => {
            let task = spec.task.kind();
            if let Some(kernel) = &spec.kernel {
                let name = spec.model.as_deref().unwrap_or("loaded");
                return Ok(Box::new(GnnController::new(format!("gnn({name})"), kernel.clone())));
            }
            let name = spec.model.clone().unwrap_or_else(|| ShippedModel::default_for(task).name.to_string());
            let kernels = load_ensemble(&name)?
                .into_iter()
                .map(|kernel| kernel.with_threads(spec.solver.threads.max(1)))
                .collect();
            Ok(Box::new(GnnController::ensemble(format!("gnn({name})"), kernels)))
        }
        ControllerKind::Expert => {
            let lookahead = spec.lookahead.unwrap_or(RecedingHorizonExpert::DEFAULT_LOOKAHEAD);
            let expert = RecedingHorizonExpert::new(lookahead, solver);
            Ok(match quota {
                Some(q) => Box::new(expert.with_quota(q)),
                None => Box::new(expert),
            })
        }
        ControllerKind::ExpertOpenLoop => {
            let expert = OpenLoopExpert::new(solver);
            Ok(match quota {
                Some(q) => Box::new(expert.with_quota(q)),
                None => Box::new(expert),
            })
        }
        ControllerKind::Greedy => Ok(Box::new(Greedy::new(spec.greedy_radius))),
        ControllerKind::GreedyClaim => Ok(Box::new(Greedy::with_claims(spec.greedy_radius))),
        ControllerKind::Random => Ok(Box::new(RandomController::new(seed))),
    }
}

/// The members `model` names: `A+B+...` is an ensemble of those models (see
/// [`crate::gnn::decide_ensemble_for`]), the first decoding; a shipped model or a model directory whose
/// own name holds a `+` is one model.
pub fn ensemble_members(model: &str) -> Vec<&str> {
    if ShippedModel::named(model).is_some() || Path::new(model).is_dir() {
        vec![model]
    } else {
        model.split('+').collect()
    }
}

/// The kernels of the model or ensemble `model` names (see [`ensemble_members`]): each a shipped model's
/// name or a model directory.
pub fn load_ensemble(model: &str) -> Result<Vec<Kernel>, String> {
    ensemble_members(model).into_iter().map(load_named).collect()
}

/// A shipped model by name, or a model directory, as the inference kernel.
fn load_named(name: &str) -> Result<Kernel, String> {
    let kernel = match ShippedModel::named(name) {
        Some(m) => m.kernel(),
        None if Path::new(name).is_dir() => load_kernel_dir(Path::new(name)),
        None => {
            let known: Vec<&str> = SHIPPED_MODELS.iter().map(|m| m.name).collect();
            return Err(format!(
                "--model {name}: neither a shipped model ({}) nor a model directory",
                known.join(", ")
            ));
        }
    };
    kernel.map_err(|e| e.to_string())
}
