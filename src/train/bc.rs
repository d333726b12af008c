//! Behaviour cloning: per-robot cross-entropy against the expert's choice, Adam with an exponential
//! learning-rate decay, batches of graphs as one disjoint union, a validation split by episode, a checkpoint
//! every epoch (resumable) and the best model by validation reward measured in the simulator.

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use rand::seq::{IndexedRandom, SliceRandom};
use serde::{Deserialize, Serialize};

use super::dataset::{
    Demonstration, ExpertView, Sample, demonstration_to_json_line, parse_demonstrations, record_episode,
    samples_of,
};
use crate::control::Controller;
use crate::core::TaskKind;
use crate::core::rng::{derive_seed, seeded};
use crate::eval::evaluate;
use crate::gnn::grad::{self, FlatParams};
use crate::gnn::model::grouped_log_softmax;
use crate::gnn::team_loss::team_coverage;
use crate::gnn::{
    GnnConfig, GnnController, GnnPolicy, GraphTensors, Kernel, Loss, ObsGraph, RolloutTeacher,
    load_checked_tensors, random_tensors, save_model_dir,
};
use crate::routing::{MAX_SEARCHES, RecedingHorizonExpert, SolverOptions};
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
    /// Lookahead H of the receding-horizon expert that labels DAgger states (capped by the moves left):
    /// 19 is the paper's; the moves of a whole episode make it replan everything left, like the
    /// open-loop expert the demonstrations come from.
    #[serde(default = "default_dagger_lookahead")]
    pub dagger_lookahead: u32,
    /// Independent searches of the labelling expert per state (each with its own derived seed; the plan
    /// that covers the most wins): 1 is one search. Why: on the 4-robot validation windows the H = 19
    /// expert with the best of 4 searches collects about 2 more than with one, where 5 times the
    /// iterations of one search buy about 1.
    #[serde(default = "default_dagger_searches")]
    pub dagger_searches: usize,
    /// A model directory (of the same config) whose weights the run starts from instead of fresh ones.
    #[serde(default)]
    pub init: Option<PathBuf>,
    /// Samples per DAgger epoch at most (0: all): the newest round's samples and a seeded draw of the
    /// older ones. Without a cap each epoch runs over the whole growing aggregate, and the later rounds
    /// of a long run cost three times the first.
    #[serde(default)]
    pub dagger_cap: usize,
    /// Who labels the DAgger states.
    #[serde(default)]
    pub dagger_teacher: DaggerTeacher,
    /// Decay of an exponential moving average of the weights (0: none). With one, the average is the
    /// policy: validation, DAgger's rollouts and the best model use it, while the optimiser steps the
    /// raw weights. Why: the validation reward of the raw weights swings by several points from epoch to
    /// epoch as the last batches pull them about, and the best epoch is picked by it.
    #[serde(default)]
    pub ema: f64,
    /// What the updates minimise: each robot's cross-entropy, or the team's over its conflict-free joint
    /// moves ([`Loss::Team`], the distribution the joint decoder maximises).
    #[serde(default)]
    pub loss: Loss,
}

/// Who labels the states of a DAgger round.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DaggerTeacher {
    /// The receding-horizon expert (lookahead `dagger_lookahead`).
    #[default]
    Expert,
    /// The current policy improved by rollouts ([`RolloutTeacher`]); coverage only.
    Rollout {
        /// Candidates tried per robot besides the policy's own choice.
        alternatives: usize,
        /// How much more an alternative must collect than the policy's move to replace it (at least 1;
        /// 1 in training states written before the option).
        #[serde(default = "default_margin")]
        margin: u32,
    },
}

fn default_margin() -> u32 {
    1
}

fn default_dagger_epochs() -> usize {
    4
}

fn default_dagger_searches() -> usize {
    1
}

