//! The expert planner: valid plans on random graphs, determinism, budgets, cancellation, bad input, and its
//! quality against the baselines on the benchmark scenarios (deterministic iteration budgets, no timing).

use std::sync::Mutex;
use std::time::Duration;

use covplan::clock::Deadline;
use covplan::control::Greedy;
use covplan::core::sim::{EpisodeOptions, generate_scenario};
use covplan::core::{RobotState, Scenario, Simulator, Snapshot, Task, WaypointState};
use covplan::eval::{check_episode, check_plan, check_timed_plan, run_episode};
use covplan::routing::{
    CancelToken, OpenLoopExpert, RecedingHorizonExpert, SolveStatus, SolverOptions, TimeBudget, Unlimited,
    solve, solve_timed,
};
use proptest::prelude::*;

mod common;
use common::{bench_scenarios, grid_graph};

fn snapshot_of(scenario: &Scenario) -> Snapshot {
    Simulator::new(scenario, Task::Coverage).unwrap().snapshot()
}

fn options(seed: u64, threads: usize, iterations: u64) -> SolverOptions {
    SolverOptions { seed, threads, max_iterations: Some(iterations), until_stopped: false }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// Every plan is valid for the checker, within the horizon, and its coverage is what the checker counts.
    #[test]
    fn plans_are_valid(w in 2u32..10, h in 2u32..10, robots in 1usize..6, horizon in 1u32..25, seed in any::<u64>(), cut_mod in 3u32..9) {
        let graph = grid_graph(w, h, |a, b| (a * 7 + b * 13) % cut_mod == 0);
        let opts = EpisodeOptions { robots, horizon, ..EpisodeOptions::default() };
        let Ok(scenario) = generate_scenario(&graph, &opts, seed, "p".into(), "prop".into()) else { return Ok(()) };
        let snapshot = snapshot_of(&scenario);
        for threads in [1, 2] {
            let plan = solve(&snapshot, horizon, &options(seed, threads, 300), &Unlimited, &|_| {}).unwrap();
            prop_assert_eq!(plan.status, SolveStatus::Completed);
            let covered = check_plan(&snapshot, horizon, &plan.walks).unwrap();
            prop_assert_eq!(covered, plan.covered);
            prop_assert!(plan.covered <= plan.upper_bound);
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, ..ProptestConfig::default() })]

    /// A plan by time fits the duration along the edges' lengths (metric or Euclidean), for the checker,
    /// and covers what it says.
    #[test]
    fn timed_plans_fit_their_duration(
        w in 2u32..9, h in 2u32..9, robots in 1usize..5, seconds in 1.0f64..120.0, speed in 0.2f64..6.0,
        seed in any::<u64>(), metric in any::<bool>(),
    ) {
        let plain = grid_graph(w, h, |a, b| (a * 7 + b * 13) % 5 == 0);
        let graph = if metric {
            let edges: Vec<(u32, u32)> = plain.edges().collect();
            let lengths: Vec<f64> = edges.iter().enumerate().map(|(i, _)| 0.5 + ((seed >> (i % 40)) % 17) as f64).collect();
            covplan::core::graph::WaypointGraph::with_lengths(plain.positions().to_vec(), &edges, &lengths).unwrap()
        } else {
            plain
        };
        let opts = EpisodeOptions { robots, ..EpisodeOptions::default() };
        let Ok(scenario) = generate_scenario(&graph, &opts, seed, "t".into(), "prop".into()) else { return Ok(()) };
        let snapshot = snapshot_of(&scenario);
        let budget = TimeBudget { seconds, speed };
        let plan = solve_timed(&snapshot, budget, &options(seed, 1, 300), &Unlimited, &|_| {}).unwrap();
        let covered = check_timed_plan(&snapshot, seconds, speed, &plan.walks).unwrap();
        prop_assert_eq!(covered, plan.covered);
        prop_assert!(plan.covered <= plan.upper_bound);
    }
}

