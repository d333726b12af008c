//! The learned policy: observation graphs, the two GNN architectures, weight files and the GNN controller.
//!
//! A model directory holds `config.json` ([`GnnConfig`]) and `model.safetensors` (weights named after the
//! modules, see [`GnnConfig::parameters`]). Loading checks every tensor against the config and names the
//! file and the tensor when something does not fit.

pub mod config;
pub mod features;
pub mod grad;
mod joint;
pub mod kernel;
pub mod model;
pub mod rollout;
pub mod team_loss;

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use rand::Rng;

pub use config::{Aggregation, Architecture, Decoder, GnnConfig};
pub use features::{FeatureSet, ObsGraph};
pub use joint::MAX_JOINT_COMPONENT;
pub use kernel::{Kernel, Workspace};
pub use model::{GnnPolicy, GraphTensors};
pub use rollout::RolloutTeacher;
pub use team_loss::Loss;

use crate::control::Controller;
use crate::core::TaskKind;
use crate::core::rng::seeded;
use crate::core::snapshot::{Snapshot, WaypointId};

/// Weights or gradients by name, each row-major as candle stores it (`[out][in]` for a weight).
pub type FlatParams = HashMap<String, Vec<f32>>;

/// Why a model could not be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum GnnError {
    /// A file is missing or unreadable.
    #[error("{file}: {reason}")]
    Io {
        /// The file.
        file: String,
        /// What failed.
        reason: String,
    },
    /// The config is not valid.
    #[error("{file}: {reason}")]
    Config {
        /// The config file.
        file: String,
        /// What is wrong.
        reason: String,
    },
    /// A weight tensor is missing, of the wrong shape or type, or not part of the model.
    #[error("{file}: tensor `{tensor}`: {reason}")]
    Weights {
        /// The weight file.
        file: String,
        /// The tensor's name.
        tensor: String,
        /// What is wrong.
        reason: String,
    },
    /// candle failed while running the model.
    #[error("model error: {0}")]
    Candle(#[from] candle_core::Error),
}

/// Checks `tensors` against the parameters `cfg` implies: every one present, of its shape, f32, and
/// nothing else. Errors name `file` and the tensor.
pub fn check_tensors(cfg: &GnnConfig, tensors: &HashMap<String, Tensor>, file: &str) -> Result<(), GnnError> {
    cfg.validate().map_err(|reason| GnnError::Config { file: file.to_string(), reason })?;
    let expected = cfg.parameters();
    for (name, shape) in &expected {
        let Some(t) = tensors.get(name) else {
            return Err(GnnError::Weights {
                file: file.to_string(),
                tensor: name.clone(),
                reason: format!("missing (the config needs shape {shape:?})"),
            });
        };
        if t.dims() != shape.as_slice() {
            return Err(GnnError::Weights {
                file: file.to_string(),
                tensor: name.clone(),
                reason: format!("shape {:?} does not match the config's {shape:?}", t.dims()),
            });
        }
        if t.dtype() != DType::F32 {
            return Err(GnnError::Weights {
                file: file.to_string(),
                tensor: name.clone(),
                reason: format!("dtype {:?}, expected f32", t.dtype()),
            });
        }
    }
    let mut extra: Vec<&String> = tensors.keys().filter(|k| !expected.iter().any(|(n, _)| n == *k)).collect();
    extra.sort();
    if let Some(name) = extra.first() {
        return Err(GnnError::Weights {
            file: file.to_string(),
            tensor: (*name).clone(),
            reason: "not part of the configured model (does config.json match the weights?)".to_string(),
        });
    }
    Ok(())
}

/// Checks `tensors` (see [`check_tensors`]), then builds the candle model.
pub fn policy_from_tensors(
    cfg: &GnnConfig,
    tensors: HashMap<String, Tensor>,
    file: &str,
) -> Result<GnnPolicy, GnnError> {
    check_tensors(cfg, &tensors, file)?;
    let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
    Ok(GnnPolicy::new(cfg, vb)?)
}

