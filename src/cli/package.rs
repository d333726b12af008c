//! `covplan package`: turn a training run into a shipped model directory (`config.json`,
//! `model.safetensors`, `manifest.json` with the training command, data, seed, commit, evaluation figures,
//! training time and the weights' sha256).

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use covplan::core::scenario::parse_scenarios;
use covplan::eval::evaluate;
use covplan::gnn::sha256_hex;
use covplan::gnn::{GnnController, load_kernel_dir};
use covplan::train::bc::read_train_state;
use covplan::train::parse_demonstrations;
use serde_json::json;

/// Options of `covplan package`.
#[derive(Debug, Args)]
pub(crate) struct PackageCmd {
    /// The `--out` directory of a finished `covplan train` run (its `best/` model is packaged).
    #[arg(long)]
    pub(super) run: PathBuf,
    /// The dataset files the run trained on (hashed and counted into the manifest).
    #[arg(long, num_args = 1.., required = true)]
    pub(super) data: Vec<PathBuf>,
    /// How the datasets were recorded (the `covplan record` command), for the manifest.
    #[arg(long)]
    pub(super) recorded_with: String,
    /// Scenario sets to evaluate the model on (JSON Lines), each in the task given by --eval-task. None
    /// for models an experiment suite evaluates (the manifest then lists no evaluation).
    #[arg(long, num_args = 0..)]
    pub(super) eval: Vec<PathBuf>,
    /// Task of the evaluations: coverage or exploration (22 m sensing).
    #[arg(long, default_value = "coverage", value_parser = super::parse_task)]
    pub(super) eval_task: covplan::core::TaskKind,
    /// Task the model is meant for, recorded in the manifest.
    #[arg(long)]
    pub(super) task: String,
    /// Model directory to write (e.g. `models/coverage-nl19`).
    #[arg(long)]
    pub(super) out: PathBuf,
}

fn read(path: &Path) -> anyhow::Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))
}

pub(crate) fn run(cmd: PackageCmd) -> anyhow::Result<()> {
    let state = read_train_state(&cmd.run)?;
    let best = cmd.run.join("best");
    let kernel = load_kernel_dir(&best)?;
    let options = &state.options;
    let mut data = Vec::new();
    for path in &cmd.data {
        let bytes = read(path)?;
        let text = String::from_utf8_lossy(&bytes);
        let episodes = parse_demonstrations(&text, &path.display().to_string())?.len();
        data.push(json!({
            "file": path.file_name().map(|n| n.to_string_lossy().to_string()),
            "episodes": episodes,
            "sha256": sha256_hex(&bytes),
        }));
    }
    let task = cmd.eval_task.task();
    let mut evaluations = Vec::new();
    for path in &cmd.eval {
        let text =
            String::from_utf8(read(path)?).with_context(|| format!("{}: not UTF-8", path.display()))?;
        let scenarios = parse_scenarios(&text, &path.display().to_string())?;
        let threads = if scenarios.first().is_some_and(|s| s.robots().len() >= 50) { 2 } else { 1 };
        let mut controller = GnnController::new("gnn".into(), kernel.clone().with_threads(threads));
        let report = evaluate(&scenarios, task, &mut controller, 0, |_, _| {})?;
        let set = path.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
        eprintln!(
            "{set} ({}): mean {:.2} ± {:.2} (sem {:.2})",
            report.task, report.mean, report.std, report.sem
        );
        evaluations.push(json!({
            "scenarios": set,
            "task": report.task,
            "episodes": report.episodes,
            "mean": report.mean,
            "std": report.std,
            "sem": report.sem,
        }));
    }
    let best_epoch =
        state.history.iter().filter(|r| r.val_reward >= state.best_val_reward).map(|r| r.epoch).next();
    let arch = options.config.architecture.name();
    let mut command = format!(
        "covplan train --data {} --arch {arch} --k {} --epochs {} --batch {} --lr {} --seed {}",
        cmd.data.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" "),
        options.config.k,
        options.epochs,
        options.batch,
        options.lr,
        options.seed,
    );
    // Shape flags only where the run left the paper's setting, which is also `covplan train`'s default.
    let paper = covplan::gnn::GnnConfig::paper(options.config.architecture, options.config.k);
    if options.config.latent != paper.latent {
        command += &format!(" --latent {}", options.config.latent);
    }
    if options.config.mlp_layers != paper.mlp_layers {
        command += &format!(" --mlp-layers {}", options.config.mlp_layers);
    }
    if options.config.features != covplan::gnn::FeatureSet::Paper {
        command += &format!(" --features {}", options.config.features.name());
    }
    if options.config.aggregation != covplan::gnn::Aggregation::Mean {
        command += &format!(" --aggregation {}", options.config.aggregation.name());
    }
    if options.config.decoder != covplan::gnn::Decoder::Greedy {
        command += &format!(" --decoder {}", options.config.decoder.name());
    }
    if options.loss != covplan::gnn::Loss::Independent {
        command += &format!(" --loss {}", options.loss.name());
    }
    if let Some(init) = &options.init {
        command += &format!(" --init {}", init.display());
    }
    if options.ema > 0.0 {
        command += &format!(" --ema {}", options.ema);
    }
    if options.dagger_rounds > 0 {
        command += &format!(
            " --dagger {} --dagger-epochs {} --dagger-episodes {} --dagger-lookahead {}{}",
            options.dagger_rounds,
            options.dagger_epochs,
            options.dagger_episodes,
            options.dagger_lookahead,
            if options.privileged { " --privileged" } else { "" }
        );
        if options.dagger_cap > 0 {
            command += &format!(" --dagger-cap {}", options.dagger_cap);
        }
        if options.dagger_searches > 1 {
            command += &format!(" --dagger-searches {}", options.dagger_searches);
        }
        if let covplan::train::DaggerTeacher::Rollout { alternatives, margin } = options.dagger_teacher {
            command += &format!(
                " --dagger-teacher rollout --rollout-alternatives {alternatives} --rollout-margin {margin}"
            );
        }
    }
    std::fs::create_dir_all(&cmd.out).with_context(|| format!("cannot create {}", cmd.out.display()))?;
    let config = read(&best.join("config.json"))?;
    let weights = read(&best.join("model.safetensors"))?;
    std::fs::write(cmd.out.join("config.json"), &config)?;
    std::fs::write(cmd.out.join("model.safetensors"), &weights)?;
    let manifest = json!({
        "name": cmd.out.file_name().map(|n| n.to_string_lossy().to_string()),
        "task": cmd.task,
        "architecture": arch,
        "k": options.config.k,
        "latent": options.config.latent,
        "mlp_layers": options.config.mlp_layers,
        "features": options.config.features.name(),
        "parameters": options.config.parameter_count(),
        "training": {
            "command": command,
            "recorded_with": cmd.recorded_with,
            "data": data,
            "seed": options.seed,
            "epochs": state.epochs_done,
            "updates": state.steps,
            "seconds": (state.seconds * 10.0).round() / 10.0,
            "best_epoch": best_epoch,
            "best_validation_reward": state.best_val_reward,
            "history": state.history,
        },
        "commit": env!("COVPLAN_BUILD_COMMIT"),
        "evaluation": evaluations,
        "sha256": {
            "config.json": sha256_hex(&config),
            "model.safetensors": sha256_hex(&weights),
        },
    });
    std::fs::write(cmd.out.join("manifest.json"), serde_json::to_string_pretty(&manifest)? + "\n")?;
    eprintln!("wrote {}", cmd.out.display());
    Ok(())
}