#[test]
fn a_plan_by_time_takes_the_quick_way() {
    // From waypoint 0, interest at 1 (a 100 m edge) and at 2 and 3 (two 5 m edges the other way). In one
    // move the hop plan takes either; in 20 s at 1 m/s only the short side fits, and both of its waypoints.
    let positions = vec![[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [-2.0, 0.0]];
    let graph = covplan::core::graph::WaypointGraph::with_lengths(
        positions,
        &[(0, 1), (0, 2), (2, 3)],
        &[100.0, 5.0, 5.0],
    )
    .unwrap();
    let snapshot = Snapshot::from_parts(
        vec![0, 1, 2, 3],
        std::sync::Arc::new(graph),
        vec![false, true, true, true],
        vec![false; 4],
        vec![7],
        vec![0],
    )
    .unwrap();
    let plan = solve_timed(
        &snapshot,
        TimeBudget { seconds: 20.0, speed: 1.0 },
        &options(1, 1, 200),
        &Unlimited,
        &|_| {},
    )
    .unwrap();
    assert_eq!(plan.walks, vec![vec![0, 2, 3]]);
    assert_eq!(plan.covered, 2);
    // 105 s reach the far one or the near two, not all three: that takes 5 + 5 + 5 + 5 + 100 = 120 s.
    let plan = solve_timed(
        &snapshot,
        TimeBudget { seconds: 105.0, speed: 1.0 },
        &options(1, 1, 200),
        &Unlimited,
        &|_| {},
    )
    .unwrap();
    assert_eq!(plan.covered, 2);
    check_timed_plan(&snapshot, 105.0, 1.0, &plan.walks).unwrap();
    let plan = solve_timed(
        &snapshot,
        TimeBudget { seconds: 121.0, speed: 1.0 },
        &options(1, 1, 200),
        &Unlimited,
        &|_| {},
    )
    .unwrap();
    assert_eq!(plan.covered, 3);
    assert_eq!(
        check_timed_plan(&snapshot, 100.0, 1.0, &plan.walks).unwrap_err().robot,
        0,
        "too long for 100 s"
    );
    for (budget, field) in [
        (TimeBudget { seconds: 0.0, speed: 1.0 }, "duration_s"),
        (TimeBudget { seconds: 10.0, speed: f64::NAN }, "speed"),
    ] {
        let e =
            solve_timed(&snapshot, budget, &options(1, 1, 10), &Unlimited, &|_| {}).unwrap_err().to_string();
        assert!(e.contains(field), "{e}");
    }
}

#[test]
fn same_seed_and_threads_give_the_same_plan() {
    for scenario in bench_scenarios("arl-sub-4r", 3).iter().chain(&bench_scenarios("arl-full-10r", 1)) {
        let snapshot = snapshot_of(scenario);
        for threads in [1, 2] {
            let a = solve(&snapshot, scenario.horizon(), &options(7, threads, 1500), &Unlimited, &|_| {})
                .unwrap();
            let b = solve(&snapshot, scenario.horizon(), &options(7, threads, 1500), &Unlimited, &|_| {})
                .unwrap();
            assert_eq!(a, b, "{} with {threads} threads", scenario.name());
        }
    }
}

#[test]
fn plans_beat_greedy_and_the_reference_on_benchmark_scenarios() {
    // A fixed iteration budget makes this deterministic; the solve-time figures live in `covplan plan`.
    let scenarios = bench_scenarios("arl-sub-4r", 20);
    let mut planned = 0;
    let mut executed = 0;
    let mut greedy = 0;
    for (i, scenario) in scenarios.iter().enumerate() {
        let snapshot = snapshot_of(scenario);
        let plan = solve(&snapshot, scenario.horizon(), &options(1, 1, 1000), &Unlimited, &|_| {}).unwrap();
        planned += check_plan(&snapshot, scenario.horizon(), &plan.walks).unwrap();
        let mut expert = OpenLoopExpert::new(options(1, 1, 1000));
        let trace = run_episode(scenario, Task::Coverage, &mut expert, i as u64).unwrap();
        executed += check_episode(scenario, Task::Coverage, &trace.trajectory).unwrap().reward as usize;
        greedy += run_episode(scenario, Task::Coverage, &mut Greedy::new(None), 0).unwrap().simulated_reward
            as usize;
    }
    let n = scenarios.len() as f64;
    let (planned, executed, greedy) = (planned as f64 / n, executed as f64 / n, greedy as f64 / n);
    // OR-Tools planned 91.02 and executed 90.97 on the whole set (shared/bench/README.md).
    assert!(planned >= 91.0, "planned {planned}");
    assert!(executed >= 90.0, "executed {executed}");
    assert!(executed > greedy + 10.0, "executed {executed}, greedy {greedy}");
}

#[test]
fn receding_horizon_expert_runs_and_is_checked() {
    let scenario = &bench_scenarios("arl-sub-4r", 1)[0];
    let mut expert = RecedingHorizonExpert::new(5, options(3, 1, 200));
    for task in [Task::Coverage, Task::exploration()] {
        let trace = run_episode(scenario, task, &mut expert, 0).unwrap();
        let checked = check_episode(scenario, task, &trace.trajectory).unwrap();
        assert_eq!(checked.reward, trace.simulated_reward);
        assert!(checked.reward > 30, "{task:?}: {}", checked.reward);
    }
}

#[test]
fn budgets_and_cancellation_return_valid_plans() {
    let scenario = &bench_scenarios("arl-full-10r", 1)[0];
    let snapshot = snapshot_of(scenario);
    let huge = options(0, 2, u64::MAX);

    let token = CancelToken::new();
    token.cancel();
    let plan = solve(&snapshot, 49, &huge, &token, &|_| {}).unwrap();
    assert_eq!(plan.status, SolveStatus::Cancelled);
    check_plan(&snapshot, 49, &plan.walks).unwrap();

    let deadline = Deadline::new(Some(Duration::from_millis(50)));
    let plan = solve(&snapshot, 49, &huge, &deadline, &|_| {}).unwrap();
    // How far the search got depends on the machine; the plan must be valid whatever it holds.
    assert_eq!(plan.status, SolveStatus::TimeLimit);
    assert_eq!(check_plan(&snapshot, 49, &plan.walks).unwrap(), plan.covered);

    // Cancelled from another thread while the search runs.
    let token = CancelToken::new();
    let plan = std::thread::scope(|s| {
        let t = token.clone();
        s.spawn(move || {
            std::thread::sleep(Duration::from_millis(30));
            t.cancel();
        });
        solve(&snapshot, 49, &huge, &token, &|_| {}).unwrap()
    });
    assert_eq!(plan.status, SolveStatus::Cancelled);
    assert_eq!(check_plan(&snapshot, 49, &plan.walks).unwrap(), plan.covered);
}

#[test]
fn progress_reports_improvements() {
    let scenario = &bench_scenarios("arl-sub-4r", 1)[0];
    let snapshot = snapshot_of(scenario);
    let seen = Mutex::new(Vec::new());
    let plan =
        solve(&snapshot, 49, &options(0, 1, 800), &Unlimited, &|p| seen.lock().unwrap().push(p.best_stops))
            .unwrap();
    let seen = seen.into_inner().unwrap();
    assert!(!seen.is_empty());
    assert!(seen.windows(2).all(|w| w[0] < w[1]), "{seen:?}");
    assert!(plan.covered >= *seen.last().unwrap());
}

fn tiny_snapshot(interest: &[u64], robots: &[(u64, u64)], edges: &[(u64, u64)]) -> Snapshot {
    let waypoints: Vec<WaypointState> = (0..6)
        .map(|id| WaypointState {
            id,
            position: [id as f64 * 5.0, 0.0],
            interest: interest.contains(&id),
            frontier: false,
        })
        .collect();
    let robots: Vec<RobotState> = robots.iter().map(|&(id, waypoint)| RobotState::at(id, waypoint)).collect();
    Snapshot::new(&waypoints, edges, &robots).unwrap()
}

#[test]
fn bad_and_degenerate_input() {
    let line = [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5)];
    let snap = tiny_snapshot(&[5], &[(1, 0)], &line);
    let err = solve(&snap, 0, &SolverOptions::default(), &Unlimited, &|_| {}).unwrap_err();
    assert!(err.to_string().contains("horizon"), "{err}");
    let err = solve(&snap, 20_000, &SolverOptions::default(), &Unlimited, &|_| {}).unwrap_err();
    assert!(err.to_string().contains("horizon"), "{err}");
    let err = solve(&snap, 3, &SolverOptions { threads: 0, ..SolverOptions::default() }, &Unlimited, &|_| {})
        .unwrap_err();
    assert!(err.to_string().contains("threads"), "{err}");

    // No interest: everyone stays, status completed.
    let none = tiny_snapshot(&[], &[(1, 0), (2, 3)], &line);
    let plan = solve(&none, 5, &SolverOptions::default(), &Unlimited, &|_| {}).unwrap();
    assert_eq!(plan.walks, vec![vec![0], vec![3]]);
    assert_eq!((plan.covered, plan.upper_bound, plan.status), (0, 0, SolveStatus::Completed));

    // Disconnected graph: each robot plans within its own component; unreachable interest stays uncovered.
    let split = tiny_snapshot(&[2, 4, 5], &[(1, 0)], &[(0, 1), (1, 2), (3, 4), (4, 5)]);
    let plan = solve(&split, 10, &SolverOptions::default(), &Unlimited, &|_| {}).unwrap();
    assert_eq!(plan.walks, vec![vec![0, 1, 2]]);
    assert_eq!(plan.covered, 1);

    // A robot standing on an interest waypoint covers it; a horizon too short for the rest.
    let on = tiny_snapshot(&[0, 5], &[(9, 0)], &line);
    let plan = solve(&on, 2, &SolverOptions::default(), &Unlimited, &|_| {}).unwrap();
    assert_eq!(plan.covered, 1);
    assert_eq!(check_plan(&on, 2, &plan.walks).unwrap(), 1);

    // Robots on unknown or shared waypoints and empty teams are rejected when the snapshot is built.
    let wps = [WaypointState { id: 0, position: [0.0, 0.0], interest: true, frontier: false }];
    assert!(Snapshot::new(&wps, &[], &[RobotState::at(0, 7)]).is_err());
    assert!(Snapshot::new(&wps, &[], &[]).is_err());

    // The plan checker rejects broken walks.
    assert!(check_plan(&snap, 3, &[vec![0, 2]]).unwrap_err().to_string().contains("not an edge"));
    assert!(check_plan(&snap, 1, &[vec![0, 1, 2]]).unwrap_err().to_string().contains("horizon"));
    assert!(check_plan(&snap, 3, &[vec![1]]).unwrap_err().to_string().contains("starts at"));
}