fn default_dagger_lookahead() -> u32 {
    RecedingHorizonExpert::DEFAULT_LOOKAHEAD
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
            dagger_lookahead: default_dagger_lookahead(),
            dagger_searches: default_dagger_searches(),
            init: None,
            dagger_cap: 0,
            dagger_teacher: DaggerTeacher::Expert,
            ema: 0.0,
            loss: Loss::Independent,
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
    /// Under a team loss: the share of the training samples' robots in groups that share candidates
    /// which are past the enumeration bound or whose labels break the move rule (the groups
    /// [`Loss::Team`] scores robot by robot), over every sample the run has so far.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub team_fallback: Option<f64>,
    /// Under a team loss: the part of `team_fallback` from labels that break the move rule (the rest is
    /// groups past the enumeration bound), as a share of the same robots.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub team_rule_breaking: Option<f64>,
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

/// Why training failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The options or the data cannot be trained on.
    #[error("{0}")]
    Invalid(String),
    /// A file of the run could not be read or written.
    #[error("{file}: {reason}")]
    Io {
        /// The file.
        file: String,
        /// What failed.
        reason: String,
    },
    /// The model failed (weights, candle).
    #[error(transparent)]
    Gnn(#[from] crate::gnn::GnnError),
    /// candle failed.
    #[error("model error: {0}")]
    Candle(#[from] candle_core::Error),
    /// A demonstration file is malformed.
    #[error(transparent)]
    Data(#[from] crate::core::CoreError),
    /// The validation rollouts failed.
    #[error("validation: {0}")]
    Eval(#[from] crate::eval::EvalError),
}

/// Training's result alias.
pub type Result<T> = std::result::Result<T, TrainError>;

pub(super) fn io_error(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Io { file: path.display().to_string(), reason: e.to_string() }
}

pub(super) fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| io_error(path, e))
}

/// Reads the training state of the run under `out`.
pub fn read_train_state(out: &Path) -> Result<TrainState> {
    let path = checkpoint_dir(out).join("state.json");
    serde_json::from_str(&read_text(&path)?)
        .map_err(|e| io_error(&path, format!("not a training state: {e}")))
}

/// Where training writes: `checkpoint/` (latest, for resuming) and `best/` (a model directory).
pub fn checkpoint_dir(out: &Path) -> PathBuf {
    out.join("checkpoint")
}

/// The episodes split into training and validation, and their samples.
struct Split<'a> {
    train: Vec<&'a Demonstration>,
    train_samples: Vec<Sample>,
    val_samples: Vec<Sample>,
    val_scenarios: Vec<crate::core::Scenario>,
    task: crate::core::Task,
}

/// Splits `demos` by episode, deterministically from the seed, and rebuilds their samples.
fn split<'a>(demos: &'a [Demonstration], options: &TrainOptions) -> Result<Split<'a>> {
    let mut order: Vec<usize> = (0..demos.len()).collect();
    order.shuffle(&mut seeded(derive_seed(options.seed, 1)));
    let n_val =
        ((demos.len() as f64 * options.val_fraction).round() as usize).clamp(1, demos.len().max(2) - 1);
    let (val_idx, train_idx) = order.split_at(n_val.min(demos.len() - 1));
    let samples = |idx: &[usize]| -> Result<Vec<Sample>> {
        let mut out = Vec::new();
        for &i in idx {
            out.extend(
                samples_of(&demos[i], options.config.features)
                    .map_err(|e| TrainError::Invalid(format!("episode {i}: {e}")))?,
            );
        }
        Ok(out)
    };
    let split = Split {
        train: demos_of(demos, train_idx),
        train_samples: samples(train_idx)?,
        val_samples: samples(val_idx)?,
        val_scenarios: val_idx.iter().map(|&i| demos[i].scenario.clone()).collect(),
        task: demos[val_idx[0]].task,
    };
    if split.train_samples.is_empty() {
        return Err(TrainError::Invalid("the training split holds no samples".into()));
    }
    Ok(split)
}

