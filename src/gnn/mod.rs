//! The learned policy: observation graphs, the two GNN architectures, weight files and the GNN controller.
//!
//! A model directory holds `config.json` ([`GnnConfig`]) and `model.safetensors` (weights named after the
//! modules, see [`GnnConfig::parameters`]). Loading checks every tensor against the config and names the
//! file and the tensor when something does not fit.

pub mod config;
pub mod features;
pub mod grad;
pub mod kernel;
pub mod model;

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use rand::Rng;

pub use config::{Architecture, GnnConfig};
pub use features::ObsGraph;
pub use kernel::{Kernel, Workspace};
pub use model::{GnnPolicy, GraphTensors};

use crate::control::Controller;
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

/// Loads a model directory as the inference kernel (the weights are checked as for the candle model).
pub fn load_kernel_dir(dir: &Path) -> Result<Kernel, GnnError> {
    let (cfg, tensors, file) = load_model_tensors(dir)?;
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
    let cfg: GnnConfig = serde_json::from_str(&text)
        .map_err(|e| GnnError::Config { file: config_file.clone(), reason: e.to_string() })?;
    cfg.validate().map_err(|reason| GnnError::Config { file: config_file, reason })?;
    let bytes = std::fs::read(&weights_path)
        .map_err(|e| GnnError::Io { file: weights_file.clone(), reason: e.to_string() })?;
    let tensors =
        candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(|e| GnnError::Weights {
            file: weights_file.clone(),
            tensor: "*".to_string(),
            reason: format!("not a readable safetensors file (truncated?): {e}"),
        })?;
    Ok((cfg, tensors, weights_file))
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

/// A controller that moves each robot to its highest-scoring candidate (scored by the inference kernel).
#[derive(Debug, Clone)]
pub struct GnnController {
    name: String,
    kernel: Kernel,
    workspace: Workspace,
}

impl GnnController {
    /// Wraps `kernel` under `name`.
    pub fn new(name: String, kernel: Kernel) -> Self {
        Self { name, kernel, workspace: Workspace::default() }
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
        let graph = ObsGraph::from_snapshot(snapshot);
        let scores = self.kernel.logits(&graph, &mut self.workspace);
        Ok((0..snapshot.num_robots())
            .map(|r| {
                let (lo, hi) = (graph.candidate_offsets[r] as usize, graph.candidate_offsets[r + 1] as usize);
                // The first best candidate wins ties: the robot's own waypoint, then lower ids.
                let best = (lo..hi).fold(lo, |b, c| if scores[c] > scores[b] { c } else { b });
                snapshot.id(graph.candidate_waypoints[best])
            })
            .collect())
    }
}
