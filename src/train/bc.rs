//! Behaviour cloning: per-robot cross-entropy against the expert's choice, Adam with an exponential
//! learning-rate decay, batches of graphs as one disjoint union, a validation split by episode, a checkpoint
//! every epoch (resumable) and the best model by validation reward measured in the simulator.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use super::dataset::{
    Demonstration, ExpertView, Sample, demonstration_to_json_line, parse_demonstrations, record_episode,
    samples_of,
};
use crate::core::rng::{derive_seed, seeded};
use crate::eval::evaluate;
use crate::gnn::grad::{self, FlatParams};
use crate::gnn::model::grouped_log_softmax;
use crate::gnn::{
    GnnConfig, GnnController, GnnPolicy, GraphTensors, Kernel, ObsGraph, random_tensors, save_model_dir,
};
use crate::routing::{RecedingHorizonExpert, SolverOptions};
use rayon::prelude::*;

/// Training settings (defaults: the paper's, reference 6.2).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainOptions {
    /// The model to train.
    pub config: GnnConfig,
    /// Passes over the training samples.
    pub epochs: usize,
    /// Graphs per batch.
    pub batch: usize,
    /// Initial learning rate.
    pub lr: f64,
    /// The learning rate is multiplied by this every `decay_steps` updates (continuously).
    pub decay: f64,
    /// See `decay`.
    pub decay_steps: usize,
    /// Seed of the initial weights and the batch order.
    pub seed: u64,
    /// Fraction of episodes held out for validation.
    pub val_fraction: f64,
    /// Compute gradients with candle's autograd on the op-by-op model instead of the hand-written
    /// backward pass (`gnn::grad`). Both give the same gradients (tested); autograd is several times
    /// slower and kept as the reference.
    #[serde(default)]
    pub autograd: bool,
    /// DAgger rounds after behaviour cloning: each rolls the current policy out on training episodes, has
    /// the expert label every state it visits, adds those samples and trains `dagger_epochs` more epochs.
    #[serde(default)]
    pub dagger_rounds: usize,
    /// Epochs after each DAgger round.
    #[serde(default = "default_dagger_epochs")]
    pub dagger_epochs: usize,
    /// Training episodes rolled out per DAgger round (0: all of them).
    #[serde(default)]
    pub dagger_episodes: usize,
    /// DAgger's labelling expert sees the whole map (exploration), as `covplan record --privileged`.
    #[serde(default)]
    pub privileged: bool,
}

fn default_dagger_epochs() -> usize {
    4
}

/// Each DAgger round restarts the learning-rate schedule at this fraction of the initial rate: the
/// behaviour-cloning schedule has decayed to almost nothing by then, and the new samples need real steps.
pub const DAGGER_LR_SCALE: f64 = 0.3;

/// Receives training progress; every method defaults to doing nothing.
pub trait TrainObserver {
    /// After every epoch, with whether it is the best so far.
    fn epoch(&mut self, _report: &EpochReport, _best: bool) {}
    /// After every update: batches done and in the epoch, and the batch loss.
    fn batch(&mut self, _done: usize, _total: usize, _loss: f64) {}
    /// After a DAgger round's rollouts: the round, the episodes and the policy's mean reward on them.
    fn dagger(&mut self, _round: usize, _episodes: usize, _policy_reward: f64) {}
}

impl TrainObserver for () {}

impl TrainOptions {
    /// The paper's schedule for `config`.
    pub fn paper(config: GnnConfig) -> Self {
        Self {
            config,
            epochs: 100,
            batch: 32,
            lr: 1e-3,
            decay: 0.95,
            decay_steps: 200,
            seed: 0,
            val_fraction: 0.1,
            autograd: false,
            dagger_rounds: 0,
            dagger_epochs: default_dagger_epochs(),
            dagger_episodes: 0,
            privileged: false,
        }
    }

    /// Epochs in all: behaviour cloning, then the DAgger rounds'.
    pub fn total_epochs(&self) -> usize {
        self.epochs + self.dagger_rounds * self.dagger_epochs.max(1)
    }

    /// The DAgger round that starts before epoch index `epoch` (0-based), if one does.
    fn round_starting_at(&self, epoch: usize) -> Option<usize> {
        let per = self.dagger_epochs.max(1);
        (epoch >= self.epochs && (epoch - self.epochs).is_multiple_of(per))
            .then(|| (epoch - self.epochs) / per + 1)
    }
}

