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

/// The checked figures of one continuous-time episode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CheckedContinuous {
    /// Interest waypoints visited within the duration, start waypoints excluded.
    pub reward: u32,
    /// Ticks replayed.
    pub ticks: usize,
    /// The reward collected by the end of each tick (entry 0: the start, always 0).
    pub curve: Vec<u32>,
}

/// Replays a continuous-time episode: `rows[t]` holds every robot's `(from, to)` at tick `t` (standing on
/// `from` when they are equal, else crossing from `from` to `to`); row 0 must be the start.
///
/// The rules, recomputed here from the scenario and `options` alone: a robot leaves only a waypoint it
/// stands on, for a neighbour that is discovered at that tick; it keeps its course and arrives exactly
/// `ceil(L · hz / V)` ticks after it left (at least one), with `L` the edge's length (its own, or the
/// distance between its waypoints); at every tick
/// no two robots stand on or head for one waypoint and no two cross an edge in opposite directions, nor
/// swap along one within a tick. Exploration senses every waypoint within the radius of each robot's
/// interpolated position at every tick, by brute force.
pub fn check_continuous(
    scenario: &Scenario,
    task: Task,
    options: &crate::core::continuous::TimeOptions,
    rows: &[Vec<(u32, u32)>],
) -> Result<CheckedContinuous, CheckError> {
    let episode = scenario.name().to_string();
    let malformed = |reason: String| CheckError::Malformed { episode: episode.clone(), reason };
    let Some(first) = rows.first() else {
        return Err(malformed("empty trajectory".into()));
    };
    let starts: Vec<(u32, u32)> = scenario.robots().iter().map(|&r| (r, r)).collect();
    if *first != starts {
        return Err(malformed(format!("starts {first:?} differ from the scenario's {starts:?}")));
    }
    let ticks = rows.len() - 1;
    let limit = (options.duration * options.decision_hz + 1e-9).floor() as usize;
    if ticks > limit {
        return Err(malformed(format!("{ticks} ticks exceed the duration's {limit}")));
    }
    let n = scenario.graph().len();
    let edges: HashSet<(u32, u32)> = scenario.graph().edges().flat_map(|(a, b)| [(a, b), (b, a)]).collect();
    let positions = scenario.graph().positions();
    let needed = |a: u32, b: u32| {
        let length = scenario.graph().edge_length(a, b);
        ((length * options.decision_hz / options.speed - 1e-9).ceil() as usize).max(1)
    };
    let robots = first.len();
    // Per robot in transit: the tick it left.
    let mut departed = vec![0usize; robots];
    let where_at = |(a, b): (u32, u32), since: usize, t: usize| -> [f64; 2] {
        let (pa, pb) = (positions[a as usize], positions[b as usize]);
        if a == b {
            return pa;
        }
        let f = (t - since) as f64 / needed(a, b) as f64;
        [pa[0] + (pb[0] - pa[0]) * f, pa[1] + (pb[1] - pa[1]) * f]
    };
    let mut discovered = vec![matches!(task, Task::Coverage); n];
    let sense = |row: &[(u32, u32)], departed: &[usize], t: usize, discovered: &mut Vec<bool>| {
        if let Task::Exploration { sensing_radius } = task {
            for (i, &m) in row.iter().enumerate() {
                let p = where_at(m, departed[i], t);
                for (v, d) in discovered.iter_mut().enumerate() {
                    *d |= (m.0 == m.1 && v == m.0 as usize) || distance(p, positions[v]) <= sensing_radius;
                }
            }
        }
    };
    sense(first, &departed, 0, &mut discovered);
    let mut visited: HashSet<u32> = scenario.robots().iter().copied().collect();
    let start_set = visited.clone();
    let interest: HashSet<u32> = scenario.interest().iter().copied().collect();
    let mut reward = 0u32;
    let mut curve = vec![0u32];
    for t in 1..=ticks {
        let (prev, next) = (&rows[t - 1], &rows[t]);
        let violation = |robot: usize, reason: String| CheckError::Violation {
            episode: episode.clone(),
            step: t,
            robot,
            reason,
        };
        if next.len() != robots {
            return Err(malformed(format!("tick {t} has {} robots, expected {robots}", next.len())));
        }
        // Robots that left a waypoint in this tick: (robot, from, to).
        let mut departures: Vec<(usize, u32, u32)> = Vec::new();
        for i in 0..robots {
            let ((pf, pt), (nf, nt)) = (prev[i], next[i]);
            if nf as usize >= n || nt as usize >= n {
                return Err(violation(i, format!("waypoint {} does not exist", nf.max(nt))));
            }
            let arrived_at = if pf == pt {
                if (nf, nt) == (pf, pf) {
                    None
                } else {
                    // It left pf this tick: for nt (still crossing) or nf (already there).
                    let (from, to) = if nf != nt { (nf, nt) } else { (pf, nf) };
                    if from != pf {
                        return Err(violation(i, format!("left {from}, but it stood on {pf}")));
                    }
                    if !edges.contains(&(from, to)) {
                        return Err(violation(i, format!("moved {from} -> {to}, which is not an edge")));
                    }
                    if !discovered[to as usize] {
                        return Err(violation(i, format!("headed for undiscovered waypoint {to}")));
                    }
                    departed[i] = t - 1;
                    departures.push((i, from, to));
                    let due = needed(from, to);
                    match (nf == nt, due == 1) {
                        (true, true) => Some(to),
                        (true, false) => {
                            return Err(violation(
                                i,
                                format!("crossed {from} -> {to} in 1 tick, {due} needed"),
                            ));
                        }
                        (false, true) => {
                            return Err(violation(i, format!("still crossing {from} -> {to} after 1 tick")));
                        }
                        (false, false) => None,
                    }
                }
            } else {
                let due = departed[i] + needed(pf, pt);
                if (nf, nt) == (pf, pt) {
                    if t >= due {
                        return Err(violation(i, format!("still crossing {pf} -> {pt}, due at tick {due}")));
                    }
                    None
                } else if (nf, nt) == (pt, pt) {
                    if t != due {
                        return Err(violation(i, format!("reached {pt} at tick {t}, due at tick {due}")));
                    }
                    Some(pt)
                } else {
                    return Err(violation(i, format!("changed course from {pf} -> {pt} to {nf} -> {nt}")));
                }
            };
            if let Some(v) = arrived_at
                && visited.insert(v)
                && interest.contains(&v)
                && !start_set.contains(&v)
            {
                reward += 1;
            }
        }
        for i in 0..robots {
            for j in i + 1..robots {
                let (a, b) = (next[i], next[j]);
                if a.1 == b.1 {
                    return Err(violation(j, format!("holds waypoint {} with robot {i}", a.1)));
                }
                if a.0 != a.1 && b.0 != b.1 && a.0 == b.1 && a.1 == b.0 {
                    return Err(violation(j, format!("crosses {} - {} head-on with robot {i}", a.0, a.1)));
                }
            }
        }
        for (x, &(i, a, b)) in departures.iter().enumerate() {
            if let Some(&(j, _, _)) = departures[x + 1..].iter().find(|&&(_, c, d)| c == b && d == a) {
                return Err(violation(j, format!("swapped along {a} - {b} with robot {i}")));
            }
        }
        sense(next, &departed, t, &mut discovered);
        curve.push(reward);
    }
    Ok(CheckedContinuous { reward, ticks, curve })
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
    fn continuous_rules() {
        // 0 - 1 - 2 - 3, 5 m apart; at 1 m/s and 1 Hz an edge takes 5 ticks.
        use crate::core::continuous::TimeOptions;
        let s = scenario();
        let o = TimeOptions { speed: 1.0, duration: 20.0, decision_hz: 1.0 };
        let check = |rows: &[Vec<(u32, u32)>]| check_continuous(&s, Task::Coverage, &o, rows);
        let start = vec![(0, 0), (3, 3)];
        let mut rows = vec![start.clone()];
        rows.extend((0..4).map(|_| vec![(0, 1), (3, 2)]));
        rows.push(vec![(1, 1), (2, 2)]);
        let ok = check(&rows).unwrap();
        assert_eq!((ok.reward, ok.ticks), (2, 5));
        assert_eq!(ok.curve, vec![0, 0, 0, 0, 0, 2]);
        let e = |rows: &[Vec<(u32, u32)>]| check(rows).unwrap_err().to_string();
        // Arriving early, arriving late, turning back mid-edge, leaving for a non-neighbour.
        let mut early = rows[..4].to_vec();
        early.push(vec![(1, 1), (2, 2)]);
        assert!(e(&early).contains("reached 1 at tick 4, due at tick 5"), "{}", e(&early));
        let mut late = rows[..6].to_vec();
        late[5] = vec![(0, 1), (2, 2)];
        assert!(e(&late).contains("still crossing 0 -> 1"), "{}", e(&late));
        let turned = vec![start.clone(), vec![(0, 1), (3, 3)], vec![(1, 0), (3, 3)]];
        assert!(e(&turned).contains("changed course"), "{}", e(&turned));
        assert!(e(&[start.clone(), vec![(0, 2), (3, 3)]]).contains("not an edge"));
        // Two robots heading for one waypoint; two crossing one edge head-on.
        let s2 = Scenario::new("s".into(), "t".into(), s.graph().clone(), vec![0, 2], vec![1], 3).unwrap();
        let c2 = |rows: &[Vec<(u32, u32)>]| check_continuous(&s2, Task::Coverage, &o, rows).unwrap_err();
        let both = c2(&[vec![(0, 0), (2, 2)], vec![(0, 1), (2, 1)]]).to_string();
        assert!(both.contains("holds waypoint 1"), "{both}");
        let s3 = Scenario::new("s".into(), "t".into(), s.graph().clone(), vec![0, 1], vec![2], 3).unwrap();
        let swap = check_continuous(&s3, Task::Coverage, &o, &[vec![(0, 0), (1, 1)], vec![(0, 1), (1, 0)]]);
        assert!(swap.unwrap_err().to_string().contains("head-on"));
        // More ticks than the duration holds.
        let long: Vec<Vec<(u32, u32)>> = (0..22).map(|_| start.clone()).collect();
        assert!(e(&long).contains("exceed the duration"));
        // Exploration: heading for a waypoint nobody has sensed yet.
        let explore = Task::Exploration { sensing_radius: 6.0 };
        let blind = check_continuous(&s, explore, &o, &[start.clone(), vec![(0, 1), (3, 2)]]);
        assert!(blind.is_ok());
        let e2 = check_continuous(
            &s,
            Task::Exploration { sensing_radius: 4.0 },
            &o,
            &[start, vec![(0, 1), (3, 3)]],
        );
        assert!(e2.unwrap_err().to_string().contains("undiscovered waypoint 1"));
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
