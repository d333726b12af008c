//! Controllers: a snapshot in, one next waypoint per robot out; and the simple ones (greedy, random).
//!
//! Architecture invariant: controllers see only a [`Snapshot`], never simulator internals, so whatever
//! runs in evaluation runs unchanged behind the service.

pub mod greedy;
pub mod random;

pub use greedy::Greedy;
pub use random::RandomController;

use crate::core::snapshot::{Snapshot, WaypointId};

/// Every controller the project has, by its one spelling (the CLI's `--controller`, the service's
/// missions, the experiment tables).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum ControllerKind {
    /// The nearest-interest greedy baseline (the CLI's default).
    #[default]
    Greedy,
    /// Greedy with claims.
    GreedyClaim,
    /// The seeded random baseline.
    Random,
    /// The receding-horizon expert.
    Expert,
    /// The expert planning once, at t = 0.
    ExpertOpenLoop,
    /// The learned policy.
    Gnn,
}

impl ControllerKind {
    /// Every kind, in the order the CLI lists them.
    pub const ALL: [ControllerKind; 6] =
        [Self::Greedy, Self::GreedyClaim, Self::Random, Self::Expert, Self::ExpertOpenLoop, Self::Gnn];

    /// Its one spelling.
    pub fn name(self) -> &'static str {
        match self {
            Self::Greedy => "greedy",
            Self::GreedyClaim => "greedy-claim",
            Self::Random => "random",
            Self::Expert => "expert",
            Self::ExpertOpenLoop => "expert-open-loop",
            Self::Gnn => "gnn",
        }
    }

    /// The kind of that spelling.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }
}

/// Result alias for controllers.
pub type Result<T> = std::result::Result<T, ControlError>;

/// Why a controller could not answer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControlError {
    /// The snapshot is valid but the controller cannot work with it (e.g. too large for a model).
    #[error("invalid input for {controller}: {reason}")]
    InvalidInput {
        /// The controller's name.
        controller: String,
        /// What is wrong.
        reason: String,
    },
    /// The controller failed on its own (model, solver).
    #[error("{controller} failed: {reason}")]
    Internal {
        /// The controller's name.
        controller: String,
        /// What failed.
        reason: String,
    },
}

/// A policy over snapshots. One call decides one step for every robot.
pub trait Controller: Send {
    /// A short name with its parameters, e.g. `greedy(k=5)`.
    fn name(&self) -> String;

    /// The next waypoint of each robot, in the snapshot's robot order: the robot's own waypoint (stay) or
    /// one of its neighbours. Conflicts between robots are resolved by the caller's move rule.
    fn next_waypoints(&mut self, snapshot: &Snapshot) -> Result<Vec<WaypointId>>;

    /// The next waypoint of the robots `deciding` marks, when the others are in transit (held at the
    /// waypoint they are committed to): entries of the others are not used. Controllers that can decide
    /// for a part of the team with the rest fixed override it; the default decides for every robot.
    fn next_waypoints_for(&mut self, snapshot: &Snapshot, deciding: &[bool]) -> Result<Vec<WaypointId>> {
        let _ = deciding;
        self.next_waypoints(snapshot)
    }

    /// Called at the start of every episode with its seed and its horizon (moves per robot); stateless
    /// controllers ignore it.
    fn reset(&mut self, _seed: u64, _horizon: u32) {}

    /// Called before a decision in continuous time with the moves' worth of time already spent, so a
    /// controller that plans to the horizon knows what is left (in lock-step, that is the steps taken).
    fn elapsed(&mut self, _moves: u32) {}
}
