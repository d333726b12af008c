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
    check_walks(snapshot, walks, &|walk: &[WaypointId], _: &[f64]| {
        (walk.len() > horizon as usize + 1)
            .then(|| format!("{} moves exceed the horizon {horizon}", walk.len() - 1))
    })
}

/// Checks a plan by time: every walk takes at most `seconds` at `speed` along the edges' lengths (its
/// own on a metric graph, else the distance between the waypoints), recomputed here.
pub fn check_timed_plan(
    snapshot: &Snapshot,
    seconds: f64,
    speed: f64,
    walks: &[Vec<WaypointId>],
) -> Result<usize, PlanError> {
    check_walks(snapshot, walks, &|_: &[WaypointId], lengths: &[f64]| {
        let time = lengths.iter().sum::<f64>() / speed;
        (time > seconds * (1.0 + 1e-9)).then(|| format!("takes {time:.3} s, over the {seconds} s"))
    })
}

/// What is wrong with a walk's length, given its waypoints and each move's edge length.
type WalkLimit<'a> = &'a dyn Fn(&[WaypointId], &[f64]) -> Option<String>;

/// The checks every plan gets; `over` says what is wrong with a walk's length (given its waypoints and
/// each move's edge length).
fn check_walks(
    snapshot: &Snapshot,
    walks: &[Vec<WaypointId>],
    over: WalkLimit<'_>,
) -> Result<usize, PlanError> {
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
        let mut lengths = Vec::with_capacity(walk.len());
        for pair in walk.windows(2) {
            if pair[0] == pair[1] {
                continue;
            }
            if !edges.contains(&(pair[0], pair[1])) {
                return Err(PlanError {
                    robot,
                    reason: format!("{} -> {} is not an edge", pair[0], pair[1]),
                });
            }
            let (a, b) = (snapshot.index_of(pair[0]), snapshot.index_of(pair[1]));
            lengths.push(a.zip(b).map_or(0.0, |(a, b)| snapshot.graph().edge_length(a, b)));
        }
        if let Some(reason) = over(walk, &lengths) {
            return Err(PlanError { robot, reason });
        }
        covered.extend(walk.iter().filter(|w| interest.contains(w)).copied());
    }
    Ok(covered.len())
}
