//! `covplan ablation`: the policy-ablation suite. Every variant of the learned policy (a model directory
//! per task, listed in a JSON file with the change it makes) is measured on the shared benchmark sets, and
//! the figures go to `NAME.csv` (also the resume state) and a Markdown table with training and inference
//! time.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use covplan::core::TaskKind;
use covplan::eval::evaluate;
use covplan::gnn::{GnnController, weights_version};
use covplan::registry::{ensemble_members, load_ensemble};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use super::experiment::{read_done, write_rows};
use super::map_source::load_scenarios;

/// Options of `covplan ablation`.
#[derive(Debug, Args)]
pub(crate) struct AblationCmd {
    /// The variants: `{"variants": [{"name", "change", "coverage": DIR, "exploration": DIR}, ...]}`, model
    /// directories relative to the working directory (run from the repository root, as the suites are);
    /// `DIR+DIR` is an ensemble of them (see `covplan eval --model`).
    #[arg(long, default_value = "docs/results/policy-ablation.json")]
    variants: PathBuf,
    /// The shared data folder (its `bench/scenarios`).
    #[arg(long, default_value = "../shared")]
    shared: PathBuf,
    /// Output directory: `policy-ablation.csv` (a row is reused while its model's weights are unchanged)
    /// and `policy-ablation.md`.
    #[arg(long, default_value = "docs/results")]
    out: PathBuf,
    /// Only these sets (default: all four).
    #[arg(long, num_args = 1..)]
    sets: Vec<String>,
}

/// The sets every variant is measured on: the scenario file's name and the task.
const SETS: [(&str, TaskKind); 4] = [
    ("arl-sub-4r", TaskKind::Coverage),
    ("arl-sub-4r", TaskKind::Exploration),
    ("arl-full-10r", TaskKind::Coverage),
    ("arl-explorefull-100r", TaskKind::Coverage),
];

#[derive(Debug, Deserialize)]
struct Variants {
    variants: Vec<Variant>,
}

#[derive(Debug, Deserialize)]
struct Variant {
    name: String,
    change: String,
    coverage: Option<PathBuf>,
    exploration: Option<PathBuf>,
}

impl Variant {
    fn model(&self, task: TaskKind) -> Option<&PathBuf> {
        match task {
            TaskKind::Coverage => self.coverage.as_ref(),
            TaskKind::Exploration => self.exploration.as_ref(),
        }
    }
}

/// One variant on one set.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Row {
    variant: String,
    set: String,
    task: String,
    model: String,
    /// sha256 prefix of the weights: a row is stale once they change.
    version: String,
    episodes: usize,
    mean: f64,
    sem: f64,
    ms_per_step: f64,
    /// Training wall time of the model, from its manifest or its run's state (empty when unknown).
    train_seconds: Option<f64>,
}

/// The training time a model directory records: its manifest's, or, for a run's `best/`, the run's state
/// (a `covplan train` or a `covplan finetune` run).
fn train_seconds(dir: &Path) -> Option<f64> {
    let read = |p: PathBuf| -> Option<serde_json::Value> {
        serde_json::from_str(&std::fs::read_to_string(p).ok()?).ok()
    };
    if let Some(m) = read(dir.join("manifest.json")) {
        return m["training"]["seconds"].as_f64();
    }
    let checkpoint = dir.parent()?.join("checkpoint");
    read(checkpoint.join("state.json")).or_else(|| read(checkpoint.join("finetune.json")))?["seconds"]
        .as_f64()
}