/// Loads `config.json` and `model.safetensors` from `dir` as the candle model.
pub fn load_model_dir(dir: &Path) -> Result<GnnPolicy, GnnError> {
    let (cfg, tensors, file) = load_model_tensors(dir)?;
    policy_from_tensors(&cfg, tensors, &file)
}

/// Loads a model directory's config and weight tensors, checked against each other (a training run's
/// starting point).
pub fn load_checked_tensors(dir: &Path) -> Result<(GnnConfig, HashMap<String, Tensor>), GnnError> {
    let (cfg, tensors, file) = load_model_tensors(dir)?;
    check_tensors(&cfg, &tensors, &file)?;
    Ok((cfg, tensors))
}

/// Loads a model directory as the inference kernel (the weights are checked as for the candle model).
pub fn load_kernel_dir(dir: &Path) -> Result<Kernel, GnnError> {
    let (cfg, tensors) = load_checked_tensors(dir)?;
    Kernel::from_tensors(&cfg, &tensors)
}

/// A model's `config.json` text and `model.safetensors` bytes as the inference kernel, checked as a
/// model directory is (for callers that hold the bytes, and the fuzz target).
pub fn kernel_from_bytes(config: &str, weights: &[u8]) -> Result<Kernel, GnnError> {
    kernel_from_files(config, "config.json", weights, "model.safetensors")
}

fn kernel_from_files(
    config: &str,
    config_file: &str,
    weights: &[u8],
    weights_file: &str,
) -> Result<Kernel, GnnError> {
    let (cfg, tensors, file) = parse_model(config, config_file, weights, weights_file)?;
    check_tensors(&cfg, &tensors, &file)?;
    Kernel::from_tensors(&cfg, &tensors)
}

/// Reads a model directory: its config, its weight tensors and the weight file's name.
fn load_model_tensors(dir: &Path) -> Result<(GnnConfig, HashMap<String, Tensor>, String), GnnError> {
    let config_path = dir.join("config.json");
    let weights_path = dir.join("model.safetensors");
    let config_file = config_path.display().to_string();
    let weights_file = weights_path.display().to_string();
    let text = std::fs::read_to_string(&config_path)
        .map_err(|e| GnnError::Io { file: config_file.clone(), reason: e.to_string() })?;
    let bytes = std::fs::read(&weights_path)
        .map_err(|e| GnnError::Io { file: weights_file.clone(), reason: e.to_string() })?;
    parse_model(&text, &config_file, &bytes, &weights_file)
}

/// Parses a config and a safetensors buffer; errors name `config_file` or `weights_file`.
fn parse_model(
    config: &str,
    config_file: &str,
    weights: &[u8],
    weights_file: &str,
) -> Result<(GnnConfig, HashMap<String, Tensor>, String), GnnError> {
    let cfg: GnnConfig = serde_json::from_str(config)
        .map_err(|e| GnnError::Config { file: config_file.to_string(), reason: e.to_string() })?;
    cfg.validate().map_err(|reason| GnnError::Config { file: config_file.to_string(), reason })?;
    let tensors =
        candle_core::safetensors::load_buffer(weights, &Device::Cpu).map_err(|e| GnnError::Weights {
            file: weights_file.to_string(),
            tensor: "*".to_string(),
            reason: format!("not a readable safetensors file (truncated?): {e}"),
        })?;
    Ok((cfg, tensors, weights_file.to_string()))
}

/// A model shipped in `models/` and embedded in the binary, so it loads from any working directory.
#[derive(Debug, Clone, Copy)]
pub struct ShippedModel {
    /// The directory name under `models/`.
    pub name: &'static str,
    /// What it was trained for.
    pub task: TaskKind,
    config: &'static str,
    weights: &'static [u8],
    /// The model's `manifest.json`.
    pub manifest: &'static str,
}

