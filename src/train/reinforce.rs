//! Policy-gradient fine-tuning of a trained GNN with the simulator's reward: each iteration rolls the
//! current policy out several times on each of a few training scenarios, sampling the moves, and raises
//! the log-probability of the moves of rollouts that collected more than the others of their scenario
//! (a group baseline, as in REINFORCE with a leave-one-out mean); the best model by validation reward
//! in the simulator is kept. Imitation levels off near 80 on `arl-sub-4r` coverage; the reward is what is
//! actually wanted. So far neither method has beaten the imitation model it started from
//! (`docs/results.md`, policy-ablation): the sampled policy improves, the deterministic one does not.
//!
//! Checkpoints every iteration (weights and state, resumable; Adam's moments start afresh on resume).

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_nn::VarMap;
use rand::Rng;
use rand::seq::SliceRandom;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::bc::{
    Checkpoint, Result, TrainError, adam, current_tensors, io_error, read_text, varmap_of,
    weighted_training_step,
};
use super::dataset::{Demonstration, Sample, samples_of};
use crate::core::rng::{derive_seed, seeded};
use crate::core::{Scenario, Simulator, Task};
use crate::eval::{evaluate, run_episode};
use crate::gnn::{
    GnnConfig, GnnController, Kernel, Loss, ObsGraph, Workspace, candidate_probabilities, decode_by,
    load_checked_tensors, save_model_dir,
};

/// Fine-tuning settings.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct FinetuneOptions {
    /// The model directory the run starts from.
    pub init: PathBuf,
    /// Iterations (rollouts, then updates, then validation).
    pub iterations: usize,
    /// Training scenarios rolled out per iteration (taken in a seeded order, cycling).
    pub scenarios_per_iteration: usize,
    /// Rollouts per scenario (the group whose mean is the baseline); at least 2.
    pub group: usize,
    /// Sampling temperature of the rollouts (1: the policy's own distribution).
    pub temperature: f32,
    /// Adam's learning rate.
    pub lr: f64,
    /// Graphs (steps) per update.
    pub batch: usize,
    /// Seed of the scenario order, the sampling and the update order.
    pub seed: u64,
    /// What the rollouts teach.
    #[serde(default)]
    pub method: Method,
    /// Weight of the cross-entropy on the anchor samples (expert demonstrations) mixed into every update,
    /// as many graphs as the update's own: it keeps the policy near what imitation taught it.
    #[serde(default)]
    pub anchor_weight: f32,
}

/// How the sampled rollouts of a scenario become updates.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// REINFORCE: every step's chosen moves, weighted by the advantage of the return from that step on
    /// over the other rollouts' (positive and negative).
    Reinforce,
    /// Self-imitation: the moves of the group's best rollout, as cross-entropy labels, when it collected
    /// more than the deterministic policy on the same scenario.
    #[default]
    SelfImitation,
}

impl Method {
    /// Every method.
    pub const ALL: [Method; 2] = [Method::SelfImitation, Method::Reinforce];

    /// The method's one spelling.
    pub fn name(self) -> &'static str {
        match self {
            Method::Reinforce => "reinforce",
            Method::SelfImitation => "self-imitation",
        }
    }

    /// The method named `name`.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }
}

impl FinetuneOptions {
    /// The defaults of the runs on `docs/results.md`, starting from `init`.
    pub fn new(init: PathBuf) -> Self {
        Self {
            init,
            iterations: 20,
            scenarios_per_iteration: 32,
            group: 8,
            temperature: 1.0,
            lr: 1e-4,
            batch: 256,
            seed: 0,
            method: Method::default(),
            anchor_weight: 0.0,
        }
    }

    fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(TrainError::Invalid(m.to_string()));
        if self.group < 2 {
            return bad("group must be at least 2 (the baseline is the other rollouts' mean)");
        }
        if self.scenarios_per_iteration == 0 {
            return bad("scenarios per iteration must be at least 1");
        }
        if self.batch == 0 {
            return bad("batch must be at least 1");
        }
        if !(self.temperature.is_finite() && self.temperature > 0.0) {
            return bad("temperature must be a positive number");
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("lr must be a positive number");
        }
        Ok(())
    }
}

/// What one iteration did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IterationReport {
    /// Iteration number, from 1.
    pub iteration: usize,
    /// Mean reward of the sampled rollouts.
    pub rollout_reward: f64,
    /// Mean reward of the deterministic policy on the validation scenarios, after the updates.
    pub val_reward: f64,
    /// Wall time of the iteration.
    pub seconds: f64,
}

/// The resumable state of a fine-tuning run (`checkpoint/finetune.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FinetuneState {
    /// The run's options.
    pub options: FinetuneOptions,
    /// The model config (the init model's).
    pub config: GnnConfig,
    /// Validation reward of the init model.
    pub init_val_reward: f64,
    /// Best validation reward so far (the model in `best/`).
    pub best_val_reward: f64,
    /// Every iteration so far.
    pub history: Vec<IterationReport>,
    /// Wall time so far, over all resumed sessions.
    pub seconds: f64,
}

