//! The fused inference kernel: the GNN's candidate logits without a tensor library, computing only what
//! the logits depend on.
//!
//! After step j the candidate edges can only depend on nodes within K - j hops of a robot, so step j updates
//! only the edges whose receiver is that close and only those nodes (the cone shrinks each step); the
//! decoder runs only on the candidate edges, and each tap is folded straight into the logits. Weights are
//! stored input-major so the inner loops run over the latent width. Buffers live in a [`Workspace`] that is
//! reused across calls, so steady-state inference allocates nothing.

use std::collections::HashMap;

use candle_core::Tensor;

use super::GnnError;
use super::config::{Architecture, GnnConfig};
use super::features::ObsGraph;

/// One dense layer, weights input-major: `w[i * out + o]`.
#[derive(Debug, Clone)]
struct Dense {
    input: usize,
    out: usize,
    w: Vec<f32>,
    b: Vec<f32>,
}

/// A stack of dense layers with ReLU between them (and after the last when `activate_final`).
#[derive(Debug, Clone)]
struct Stack {
    layers: Vec<Dense>,
    activate_final: bool,
}

impl Stack {
    /// Applies the stack to the concatenation of `parts` (no copy of the input), writing `out`.
    #[inline]
    fn apply(&self, parts: &[&[f32]], out: &mut [f32], scratch: &mut [f32]) {
        let n = self.layers.len();
        let width = self.layers[0].out;
        // Layer 0 reads the concatenated parts.
        let first = &self.layers[0];
        let (a, rest) = scratch.split_at_mut(width);
        a.copy_from_slice(&first.b);
        let mut row = 0;
        for part in parts {
            for &x in part.iter() {
                if x != 0.0 {
                    let w = &first.w[row * width..(row + 1) * width];
                    for (acc, &wv) in a.iter_mut().zip(w) {
                        *acc += wv * x;
                    }
                }
                row += 1;
            }
        }
        let b = &mut rest[..width];
        let (mut src, mut dst) = (a, b);
        for (li, layer) in self.layers.iter().enumerate() {
            if li > 0 {
                dst.copy_from_slice(&layer.b);
                for (i, &x) in src.iter().enumerate() {
                    if x != 0.0 {
                        let w = &layer.w[i * width..(i + 1) * width];
                        for (acc, &wv) in dst.iter_mut().zip(w) {
                            *acc += wv * x;
                        }
                    }
                }
                std::mem::swap(&mut src, &mut dst);
            }
            if li + 1 < n || self.activate_final {
                for v in src.iter_mut() {
                    *v = v.max(0.0);
                }
            }
        }
        out.copy_from_slice(src);
    }
}

/// The kernel's weights.
#[derive(Debug, Clone)]
pub struct Kernel {
    cfg: GnnConfig,
    encoder_edge: Stack,
    encoder_node: Stack,
    core: Option<(Stack, Stack)>,
    decoder_edge: Stack,
    /// `[K + 1][latent]` output weights per tap.
    output_w: Vec<f32>,
    output_b: f32,
}

/// Reusable buffers of one inference.
#[derive(Debug, Default, Clone)]
pub struct Workspace {
    h: Vec<f32>,
    e: Vec<f32>,
    agg: Vec<f32>,
    dist: Vec<u32>,
    queue: Vec<u32>,
    in_offsets: Vec<u32>,
    in_edges: Vec<u32>,
    fill: Vec<u32>,
    nodes_by_dist: Vec<u32>,
    edges_by_dist: Vec<u32>,
    tmp: Vec<f32>,
    logits: Vec<f32>,
}