macro_rules! shipped {
    ($name:literal, $task:expr) => {
        ShippedModel {
            name: $name,
            task: $task,
            config: include_str!(concat!("../../models/", $name, "/config.json")),
            weights: include_bytes!(concat!("../../models/", $name, "/model.safetensors")),
            manifest: include_str!(concat!("../../models/", $name, "/manifest.json")),
        }
    };
}

/// Every shipped model; the first of a task is that task's default.
pub const SHIPPED_MODELS: &[ShippedModel] = &[
    shipped!("coverage-nl24-v6", TaskKind::Coverage),
    shipped!("coverage-nl19-v5", TaskKind::Coverage),
    shipped!("coverage-nl19-v4", TaskKind::Coverage),
    shipped!("coverage-nl19-v3", TaskKind::Coverage),
    shipped!("coverage-nl19-v2", TaskKind::Coverage),
    shipped!("coverage-nl19", TaskKind::Coverage),
    shipped!("exploration-nl24-v5", TaskKind::Exploration),
    shipped!("exploration-nl24-v4", TaskKind::Exploration),
    shipped!("exploration-nl19-v3", TaskKind::Exploration),
    shipped!("exploration-nl19-v2", TaskKind::Exploration),
    shipped!("exploration-nl19", TaskKind::Exploration),
    shipped!("coverage-linear19", TaskKind::Coverage),
];

impl ShippedModel {
    /// The shipped model called `name`.
    pub fn named(name: &str) -> Option<&'static ShippedModel> {
        SHIPPED_MODELS.iter().find(|m| m.name == name)
    }

    /// The default model of `task`.
    pub fn default_for(task: TaskKind) -> &'static ShippedModel {
        SHIPPED_MODELS.iter().find(|m| m.task == task).unwrap_or(&SHIPPED_MODELS[0])
    }

    /// The embedded weights as the inference kernel (checked like a file).
    pub fn kernel(&self) -> Result<Kernel, GnnError> {
        kernel_from_files(
            self.config,
            &format!("models/{}/config.json", self.name),
            self.weights,
            &format!("models/{}/model.safetensors", self.name),
        )
    }

    /// The embedded weights' bytes.
    pub fn weights(&self) -> &'static [u8] {
        self.weights
    }
}

/// A model directory as `covplan package` writes it, loaded: the kernel, the manifest's text and task,
/// and the weights' version (the first 12 hex digits of their sha256).
#[derive(Debug, Clone)]
pub struct PackagedModel {
    pub kernel: Kernel,
    pub manifest: String,
    pub task: TaskKind,
    pub weights_version: String,
}

/// Loads a packaged model directory: `config.json`, `model.safetensors` and `manifest.json` (whose
/// `task` says what the model is for). Errors name the file.
pub fn load_package(dir: &Path) -> Result<PackagedModel, GnnError> {
    let read = |name: &str| {
        let path = dir.join(name);
        std::fs::read(&path)
            .map_err(|e| GnnError::Io { file: path.display().to_string(), reason: e.to_string() })
    };
    let (config, weights, manifest) =
        (read("config.json")?, read("model.safetensors")?, read("manifest.json")?);
    let file = |name: &str| dir.join(name).display().to_string();
    let config = String::from_utf8(config)
        .map_err(|_| GnnError::Config { file: file("config.json"), reason: "not UTF-8".into() })?;
    let manifest = String::from_utf8(manifest)
        .map_err(|_| GnnError::Config { file: file("manifest.json"), reason: "not UTF-8".into() })?;
    let kernel = kernel_from_files(&config, &file("config.json"), &weights, &file("model.safetensors"))?;
    let bad = |reason: String| GnnError::Config { file: file("manifest.json"), reason };
    let value: serde_json::Value = serde_json::from_str(&manifest).map_err(|e| bad(e.to_string()))?;
    let task = value["task"].as_str().ok_or_else(|| bad("no `task` (coverage or exploration)".into()))?;
    let task =
        TaskKind::parse(task).ok_or_else(|| bad(format!("task `{task}` is not coverage or exploration")))?;
    Ok(PackagedModel { kernel, manifest, task, weights_version: weights_version(&weights) })
}