/// What one epoch did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpochReport {
    /// Epoch number, from 1.
    pub epoch: usize,
    /// Mean training loss.
    pub train_loss: f64,
    /// Mean validation loss.
    pub val_loss: f64,
    /// Mean reward of the policy on the validation episodes, in the simulator.
    pub val_reward: f64,
    /// Wall time of the epoch.
    pub seconds: f64,
    /// Updates so far.
    pub steps: usize,
}

/// The resumable state written next to each checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainState {
    /// The run's options.
    pub options: TrainOptions,
    /// Epochs finished.
    pub epochs_done: usize,
    /// Updates so far.
    pub steps: usize,
    /// Best validation reward so far (the model in `best/`).
    pub best_val_reward: f64,
    /// Every epoch so far.
    pub history: Vec<EpochReport>,
    /// Training wall time so far, over all resumed sessions.
    pub seconds: f64,
    /// The update count at which the current learning-rate schedule started (DAgger restarts it).
    #[serde(default)]
    pub phase_start: usize,
}

/// Reads the training state of the run under `out`.
pub fn read_train_state(out: &Path) -> anyhow::Result<TrainState> {
    let path = checkpoint_dir(out).join("state.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not a training state", path.display()))
}

/// Where training writes: `checkpoint/` (latest, for resuming) and `best/` (a model directory).
pub fn checkpoint_dir(out: &Path) -> PathBuf {
    out.join("checkpoint")
}

