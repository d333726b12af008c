//! `covplan plan`: solve the expert routing problem on each scenario and report checked coverage and time.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use clap::Args;
use covplan::clock::Deadline;
use covplan::core::{Simulator, Task};
use covplan::eval::{Summary, check_plan, check_timed_plan};
use covplan::routing::{CancelToken, SolveStatus, SolverOptions, TimeBudget, solve, solve_timed};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use super::map_source::load_scenarios;

/// Options of `covplan plan`.
#[derive(Debug, Args)]
pub(crate) struct PlanCmd {
    /// Scenario file (JSON Lines).
    #[arg(long)]
    scenarios: PathBuf,
    /// Time limit per scenario in milliseconds; the best plan found by then is returned.
    #[arg(long, default_value_t = 1000)]
    time_limit_ms: u64,
    /// Seed of the search.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Parallel searches per scenario.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Ruin-and-recreate iterations per search (default: scaled to the instance).
    #[arg(long)]
    iterations: Option<u64>,
    /// Search until the time limit: after the iterations, another annealing cycle of as many, reheated
    /// from the best plan, and so on (as plan jobs do when they give no iteration budget).
    #[arg(long)]
    until_time_limit: bool,
    /// Moves per robot (default: each scenario's horizon).
    #[arg(long, conflicts_with = "duration")]
    horizon: Option<u32>,
    /// Plan by time instead: each walk takes at most this many seconds at --speed along the edges.
    #[arg(long)]
    duration: Option<f64>,
    /// With --duration: every robot's speed in m/s.
    #[arg(long, default_value_t = 1.0, requires = "duration")]
    speed: f64,
    /// Cancel each solve from another thread after this many milliseconds and report how long the solver
    /// took to return after the cancellation (its `cancel_latency_ms`).
    #[arg(long)]
    cancel_after_ms: Option<u64>,
    /// Include every robot's walk in the JSON output.
    #[arg(long)]
    with_walks: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

#[derive(Debug, Serialize)]
struct ScenarioPlan {
    name: String,
    planned: usize,
    upper_bound: usize,
    solve_ms: f64,
    status: SolveStatus,
    iterations: u64,
    #[serde(skip_serializing_if = "Option::is_none")]
    cancel_latency_ms: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    walks: Option<Vec<Vec<u64>>>,
}

#[derive(Debug, Serialize)]
struct PlanReport {
    scenarios: usize,
    time_limit_ms: u64,
    seed: u64,
    threads: usize,
    mean_planned: f64,
    sem_planned: f64,
    mean_upper_bound: f64,
    median_solve_ms: f64,
    max_solve_ms: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    max_cancel_latency_ms: Option<f64>,
    completed: usize,
    time_limit: usize,
    cancelled: usize,
    per_scenario: Vec<ScenarioPlan>,
}

pub(crate) fn run(cmd: PlanCmd) -> anyhow::Result<()> {
    let scenarios = load_scenarios(&cmd.scenarios)?;
    let options = SolverOptions {
        seed: cmd.seed,
        threads: cmd.threads,
        max_iterations: cmd.iterations,
        until_stopped: cmd.until_time_limit,
    };
    let bar = if cmd.quiet { ProgressBar::hidden() } else { ProgressBar::new(scenarios.len() as u64) };
    bar.set_style(ProgressStyle::with_template(
        "plan [{bar:30}] {pos}/{len} scenarios, {msg} ({elapsed}, eta {eta})",
    )?);
    let mut per_scenario = Vec::with_capacity(scenarios.len());
    for scenario in &scenarios {
        let snapshot = Simulator::new(scenario, Task::Coverage)?.snapshot();
        let horizon = cmd.horizon.unwrap_or(scenario.horizon());
        let token = CancelToken::new();
        let deadline =
            Deadline::new(Some(Duration::from_millis(cmd.time_limit_ms))).with_cancel(token.clone());
        let (plan, cancel_latency_ms) = std::thread::scope(|scope| -> anyhow::Result<_> {
            let canceller = cmd.cancel_after_ms.map(|ms| {
                let token = token.clone();
                scope.spawn(move || {
                    std::thread::sleep(Duration::from_millis(ms));
                    token.cancel();
                    Instant::now()
                })
            });
            let plan = match cmd.duration {
                None => solve(&snapshot, horizon, &options, &deadline, &|_| {})?,
                Some(seconds) => {
                    let budget = TimeBudget { seconds, speed: cmd.speed };
                    solve_timed(&snapshot, budget, &options, &deadline, &|_| {})?
                }
            };
            let returned = Instant::now();
            // A solve that ended before the cancellation fired has no latency to report.
            let latency = canceller
                .map(|h| h.join().expect("canceller thread"))
                .filter(|_| plan.status == SolveStatus::Cancelled)
                .map(|cancelled| returned.duration_since(cancelled).as_secs_f64() * 1e3);
            Ok((plan, latency))
        })?;
        let solve_ms = deadline.elapsed().as_secs_f64() * 1e3;
        let checked = match cmd.duration {
            None => check_plan(&snapshot, horizon, &plan.walks),
            Some(seconds) => check_timed_plan(&snapshot, seconds, cmd.speed, &plan.walks),
        };
        let planned = checked.map_err(|e| {
            anyhow::anyhow!("scenario {}: the planner produced an invalid plan: {e}", scenario.name())
        })?;
        anyhow::ensure!(
            planned == plan.covered,
            "scenario {}: checker counts {planned}, planner {}",
            scenario.name(),
            plan.covered
        );
        bar.set_message(format!("last {planned}/{} in {solve_ms:.0} ms", plan.upper_bound));
        bar.inc(1);
        per_scenario.push(ScenarioPlan {
            name: scenario.name().to_string(),
            planned,
            upper_bound: plan.upper_bound,
            solve_ms,
            status: plan.status,
            iterations: plan.iterations,
            cancel_latency_ms,
            walks: cmd.with_walks.then_some(plan.walks),
        });
    }
    bar.finish_and_clear();
    let planned: Vec<f64> = per_scenario.iter().map(|p| p.planned as f64).collect();
    let summary = Summary::of(&planned);
    let mut times: Vec<f64> = per_scenario.iter().map(|p| p.solve_ms).collect();
    times.sort_by(f64::total_cmp);
    let median = if times.is_empty() {
        0.0
    } else if times.len() % 2 == 1 {
        times[times.len() / 2]
    } else {
        (times[times.len() / 2 - 1] + times[times.len() / 2]) / 2.0
    };
    let count = |s: SolveStatus| per_scenario.iter().filter(|p| p.status == s).count();
    let report = PlanReport {
        scenarios: per_scenario.len(),
        time_limit_ms: cmd.time_limit_ms,
        seed: cmd.seed,
        threads: cmd.threads,
        mean_planned: summary.mean,
        sem_planned: summary.sem,
        mean_upper_bound: per_scenario.iter().map(|p| p.upper_bound as f64).sum::<f64>()
            / per_scenario.len().max(1) as f64,
        median_solve_ms: median,
        max_solve_ms: times.last().copied().unwrap_or(0.0),
        max_cancel_latency_ms: per_scenario.iter().filter_map(|p| p.cancel_latency_ms).reduce(f64::max),
        completed: count(SolveStatus::Completed),
        time_limit: count(SolveStatus::TimeLimit),
        cancelled: count(SolveStatus::Cancelled),
        per_scenario,
    };
    if cmd.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{} scenarios: planned coverage {:.2} (sem {:.2}) of upper bound {:.2}; solve time median {:.1} ms, max {:.1} ms",
            report.scenarios,
            report.mean_planned,
            report.sem_planned,
            report.mean_upper_bound,
            report.median_solve_ms,
            report.max_solve_ms
        );
        println!(
            "status: {} completed, {} time limit, {} cancelled",
            report.completed, report.time_limit, report.cancelled
        );
        if let Some(ms) = report.max_cancel_latency_ms {
            println!("cancellation: returned at most {ms:.2} ms after the token fired");
        }
    }
    Ok(())
}
