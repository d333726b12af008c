//! The continuous-time simulator: every episode passes the independent checker, with conflict-free
//! commitments, on random graphs, speeds and decision rates; and at unit speed on unit edges with one
//! decision a second it is the lock-step simulator, move for move.

use covplan::control::{Controller, ControllerKind, Greedy, RandomController};
use covplan::core::Scenario;
use covplan::core::continuous::TimeOptions;
use covplan::core::graph::WaypointGraph;
use covplan::core::sim::{EpisodeOptions, Task, generate_scenario};
use covplan::eval::{
    ControllerSpec, build_controller, check_continuous, run_continuous_episode, run_episode,
};
use proptest::prelude::*;

mod common;

/// A lattice with some edges removed: jittered positions (edges of unequal length) or exact unit
/// spacing (every edge 1 m).
fn lattice(w: usize, h: usize, seed: u64, unit: bool) -> WaypointGraph {
    if unit {
        common::random_lattice(w, h, seed, 1.0, 0.0, 6)
    } else {
        common::random_lattice(w, h, seed, 5.0, 2.0, 6)
    }
}

/// The same lattice with metric edges: each edge 1 to 20 m long, whatever the distance.
fn metric(graph: &WaypointGraph, seed: u64) -> WaypointGraph {
    let mut next = common::xorshift(seed ^ 0x5eed);
    let edges: Vec<(u32, u32)> = graph.edges().collect();
    let lengths: Vec<f64> = edges.iter().map(|_| 1.0 + (next() % 1900) as f64 / 100.0).collect();
    WaypointGraph::with_lengths(graph.positions().to_vec(), &edges, &lengths).expect("lengths are positive")
}

fn scenario(graph: WaypointGraph, robots: usize, horizon: u32, seed: u64) -> Option<Scenario> {
    let options = EpisodeOptions { robots, horizon, ..EpisodeOptions::default() };
    generate_scenario(&graph, &options, seed, "c".into(), "prop".into()).ok()
}

