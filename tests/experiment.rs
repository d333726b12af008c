//! Experiment suites: the points each suite sweeps, and that a point's figures are reproducible.

use std::path::Path;

use covplan::core::Task;
use covplan::eval::experiment::{
    DIAMETER_BINS, RECEPTIVE_FIELDS, Suite, SuiteInputs, diameter_scenarios, run_point, suite_points,
    sweep_model_name,
};

mod common;

fn on_map(graph: &covplan::core::graph::WaypointGraph) -> SuiteInputs<'_> {
    SuiteInputs { graph, scenarios: &[], models: Path::new("no-such-models-dir") }
}

#[test]
fn suites_sweep_their_points_and_points_reproduce() {
    let graph = common::grid_graph(14, 14, |_, _| false);
    let points = |seed| suite_points(Suite::TeamSize, &on_map(&graph), 3, seed).unwrap().points;
    let points_11 = points(11);
    let points = &points_11;
    // Two tasks, six team sizes, three controllers.
    assert_eq!(points.len(), 2 * 6 * 3);
    assert!(points.iter().all(|p| p.scenarios.len() == 3));
    let sizes: Vec<f64> =
        points.iter().filter(|p| p.label == "greedy" && p.task.name() == "coverage").map(|p| p.x).collect();
    assert_eq!(sizes, [10.0, 20.0, 30.0, 40.0, 50.0, 100.0]);
    for p in points {
        assert!(p.scenarios.iter().all(|s| s.robots().len() == p.x as usize));
    }
    // The same seed gives the same scenarios; another seed others.
    let again = suite_points(Suite::TeamSize, &on_map(&graph), 3, 11).unwrap().points;
    assert_eq!(points[0].scenarios, again[0].scenarios);
    assert_ne!(
        points[0].scenarios,
        suite_points(Suite::TeamSize, &on_map(&graph), 3, 12).unwrap().points[0].scenarios
    );

    let greedy = points.iter().find(|p| p.label == "greedy-claim" && p.x == 20.0).unwrap();
    let mut episodes = 0;
    let first = run_point(Suite::TeamSize, greedy, || episodes += 1).unwrap();
    assert_eq!(episodes, 3);
    assert_eq!(first.len(), 1, "a lock-step point is one row");
    let first = &first[0];
    // Everything but the measured decision time reproduces.
    let second = &run_point(Suite::TeamSize, greedy, || {}).unwrap()[0];
    assert_eq!((first.mean, first.std, first.sem), (second.mean, second.std, second.sem));
    assert!(first.mean > 0.0 && first.episodes == 3);

    assert!(Suite::parse("no-such-suite").is_none());
    for name in ["team-size", "street-map", "timing", "quadrotor"] {
        let suite = Suite::parse(name).unwrap();
        assert_eq!(suite.name(), name);
        assert!(!suite_points(suite, &on_map(&graph), 1, 0).unwrap().points.is_empty(), "{name}");
    }
}

#[test]
fn the_quadrotor_suite_gives_a_curve_per_controller() {
    let graph = common::grid_graph(20, 20, |_, _| false);
    let points = suite_points(Suite::Quadrotor, &on_map(&graph), 2, 5).unwrap().points;
    let labels: Vec<&str> = points.iter().map(|p| p.label.as_str()).collect();
    assert_eq!(labels, ["greedy", "greedy-claim", "gnn-nl19", "expert"]);
    assert!(points.iter().all(|p| p.scenarios.iter().all(|s| s.robots().len() == 10)));
    let greedy = &points[0];
    assert!(matches!(greedy.time, covplan::eval::Time::Continuous(_)));
    let rows = run_point(Suite::Quadrotor, greedy, || {}).unwrap();
    let xs: Vec<f64> = rows.iter().map(|r| r.x).collect();
    assert_eq!(xs, greedy.xs());
    assert_eq!((xs.first(), xs.last(), xs.len()), (Some(&0.0), Some(&400.0), 21));
    assert_eq!(rows[0].mean, 0.0);
    assert!(rows.windows(2).all(|w| w[0].mean <= w[1].mean), "coverage only grows");
    assert!(rows.last().unwrap().mean > 0.0);
    // The curve's last row is the point's key, which the CLI resumes by.
    assert_eq!(rows.last().unwrap().key(), greedy.key(Suite::Quadrotor));
}

