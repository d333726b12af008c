//! Hand-written backward pass of the GNN policy for behaviour cloning: the loss and the gradient of every
//! weight for a batch, without candle's autograd graph.
//!
//! Each graph runs on its own (graphs of a batch are disjoint, so the batch gradient is the sum of the
//! per-graph ones). The forward pass is the inference kernel's own (`Kernel::forward` with `KEEP`, which
//! keeps every step's rows with every layer's output); this module walks the steps back from them. Graphs
//! run in parallel and their gradients are added in batch order, so the result does not depend on the
//! number of threads. Tests check loss and gradients against candle's autograd on the op-by-op model.
//!
//! Why not candle ops: the op-by-op model spends about 90 % of a training step in backward, in a few
//! dozen small gather, scatter and matmul ops per message-passing step (measured: 215 ms forward plus
//! backward for 32 `arl-sub-4r` graphs at K = 19, `cargo bench --bench gnn`); this pass does the same work
//! in fused loops over 16-wide rows.

use rayon::prelude::*;

use super::config::ATTENTION;
use super::features::{EDGE_FEATURES, ObsGraph};
use super::kernel::{KERNEL_LATENTS, Kernel, Stack, Workspace, axpy, by_latent, transpose};
use super::team_loss::{Loss, robot_cross_entropy, team_cross_entropy};
use super::{GnnConfig, GnnError};

pub use super::FlatParams;

/// A kernel stack with its weights also out-major (`[out][in]`, as candle stores them), which the input
/// gradients need.
struct Layered<'a> {
    stack: &'a Stack,
    out_major: Vec<&'a [f32]>,
    name: &'static str,
}

impl<'a> Layered<'a> {
    fn new(stack: &'a Stack, params: &'a FlatParams, name: &'static str) -> Self {
        let out_major =
            (0..stack.layers.len()).map(|l| params[&format!("{name}.{l}.weight")].as_slice()).collect();
        Self { stack, out_major, name }
    }

    fn relu_after(&self, layer: usize) -> bool {
        self.stack.relu_after(layer)
    }
}

/// Gradients of one stack, weights input-major like the kernel's (`w[i * L + o]`).
#[derive(Clone)]
struct StackGrad {
    w: Vec<Vec<f32>>,
    b: Vec<Vec<f32>>,
}

impl StackGrad {
    fn zeros(stack: &Stack) -> Self {
        Self {
            w: stack.layers.iter().map(|d| vec![0.0; d.w.len()]).collect(),
            b: stack.layers.iter().map(|d| vec![0.0; d.b.len()]).collect(),
        }
    }

    fn add(&mut self, other: &Self) {
        for (a, b) in self.w.iter_mut().chain(self.b.iter_mut()).zip(other.w.iter().chain(other.b.iter())) {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
    }

    /// Writes the gradients under `name` in candle's layout.
    fn export(&self, name: &str, latent: usize, out: &mut FlatParams) {
        for (l, (w, b)) in self.w.iter().zip(&self.b).enumerate() {
            let fan_in = w.len() / latent;
            out.insert(format!("{name}.{l}.weight"), transpose(w, fan_in, latent));
            out.insert(format!("{name}.{l}.bias"), b.clone());
        }
    }
}

/// Every gradient of the model, for one graph or a batch.
#[derive(Clone)]
struct Grads {
    encoder_edge: StackGrad,
    encoder_node: StackGrad,
    core: Option<(StackGrad, StackGrad)>,
    decoder_edge: StackGrad,
    output_w: Vec<f32>,
    output_b: f32,
    /// The attention vector's (empty without one).
    attention: Vec<f32>,
}

impl Grads {
    fn zeros(kernel: &Kernel) -> Self {
        Self {
            encoder_edge: StackGrad::zeros(&kernel.encoder_edge),
            encoder_node: StackGrad::zeros(&kernel.encoder_node),
            core: kernel.core.as_ref().map(|(e, n)| (StackGrad::zeros(e), StackGrad::zeros(n))),
            decoder_edge: StackGrad::zeros(&kernel.decoder_edge),
            output_w: vec![0.0; kernel.output_w.len()],
            output_b: 0.0,
            attention: vec![0.0; kernel.attention.len()],
        }
    }