fn controllers(seed: u64, task: Task) -> Vec<Box<dyn Controller>> {
    let gnn = ControllerSpec { kind: ControllerKind::Gnn, task, ..ControllerSpec::default() };
    vec![
        Box::new(Greedy::new(None)),
        Box::new(Greedy::with_claims(Some(4))),
        Box::new(RandomController::new(seed)),
        build_controller(&gnn).expect("the shipped model loads"),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    /// Whatever the controller, speed and rate, the checker replays the episode (robots keep their course,
    /// arrive when due, never hold one waypoint together, never cross head-on or swap, enter only
    /// discovered waypoints) and counts the simulator's reward.
    #[test]
    fn continuous_episodes_pass_the_checker(
        (w, h, robots, seed) in (3usize..10, 3usize..10, 1usize..7, any::<u64>()),
        speed in 0.5f64..12.0,
        hz in 0.5f64..12.0,
        duration in 2.0f64..40.0,
        exploration in any::<bool>(),
        metric_edges in any::<bool>(),
    ) {
        let graph = lattice(w, h, seed, false);
        let graph = if metric_edges { metric(&graph, seed) } else { graph };
        let Some(scenario) = scenario(graph, robots, 49, seed) else {
            return Ok(());
        };
        let task = if exploration { Task::Exploration { sensing_radius: 7.0 } } else { Task::Coverage };
        let options = TimeOptions { speed, duration, decision_hz: hz };
        prop_assume!(options.validate().is_ok());
        for mut controller in controllers(seed, task) {
            let trace = run_continuous_episode(&scenario, task, options, controller.as_mut(), seed).unwrap();
            let checked = check_continuous(&scenario, task, &options, &trace.rows)
                .unwrap_or_else(|e| panic!("{}: {e}", controller.name()));
            prop_assert_eq!(checked.reward, trace.simulated_reward, "{}", controller.name());
            prop_assert_eq!(checked.curve.last().copied(), Some(checked.reward));
            prop_assert!(checked.ticks <= options.ticks() as usize);
        }
    }

    /// One decision a second at 1 m/s on 1 m edges: every robot crosses an edge in one tick, so the
    /// continuous episode is the lock-step one (same waypoints at every tick, same reward), in both tasks.
    #[test]
    fn unit_speed_on_unit_edges_is_lock_step(
        (w, h, robots, seed) in (3usize..10, 3usize..10, 1usize..7, any::<u64>()),
        horizon in 1u32..40,
        radius in 0.0f64..3.0,
        exploration in any::<bool>(),
    ) {
        let Some(scenario) = scenario(lattice(w, h, seed, true), robots, horizon, seed) else {
            return Ok(());
        };
        let task = if exploration { Task::Exploration { sensing_radius: radius } } else { Task::Coverage };
        let options = TimeOptions { speed: 1.0, duration: f64::from(horizon), decision_hz: 1.0 };
        for (mut a, mut b) in controllers(seed, task).into_iter().zip(controllers(seed, task)) {
            let discrete = run_episode(&scenario, task, a.as_mut(), seed).unwrap();
            let continuous = run_continuous_episode(&scenario, task, options, b.as_mut(), seed).unwrap();
            let standing: Vec<Vec<u32>> = continuous
                .rows
                .iter()
                .map(|row| {
                    assert!(row.iter().all(|(f, t)| f == t), "a robot still in transit after one tick");
                    row.iter().map(|&(f, _)| f).collect()
                })
                .collect();
            prop_assert_eq!(&standing, &discrete.trajectory, "{}", a.name());
            prop_assert_eq!(continuous.simulated_reward, discrete.simulated_reward);
        }
    }
}

#[test]
fn a_long_edge_takes_longer() {
    // Two waypoints 1 m apart joined by an edge of 10 m (a detour): at 1 m/s and 1 Hz, ten ticks.
    let graph = WaypointGraph::with_lengths(vec![[0.0, 0.0], [1.0, 0.0]], &[(0, 1)], &[10.0]).unwrap();
    let s = Scenario::new("m".into(), "t".into(), std::sync::Arc::new(graph), vec![0], vec![1], 5).unwrap();
    let options = TimeOptions { speed: 1.0, duration: 20.0, decision_hz: 1.0 };
    let trace = run_continuous_episode(&s, Task::Coverage, options, &mut Greedy::new(None), 0).unwrap();
    assert_eq!(trace.rows.len(), 11, "departs at 0, arrives at tick 10, and then nothing is left");
    assert_eq!(trace.rows[9], vec![(0, 1)]);
    assert_eq!(trace.rows[10], vec![(1, 1)]);
    let checked = check_continuous(&s, Task::Coverage, &options, &trace.rows).unwrap();
    assert_eq!((checked.reward, checked.ticks), (1, 10));
    // Arriving after 1 s, as the straight line would allow, is refused.
    let early = vec![vec![(0, 0)], vec![(1, 1)]];
    assert!(check_continuous(&s, Task::Coverage, &options, &early).is_err());
}

#[test]
fn transit_robots_are_seen_where_they_head() {
    // A GNN decides only for the robots that stand; the others keep their course, and in the snapshot
    // they hold the waypoint they are committed to.
    let graph = lattice(6, 6, 3, false);
    let scenario = scenario(graph, 4, 49, 3).unwrap();
    let options = TimeOptions { speed: 1.3, duration: 60.0, decision_hz: 4.0 };
    let spec = ControllerSpec { kind: ControllerKind::Gnn, ..ControllerSpec::default() };
    let mut gnn = build_controller(&spec).unwrap();
    let trace = run_continuous_episode(&scenario, Task::Coverage, options, gnn.as_mut(), 1).unwrap();
    let in_transit = trace.rows.iter().flatten().filter(|(f, t)| f != t).count();
    assert!(in_transit > 0, "edges of about 5 m at 1.3 m/s take several ticks");
    assert!(trace.decisions < trace.rows.len() as u32, "no decision while every robot is in transit");
}
