//! The two GNN policies in candle, op by op (the reference implementation and the training graph).
//!
//! After an encoder, K message-passing steps share one core; a shared edge decoder is tapped after the
//! encoder and after every step, the K + 1 taps are concatenated and a linear layer gives one logit per edge.
//! Only the candidate -> robot edges' logits are used, so the decoder runs on those edges alone.

use candle_core::{D, DType, Device, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};

use super::config::{Aggregation, Architecture, GnnConfig};
use super::features::ObsGraph;

/// A stack of linear layers with ReLU between them (and after the last one when `activate_final`).
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
    activate_final: bool,
}

impl Mlp {
    /// Layers `vb.pp(0)`, `vb.pp(1)`, ... of width `latent`.
    pub fn new(
        input: usize,
        latent: usize,
        layers: usize,
        activate_final: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let layers = (0..layers)
            .map(|i| linear(if i == 0 { input } else { latent }, latent, vb.pp(i.to_string())))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { layers, activate_final })
    }
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let mut xs = xs.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            xs = layer.forward(&xs)?;
            if i + 1 < self.layers.len() || self.activate_final {
                xs = xs.relu()?;
            }
        }
        Ok(xs)
    }
}

/// One observation graph (or a disjoint union of several) as tensors.
#[derive(Debug, Clone)]
pub struct GraphTensors {
    /// `[V, 4]` node features.
    pub nodes: Tensor,
    /// `[E, 1]` edge features.
    pub edges: Tensor,
    /// `[E]` sender of each edge.
    pub senders: Tensor,
    /// `[E]` receiver of each edge.
    pub receivers: Tensor,
    /// `[V, 1]` inverse in-degree, for mean aggregation.
    pub inv_degree: Tensor,
    /// `[C]` candidate -> robot edges.
    pub candidates: Tensor,
    /// Number of nodes.
    pub n_nodes: usize,
}

