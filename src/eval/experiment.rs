//! Experiment suites: named sweeps of (task, controller, parameter) points, each evaluated on a fixed,
//! seeded set of generated scenarios. The CLI runs them resumably and writes CSV, tables and plots.

use std::path::{Path, PathBuf};

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::runner::{EvalError, Time, evaluate_in};
use super::stats::Summary;
use crate::control::ControllerKind;
use crate::core::Scenario;
use crate::core::continuous::TimeOptions;
use crate::core::graph::WaypointGraph;
use crate::core::map::WindowOptions;
use crate::core::rng::{derive_seed, seeded};
use crate::core::sim::{DEFAULT_SENSING_RADIUS, EpisodeOptions, Task, generate_scenario};
use crate::registry::{ControllerSpec, build_controller};

/// The experiment suites, by their one spelling.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Suite {
    /// The paper's figures 6 and 7: every controller against the receptive field / horizon K.
    ReceptiveField,
    /// Reward against team size on the whole map.
    TeamSize,
    /// Reward against the graph diameter of sub-map windows.
    Diameter,
    /// The team-size sweep on a real street map.
    StreetMap,
    /// Decision time against team size.
    Timing,
    /// The paper's quadrotor demonstration: ten robots on the whole map in continuous time.
    Quadrotor,
}

impl Suite {
    /// Every suite, in the order the docs list them.
    pub const ALL: [Suite; 6] = [
        Self::ReceptiveField,
        Self::TeamSize,
        Self::Diameter,
        Self::StreetMap,
        Self::Timing,
        Self::Quadrotor,
    ];

    /// Its one spelling.
    pub fn name(self) -> &'static str {
        match self {
            Self::ReceptiveField => "receptive-field",
            Self::TeamSize => "team-size",
            Self::Diameter => "diameter",
            Self::StreetMap => "street-map",
            Self::Timing => "timing",
            Self::Quadrotor => "quadrotor",
        }
    }

    /// The suite of that spelling.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.name() == name)
    }
}

/// The receptive fields (and planner horizons) the `receptive-field` suite sweeps: the paper's 3 to 19.
pub const RECEPTIVE_FIELDS: &[u32] = &[3, 5, 7, 9, 11, 13, 15, 17, 19];

/// The two receptive fields the `diameter` suite compares.
pub const DIAMETER_FIELDS: &[u32] = &[7, 19];

/// The graph-diameter bins of the `diameter` suite (hops): a window's diameter counts for the nearest.
pub const DIAMETER_BINS: &[u32] = &[30, 40, 50, 60, 70, 80, 90, 100, 110, 120];

/// Ruin-and-recreate iterations per solve of the `timing` suite's expert: about 0.1 s per step for 4 to
/// 100 robots on this 2-core machine, where its default (20 per interest waypoint) takes seconds.
pub const TIMING_EXPERT_ITERATIONS: u64 = 10_000;

/// The `quadrotor` suite's flight: 1 m/s along every edge (a cautious waypoint-following speed for a small
/// quadrotor; the paper does not state its own), 400 s, decisions at 10 Hz as the original's ROS loop
/// (reference 7, "Quadrotor simulation").
pub const QUADROTOR_TIME: TimeOptions = TimeOptions { speed: 1.0, duration: 400.0, decision_hz: 10.0 };

/// The `quadrotor` suite's team.
pub const QUADROTOR_ROBOTS: usize = 10;

/// Seconds between the points of the `quadrotor` suite's coverage-against-time curves.
pub const QUADROTOR_EVERY: f64 = 20.0;

/// The directory name of a sweep model (`covplan train` run packaged with `covplan package`) for
/// `task`, the linear or non-linear architecture and receptive field `k`, e.g. `coverage-nl-k7`.
pub fn sweep_model_name(task: Task, linear: bool, k: u32) -> String {
    format!("{}-{}-k{k}", task.name(), if linear { "linear" } else { "nl" })
}