pub(crate) fn run(cmd: AblationCmd) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&cmd.variants)
        .with_context(|| format!("cannot read {}", cmd.variants.display()))?;
    let list: Variants = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a variants file", cmd.variants.display()))?;
    // `--sets` names a set (all its tasks) or `set:task`.
    let names = |x: &str, set: &str, task: TaskKind| x == set || x == format!("{set}:{}", task.name());
    if let Some(unknown) = cmd.sets.iter().find(|x| !SETS.iter().any(|&(s, t)| names(x, s, t))) {
        let all: Vec<String> = SETS.iter().map(|(s, t)| format!("{s}:{}", t.name())).collect();
        anyhow::bail!("--sets: `{unknown}` is none of {} (a name alone means all its tasks)", all.join(", "));
    }
    let sets: Vec<(&str, TaskKind)> = SETS
        .iter()
        .copied()
        .filter(|&(s, t)| cmd.sets.is_empty() || cmd.sets.iter().any(|x| names(x, s, t)))
        .collect();
    std::fs::create_dir_all(&cmd.out).with_context(|| format!("cannot create {}", cmd.out.display()))?;
    let csv_path = cmd.out.join("policy-ablation.csv");
    let mut rows: Vec<Row> = read_done(&csv_path)?;
    let bar = ProgressBar::new((list.variants.len() * sets.len()) as u64);
    bar.set_style(ProgressStyle::with_template(
        "ablation [{bar:30}] {pos}/{len} runs, {msg} ({elapsed}, eta {eta})",
    )?);
    for variant in &list.variants {
        for &(set, kind) in &sets {
            bar.inc(1);
            let Some(dir) = variant.model(kind) else { continue };
            // `A+B` names an ensemble of model directories; its version covers every member's weights.
            let model = dir.display().to_string();
            let members = ensemble_members(&model);
            let mut weights = Vec::new();
            for member in &members {
                let file = Path::new(member).join("model.safetensors");
                weights.extend(
                    std::fs::read(&file)
                        .with_context(|| format!("variant {}: no model in {member}", variant.name))?,
                );
            }
            let version = weights_version(&weights);
            let same = |r: &Row| r.variant == variant.name && r.set == set && r.task == kind.name();
            if rows.iter().any(|r| same(r) && r.version == version) {
                continue;
            }
            bar.set_message(format!("{} on {set} ({})", variant.name, kind.name()));
            let scenarios = load_scenarios(&cmd.shared.join(format!("bench/scenarios/{set}.jsonl")))?;
            let kernels =
                load_ensemble(&model).map_err(|e| anyhow::anyhow!("variant {}: {e}", variant.name))?;
            let mut controller = GnnController::ensemble(variant.name.clone(), kernels);
            let report = evaluate(&scenarios, kind.task(), &mut controller, 0, |_, _| {})?;
            rows.retain(|r| !same(r));
            rows.push(Row {
                variant: variant.name.clone(),
                set: set.to_string(),
                task: kind.name().to_string(),
                model: model.clone(),
                version,
                episodes: report.episodes,
                mean: report.mean,
                sem: report.sem,
                ms_per_step: report.mean_decision_ms(),
                // An ensemble took its members' training.
                train_seconds: members.iter().map(|m| train_seconds(Path::new(m))).sum(),
            });
            write_rows(&csv_path, &rows)?;
        }
    }
    bar.finish_and_clear();
    let order = |r: &Row| {
        let v = list.variants.iter().position(|v| v.name == r.variant).unwrap_or(usize::MAX);
        let s = SETS.iter().position(|(s, t)| *s == r.set && t.name() == r.task).unwrap_or(usize::MAX);
        (v, s)
    };
    rows.retain(|r| order(r).0 != usize::MAX);
    rows.sort_by_key(order);
    write_rows(&csv_path, &rows)?;
    let table = markdown(&list.variants, &rows);
    std::fs::write(cmd.out.join("policy-ablation.md"), &table)?;
    print!("{table}");
    Ok(())
}

/// One line per variant: its change, the four sets' mean ± SEM, the training times and the per-step time.
fn markdown(variants: &[Variant], rows: &[Row]) -> String {
    let mut out = String::from(
        "| variant | change | arl-sub-4r coverage | arl-sub-4r exploration | arl-full-10r coverage | \
         arl-explorefull-100r coverage | training (coverage / exploration) | ms per step (4 / 100 robots) |\n\
         |---|---|---|---|---|---|---|---|\n",
    );
    let minutes = |s: Option<f64>| s.map_or("?".to_string(), |s| format!("{:.0} min", s / 60.0));
    for v in variants {
        let find = |set: &str, task: TaskKind| {
            rows.iter().find(|r| r.variant == v.name && r.set == set && r.task == task.name())
        };
        let cells: Vec<String> = SETS
            .iter()
            .map(|&(s, t)| find(s, t).map_or(String::new(), |r| format!("{:.2} ± {:.2}", r.mean, r.sem)))
            .collect();
        let cov = find("arl-sub-4r", TaskKind::Coverage);
        let exp = find("arl-sub-4r", TaskKind::Exploration);
        let train = format!(
            "{} / {}",
            cov.map_or("-".into(), |r| minutes(r.train_seconds)),
            exp.map_or("-".into(), |r| minutes(r.train_seconds))
        );
        let big = find("arl-explorefull-100r", TaskKind::Coverage);
        let ms = format!(
            "{} / {}",
            cov.map_or("-".into(), |r| format!("{:.2}", r.ms_per_step)),
            big.map_or("-".into(), |r| format!("{:.2}", r.ms_per_step))
        );
        out += &format!("| {} | {} | {} | {train} | {ms} |\n", v.name, v.change, cells.join(" | "));
    }
    out
}
