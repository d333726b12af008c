//! Model configuration (`config.json`) and the parameter layout it implies.

use serde::{Deserialize, Serialize};

use super::features::{EDGE_FEATURES, FeatureSet, NODE_FEATURES};

/// The two architectures of the paper (reference 5.1 and 5.2), spelt `linear` and `non-linear`
/// everywhere (flags, `config.json`, manifests, the service's enum).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Architecture {
    /// Aggregation GNN: a weightless mean-of-senders core between shared decoders.
    #[serde(rename = "linear")]
    Linear,
    /// Non-linear aggregation: a learned graph-network core (edge then node update), shared across steps.
    /// Model directories written before the spelling was unified say `non_linear`; their `config.json`
    /// files are hashed in their manifests, so they are read as they are.
    #[serde(rename = "non-linear", alias = "non_linear")]
    NonLinear,
}

impl Architecture {
    /// Both architectures.
    pub const ALL: [Architecture; 2] = [Architecture::Linear, Architecture::NonLinear];

    /// Its one spelling.
    pub fn name(self) -> &'static str {
        match self {
            Self::Linear => "linear",
            Self::NonLinear => "non-linear",
        }
    }

    /// The architecture of that spelling.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|a| a.name() == name)
    }
}

/// How a non-linear core's node combines the edge states it receives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Aggregation {
    /// Their mean (reference 5.2).
    #[default]
    #[serde(rename = "mean")]
    Mean,
    /// Their mean and, beside it, their elementwise maximum (zero for a node that receives nothing). Why:
    /// a mean over neighbours averages a far cluster's signal with its empty neighbours' at every step,
    /// while a maximum carries the strongest signal along a shortest path undiminished, as a
    /// shortest-path sweep does; the node MLP's first layer takes both, so its input is 3 latents wide.
    #[serde(rename = "mean-max")]
    MeanMax,
    /// `mean-max` and, beside them, an attention-weighted sum: each received edge state `e` scores
    /// `a . e` with one learned vector `a` (`core.attention.weight`), and the node takes the states'
    /// softmax-weighted sum over its in-edges (zero for a node that receives nothing). Why: the mean
    /// weighs every neighbour alike and the maximum picks per element, while attention lets a node follow
    /// whole messages that matter (a direction with work and no rival) and ignore the rest; the node MLP's
    /// input is 4 latents wide.
    #[serde(rename = "mean-max-attention")]
    MeanMaxAttention,
}

impl Aggregation {
    /// Every aggregation.
    pub const ALL: [Aggregation; 3] =
        [Aggregation::Mean, Aggregation::MeanMax, Aggregation::MeanMaxAttention];

    /// Its one spelling.
    pub fn name(self) -> &'static str {
        match self {
            Self::Mean => "mean",
            Self::MeanMax => "mean-max",
            Self::MeanMaxAttention => "mean-max-attention",
        }
    }

    /// The aggregation of that spelling.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|a| a.name() == name)
    }

    /// How many latent-wide blocks the aggregate is (the node MLP's input is one more, its own state).
    pub fn blocks(self) -> usize {
        match self {
            Self::Mean => 1,
            Self::MeanMax => 2,
            Self::MeanMaxAttention => 3,
        }
    }

    /// Whether the aggregate holds the elementwise maximum.
    pub fn has_max(self) -> bool {
        self != Self::Mean
    }

    /// Whether the aggregate holds the attention-weighted sum (and the model the attention vector).
    pub fn has_attention(self) -> bool {
        self == Self::MeanMaxAttention
    }
}

/// How a policy step turns the robots' candidate probabilities into conflict-free targets. The decoder has
/// no weights: a model's weights decode with either.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Decoder {
    /// The most confident robot first, each taking its best candidate nobody has taken (every model
    /// before `joint`).
    #[default]
    #[serde(rename = "greedy")]
    Greedy,
    /// The conflict-free targets with the largest sum of log-probabilities over the team (exact per group
    /// of robots that share candidates, up to 64 robots a group).
    #[serde(rename = "joint")]
    Joint,
}

impl Decoder {
    /// Both.
    pub const ALL: [Decoder; 2] = [Decoder::Greedy, Decoder::Joint];

    /// Its one spelling.
    pub fn name(self) -> &'static str {
        match self {
            Self::Greedy => "greedy",
            Self::Joint => "joint",
        }
    }

    /// The decoder of that spelling.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|d| d.name() == name)
    }
}

