//! Property tests of the simulator and controllers on random graphs and episodes.

use std::collections::HashSet;
use std::sync::Arc;

use covplan::control::{Controller, Greedy, RandomController};
use covplan::core::graph::{UNREACHABLE, WaypointGraph, distance};
use covplan::core::sim::{EpisodeOptions, Simulator, Task, generate_scenario, resolve_moves};
use covplan::core::{RobotState, Scenario, Snapshot, WaypointState};
use covplan::eval::{check_episode, run_episode};
use proptest::prelude::*;

mod common;

/// A random planar-ish graph: points on a jittered lattice, edges between close lattice neighbours,
/// some removed at random.
fn arb_graph() -> impl Strategy<Value = WaypointGraph> {
    (3usize..12, 3usize..12, any::<u64>())
        .prop_map(|(w, h, seed)| common::random_lattice(w, h, seed, 5.0, 1.0, 5))
}

fn arb_episode() -> impl Strategy<Value = (Scenario, u64)> {
    (arb_graph(), 1usize..8, any::<u64>(), 1u32..30, any::<bool>()).prop_filter_map(
        "graph too small for the team",
        |(graph, robots, seed, horizon, nearby)| {
            let options =
                EpisodeOptions { robots, horizon, nearby_starts: nearby, ..EpisodeOptions::default() };
            generate_scenario(&graph, &options, seed, "p".into(), "prop".into()).ok().map(|s| (s, seed))
        },
    )
}

fn controllers(seed: u64) -> Vec<Box<dyn Controller>> {
    vec![
        Box::new(Greedy::new(None)),
        Box::new(Greedy::new(Some(3))),
        Box::new(Greedy::with_claims(None)),
        Box::new(RandomController::new(seed)),
    ]
}

