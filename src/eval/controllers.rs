//! The controller registry: turns a name and options into a controller, for the CLI and the experiments.

use crate::control::{Controller, Greedy, RandomController};

/// Names accepted by [`build_controller`].
pub const CONTROLLER_NAMES: &[&str] = &["greedy", "greedy-claim", "random"];

/// Builds the controller `name` with receptive field `k` (None = unlimited) and `seed`.
pub fn build_controller(name: &str, k: Option<u32>, seed: u64) -> Result<Box<dyn Controller>, String> {
    match name {
        "greedy" => Ok(Box::new(Greedy::new(k))),
        "greedy-claim" => Ok(Box::new(Greedy::with_claims(k))),
        "random" => Ok(Box::new(RandomController::new(seed))),
        other => Err(format!("unknown controller `{other}` (known: {})", CONTROLLER_NAMES.join(", "))),
    }
}
