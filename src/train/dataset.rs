//! Expert demonstration datasets: one JSON line per episode (the scenario, the task, the expert's requested
//! waypoint for every robot at every step, and the moves made when another controller drove, as in
//! DAgger). Snapshots are not stored: replaying the simulator with the moves made rebuilds them exactly,
//! so the files stay small and cannot disagree with the simulator.

use serde::{Deserialize, Serialize};

use crate::control::Controller;
use crate::core::error::CoreError;
use crate::core::scenario::{Scenario, parse_scenarios, scenario_to_json_line};
use crate::core::sim::{DEFAULT_SENSING_RADIUS, Simulator, Task};
use crate::core::snapshot::Snapshot;
use crate::gnn::{FeatureSet, ObsGraph};

/// One recorded episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Demonstration {
    /// The episode's scenario.
    pub scenario: Scenario,
    /// The task it was recorded in.
    pub task: Task,
    /// Per step, the waypoint id the expert asked each robot to go to (the labels).
    pub targets: Vec<Vec<u64>>,
    /// Per step, the requests the simulator executed, when another controller drove (DAgger); `None`
    /// when the expert's own requests were executed.
    pub executed: Option<Vec<Vec<u64>>>,
    /// Reward collected in the episode.
    pub reward: u32,
}

#[derive(Serialize, Deserialize)]
struct DemoLine {
    scenario: serde_json::Value,
    task: String,
    sensing_radius: f64,
    targets: Vec<Vec<u64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    executed: Option<Vec<Vec<u64>>>,
    reward: u32,
}

/// What the expert sees while it labels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExpertView {
    /// The same snapshot as the learner (in exploration: only the discovered waypoints).
    Observed,
    /// The whole map with every interest waypoint, whatever the task hides from the learner. A privileged
    /// expert is a teacher only: the learner still sees the task's snapshot.
    Privileged,
}

/// Runs `scenario` in `task`, the expert labelling every step; the expert's requests drive the robots,
/// or `driver`'s when given (DAgger: the learner drives, the expert labels the states it visits).
pub fn record_episode(
    scenario: &Scenario,
    task: Task,
    expert: &mut dyn Controller,
    view: ExpertView,
    mut driver: Option<&mut dyn Controller>,
    seed: u64,
) -> Result<Demonstration, String> {
    let mut sim = Simulator::new(scenario, task).map_err(|e| e.to_string())?;
    // The privileged view is a coverage simulator moved in lockstep: same moves, same visits.
    let mut full = match (view, task) {
        (ExpertView::Privileged, Task::Exploration { .. }) => {
            Some(Simulator::new(scenario, Task::Coverage).map_err(|e| e.to_string())?)
        }
        _ => None,
    };
    expert.reset(seed, scenario.horizon());
    if let Some(d) = driver.as_deref_mut() {
        d.reset(seed, scenario.horizon());
    }
    let (mut targets, mut executed) = (Vec::new(), Vec::new());
    while !sim.done() {
        let observed = sim.snapshot();
        let label = match &mut full {
            Some(f) => expert.next_waypoints(&f.snapshot()),
            None => expert.next_waypoints(&observed),
        }
        .map_err(|e| e.to_string())?;
        let moves = match driver.as_deref_mut() {
            Some(d) => d.next_waypoints(&observed).map_err(|e| e.to_string())?,
            None => label.clone(),
        };
        sim.step(&moves).map_err(|e| e.to_string())?;
        if let Some(f) = &mut full {
            f.step(&moves).map_err(|e| e.to_string())?;
        }
        targets.push(label);
        executed.push(moves);
    }
    Ok(Demonstration {
        scenario: scenario.clone(),
        task,
        targets,
        executed: driver.is_some().then_some(executed),
        reward: sim.total_reward(),
    })
}

/// One demonstration as a JSON line.
pub fn demonstration_to_json_line(demo: &Demonstration) -> String {
    let (task, sensing_radius) = match demo.task {
        Task::Coverage => ("coverage", DEFAULT_SENSING_RADIUS),
        Task::Exploration { sensing_radius } => ("exploration", sensing_radius),
    };
    let scenario =
        serde_json::from_str(&scenario_to_json_line(&demo.scenario)).unwrap_or(serde_json::Value::Null);
    let line = DemoLine {
        scenario,
        task: task.to_string(),
        sensing_radius,
        targets: demo.targets.clone(),
        executed: demo.executed.clone(),
        reward: demo.reward,
    };
    serde_json::to_string(&line).unwrap_or_default()
}

/// Parses a dataset file; errors name the file and line.
pub fn parse_demonstrations(text: &str, file: &str) -> Result<Vec<Demonstration>, CoreError> {
    let mut out = Vec::new();
    for (idx, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let location = format!("line {}", idx + 1);
        let raw: DemoLine = serde_json::from_str(line)
            .map_err(|e| CoreError::format(file, location.clone(), e.to_string()))?;
        let scenario = parse_scenarios(&raw.scenario.to_string(), file)
            .map_err(|e| CoreError::format(file, location.clone(), format!("scenario: {e}")))?
            .remove(0);
        let task = match crate::core::TaskKind::parse(&raw.task) {
            Some(crate::core::TaskKind::Coverage) => Task::Coverage,
            Some(crate::core::TaskKind::Exploration) => {
                Task::Exploration { sensing_radius: raw.sensing_radius }
            }
            None => {
                return Err(CoreError::format(file, location, format!("unknown task `{}`", raw.task)));
            }
        };
        if let Some(executed) = &raw.executed
            && executed.len() != raw.targets.len()
        {
            return Err(CoreError::format(
                file,
                location,
                format!("executed: {} steps but targets has {}", executed.len(), raw.targets.len()),
            ));
        }
        out.push(Demonstration {
            scenario,
            task,
            targets: raw.targets,
            executed: raw.executed,
            reward: raw.reward,
        });
    }
    Ok(out)
}

/// One training sample: an observation graph and, per robot, the index of the expert's choice among its
/// candidates.
#[derive(Debug, Clone)]
pub struct Sample {
    /// The observation.
    pub graph: ObsGraph,
    /// Per robot, the position of the expert's target within that robot's candidates.
    pub labels: Vec<u32>,
}

/// Replays a demonstration into samples (one per step), observed with `features`.
pub fn samples_of(demo: &Demonstration, features: FeatureSet) -> Result<Vec<Sample>, String> {
    let mut sim = Simulator::new(&demo.scenario, demo.task).map_err(|e| e.to_string())?;
    let mut out = Vec::with_capacity(demo.targets.len());
    for (step, request) in demo.targets.iter().enumerate() {
        let snapshot: Snapshot = sim.snapshot();
        let graph = ObsGraph::with_features(&snapshot, features);
        let mut labels = Vec::with_capacity(request.len());
        for (r, &target) in request.iter().enumerate() {
            let (lo, hi) = (graph.candidate_offsets[r] as usize, graph.candidate_offsets[r + 1] as usize);
            let dense =
                snapshot.index_of(target).ok_or_else(|| format!("step {step}: target {target} unknown"))?;
            let pos = (lo..hi)
                .position(|c| graph.candidate_waypoints[c] == dense)
                .ok_or_else(|| format!("step {step}: robot {r}'s target {target} is not a candidate"))?;
            labels.push(pos as u32);
        }
        out.push(Sample { graph, labels });
        let moves = demo.executed.as_ref().map_or(request, |e| &e[step]);
        sim.step(moves).map_err(|e| format!("step {step}: {e}"))?;
    }
    Ok(out)
}
