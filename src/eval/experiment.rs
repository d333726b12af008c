//! Experiment suites: named sweeps of (task, controller, parameter) points, each evaluated on a fixed,
//! seeded set of generated scenarios. The CLI runs them resumably and writes CSV, tables and plots.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::controllers::{ControllerSpec, build_controller};
use super::runner::{EvalError, evaluate};
use crate::core::Scenario;
use crate::core::graph::WaypointGraph;
use crate::core::rng::derive_seed;
use crate::core::sim::{EpisodeOptions, Task, generate_scenario};

/// Suites [`suite_points`] knows.
pub const SUITES: &[&str] = &["team-size", "street-map", "timing"];

/// One evaluated point of a suite (a CSV row).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointResult {
    /// The suite.
    pub suite: String,
    /// `coverage` or `exploration`.
    pub task: String,
    /// The controller as the suite names it, e.g. `gnn-nl19`.
    pub controller: String,
    /// What the sweep varies (`robots`, `waypoints`).
    pub x_name: String,
    /// Its value at this point.
    pub x: f64,
    /// Episodes run.
    pub episodes: usize,
    /// Mean checked reward.
    pub mean: f64,
    /// Sample standard deviation.
    pub std: f64,
    /// Standard error of the mean.
    pub sem: f64,
    /// Mean controller time per step in milliseconds.
    pub decision_ms: f64,
}

/// One point to evaluate.
#[derive(Debug, Clone)]
pub struct PointSpec {
    /// The task.
    pub task: Task,
    /// The suite's label of the controller.
    pub label: String,
    /// What builds the controller.
    pub controller: ControllerSpec,
    /// What the sweep varies and its value.
    pub x_name: &'static str,
    /// Its value.
    pub x: f64,
    /// The scenarios, generated from fixed seeds.
    pub scenarios: Vec<Scenario>,
}

impl PointSpec {
    /// The key that identifies this point in a results file.
    pub fn key(&self, suite: &str) -> (String, String, String, String) {
        (suite.to_string(), self.task.name().to_string(), self.label.clone(), format!("{}", self.x))
    }
}

impl PointResult {
    /// The key of the point this row belongs to.
    pub fn key(&self) -> (String, String, String, String) {
        (self.suite.clone(), self.task.clone(), self.controller.clone(), format!("{}", self.x))
    }
}

/// The controllers every suite compares: greedy, greedy-claim, and the task's non-linear K = 19 GNN.
fn baseline_controllers(task: Task) -> Vec<(String, ControllerSpec)> {
    let mut out = vec![
        ("greedy".to_string(), ControllerSpec { name: "greedy".into(), task, ..ControllerSpec::default() }),
        (
            "greedy-claim".to_string(),
            ControllerSpec { name: "greedy-claim".into(), task, ..ControllerSpec::default() },
        ),
    ];
    // Two threads for the kernel: the large graphs of these suites split well.
    let solver = crate::routing::SolverOptions { threads: 2, ..Default::default() };
    out.push((
        "gnn-nl19".to_string(),
        ControllerSpec { name: "gnn".into(), task, solver, ..ControllerSpec::default() },
    ));
    out
}

fn scenarios_on(
    graph: &WaypointGraph,
    robots: usize,
    episodes: usize,
    seed: u64,
    label: &str,
) -> Result<Vec<Scenario>, EvalError> {
    let options = EpisodeOptions { robots, ..EpisodeOptions::default() };
    (0..episodes)
        .map(|i| {
            let name = format!("{label}-{robots}r-{i:03}");
            generate_scenario(
                graph,
                &options,
                derive_seed(seed, (robots * 100_000 + i) as u64),
                name,
                label.into(),
            )
            .map_err(|source| EvalError::Sim { episode: label.to_string(), source })
        })
        .collect()
}

/// The points of `suite` on its map (`graph`: the 5659-waypoint ARL map for `team-size` and `timing`, the
/// downsampled Paris street map for `street-map`), with `episodes` per point and the scenario seed `seed`.
pub fn suite_points(
    suite: &str,
    graph: &WaypointGraph,
    episodes: usize,
    seed: u64,
) -> Result<Vec<PointSpec>, String> {
    let (sizes, tasks): (&[usize], &[Task]) = match suite {
        "team-size" => {
            (&[10, 20, 30, 40, 50, 100], &[Task::Coverage, Task::Exploration { sensing_radius: 22.0 }])
        }
        "street-map" => {
            (&[10, 20, 30, 40, 50], &[Task::Coverage, Task::Exploration { sensing_radius: 22.0 }])
        }
        "timing" => (&[4, 10, 30, 100], &[Task::Coverage]),
        other => return Err(format!("unknown suite `{other}` (known: {})", SUITES.join(", "))),
    };
    let mut points = Vec::new();
    for &task in tasks {
        for &robots in sizes {
            let scenarios = scenarios_on(graph, robots, episodes, seed, suite).map_err(|e| e.to_string())?;
            for (label, controller) in baseline_controllers(task) {
                points.push(PointSpec {
                    task,
                    label,
                    controller,
                    x_name: "robots",
                    x: robots as f64,
                    scenarios: scenarios.clone(),
                });
            }
            if suite == "timing" {
                // The receding-horizon expert, bounded per solve so the suite finishes; its reward is then a
                // lower bound on what the unbounded expert reaches.
                let expert = ControllerSpec {
                    name: "expert".into(),
                    task,
                    time_limit: Some(Duration::from_millis(500)),
                    ..ControllerSpec::default()
                };
                points.push(PointSpec {
                    task,
                    label: "expert-0.5s".into(),
                    controller: expert,
                    x_name: "robots",
                    x: robots as f64,
                    scenarios: scenarios.iter().take(episodes.min(2)).cloned().collect(),
                });
            }
        }
    }
    Ok(points)
}

/// Evaluates one point; `on_episode` is called after each episode (progress).
pub fn run_point(
    suite: &str,
    point: &PointSpec,
    mut on_episode: impl FnMut(),
) -> Result<PointResult, EvalError> {
    let mut controller = build_controller(&point.controller).map_err(|reason| {
        EvalError::Control(crate::control::ControlError::Internal { controller: point.label.clone(), reason })
    })?;
    let report = evaluate(&point.scenarios, point.task, controller.as_mut(), 0, |_, _| on_episode())?;
    let decision_ms =
        report.details.iter().map(|d| d.decision_ms_per_step).sum::<f64>() / report.episodes.max(1) as f64;
    Ok(PointResult {
        suite: suite.to_string(),
        task: point.task.name().to_string(),
        controller: point.label.clone(),
        x_name: point.x_name.to_string(),
        x: point.x,
        episodes: report.episodes,
        mean: report.mean,
        std: report.std,
        sem: report.sem,
        decision_ms,
    })
}