fn tasks() -> [Task; 2] {
    [Task::Coverage, Task::Exploration { sensing_radius: 7.5 }]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    /// Robots stay on waypoints, never share one, never swap; the step reward is the number of newly
    /// visited interest waypoints.
    #[test]
    fn invariants_hold_every_step((scenario, seed) in arb_episode()) {
        for task in tasks() {
            for mut controller in controllers(seed) {
                let mut sim = Simulator::new(&scenario, task).unwrap();
                controller.reset(seed, scenario.horizon());
                let interest: HashSet<u32> = scenario.interest().iter().copied().collect();
                let mut visited: HashSet<u32> = scenario.robots().iter().copied().collect();
                while !sim.done() {
                    let before = sim.positions().to_vec();
                    let targets = controller.next_waypoints(&sim.snapshot()).unwrap();
                    let outcome = sim.step(&targets).unwrap();
                    let after = sim.positions().to_vec();
                    let n = scenario.graph().len() as u32;
                    for (&a, &b) in before.iter().zip(&after) {
                        prop_assert!(b < n);
                        prop_assert!(a == b || scenario.graph().has_edge(a, b));
                    }
                    let distinct: HashSet<u32> = after.iter().copied().collect();
                    prop_assert_eq!(distinct.len(), after.len(), "shared waypoint");
                    for i in 0..after.len() {
                        for j in 0..after.len() {
                            prop_assert!(i == j || before[i] == after[i] || !(before[i] == after[j] && before[j] == after[i]), "swap");
                        }
                    }
                    let newly = after.iter().filter(|w| interest.contains(w) && !visited.contains(w)).count() as u32;
                    prop_assert_eq!(outcome.reward, newly);
                    visited.extend(after.iter().copied());
                }
            }
        }
    }

    /// Equal seeds give equal episodes, and the independent checker agrees with the simulator.
    #[test]
    fn episodes_are_deterministic_and_checked((scenario, seed) in arb_episode()) {
        for task in tasks() {
            for (mut a, mut b) in controllers(seed).into_iter().zip(controllers(seed)) {
                let ta = run_episode(&scenario, task, a.as_mut(), seed).unwrap();
                let tb = run_episode(&scenario, task, b.as_mut(), seed).unwrap();
                prop_assert_eq!(&ta.trajectory, &tb.trajectory);
                prop_assert_eq!((ta.simulated_reward, ta.held_back), (tb.simulated_reward, tb.held_back));
                let checked = check_episode(&scenario, task, &ta.trajectory).unwrap();
                prop_assert_eq!(checked.reward, ta.simulated_reward);
            }
        }
        let graph = scenario.graph().as_ref();
        let options = EpisodeOptions { robots: scenario.robots().len(), ..EpisodeOptions::default() };
        let again = generate_scenario(graph, &options, seed, "p".into(), "prop".into());
        let twice = generate_scenario(graph, &options, seed, "p".into(), "prop".into());
        prop_assert_eq!(again, twice);
    }

    /// Exploration never reveals a waypoint outside every robot's sensing radius, and controllers only see
    /// discovered waypoints.
    #[test]
    fn exploration_reveals_only_sensed_waypoints((scenario, seed) in arb_episode(), radius in 0.0f64..15.0) {
        let task = Task::Exploration { sensing_radius: radius };
        let mut sim = Simulator::new(&scenario, task).unwrap();
        let mut controller = Greedy::with_claims(None);
        let mut seen_positions: Vec<u32> = sim.positions().to_vec();
        loop {
            let snapshot: Snapshot = sim.snapshot();
            for &id in snapshot.ids() {
                let p = scenario.graph().position(id as u32);
                let sensed = seen_positions.iter().any(|&r| r as u64 == id || distance(scenario.graph().position(r), p) <= radius);
                prop_assert!(sensed, "waypoint {} revealed without being sensed", id);
            }
            for v in 0..scenario.graph().len() as u32 {
                prop_assert_eq!(sim.is_discovered(v), snapshot.index_of(u64::from(v)).is_some());
            }
            if sim.done() {
                break;
            }
            let targets = controller.next_waypoints(&snapshot).unwrap();
            sim.step(&targets).unwrap();
            seen_positions.extend(sim.positions().iter().copied());
        }
        let _ = seed;
    }

    /// The move rule's output is conflict-free for arbitrary requests, and a robot that is not held back
    /// gets exactly what it asked for.
    #[test]
    fn move_rule_is_conflict_free(n in 1usize..12, picks in proptest::collection::vec(0u32..16, 12)) {
        let current: Vec<u32> = (0..n as u32).map(|i| i * 2).collect();
        let requested: Vec<u32> = (0..n).map(|i| picks[i]).collect();
        let mut targets = requested.clone();
        let held = resolve_moves(&current, &mut targets);
        let distinct: HashSet<u32> = targets.iter().copied().collect();
        prop_assert_eq!(distinct.len(), n);
        for i in 0..n {
            let expected = if held[i] { current[i] } else { requested[i] };
            prop_assert_eq!(targets[i], expected);
            for j in 0..n {
                let swapped = i != j && targets[i] == current[j] && targets[j] == current[i] && targets[i] != current[i];
                prop_assert!(!swapped);
            }
        }
    }

    /// Bounded breadth-first search agrees with the unbounded one within the bound.
    #[test]
    fn bounded_bfs_is_a_prefix(graph in arb_graph(), k in 0u32..10) {
        let full = graph.hop_distances(0, None);
        let bounded = graph.hop_distances(0, Some(k));
        for (&f, &b) in full.iter().zip(&bounded) {
            prop_assert_eq!(b, if f <= k { f } else { UNREACHABLE });
        }
        let apsp = graph.all_pairs_hops();
        for (v, &f) in full.iter().enumerate() {
            let f = if f == UNREACHABLE { u16::MAX } else { f as u16 };
            prop_assert_eq!(apsp.get(0, v as u32), f);
        }
    }
}

#[test]
fn shared_graphs_are_not_copied_per_snapshot() {
    let graph = Arc::new(WaypointGraph::new(vec![[0.0, 0.0], [5.0, 0.0]], &[(0, 1)]).unwrap());
    let scenario = Scenario::new("s".into(), "t".into(), graph.clone(), vec![0], vec![1], 1).unwrap();
    let mut sim = Simulator::new(&scenario, Task::Coverage).unwrap();
    assert!(Arc::ptr_eq(sim.snapshot().graph_arc(), &graph));
}