/// The attention vector's weight name (`[1, latent]`), under the `mean-max-attention` aggregation only.
pub const ATTENTION: &str = "core.attention.weight";

/// A model's shape. Weights are named after the modules (`encoder.node.0.weight`, ...).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GnnConfig {
    /// Which architecture.
    pub architecture: Architecture,
    /// Receptive field: message-passing steps.
    pub k: usize,
    /// Latent width (16 in the paper).
    #[serde(default = "default_latent")]
    pub latent: usize,
    /// Layers per MLP (3 in the paper).
    #[serde(default = "default_mlp_layers")]
    pub mlp_layers: usize,
    /// What the nodes carry; the paper's set when absent (every model before the `distances` set).
    #[serde(default, skip_serializing_if = "is_paper")]
    pub features: FeatureSet,
    /// How the core aggregates; the paper's mean when absent (every model before `mean-max`).
    #[serde(default, skip_serializing_if = "is_mean")]
    pub aggregation: Aggregation,
    /// How its logits become targets; the greedy decoder when absent (every model before `joint`).
    #[serde(default, skip_serializing_if = "is_greedy")]
    pub decoder: Decoder,
    /// Node feature width; must be the feature set's (4 for the paper's, 7 for `distances`).
    #[serde(default = "default_node_features")]
    pub node_features: usize,
    /// Edge feature width; must be 1.
    #[serde(default = "default_edge_features")]
    pub edge_features: usize,
}

fn default_latent() -> usize {
    16
}
fn default_mlp_layers() -> usize {
    3
}
fn default_node_features() -> usize {
    NODE_FEATURES
}
fn default_edge_features() -> usize {
    EDGE_FEATURES
}
fn is_paper(features: &FeatureSet) -> bool {
    *features == FeatureSet::Paper
}
fn is_mean(aggregation: &Aggregation) -> bool {
    *aggregation == Aggregation::Mean
}
fn is_greedy(decoder: &Decoder) -> bool {
    *decoder == Decoder::Greedy
}

impl GnnConfig {
    /// The paper's setting for `architecture` with receptive field `k`.
    pub fn paper(architecture: Architecture, k: usize) -> Self {
        Self {
            architecture,
            k,
            latent: default_latent(),
            mlp_layers: default_mlp_layers(),
            features: FeatureSet::Paper,
            aggregation: Aggregation::Mean,
            decoder: Decoder::Greedy,
            node_features: NODE_FEATURES,
            edge_features: EDGE_FEATURES,
        }
    }

    /// The same model shape with node features `features`.
    pub fn with_features(self, features: FeatureSet) -> Self {
        Self { features, node_features: features.node_width(), ..self }
    }

    /// Whether `other` has the same weights' shapes (it may decode differently).
    pub fn same_shape(&self, other: &GnnConfig) -> bool {
        *self == GnnConfig { decoder: self.decoder, ..other.clone() }
    }

    /// Checks the values a model can be built from.
    pub fn validate(&self) -> Result<(), String> {
        let width = self.features.node_width();
        if self.node_features != width || self.edge_features != EDGE_FEATURES {
            return Err(format!(
                "node_features/edge_features must be {width}/{EDGE_FEATURES} for the `{}` features, got {}/{}",
                self.features.name(),
                self.node_features,
                self.edge_features
            ));
        }
        if !(1..=256).contains(&self.latent) {
            return Err(format!("latent must be 1..=256, got {}", self.latent));
        }
        if !(1..=8).contains(&self.mlp_layers) {
            return Err(format!("mlp_layers must be 1..=8, got {}", self.mlp_layers));
        }
        if !(1..=64).contains(&self.k) {
            return Err(format!("k must be 1..=64, got {}", self.k));
        }
        if self.architecture == Architecture::Linear && self.aggregation != Aggregation::Mean {
            return Err(format!(
                "aggregation must be `mean` for the linear architecture (its core has no weights), got `{}`",
                self.aggregation.name()
            ));
        }
        Ok(())
    }

    /// Whether MLPs end with a ReLU (the linear architecture's do, reference 5.1).
    pub fn activate_final(&self) -> bool {
        self.architecture == Architecture::Linear
    }

    /// The MLPs of the model as `(name, input width)`; each has `mlp_layers` layers of width `latent`.
    pub fn mlps(&self) -> Vec<(&'static str, usize)> {
        let l = self.latent;
        let mut out = vec![("encoder.edge", self.edge_features), ("encoder.node", self.node_features)];
        if self.architecture == Architecture::NonLinear {
            out.push(("core.edge", 3 * l));
            out.push(("core.node", (self.aggregation.blocks() + 1) * l));
        }
        out.push(("decoder.edge", l));
        out
    }