    fn add(&mut self, other: &Self) {
        self.encoder_edge.add(&other.encoder_edge);
        self.encoder_node.add(&other.encoder_node);
        if let (Some((ae, an)), Some((be, bn))) = (&mut self.core, &other.core) {
            ae.add(be);
            an.add(bn);
        }
        self.decoder_edge.add(&other.decoder_edge);
        for (a, b) in self.output_w.iter_mut().zip(&other.output_w) {
            *a += b;
        }
        self.output_b += other.output_b;
        for (a, b) in self.attention.iter_mut().zip(&other.attention) {
            *a += b;
        }
    }
}

/// Back from `d` (the gradient of the stack's output) through a row kept by the forward pass: adds the
/// weight gradients of layers 1.. and every bias gradient, and returns the gradient of layer 0's
/// pre-activation (the caller adds layer 0's weight gradient, whose input may be split in blocks).
#[inline(always)]
fn backward_row<const L: usize>(
    net: &Layered,
    row: &[f32],
    mut d: [f32; L],
    grad: &mut StackGrad,
) -> [f32; L] {
    for li in (0..net.stack.layers.len()).rev() {
        flush_tiny(&mut d);
        if net.relu_after(li) {
            for (dv, &y) in d.iter_mut().zip(&row[li * L..(li + 1) * L]) {
                if y <= 0.0 {
                    *dv = 0.0;
                }
            }
        }
        for (b, &dv) in grad.b[li].iter_mut().zip(&d) {
            *b += dv;
        }
        if li == 0 {
            break;
        }
        outer_add(&mut grad.w[li], 0, &row[(li - 1) * L..li * L], &d);
        let mut dx = [0.0; L];
        input_grad_add(&mut dx, net.out_major[li], L, 0, &d);
        d = dx;
    }
    d
}

/// Gradients below this are set to zero. Contributions from far along the graph shrink geometrically and
/// reach subnormal floats, on which every multiplication is some hundred times slower (measured: the
/// backward pass took 6 ms per `arl-sub-4r` graph instead of under 1 ms). The cut-off is 25 orders of
/// magnitude below any gradient that moves a weight.
const TINY: f32 = 1e-30;

#[inline(always)]
fn flush_tiny<const L: usize>(d: &mut [f32; L]) {
    for v in d.iter_mut() {
        if v.abs() < TINY {
            *v = 0.0;
        }
    }
}

/// `gw[(from + i) * L + o] += x[i] * d[o]`: the weight gradient of the input block at `from`.
#[inline(always)]
fn outer_add<const L: usize>(gw: &mut [f32], from: usize, x: &[f32], d: &[f32; L]) {
    // No skipping of zero inputs: after a ReLU they fall at random, and the mispredicted branches cost
    // more than the multiplications they save (measured: the backward pass ran several times slower).
    for (i, &xv) in x.iter().enumerate() {
        let row: &mut [f32; L] =
            (&mut gw[(from + i) * L..(from + i + 1) * L]).try_into().expect("gradient row");
        axpy(row, d, xv);
    }
}

/// `dx[i] += sum_o w[o][from + i] * d[o]` for out-major `w` with `fan_in` inputs: the gradient of an
/// `L`-wide input block. Four partial sums in registers: accumulating straight into `dx` chains every
/// step through a store and a reload (measured: most of the backward pass's time).
#[inline(always)]
fn input_grad_add<const L: usize>(dx: &mut [f32; L], w: &[f32], fan_in: usize, from: usize, d: &[f32; L]) {
    let mut parts = [[0f32; L]; 4];
    for c in 0..L / 4 {
        for (j, part) in parts.iter_mut().enumerate() {
            let o = c * 4 + j;
            axpy(part, &w[o * fan_in + from..o * fan_in + from + L], d[o]);
        }
    }
    for part in &parts {
        for i in 0..L {
            dx[i] += part[i];
        }
    }
}

#[inline(always)]
fn add_row<const L: usize>(dst: &mut [f32], src: &[f32; L], scale: f32) {
    for (a, &b) in dst.iter_mut().zip(src) {
        *a = super::kernel::fma(b, scale, *a);
    }
}

/// Sum over robots of the cross-entropy of `logits` (grouped by `offsets`) against `labels`; with `d`,
/// writes the gradient of `scale` times that sum at each logit.
fn cross_entropy(
    logits: &[f32],
    offsets: &[u32],
    labels: &[u32],
    scale: f32,
    mut d: Option<&mut Vec<f32>>,
) -> f64 {
    if let Some(d) = d.as_deref_mut() {
        d.clear();
        d.resize(logits.len(), 0.0);
    }
    let mut loss = 0.0;
    for (r, &label) in labels.iter().enumerate() {
        let (lo, hi) = (offsets[r] as usize, offsets[r + 1] as usize);
        let grad = d.as_deref_mut().map(|d| &mut d[lo..hi]);
        loss += robot_cross_entropy(&logits[lo..hi], label as usize, scale, grad);
    }
    loss
}

/// `loss` of one graph's `logits` against `labels`, with the gradient of `scale` times it in `d`.
fn graph_loss(
    loss: Loss,
    g: &ObsGraph,
    logits: &[f32],
    labels: &[u32],
    scale: f32,
    d: Option<&mut Vec<f32>>,
) -> f64 {
    match loss {
        Loss::Independent => cross_entropy(logits, &g.candidate_offsets, labels, scale, d),
        Loss::Team => team_cross_entropy(g, logits, labels, scale, false, d),
        Loss::TeamPartial => team_cross_entropy(g, logits, labels, scale, true, d),
    }
}

/// Buffers of one graph's pass, reused across graphs: the kernel's forward buffers (kept rows) and the
/// backward pass's gradients of the states.
#[derive(Default)]
struct GradWorkspace {
    fwd: Workspace,
    d_logit: Vec<f32>,
    d_e: Vec<f32>,
    d_e_prev: Vec<f32>,
    d_h: Vec<f32>,
    d_h_prev: Vec<f32>,
    d_proj: Vec<f32>,
    /// One node's attention weights over its in-edges.
    alpha: Vec<f32>,
}

/// The model's weights in both layouts.
struct Net<'a> {
    kernel: &'a Kernel,
    encoder_edge: Layered<'a>,
    encoder_node: Layered<'a>,
    core: Option<(Layered<'a>, Layered<'a>)>,
    decoder_edge: Layered<'a>,
}