/// Receives fine-tuning progress.
pub trait FinetuneObserver {
    /// After the init model's validation.
    fn start(&mut self, _init_val_reward: f64) {}
    /// After every iteration, with whether it is the best so far.
    fn iteration(&mut self, _report: &IterationReport, _best: bool) {}
}

impl FinetuneObserver for () {}

/// Reads the fine-tuning state of the run under `out`.
pub fn read_finetune_state(out: &Path) -> Result<FinetuneState> {
    let path = checkpoint(out).state_path;
    serde_json::from_str(&read_text(&path)?)
        .map_err(|e| io_error(&path, format!("not a fine-tuning state: {e}")))
}

/// A fine-tuning run's checkpoint: the weights and `checkpoint/finetune.json`.
fn checkpoint(out: &Path) -> Checkpoint {
    Checkpoint::named(out, "finetune.json")
}

/// One sampled rollout: per step the observation, every robot's chosen candidate and the step's reward.
struct Rollout {
    steps: Vec<(ObsGraph, Vec<u32>)>,
    rewards: Vec<u32>,
}

impl Rollout {
    fn total(&self) -> u32 {
        self.rewards.iter().sum()
    }
}

/// Rolls `kernel` out on `scenario`, each robot's move drawn from its softmax at `temperature` (Gumbel
/// noise on the logits, then the model's own conflict-free decoder, so the move rule holds nobody back as
/// in the deterministic policy). Under the joint decoder this is perturb-and-MAP: the team's most likely
/// conflict-free moves under the perturbed logits, so a joint model learns from the decisions it makes.
fn rollout(kernel: &Kernel, scenario: &Scenario, task: Task, temperature: f32, seed: u64) -> Result<Rollout> {
    let sim_err = |e: crate::core::CoreError| TrainError::Invalid(format!("{}: {e}", scenario.name()));
    let mut sim = Simulator::new(scenario, task).map_err(sim_err)?;
    let mut rng = seeded(seed);
    let mut ws = Workspace::default();
    let mut out = Rollout { steps: Vec::new(), rewards: Vec::new() };
    while !sim.done() {
        let snapshot = sim.snapshot();
        let graph = ObsGraph::with_features(&snapshot, kernel.config().features);
        let perturbed: Vec<f32> = kernel
            .logits(&graph, &mut ws)
            .iter()
            .map(|&l| {
                let u: f32 = rng.random::<f32>().clamp(1e-7, 1.0 - 1e-7);
                l / temperature - (-u.ln()).ln()
            })
            .collect();
        let probabilities = candidate_probabilities(&graph, &perturbed);
        let targets = decode_by(kernel.config().decoder, &graph, &perturbed, &probabilities, None);
        let labels = (0..graph.n_robots)
            .map(|r| {
                let lo = graph.candidate_offsets[r] as usize;
                let hi = graph.candidate_offsets[r + 1] as usize;
                (lo..hi).position(|c| graph.candidate_waypoints[c] == targets[r]).unwrap_or(0) as u32
            })
            .collect();
        let ids: Vec<_> = targets.iter().map(|&w| snapshot.id(w)).collect();
        let outcome = sim.step(&ids).map_err(sim_err)?;
        out.steps.push((graph, labels));
        out.rewards.push(outcome.reward);
    }
    Ok(out)
}

/// Per step of each rollout of one scenario's group: the return from that step on, less the mean of the
/// other rollouts' returns from the same step (0 past a rollout's end), over the group's spread of
/// whole-episode rewards (plus one, so that a group that all scored alike makes small steps).
fn advantages(group: &[Rollout]) -> Vec<Vec<f32>> {
    let longest = group.iter().map(|r| r.rewards.len()).max().unwrap_or(0);
    let to_go: Vec<Vec<f64>> = group
        .iter()
        .map(|r| {
            let mut g = vec![0.0; longest + 1];
            for t in (0..r.rewards.len()).rev() {
                g[t] = g[t + 1] + f64::from(r.rewards[t]);
            }
            g
        })
        .collect();
    let n = group.len() as f64;
    let totals: Vec<f64> = to_go.iter().map(|g| g[0]).collect();
    let mean = totals.iter().sum::<f64>() / n;
    let spread = (totals.iter().map(|t| (t - mean).powi(2)).sum::<f64>() / n).sqrt() + 1.0;
    (0..group.len())
        .map(|i| {
            (0..group[i].rewards.len())
                .map(|t| {
                    let sum: f64 = to_go.iter().map(|g| g[t]).sum();
                    let others = (sum - to_go[i][t]) / (n - 1.0);
                    ((to_go[i][t] - others) / spread) as f32
                })
                .collect()
        })
        .collect()
}

