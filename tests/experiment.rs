//! Experiment suites: the points each suite sweeps, and that a point's figures are reproducible.

use covplan::eval::experiment::{SUITES, run_point, suite_points};

mod common;

#[test]
fn suites_sweep_their_points_and_points_reproduce() {
    let graph = common::grid_graph(14, 14, |_, _| false);
    let points = suite_points("team-size", &graph, 3, 11).unwrap();
    // Two tasks, six team sizes, three controllers.
    assert_eq!(points.len(), 2 * 6 * 3);
    assert!(points.iter().all(|p| p.scenarios.len() == 3));
    let sizes: Vec<f64> =
        points.iter().filter(|p| p.label == "greedy" && p.task.name() == "coverage").map(|p| p.x).collect();
    assert_eq!(sizes, [10.0, 20.0, 30.0, 40.0, 50.0, 100.0]);
    for p in &points {
        assert!(p.scenarios.iter().all(|s| s.robots.len() == p.x as usize));
    }
    // The same seed gives the same scenarios; another seed others.
    let again = suite_points("team-size", &graph, 3, 11).unwrap();
    assert_eq!(points[0].scenarios, again[0].scenarios);
    assert_ne!(points[0].scenarios, suite_points("team-size", &graph, 3, 12).unwrap()[0].scenarios);

    let greedy = points.iter().find(|p| p.label == "greedy-claim" && p.x == 20.0).unwrap();
    let mut episodes = 0;
    let first = run_point("team-size", greedy, || episodes += 1).unwrap();
    assert_eq!(episodes, 3);
    // Everything but the measured decision time reproduces.
    let second = run_point("team-size", greedy, || {}).unwrap();
    assert_eq!((first.mean, first.std, first.sem), (second.mean, second.std, second.sem));
    assert!(first.mean > 0.0 && first.episodes == 3);

    assert!(suite_points("no-such-suite", &graph, 1, 0).is_err());
    for suite in SUITES {
        assert!(!suite_points(suite, &graph, 1, 0).unwrap().is_empty(), "{suite}");
    }
}