/// A repository entry that did not load: its name (or `name@version`) and why.
pub type LoadError = (String, String);

/// One model a model repository holds: its name, its version directory (none for a model directory
/// directly under the repository) and where it is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RepositoryEntry {
    pub name: String,
    pub version: Option<String>,
    pub dir: std::path::PathBuf,
}

/// The models of a repository directory, as Triton lays one out: `DIR/NAME/` holding a packaged model,
/// or `DIR/NAME/VERSION/` holding one per version. Entries by name, then version; hidden entries are
/// skipped. A directory that is neither is reported by name.
pub fn scan_repository(dir: &Path) -> Result<(Vec<RepositoryEntry>, Vec<LoadError>), GnnError> {
    let io = |path: &Path, e: std::io::Error| GnnError::Io {
        file: path.display().to_string(),
        reason: e.to_string(),
    };
    let subdirs = |path: &Path| -> Result<Vec<(String, std::path::PathBuf)>, GnnError> {
        let mut out = Vec::new();
        for entry in std::fs::read_dir(path).map_err(|e| io(path, e))? {
            let entry = entry.map_err(|e| io(path, e))?;
            let name = entry.file_name().to_string_lossy().to_string();
            if !name.starts_with('.') && entry.path().is_dir() {
                out.push((name, entry.path()));
            }
        }
        out.sort();
        Ok(out)
    };
    let (mut entries, mut errors) = (Vec::new(), Vec::new());
    for (name, path) in subdirs(dir)? {
        if path.join("config.json").exists() {
            entries.push(RepositoryEntry { name, version: None, dir: path });
            continue;
        }
        let versions: Vec<_> =
            subdirs(&path)?.into_iter().filter(|(_, p)| p.join("config.json").exists()).collect();
        if versions.is_empty() {
            errors.push((
                name,
                format!("{}: no config.json, and no version directory with one", path.display()),
            ));
            continue;
        }
        for (version, dir) in versions {
            entries.push(RepositoryEntry { name: name.clone(), version: Some(version), dir });
        }
    }
    Ok((entries, errors))
}

/// The lowercase hex sha256 of `bytes`: model manifests record it, and its first 12 digits are a model's
/// version.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// A model's version: the first 12 hex digits of its weights' sha256 (what `ListModels` reports and the
/// manifests' hashes begin with).
pub fn weights_version(weights: &[u8]) -> String {
    sha256_hex(weights)[..12].to_string()
}

/// Seeded random weights for `cfg` (uniform in +-1/sqrt(fan_in), biases too): tests and fresh training.
pub fn random_tensors(cfg: &GnnConfig, seed: u64) -> Result<HashMap<String, Tensor>, GnnError> {
    let mut rng = seeded(seed);
    let mut out = HashMap::new();
    for (name, shape) in cfg.parameters() {
        let fan_in = if shape.len() == 2 { shape[1] } else { cfg.latent };
        let bound = 1.0 / (fan_in as f32).sqrt();
        let count: usize = shape.iter().product();
        let values: Vec<f32> = (0..count).map(|_| rng.random_range(-bound..bound)).collect();
        out.insert(name, Tensor::from_vec(values, shape, &Device::Cpu)?);
    }
    Ok(out)
}