impl<'a> Net<'a> {
    fn new(kernel: &'a Kernel, params: &'a FlatParams) -> Self {
        Self {
            kernel,
            encoder_edge: Layered::new(&kernel.encoder_edge, params, "encoder.edge"),
            encoder_node: Layered::new(&kernel.encoder_node, params, "encoder.node"),
            core: kernel
                .core
                .as_ref()
                .map(|(e, n)| (Layered::new(e, params, "core.edge"), Layered::new(n, params, "core.node"))),
            decoder_edge: Layered::new(&kernel.decoder_edge, params, "decoder.edge"),
        }
    }

    /// Backward through tap j: output weights, decoder, and the gradient of e_j added to `d_e`.
    fn tap_backward<const L: usize>(&self, j: usize, ws: &GradWorkspace, d_e: &mut [f32], grads: &mut Grads) {
        let stride = self.kernel.decoder_edge.layers.len() * L;
        let e = self.kernel.kept_edges::<L>(&ws.fwd, j);
        let w: &[f32; L] = self.kernel.output_w[j * L..(j + 1) * L].try_into().expect("tap weights");
        let dec = &self.decoder_edge;
        for (c, &q) in ws.fwd.cone.candidates.iter().enumerate() {
            let dl = ws.d_logit[c];
            let cache = &ws.fwd.dec[j][c * stride..(c + 1) * stride];
            add_row::<L>(
                &mut grads.output_w[j * L..(j + 1) * L],
                cache[stride - L..].try_into().expect("tap"),
                dl,
            );
            let mut d = [0.0; L];
            add_row(&mut d, w, dl);
            let g0 = backward_row(dec, cache, d, &mut grads.decoder_edge);
            let q = q as usize;
            outer_add(&mut grads.decoder_edge.w[0], 0, e.state::<L>(q), &g0);
            let dst: &mut [f32; L] = (&mut d_e[q * L..(q + 1) * L]).try_into().expect("edge row");
            input_grad_add(dst, dec.out_major[0], L, 0, &g0);
        }
        grads.output_b += ws.d_logit.iter().sum::<f32>();
    }