/// What the suites run on.
#[derive(Debug, Clone, Copy)]
pub struct SuiteInputs<'a> {
    /// The suite's map: the 5659-waypoint ARL map for `team-size` and `timing`, the 1266-waypoint one for
    /// `diameter` (its windows are drawn from it), the downsampled Paris street map for `street-map`.
    pub graph: &'a WaypointGraph,
    /// `receptive-field`: its fixed scenario set (`arl-sub-4r`); unused by the other suites.
    pub scenarios: &'a [Scenario],
    /// Where the sweep models are (see [`sweep_model_name`]).
    pub models: &'a Path,
}

/// A suite's points, and the sweep models it wanted but did not find (their points are left out).
#[derive(Debug, Clone)]
pub struct SuitePlan {
    /// The points to evaluate, in table order.
    pub points: Vec<PointSpec>,
    /// Model directories that were not there.
    pub missing_models: Vec<PathBuf>,
}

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
    /// How its episodes advance. In continuous time a point is a curve: it gives a result row at every
    /// `curve_every` seconds up to `x` (the duration).
    pub time: Time,
    /// Continuous time: seconds between the rows of its curve.
    pub curve_every: f64,
}

impl PointSpec {
    /// The key that identifies this point in a results file (a curve's: its last row's).
    pub fn key(&self, suite: Suite) -> (String, String, String, String) {
        self.key_at(suite, self.x)
    }

    fn key_at(&self, suite: Suite, x: f64) -> (String, String, String, String) {
        (suite.name().to_string(), self.task.name().to_string(), self.label.clone(), format!("{x}"))
    }

    /// The x of every row the point gives: its own, or a curve's from 0 to the duration.
    pub fn xs(&self) -> Vec<f64> {
        match self.time {
            Time::Discrete => vec![self.x],
            Time::Continuous(_) => {
                let n = (self.x / self.curve_every + 1e-9).floor() as usize;
                let mut xs: Vec<f64> = (0..=n).map(|i| i as f64 * self.curve_every).collect();
                if xs.last().is_some_and(|&l| l < self.x - 1e-9) {
                    xs.push(self.x);
                }
                xs
            }
        }
    }

    /// The keys of every row the point gives.
    pub fn keys(&self, suite: Suite) -> Vec<(String, String, String, String)> {
        self.xs().into_iter().map(|x| self.key_at(suite, x)).collect()
    }
}

impl PointResult {
    /// The key of the point this row belongs to.
    pub fn key(&self) -> (String, String, String, String) {
        (self.suite.clone(), self.task.clone(), self.controller.clone(), format!("{}", self.x))
    }
}

/// Greedy and greedy-claim for `task`, searching `k` hops (None: unlimited).
fn greedy_controllers(task: Task, k: Option<u32>) -> Vec<(String, ControllerSpec)> {
    [ControllerKind::Greedy, ControllerKind::GreedyClaim]
        .into_iter()
        .map(|kind| {
            let spec = ControllerSpec { kind, greedy_radius: k, task, ..ControllerSpec::default() };
            (kind.name().to_string(), spec)
        })
        .collect()
}

/// The controllers every suite compares: greedy, greedy-claim, and the task's non-linear K = 19 GNN.
fn baseline_controllers(task: Task) -> Vec<(String, ControllerSpec)> {
    let mut out = greedy_controllers(task, None);
    // Two threads for the kernel: the large graphs of these suites split well.
    let solver = crate::routing::SolverOptions { threads: 2, ..Default::default() };
    out.push((
        "gnn-nl19".to_string(),
        ControllerSpec {
            kind: ControllerKind::Gnn,
            task,
            solver,
            model: Some(suite_model(task).into()),
            ..ControllerSpec::default()
        },
    ));
    out
}

/// The shipped model the suites run for `task`: the one their committed figures were measured with, named
/// rather than the task's default, so that a new default does not silently change what a rerun reproduces.
fn suite_model(task: Task) -> &'static str {
    match task {
        Task::Coverage => "coverage-nl19",
        Task::Exploration { .. } => "exploration-nl19",
    }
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

const EXPLORATION: Task = Task::Exploration { sensing_radius: DEFAULT_SENSING_RADIUS };

