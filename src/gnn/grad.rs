//! Hand-written backward pass of the GNN policy for behaviour cloning: the loss and the gradient of every
//! weight for a batch, without building candle's autograd graph (about a dozen tensor ops per step and
//! layer). The result feeds candle's optimiser through a `GradStore`; tests check it against candle's
//! autograd on the op-by-op model.

use std::collections::HashMap;

use rayon::prelude::*;

use super::config::{Architecture, GnnConfig};
use super::features::{EDGE_FEATURES, NODE_FEATURES, ObsGraph};

/// Rows handled by one parallel task; fixed, so sums are grouped the same way on any number of threads.
const ROWS_PER_TASK: usize = 256;

/// Weights or gradients by name, each row-major as candle stores it (`[out][in]` for a weight).
pub type FlatParams = HashMap<String, Vec<f32>>;

/// One MLP's weights.
struct Mlp<'a> {
    w: Vec<&'a [f32]>,
    b: Vec<&'a [f32]>,
    inputs: Vec<usize>,
    latent: usize,
    activate_final: bool,
}

/// Inputs and post-activation outputs of every layer, for the rows one MLP ran on.
struct Cache {
    acts: Vec<Vec<f32>>,
}

impl<'a> Mlp<'a> {
    fn new(cfg: &GnnConfig, params: &'a FlatParams, name: &str, input: usize) -> Self {
        let mut w = Vec::new();
        let mut b = Vec::new();
        let mut inputs = Vec::new();
        for l in 0..cfg.mlp_layers {
            w.push(params[&format!("{name}.{l}.weight")].as_slice());
            b.push(params[&format!("{name}.{l}.bias")].as_slice());
            inputs.push(if l == 0 { input } else { cfg.latent });
        }
        Self { w, b, inputs, latent: cfg.latent, activate_final: cfg.activate_final() }
    }

    fn relu_after(&self, layer: usize) -> bool {
        layer + 1 < self.w.len() || self.activate_final
    }

    fn forward(&self, x: Vec<f32>, rows: usize) -> Cache {
        let mut acts = vec![x];
        for l in 0..self.w.len() {
            let (input, out) = (self.inputs[l], self.latent);
            // Input-major weights: the inner loop runs over the outputs and vectorises.
            let mut wt = vec![0f32; input * out];
            for o in 0..out {
                for i in 0..input {
                    wt[i * out + o] = self.w[l][o * input + i];
                }
            }
            let prev = acts.last().expect("input");
            let mut y = vec![0f32; rows * out];
            let relu = self.relu_after(l);
            y.par_chunks_mut(out * ROWS_PER_TASK).enumerate().for_each(|(c, block)| {
                for (k, yr) in block.chunks_exact_mut(out).enumerate() {
                    let r = c * ROWS_PER_TASK + k;
                    yr.copy_from_slice(self.b[l]);
                    for (i, &xv) in prev[r * input..(r + 1) * input].iter().enumerate() {
                        for (acc, &wv) in yr.iter_mut().zip(&wt[i * out..(i + 1) * out]) {
                            *acc = wv.mul_add(xv, *acc);
                        }
                    }
                    if relu {
                        for v in yr.iter_mut() {
                            *v = v.max(0.0);
                        }
                    }
                }
            });
            acts.push(y);
        }
        Cache { acts }
    }

