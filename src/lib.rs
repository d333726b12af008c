//! covplan: multi-robot coverage and exploration planning on waypoint graphs.
//!
//! The crate is layered; each module depends only on the ones above it in this list:
//! - [`core`]: waypoint graphs, map sources, scenarios, snapshots, the task simulator. Pure, no I/O.
//! - [`control`]: the [`control::Controller`] trait and the simple controllers (greedy, random).
//! - [`routing`]: the expert planner (team routing plans) and the expert controllers.
//! - [`gnn`]: the learned policy (observation graphs, the two GNN architectures, weights, controller).
//! - [`clock`]: wall-clock deadlines for the planner.
//! - [`registry`]: every controller by its kind and options, for evaluation and the service.
//! - [`eval`]: runs controllers on scenarios and checks every episode and plan independently.
//! - [`service`]: the planning service (gRPC and REST over one internal API).
//! - [`train`]: expert demonstrations and behaviour cloning of the GNN.
//! - [`decoders`]: every decoder of outside data as one never-panicking function, for fuzzing.
//! - `cli` (in the binary): argument parsing, file I/O, progress bars.
//!
//! ```
//! use std::sync::Arc;
//! use covplan::control::{Controller, Greedy};
//! use covplan::core::{Scenario, Simulator, Task, WaypointGraph};
//!
//! // Three waypoints in a row; one robot at the left end, one interest waypoint at the right end.
//! let graph = WaypointGraph::new(vec![[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]], &[(0, 1), (1, 2)]).unwrap();
//! let scenario = Scenario::new("demo".into(), "doc".into(), Arc::new(graph), vec![0], vec![2], 2).unwrap();
//! let mut sim = Simulator::new(&scenario, Task::Coverage).unwrap();
//! let mut greedy = Greedy::new(None);
//! while !sim.done() {
//!     let targets = greedy.next_waypoints(&sim.snapshot()).unwrap();
//!     sim.step(&targets).unwrap();
//! }
//! assert_eq!(sim.total_reward(), 1);
//! ```

pub mod clock;
pub mod control;
pub mod core;
pub mod decoders;
pub mod eval;
pub mod gnn;
pub mod registry;
pub mod routing;
pub mod service;
pub mod train;