    /// Backward over the cached forward of one graph, adding into `grads`.
    fn backward<const L: usize>(&self, g: &ObsGraph, ws: &mut GradWorkspace, grads: &mut Grads) {
        let k = self.kernel.cfg.k;
        let stride = self.kernel.cfg.mlp_layers * L;
        let (nv, ne) = (ws.fwd.cone.node_of.len(), ws.fwd.cone.edge_of.len());
        let mut d_e = std::mem::take(&mut ws.d_e);
        let mut d_e_prev = std::mem::take(&mut ws.d_e_prev);
        let mut d_h = std::mem::take(&mut ws.d_h);
        let mut d_h_prev = std::mem::take(&mut ws.d_h_prev);
        let mut d_proj = std::mem::take(&mut ws.d_proj);
        for (buf, len) in [(&mut d_e, ne), (&mut d_e_prev, ne), (&mut d_h, nv), (&mut d_h_prev, nv)] {
            buf.clear();
            buf.resize(len * L, 0.0);
        }
        self.tap_backward::<L>(k, ws, &mut d_e, grads);
        // The node MLP's first layer reads [mean, max and attention (when the aggregation has them), own
        // state].
        let with_max = self.kernel.cfg.aggregation.has_max();
        let attention = self.kernel.attention.as_slice();
        let mut alpha = std::mem::take(&mut ws.alpha);
        let own_block = self.kernel.cfg.aggregation.blocks() * L;
        let fan_in = own_block + L;
        for j in (1..=k).rev() {
            let reach = k - j;
            let cone = &ws.fwd.cone;
            let (n_edges, n_nodes) = (cone.edges_within[reach], cone.nodes_within[reach]);
            let n_feeding = cone.nodes_within[(reach + 1).min(k)];
            let n_prev_edges = if j == 1 { ne } else { cone.edges_within[(reach + 1).min(k - 1)] };
            d_h_prev[..n_feeding * L].fill(0.0);
            d_e_prev[..n_prev_edges * L].fill(0.0);
            let h_prev = self.kernel.kept_nodes::<L>(&ws.fwd, j - 1);
            match (&self.core, grads.core.as_mut()) {
                (Some((core_edge, core_node)), Some((g_edge, g_node))) => {
                    if j < k {
                        let (node, edge) = (
                            self.kernel.kept_nodes::<L>(&ws.fwd, j),
                            self.kernel.kept_edges::<L>(&ws.fwd, j),
                        );
                        for p in 0..n_nodes {
                            let (from, to) = (cone.in_start[p] as usize, cone.in_start[p + 1] as usize);
                            let d: [f32; L] = d_h[p * L..(p + 1) * L].try_into().expect("node row");
                            let g0 = backward_row(core_node, node.row(p), d, g_node);
                            outer_add(&mut g_node.w[0], 0, &edge.mean::<L>(from, to), &g0);
                            let mut d_agg = [0.0; L];
                            input_grad_add(&mut d_agg, core_node.out_major[0], fan_in, 0, &g0);
                            if with_max {
                                // The maximum's gradient goes, element by element, to the edge that held it.
                                let (max, at) = edge.argmax::<L>(from, to);
                                outer_add(&mut g_node.w[0], L, &max, &g0);
                                let mut d_max = [0.0; L];
                                input_grad_add(&mut d_max, core_node.out_major[0], fan_in, L, &g0);
                                if to > from {
                                    for o in 0..L {
                                        d_e[at[o] * L + o] += d_max[o];
                                    }
                                }
                            }
                            if !attention.is_empty() {
                                // One softmax serves the block's input and its gradient.
                                edge.attention_weights::<L>(from, to, attention, &mut alpha);
                                let mut att = [0.0; L];
                                for (q, &w) in (from..to).zip(&alpha) {
                                    axpy(&mut att, edge.state::<L>(q), w);
                                }
                                outer_add(&mut g_node.w[0], 2 * L, &att, &g0);
                                let mut d_att = [0.0; L];
                                input_grad_add(&mut d_att, core_node.out_major[0], fan_in, 2 * L, &g0);
                                // att = sum_q alpha_q e_q with alpha = softmax(a . e): each state gets its
                                // weight's share of d_att, and through its score alpha_q (t_q - c) along a,
                                // where t_q = d_att . e_q and c is t's alpha-weighted mean.
                                let c: f32 =
                                    (from..to).zip(&alpha).map(|(q, w)| w * edge.score::<L>(q, &d_att)).sum();
                                for (q, &w) in (from..to).zip(&alpha) {
                                    let coef = w * (edge.score::<L>(q, &d_att) - c);
                                    let state = edge.state::<L>(q);
                                    let dst = &mut d_e[q * L..(q + 1) * L];
                                    for o in 0..L {
                                        dst[o] += w * d_att[o] + coef * attention[o];
                                        grads.attention[o] += coef * state[o];
                                    }
                                }
                            }
                            outer_add(&mut g_node.w[0], own_block, h_prev.state::<L>(p), &g0);
                            let dst: &mut [f32; L] =
                                (&mut d_h_prev[p * L..(p + 1) * L]).try_into().expect("node row");
                            input_grad_add(dst, core_node.out_major[0], fan_in, own_block, &g0);
                            if to > from {
                                let inv = 1.0 / (to - from) as f32;
                                for q in from..to {
                                    add_row(&mut d_e[q * L..(q + 1) * L], &d_agg, inv);
                                }
                            }
                        }
                    }
                    d_proj.clear();
                    d_proj.resize(n_feeding * 2 * L, 0.0);
                    let e_prev = self.kernel.kept_edges::<L>(&ws.fwd, j - 1);
                    let edge = self.kernel.kept_edges::<L>(&ws.fwd, j);
                    let w0 = core_edge.out_major[0];
                    for q in 0..n_edges {
                        let d: [f32; L] = d_e[q * L..(q + 1) * L].try_into().expect("edge row");
                        let g0 = backward_row(core_edge, edge.row(q), d, g_edge);
                        outer_add(&mut g_edge.w[0], 0, e_prev.state::<L>(q), &g0);
                        let dst: &mut [f32; L] =
                            (&mut d_e_prev[q * L..(q + 1) * L]).try_into().expect("edge row");
                        input_grad_add(dst, w0, 3 * L, 0, &g0);
                        let (s, r) = (cone.snd[q] as usize, cone.rcv[q] as usize);
                        add_row(&mut d_proj[r * 2 * L..r * 2 * L + L], &g0, 1.0);
                        add_row(&mut d_proj[s * 2 * L + L..(s + 1) * 2 * L], &g0, 1.0);
                    }
                    for p in 0..n_feeding {
                        let x = h_prev.state::<L>(p);
                        let dr: [f32; L] = d_proj[p * 2 * L..p * 2 * L + L].try_into().expect("proj row");
                        let ds: [f32; L] =
                            d_proj[p * 2 * L + L..(p + 1) * 2 * L].try_into().expect("proj row");
                        outer_add(&mut g_edge.w[0], L, x, &dr);
                        outer_add(&mut g_edge.w[0], 2 * L, x, &ds);
                        let dst: &mut [f32; L] =
                            (&mut d_h_prev[p * L..(p + 1) * L]).try_into().expect("node row");
                        input_grad_add(dst, w0, 3 * L, L, &dr);
                        input_grad_add(dst, w0, 3 * L, 2 * L, &ds);
                    }
                }
                _ => {
                    if j < k {
                        for p in 0..n_nodes {
                            let (from, to) = (cone.in_start[p] as usize, cone.in_start[p + 1] as usize);
                            if to > from {
                                let inv = 1.0 / (to - from) as f32;
                                let d: [f32; L] = d_h[p * L..(p + 1) * L].try_into().expect("node row");
                                for q in from..to {
                                    add_row(&mut d_e[q * L..(q + 1) * L], &d, inv);
                                }
                            }
                        }
                    }
                    for q in 0..n_edges {
                        let s = cone.snd[q] as usize;
                        let d: [f32; L] = d_e[q * L..(q + 1) * L].try_into().expect("edge row");
                        add_row(&mut d_h_prev[s * L..(s + 1) * L], &d, 1.0);
                    }
                }
            }
            self.tap_backward::<L>(j - 1, ws, &mut d_e_prev, grads);
            std::mem::swap(&mut d_e, &mut d_e_prev);
            std::mem::swap(&mut d_h, &mut d_h_prev);
        }
        // Now d_e and d_h hold the gradients of the encoders' outputs.
        for (net, grad, cache, d, feats, width, of) in [
            (
                &self.encoder_edge,
                &mut grads.encoder_edge,
                &ws.fwd.edges[0],
                &d_e,
                &g.edge_features,
                EDGE_FEATURES,
                &ws.fwd.cone.edge_of,
            ),
            (
                &self.encoder_node,
                &mut grads.encoder_node,
                &ws.fwd.nodes[0],
                &d_h,
                &g.node_features,
                g.node_width,
                &ws.fwd.cone.node_of,
            ),
        ] {
            for (p, cache_row) in cache.chunks_exact(stride).enumerate() {
                let dp: [f32; L] = d[p * L..(p + 1) * L].try_into().expect("state row");
                let g0 = backward_row(net, cache_row, dp, grad);
                let x = of[p] as usize;
                outer_add(&mut grad.w[0], 0, &feats[x * width..(x + 1) * width], &g0);
            }
        }
        ws.d_e = d_e;
        ws.d_e_prev = d_e_prev;
        ws.d_h = d_h;
        ws.d_h_prev = d_h_prev;
        ws.d_proj = d_proj;
        ws.alpha = alpha;
    }