    /// Backpropagates `d_out` (rows x latent), adding weight gradients to `grads` under `name`; returns the
    /// gradient of the input.
    fn backward(
        &self,
        cache: &Cache,
        mut d: Vec<f32>,
        rows: usize,
        grads: &mut FlatParams,
        name: &str,
    ) -> Vec<f32> {
        for l in (0..self.w.len()).rev() {
            let (input, out) = (self.inputs[l], self.latent);
            let y = &cache.acts[l + 1];
            if self.relu_after(l) {
                for (dv, &yv) in d.iter_mut().zip(y) {
                    if yv <= 0.0 {
                        *dv = 0.0;
                    }
                }
            }
            let x = &cache.acts[l];
            // Weight and bias gradients: one pass of per-row outer products per block of rows; the block
            // sums are added in block order, so the result does not depend on the thread count.
            let partials: Vec<Vec<f32>> = d
                .par_chunks(out * ROWS_PER_TASK)
                .enumerate()
                .map(|(c, dblock)| {
                    let mut acc = vec![0f32; out * input + out];
                    for (k, dr) in dblock.chunks_exact(out).enumerate() {
                        let r = c * ROWS_PER_TASK + k;
                        let xr = &x[r * input..(r + 1) * input];
                        for (o, &g) in dr.iter().enumerate() {
                            if g != 0.0 {
                                for (a, &xv) in acc[o * input..(o + 1) * input].iter_mut().zip(xr) {
                                    *a = g.mul_add(xv, *a);
                                }
                                acc[out * input + o] += g;
                            }
                        }
                    }
                    acc
                })
                .collect();
            let mut total = vec![0f32; out * input + out];
            for part in &partials {
                for (t, &p) in total.iter_mut().zip(part) {
                    *t += p;
                }
            }
            let (gw, gb) = total.split_at(out * input);
            add_into(grads, &format!("{name}.{l}.weight"), gw);
            add_into(grads, &format!("{name}.{l}.bias"), gb);
            let mut dx = vec![0f32; rows * input];
            dx.par_chunks_mut(input).enumerate().for_each(|(r, dxr)| {
                for o in 0..out {
                    let g = d[r * out + o];
                    if g != 0.0 {
                        for (acc, &wv) in dxr.iter_mut().zip(&self.w[l][o * input..(o + 1) * input]) {
                            *acc += g * wv;
                        }
                    }
                }
            });
            d = dx;
        }
        d
    }
}

fn add_into(grads: &mut FlatParams, name: &str, values: &[f32]) {
    let entry = grads.entry(name.to_string()).or_insert_with(|| vec![0.0; values.len()]);
    for (a, &v) in entry.iter_mut().zip(values) {
        *a += v;
    }
}

/// A batch as one disjoint union, with labels.
struct Batch {
    nodes: Vec<f32>,
    edges: Vec<f32>,
    snd: Vec<u32>,
    rcv: Vec<u32>,
    inv_degree: Vec<f32>,
    candidates: Vec<u32>,
    group: Vec<u32>,
    picked: Vec<u32>,
    n_nodes: usize,
    n_robots: usize,
}

impl Batch {
    fn new(graphs: &[(&ObsGraph, &[u32])]) -> Self {
        let mut b = Batch {
            nodes: Vec::new(),
            edges: Vec::new(),
            snd: Vec::new(),
            rcv: Vec::new(),
            inv_degree: Vec::new(),
            candidates: Vec::new(),
            group: Vec::new(),
            picked: Vec::new(),
            n_nodes: 0,
            n_robots: 0,
        };
        let mut edge_base = 0u32;
        for (g, labels) in graphs {
            let node_base = b.n_nodes as u32;
            b.nodes.extend_from_slice(&g.node_features);
            b.edges.extend_from_slice(&g.edge_features);
            b.snd.extend(g.senders.iter().map(|&s| s + node_base));
            b.rcv.extend(g.receivers.iter().map(|&r| r + node_base));
            b.inv_degree.extend(g.inverse_in_degree());
            let cand_base = b.candidates.len() as u32;
            b.candidates.extend(g.candidate_edges.iter().map(|&c| c + edge_base));
            for r in 0..g.n_robots {
                for _ in g.candidate_offsets[r]..g.candidate_offsets[r + 1] {
                    b.group.push((b.n_robots + r) as u32);
                }
                b.picked.push(cand_base + g.candidate_offsets[r] + labels[r]);
            }
            b.n_nodes += g.n_nodes;
            b.n_robots += g.n_robots;
            edge_base += g.n_edges() as u32;
        }
        b
    }
}

fn gather(src: &[f32], idx: &[u32], l: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(idx.len() * l);
    for &i in idx {
        out.extend_from_slice(&src[i as usize * l..(i as usize + 1) * l]);
    }
    out
}

fn mean_received(e: &[f32], b: &Batch, l: usize) -> Vec<f32> {
    let mut agg = vec![0f32; b.n_nodes * l];
    for (x, &r) in b.rcv.iter().enumerate() {
        for o in 0..l {
            agg[r as usize * l + o] += e[x * l + o];
        }
    }
    for (v, &inv) in b.inv_degree.iter().enumerate() {
        for o in 0..l {
            agg[v * l + o] *= inv;
        }
    }
    agg
}