impl Kernel {
    /// Builds the kernel from weight tensors already checked against `cfg` (see `policy_from_tensors`).
    pub fn from_tensors(cfg: &GnnConfig, tensors: &HashMap<String, Tensor>) -> Result<Self, GnnError> {
        let get = |name: &str| -> Result<Vec<f32>, GnnError> {
            let t = tensors.get(name).ok_or_else(|| GnnError::Weights {
                file: "kernel".into(),
                tensor: name.into(),
                reason: "missing".into(),
            })?;
            Ok(t.flatten_all()?.to_vec1::<f32>()?)
        };
        let stack = |name: &str, input: usize| -> Result<Stack, GnnError> {
            let mut layers = Vec::new();
            for l in 0..cfg.mlp_layers {
                let fan_in = if l == 0 { input } else { cfg.latent };
                let w = get(&format!("{name}.{l}.weight"))?; // [out][in]
                let mut wt = vec![0.0; fan_in * cfg.latent];
                for o in 0..cfg.latent {
                    for i in 0..fan_in {
                        wt[i * cfg.latent + o] = w[o * fan_in + i];
                    }
                }
                layers.push(Dense {
                    input: fan_in,
                    out: cfg.latent,
                    w: wt,
                    b: get(&format!("{name}.{l}.bias"))?,
                });
            }
            Ok(Stack { layers, activate_final: cfg.activate_final() })
        };
        let l = cfg.latent;
        Ok(Self {
            cfg: cfg.clone(),
            encoder_edge: stack("encoder.edge", cfg.edge_features)?,
            encoder_node: stack("encoder.node", cfg.node_features)?,
            core: match cfg.architecture {
                Architecture::Linear => None,
                Architecture::NonLinear => Some((stack("core.edge", 3 * l)?, stack("core.node", 2 * l)?)),
            },
            decoder_edge: stack("decoder.edge", l)?,
            output_w: get("output.weight")?,
            output_b: get("output.bias")?[0],
        })
    }

    /// The configuration.
    pub fn config(&self) -> &GnnConfig {
        &self.cfg
    }

