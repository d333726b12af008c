//! Runs controllers on scenarios, has the checker verify every episode, and summarises the figures.

use std::time::{Duration, Instant};

use serde::Serialize;

use super::checker::{CheckError, check_episode};
use super::stats::Summary;
use crate::control::{ControlError, Controller};
use crate::core::error::CoreError;
use crate::core::scenario::Scenario;
use crate::core::sim::{Simulator, Task};

/// Why an evaluation stopped.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvalError {
    /// The controller failed.
    #[error(transparent)]
    Control(#[from] ControlError),
    /// The simulator rejected a scenario or a move.
    #[error("episode {episode}: {source}")]
    Sim {
        /// Scenario name.
        episode: String,
        /// The simulator's error.
        source: CoreError,
    },
    /// The checker rejected an episode.
    #[error(transparent)]
    Check(#[from] CheckError),
    /// Simulator and checker disagree: a bug in one of them.
    #[error("episode {episode}: simulator reward {simulated} but checker reward {checked}")]
    Disagreement {
        /// Scenario name.
        episode: String,
        /// Reward the simulator counted.
        simulated: u32,
        /// Reward the checker recomputed.
        checked: u32,
    },
}

/// One episode as it ran.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeTrace {
    /// Robot waypoints at t = 0, 1, ..., one row per time.
    pub trajectory: Vec<Vec<u32>>,
    /// Reward as the simulator counted it.
    pub simulated_reward: u32,
    /// Robot-moves held back by the move rule.
    pub held_back: u32,
    /// Time spent inside the controller.
    pub decision_time: Duration,
}

/// Runs one episode of `task` on `scenario` with `controller`, reset with `seed`.
pub fn run_episode(
    scenario: &Scenario,
    task: Task,
    controller: &mut dyn Controller,
    seed: u64,
) -> Result<EpisodeTrace, EvalError> {
    let sim_err = |source| EvalError::Sim { episode: scenario.name().to_string(), source };
    let mut sim = Simulator::new(scenario, task).map_err(sim_err)?;
    controller.reset(seed, scenario.horizon());
    let mut trajectory = vec![sim.positions().to_vec()];
    let mut held_back = 0;
    let mut decision_time = Duration::ZERO;
    while !sim.done() {
        let snapshot = sim.snapshot();
        let started = Instant::now();
        let targets = controller.next_waypoints(&snapshot)?;
        decision_time += started.elapsed();
        let outcome = sim.step(&targets).map_err(sim_err)?;
        held_back += outcome.held_back.iter().filter(|&&h| h).count() as u32;
        trajectory.push(sim.positions().to_vec());
    }
    Ok(EpisodeTrace { trajectory, simulated_reward: sim.total_reward(), held_back, decision_time })
}

/// One checked episode in a report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeResult {
    /// Scenario name.
    pub name: String,
    /// Checked reward.
    pub reward: u32,
    /// Moves made (fewer than the horizon when everything was visited early).
    pub steps: usize,
    /// Robot-moves held back by the move rule.
    pub held_back: u32,
    /// Interest waypoints that could earn reward.
    pub interest: usize,
    /// Mean controller time per step, milliseconds.
    pub decision_ms_per_step: f64,
}

/// An evaluation's figures, as `covplan eval --json` prints them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    /// Controller name.
    pub controller: String,
    /// `coverage` or `exploration`.
    pub task: String,
    /// Number of episodes.
    pub episodes: usize,
    /// Mean checked reward.
    pub mean: f64,
    /// Sample standard deviation of the reward.
    pub std: f64,
    /// Standard error of the mean reward.
    pub sem: f64,
    /// Checked reward of each episode, in scenario order.
    pub per_episode: Vec<u32>,
    /// Details of each episode.
    pub details: Vec<EpisodeResult>,
}

/// Runs every scenario, checks it, and summarises. `on_episode` is called after each episode (progress).
pub fn evaluate(
    scenarios: &[Scenario],
    task: Task,
    controller: &mut dyn Controller,
    seed: u64,
    mut on_episode: impl FnMut(usize, &EpisodeResult),
) -> Result<EvalReport, EvalError> {
    let mut details = Vec::with_capacity(scenarios.len());
    for (idx, scenario) in scenarios.iter().enumerate() {
        let trace = run_episode(scenario, task, controller, crate::core::rng::derive_seed(seed, idx as u64))?;
        let checked = check_episode(scenario, task, &trace.trajectory)?;
        if checked.reward != trace.simulated_reward {
            return Err(EvalError::Disagreement {
                episode: scenario.name().to_string(),
                simulated: trace.simulated_reward,
                checked: checked.reward,
            });
        }
        let result = EpisodeResult {
            name: scenario.name().to_string(),
            reward: checked.reward,
            steps: checked.steps,
            held_back: trace.held_back,
            interest: scenario.reachable_reward_bound(),
            decision_ms_per_step: trace.decision_time.as_secs_f64() * 1e3 / checked.steps.max(1) as f64,
        };
        on_episode(idx, &result);
        details.push(result);
    }
    let per_episode: Vec<u32> = details.iter().map(|d| d.reward).collect();
    let summary = Summary::of(&per_episode.iter().map(|&r| f64::from(r)).collect::<Vec<_>>());
    Ok(EvalReport {
        controller: controller.name(),
        task: task.name().to_string(),
        episodes: details.len(),
        mean: summary.mean,
        std: summary.std,
        sem: summary.sem,
        per_episode,
        details,
    })
}
