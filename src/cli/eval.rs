//! `covplan eval`: run a controller on scenarios and report rewards recomputed by the checker.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use covplan::control::ControllerKind;
use covplan::eval::Time;
use covplan::eval::{ControllerSpec, build_controller, evaluate_in};
use covplan::routing::SolverOptions;
use indicatif::{ProgressBar, ProgressStyle};

use super::episodes::{ScenarioSource, TaskArgs, TimeArgs};

/// Options of `covplan eval`.
#[derive(Debug, Args)]
pub(crate) struct EvalCmd {
    /// Controller to run: greedy, greedy-claim, random, expert, expert-open-loop or gnn.
    #[arg(long, default_value = "greedy", value_parser = super::parse_controller)]
    controller: ControllerKind,
    /// Receptive field in hops: greedy's search radius (unlimited when absent), the expert's lookahead H
    /// (19 when absent).
    #[arg(long)]
    k: Option<u32>,
    #[command(flatten)]
    task: TaskArgs,
    #[command(flatten)]
    time: TimeArgs,
    #[command(flatten)]
    source: ScenarioSource,
    /// Seed for controllers that use randomness (derived per episode).
    #[arg(long, default_value_t = 0)]
    controller_seed: u64,
    /// Expert: ruin-and-recreate iterations per solve (default: scaled to the instance).
    #[arg(long)]
    expert_iterations: Option<u64>,
    /// GNN: a shipped model's name (`coverage-nl24-v6`, `exploration-nl24-v5`, ..., see `models/README.md`)
    /// or a model directory holding `config.json` and `model.safetensors`; `A+B` is an ensemble of both
    /// (each candidate scored by the members' mean log-probability, the first model's decoder deciding;
    /// each member's time per step). Default: the task's shipped model.
    #[arg(long)]
    model: Option<String>,
    /// Expert: time limit per solve in milliseconds (the best plan found by then is used).
    #[arg(long)]
    time_limit_ms: Option<u64>,
    /// Expert: parallel searches per solve.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// Also write one CSV row per episode to this file.
    #[arg(long)]
    out: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

pub(crate) fn run(cmd: EvalCmd) -> anyhow::Result<()> {
    let scenarios = cmd.source.load()?;
    let task = cmd.task.task();
    let time = cmd.time.time()?;
    let spec = ControllerSpec {
        kind: cmd.controller,
        // `--k` is the controller's receptive field: a radius for greedy, a lookahead for the expert.
        greedy_radius: cmd.k,
        lookahead: cmd.k,
        seed: cmd.controller_seed,
        solver: SolverOptions {
            threads: cmd.threads,
            max_iterations: cmd.expert_iterations,
            ..SolverOptions::default()
        },
        time_limit: cmd.time_limit_ms.map(Duration::from_millis),
        model: cmd.model.clone(),
        kernel: None,
        task,
    };
    let mut controller = build_controller(&spec).map_err(anyhow::Error::msg)?;
    let bar = if cmd.quiet { ProgressBar::hidden() } else { ProgressBar::new(scenarios.len() as u64) };
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} episodes, {msg} ({elapsed}, eta {eta})",
        )?
        .progress_chars("=> "),
    );
    bar.set_prefix(controller.name());
    let mut sum = 0u64;
    let report = evaluate_in(&scenarios, task, time, controller.as_mut(), cmd.controller_seed, |i, r| {
        sum += u64::from(r.reward);
        bar.set_message(format!("mean {:.2}", sum as f64 / (i + 1) as f64));
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    if let Some(path) = &cmd.out {
        let mut w =
            csv::Writer::from_path(path).with_context(|| format!("cannot write {}", path.display()))?;
        for d in &report.details {
            w.serialize(d)?;
        }
        w.flush()?;
    }
    if cmd.json {
        let mut value = serde_json::to_value(&report)?;
        if let Some(obj) = value.as_object_mut() {
            obj.remove("details");
        }
        println!("{value}");
    } else {
        println!(
            "{} on {} ({} episodes): mean {:.2} ± {:.2} (sem {:.2})",
            report.controller, report.task, report.episodes, report.mean, report.std, report.sem
        );
        let held: u32 = report.details.iter().map(|d| d.held_back).sum();
        let ms = report.mean_decision_ms();
        let per = if matches!(time, Time::Continuous(_)) { "decision" } else { "step" };
        println!("held-back moves {held}, decision time {ms:.3} ms per {per}");
    }
    Ok(())
}