impl GraphTensors {
    /// Tensors of a disjoint union of graphs: node and edge indices are offset per graph.
    pub fn batch(graphs: &[&ObsGraph], dev: &Device) -> Result<Self> {
        let (mut nodes, mut edges, mut senders, mut receivers, mut inv, mut candidates) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut node_base, mut edge_base) = (0u32, 0u32);
        let width = graphs.first().map_or(super::features::NODE_FEATURES, |g| g.node_width);
        for g in graphs {
            if g.node_width != width {
                candle_core::bail!("a batch mixes node feature widths {width} and {}", g.node_width);
            }
            nodes.extend_from_slice(&g.node_features);
            edges.extend_from_slice(&g.edge_features);
            senders.extend(g.senders.iter().map(|&s| s + node_base));
            receivers.extend(g.receivers.iter().map(|&r| r + node_base));
            inv.extend(g.inverse_in_degree());
            candidates.extend(g.candidate_edges.iter().map(|&c| c + edge_base));
            node_base += g.n_nodes as u32;
            edge_base += g.n_edges() as u32;
        }
        let (v, e) = (node_base as usize, edge_base as usize);
        Ok(Self {
            nodes: Tensor::from_vec(nodes, (v, width), dev)?,
            edges: Tensor::from_vec(edges, (e, super::features::EDGE_FEATURES), dev)?,
            senders: Tensor::from_vec(senders, e, dev)?,
            receivers: Tensor::from_vec(receivers, e, dev)?,
            inv_degree: Tensor::from_vec(inv, (v, 1), dev)?,
            candidates: Tensor::from_vec(candidates.clone(), candidates.len(), dev)?,
            n_nodes: v,
        })
    }

    /// Mean over received edges of `edge_values` (`[E, L]` -> `[V, L]`; 0 where nothing is received).
    fn mean_received(&self, edge_values: &Tensor) -> Result<Tensor> {
        let width = edge_values.dim(1)?;
        let zeros = Tensor::zeros((self.n_nodes, width), edge_values.dtype(), edge_values.device())?;
        zeros.index_add(&self.receivers, edge_values, 0)?.broadcast_mul(&self.inv_degree)
    }

    /// Attention-weighted sum over received edges of `edge_values` (`[E, L]` -> `[V, L]`; 0 where nothing
    /// is received): weights are the softmax, per receiver, of the scores `edge_values a^T` for `a`
    /// `[1, L]`. Each receiver's scores are shifted by their maximum, read off the values as a constant
    /// (the softmax does not depend on the shift, so neither does its gradient).
    fn attention_received(&self, edge_values: &Tensor, a: &Tensor) -> Result<Tensor> {
        let scores = edge_values.matmul(&a.t()?)?;
        let values = scores.flatten_all()?.to_vec1::<f32>()?;
        let receivers = self.receivers.to_vec1::<u32>()?;
        let mut top = vec![f32::NEG_INFINITY; self.n_nodes];
        for (&r, &v) in receivers.iter().zip(&values) {
            top[r as usize] = top[r as usize].max(v);
        }
        let shift: Vec<f32> = receivers.iter().map(|&r| top[r as usize]).collect();
        let shift = Tensor::from_vec(shift, (values.len(), 1), edge_values.device())?;
        let w = scores.sub(&shift)?.exp()?;
        let dev = edge_values.device();
        let sums =
            Tensor::zeros((self.n_nodes, 1), edge_values.dtype(), dev)?.index_add(&self.receivers, &w, 0)?;
        // A node that receives nothing divides its zero by one.
        let none: Vec<f32> = top.iter().map(|t| if t.is_finite() { 0.0 } else { 1.0 }).collect();
        let sums = sums.add(&Tensor::from_vec(none, (self.n_nodes, 1), dev)?)?;
        let width = edge_values.dim(1)?;
        Tensor::zeros((self.n_nodes, width), edge_values.dtype(), dev)?
            .index_add(&self.receivers, &edge_values.broadcast_mul(&w)?, 0)?
            .broadcast_div(&sums)
    }

    /// Elementwise maximum over received edges of `edge_values` (`[E, L]` -> `[V, L]`; 0 where nothing is
    /// received). Which edge holds each maximum is read off the values (the first in edge order, as the
    /// kernel breaks ties), then gathered, so the gradient flows to that edge alone.
    fn max_received(&self, edge_values: &Tensor) -> Result<Tensor> {
        let (n_edges, width) = edge_values.dims2()?;
        let values = edge_values.flatten_all()?.to_vec1::<f32>()?;
        // Per node and element, the flat index of the value held so far; `none` (the zero padded on
        // below) where nothing is received.
        let none = (n_edges * width) as u32;
        let mut at = vec![none; self.n_nodes * width];
        for (x, r) in self.receivers.to_vec1::<u32>()?.into_iter().enumerate() {
            let held = &mut at[r as usize * width..(r as usize + 1) * width];
            for (o, slot) in held.iter_mut().enumerate() {
                let i = x * width + o;
                // Edges come in order, so strictly greater keeps the first edge on ties.
                if *slot == none || values[i] > values[*slot as usize] {
                    *slot = i as u32;
                }
            }
        }
        let at = Tensor::from_vec(at, self.n_nodes * width, edge_values.device())?;
        let padded = Tensor::cat(
            &[&edge_values.flatten_all()?, &Tensor::zeros(1, edge_values.dtype(), edge_values.device())?],
            0,
        )?;
        padded.index_select(&at, 0)?.reshape((self.n_nodes, width))
    }
}

/// A GNN policy: per candidate -> robot edge, one logit.
#[derive(Debug, Clone)]
pub struct GnnPolicy {
    cfg: GnnConfig,
    encoder_edge: Mlp,
    encoder_node: Mlp,
    core: Option<(Mlp, Mlp)>,
    decoder_edge: Mlp,
    output: Linear,
    /// `[1, latent]` attention vector, under `mean-max-attention`.
    attention: Option<Tensor>,
}