/// The run's weights and state on disk: `checkpoint/model.safetensors` and the state file
/// (`checkpoint/state.json` for training, another name for another kind of run).
pub(super) struct Checkpoint {
    dir: PathBuf,
    pub(super) state_path: PathBuf,
}

impl Checkpoint {
    fn of(out: &Path) -> Self {
        Self::named(out, "state.json")
    }

    /// The checkpoint under `out` whose state is in `state_file`.
    pub(super) fn named(out: &Path, state_file: &str) -> Self {
        let dir = checkpoint_dir(out);
        Self { state_path: dir.join(state_file), dir }
    }

    /// Loads the checkpoint's weights into `varmap`.
    pub(super) fn load_weights(&self, varmap: &VarMap) -> Result<()> {
        let weights = self.dir.join("model.safetensors");
        varmap.clone().load(&weights).map_err(|e| io_error(&weights, format!("loading the checkpoint: {e}")))
    }

    /// The state to go on from: the checkpoint's (its weights loaded into `varmap`) or a fresh one.
    fn load_or_start(&self, options: &TrainOptions, varmap: &VarMap) -> Result<TrainState> {
        if !self.state_path.exists() {
            return Ok(TrainState {
                options: options.clone(),
                epochs_done: 0,
                steps: 0,
                best_val_reward: f64::NEG_INFINITY,
                history: Vec::new(),
                seconds: 0.0,
                phase_start: 0,
            });
        }
        let state: TrainState = serde_json::from_str(&read_text(&self.state_path)?)
            .map_err(|e| io_error(&self.state_path, format!("not a training state: {e}")))?;
        if state.options.config != options.config {
            return Err(TrainError::Invalid(format!(
                "{} was written for another model config; use a fresh --out directory",
                self.state_path.display()
            )));
        }
        self.load_weights(varmap)?;
        // A resume may add epochs or DAgger rounds; the state (and the manifest made from it) records what
        // the run as a whole was asked for, not its first leg.
        Ok(TrainState { options: options.clone(), ..state })
    }

    /// Where the moving average of the weights is kept.
    fn average_path(&self) -> PathBuf {
        self.dir.join("average.safetensors")
    }

    /// Writes the moving average of the weights.
    fn save_average(&self, average: &Average) -> Result<()> {
        std::fs::create_dir_all(&self.dir).map_err(|e| io_error(&self.dir, e))?;
        average.save(&self.average_path())
    }

    /// Writes the weights of `varmap` and `state`.
    pub(super) fn save(&self, varmap: &VarMap, state: &impl Serialize) -> Result<()> {
        std::fs::create_dir_all(&self.dir).map_err(|e| io_error(&self.dir, e))?;
        let weights = self.dir.join("model.safetensors");
        varmap.save(&weights).map_err(|e| io_error(&weights, e))?;
        let json = serde_json::to_string_pretty(state).map_err(|e| io_error(&self.state_path, e))?;
        std::fs::write(&self.state_path, json).map_err(|e| io_error(&self.state_path, e))
    }
}

/// The samples of the DAgger rounds that started before a resume, from their files, and how many of
/// them the last of those rounds added.
fn resumed_dagger_samples(
    out: &Path,
    options: &TrainOptions,
    epochs_done: usize,
) -> Result<(Vec<Sample>, usize)> {
    let mut samples = Vec::new();
    let mut newest = 0;
    for round in 1..=options.dagger_rounds {
        let start = options.epochs + (round - 1) * options.dagger_epochs.max(1);
        if start < epochs_done {
            let before = samples.len();
            let path = dagger_path(out, round);
            for demo in parse_demonstrations(&read_text(&path)?, &path.display().to_string())? {
                samples.extend(
                    samples_of(&demo, options.config.features)
                        .map_err(|e| TrainError::Invalid(format!("{}: {e}", path.display())))?,
                );
            }
            newest = samples.len() - before;
        }
    }
    Ok((samples, newest))
}