/// A fleet in mid-move on a random graph: robots on distinct waypoints, some of them in transit along an
/// edge to a neighbour nobody else holds, and a random subset of the standing ones asking for a
/// decision (as robots that just arrived do).
fn arb_fleet() -> impl Strategy<Value = (Snapshot, Vec<bool>)> {
    (arb_graph(), 1usize..10, any::<u64>()).prop_filter_map(
        "graph too small for the team",
        |(graph, team, seed)| {
            let mut next = common::xorshift(seed);
            let n = graph.len() as u64;
            // Where each robot stands, or will arrive: distinct.
            let mut held = HashSet::new();
            let mut robots = Vec::new();
            for id in 0..team as u64 {
                let Some(w) = (0..20).map(|_| next() % n).find(|w| !held.contains(w)) else { continue };
                let free: Vec<u32> = graph
                    .neighbours(w as u32)
                    .iter()
                    .copied()
                    .filter(|&v| !held.contains(&u64::from(v)))
                    .collect();
                if !free.is_empty() && next().is_multiple_of(2) {
                    let to = u64::from(free[(next() % free.len() as u64) as usize]);
                    held.insert(to);
                    robots.push(RobotState { id, waypoint: w, committed_to: Some(to) });
                } else {
                    held.insert(w);
                    robots.push(RobotState::at(id, w));
                }
            }
            // A robot that stands on the waypoint another one left is fine; one that stands where another
            // arrives is not, and was never drawn.
            let waypoints: Vec<WaypointState> = (0..graph.len() as u32)
                .map(|v| WaypointState {
                    id: u64::from(v),
                    position: graph.position(v),
                    interest: next().is_multiple_of(2),
                    frontier: false,
                })
                .collect();
            let edges: Vec<(u64, u64)> = graph.edges().map(|(a, b)| (u64::from(a), u64::from(b))).collect();
            let snapshot = Snapshot::new(&waypoints, &edges, &robots).ok()?;
            let deciding =
                robots.iter().map(|r| r.committed_to.is_none() && !next().is_multiple_of(3)).collect();
            Some((snapshot, deciding))
        },
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

    /// Asynchronous decisions with every shipped model, with its own and the joint decoder: robots not
    /// asked keep their waypoint (in transit, the one they are committed to), and the robots asked move to
    /// a neighbour or stay, never onto a waypoint another robot holds or is given, never swapping.
    #[test]
    fn asynchronous_decisions_never_conflict_with_committed_robots((snapshot, deciding) in arb_fleet()) {
        let at = snapshot.robot_waypoints();
        let kernels = covplan::gnn::SHIPPED_MODELS.iter().flat_map(|model| {
            let kernel = model.kernel().unwrap();
            [kernel.clone(), kernel.with_decoder(covplan::gnn::Decoder::Joint)]
        });
        for kernel in kernels {
            let decision = covplan::gnn::decide_for(&kernel, &snapshot, &deciding, &mut Default::default());
            let targets = &decision.targets;
            let mut given = HashSet::new();
            for r in 0..at.len() {
                if !deciding[r] {
                    prop_assert_eq!(targets[r], at[r], "robot {} was not asked", r);
                    prop_assert!(!decision.held_back[r]);
                } else {
                    prop_assert!(targets[r] == at[r] || snapshot.graph().has_edge(at[r], targets[r]));
                }
                prop_assert!(given.insert(targets[r]), "two robots end on waypoint {}", targets[r]);
            }
            for i in 0..at.len() {
                for j in 0..at.len() {
                    prop_assert!(i == j || !(targets[i] == at[j] && targets[j] == at[i] && at[i] != at[j]), "robots {} and {} swap", i, j);
                }
            }
            // A robot in transit is never met head-on: nobody moves from its target to the waypoint it left.
            for t in 0..at.len() {
                if let Some(left) = snapshot.robot_left(t) {
                    prop_assert!((0..at.len()).all(|r| !(at[r] == at[t] && targets[r] == left) || r == t));
                }
            }
        }
    }
}