/// The points of `suite` on `inputs`, with `episodes` per point (for `receptive-field`: the first
/// `episodes` of its scenario set) and the scenario seed `seed`.
pub fn suite_points(
    suite: Suite,
    inputs: &SuiteInputs<'_>,
    episodes: usize,
    seed: u64,
) -> Result<SuitePlan, String> {
    let mut plan = SuitePlan { points: Vec::new(), missing_models: Vec::new() };
    match suite {
        Suite::ReceptiveField => receptive_field_points(inputs, episodes, &mut plan),
        Suite::Diameter => diameter_points(inputs, episodes, seed, &mut plan)?,
        Suite::TeamSize | Suite::StreetMap | Suite::Timing => {
            plan.points = map_suite_points(suite, inputs.graph, episodes, seed)?;
        }
        Suite::Quadrotor => plan.points = quadrotor_points(inputs.graph, episodes, seed)?,
    }
    Ok(plan)
}

/// A GNN point on the sweep model `name`, or a missing-model entry when it is not in `models`.
fn sweep_gnn(models: &Path, name: &str, task: Task, plan: &mut SuitePlan) -> Option<ControllerSpec> {
    let dir = models.join(name);
    if !dir.join("model.safetensors").is_file() {
        plan.missing_models.push(dir);
        return None;
    }
    Some(ControllerSpec {
        kind: ControllerKind::Gnn,
        task,
        model: Some(dir.display().to_string()),
        ..ControllerSpec::default()
    })
}

/// The paper's figures 6 and 7: every controller at each receptive field / horizon K, on the fixed
/// sub-map scenarios; at K = 19 also the shipped models (trained longer, with DAgger).
fn receptive_field_points(inputs: &SuiteInputs<'_>, episodes: usize, plan: &mut SuitePlan) {
    let scenarios: Vec<Scenario> = inputs.scenarios.iter().take(episodes).cloned().collect();
    for task in [Task::Coverage, EXPLORATION] {
        for &k in RECEPTIVE_FIELDS {
            let mut controllers = greedy_controllers(task, Some(k));
            controllers.push((
                "expert".to_string(),
                ControllerSpec {
                    kind: ControllerKind::Expert,
                    lookahead: Some(k),
                    task,
                    ..Default::default()
                },
            ));
            for (label, linear) in [("gnn-linear", true), ("gnn-nl", false)] {
                if let Some(spec) = sweep_gnn(inputs.models, &sweep_model_name(task, linear, k), task, plan) {
                    controllers.push((label.to_string(), spec));
                }
            }
            if k == 19 {
                let shipped: &[(&str, &str)] = match task {
                    Task::Coverage => &[
                        ("gnn-nl19-shipped", suite_model(task)),
                        ("gnn-linear19-shipped", "coverage-linear19"),
                    ],
                    Task::Exploration { .. } => &[("gnn-nl19-shipped", suite_model(task))],
                };
                for &(label, model) in shipped {
                    let spec = ControllerSpec {
                        kind: ControllerKind::Gnn,
                        task,
                        model: Some(model.into()),
                        ..Default::default()
                    };
                    controllers.push((label.to_string(), spec));
                }
            }
            for (label, controller) in controllers {
                plan.points.push(PointSpec {
                    task,
                    label,
                    controller,
                    x_name: "K",
                    x: f64::from(k),
                    scenarios: scenarios.clone(),
                    time: Time::Discrete,
                    curve_every: 0.0,
                });
            }
        }
    }
}

/// How many windows the `diameter` suite draws per bin and wanted episode before it settles for fewer.
const DIAMETER_DRAWS_PER_EPISODE: usize = 12;