/// One DAgger round before an epoch: rolls the policy's weights `tensors` out, has the expert label the
/// states, writes the rollouts to their file and returns their samples and the policy's mean reward.
fn dagger_step(
    out: &Path,
    split: &Split<'_>,
    options: &TrainOptions,
    round: usize,
    tensors: &std::collections::HashMap<String, Tensor>,
) -> Result<(Vec<Sample>, usize, f64)> {
    let kernel = Kernel::from_tensors(&options.config, tensors)?;
    let rollouts = dagger_round(&split.train, options, round, kernel)?;
    let path = dagger_path(out, round);
    let lines: String = rollouts.iter().map(|d| demonstration_to_json_line(d) + "\n").collect();
    std::fs::write(&path, lines).map_err(|e| io_error(&path, e))?;
    let mean = rollouts.iter().map(|d| f64::from(d.reward)).sum::<f64>() / rollouts.len().max(1) as f64;
    let mut samples = Vec::new();
    for demo in &rollouts {
        samples.extend(
            samples_of(demo, options.config.features)
                .map_err(|e| TrainError::Invalid(format!("DAgger round {round}: {e}")))?,
        );
    }
    Ok((samples, rollouts.len(), mean))
}

/// The weights, the candle model over them, the optimiser and the weights' moving average.
struct Learner {
    varmap: VarMap,
    policy: GnnPolicy,
    optimizer: AdamW,
    average: Option<Average>,
}

impl Learner {
    /// The policy's weights: the moving average when the run keeps one, else the raw weights.
    fn policy_tensors(&self) -> Result<std::collections::HashMap<String, Tensor>> {
        match &self.average {
            Some(average) => average.tensors(),
            None => current_tensors(&self.varmap),
        }
    }
}

/// An exponential moving average of the weights ([`TrainOptions::ema`]).
struct Average {
    decay: f64,
    /// Per variable its shape and averaged values.
    values: std::collections::BTreeMap<String, (Vec<usize>, Vec<f32>)>,
}

impl Average {
    /// Starts at `tensors`.
    fn of(decay: f64, tensors: &std::collections::HashMap<String, Tensor>) -> Result<Self> {
        let mut values = std::collections::BTreeMap::new();
        for (name, t) in tensors {
            values.insert(name.clone(), (t.dims().to_vec(), t.flatten_all()?.to_vec1::<f32>()?));
        }
        Ok(Self { decay, values })
    }

    /// The effective decay after `steps` updates: `min(decay, (1 + steps) / (10 + steps))`, so that the
    /// first updates are not averaged with the random initial weights for thousands of steps.
    fn decay_after(&self, steps: usize) -> f32 {
        self.decay.min((1 + steps) as f64 / (10 + steps) as f64) as f32
    }

    /// Folds the weights of `varmap` after update number `steps` into the average.
    fn update(&mut self, varmap: &VarMap, steps: usize) -> Result<()> {
        let d = self.decay_after(steps);
        let data = varmap.data().lock().map_err(|_| TrainError::Invalid("weight store poisoned".into()))?;
        for (name, var) in data.iter() {
            let (_, avg) = self
                .values
                .get_mut(name)
                .ok_or_else(|| TrainError::Invalid(format!("no average for {name}")))?;
            for (a, x) in avg.iter_mut().zip(var.as_tensor().flatten_all()?.to_vec1::<f32>()?) {
                *a = d * *a + (1.0 - d) * x;
            }
        }
        Ok(())
    }

    /// The average as tensors.
    fn tensors(&self) -> Result<std::collections::HashMap<String, Tensor>> {
        let mut out = std::collections::HashMap::new();
        for (name, (shape, values)) in &self.values {
            out.insert(name.clone(), Tensor::from_vec(values.clone(), shape.as_slice(), &Device::Cpu)?);
        }
        Ok(out)
    }

    /// Writes the average to `path`.
    fn save(&self, path: &Path) -> Result<()> {
        candle_core::safetensors::save(&self.tensors()?, path).map_err(|e| io_error(path, e))
    }