/// Writes a model directory (`config.json` and `model.safetensors`).
pub fn save_model_dir(
    dir: &Path,
    cfg: &GnnConfig,
    tensors: &HashMap<String, Tensor>,
) -> Result<(), GnnError> {
    let io = |file: &Path, e: &dyn std::fmt::Display| GnnError::Io {
        file: file.display().to_string(),
        reason: e.to_string(),
    };
    std::fs::create_dir_all(dir).map_err(|e| io(dir, &e))?;
    let config_path = dir.join("config.json");
    let json = serde_json::to_string_pretty(cfg).map_err(|e| io(&config_path, &e))?;
    std::fs::write(&config_path, json + "\n").map_err(|e| io(&config_path, &e))?;
    let weights_path = dir.join("model.safetensors");
    candle_core::safetensors::save(tensors, &weights_path).map_err(|e| io(&weights_path, &e))?;
    Ok(())
}

/// A controller that moves each robot to its highest-scoring candidate (scored by the inference kernel,
/// or by an ensemble of kernels, see [`decide_ensemble_for`]).
#[derive(Debug, Clone)]
pub struct GnnController {
    name: String,
    kernels: Vec<Kernel>,
    workspace: Workspace,
}

impl GnnController {
    /// Wraps `kernel` under `name`.
    pub fn new(name: String, kernel: Kernel) -> Self {
        Self { name, kernels: vec![kernel], workspace: Workspace::default() }
    }

    /// Wraps the ensemble `kernels` (at least one; the first decodes) under `name`.
    pub fn ensemble(name: String, kernels: Vec<Kernel>) -> Self {
        assert!(!kernels.is_empty(), "an ensemble needs a member");
        Self { name, kernels, workspace: Workspace::default() }
    }

    /// A controller over candle model weights (used during training).
    pub fn from_tensors(
        name: String,
        cfg: &GnnConfig,
        tensors: &HashMap<String, Tensor>,
    ) -> Result<Self, GnnError> {
        Ok(Self::new(name, Kernel::from_tensors(cfg, tensors)?))
    }
}

impl Controller for GnnController {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn next_waypoints(&mut self, snapshot: &Snapshot) -> crate::control::Result<Vec<WaypointId>> {
        let deciding = vec![true; snapshot.num_robots()];
        self.next_waypoints_for(snapshot, &deciding)
    }

    fn next_waypoints_for(
        &mut self,
        snapshot: &Snapshot,
        deciding: &[bool],
    ) -> crate::control::Result<Vec<WaypointId>> {
        let decision = decide_ensemble_for(&self.kernels, snapshot, deciding, &mut self.workspace);
        Ok(decision.targets.into_iter().map(|w| snapshot.id(w)).collect())
    }
}

/// One step of the policy: every robot's candidates with their logits and probabilities, the
/// conflict-free targets and who did not get its best candidate.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// Per robot, its target (a dense waypoint index).
    pub targets: Vec<u32>,
    /// Per robot: its best-scoring candidate was taken by a more confident robot (or the move rule held
    /// it), so it got another.
    pub held_back: Vec<bool>,
    offsets: Vec<u32>,
    waypoints: Vec<u32>,
    scores: Vec<f32>,
    probabilities: Vec<f32>,
}

impl Decision {
    /// Robot `r`'s candidates (its own waypoint first, then its neighbours by ascending id) as `(dense
    /// waypoint, logit, probability)`.
    pub fn candidates(&self, r: usize) -> impl Iterator<Item = (u32, f32, f32)> + '_ {
        let range = self.offsets[r] as usize..self.offsets[r + 1] as usize;
        range.map(|c| (self.waypoints[c], self.scores[c], self.probabilities[c]))
    }
}

/// The policy step that both the [`GnnController`] and the service take: score `snapshot` with `kernel`,
/// decode the logits without conflicts, and check the moves against the simulator's own rule (the
/// decoder never asks for a conflicting move, so the rule holds by the simulator's check, not by trust).
pub fn decide(kernel: &Kernel, snapshot: &Snapshot, workspace: &mut Workspace) -> Decision {
    decide_for(kernel, snapshot, &vec![true; snapshot.num_robots()], workspace)
}

