//! Runs controllers on scenarios, has the checker verify every episode, and summarises the figures.

use std::time::{Duration, Instant};

use serde::Serialize;

use super::checker::{CheckError, check_continuous, check_episode};
use super::stats::Summary;
use crate::control::{ControlError, Controller};
use crate::core::continuous::{ContinuousSimulator, TimeOptions};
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

/// How episodes advance: in lock-step moves (the paper's simulator) or in continuous time.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Time {
    /// Every robot moves once per step, for the scenario's horizon.
    #[default]
    Discrete,
    /// Robots cross edges at a speed and decide when they arrive ([`ContinuousSimulator`]).
    Continuous(TimeOptions),
}

/// One continuous-time episode as it ran.
#[derive(Debug, Clone, PartialEq)]
pub struct ContinuousTrace {
    /// Every robot's `(from, to)` at each tick, row 0 the start (see [`check_continuous`]).
    pub rows: Vec<Vec<(u32, u32)>>,
    /// Reward as the simulator counted it.
    pub simulated_reward: u32,
    /// Requests held back by the move rule.
    pub held_back: u32,
    /// Ticks at which some robot stood and the controller was asked.
    pub decisions: u32,
    /// Time spent inside the controller.
    pub decision_time: Duration,
}

/// Runs one continuous-time episode of `task` on `scenario` with `controller`, reset with `seed` and a
/// horizon of the moves along median edges that fit in the duration. At each tick where some robot
/// stands, the controller decides for those robots ([`Controller::next_waypoints_for`]), told first how
/// many moves' worth of time has gone ([`Controller::elapsed`]).
pub fn run_continuous_episode(
    scenario: &Scenario,
    task: Task,
    options: TimeOptions,
    controller: &mut dyn Controller,
    seed: u64,
) -> Result<ContinuousTrace, EvalError> {
    let sim_err = |source| EvalError::Sim { episode: scenario.name().to_string(), source };
    let mut sim = ContinuousSimulator::new(scenario, task, options).map_err(sim_err)?;
    let edge = scenario.graph().median_edge_length().unwrap_or(1.0);
    controller.reset(seed, options.moves_in(options.duration, edge));
    let row = |sim: &ContinuousSimulator| sim.motions().iter().map(|m| (m.from, m.to)).collect::<Vec<_>>();
    let mut rows = vec![row(&sim)];
    let (mut held_back, mut decisions) = (0, 0);
    let mut decision_time = Duration::ZERO;
    while !sim.done() {
        let deciding = sim.deciding();
        let committed: Vec<u64> = sim.motions().iter().map(|m| u64::from(m.to)).collect();
        let targets = if deciding.iter().any(|&d| d) {
            let snapshot = sim.snapshot();
            let started = Instant::now();
            controller.elapsed(options.moves_in(sim.time(), edge));
            let mut targets = controller.next_waypoints_for(&snapshot, &deciding)?;
            decision_time += started.elapsed();
            decisions += 1;
            if targets.len() != committed.len() {
                return Err(EvalError::Control(ControlError::Internal {
                    controller: controller.name(),
                    reason: format!("{} targets for {} robots", targets.len(), committed.len()),
                }));
            }
            // Scenario waypoint ids are the snapshot's ids; robots in transit keep their course.
            for (i, t) in targets.iter_mut().enumerate() {
                if !deciding[i] {
                    *t = committed[i];
                }
            }
            targets
        } else {
            committed
        };
        let outcome = sim.step(&targets).map_err(sim_err)?;
        held_back += outcome.held_back.iter().filter(|&&h| h).count() as u32;
        rows.push(row(&sim));
    }
    Ok(ContinuousTrace { rows, simulated_reward: sim.total_reward(), held_back, decisions, decision_time })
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
    /// Mean controller time per step (in continuous time: per decision), milliseconds.
    pub decision_ms_per_step: f64,
    /// The checked reward collected by the end of each step or tick (entry 0: the start).
    #[serde(skip)]
    pub curve: Vec<u32>,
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

impl EvalReport {
    /// The mean over episodes of each episode's controller time per step (per decision in continuous
    /// time), milliseconds.
    pub fn mean_decision_ms(&self) -> f64 {
        self.details.iter().map(|d| d.decision_ms_per_step).sum::<f64>() / self.details.len().max(1) as f64
    }
}

/// Runs every scenario in lock-step, checks it, and summarises. `on_episode` is called after each
/// episode (progress).
pub fn evaluate(
    scenarios: &[Scenario],
    task: Task,
    controller: &mut dyn Controller,
    seed: u64,
    on_episode: impl FnMut(usize, &EpisodeResult),
) -> Result<EvalReport, EvalError> {
    evaluate_in(scenarios, task, Time::Discrete, controller, seed, on_episode)
}

/// Runs one episode in `time`, has the checker replay it and returns its checked figures.
fn run_checked(
    scenario: &Scenario,
    task: Task,
    time: Time,
    controller: &mut dyn Controller,
    seed: u64,
) -> Result<EpisodeResult, EvalError> {
    // (simulated reward, checked reward, steps or ticks, held back, controller calls, their time, curve)
    let ran = match time {
        Time::Discrete => {
            let trace = run_episode(scenario, task, controller, seed)?;
            let checked = check_episode(scenario, task, &trace.trajectory)?;
            let curve = reward_curve(scenario, &trace.trajectory);
            let (steps, time) = (checked.steps, trace.decision_time);
            (trace.simulated_reward, checked.reward, steps, trace.held_back, steps, time, curve)
        }
        Time::Continuous(options) => {
            let trace = run_continuous_episode(scenario, task, options, controller, seed)?;
            let checked = check_continuous(scenario, task, &options, &trace.rows)?;
            let (calls, time) = (trace.decisions as usize, trace.decision_time);
            (
                trace.simulated_reward,
                checked.reward,
                checked.ticks,
                trace.held_back,
                calls,
                time,
                checked.curve,
            )
        }
    };
    let (simulated, checked, steps, held_back, decisions, decision_time, curve) = ran;
    if checked != simulated {
        return Err(EvalError::Disagreement { episode: scenario.name().to_string(), simulated, checked });
    }
    Ok(EpisodeResult {
        name: scenario.name().to_string(),
        reward: checked,
        steps,
        held_back,
        interest: scenario.reachable_reward_bound(),
        decision_ms_per_step: decision_time.as_secs_f64() * 1e3 / decisions.max(1) as f64,
        curve,
    })
}

/// The reward after each step of a checked lock-step trajectory: interest waypoints first reached then.
fn reward_curve(scenario: &Scenario, trajectory: &[Vec<u32>]) -> Vec<u32> {
    let mut seen: std::collections::HashSet<u32> = scenario.robots().iter().copied().collect();
    let interest: std::collections::HashSet<u32> = scenario.interest().iter().copied().collect();
    let mut total = 0;
    let mut curve = vec![0];
    for row in &trajectory[1..] {
        total += row.iter().filter(|&&v| seen.insert(v) && interest.contains(&v)).count() as u32;
        curve.push(total);
    }
    curve
}

/// Runs every scenario in `time`, checks it, and summarises. `on_episode` is called after each episode
/// (progress).
pub fn evaluate_in(
    scenarios: &[Scenario],
    task: Task,
    time: Time,
    controller: &mut dyn Controller,
    seed: u64,
    mut on_episode: impl FnMut(usize, &EpisodeResult),
) -> Result<EvalReport, EvalError> {
    let mut details = Vec::with_capacity(scenarios.len());
    for (idx, scenario) in scenarios.iter().enumerate() {
        let seed = crate::core::rng::derive_seed(seed, idx as u64);
        let result = run_checked(scenario, task, time, controller, seed)?;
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
