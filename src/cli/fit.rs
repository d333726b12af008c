//! `covplan fit`: a tuned model for one site in one command. Records expert demonstrations on episodes
//! generated on the user's map, trains a GNN on them with DAgger, packages it as a model directory with
//! its manifest, and compares it with greedy, greedy-claim and the expert on held-out episodes of the same
//! map. Every stage resumes where an interrupted run stopped.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use covplan::control::ControllerKind;
use covplan::core::scenario::scenario_to_json_line;
use covplan::core::{Task, TaskKind};
use covplan::eval::{ControllerSpec, build_controller, evaluate};
use covplan::gnn::Architecture;
use covplan::routing::{RecedingHorizonExpert, SolverOptions};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;

use super::episodes::{EpisodeArgs, ScenarioSource, TaskArgs};
use super::map_source::{MapArgs, load_scenarios};

/// Added to `--seed` for the held-out episodes: their seeds are disjoint from the training episodes'.
const HELD_OUT_SEED_OFFSET: u64 = 1_000_003;

/// Options of `covplan fit`.
#[derive(Debug, Args)]
pub(crate) struct FitCmd {
    #[command(flatten)]
    map: MapArgs,
    #[command(flatten)]
    task: TaskArgs,
    /// Team size of the training and held-out episodes.
    #[arg(long, default_value_t = 4)]
    robots: usize,
    /// Moves per robot in an episode.
    #[arg(long, default_value_t = 49)]
    horizon: u32,
    /// Draw each episode on a random window 1/DIVISOR of the map wide (as the paper trains on thirds of
    /// its map); absent, on the whole map.
    #[arg(long)]
    window: Option<f64>,
    /// Training episodes the expert demonstrates.
    #[arg(long, default_value_t = 200)]
    episodes: usize,
    /// Held-out episodes (seeds disjoint from the training episodes') every controller is compared on.
    #[arg(long, default_value_t = 20)]
    eval_episodes: usize,
    /// Receptive field of the model (message-passing steps).
    #[arg(long, default_value_t = 19)]
    k: usize,
    /// Node features of the model: paper, distances, rivals, territory, clock or neighbours (see `covplan train --features`).
    #[arg(long, default_value = "paper", value_parser = super::train::parse_features)]
    features: covplan::gnn::FeatureSet,
    /// Behaviour-cloning epochs before DAgger.
    #[arg(long, default_value_t = 8)]
    epochs: usize,
    /// DAgger rounds: the model drives on training episodes and the expert labels what it sees.
    #[arg(long, default_value_t = 2)]
    dagger: usize,
    /// Epochs after each DAgger round.
    #[arg(long, default_value_t = 4)]
    dagger_epochs: usize,
    /// Expert: ruin-and-recreate iterations per solve (default: scaled to the instance).
    #[arg(long)]
    expert_iterations: Option<u64>,
    /// Seed of the episodes, the weights and the batch order.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output directory: `demos.jsonl`, `held-out.jsonl`, the training run `run/`, the model `model/` and
    /// `report.json`. An interrupted run resumes from what is there.
    #[arg(long)]
    out: PathBuf,
}

impl FitCmd {
    fn episodes(&self, episodes: usize, seed: u64) -> ScenarioSource {
        ScenarioSource {
            scenarios: None,
            map: self.map.clone(),
            episodes: EpisodeArgs {
                episodes,
                seed,
                robots: self.robots,
                horizon: self.horizon,
                interest_fraction: 0.5,
                window: self.window,
                min_waypoints: 200,
                spread_starts: false,
            },
        }
    }

    /// The expert the demonstrations come from and the baselines include: open loop in coverage (the
    /// whole map is known), receding-horizon in exploration (it plans on what has been discovered).
    fn expert(&self) -> ControllerKind {
        match self.task.task {
            TaskKind::Coverage => ControllerKind::ExpertOpenLoop,
            TaskKind::Exploration => ControllerKind::Expert,
        }
    }
}

fn stage(n: usize, what: &str) {
    eprintln!("[{n}/4] {what}");
}

