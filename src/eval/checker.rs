//! The independent episode checker: replays recorded moves against the scenario and recomputes the reward.
//!
//! It shares no code with the simulator's move rule or reward: adjacency comes from the scenario's edge
//! list, discovery is recomputed by brute force, and every reported figure comes from here.

use std::collections::HashSet;

use crate::core::graph::distance;
use crate::core::scenario::Scenario;
use crate::core::sim::Task;

/// What the checker found wrong, with the step and robot.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CheckError {
    /// The recorded trajectory does not fit the scenario.
    #[error("episode {episode}: {reason}")]
    Malformed {
        /// Scenario name.
        episode: String,
        /// What is wrong.
        reason: String,
    },
    /// A move broke a rule of the task.
    #[error("episode {episode}, step {step}, robot {robot}: {reason}")]
    Violation {
        /// Scenario name.
        episode: String,
        /// The move number, from 1.
        step: usize,
        /// Robot index.
        robot: usize,
        /// The rule broken.
        reason: String,
    },
}

/// The checked figures of one episode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CheckedEpisode {
    /// Interest waypoints visited, start waypoints excluded.
    pub reward: u32,
    /// Moves replayed.
    pub steps: usize,
}

/// Replays `trajectory` (robot waypoints at t = 0, 1, ...; row 0 must be the start) on `scenario`.
pub fn check_episode(
    scenario: &Scenario,
    task: Task,
    trajectory: &[Vec<u32>],
) -> Result<CheckedEpisode, CheckError> {
    let episode = scenario.name().to_string();
    let malformed = |reason: String| CheckError::Malformed { episode: episode.clone(), reason };
    let Some(first) = trajectory.first() else {
        return Err(malformed("empty trajectory".into()));
    };
    if first != scenario.robots() {
        return Err(malformed(format!(
            "starts {first:?} differ from the scenario's {:?}",
            scenario.robots()
        )));
    }
    let steps = trajectory.len() - 1;
    if steps > scenario.horizon() as usize {
        return Err(malformed(format!("{steps} moves exceed the horizon {}", scenario.horizon())));
    }
    let n = scenario.graph().len();
    let edges: HashSet<(u32, u32)> = scenario.graph().edges().flat_map(|(a, b)| [(a, b), (b, a)]).collect();
    let positions = scenario.graph().positions();
    let mut discovered = vec![matches!(task, Task::Coverage); n];
    let sense = |at: &[u32], discovered: &mut Vec<bool>| {
        if let Task::Exploration { sensing_radius } = task {
            for &r in at {
                for (v, d) in discovered.iter_mut().enumerate() {
                    *d |= v == r as usize || distance(positions[r as usize], positions[v]) <= sensing_radius;
                }
            }
        }
    };
    sense(first, &mut discovered);
    let mut visited: HashSet<u32> = first.iter().copied().collect();
    for t in 1..=steps {
        let (prev, next) = (&trajectory[t - 1], &trajectory[t]);
        let violation = |robot: usize, reason: String| CheckError::Violation {
            episode: episode.clone(),
            step: t,
            robot,
            reason,
        };
        if next.len() != prev.len() {
            return Err(malformed(format!("step {t} has {} robots, expected {}", next.len(), prev.len())));
        }
        for (i, (&a, &b)) in prev.iter().zip(next).enumerate() {
            if b as usize >= n {
                return Err(violation(i, format!("waypoint {b} does not exist")));
            }
            if a != b && !edges.contains(&(a, b)) {
                return Err(violation(i, format!("moved {a} -> {b}, which is not an edge")));
            }
            if !discovered[b as usize] {
                return Err(violation(i, format!("entered undiscovered waypoint {b}")));
            }
        }
        for i in 0..next.len() {
            for j in i + 1..next.len() {
                if next[i] == next[j] {
                    return Err(violation(j, format!("shares waypoint {} with robot {i}", next[i])));
                }
                if prev[i] != next[i] && prev[i] == next[j] && prev[j] == next[i] {
                    return Err(violation(
                        j,
                        format!("swapped along {} - {} with robot {i}", prev[i], next[i]),
                    ));
                }
            }
        }
        visited.extend(next.iter().copied());
        sense(next, &mut discovered);
    }
    let starts: HashSet<u32> = first.iter().copied().collect();
    let reward =
        scenario.interest().iter().filter(|w| visited.contains(w) && !starts.contains(w)).count() as u32;
    Ok(CheckedEpisode { reward, steps })
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::core::graph::WaypointGraph;

    fn scenario() -> Scenario {
        let g = WaypointGraph::new(
            vec![[0.0, 0.0], [5.0, 0.0], [10.0, 0.0], [15.0, 0.0]],
            &[(0, 1), (1, 2), (2, 3)],
        )
        .unwrap();
        Scenario::new("s".into(), "t".into(), Arc::new(g), vec![0, 3], vec![0, 1, 2], 3).unwrap()
    }

    #[test]
    fn catches_each_violation() {
        let s = scenario();
        assert_eq!(check_episode(&s, Task::Coverage, &[vec![0, 3], vec![1, 2]]).unwrap().reward, 2);
        let e = check_episode(&s, Task::Coverage, &[vec![0, 3], vec![2, 3]]).unwrap_err();
        assert!(e.to_string().contains("not an edge"), "{e}");
        let e = check_episode(&s, Task::Coverage, &[vec![0, 3], vec![1, 2], vec![2, 1]]).unwrap_err();
        assert!(e.to_string().contains("swapped"), "{e}");
        let e = check_episode(&s, Task::Coverage, &[vec![0, 3], vec![1, 2], vec![2, 2]]).unwrap_err();
        assert!(e.to_string().contains("shares waypoint 2"), "{e}");
        let e = check_episode(&s, Task::Coverage, &[vec![1, 3]]).unwrap_err();
        assert!(e.to_string().contains("starts"), "{e}");
        let long = vec![vec![0, 3]; 5];
        assert!(check_episode(&s, Task::Coverage, &long).unwrap_err().to_string().contains("horizon"));
        let explore = Task::Exploration { sensing_radius: 1.0 };
        assert!(
            check_episode(&s, explore, &[vec![0, 3], vec![1, 3]])
                .unwrap_err()
                .to_string()
                .contains("undiscovered")
        );
    }
}
