//! The independent plan checker: walks start at the robots, follow edges, respect the horizon; coverage
//! is recomputed from the walks.

use std::collections::HashSet;

use crate::core::snapshot::{Snapshot, WaypointId};

/// What is wrong with a plan.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("plan walk {robot}: {reason}")]
pub struct PlanError {
    /// Robot index (snapshot order).
    pub robot: usize,
    /// What is wrong.
    pub reason: String,
}

/// Checks `walks` against `snapshot` and `horizon` and returns the distinct interest waypoints they cover.
pub fn check_plan(snapshot: &Snapshot, horizon: u32, walks: &[Vec<WaypointId>]) -> Result<usize, PlanError> {
    if walks.len() != snapshot.num_robots() {
        return Err(PlanError {
            robot: walks.len(),
            reason: format!("{} walks for {} robots", walks.len(), snapshot.num_robots()),
        });
    }
    let edges: HashSet<(WaypointId, WaypointId)> = snapshot
        .graph()
        .edges()
        .flat_map(|(a, b)| [(snapshot.id(a), snapshot.id(b)), (snapshot.id(b), snapshot.id(a))])
        .collect();
    let interest: HashSet<WaypointId> =
        (0..snapshot.len() as u32).filter(|&v| snapshot.is_interest(v)).map(|v| snapshot.id(v)).collect();
    let mut covered = HashSet::new();
    for (robot, walk) in walks.iter().enumerate() {
        let start = snapshot.id(snapshot.robot_waypoints()[robot]);
        if walk.first() != Some(&start) {
            return Err(PlanError {
                robot,
                reason: format!("starts at {:?}, the robot is at {start}", walk.first()),
            });
        }
        if walk.len() > horizon as usize + 1 {
            return Err(PlanError {
                robot,
                reason: format!("{} moves exceed the horizon {horizon}", walk.len() - 1),
            });
        }
        for pair in walk.windows(2) {
            if pair[0] != pair[1] && !edges.contains(&(pair[0], pair[1])) {
                return Err(PlanError {
                    robot,
                    reason: format!("{} -> {} is not an edge", pair[0], pair[1]),
                });
            }
        }
        covered.extend(walk.iter().filter(|w| interest.contains(w)).copied());
    }
    Ok(covered.len())
}