pub(crate) fn run(cmd: FitCmd) -> anyhow::Result<()> {
    let started = Instant::now();
    std::fs::create_dir_all(&cmd.out).with_context(|| format!("cannot create {}", cmd.out.display()))?;
    let task = cmd.task.task();
    let demos = cmd.out.join("demos.jsonl");
    let held_out = cmd.out.join("held-out.jsonl");
    let model = cmd.out.join("model");

    // Generated first: a map that yields no episode fails here, before any long stage.
    let held_out_source = cmd.episodes(cmd.eval_episodes, cmd.seed.wrapping_add(HELD_OUT_SEED_OFFSET));
    let lines: Vec<String> = held_out_source.load()?.iter().map(scenario_to_json_line).collect();
    std::fs::write(&held_out, lines.join("\n") + "\n")
        .with_context(|| format!("cannot write {}", held_out.display()))?;

    stage(1, &format!("record: the expert on {} training episodes -> {}", cmd.episodes, demos.display()));
    let t = Instant::now();
    super::record::run(super::record::RecordCmd {
        task: cmd.task.clone(),
        expert: Some(cmd.expert()),
        lookahead: RecedingHorizonExpert::DEFAULT_LOOKAHEAD,
        expert_iterations: cmd.expert_iterations,
        privileged: false,
        source: cmd.episodes(cmd.episodes, cmd.seed),
        out: demos.clone(),
    })?;
    let record_s = t.elapsed().as_secs_f64();

    stage(
        2,
        &format!(
            "train: behaviour cloning, then {} DAgger rounds -> {}",
            cmd.dagger,
            cmd.out.join("run").display()
        ),
    );
    let t = Instant::now();
    super::train::run(super::train::TrainCmd {
        data: vec![demos.clone()],
        arch: Architecture::NonLinear,
        k: cmd.k,
        epochs: cmd.epochs,
        batch: 32,
        lr: 1e-3,
        seed: cmd.seed,
        autograd: false,
        dagger: cmd.dagger,
        dagger_epochs: cmd.dagger_epochs,
        dagger_episodes: cmd.episodes,
        privileged: false,
        dagger_lookahead: RecedingHorizonExpert::DEFAULT_LOOKAHEAD,
        dagger_searches: 1,
        init: None,
        ema: 0.0,
        dagger_cap: 0,
        dagger_teacher: super::train::TeacherArg::Expert,
        rollout_alternatives: 2,
        rollout_margin: 1,
        features: cmd.features,
        aggregation: covplan::gnn::Aggregation::Mean,
        decoder: covplan::gnn::Decoder::Greedy,
        loss: covplan::gnn::Loss::Independent,
        latent: 16,
        mlp_layers: 3,
        limit: None,
        out: cmd.out.join("run"),
    })?;
    let train_s = t.elapsed().as_secs_f64();

    stage(3, &format!("package: the best model -> {}", model.display()));
    super::package::run(super::package::PackageCmd {
        run: cmd.out.join("run"),
        data: vec![demos.clone()],
        recorded_with: format!(
            "covplan fit --source {} --task {} --robots {} --horizon {} --episodes {} --seed {}",
            cmd.map.source,
            cmd.task.task.name(),
            cmd.robots,
            cmd.horizon,
            cmd.episodes,
            cmd.seed
        ),
        eval: vec![held_out.clone()],
        eval_task: cmd.task.task,
        task: cmd.task.task.name().to_string(),
        out: model.clone(),
    })?;

    stage(4, &format!("compare: every controller on {} held-out episodes", cmd.eval_episodes));
    let t = Instant::now();
    let rows = compare(&cmd, task, &held_out, &model)?;
    let compare_s = t.elapsed().as_secs_f64();
    let report = json!({
        "source": cmd.map.source,
        "task": cmd.task.task.name(),
        "robots": cmd.robots,
        "horizon": cmd.horizon,
        "training_episodes": cmd.episodes,
        "held_out_episodes": cmd.eval_episodes,
        "seed": cmd.seed,
        "seconds": {
            "record": round1(record_s),
            "train": round1(train_s),
            "compare": round1(compare_s),
            "total": round1(started.elapsed().as_secs_f64()),
        },
        "controllers": rows,
    });
    let path = cmd.out.join("report.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    println!("{:<18} {:>8} {:>7} {:>12}", "controller", "mean", "sem", "ms per step");
    for row in &rows {
        println!(
            "{:<18} {:>8.2} {:>7.2} {:>12.3}",
            row["controller"].as_str().unwrap_or_default(),
            row["mean"].as_f64().unwrap_or_default(),
            row["sem"].as_f64().unwrap_or_default(),
            row["ms_per_step"].as_f64().unwrap_or_default()
        );
    }
    eprintln!(
        "model in {}, report in {} ({:.0} s this run: record {record_s:.0} s, train {train_s:.0} s)",
        model.display(),
        path.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn round1(x: f64) -> f64 {
    (x * 10.0).round() / 10.0
}

/// Greedy, greedy-claim, the expert and the fitted model on the held-out episodes: one row each.
fn compare(
    cmd: &FitCmd,
    task: Task,
    held_out: &Path,
    model: &Path,
) -> anyhow::Result<Vec<serde_json::Value>> {
    let scenarios = load_scenarios(held_out)?;
    let mut rows = Vec::new();
    for kind in [ControllerKind::Greedy, ControllerKind::GreedyClaim, cmd.expert(), ControllerKind::Gnn] {
        let spec = ControllerSpec {
            kind,
            seed: cmd.seed,
            solver: SolverOptions {
                threads: 1,
                max_iterations: cmd.expert_iterations,
                ..SolverOptions::default()
            },
            model: (kind == ControllerKind::Gnn).then(|| model.display().to_string()),
            task,
            ..ControllerSpec::default()
        };
        let mut controller = build_controller(&spec).map_err(anyhow::Error::msg)?;
        let bar = ProgressBar::new(scenarios.len() as u64);
        bar.set_style(ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} episodes ({elapsed}, eta {eta})",
        )?);
        bar.set_prefix(kind.name());
        let report = evaluate(&scenarios, task, controller.as_mut(), cmd.seed, |_, _| bar.inc(1))?;
        bar.finish_and_clear();
        let ms = report.mean_decision_ms();
        rows.push(json!({
            "controller": if kind == ControllerKind::Gnn { "gnn (fitted)" } else { kind.name() },
            "mean": report.mean,
            "std": report.std,
            "sem": report.sem,
            "ms_per_step": ms,
            "per_episode": report.per_episode,
        }));
    }
    Ok(rows)
}