    /// Candidate logits of `g` (grouped by `g.candidate_offsets`), valid until the next call on `ws`.
    pub fn logits<'w>(&self, g: &ObsGraph, ws: &'w mut Workspace) -> &'w [f32] {
        let l = self.cfg.latent;
        let k = self.cfg.k as u32;
        let (v, e) = (g.n_nodes, g.n_edges());
        debug_assert!(self.encoder_edge.layers[0].input == 1 && self.encoder_node.layers[0].input == 4);
        self.prepare(g, ws);
        ws.h.resize(v * l, 0.0);
        ws.e.resize(e * l, 0.0);
        ws.agg.resize(l, 0.0);
        ws.tmp.resize(2 * l, 0.0);
        let n_cand = g.candidate_edges.len();
        ws.logits.clear();
        ws.logits.resize(n_cand, self.output_b);
        let Workspace {
            h,
            e: ee,
            agg,
            dist,
            in_offsets,
            in_edges,
            nodes_by_dist,
            edges_by_dist,
            tmp,
            logits,
            ..
        } = ws;
        let edge_dist = |x: u32| dist[g.receivers[x as usize] as usize];
        // Prefix lengths of the distance-sorted lists: everything within `d` hops.
        let node_prefix = |d: u32| nodes_by_dist.partition_point(|&x| dist[x as usize] <= d);
        let edge_prefix = |d: u32| edges_by_dist.partition_point(|&x| edge_dist(x) <= d);

        // Encoders on the whole cone.
        for &n in &nodes_by_dist[..node_prefix(k)] {
            let n = n as usize;
            self.encoder_node.apply(&[&g.node_features[n * 4..n * 4 + 4]], &mut h[n * l..(n + 1) * l], tmp);
        }
        for &x in &edges_by_dist[..edge_prefix(k)] {
            let x = x as usize;
            self.encoder_edge.apply(&[&g.edge_features[x..x + 1]], &mut ee[x * l..(x + 1) * l], tmp);
        }
        self.tap(0, g, ee, logits, tmp);
        for step in 1..=k {
            let reach = k - step;
            match &self.core {
                Some((core_edge, core_node)) => {
                    // Edges first (they read the previous node states), then nodes.
                    for &x in &edges_by_dist[..edge_prefix(reach)] {
                        let x = x as usize;
                        let (s, r) = (g.senders[x] as usize, g.receivers[x] as usize);
                        let mut out = [0f32; 256];
                        core_edge.apply(
                            &[&ee[x * l..(x + 1) * l], &h[r * l..(r + 1) * l], &h[s * l..(s + 1) * l]],
                            &mut out[..l],
                            tmp,
                        );
                        ee[x * l..(x + 1) * l].copy_from_slice(&out[..l]);
                    }
                    if step < k {
                        for &n in &nodes_by_dist[..node_prefix(reach)] {
                            let n = n as usize;
                            mean_into(
                                agg,
                                ee,
                                &in_edges[in_offsets[n] as usize..in_offsets[n + 1] as usize],
                                l,
                            );
                            let mut out = [0f32; 256];
                            core_node.apply(&[agg, &h[n * l..(n + 1) * l]], &mut out[..l], tmp);
                            h[n * l..(n + 1) * l].copy_from_slice(&out[..l]);
                        }
                    }
                }
                None => {
                    // Each edge takes its sender's state; each node the mean of what it receives.
                    for &x in &edges_by_dist[..edge_prefix(reach)] {
                        let x = x as usize;
                        let s = g.senders[x] as usize;
                        ee[x * l..(x + 1) * l].copy_from_slice(&h[s * l..(s + 1) * l]);
                    }
                    if step < k {
                        for &n in &nodes_by_dist[..node_prefix(reach)] {
                            let n = n as usize;
                            mean_into(
                                agg,
                                ee,
                                &in_edges[in_offsets[n] as usize..in_offsets[n + 1] as usize],
                                l,
                            );
                            h[n * l..(n + 1) * l].copy_from_slice(agg);
                        }
                    }
                }
            }
            self.tap(step as usize, g, ee, logits, tmp);
        }
        logits
    }

    /// Folds tap `step` (the decoder on the candidate edges) into the logits.
    fn tap(&self, step: usize, g: &ObsGraph, e: &[f32], logits: &mut [f32], tmp: &mut [f32]) {
        let l = self.cfg.latent;
        let w = &self.output_w[step * l..(step + 1) * l];
        let mut out = [0f32; 256];
        for (c, &x) in g.candidate_edges.iter().enumerate() {
            let x = x as usize;
            self.decoder_edge.apply(&[&e[x * l..(x + 1) * l]], &mut out[..l], tmp);
            logits[c] += out[..l].iter().zip(w).map(|(a, b)| a * b).sum::<f32>();
        }
    }

    /// Hop distances from the robots, in-edge lists and the distance-sorted node and edge lists.
    fn prepare(&self, g: &ObsGraph, ws: &mut Workspace) {
        let (v, e) = (g.n_nodes, g.n_edges());
        ws.in_offsets.clear();
        ws.in_offsets.resize(v + 1, 0);
        for &r in &g.receivers {
            ws.in_offsets[r as usize + 1] += 1;
        }
        for i in 0..v {
            ws.in_offsets[i + 1] += ws.in_offsets[i];
        }
        ws.in_edges.clear();
        ws.in_edges.resize(e, 0);
        ws.fill.clear();
        ws.fill.extend_from_slice(&ws.in_offsets[..v]);
        for (x, &r) in g.receivers.iter().enumerate() {
            ws.in_edges[ws.fill[r as usize] as usize] = x as u32;
            ws.fill[r as usize] += 1;
        }
        // Breadth-first from the robots over the edges backwards (sender of an in-edge is one hop out).
        ws.dist.clear();
        ws.dist.resize(v, u32::MAX);
        ws.queue.clear();
        for r in 0..g.n_robots as u32 {
            ws.dist[r as usize] = 0;
            ws.queue.push(r);
        }
        let limit = self.cfg.k as u32;
        let mut head = 0;
        while head < ws.queue.len() {
            let u = ws.queue[head] as usize;
            head += 1;
            let du = ws.dist[u];
            if du >= limit {
                continue;
            }
            for &x in &ws.in_edges[ws.in_offsets[u] as usize..ws.in_offsets[u + 1] as usize] {
                let s = g.senders[x as usize] as usize;
                if ws.dist[s] == u32::MAX {
                    ws.dist[s] = du + 1;
                    ws.queue.push(s as u32);
                }
            }
        }
        // The queue is already in distance order.
        ws.nodes_by_dist.clear();
        ws.nodes_by_dist.extend_from_slice(&ws.queue);
        ws.edges_by_dist.clear();
        for &n in &ws.queue {
            let n = n as usize;
            ws.edges_by_dist
                .extend_from_slice(&ws.in_edges[ws.in_offsets[n] as usize..ws.in_offsets[n + 1] as usize]);
        }
    }
}

/// The mean of the `edges` rows of `e` into `out` (0 for no edges).
#[inline]
fn mean_into(out: &mut [f32], e: &[f32], edges: &[u32], l: usize) {
    out.fill(0.0);
    for &x in edges {
        let row = &e[x as usize * l..(x as usize + 1) * l];
        for (o, &v) in out.iter_mut().zip(row) {
            *o += v;
        }
    }
    if !edges.is_empty() {
        let inv = 1.0 / edges.len() as f32;
        for o in out.iter_mut() {
            *o *= inv;
        }
    }
}