/// Mean per-robot cross-entropy of `graphs` (each with the expert's candidate index per robot) and the
/// gradient of every weight in `params`.
pub fn loss_and_grads(
    cfg: &GnnConfig,
    params: &FlatParams,
    graphs: &[(&ObsGraph, &[u32])],
) -> (f32, FlatParams) {
    let l = cfg.latent;
    let k = cfg.k;
    let b = Batch::new(graphs);
    let (ne, nc) = (b.snd.len(), b.candidates.len());
    let enc_n = Mlp::new(cfg, params, "encoder.node", NODE_FEATURES);
    let enc_e = Mlp::new(cfg, params, "encoder.edge", EDGE_FEATURES);
    let dec = Mlp::new(cfg, params, "decoder.edge", l);
    let core = (cfg.architecture == Architecture::NonLinear)
        .then(|| (Mlp::new(cfg, params, "core.edge", 3 * l), Mlp::new(cfg, params, "core.node", 2 * l)));

    // Forward, keeping what the backward pass needs.
    let c_h0 = enc_n.forward(b.nodes.clone(), b.n_nodes);
    let c_e0 = enc_e.forward(b.edges.clone(), ne);
    let mut hs: Vec<Vec<f32>> = vec![c_h0.acts.last().expect("output").clone()];
    let mut es: Vec<Vec<f32>> = vec![c_e0.acts.last().expect("output").clone()];
    let mut edge_caches = Vec::new();
    let mut node_caches = Vec::new();
    for j in 1..=k {
        let (h_prev, e_prev) = (&hs[j - 1], &es[j - 1]);
        let e_j = match &core {
            Some((core_e, _)) => {
                let mut input = Vec::with_capacity(ne * 3 * l);
                for x in 0..ne {
                    input.extend_from_slice(&e_prev[x * l..(x + 1) * l]);
                    let (r, s) = (b.rcv[x] as usize, b.snd[x] as usize);
                    input.extend_from_slice(&h_prev[r * l..(r + 1) * l]);
                    input.extend_from_slice(&h_prev[s * l..(s + 1) * l]);
                }
                let cache = core_e.forward(input, ne);
                let out = cache.acts.last().expect("output").clone();
                edge_caches.push(cache);
                out
            }
            None => gather(h_prev, &b.snd, l),
        };
        let h_j = if j < k {
            let agg = mean_received(&e_j, &b, l);
            match &core {
                Some((_, core_n)) => {
                    let mut input = Vec::with_capacity(b.n_nodes * 2 * l);
                    for v in 0..b.n_nodes {
                        input.extend_from_slice(&agg[v * l..(v + 1) * l]);
                        input.extend_from_slice(&h_prev[v * l..(v + 1) * l]);
                    }
                    let cache = core_n.forward(input, b.n_nodes);
                    let out = cache.acts.last().expect("output").clone();
                    node_caches.push(cache);
                    out
                }
                None => agg,
            }
        } else {
            Vec::new()
        };
        es.push(e_j);
        hs.push(h_j);
    }
    let dec_caches: Vec<Cache> = es.iter().map(|e| dec.forward(gather(e, &b.candidates, l), nc)).collect();
    let out_w = &params["output.weight"];
    let out_b = params["output.bias"][0];
    let logits: Vec<f32> = (0..nc)
        .map(|c| {
            out_b
                + (0..=k)
                    .map(|j| {
                        let tap = &dec_caches[j].acts.last().expect("output")[c * l..(c + 1) * l];
                        tap.iter().zip(&out_w[j * l..(j + 1) * l]).map(|(a, w)| a * w).sum::<f32>()
                    })
                    .sum::<f32>()
        })
        .collect();

    // Loss and its gradient at the logits: softmax within each robot's candidates.
    let mut max_g = vec![f32::NEG_INFINITY; b.n_robots];
    for (c, &g) in b.group.iter().enumerate() {
        max_g[g as usize] = max_g[g as usize].max(logits[c]);
    }
    let mut sum_g = vec![0f32; b.n_robots];
    for (c, &g) in b.group.iter().enumerate() {
        sum_g[g as usize] += (logits[c] - max_g[g as usize]).exp();
    }
    let mut loss = 0f32;
    for (r, &p) in b.picked.iter().enumerate() {
        loss += max_g[r] + sum_g[r].ln() - logits[p as usize];
    }
    let n = b.n_robots as f32;
    loss /= n;
    let mut d_logit: Vec<f32> = (0..nc)
        .map(|c| {
            let g = b.group[c] as usize;
            (logits[c] - max_g[g]).exp() / sum_g[g] / n
        })
        .collect();
    for &p in &b.picked {
        d_logit[p as usize] -= 1.0 / n;
    }

    // Backward.
    let mut grads = FlatParams::new();
    let mut d_out_w = vec![0f32; (k + 1) * l];
    for j in 0..=k {
        let tap = dec_caches[j].acts.last().expect("output");
        for c in 0..nc {
            for o in 0..l {
                d_out_w[j * l + o] += d_logit[c] * tap[c * l + o];
            }
        }
    }
    add_into(&mut grads, "output.weight", &d_out_w);
    add_into(&mut grads, "output.bias", &[d_logit.iter().sum::<f32>()]);
    let tap_grad = |j: usize, grads: &mut FlatParams, d_e: &mut [f32]| {
        let mut d_tap = vec![0f32; nc * l];
        for c in 0..nc {
            for o in 0..l {
                d_tap[c * l + o] = d_logit[c] * out_w[j * l + o];
            }
        }
        let d_in = dec.backward(&dec_caches[j], d_tap, nc, grads, "decoder.edge");
        for (c, &x) in b.candidates.iter().enumerate() {
            for o in 0..l {
                d_e[x as usize * l + o] += d_in[c * l + o];
            }
        }
    };
    let mut d_e = vec![0f32; ne * l];
    let mut d_h = vec![0f32; b.n_nodes * l];
    for j in (1..=k).rev() {
        tap_grad(j, &mut grads, &mut d_e);
        let mut d_h_prev = vec![0f32; b.n_nodes * l];
        if j < k {
            // h_j = node update (or the plain mean) of the received e_j.
            let d_agg = match &core {
                Some((_, core_n)) => {
                    let d_in = core_n.backward(
                        &node_caches[j - 1],
                        std::mem::take(&mut d_h),
                        b.n_nodes,
                        &mut grads,
                        "core.node",
                    );
                    let mut d_agg = vec![0f32; b.n_nodes * l];
                    for v in 0..b.n_nodes {
                        d_agg[v * l..(v + 1) * l].copy_from_slice(&d_in[v * 2 * l..v * 2 * l + l]);
                        for o in 0..l {
                            d_h_prev[v * l + o] += d_in[v * 2 * l + l + o];
                        }
                    }
                    d_agg
                }
                None => std::mem::take(&mut d_h),
            };
            for (x, &r) in b.rcv.iter().enumerate() {
                let inv = b.inv_degree[r as usize];
                for o in 0..l {
                    d_e[x * l + o] += d_agg[r as usize * l + o] * inv;
                }
            }
        }
        let mut d_e_prev = vec![0f32; ne * l];
        match &core {
            Some((core_e, _)) => {
                let d_in = core_e.backward(
                    &edge_caches[j - 1],
                    std::mem::take(&mut d_e),
                    ne,
                    &mut grads,
                    "core.edge",
                );
                for x in 0..ne {
                    let (r, s) = (b.rcv[x] as usize, b.snd[x] as usize);
                    for o in 0..l {
                        d_e_prev[x * l + o] += d_in[x * 3 * l + o];
                        d_h_prev[r * l + o] += d_in[x * 3 * l + l + o];
                        d_h_prev[s * l + o] += d_in[x * 3 * l + 2 * l + o];
                    }
                }
            }
            None => {
                for x in 0..ne {
                    let s = b.snd[x] as usize;
                    for o in 0..l {
                        d_h_prev[s * l + o] += d_e[x * l + o];
                    }
                }
            }
        }
        d_e = d_e_prev;
        d_h = d_h_prev;
    }
    tap_grad(0, &mut grads, &mut d_e);
    enc_e.backward(&c_e0, d_e, ne, &mut grads, "encoder.edge");
    enc_n.backward(&c_h0, d_h, b.n_nodes, &mut grads, "encoder.node");
    // Every parameter has a gradient, zero where nothing reached it.
    for (name, shape) in cfg.parameters() {
        grads.entry(name).or_insert_with(|| vec![0.0; shape.iter().product()]);
    }
    (loss, grads)
}