#[test]
fn receptive_field_sweeps_every_k_and_reports_the_sweep_models_it_lacks() {
    let scenarios = common::bench_scenarios("arl-sub-4r", 3);
    let graph = common::grid_graph(4, 4, |_, _| false);
    // A models directory holding one sweep model: the shipped K = 19 coverage model, under its sweep name.
    let models = std::env::temp_dir().join(format!("covplan-rf-models-{}", std::process::id()));
    let dir = models.join(sweep_model_name(Task::Coverage, false, 19));
    std::fs::create_dir_all(&dir).unwrap();
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/coverage-nl19");
    for file in ["config.json", "model.safetensors"] {
        std::fs::copy(shipped.join(file), dir.join(file)).unwrap();
    }
    let inputs = SuiteInputs { graph: &graph, scenarios: &scenarios, models: &models };
    let plan = suite_points(Suite::ReceptiveField, &inputs, 1, 0).unwrap();
    // Every other sweep model (2 architectures x 9 K x 2 tasks, less the one present) is reported missing.
    assert_eq!(plan.missing_models.len(), 2 * RECEPTIVE_FIELDS.len() * 2 - 1);
    assert!(!plan.missing_models.contains(&dir));
    assert!(plan.points.iter().all(|p| p.scenarios.len() == 1 && p.scenarios[..] == scenarios[..1]));
    for task in ["coverage", "exploration"] {
        for label in ["greedy", "greedy-claim", "expert"] {
            let ks: Vec<u32> = plan
                .points
                .iter()
                .filter(|p| p.task.name() == task && p.label == label)
                .map(|p| p.controller.greedy_radius.or(p.controller.lookahead).unwrap())
                .collect();
            assert_eq!(ks, RECEPTIVE_FIELDS, "{task} {label}");
        }
    }
    let gnn: Vec<_> = plan.points.iter().filter(|p| p.label == "gnn-nl").collect();
    assert_eq!(gnn.len(), 1);
    assert_eq!((gnn[0].task.name(), gnn[0].x), ("coverage", 19.0));
    // The shipped models join at K = 19 only.
    let shipped: Vec<_> = plan.points.iter().filter(|p| p.label.ends_with("-shipped")).map(|p| p.x).collect();
    assert_eq!(shipped, [19.0, 19.0, 19.0]);

    // The sweep model runs, and it is the shipped model's policy under another name.
    let sweep = &run_point(Suite::ReceptiveField, gnn[0], || {}).unwrap()[0];
    let same =
        plan.points.iter().find(|p| p.label == "gnn-nl19-shipped" && p.task.name() == "coverage").unwrap();
    assert_eq!(sweep.mean, run_point(Suite::ReceptiveField, same, || {}).unwrap()[0].mean);
    std::fs::remove_dir_all(&models).unwrap();
}

#[test]
fn diameter_bins_hold_windows_of_their_diameter_and_reproduce() {
    // A 40 x 40 grid: windows 1/1.9 to 1/4 of its side, of at least 200 waypoints, span diameters 28 to 40.
    let graph = common::grid_graph(40, 40, |_, _| false);
    let bins = diameter_scenarios(&graph, 2, 3).unwrap();
    assert!(!bins.is_empty());
    for (diameter, scenarios) in &bins {
        assert!(DIAMETER_BINS.contains(diameter));
        assert!(!scenarios.is_empty() && scenarios.len() <= 2);
        for s in scenarios {
            assert!(
                s.graph().diameter().abs_diff(*diameter) <= 5,
                "{} in bin {diameter}",
                s.graph().diameter()
            );
            assert!(s.graph().len() >= 200 && s.robots().len() == 4);
        }
    }
    assert_eq!(bins.iter().map(|(d, _)| *d).collect::<Vec<_>>(), [30, 40]);
    assert_eq!(bins, diameter_scenarios(&graph, 2, 3).unwrap());
    assert_ne!(bins, diameter_scenarios(&graph, 2, 4).unwrap());

    let plan = suite_points(Suite::Diameter, &on_map(&graph), 2, 3).unwrap();
    // No sweep models here: greedy, greedy-claim and the shipped model per bin and task.
    assert_eq!(plan.missing_models.len(), 4);
    assert_eq!(plan.points.len(), 2 * bins.len() * 3);
}