    /// Loss (summed over the graph's robots) and gradients (of the loss times `scale`) of one graph.
    fn graph<const L: usize>(
        &self,
        g: &ObsGraph,
        labels: &[u32],
        scale: f32,
        objective: Loss,
        ws: &mut GradWorkspace,
    ) -> (f64, Grads) {
        self.kernel.forward::<L, true>(g, &mut ws.fwd);
        let mut d_logit = std::mem::take(&mut ws.d_logit);
        let loss = graph_loss(objective, g, &ws.fwd.logits, labels, scale, Some(&mut d_logit));
        ws.d_logit = d_logit;
        let mut grads = Grads::zeros(self.kernel);
        self.backward::<L>(g, ws, &mut grads);
        (loss, grads)
    }

    /// The weighted loss (graph `i`'s summed loss times `weights[i]`) and gradients of its loss times
    /// `scale`.
    fn batch<const L: usize>(
        &self,
        graphs: &[(&ObsGraph, &[u32])],
        weights: &[f32],
        scale: f32,
        objective: Loss,
    ) -> (f64, Grads) {
        let parts: Vec<(f64, Grads)> = graphs
            .par_iter()
            .zip(weights)
            .map_init(GradWorkspace::default, |ws, ((g, labels), &w)| {
                let (loss, grads) = self.graph::<L>(g, labels, scale * w, objective, ws);
                (loss * f64::from(w), grads)
            })
            .collect();
        let mut total = Grads::zeros(self.kernel);
        let mut loss = 0.0;
        for (l, g) in &parts {
            loss += l;
            total.add(g);
        }
        (loss, total)
    }
}

