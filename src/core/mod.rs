//! The pure domain core: waypoint graphs, map sources, scenarios, snapshots and the task simulator.
//!
//! Architecture invariant: nothing here does I/O, reads the clock, spawns threads or uses a global RNG.
//! Parsers take bytes plus a label for messages; randomness comes from explicit seeds.

pub mod continuous;
pub mod error;
pub mod graph;
pub mod map;
pub mod rng;
pub mod scenario;
pub mod sim;
pub mod snapshot;

pub use error::{CoreError, Result};
pub use graph::WaypointGraph;
pub use scenario::Scenario;
pub use sim::{Simulator, Task, TaskKind};
pub use snapshot::{RobotState, Snapshot, WaypointState};