    /// The average in `path`.
    fn load(decay: f64, path: &Path) -> Result<Self> {
        let tensors = candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| io_error(path, format!("loading the weights' average: {e}")))?;
        Self::of(decay, &tensors)
    }
}

/// Which samples a DAgger epoch trains on under `cap` (0: all): the `newest` last ones, then a seeded
/// draw of the others up to the cap.
fn capped_order(len: usize, newest: usize, cap: usize, rng: &mut crate::core::rng::CoreRng) -> Vec<usize> {
    if cap == 0 || len <= cap {
        return (0..len).collect();
    }
    let newest = newest.min(len);
    let mut order: Vec<usize> = (len - newest..len).collect();
    order.truncate(cap);
    let older: Vec<usize> = (0..len - newest).collect();
    order.extend(older.choose_multiple(rng, cap - order.len()).copied());
    order
}

/// One epoch of updates over `samples` in a seeded order (a DAgger epoch over at most
/// `options.dagger_cap` of them, the `newest` last ones first); returns the mean batch loss.
fn epoch_step(
    learner: &mut Learner,
    samples: &[Sample],
    newest: usize,
    options: &TrainOptions,
    epoch: usize,
    state: &mut TrainState,
    observer: &mut dyn TrainObserver,
) -> Result<f64> {
    let dagger = epoch >= options.epochs;
    let base_lr = if dagger { options.lr * DAGGER_LR_SCALE } else { options.lr };
    let mut rng = seeded(derive_seed(options.seed, 100 + epoch as u64));
    let cap = if dagger { options.dagger_cap } else { 0 };
    let mut batch_order = capped_order(samples.len(), newest, cap, &mut rng);
    batch_order.shuffle(&mut rng);
    let mut loss_sum = 0.0;
    let batches: Vec<&[usize]> = batch_order.chunks(options.batch).collect();
    for (b, chunk) in batches.iter().enumerate() {
        let since = (state.steps - state.phase_start) as f64;
        let lr = base_lr * options.decay.powf(since / options.decay_steps.max(1) as f64);
        learner.optimizer.set_learning_rate(lr);
        let batch: Vec<&Sample> = chunk.iter().map(|&i| &samples[i]).collect();
        let value = if options.autograd {
            let loss = batch_loss(&learner.policy, &batch, &Device::Cpu)?;
            learner.optimizer.backward_step(&loss)?;
            f64::from(loss.to_scalar::<f32>()?)
        } else {
            training_step(&options.config, &learner.varmap, &batch, options.loss, &mut learner.optimizer)?
        };
        loss_sum += value;
        state.steps += 1;
        if let Some(average) = &mut learner.average {
            average.update(&learner.varmap, state.steps)?;
        }
        observer.batch(b + 1, batches.len(), value);
    }
    Ok(loss_sum / batches.len().max(1) as f64)
}

/// The validation loss and the validation reward in the simulator, of the policy's weights `tensors`.
fn validation_step(
    tensors: &std::collections::HashMap<String, Tensor>,
    split: &Split<'_>,
    options: &TrainOptions,
) -> Result<(f64, f64)> {
    let kernel = Kernel::from_tensors(&options.config, tensors)?;
    let val_batches: Vec<Vec<(&ObsGraph, &[u32])>> = split
        .val_samples
        .chunks(options.batch)
        .map(|c| c.iter().map(|s| (&s.graph, s.labels.as_slice())).collect())
        .collect();
    let mut val_loss = 0.0;
    for chunk in &val_batches {
        val_loss += f64::from(grad::batch_loss(&kernel, chunk, options.loss)?);
    }
    let mut controller = GnnController::new("validation".into(), kernel);
    let reward = evaluate(&split.val_scenarios, split.task, &mut controller, options.seed, |_, _| {})?.mean;
    Ok((val_loss / val_batches.len().max(1) as f64, reward))
}

