//! The controller registry: turns a name and options into a controller, for the CLI and the experiments.

use std::sync::Arc;
use std::time::Duration;

use crate::clock::Deadline;
use crate::control::{Controller, Greedy, RandomController};
use crate::routing::{OpenLoopExpert, Quota, QuotaFactory, RecedingHorizonExpert, SolverOptions};

/// Names accepted by [`build_controller`].
pub const CONTROLLER_NAMES: &[&str] = &["greedy", "greedy-claim", "random", "expert", "expert-open-loop"];

/// Builds the controller `name` with receptive field `k` (greedy: search radius, None = unlimited;
/// expert: lookahead H, default 19) and `seed`. `solver` sets the expert's search and `time_limit` bounds
/// each of its solves.
pub fn build_controller(
    name: &str,
    k: Option<u32>,
    seed: u64,
    solver: SolverOptions,
    time_limit: Option<Duration>,
) -> Result<Box<dyn Controller>, String> {
    let solver = SolverOptions { seed, ..solver };
    let quota: Option<QuotaFactory> = time_limit.map(|limit| {
        Arc::new(move || Box::new(Deadline::new(Some(limit))) as Box<dyn Quota>) as QuotaFactory
    });
    match name {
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