    /// Whether the model has the attention vector ([`ATTENTION`]): a non-linear core under an aggregation
    /// with attention (the linear core aggregates by the mean alone).
    pub fn has_attention_vector(&self) -> bool {
        self.architecture == Architecture::NonLinear && self.aggregation.has_attention()
    }

    /// Every weight tensor with its shape, in a fixed order.
    pub fn parameters(&self) -> Vec<(String, Vec<usize>)> {
        let mut out = Vec::new();
        for (name, input) in self.mlps() {
            for layer in 0..self.mlp_layers {
                let fan_in = if layer == 0 { input } else { self.latent };
                out.push((format!("{name}.{layer}.weight"), vec![self.latent, fan_in]));
                out.push((format!("{name}.{layer}.bias"), vec![self.latent]));
            }
        }
        if self.has_attention_vector() {
            out.push((ATTENTION.to_string(), vec![1, self.latent]));
        }
        out.push(("output.weight".to_string(), vec![1, self.latent * (self.k + 1)]));
        out.push(("output.bias".to_string(), vec![1]));
        out
    }

    /// Total number of weights.
    pub fn parameter_count(&self) -> usize {
        self.parameters().iter().map(|(_, s)| s.iter().product::<usize>()).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parameter_counts() {
        // Encoders, decoder and core as in reference 5.4 (edge logits only: no globals, no value head).
        let nl = GnnConfig::paper(Architecture::NonLinear, 19);
        let enc = (16 + 16 + 272 + 272) + (4 * 16 + 16 + 272 + 272);
        let core = (48 * 16 + 16 + 544) + (32 * 16 + 16 + 544);
        assert_eq!(nl.parameter_count(), enc + core + 816 + 16 * 20 + 1);
        let lin = GnnConfig::paper(Architecture::Linear, 19);
        assert_eq!(lin.parameter_count(), enc + 816 + 16 * 20 + 1);
        assert!(GnnConfig { k: 0, ..nl.clone() }.validate().is_err());
        assert!(nl.validate().is_ok());
        let wide = nl.clone().with_features(FeatureSet::Distances);
        assert!(wide.validate().is_ok());
        assert_eq!(wide.parameter_count(), nl.parameter_count() + 3 * 16);
        assert!(GnnConfig { node_features: 4, ..wide }.validate().is_err());
        // Mean-max widens the node MLP's first layer by one latent block, and only the non-linear core has one.
        let max = GnnConfig { aggregation: Aggregation::MeanMax, ..nl.clone() };
        assert!(max.validate().is_ok());
        assert_eq!(max.parameter_count(), nl.parameter_count() + 16 * 16);
        assert!(serde_json::to_string(&max).unwrap().contains("\"aggregation\":\"mean-max\""));
        assert!(GnnConfig { aggregation: Aggregation::MeanMax, ..lin.clone() }.validate().is_err());
        // Attention adds one more block and the attention vector.
        let att = GnnConfig { aggregation: Aggregation::MeanMaxAttention, ..nl.clone() };
        assert!(att.validate().is_ok());
        assert_eq!(att.parameter_count(), max.parameter_count() + 16 * 16 + 16);
        assert!(att.parameters().iter().any(|(n, s)| n == ATTENTION && s == &vec![1, 16]));
        assert!(!max.parameters().iter().any(|(n, _)| n == ATTENTION));
        assert!(GnnConfig { aggregation: Aggregation::MeanMaxAttention, ..lin.clone() }.validate().is_err());
        // A paper config reads and writes as before the feature sets (its file hashes stay valid).
        let text = serde_json::to_string(&nl).unwrap();
        assert!(
            !text.contains("\"features\"")
                && !text.contains("\"aggregation\"")
                && !text.contains("\"decoder\"")
        );
        // The decoder has no weights: a joint config is the same shape and writes its decoder.
        let joint = GnnConfig { decoder: Decoder::Joint, ..nl.clone() };
        assert!(joint.same_shape(&nl) && joint != nl && !max.same_shape(&nl));
        assert_eq!(joint.parameter_count(), nl.parameter_count());
        assert!(serde_json::to_string(&joint).unwrap().contains("\"decoder\":\"joint\""));
        assert_eq!(serde_json::from_str::<GnnConfig>(&text).unwrap(), nl);
    }
}