impl GnnPolicy {
    /// Builds the model; weight names follow the module structure (see [`GnnConfig::parameters`]).
    pub fn new(cfg: &GnnConfig, vb: VarBuilder) -> Result<Self> {
        let (l, n, act) = (cfg.latent, cfg.mlp_layers, cfg.activate_final());
        let encoder_edge = Mlp::new(cfg.edge_features, l, n, act, vb.pp("encoder.edge"))?;
        let encoder_node = Mlp::new(cfg.node_features, l, n, act, vb.pp("encoder.node"))?;
        let core = match cfg.architecture {
            Architecture::Linear => None,
            Architecture::NonLinear => Some((
                Mlp::new(3 * l, l, n, act, vb.pp("core.edge"))?,
                Mlp::new((cfg.aggregation.blocks() + 1) * l, l, n, act, vb.pp("core.node"))?,
            )),
        };
        let decoder_edge = Mlp::new(l, l, n, act, vb.pp("decoder.edge"))?;
        let output = linear(l * (cfg.k + 1), 1, vb.pp("output"))?;
        let attention = if cfg.has_attention_vector() {
            Some(vb.pp("core.attention").get((1, l), "weight")?)
        } else {
            None
        };
        Ok(Self { cfg: cfg.clone(), encoder_edge, encoder_node, core, decoder_edge, output, attention })
    }

    /// The configuration.
    pub fn config(&self) -> &GnnConfig {
        &self.cfg
    }

    /// Logits of the candidate edges, `[C]`.
    pub fn forward(&self, g: &GraphTensors) -> Result<Tensor> {
        let mut h = self.encoder_node.forward(&g.nodes)?;
        let mut e = self.encoder_edge.forward(&g.edges)?;
        let mut taps = vec![self.decoder_edge.forward(&e.index_select(&g.candidates, 0)?)?];
        for _ in 0..self.cfg.k {
            match &self.core {
                None => {
                    // Each edge takes its sender's latent; each node the mean of what it receives.
                    e = h.index_select(&g.senders, 0)?;
                    taps.push(self.decoder_edge.forward(&e.index_select(&g.candidates, 0)?)?);
                    h = g.mean_received(&e)?;
                }
                Some((core_edge, core_node)) => {
                    let hr = h.index_select(&g.receivers, 0)?;
                    let hs = h.index_select(&g.senders, 0)?;
                    e = core_edge.forward(&Tensor::cat(&[&e, &hr, &hs], 1)?)?;
                    let agg = g.mean_received(&e)?;
                    h = match (self.cfg.aggregation, &self.attention) {
                        (Aggregation::Mean, _) => core_node.forward(&Tensor::cat(&[&agg, &h], 1)?)?,
                        (Aggregation::MeanMaxAttention, Some(a)) => core_node.forward(&Tensor::cat(
                            &[&agg, &g.max_received(&e)?, &g.attention_received(&e, a)?, &h],
                            1,
                        )?)?,
                        _ => core_node.forward(&Tensor::cat(&[&agg, &g.max_received(&e)?, &h], 1)?)?,
                    };
                    taps.push(self.decoder_edge.forward(&e.index_select(&g.candidates, 0)?)?);
                }
            }
        }
        self.output.forward(&Tensor::cat(&taps, 1)?)?.squeeze(1)
    }
}

/// Per-robot log-softmax of candidate logits: `group[c]` is the robot (0..groups) of candidate c.
pub fn grouped_log_softmax(logits: &Tensor, group: &Tensor, groups: usize) -> Result<Tensor> {
    // One global shift keeps exp() in range; the shift cancels within every group.
    let shifted = logits.broadcast_sub(&logits.max(D::Minus1)?)?;
    let exp = shifted.exp()?;
    let sums = Tensor::zeros(groups, DType::F32, logits.device())?.index_add(group, &exp, 0)?;
    shifted.sub(&sums.log()?.index_select(group, 0)?)
}
