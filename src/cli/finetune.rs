//! `covplan finetune`: policy-gradient fine-tuning of a trained model with the simulator's reward.

use std::path::PathBuf;

use clap::Args;
use covplan::train::{FinetuneObserver, FinetuneOptions, IterationReport, Method, finetune};

use super::map_source::load_scenarios;

/// Options of `covplan finetune`.
#[derive(Debug, Args)]
pub(crate) struct FinetuneCmd {
    /// The model directory to start from (e.g. `models/coverage-nl19-v2`).
    #[arg(long)]
    pub(super) init: PathBuf,
    /// Task: coverage or exploration.
    #[arg(long, default_value = "coverage", value_parser = super::parse_task)]
    pub(super) task: covplan::core::TaskKind,
    /// Training scenarios (JSON Lines, e.g. from `covplan scenarios`), rolled out by the policy.
    #[arg(long)]
    pub(super) scenarios: PathBuf,
    /// Validation scenarios (seeds disjoint from the training ones and from any set you report on); the
    /// model kept is the one with the best mean reward on them.
    #[arg(long)]
    pub(super) val: PathBuf,
    /// Iterations: rollouts, updates, validation.
    #[arg(long, default_value_t = 20)]
    pub(super) iterations: usize,
    /// Training scenarios per iteration.
    #[arg(long, default_value_t = 32)]
    pub(super) scenarios_per_iteration: usize,
    /// Sampled rollouts per scenario (the baseline is the group's mean).
    #[arg(long, default_value_t = 8)]
    pub(super) group: usize,
    /// Sampling temperature of the rollouts.
    #[arg(long, default_value_t = 1.0)]
    pub(super) temperature: f32,
    /// Adam's learning rate.
    #[arg(long, default_value_t = 1e-4)]
    pub(super) lr: f64,
    /// Steps (graphs) per update.
    #[arg(long, default_value_t = 256)]
    pub(super) batch: usize,
    /// What the rollouts teach: self-imitation (the best rollout of each scenario, when it beats the
    /// deterministic policy) or reinforce (every step, weighted by its advantage).
    #[arg(long, default_value = "self-imitation", value_parser = parse_method)]
    pub(super) method: Method,
    /// Expert demonstrations (from `covplan record`) whose cross-entropy is mixed into every update.
    #[arg(long, num_args = 0..)]
    pub(super) anchor: Vec<PathBuf>,
    /// Weight of the anchor's cross-entropy (0: none).
    #[arg(long, default_value_t = 0.0)]
    pub(super) anchor_weight: f32,
    /// Seed of the scenario order, the sampling and the update order.
    #[arg(long, default_value_t = 0)]
    pub(super) seed: u64,
    /// Output directory: `checkpoint/` (resumed when present) and `best/` (the model to ship).
    #[arg(long)]
    pub(super) out: PathBuf,
}

fn parse_method(text: &str) -> Result<Method, String> {
    Method::parse(text).ok_or_else(|| {
        let known: Vec<&str> = Method::ALL.iter().map(|m| m.name()).collect();
        format!("`{text}`: expected one of {}", known.join(", "))
    })
}

pub(crate) fn run(cmd: FinetuneCmd) -> anyhow::Result<()> {
    let train = load_scenarios(&cmd.scenarios)?;
    let val = load_scenarios(&cmd.val)?;
    let anchor = super::train::read_demonstrations(&cmd.anchor)?;
    let options = FinetuneOptions {
        iterations: cmd.iterations,
        scenarios_per_iteration: cmd.scenarios_per_iteration,
        group: cmd.group,
        temperature: cmd.temperature,
        lr: cmd.lr,
        batch: cmd.batch,
        seed: cmd.seed,
        method: cmd.method,
        anchor_weight: cmd.anchor_weight,
        ..FinetuneOptions::new(cmd.init.clone())
    };
    eprintln!(
        "fine-tuning {} on {} scenarios ({} validation), {} iterations -> {}",
        cmd.init.display(),
        train.len(),
        val.len(),
        cmd.iterations,
        cmd.out.display()
    );
    let mut observer = Printer { started: std::time::Instant::now(), done: 0, total: cmd.iterations };
    let history = finetune(&train, &anchor, &val, cmd.task.task(), &options, &cmd.out, &mut observer)?;
    let best = history.iter().map(|r| r.val_reward).fold(f64::NEG_INFINITY, f64::max);
    eprintln!(
        "done: {} iterations, best validation reward {best:.2}; model in {}",
        history.len(),
        cmd.out.join("best").display()
    );
    Ok(())
}

/// Prints each iteration with an estimate of the time left.
struct Printer {
    started: std::time::Instant,
    done: usize,
    total: usize,
}

impl FinetuneObserver for Printer {
    fn start(&mut self, init_val_reward: f64) {
        eprintln!("init model: validation reward {init_val_reward:.2}");
    }

    fn iteration(&mut self, r: &IterationReport, best: bool) {
        self.done += 1;
        let per = self.started.elapsed().as_secs_f64() / self.done as f64;
        let left = per * self.total.saturating_sub(r.iteration) as f64;
        eprintln!(
            "iteration {:3}: rollouts {:.2}, val reward {:.2}{}, {:.1} s (about {:.0} s left)",
            r.iteration,
            r.rollout_reward,
            r.val_reward,
            if best { " (best)" } else { "" },
            r.seconds,
            left
        );
    }
}