/// Checks that `g` has the node features `cfg` reads and that `labels` index a candidate of each robot.
fn check_labels(g: &ObsGraph, labels: &[u32], index: usize, cfg: &GnnConfig) -> Result<(), GnnError> {
    let bad = |reason: String| GnnError::Config { file: format!("batch graph {index}"), reason };
    if g.node_width != cfg.node_features {
        return Err(bad(format!(
            "node features of width {}, the model reads {} (`{}` features)",
            g.node_width,
            cfg.node_features,
            cfg.features.name()
        )));
    }
    if labels.len() != g.n_robots {
        return Err(bad(format!("{} labels for {} robots", labels.len(), g.n_robots)));
    }
    for (r, &label) in labels.iter().enumerate() {
        let count = g.candidate_offsets[r + 1] - g.candidate_offsets[r];
        if label >= count {
            return Err(bad(format!("robot {r}: label {label} but {count} candidates")));
        }
    }
    Ok(())
}

/// Mean per-robot cross-entropy of `graphs` (each with the expert's candidate index per robot) and the
/// gradient of every weight in `params` (`cfg`'s parameters, in candle's layout).
pub fn loss_and_grads(
    cfg: &GnnConfig,
    params: &FlatParams,
    graphs: &[(&ObsGraph, &[u32])],
) -> Result<(f32, FlatParams), GnnError> {
    weighted_loss_and_grads(cfg, params, graphs, &vec![1.0; graphs.len()])
}