/// The sub-map scenarios of the `diameter` suite, binned: windows 1/U(1.9, 4.0) of the map wide (the
/// paper's `eval_exp_field.py`, reference 1.4), 4 robots; each bin keeps the first `episodes` windows
/// whose diameter is nearest to it. Bins that drew fewer than a tenth of `episodes` are left out.
pub fn diameter_scenarios(
    graph: &WaypointGraph,
    episodes: usize,
    seed: u64,
) -> Result<Vec<(u32, Vec<Scenario>)>, String> {
    let mut bins: Vec<(u32, Vec<Scenario>)> = DIAMETER_BINS.iter().map(|&d| (d, Vec::new())).collect();
    let draws = episodes * DIAMETER_BINS.len() * DIAMETER_DRAWS_PER_EPISODE;
    for i in 0..draws {
        if bins.iter().all(|(_, s)| s.len() >= episodes) {
            break;
        }
        let episode_seed = derive_seed(seed, i as u64);
        let divisor = seeded(derive_seed(episode_seed, 1)).random_range(1.9..4.0);
        let options = EpisodeOptions {
            // A few hundred draws, not ten thousand: a divisor whose windows are too sparse is redrawn.
            window: Some(WindowOptions { divisor, max_attempts: 300, ..WindowOptions::default() }),
            ..EpisodeOptions::default()
        };
        let name = format!("diameter-{i:05}");
        let scenario = match generate_scenario(graph, &options, episode_seed, name, "diameter".into()) {
            Ok(s) => s,
            // A small window of a sparse map may find no 200 connected waypoints: draw another.
            Err(crate::core::CoreError::Sampling(_)) => continue,
            Err(e) => return Err(e.to_string()),
        };
        let diameter = scenario.graph().diameter();
        // Within half a bin width (the lower bin on a tie), so the end bins do not collect the tails.
        if let Some((_, bin)) = bins.iter_mut().find(|(d, _)| d.abs_diff(diameter) <= 5)
            && bin.len() < episodes
        {
            bin.push(scenario);
        }
    }
    bins.retain(|(_, s)| s.len() * 10 >= episodes.max(1));
    Ok(bins)
}

/// The paper's figure 10: reward against the sub-map's diameter, for the GNN at two receptive fields
/// (the sweep models, and the shipped K = 19 model) and the greedy baselines.
fn diameter_points(
    inputs: &SuiteInputs<'_>,
    episodes: usize,
    seed: u64,
    plan: &mut SuitePlan,
) -> Result<(), String> {
    let bins = diameter_scenarios(inputs.graph, episodes, seed)?;
    for task in [Task::Coverage, EXPLORATION] {
        let mut controllers = greedy_controllers(task, None);
        for &k in DIAMETER_FIELDS {
            if let Some(spec) = sweep_gnn(inputs.models, &sweep_model_name(task, false, k), task, plan) {
                controllers.push((format!("gnn-nl-k{k}"), spec));
            }
        }
        controllers.push((
            "gnn-nl19-shipped".to_string(),
            ControllerSpec {
                kind: ControllerKind::Gnn,
                task,
                model: Some(suite_model(task).into()),
                ..ControllerSpec::default()
            },
        ));
        for (diameter, scenarios) in &bins {
            for (label, controller) in &controllers {
                plan.points.push(PointSpec {
                    task,
                    label: label.clone(),
                    controller: controller.clone(),
                    x_name: "diameter",
                    x: f64::from(*diameter),
                    scenarios: scenarios.clone(),
                    time: Time::Discrete,
                    curve_every: 0.0,
                });
            }
        }
    }
    Ok(())
}