/// Trains on `demos`, writing under `out`; resumes from `out/checkpoint` when it exists. DAgger rounds
/// write their labelled rollouts to `out/dagger-<round>.jsonl` and reuse them on resume. Returns the
/// epoch history.
pub fn train(
    demos: &[Demonstration],
    options: &TrainOptions,
    out: &Path,
    observer: &mut dyn TrainObserver,
) -> anyhow::Result<Vec<EpochReport>> {
    options.config.validate().map_err(anyhow::Error::msg)?;
    anyhow::ensure!(options.batch > 0, "batch must be at least 1");
    anyhow::ensure!(!demos.is_empty(), "no demonstrations to train on");
    let dev = Device::Cpu;

    // Split by episode, deterministically.
    let mut order: Vec<usize> = (0..demos.len()).collect();
    order.shuffle(&mut seeded(derive_seed(options.seed, 1)));
    let n_val =
        ((demos.len() as f64 * options.val_fraction).round() as usize).clamp(1, demos.len().max(2) - 1);
    let (val_idx, train_idx) = order.split_at(n_val.min(demos.len() - 1));
    let mut train_samples = Vec::new();
    for &i in train_idx {
        train_samples.extend(samples_of(&demos[i]).map_err(|e| anyhow::anyhow!("episode {i}: {e}"))?);
    }
    let mut val_samples = Vec::new();
    for &i in val_idx {
        val_samples.extend(samples_of(&demos[i]).map_err(|e| anyhow::anyhow!("episode {i}: {e}"))?);
    }
    anyhow::ensure!(!train_samples.is_empty(), "the training split holds no samples");
    let val_scenarios: Vec<_> = val_idx.iter().map(|&i| demos[i].scenario.clone()).collect();
    let task = demos[val_idx[0]].task;

    // Weights: fresh from the seed, or the checkpoint.
    let varmap = VarMap::new();
    {
        let mut data = varmap.data().lock().map_err(|_| anyhow::anyhow!("weight store poisoned"))?;
        for (name, tensor) in random_tensors(&options.config, options.seed)? {
            data.insert(name, Var::from_tensor(&tensor)?);
        }
    }
    let ckpt = checkpoint_dir(out);
    let state_path = ckpt.join("state.json");
    let mut state = if state_path.exists() {
        let text = std::fs::read_to_string(&state_path)
            .with_context(|| format!("cannot read {}", state_path.display()))?;
        let state: TrainState = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a training state", state_path.display()))?;
        anyhow::ensure!(
            state.options.config == options.config,
            "{} was written for another model config; use a fresh --out directory",
            state_path.display()
        );
        let mut varmap_mut = varmap.clone();
        varmap_mut.load(ckpt.join("model.safetensors")).context("loading the checkpoint weights")?;
        // A resume may add epochs or DAgger rounds; the state (and the manifest made from it) records what
        // the run as a whole was asked for, not its first leg.
        TrainState { options: options.clone(), ..state }
    } else {
        TrainState {
            options: options.clone(),
            epochs_done: 0,
            steps: 0,
            best_val_reward: f64::NEG_INFINITY,
            history: Vec::new(),
            seconds: 0.0,
            phase_start: 0,
        }
    };
    // DAgger rounds already started (before a resume) contribute their samples again.
    for round in 1..=options.dagger_rounds {
        let start = options.epochs + (round - 1) * options.dagger_epochs.max(1);
        if start < state.epochs_done {
            let path = dagger_path(out, round);
            let text =
                std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
            for demo in parse_demonstrations(&text, &path.display().to_string())? {
                train_samples
                    .extend(samples_of(&demo).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?);
            }
        }
    }
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let policy = GnnPolicy::new(&options.config, vb)?;
    let params = ParamsAdamW { lr: options.lr, weight_decay: 0.0, eps: 1e-8, ..ParamsAdamW::default() };
    let mut optimizer = AdamW::new(varmap.all_vars(), params)?;

    for epoch in state.epochs_done..options.total_epochs() {
        let started = Instant::now();
        let mut base_lr = options.lr;
        if epoch >= options.epochs {
            base_lr *= DAGGER_LR_SCALE;
        }
        if let Some(round) = options.round_starting_at(epoch) {
            let kernel = Kernel::from_tensors(&options.config, &current_tensors(&varmap)?)?;
            let rollouts = dagger_round(&demos_of(demos, train_idx), options, round, kernel)?;
            let path = dagger_path(out, round);
            let lines: String = rollouts.iter().map(|d| demonstration_to_json_line(d) + "\n").collect();
            std::fs::write(&path, lines).with_context(|| format!("cannot write {}", path.display()))?;
            let mean =
                rollouts.iter().map(|d| f64::from(d.reward)).sum::<f64>() / rollouts.len().max(1) as f64;
            for demo in &rollouts {
                train_samples
                    .extend(samples_of(demo).map_err(|e| anyhow::anyhow!("DAgger round {round}: {e}"))?);
            }
            state.phase_start = state.steps;
            observer.dagger(round, rollouts.len(), mean);
        }
        let mut batch_order: Vec<usize> = (0..train_samples.len()).collect();
        batch_order.shuffle(&mut seeded(derive_seed(options.seed, 100 + epoch as u64)));
        let mut loss_sum = 0.0;
        let batches: Vec<&[usize]> = batch_order.chunks(options.batch).collect();
        for (b, chunk) in batches.iter().enumerate() {
            let since = (state.steps - state.phase_start) as f64;
            let lr = base_lr * options.decay.powf(since / options.decay_steps.max(1) as f64);
            optimizer.set_learning_rate(lr);
            let samples: Vec<&Sample> = chunk.iter().map(|&i| &train_samples[i]).collect();
            let value = if options.autograd {
                let loss = batch_loss(&policy, &samples, &dev)?;
                optimizer.backward_step(&loss)?;
                f64::from(loss.to_scalar::<f32>()?)
            } else {
                training_step(&options.config, &varmap, &samples, &mut optimizer)?
            };
            loss_sum += value;
            state.steps += 1;
            observer.batch(b + 1, batches.len(), value);
        }
        let kernel = Kernel::from_tensors(&options.config, &current_tensors(&varmap)?)?;
        let mut val_loss = 0.0;
        let val_batches: Vec<Vec<(&ObsGraph, &[u32])>> = val_samples
            .chunks(options.batch)
            .map(|c| c.iter().map(|s| (&s.graph, s.labels.as_slice())).collect())
            .collect();
        for chunk in &val_batches {
            val_loss += f64::from(grad::batch_loss(&kernel, chunk)?);
        }
        let mut controller = GnnController::new("validation".into(), kernel);
        let val_reward = evaluate(&val_scenarios, task, &mut controller, options.seed, |_, _| {})?.mean;
        state.seconds += started.elapsed().as_secs_f64();
        let epoch_report = EpochReport {
            epoch: epoch + 1,
            train_loss: loss_sum / batches.len().max(1) as f64,
            val_loss: val_loss / val_batches.len().max(1) as f64,
            val_reward,
            seconds: started.elapsed().as_secs_f64(),
            steps: state.steps,
        };
        let improved = val_reward > state.best_val_reward;
        if improved {
            state.best_val_reward = val_reward;
            save_model_dir(&out.join("best"), &options.config, &current_tensors(&varmap)?)?;
        }
        state.epochs_done = epoch + 1;
        state.history.push(epoch_report.clone());
        std::fs::create_dir_all(&ckpt).with_context(|| format!("cannot create {}", ckpt.display()))?;
        varmap.save(ckpt.join("model.safetensors")).context("writing the checkpoint")?;
        std::fs::write(&state_path, serde_json::to_string_pretty(&state)?)
            .with_context(|| format!("cannot write {}", state_path.display()))?;
        observer.epoch(&epoch_report, improved);
    }
    Ok(state.history)
}