/// [`decide`] for the robots `deciding` marks only (robots that just arrived, when a fleet moves
/// asynchronously); the others keep their waypoint (in transit: the one they are committed to), and the
/// moves decided avoid it. The model sees every robot where it stands or will arrive, as always.
pub fn decide_for(
    kernel: &Kernel,
    snapshot: &Snapshot,
    deciding: &[bool],
    workspace: &mut Workspace,
) -> Decision {
    decide_ensemble_for(std::slice::from_ref(kernel), snapshot, deciding, workspace)
}

/// [`decide_for`] by an ensemble: each member scores the snapshot on its own observation graph (its own
/// receptive field and features; the candidates, a robot's waypoint and its neighbours, are the same for
/// all), a candidate's score is the mean over the members of its log-probability among its robot's
/// candidates (the normalised product of the members' distributions, so that a candidate every member
/// rates well wins over one that a single member is sure of), and the first member's decoder decodes. One
/// member's scores are its logits, unchanged.
pub fn decide_ensemble_for(
    kernels: &[Kernel],
    snapshot: &Snapshot,
    deciding: &[bool],
    workspace: &mut Workspace,
) -> Decision {
    let (first, rest) = kernels.split_first().expect("an ensemble has a first member");
    // Only what the model's receptive field reaches: the same logits, without the rest of a large map.
    let graph = ObsGraph::near_robots(snapshot, first.config().k, first.config().features);
    let mut scores = first.logits(&graph, workspace).to_vec();
    if !rest.is_empty() {
        let mut sum = log_probabilities(&graph, &scores);
        for kernel in rest {
            let own = ObsGraph::near_robots(snapshot, kernel.config().k, kernel.config().features);
            debug_assert_eq!(own.candidate_waypoints, graph.candidate_waypoints);
            let logp = log_probabilities(&own, kernel.logits(&own, workspace));
            sum.iter_mut().zip(logp).for_each(|(s, l)| *s += l);
        }
        let n = kernels.len() as f32;
        scores = sum.into_iter().map(|s| s / n).collect();
    }
    let probabilities = candidate_probabilities(&graph, &scores);
    let mut targets = decode_by(first.config().decoder, &graph, &scores, &probabilities, Some(deciding));
    let held_by_rule = crate::core::sim::resolve_moves(snapshot.robot_waypoints(), &mut targets);
    let held_back = (0..graph.n_robots)
        .map(|r| {
            let range = graph.candidate_offsets[r] as usize..graph.candidate_offsets[r + 1] as usize;
            let best = range.clone().fold(range.start, |b, c| if scores[c] > scores[b] { c } else { b });
            deciding[r] && (held_by_rule[r] || graph.candidate_waypoints[best] != targets[r])
        })
        .collect();
    Decision {
        targets,
        held_back,
        offsets: graph.candidate_offsets,
        waypoints: graph.candidate_waypoints,
        scores,
        probabilities,
    }
}

/// The log-softmax of the candidate logits within each robot's candidates, per candidate.
fn log_probabilities(graph: &ObsGraph, scores: &[f32]) -> Vec<f32> {
    per_candidate_group(graph, scores, |v, max, sum| v - max - sum.ln())
}

/// The softmax of the candidate logits within each robot's candidates, per candidate.
pub fn candidate_probabilities(graph: &ObsGraph, scores: &[f32]) -> Vec<f32> {
    per_candidate_group(graph, scores, |v, max, sum| (v - max).exp() / sum)
}

/// `f(logit, max, sum)` per candidate, where `max` is the largest logit among its robot's candidates and
/// `sum` their sum of `exp(logit - max)`: the one softmax pass both the probabilities and the
/// log-probabilities read.
fn per_candidate_group(graph: &ObsGraph, scores: &[f32], f: impl Fn(f32, f32, f32) -> f32) -> Vec<f32> {
    let mut out = Vec::with_capacity(scores.len());
    for r in 0..graph.n_robots {
        let group = &scores[graph.candidate_offsets[r] as usize..graph.candidate_offsets[r + 1] as usize];
        let max = group.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
        let sum: f32 = group.iter().map(|&v| (v - max).exp()).sum();
        out.extend(group.iter().map(|&v| f(v, max, sum)));
    }
    out
}

