//! The random baseline: each robot picks uniformly among staying and its neighbours.

use rand::Rng;

use super::{Controller, Result};
use crate::core::rng::{CoreRng, seeded};
use crate::core::snapshot::{Snapshot, WaypointId};

/// Uniform random moves from an explicit seed (re-seeded by every [`Controller::reset`]).
#[derive(Debug, Clone)]
pub struct RandomController {
    rng: CoreRng,
}

impl RandomController {
    /// A random controller seeded with `seed`.
    pub fn new(seed: u64) -> Self {
        Self { rng: seeded(seed) }
    }
}

impl Controller for RandomController {
    fn name(&self) -> String {
        "random".to_string()
    }

    fn next_waypoints(&mut self, snapshot: &Snapshot) -> Result<Vec<WaypointId>> {
        Ok((0..snapshot.num_robots())
            .map(|r| {
                let at = snapshot.robot_waypoints()[r];
                let pick = self.rng.random_range(0..=snapshot.graph().degree(at));
                snapshot.id(snapshot.candidates(r).nth(pick).unwrap_or(at))
            })
            .collect())
    }

    fn reset(&mut self, seed: u64, _horizon: u32) {
        self.rng = seeded(seed);
    }
}