/// Trains on `demos`, writing under `out`; resumes from `out/checkpoint` when it exists. DAgger rounds
/// write their labelled rollouts to `out/dagger-<round>.jsonl` and reuse them on resume. Returns the
/// epoch history.
pub fn train(
    demos: &[Demonstration],
    options: &TrainOptions,
    out: &Path,
    observer: &mut dyn TrainObserver,
) -> Result<Vec<EpochReport>> {
    options.config.validate().map_err(TrainError::Invalid)?;
    if options.batch == 0 {
        return Err(TrainError::Invalid("batch must be at least 1".into()));
    }
    if !(0.0..1.0).contains(&options.ema) {
        return Err(TrainError::Invalid(format!("ema: the decay must be in [0, 1), not {}", options.ema)));
    }
    if !(1..=MAX_SEARCHES).contains(&options.dagger_searches) {
        return Err(TrainError::Invalid(format!(
            "dagger_searches: the expert runs 1 to {MAX_SEARCHES} searches per label, not {}",
            options.dagger_searches
        )));
    }
    if demos.is_empty() {
        return Err(TrainError::Invalid("no demonstrations to train on".into()));
    }
    if options.autograd && options.loss != Loss::Independent {
        return Err(TrainError::Invalid(format!(
            "loss: the {} loss has only the hand-written backward pass; drop --autograd",
            options.loss.name()
        )));
    }
    if let DaggerTeacher::Rollout { alternatives, margin } = options.dagger_teacher {
        if alternatives == 0 || margin == 0 {
            return Err(TrainError::Invalid(
                "the rollout teacher needs at least 1 alternative and a margin of at least 1".into(),
            ));
        }
        if let Some(demo) = demos.iter().find(|d| d.task.kind() != TaskKind::Coverage) {
            return Err(TrainError::Invalid(format!(
                "the rollout teacher plays coverage only, episode {} is {}",
                demo.scenario.name(),
                demo.task.name()
            )));
        }
    }
    std::fs::create_dir_all(out).map_err(|e| io_error(out, e))?;
    let mut split = split(demos, options)?;
    let mut train_samples = std::mem::take(&mut split.train_samples);
    // Weights: fresh from the seed, or the checkpoint's.
    let varmap = {
        let start = match &options.init {
            Some(dir) => {
                let (cfg, tensors) = load_checked_tensors(dir)?;
                // The decoder has no weights: a model may start from one that decodes otherwise.
                if !cfg.same_shape(&options.config) {
                    return Err(TrainError::Invalid(format!(
                        "init: {} holds a {cfg:?} model, the run trains a {:?} one",
                        dir.display(),
                        options.config
                    )));
                }
                tensors
            }
            None => random_tensors(&options.config, options.seed)?,
        };
        varmap_of(&start)?
    };
    let checkpoint = Checkpoint::of(out);
    let mut state = checkpoint.load_or_start(options, &varmap)?;
    let (resumed, mut newest) = resumed_dagger_samples(out, options, state.epochs_done)?;
    train_samples.extend(resumed);
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let policy = GnnPolicy::new(&options.config, vb)?;
    let optimizer = adam(&varmap, options.lr)?;
    // The average resumes from its file; a run that had none (or a fresh one) starts it at the weights.
    let average = match options.ema {
        0.0 => None,
        decay if state.epochs_done > 0 && checkpoint.average_path().exists() => {
            Some(Average::load(decay, &checkpoint.average_path())?)
        }
        decay => Some(Average::of(decay, &current_tensors(&varmap)?)?),
    };
    let mut learner = Learner { varmap, policy, optimizer, average };

    for epoch in state.epochs_done..options.total_epochs() {
        let started = Instant::now();
        if let Some(round) = options.round_starting_at(epoch) {
            let (samples, episodes, mean) =
                dagger_step(out, &split, options, round, &learner.policy_tensors()?)?;
            newest = samples.len();
            train_samples.extend(samples);
            state.phase_start = state.steps;
            observer.dagger(round, episodes, mean);
        }
        let train_loss =
            epoch_step(&mut learner, &train_samples, newest, options, epoch, &mut state, observer)?;
        let policy_tensors = learner.policy_tensors()?;
        let (val_loss, val_reward) = validation_step(&policy_tensors, &split, options)?;
        state.seconds += started.elapsed().as_secs_f64();
        let team = options
            .loss
            .is_team()
            .then(|| team_coverage(train_samples.iter().map(|s| (&s.graph, s.labels.as_slice()))));
        let epoch_report = EpochReport {
            epoch: epoch + 1,
            train_loss,
            val_loss,
            val_reward,
            seconds: started.elapsed().as_secs_f64(),
            steps: state.steps,
            team_fallback: team.map(|t| t.fallback_fraction()),
            team_rule_breaking: team.map(|t| t.rule_breaking_fraction()),
        };
        let improved = val_reward > state.best_val_reward;
        if improved {
            state.best_val_reward = val_reward;
            save_model_dir(&out.join("best"), &options.config, &policy_tensors)?;
        }
        state.epochs_done = epoch + 1;
        state.history.push(epoch_report.clone());
        // The average first: a checkpoint whose state is written has its average on disk.
        if let Some(average) = &learner.average {
            checkpoint.save_average(average)?;
        }
        checkpoint.save(&learner.varmap, &state)?;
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
) -> Result<Vec<Demonstration>> {
    let mut order: Vec<usize> = (0..train_demos.len()).collect();
    order.shuffle(&mut seeded(derive_seed(options.seed, 10_000 + round as u64)));
    if options.dagger_episodes > 0 {
        order.truncate(options.dagger_episodes);
    }
    let view = if options.privileged { ExpertView::Privileged } else { ExpertView::Observed };
    let teacher_kernel = kernel.clone();
    let policy = GnnController::new(format!("dagger-{round}"), kernel);
    order
        .par_iter()
        .map(|&i| {
            let demo = train_demos[i];
            let seed = derive_seed(options.seed, (round as u64) << 32 | i as u64);
            let mut expert: Box<dyn Controller> = match options.dagger_teacher {
                DaggerTeacher::Expert => Box::new(RecedingHorizonExpert::new(
                    options.dagger_lookahead,
                    SolverOptions { seed, threads: options.dagger_searches, ..SolverOptions::default() },
                )),
                DaggerTeacher::Rollout { alternatives, margin } => {
                    Box::new(RolloutTeacher::new(teacher_kernel.clone(), alternatives, margin))
                }
            };
            let mut driver = policy.clone();
            record_episode(&demo.scenario, demo.task, expert.as_mut(), view, Some(&mut driver), seed).map_err(
                |e| {
                    TrainError::Invalid(format!(
                        "DAgger round {round}, episode {}: {e}",
                        demo.scenario.name()
                    ))
                },
            )
        })
        .collect()
}

/// One update of the weights in `varmap` with the hand-written gradients of `samples`; returns the batch loss.
pub fn training_step(
    cfg: &GnnConfig,
    varmap: &VarMap,
    samples: &[&Sample],
    loss: Loss,
    optimizer: &mut AdamW,
) -> Result<f64> {
    let batch: Vec<(&ObsGraph, &[u32])> = samples.iter().map(|s| (&s.graph, s.labels.as_slice())).collect();
    weighted_training_step(cfg, varmap, &batch, &vec![1.0; batch.len()], loss, optimizer)
}

/// One update with graph `i`'s cross-entropy weighted by `weights[i]` ([`grad::weighted_loss_and_grads`]);
/// returns the weighted batch loss.
pub fn weighted_training_step(
    cfg: &GnnConfig,
    varmap: &VarMap,
    batch: &[(&ObsGraph, &[u32])],
    weights: &[f32],
    loss: Loss,
    optimizer: &mut AdamW,
) -> Result<f64> {
    let data = varmap.data().lock().map_err(|_| TrainError::Invalid("weight store poisoned".into()))?;
    let mut params = FlatParams::new();
    for (name, var) in data.iter() {
        params.insert(name.clone(), var.as_tensor().flatten_all()?.to_vec1::<f32>()?);
    }
    let (loss, grads) = grad::objective_loss_and_grads(cfg, &params, batch, weights, loss)?;
    let mut store = GradStore::default();
    for (name, var) in data.iter() {
        let g = grads.get(name).ok_or_else(|| TrainError::Invalid(format!("no gradient for {name}")))?;
        store.insert(var.as_tensor(), Tensor::from_vec(g.clone(), var.shape(), var.device())?);
    }
    drop(data);
    optimizer.step(&store)?;
    Ok(f64::from(loss))
}

/// Trainable variables holding `tensors`.
pub(super) fn varmap_of(tensors: &std::collections::HashMap<String, Tensor>) -> Result<VarMap> {
    let varmap = VarMap::new();
    {
        let mut data =
            varmap.data().lock().map_err(|_| TrainError::Invalid("weight store poisoned".into()))?;
        for (name, tensor) in tensors {
            data.insert(name.clone(), Var::from_tensor(tensor)?);
        }
    }
    Ok(varmap)
}

/// Adam (no weight decay) over every variable of `varmap`.
pub(super) fn adam(varmap: &VarMap, lr: f64) -> Result<AdamW> {
    let params = ParamsAdamW { lr, weight_decay: 0.0, eps: 1e-8, ..ParamsAdamW::default() };
    Ok(AdamW::new(varmap.all_vars(), params)?)
}

pub(super) fn current_tensors(varmap: &VarMap) -> Result<std::collections::HashMap<String, Tensor>> {
    let data = varmap.data().lock().map_err(|_| TrainError::Invalid("weight store poisoned".into()))?;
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The average follows `a = d a + (1 - d) w` with the warm-up's decay, and its file holds it exactly.
    #[test]
    fn the_average_folds_in_each_update_and_round_trips() {
        let start = std::collections::HashMap::from([(
            "w".to_string(),
            Tensor::from_vec(vec![0.0f32, 2.0, -4.0, 8.0], (2, 2), &Device::Cpu).unwrap(),
        )]);
        let mut average = Average::of(0.9, &start).unwrap();
        // Early updates take the warm-up's lower decay, later ones the asked-for one.
        assert_eq!(average.decay_after(1), 2.0 / 11.0);
        assert_eq!(average.decay_after(1000), 0.9);
        let varmap = varmap_of(&std::collections::HashMap::from([(
            "w".to_string(),
            Tensor::from_vec(vec![1.0f32, 1.0, 1.0, 1.0], (2, 2), &Device::Cpu).unwrap(),
        )]))
        .unwrap();
        average.update(&varmap, 1000).unwrap();
        let d = 0.9f32;
        let expect: Vec<f32> = [0.0f32, 2.0, -4.0, 8.0].iter().map(|a| d * a + (1.0 - d) * 1.0).collect();
        let tensors = average.tensors().unwrap();
        assert_eq!(tensors["w"].dims(), &[2, 2]);
        assert_eq!(tensors["w"].flatten_all().unwrap().to_vec1::<f32>().unwrap(), expect);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("average.safetensors");
        average.save(&path).unwrap();
        let back = Average::load(0.9, &path).unwrap();
        assert_eq!(back.values, average.values);
        // A variable the average does not hold is an error, not a silent skip.
        let other = varmap_of(&std::collections::HashMap::from([(
            "v".to_string(),
            Tensor::from_vec(vec![1.0f32], 1, &Device::Cpu).unwrap(),
        )]))
        .unwrap();
        assert!(average.update(&other, 1000).unwrap_err().to_string().contains("no average for v"));
    }
}