/// Each robot's target (a dense waypoint index) from the candidate logits, chosen so that the simulator's
/// move rule holds nobody back.
///
/// Robots choose one after another, the most confident first (the largest softmax probability of its best
/// candidate; ties by index). Each takes its best candidate that no robot before it took and that is not
/// where a robot still to choose stands; staying is always allowed (nobody may take a waypoint a robot
/// still stands on), so every robot gets a target and no two robots swap. Why not a plain argmax per
/// robot: two robots that want the same waypoint, or each other's, are both held back by the move rule,
/// see the same state next step and ask again, and a deterministic policy then stays stuck for the rest
/// of the episode (measured on `arl-sub-4r`: about a quarter of all moves held back).
pub fn decode_without_conflicts(graph: &ObsGraph, scores: &[f32]) -> Vec<u32> {
    decode_for(graph, scores, &candidate_probabilities(graph, scores), None)
}

/// The targets `decoder` makes of the candidate logits `scores` (and their [`candidate_probabilities`]),
/// for the robots `deciding` marks (all, for `None`). The joint decoder starts from the greedy one's
/// targets: they are its answer wherever it does not run (lone robots, groups past its bounds).
pub fn decode_by(
    decoder: Decoder,
    graph: &ObsGraph,
    scores: &[f32],
    probabilities: &[f32],
    deciding: Option<&[bool]>,
) -> Vec<u32> {
    let greedy = decode_for(graph, scores, probabilities, deciding);
    match decoder {
        Decoder::Greedy => greedy,
        Decoder::Joint => joint::decode_joint(graph, probabilities, deciding, greedy),
    }
}

/// [`decode_without_conflicts`] from the [`candidate_probabilities`] at hand, where only the robots
/// `deciding` marks (all, for `None`) choose; the others keep their own waypoint, which nobody else may
/// then take.
fn decode_for(
    graph: &ObsGraph,
    scores: &[f32],
    probabilities: &[f32],
    deciding: Option<&[bool]>,
) -> Vec<u32> {
    let robots = graph.n_robots;
    let range = |r: usize| graph.candidate_offsets[r] as usize..graph.candidate_offsets[r + 1] as usize;
    let confidence: Vec<f32> =
        (0..robots).map(|r| probabilities[range(r)].iter().fold(0.0f32, |m, &p| m.max(p))).collect();
    let mut order: Vec<usize> = (0..robots).collect();
    order.sort_by(|&a, &b| confidence[b].total_cmp(&confidence[a]).then(a.cmp(&b)));
    // A robot's own waypoint is its first candidate.
    let own = |r: usize| graph.candidate_waypoints[range(r).start];
    let mut standing: HashMap<u32, usize> = (0..robots).map(|r| (own(r), r)).collect();
    let mut taken: std::collections::HashSet<u32> = std::collections::HashSet::with_capacity(robots);
    let mut target = vec![0u32; robots];
    for r in order {
        standing.remove(&own(r));
        if deciding.is_some_and(|d| !d[r]) {
            taken.insert(own(r));
            target[r] = own(r);
            continue;
        }
        let mut cands: Vec<usize> = range(r).collect();
        // Stable: among equal scores the earlier candidate (own waypoint, then lower ids) wins.
        cands.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
        let pick = cands
            .into_iter()
            .map(|c| graph.candidate_waypoints[c])
            .find(|&w| w == own(r) || (!taken.contains(&w) && !standing.contains_key(&w)))
            .unwrap_or(own(r));
        taken.insert(pick);
        target[r] = pick;
    }
    target
}