fn dagger_path(out: &Path, round: usize) -> PathBuf {
    out.join(format!("dagger-{round}.jsonl"))
}

fn demos_of<'a>(demos: &'a [Demonstration], idx: &[usize]) -> Vec<&'a Demonstration> {
    idx.iter().map(|&i| &demos[i]).collect()
}

/// One DAgger round: the policy drives on (a seeded choice of) the training episodes and the receding-
/// horizon expert labels every state it visits. Episodes run in parallel; each has its own seed, so the
/// result does not depend on the thread count.
fn dagger_round(
    train_demos: &[&Demonstration],
    options: &TrainOptions,
    round: usize,
    kernel: Kernel,
) -> anyhow::Result<Vec<Demonstration>> {
    let mut order: Vec<usize> = (0..train_demos.len()).collect();
    order.shuffle(&mut seeded(derive_seed(options.seed, 10_000 + round as u64)));
    if options.dagger_episodes > 0 {
        order.truncate(options.dagger_episodes);
    }
    let view = if options.privileged { ExpertView::Privileged } else { ExpertView::Observed };
    let policy = GnnController::new(format!("dagger-{round}"), kernel);
    order
        .par_iter()
        .map(|&i| {
            let demo = train_demos[i];
            let seed = derive_seed(options.seed, (round as u64) << 32 | i as u64);
            let mut expert = RecedingHorizonExpert::new(
                RecedingHorizonExpert::DEFAULT_LOOKAHEAD,
                SolverOptions { seed, threads: 1, ..SolverOptions::default() },
            );
            let mut driver = policy.clone();
            record_episode(&demo.scenario, demo.task, &mut expert, view, Some(&mut driver), seed)
                .map_err(|e| anyhow::anyhow!("DAgger round {round}, episode {}: {e}", demo.scenario.name))
        })
        .collect()
}

/// One update of the weights in `varmap` with the hand-written gradients of `samples`; returns the batch loss.
pub fn training_step(
    cfg: &GnnConfig,
    varmap: &VarMap,
    samples: &[&Sample],
    optimizer: &mut AdamW,
) -> anyhow::Result<f64> {
    let data = varmap.data().lock().map_err(|_| anyhow::anyhow!("weight store poisoned"))?;
    let mut params = FlatParams::new();
    for (name, var) in data.iter() {
        params.insert(name.clone(), var.as_tensor().flatten_all()?.to_vec1::<f32>()?);
    }
    let batch: Vec<(&ObsGraph, &[u32])> = samples.iter().map(|s| (&s.graph, s.labels.as_slice())).collect();
    let (loss, grads) = grad::loss_and_grads(cfg, &params, &batch)?;
    let mut store = GradStore::default();
    for (name, var) in data.iter() {
        let g = grads.get(name).ok_or_else(|| anyhow::anyhow!("no gradient for {name}"))?;
        store.insert(var.as_tensor(), Tensor::from_vec(g.clone(), var.shape(), var.device())?);
    }
    drop(data);
    optimizer.step(&store)?;
    Ok(f64::from(loss))
}

fn current_tensors(varmap: &VarMap) -> anyhow::Result<std::collections::HashMap<String, Tensor>> {
    let data = varmap.data().lock().map_err(|_| anyhow::anyhow!("weight store poisoned"))?;
    Ok(data.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect())
}

/// Mean per-robot cross-entropy of a batch.
pub fn batch_loss(policy: &GnnPolicy, samples: &[&Sample], dev: &Device) -> candle_core::Result<Tensor> {
    let graphs: Vec<_> = samples.iter().map(|s| &s.graph).collect();
    let tensors = GraphTensors::batch(&graphs, dev)?;
    let logits = policy.forward(&tensors)?;
    let (mut group, mut picked) = (Vec::new(), Vec::new());
    let (mut robot_base, mut cand_base) = (0u32, 0u32);
    for s in samples {
        let offsets = &s.graph.candidate_offsets;
        for r in 0..s.graph.n_robots {
            for _ in offsets[r]..offsets[r + 1] {
                group.push(robot_base + r as u32);
            }
            picked.push(cand_base + offsets[r] + s.labels[r]);
        }
        robot_base += s.graph.n_robots as u32;
        cand_base += *offsets.last().unwrap_or(&0);
    }
    let n_groups = robot_base as usize;
    let group = Tensor::from_vec(group.clone(), group.len(), dev)?;
    let picked = Tensor::from_vec(picked.clone(), picked.len(), dev)?;
    let log_probs = grouped_log_softmax(&logits, &group, n_groups)?;
    log_probs.index_select(&picked, 0)?.mean_all()?.neg()
}