/// The suites on one map with generated scenarios: `team-size`, `street-map` and `timing`.
fn map_suite_points(
    suite: Suite,
    graph: &WaypointGraph,
    episodes: usize,
    seed: u64,
) -> Result<Vec<PointSpec>, String> {
    let (sizes, tasks): (&[usize], &[Task]) = match suite {
        Suite::TeamSize => (&[10, 20, 30, 40, 50, 100], &[Task::Coverage, EXPLORATION]),
        Suite::StreetMap => (&[10, 20, 30, 40, 50], &[Task::Coverage, EXPLORATION]),
        Suite::Timing => (&[4, 10, 30, 100], &[Task::Coverage]),
        other => return Err(format!("suite {} has no map points", other.name())),
    };
    let mut points = Vec::new();
    for &task in tasks {
        for &robots in sizes {
            let scenarios =
                scenarios_on(graph, robots, episodes, seed, suite.name()).map_err(|e| e.to_string())?;
            for (label, controller) in baseline_controllers(task) {
                points.push(PointSpec {
                    task,
                    label,
                    controller,
                    x_name: "robots",
                    x: robots as f64,
                    scenarios: scenarios.clone(),
                    time: Time::Discrete,
                    curve_every: 0.0,
                });
            }
            if suite == Suite::Timing {
                // The receding-horizon expert, bounded per solve so the suite finishes. The bound is an
                // iteration count, not a time limit, so its plans (and the suite's figures) do not depend
                // on the machine's speed; its reward is a lower bound on what the unbounded expert reaches.
                let expert = ControllerSpec {
                    kind: ControllerKind::Expert,
                    task,
                    solver: crate::routing::SolverOptions {
                        max_iterations: Some(TIMING_EXPERT_ITERATIONS),
                        ..Default::default()
                    },
                    ..ControllerSpec::default()
                };
                points.push(PointSpec {
                    task,
                    label: format!("expert-{}k-it", TIMING_EXPERT_ITERATIONS / 1000),
                    controller: expert,
                    x_name: "robots",
                    x: robots as f64,
                    scenarios: scenarios.iter().take(episodes.min(2)).cloned().collect(),
                    time: Time::Discrete,
                    curve_every: 0.0,
                });
            }
        }
    }
    Ok(points)
}

/// The paper's quadrotor demonstration in continuous time ([`QUADROTOR_TIME`]): ten robots from nearby
/// starts on the whole map (the 1266-waypoint one, half its waypoints of interest), coverage, greedy,
/// greedy-claim, the shipped GNN and the receding-horizon expert, each a curve of the reward against time.
fn quadrotor_points(graph: &WaypointGraph, episodes: usize, seed: u64) -> Result<Vec<PointSpec>, String> {
    let task = Task::Coverage;
    let scenarios = scenarios_on(graph, QUADROTOR_ROBOTS, episodes, seed, Suite::Quadrotor.name())
        .map_err(|e| e.to_string())?;
    let mut controllers = baseline_controllers(task);
    controllers.push((
        "expert".to_string(),
        ControllerSpec { kind: ControllerKind::Expert, task, ..ControllerSpec::default() },
    ));
    Ok(controllers
        .into_iter()
        .map(|(label, controller)| PointSpec {
            task,
            label,
            controller,
            x_name: "seconds",
            x: QUADROTOR_TIME.duration,
            scenarios: scenarios.clone(),
            time: Time::Continuous(QUADROTOR_TIME),
            curve_every: QUADROTOR_EVERY,
        })
        .collect())
}

/// Evaluates one point, giving a row per x of [`PointSpec::xs`]; `on_episode` is called after each
/// episode (progress).
pub fn run_point(
    suite: Suite,
    point: &PointSpec,
    mut on_episode: impl FnMut(),
) -> Result<Vec<PointResult>, EvalError> {
    let mut controller = build_controller(&point.controller).map_err(|reason| {
        EvalError::Control(crate::control::ControlError::Internal { controller: point.label.clone(), reason })
    })?;
    let report =
        evaluate_in(&point.scenarios, point.task, point.time, controller.as_mut(), 0, |_, _| on_episode())?;
    let decision_ms = report.mean_decision_ms();
    let row = |x: f64, summary: Summary| PointResult {
        suite: suite.name().to_string(),
        task: point.task.name().to_string(),
        controller: point.label.clone(),
        x_name: point.x_name.to_string(),
        x,
        episodes: report.episodes,
        mean: summary.mean,
        std: summary.std,
        sem: summary.sem,
        decision_ms,
    };
    Ok(match point.time {
        Time::Discrete => {
            vec![row(
                point.x,
                Summary { n: report.episodes, mean: report.mean, std: report.std, sem: report.sem },
            )]
        }
        Time::Continuous(options) => point
            .xs()
            .into_iter()
            .map(|x| {
                // An episode that ended early (nothing left) keeps its final reward.
                let tick = (x * options.decision_hz + 1e-9).floor() as usize;
                let at: Vec<f64> = report
                    .details
                    .iter()
                    .map(|d| f64::from(d.curve.get(tick).or(d.curve.last()).copied().unwrap_or(0)))
                    .collect();
                row(x, Summary::of(&at))
            })
            .collect(),
    })
}