/// [`loss_and_grads`] with graph `i`'s cross-entropy weighted by `weights[i]` (any sign): the policy-gradient
/// loss `-sum_i w_i log p(labels_i)` per robot, with `w_i` an advantage, is this with the chosen moves as labels.
pub fn weighted_loss_and_grads(
    cfg: &GnnConfig,
    params: &FlatParams,
    graphs: &[(&ObsGraph, &[u32])],
    weights: &[f32],
) -> Result<(f32, FlatParams), GnnError> {
    objective_loss_and_grads(cfg, params, graphs, weights, Loss::Independent)
}

/// [`weighted_loss_and_grads`] of the loss `objective` (per robot, or over the team's joint moves), per
/// robot of the batch.
pub fn objective_loss_and_grads(
    cfg: &GnnConfig,
    params: &FlatParams,
    graphs: &[(&ObsGraph, &[u32])],
    weights: &[f32],
    objective: Loss,
) -> Result<(f32, FlatParams), GnnError> {
    let kernel = Kernel::from_flat(cfg, params)?;
    if weights.len() != graphs.len() {
        return Err(GnnError::Config {
            file: "batch".into(),
            reason: format!("{} weights for {} graphs", weights.len(), graphs.len()),
        });
    }
    for (i, (g, labels)) in graphs.iter().enumerate() {
        check_labels(g, labels, i, cfg)?;
    }
    let robots: usize = graphs.iter().map(|(g, _)| g.n_robots).sum();
    let scale = 1.0 / robots.max(1) as f32;
    let net = Net::new(&kernel, params);
    debug_assert!(KERNEL_LATENTS.contains(&cfg.latent));
    let (loss, grads) = by_latent!(cfg.latent, L => net.batch::<L>(graphs, weights, scale, objective));
    let mut out = FlatParams::new();
    let l = cfg.latent;
    grads.encoder_edge.export(net.encoder_edge.name, l, &mut out);
    grads.encoder_node.export(net.encoder_node.name, l, &mut out);
    if let (Some((ge, gn)), Some((ne, nn))) = (&grads.core, &net.core) {
        ge.export(ne.name, l, &mut out);
        gn.export(nn.name, l, &mut out);
    }
    grads.decoder_edge.export(net.decoder_edge.name, l, &mut out);
    out.insert("output.weight".into(), grads.output_w);
    out.insert("output.bias".into(), vec![grads.output_b]);
    if !grads.attention.is_empty() {
        out.insert(ATTENTION.into(), grads.attention);
    }
    Ok(((loss * f64::from(scale)) as f32, out))
}

/// Mean per robot of the loss `objective` of `graphs` under `kernel` (forward only, graphs in parallel).
pub fn batch_loss(kernel: &Kernel, graphs: &[(&ObsGraph, &[u32])], objective: Loss) -> Result<f32, GnnError> {
    for (i, (g, labels)) in graphs.iter().enumerate() {
        check_labels(g, labels, i, kernel.config())?;
    }
    let robots: usize = graphs.iter().map(|(g, _)| g.n_robots).sum();
    let sums: Vec<f64> = graphs
        .par_iter()
        .map_init(Workspace::default, |ws, (g, labels)| {
            graph_loss(objective, g, kernel.logits(g, ws), labels, 1.0, None)
        })
        .collect();
    Ok((sums.iter().sum::<f64>() / robots.max(1) as f64) as f32)
}
