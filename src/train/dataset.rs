//! Expert demonstration datasets: one JSON line per episode (the scenario, the task, the expert's requested
//! waypoint for every robot at every step). Snapshots are not stored: replaying the simulator with the
//! recorded requests rebuilds them exactly, so the files stay small and cannot disagree with the simulator.

use serde::{Deserialize, Serialize};

use crate::control::Controller;
use crate::core::error::CoreError;
use crate::core::scenario::{Scenario, parse_scenarios, scenario_to_json_line};
use crate::core::sim::{DEFAULT_SENSING_RADIUS, Simulator, Task};
use crate::core::snapshot::Snapshot;
use crate::gnn::ObsGraph;

/// One recorded episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Demonstration {
    /// The episode's scenario.
    pub scenario: Scenario,
    /// The task it was recorded in.
    pub task: Task,
    /// Per step, the waypoint id each robot was sent to by the expert.
    pub targets: Vec<Vec<u64>>,
    /// Reward the expert collected.
    pub reward: u32,
}

#[derive(Serialize, Deserialize)]
struct DemoLine {
    scenario: serde_json::Value,
    task: String,
    sensing_radius: f64,
    targets: Vec<Vec<u64>>,
    reward: u32,
}

/// Runs `expert` on `scenario` and records its requests.
pub fn record_episode(
    scenario: &Scenario,
    task: Task,
    expert: &mut dyn Controller,
    seed: u64,
) -> Result<Demonstration, String> {
    let mut sim = Simulator::new(scenario, task).map_err(|e| e.to_string())?;
    expert.reset(seed, scenario.horizon);
    let mut targets = Vec::new();
    while !sim.done() {
        let request = expert.next_waypoints(&sim.snapshot()).map_err(|e| e.to_string())?;
        sim.step(&request).map_err(|e| e.to_string())?;
        targets.push(request);
    }
    Ok(Demonstration { scenario: scenario.clone(), task, targets, reward: sim.total_reward() })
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
        let task = match raw.task.as_str() {
            "coverage" => Task::Coverage,
            "exploration" => Task::Exploration { sensing_radius: raw.sensing_radius },
            other => return Err(CoreError::format(file, location, format!("unknown task `{other}`"))),
        };
        out.push(Demonstration { scenario, task, targets: raw.targets, reward: raw.reward });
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

/// Replays a demonstration into samples (one per step).
pub fn samples_of(demo: &Demonstration) -> Result<Vec<Sample>, String> {
    let mut sim = Simulator::new(&demo.scenario, demo.task).map_err(|e| e.to_string())?;
    let mut out = Vec::with_capacity(demo.targets.len());
    for (step, request) in demo.targets.iter().enumerate() {
        let snapshot: Snapshot = sim.snapshot();
        let graph = ObsGraph::from_snapshot(&snapshot);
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
        sim.step(request).map_err(|e| format!("step {step}: {e}"))?;
    }
    Ok(out)
}