/// Mean reward of the deterministic policy of `varmap` on `val`.
fn validate(config: &GnnConfig, varmap: &VarMap, val: &[Scenario], task: Task, seed: u64) -> Result<f64> {
    let kernel = Kernel::from_tensors(config, &current_tensors(varmap)?)?;
    let mut controller = GnnController::new("validation".into(), kernel);
    Ok(evaluate(val, task, &mut controller, seed, |_, _| {})?.mean)
}

/// Fine-tunes the model `options.init` on `train` (rollouts) in `task`, selecting by the mean reward on
/// `val`, writing under `out`: `checkpoint/` (resumed when present) and `best/` (a model directory; the
/// init model when no iteration beat it). `anchor`'s demonstrations are observed as the init model
/// observes (its feature set). Returns the iteration history.
pub fn finetune(
    train: &[Scenario],
    anchor: &[Demonstration],
    val: &[Scenario],
    task: Task,
    options: &FinetuneOptions,
    out: &Path,
    observer: &mut dyn FinetuneObserver,
) -> Result<Vec<IterationReport>> {
    options.validate()?;
    if train.is_empty() || val.is_empty() {
        return Err(TrainError::Invalid("fine-tuning needs training and validation scenarios".into()));
    }
    let (config, init_tensors) = load_checked_tensors(&options.init)?;
    let mut anchor_samples: Vec<Sample> = Vec::new();
    for demo in anchor {
        anchor_samples.extend(
            samples_of(demo, config.features)
                .map_err(|e| TrainError::Invalid(format!("anchor episode {}: {e}", demo.scenario.name())))?,
        );
    }
    let checkpoint = checkpoint(out);
    let varmap = varmap_of(&init_tensors)?;
    let mut state = if checkpoint.state_path.exists() {
        let state = read_finetune_state(out)?;
        if state.config != config || state.options.init != options.init {
            return Err(TrainError::Invalid(format!(
                "{} was written for another init model; use a fresh --out directory",
                checkpoint.state_path.display()
            )));
        }
        checkpoint.load_weights(&varmap)?;
        FinetuneState { options: options.clone(), ..state }
    } else {
        let init_val_reward = validate(&config, &varmap, val, task, options.seed)?;
        save_model_dir(&out.join("best"), &config, &init_tensors)?;
        FinetuneState {
            options: options.clone(),
            config: config.clone(),
            init_val_reward,
            best_val_reward: init_val_reward,
            history: Vec::new(),
            seconds: 0.0,
        }
    };
    observer.start(state.init_val_reward);
    let mut optimizer = adam(&varmap, options.lr)?;
    let mut order: Vec<usize> = (0..train.len()).collect();
    order.shuffle(&mut seeded(derive_seed(options.seed, 1)));
    for iteration in state.history.len()..options.iterations {
        let started = Instant::now();
        let kernel = Kernel::from_tensors(&config, &current_tensors(&varmap)?)?.with_threads(1);
        let picks: Vec<usize> = (0..options.scenarios_per_iteration)
            .map(|j| order[(iteration * options.scenarios_per_iteration + j) % order.len()])
            .collect();
        let jobs: Vec<(usize, usize)> =
            (0..picks.len()).flat_map(|s| (0..options.group).map(move |g| (s, g))).collect();
        let rollouts: Vec<Rollout> = jobs
            .par_iter()
            .map(|&(s, g)| {
                let seed =
                    derive_seed(options.seed, ((iteration as u64) << 40) | ((s as u64) << 16) | g as u64);
                rollout(&kernel, &train[picks[s]], task, options.temperature, seed)
            })
            .collect::<Result<_>>()?;
        let deterministic: Vec<u32> = match options.method {
            Method::Reinforce => Vec::new(),
            Method::SelfImitation => picks
                .par_iter()
                .map(|&i| {
                    let mut policy = GnnController::new("deterministic".into(), kernel.clone());
                    Ok(run_episode(&train[i], task, &mut policy, 0)?.simulated_reward)
                })
                .collect::<Result<_>>()?,
        };
        let rollout_reward =
            rollouts.iter().map(|r| f64::from(r.total())).sum::<f64>() / rollouts.len() as f64;
        let mut samples: Vec<(&ObsGraph, &[u32], f32)> = Vec::new();
        for (s, group) in rollouts.chunks(options.group).enumerate() {
            match options.method {
                Method::Reinforce => {
                    for (r, adv) in group.iter().zip(advantages(group)) {
                        for ((graph, labels), a) in r.steps.iter().zip(adv) {
                            if a != 0.0 {
                                samples.push((graph, labels.as_slice(), a));
                            }
                        }
                    }
                }
                Method::SelfImitation => {
                    // The first best: ties go to the lower rollout index, so the run is deterministic.
                    let best = group.iter().fold(&group[0], |b, r| if r.total() > b.total() { r } else { b });
                    if best.total() > deterministic[s] {
                        samples.extend(best.steps.iter().map(|(g, l)| (g, l.as_slice(), 1.0)));
                    }
                }
            }
        }
        let mut rng = seeded(derive_seed(options.seed, 2 + iteration as u64));
        samples.shuffle(&mut rng);
        for chunk in samples.chunks(options.batch) {
            let mut graphs: Vec<(&ObsGraph, &[u32])> = chunk.iter().map(|(g, l, _)| (*g, *l)).collect();
            let mut weights: Vec<f32> = chunk.iter().map(|s| s.2).collect();
            if options.anchor_weight > 0.0 && !anchor_samples.is_empty() {
                for _ in 0..chunk.len() {
                    let a = &anchor_samples[rng.random_range(0..anchor_samples.len())];
                    graphs.push((&a.graph, a.labels.as_slice()));
                    weights.push(options.anchor_weight);
                }
            }
            weighted_training_step(&config, &varmap, &graphs, &weights, Loss::Independent, &mut optimizer)?;
        }
        let val_reward = validate(&config, &varmap, val, task, options.seed)?;
        let report = IterationReport {
            iteration: iteration + 1,
            rollout_reward,
            val_reward,
            seconds: started.elapsed().as_secs_f64(),
        };
        let improved = val_reward > state.best_val_reward;
        if improved {
            state.best_val_reward = val_reward;
            save_model_dir(&out.join("best"), &config, &current_tensors(&varmap)?)?;
        }
        state.seconds += report.seconds;
        state.history.push(report.clone());
        checkpoint.save(&varmap, &state)?;
        observer.iteration(&report, improved);
    }
    Ok(state.history)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rollouts_sample_through_the_models_own_decoder() {
        use crate::core::WaypointGraph;
        use crate::core::sim::{EpisodeOptions, generate_scenario};
        use crate::gnn::{Architecture, Decoder, random_tensors};
        // A 10 x 10 grid with 8 robots started close together, so that robots often want one waypoint.
        let graph = WaypointGraph::lattice(10, 5.0).unwrap();
        let options =
            EpisodeOptions { robots: 8, horizon: 12, nearby_density: 2, ..EpisodeOptions::default() };
        let cfg = GnnConfig::paper(Architecture::NonLinear, 3);
        let greedy = Kernel::from_tensors(&cfg, &random_tensors(&cfg, 5).unwrap()).unwrap();
        let joint = greedy.clone().with_decoder(Decoder::Joint);
        let moves = |kernel: &Kernel, scenario: &Scenario, seed: u64| -> Vec<Vec<u32>> {
            let r = rollout(kernel, scenario, Task::Coverage, 1.0, seed).unwrap();
            r.steps.into_iter().map(|(_, labels)| labels).collect()
        };
        let mut differ = 0;
        for seed in 0..6 {
            let scenario = generate_scenario(&graph, &options, seed, "g".into(), "grid".into()).unwrap();
            let a = moves(&joint, &scenario, seed);
            // The same seed draws the same noise, so a rollout repeats.
            assert_eq!(a, moves(&joint, &scenario, seed));
            if a != moves(&greedy, &scenario, seed) {
                differ += 1;
            }
        }
        // Were the sampler to decode greedily whatever the model says, no rollout would differ.
        assert!(differ > 0, "the joint model's rollouts were the greedy ones");
    }

    fn rollout_of(rewards: &[u32]) -> Rollout {
        Rollout { steps: Vec::new(), rewards: rewards.to_vec() }
    }

    #[test]
    fn advantages_compare_each_return_to_go_with_the_other_rollouts() {
        let group = [rollout_of(&[1, 1, 0]), rollout_of(&[0, 1, 1]), rollout_of(&[0, 0])];
        let adv = advantages(&group);
        // Totals 2, 2, 0: mean 4/3, spread sqrt(8/9) + 1.
        let spread = (8.0f64 / 9.0).sqrt() + 1.0;
        let close = |a: f32, b: f64| (f64::from(a) - b).abs() < 1e-6;
        assert!(close(adv[0][0], (2.0 - 1.0) / spread));
        assert!(close(adv[2][0], (0.0 - 2.0) / spread));
        // Step 2: returns to go 0, 1 and (past the end) 0.
        assert!(close(adv[0][2], (0.0 - 0.5) / spread));
        assert!(close(adv[1][2], (1.0 - 0.0) / spread));
        assert_eq!(adv[2].len(), 2);
        // A group that all scored alike, step by step, has no advantage anywhere.
        let same = [rollout_of(&[1, 0]), rollout_of(&[1, 0])];
        assert!(advantages(&same).iter().flatten().all(|&a| a == 0.0));
    }
}
