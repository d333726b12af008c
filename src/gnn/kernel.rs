//! The fused inference kernel: the GNN's candidate logits without a tensor library, computing only what
//! the logits depend on.
//!
//! After step j the candidate edges can only depend on nodes within K - j hops of a robot, so step j updates
//! only the edges whose receiver is that close and only those nodes. Nodes and edges are renumbered by that
//! distance, so each step's work is a prefix of the arrays, split across threads without copying. The first
//! layer of the edge MLP is split by input block: the receiver and sender parts are computed once per node,
//! not once per edge. The decoder runs only on the candidate edges, each tap folded straight into the
//! logits. Buffers live in a [`Workspace`] reused across calls, so steady-state inference allocates only
//! the thread handles.

use std::collections::HashMap;

use candle_core::Tensor;
use rayon::prelude::*;

use super::config::{ATTENTION, Architecture, GnnConfig};
use super::features::{EDGE_FEATURES, ObsGraph};
use super::{FlatParams, GnnError};

/// Latent widths the kernel is compiled for.
pub const KERNEL_LATENTS: &[usize] = &[4, 8, 16, 32, 64];

/// Rows of work below which a step runs on one thread (spawning costs more than it saves).
const PARALLEL_ROWS: usize = 384;
/// Fewest candidate edges whose taps (a decoder MLP each, several times a core row's work) are split.
const PARALLEL_TAPS: usize = 256;

/// One dense layer, weights input-major: `w[i * out + o]`.
#[derive(Debug, Clone)]
pub(super) struct Dense {
    pub(super) w: Vec<f32>,
    pub(super) b: Vec<f32>,
}

/// A stack of dense layers with ReLU between them (and after the last when `activate_final`).
#[derive(Debug, Clone)]
pub(super) struct Stack {
    pub(super) layers: Vec<Dense>,
    pub(super) activate_final: bool,
}

/// `a * b + c`, fused where the target has a fused multiply-add instruction (x86-64 with FMA, as
/// `.cargo/config.toml` builds it here; aarch64 always). Elsewhere `mul_add` would be a library call about
/// 50 times slower, so the portable fallback multiplies and adds separately (the results differ in the
/// last bits, well within the kernel's 1e-4 agreement with the candle model).
/// `m` (`rows x cols`, row-major) transposed: candle's out-major weights `[out][in]` to the kernel's
/// input-major layout, and the kernel's input-major gradients back to candle's.
pub(super) fn transpose(m: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0; m.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = m[r * cols + c];
        }
    }
    t
}

/// Evaluates `$body` with the constant `$L` bound to the latent width `$latent` (the loops are
/// specialised per width, see [`KERNEL_LATENTS`]); the one place the kernel and the gradient pass
/// dispatch on it. A width outside the list runs as 64 (configs are validated to the list).
macro_rules! by_latent {
    ($latent:expr, $L:ident => $body:expr) => {
        match $latent {
            4 => {
                const $L: usize = 4;
                $body
            }
            8 => {
                const $L: usize = 8;
                $body
            }
            16 => {
                const $L: usize = 16;
                $body
            }
            32 => {
                const $L: usize = 32;
                $body
            }
            _ => {
                const $L: usize = 64;
                $body
            }
        }
    };
}
pub(super) use by_latent;

#[inline(always)]
pub(super) fn fma(a: f32, b: f32, c: f32) -> f32 {
    if cfg!(any(target_feature = "fma", target_arch = "aarch64")) { a.mul_add(b, c) } else { a * b + c }
}

#[inline(always)]
pub(super) fn axpy<const L: usize>(acc: &mut [f32; L], w: &[f32], x: f32) {
    let w: &[f32; L] = w.try_into().expect("weight row of the latent width");
    for o in 0..L {
        acc[o] = fma(w[o], x, acc[o]);
    }
}

/// `acc += W^T x` for input-major `w` (`x.len()` rows of `L`). Four independent partial sums keep the FMA
/// units busy instead of waiting on one accumulator chain.
#[inline(always)]
pub(super) fn matvec_add<const L: usize>(acc: &mut [f32; L], w: &[f32], x: &[f32]) {
    let mut parts = [[0f32; L]; 4];
    let quads = x.len() / 4;
    for c in 0..quads {
        for (j, part) in parts.iter_mut().enumerate() {
            let i = c * 4 + j;
            axpy(part, &w[i * L..(i + 1) * L], x[i]);
        }
    }
    for i in quads * 4..x.len() {
        axpy(acc, &w[i * L..(i + 1) * L], x[i]);
    }
    for part in &parts {
        for o in 0..L {
            acc[o] += part[o];
        }
    }
}

impl Stack {
    /// Layer 0's contribution of input block `[from, from + x.len())`, added to `acc`.
    #[inline(always)]
    pub(super) fn first_block<const L: usize>(&self, acc: &mut [f32; L], from: usize, x: &[f32]) {
        matvec_add(acc, &self.layers[0].w[from * L..(from + x.len()) * L], x);
    }

    /// The rest of the stack after layer 0's pre-activation `acc` (which already holds its bias), handing
    /// every layer's output (after its activation) to `each`: the training pass caches them for its
    /// backward pass, inference passes a no-op.
    #[inline(always)]
    pub(super) fn finish_each<const L: usize>(
        &self,
        mut acc: [f32; L],
        mut each: impl FnMut(usize, &[f32; L]),
    ) -> [f32; L] {
        for (li, layer) in self.layers.iter().enumerate() {
            if li > 0 {
                let mut next: [f32; L] = layer.b[..].try_into().expect("bias of the latent width");
                matvec_add(&mut next, &layer.w, &acc);
                acc = next;
            }
            if self.relu_after(li) {
                for v in acc.iter_mut() {
                    *v = v.max(0.0);
                }
            }
            each(li, &acc);
        }
        acc
    }

    /// Whether layer `li` is followed by a ReLU.
    #[inline(always)]
    pub(super) fn relu_after(&self, li: usize) -> bool {
        li + 1 < self.layers.len() || self.activate_final
    }

    #[inline(always)]
    pub(super) fn bias<const L: usize>(&self) -> [f32; L] {
        self.layers[0].b[..].try_into().expect("bias of the latent width")
    }
}

/// The rows of one forward pass, written once for the inference kernel and the gradient pass. Each takes
/// `each`, which sees every layer's output of the row's stack (the gradient pass caches them for its
/// backward pass; inference passes a no-op that compiles away).
pub(super) mod row {
    use super::Stack;

    /// An encoder row: the stack on one input feature row.
    #[inline(always)]
    pub(in crate::gnn) fn encode<const L: usize>(
        stack: &Stack,
        x: &[f32],
        each: impl FnMut(usize, &[f32; L]),
    ) -> [f32; L] {
        let mut z = stack.bias::<L>();
        stack.first_block(&mut z, 0, x);
        stack.finish_each(z, each)
    }

    /// The receiver and sender blocks of the edge MLP's first layer on one node state, once per node.
    #[inline(always)]
    pub(in crate::gnn) fn project<const L: usize>(core_edge: &Stack, h: &[f32]) -> ([f32; L], [f32; L]) {
        let (mut r_acc, mut s_acc) = ([0.0; L], [0.0; L]);
        core_edge.first_block(&mut r_acc, L, h);
        core_edge.first_block(&mut s_acc, 2 * L, h);
        (r_acc, s_acc)
    }

    /// A non-linear core's edge update from the edge's own state and its receiver's and sender's
    /// projections.
    #[inline(always)]
    pub(in crate::gnn) fn core_edge<const L: usize>(
        core_edge: &Stack,
        own: &[f32],
        receiver: &[f32],
        sender: &[f32],
        each: impl FnMut(usize, &[f32; L]),
    ) -> [f32; L] {
        let mut z = core_edge.bias::<L>();
        for o in 0..L {
            z[o] += receiver[o] + sender[o];
        }
        core_edge.first_block(&mut z, 0, own);
        core_edge.finish_each(z, each)
    }

    /// A non-linear core's node update from the aggregate blocks of its received edge states (the mean,
    /// then the maximum and the attention-weighted sum when the aggregation has them) and its own state:
    /// the first layer's input blocks, in that order.
    #[inline(always)]
    pub(in crate::gnn) fn core_node<const L: usize>(
        core_node: &Stack,
        blocks: &[&[f32; L]],
        own: &[f32],
        each: impl FnMut(usize, &[f32; L]),
    ) -> [f32; L] {
        let mut z = core_node.bias::<L>();
        for (i, block) in blocks.iter().enumerate() {
            core_node.first_block(&mut z, i * L, &block[..]);
        }
        core_node.first_block(&mut z, blocks.len() * L, own);
        core_node.finish_each(z, each)
    }

    /// A tap's contribution to one candidate's logit: the decoder on the edge state, weighted.
    #[inline(always)]
    pub(in crate::gnn) fn tap<const L: usize>(
        decoder: &Stack,
        e: &[f32],
        w: &[f32],
        each: impl FnMut(usize, &[f32; L]),
    ) -> f32 {
        let out = encode::<L>(decoder, e, each);
        out.iter().zip(w).map(|(a, b)| a * b).sum::<f32>()
    }
}

/// The kernel's weights.
#[derive(Debug, Clone)]
pub struct Kernel {
    pub(super) cfg: GnnConfig,
    pub(super) encoder_edge: Stack,
    pub(super) encoder_node: Stack,
    pub(super) core: Option<(Stack, Stack)>,
    pub(super) decoder_edge: Stack,
    /// `[K + 1][latent]` output weights per tap.
    pub(super) output_w: Vec<f32>,
    pub(super) output_b: f32,
    /// The attention vector under `mean-max-attention` (empty otherwise).
    pub(super) attention: Vec<f32>,
    threads: usize,
}

/// The part of a graph the logits depend on, renumbered: nodes by hop distance from the robots (against
/// the edge direction), edges grouped by receiver in that order, so each message-passing step works on a
/// prefix of both. Shared by the inference kernel and the training backward pass.
#[derive(Debug, Default, Clone)]
pub(super) struct Cone {
    dist: Vec<u32>,
    queue: Vec<u32>,
    in_offsets: Vec<u32>,
    in_edges: Vec<u32>,
    fill: Vec<u32>,
    /// Per new node: its original node, in distance order.
    pub(super) node_of: Vec<u32>,
    new_node: Vec<u32>,
    /// Per new edge (grouped by receiver in node order): original edge, new sender, new receiver.
    pub(super) edge_of: Vec<u32>,
    pub(super) snd: Vec<u32>,
    pub(super) rcv: Vec<u32>,
    /// Per new node, the start of its in-edges in the new edge order.
    pub(super) in_start: Vec<u32>,
    /// Prefix lengths: nodes and edges (by receiver) within `d` hops, for d = 0..=K.
    pub(super) nodes_within: Vec<usize>,
    pub(super) edges_within: Vec<usize>,
    /// Per candidate (in `candidate_edges` order), its new edge index.
    pub(super) candidates: Vec<u32>,
}

/// Reusable buffers of one forward pass, in the kernel's renumbered order.
///
/// Inference keeps one slot of node and edge rows and updates it in place, each row holding just the
/// state. The gradient pass (`KEEP`) keeps slot j for step j, and a row of a step that ran a stack holds
/// every layer's output, the state last, for its backward pass; it also keeps the decoder's rows per tap.
#[derive(Debug, Default, Clone)]
pub struct Workspace {
    pub(super) cone: Cone,
    pub(super) nodes: Vec<Vec<f32>>,
    pub(super) edges: Vec<Vec<f32>>,
    /// Per tap j (`KEEP` only): the decoder's rows on the candidate edges.
    pub(super) dec: Vec<Vec<f32>>,
    /// Per node, the receiver block then the sender block of the edge MLP's first layer.
    proj: Vec<f32>,
    pub(super) logits: Vec<f32>,
}

/// Rows of `stride` floats, each ending with an `L`-wide state.
#[derive(Clone, Copy)]
pub(super) struct Rows<'a> {
    data: &'a [f32],
    stride: usize,
}

impl<'a> Rows<'a> {
    #[inline(always)]
    pub(super) fn state<const L: usize>(&self, i: usize) -> &'a [f32; L] {
        let end = (i + 1) * self.stride;
        (&self.data[end - L..end]).try_into().expect("state row")
    }

    /// Row `i` whole: every layer's output of a kept row.
    #[inline(always)]
    pub(super) fn row(&self, i: usize) -> &'a [f32] {
        &self.data[i * self.stride..(i + 1) * self.stride]
    }

    /// The mean of the states of rows `from..to` (zero for none): a node's aggregate of the edge states it
    /// receives.
    #[inline(always)]
    pub(super) fn mean<const L: usize>(&self, from: usize, to: usize) -> [f32; L] {
        let mut out = [0.0; L];
        for q in from..to {
            let state = self.state::<L>(q);
            for o in 0..L {
                out[o] += state[o];
            }
        }
        if to > from {
            let inv = 1.0 / (to - from) as f32;
            for o in out.iter_mut() {
                *o *= inv;
            }
        }
        out
    }

    /// The elementwise maximum of the states of rows `from..to` (zero for none).
    #[inline(always)]
    pub(super) fn max<const L: usize>(&self, from: usize, to: usize) -> [f32; L] {
        if to <= from {
            return [0.0; L];
        }
        let mut out = *self.state::<L>(from);
        for q in from + 1..to {
            let state = self.state::<L>(q);
            for o in 0..L {
                out[o] = out[o].max(state[o]);
            }
        }
        out
    }

    /// Row `q`'s attention score under the vector `a`: `a . state`.
    #[inline(always)]
    pub(super) fn score<const L: usize>(&self, q: usize, a: &[f32]) -> f32 {
        // Eight partial sums over fixed-length arrays: one running sum over a slice is a serial chain of
        // dependent adds the compiler may not reorder, and it made up about half of what attention added
        // to the time per step (perf; 0.70 against 0.64 ms a step on `arl-sub-4r` with this form).
        let (x, a): (&[f32; L], &[f32; L]) = (self.state::<L>(q), a.try_into().expect("attention vector"));
        let mut acc = [0.0f32; 8];
        for i in 0..L {
            acc[i % 8] += x[i] * a[i];
        }
        acc.iter().sum()
    }

    /// The softmax over rows `from..to` of their scores under `a` (shifted by their maximum, which the
    /// softmax does not see), written to `weights` (cleared first).
    #[inline(always)]
    pub(super) fn attention_weights<const L: usize>(
        &self,
        from: usize,
        to: usize,
        a: &[f32],
        weights: &mut Vec<f32>,
    ) {
        weights.clear();
        weights.extend((from..to).map(|q| self.score::<L>(q, a)));
        let top = weights.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0.0;
        for w in weights.iter_mut() {
            *w = (*w - top).exp();
            sum += *w;
        }
        for w in weights.iter_mut() {
            *w /= sum;
        }
    }

    /// The attention-weighted sum of the states of rows `from..to` under `a` (zero for none), in one pass
    /// without a buffer: the sums so far are rescaled whenever a score exceeds the largest before it, so
    /// that every exponent stays at most 0.
    #[inline(always)]
    pub(super) fn attention<const L: usize>(&self, from: usize, to: usize, a: &[f32]) -> [f32; L] {
        if to <= from {
            return [0.0; L];
        }
        let mut top = self.score::<L>(from, a);
        let mut sum = 1.0;
        let mut out = *self.state::<L>(from);
        for q in from + 1..to {
            let score = self.score::<L>(q, a);
            let state = self.state::<L>(q);
            if score > top {
                let shrink = (top - score).exp();
                sum = sum * shrink + 1.0;
                for o in 0..L {
                    out[o] = out[o] * shrink + state[o];
                }
                top = score;
            } else {
                let w = (score - top).exp();
                sum += w;
                for o in 0..L {
                    out[o] += w * state[o];
                }
            }
        }
        let inv = 1.0 / sum;
        for o in out.iter_mut() {
            *o *= inv;
        }
        out
    }

    /// [`Rows::max`] and, per element, the first row that holds it (`from` for none), which the gradient
    /// of the maximum flows to.
    #[inline(always)]
    pub(super) fn argmax<const L: usize>(&self, from: usize, to: usize) -> ([f32; L], [usize; L]) {
        if to <= from {
            return ([0.0; L], [from; L]);
        }
        let mut out = *self.state::<L>(from);
        let mut at = [from; L];
        for q in from + 1..to {
            let state = self.state::<L>(q);
            for o in 0..L {
                if state[o] > out[o] {
                    out[o] = state[o];
                    at[o] = q;
                }
            }
        }
        (out, at)
    }
}

/// The hook that keeps a row's layer outputs when `KEEP` (and compiles away otherwise).
#[inline(always)]
fn record<const L: usize, const KEEP: bool>(row: &mut [f32]) -> impl FnMut(usize, &[f32; L]) + '_ {
    move |li, out| {
        if KEEP {
            row[li * L..(li + 1) * L].copy_from_slice(out)
        }
    }
}

/// Writes a row's state (its last `L` values).
#[inline(always)]
fn set_state<const L: usize>(row: &mut [f32], state: &[f32; L]) {
    let n = row.len();
    row[n - L..].copy_from_slice(state);
}

/// The slot of step `j`'s rows: its own with `KEEP`, else the one slot inference updates in place.
#[inline(always)]
const fn slot<const KEEP: bool>(j: usize) -> usize {
    if KEEP { j } else { 0 }
}

/// Step `step`'s rows to write and, with `KEEP`, the step before's to read. Without `KEEP` the rows are
/// updated in place (a row's own state is read from it before it is written), which keeps inference's
/// memory traffic to one buffer per kind.
#[inline(always)]
fn step_rows<const KEEP: bool>(v: &mut [Vec<f32>], step: usize) -> (Option<&[f32]>, &mut Vec<f32>) {
    if KEEP {
        let (a, b) = v.split_at_mut(step);
        (Some(&a[step - 1]), &mut b[0])
    } else {
        (None, &mut v[0])
    }
}

/// A row's own state before this step: from the kept rows of the step before, or (in place) the row itself.
#[inline(always)]
fn own_state<const L: usize>(before: Option<Rows<'_>>, i: usize, row: &[f32]) -> [f32; L] {
    match before {
        Some(rows) => *rows.state::<L>(i),
        None => row[row.len() - L..].try_into().expect("state row"),
    }
}

/// Grows `buf` to at least `len` values (every row a step reads was written by it first).
fn grow(buf: &mut Vec<f32>, len: usize) {
    if buf.len() < len {
        buf.resize(len, 0.0);
    }
}

impl Kernel {
    /// Builds the kernel from weight tensors already checked against `cfg` (see `policy_from_tensors`).
    pub fn from_tensors(cfg: &GnnConfig, tensors: &HashMap<String, Tensor>) -> Result<Self, GnnError> {
        let mut flat = FlatParams::new();
        for (name, t) in tensors {
            flat.insert(name.clone(), t.flatten_all()?.to_vec1::<f32>()?);
        }
        Self::from_flat(cfg, &flat)
    }

    /// Builds the kernel from flat weights (each `[out][in]` row-major, as candle stores them).
    pub fn from_flat(cfg: &GnnConfig, params: &FlatParams) -> Result<Self, GnnError> {
        if !KERNEL_LATENTS.contains(&cfg.latent) {
            return Err(GnnError::Config {
                file: "config.json".into(),
                reason: format!(
                    "the inference kernel supports latent sizes {KERNEL_LATENTS:?}, got {}",
                    cfg.latent
                ),
            });
        }
        let shapes: HashMap<String, usize> =
            cfg.parameters().into_iter().map(|(n, shape)| (n, shape.iter().product())).collect();
        let get = |name: &str| -> Result<Vec<f32>, GnnError> {
            let weights =
                |reason: String| GnnError::Weights { file: "kernel".into(), tensor: name.into(), reason };
            let values = params.get(name).ok_or_else(|| weights("missing".into()))?;
            let expected = shapes.get(name).copied().unwrap_or(0);
            if values.len() != expected {
                return Err(weights(format!("{} values, the config needs {expected}", values.len())));
            }
            Ok(values.clone())
        };
        let stack = |name: &str, input: usize| -> Result<Stack, GnnError> {
            let mut layers = Vec::new();
            for l in 0..cfg.mlp_layers {
                let fan_in = if l == 0 { input } else { cfg.latent };
                let w = get(&format!("{name}.{l}.weight"))?;
                let wt = transpose(&w, cfg.latent, fan_in);
                layers.push(Dense { w: wt, b: get(&format!("{name}.{l}.bias"))? });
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
                Architecture::NonLinear => Some((
                    stack("core.edge", 3 * l)?,
                    stack("core.node", (cfg.aggregation.blocks() + 1) * l)?,
                )),
            },
            decoder_edge: stack("decoder.edge", l)?,
            output_w: get("output.weight")?,
            output_b: get("output.bias")?[0],
            attention: if cfg.has_attention_vector() { get(ATTENTION)? } else { Vec::new() },
            threads: 1,
        })
    }

    /// Uses up to `threads` threads on large graphs (results do not depend on it).
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.max(1);
        self
    }

    /// The same weights decoded by `decoder` (it has no weights of its own).
    pub fn with_decoder(mut self, decoder: super::Decoder) -> Self {
        self.cfg.decoder = decoder;
        self
    }

    /// The configuration.
    pub fn config(&self) -> &GnnConfig {
        &self.cfg
    }

    /// Candidate logits of `g` (grouped by `g.candidate_offsets`), valid until the next call on `ws`.
    pub fn logits<'w>(&self, g: &ObsGraph, ws: &'w mut Workspace) -> &'w [f32] {
        by_latent!(self.cfg.latent, L => self.forward::<L, false>(g, ws));
        &ws.logits
    }

    /// Row width of step `j`'s rows: every layer's output when `KEEP` and the step ran a stack (the
    /// encoders at step 0, a non-linear core after), else the state alone.
    #[inline(always)]
    pub(super) fn stride<const L: usize, const KEEP: bool>(&self, j: usize) -> usize {
        if KEEP && (j == 0 || self.core.is_some()) { self.cfg.mlp_layers * L } else { L }
    }

    /// The node rows of step `j` kept by a `KEEP` forward pass on `ws`.
    pub(super) fn kept_nodes<'w, const L: usize>(&self, ws: &'w Workspace, j: usize) -> Rows<'w> {
        Rows { data: &ws.nodes[j], stride: self.stride::<L, true>(j) }
    }

    /// The edge rows of step `j` kept by a `KEEP` forward pass on `ws`.
    pub(super) fn kept_edges<'w, const L: usize>(&self, ws: &'w Workspace, j: usize) -> Rows<'w> {
        Rows { data: &ws.edges[j], stride: self.stride::<L, true>(j) }
    }

    /// The one forward pass, for inference and (with `KEEP`) for the gradient pass, which reads the kept
    /// rows back for its backward pass: fills `ws.logits`.
    pub(super) fn forward<const L: usize, const KEEP: bool>(&self, g: &ObsGraph, ws: &mut Workspace) {
        if self.threads > 1 && g.n_edges() >= PARALLEL_ROWS && rayon::current_thread_index().is_none() {
            // Called from outside a pool, each of the pass's parallel regions (three per step) would hand
            // its work to rayon's pool and sleep until it is done: two thread wake-ups per region, which
            // ate the second thread's gain. Run the whole pass on a worker: one hand-off per pass.
            rayon::scope(|_| self.forward::<L, KEEP>(g, ws));
            return;
        }
        // Graphs come from `ObsGraph::near_robots` or `with_features` with this config's feature set.
        assert_eq!(g.node_width, self.cfg.node_features, "observation graph of another feature set");
        let width = g.node_width;
        let k = self.cfg.k;
        ws.cone.build(g, k);
        let slots = if KEEP { k + 1 } else { 1 };
        ws.nodes.resize_with(slots, Vec::new);
        ws.edges.resize_with(slots, Vec::new);
        ws.dec.resize_with(if KEEP { k + 1 } else { 0 }, Vec::new);
        for buf in ws.nodes.iter_mut().chain(ws.edges.iter_mut()).chain(ws.dec.iter_mut()) {
            buf.clear();
        }
        let (nv, ne) = (ws.cone.node_of.len(), ws.cone.edge_of.len());
        ws.proj.clear();
        ws.proj.resize(nv * 2 * L, 0.0);
        ws.logits.clear();
        ws.logits.resize(ws.cone.candidates.len(), self.output_b);
        let threads = self.threads;
        let (with_max, attention) = (self.cfg.aggregation.has_max(), self.attention.as_slice());

        // Encoders on the whole cone.
        {
            let s = self.stride::<L, KEEP>(0);
            let (h, e) = (&mut ws.nodes[0], &mut ws.edges[0]);
            grow(h, nv * s);
            grow(e, ne * s);
            let node_of = &ws.cone.node_of;
            par_rows(h, s, threads, |p, out| {
                let n = node_of[p] as usize;
                let x = &g.node_features[n * width..(n + 1) * width];
                let state = row::encode(&self.encoder_node, x, record::<L, KEEP>(out));
                set_state(out, &state);
            });
            let edge_of = &ws.cone.edge_of;
            par_rows(e, s, threads, |q, out| {
                let x = edge_of[q] as usize;
                let x = &g.edge_features[x * EDGE_FEATURES..(x + 1) * EDGE_FEATURES];
                let state = row::encode(&self.encoder_edge, x, record::<L, KEEP>(out));
                set_state(out, &state);
            });
        }
        self.tap::<L, KEEP>(0, ws);
        for step in 1..=k {
            let reach = k - step;
            let n_edges = ws.cone.edges_within[reach];
            let n_nodes = ws.cone.nodes_within[reach];
            let s = self.stride::<L, KEEP>(step);
            let before = self.stride::<L, KEEP>(step - 1);
            let cone = &ws.cone;
            let h_prev = Rows { data: &ws.nodes[slot::<KEEP>(step - 1)], stride: before };
            match &self.core {
                Some((core_edge, core_node)) => {
                    // Receiver and sender blocks of the edge MLP's first layer, once per node that feeds an
                    // active edge (senders may be one hop further out than receivers).
                    let n_feeding = cone.nodes_within[(reach + 1).min(k)];
                    proj_rows::<L>(&mut ws.proj[..n_feeding * 2 * L], threads, |p, r_part, s_part| {
                        (*r_part, *s_part) = row::project(core_edge, h_prev.state::<L>(p));
                    });
                    let proj = &ws.proj;
                    let (e_prev, e_next) = step_rows::<KEEP>(&mut ws.edges, step);
                    let e_prev = e_prev.map(|data| Rows { data, stride: before });
                    grow(e_next, n_edges * s);
                    par_rows(&mut e_next[..n_edges * s], s, threads, |q, out| {
                        let (snd, rcv) = (cone.snd[q] as usize, cone.rcv[q] as usize);
                        let (pr, ps) =
                            (&proj[rcv * 2 * L..rcv * 2 * L + L], &proj[snd * 2 * L + L..(snd + 1) * 2 * L]);
                        let own = own_state::<L>(e_prev, q, out);
                        let state = row::core_edge(core_edge, &own, pr, ps, record::<L, KEEP>(out));
                        set_state(out, &state);
                    });
                    if step < k {
                        let e_next = Rows { data: &ws.edges[slot::<KEEP>(step)], stride: s };
                        let (h_prev, h_next) = step_rows::<KEEP>(&mut ws.nodes, step);
                        let h_prev = h_prev.map(|data| Rows { data, stride: before });
                        grow(h_next, n_nodes * s);
                        par_rows(&mut h_next[..n_nodes * s], s, threads, |p, out| {
                            let (from, to) = (cone.in_start[p] as usize, cone.in_start[p + 1] as usize);
                            let agg = e_next.mean::<L>(from, to);
                            let own = own_state::<L>(h_prev, p, out);
                            let state = if !attention.is_empty() {
                                let (max, att) =
                                    (e_next.max::<L>(from, to), e_next.attention::<L>(from, to, attention));
                                row::core_node(core_node, &[&agg, &max, &att], &own, record::<L, KEEP>(out))
                            } else if with_max {
                                let max = e_next.max::<L>(from, to);
                                row::core_node(core_node, &[&agg, &max], &own, record::<L, KEEP>(out))
                            } else {
                                row::core_node(core_node, &[&agg], &own, record::<L, KEEP>(out))
                            };
                            set_state(out, &state);
                        });
                    }
                }
                None => {
                    // Each edge takes its sender's state; each node the mean of what it receives.
                    let (_, e_next) = step_rows::<KEEP>(&mut ws.edges, step);
                    grow(e_next, n_edges * s);
                    par_rows(&mut e_next[..n_edges * s], s, threads, |q, out| {
                        out.copy_from_slice(h_prev.state::<L>(cone.snd[q] as usize));
                    });
                    if step < k {
                        let e_next = Rows { data: &ws.edges[slot::<KEEP>(step)], stride: s };
                        let (_, h_next) = step_rows::<KEEP>(&mut ws.nodes, step);
                        grow(h_next, n_nodes * s);
                        par_rows(&mut h_next[..n_nodes * s], s, threads, |p, out| {
                            let (from, to) = (cone.in_start[p] as usize, cone.in_start[p + 1] as usize);
                            out.copy_from_slice(&e_next.mean::<L>(from, to));
                        });
                    }
                }
            }
            self.tap::<L, KEEP>(step, ws);
        }
    }

    /// Folds tap `step` (the decoder on the candidate edges) into the logits.
    fn tap<const L: usize, const KEEP: bool>(&self, step: usize, ws: &mut Workspace) {
        let w = &self.output_w[step * L..(step + 1) * L];
        let e = Rows { data: &ws.edges[slot::<KEEP>(step)], stride: self.stride::<L, KEEP>(step) };
        let kept = if KEEP { self.decoder_edge.layers.len() * L } else { 0 };
        let cache: &mut [f32] = match ws.dec.get_mut(step) {
            Some(buf) => {
                grow(buf, ws.cone.candidates.len() * kept);
                buf
            }
            None => &mut [],
        };
        let candidates = &ws.cone.candidates;
        let one = |c: usize, logit: &mut f32, rows: &mut [f32]| {
            let q = candidates[c] as usize;
            *logit += row::tap::<L>(&self.decoder_edge, e.state::<L>(q), w, record::<L, KEEP>(rows));
        };
        // The taps were an eighth of a 100-robot pass, all on one thread while the other waited: split
        // too, when there are enough of them (each is a whole decoder MLP).
        if self.threads > 1 && candidates.len() >= PARALLEL_TAPS {
            let logits = ws.logits.par_iter_mut().with_min_len(64).enumerate();
            if kept == 0 {
                logits.for_each(|(c, logit)| one(c, logit, &mut []));
            } else {
                let cache = cache.par_chunks_mut(kept).with_min_len(64);
                logits.zip(cache).for_each(|((c, logit), rows)| one(c, logit, rows));
            }
        } else {
            for (c, logit) in ws.logits.iter_mut().enumerate() {
                one(c, logit, &mut cache[c * kept..(c + 1) * kept]);
            }
        }
    }
}

impl Cone {
    /// Distances from the robots, the renumbering by distance, in-edge ranges and prefix lengths.
    pub(super) fn build(&mut self, g: &ObsGraph, k: usize) {
        let (v, e) = (g.n_nodes, g.n_edges());
        self.in_offsets.clear();
        self.in_offsets.resize(v + 1, 0);
        for &r in &g.receivers {
            self.in_offsets[r as usize + 1] += 1;
        }
        for i in 0..v {
            self.in_offsets[i + 1] += self.in_offsets[i];
        }
        self.in_edges.clear();
        self.in_edges.resize(e, 0);
        self.fill.clear();
        self.fill.extend_from_slice(&self.in_offsets[..v]);
        for (x, &r) in g.receivers.iter().enumerate() {
            self.in_edges[self.fill[r as usize] as usize] = x as u32;
            self.fill[r as usize] += 1;
        }
        // Breadth-first from the robots against the edge direction: the sender of an in-edge is one hop out.
        self.dist.clear();
        self.dist.resize(v, u32::MAX);
        self.queue.clear();
        for r in 0..g.n_robots as u32 {
            self.dist[r as usize] = 0;
            self.queue.push(r);
        }
        let mut head = 0;
        while head < self.queue.len() {
            let u = self.queue[head] as usize;
            head += 1;
            let du = self.dist[u];
            if du as usize >= k {
                continue;
            }
            for &x in &self.in_edges[self.in_offsets[u] as usize..self.in_offsets[u + 1] as usize] {
                let s = g.senders[x as usize] as usize;
                if self.dist[s] == u32::MAX {
                    self.dist[s] = du + 1;
                    self.queue.push(s as u32);
                }
            }
        }
        // New node order: the queue (distance order). New edges: in-edges of the nodes within K - 1 hops, by
        // receiver in node order (so each node's in-edges are one range); their senders are within K hops.
        self.node_of.clear();
        self.node_of.extend_from_slice(&self.queue);
        self.new_node.clear();
        self.new_node.resize(v, u32::MAX);
        for (p, &n) in self.node_of.iter().enumerate() {
            self.new_node[n as usize] = p as u32;
        }
        self.edge_of.clear();
        self.snd.clear();
        self.rcv.clear();
        self.in_start.clear();
        for (p, &n) in self.node_of.iter().enumerate() {
            self.in_start.push(self.edge_of.len() as u32);
            if (self.dist[n as usize] as usize) < k {
                for &x in &self.in_edges
                    [self.in_offsets[n as usize] as usize..self.in_offsets[n as usize + 1] as usize]
                {
                    self.edge_of.push(x);
                    self.snd.push(self.new_node[g.senders[x as usize] as usize]);
                    self.rcv.push(p as u32);
                }
            }
        }
        self.in_start.push(self.edge_of.len() as u32);
        self.nodes_within.clear();
        self.edges_within.clear();
        for d in 0..=k as u32 {
            let n = self.node_of.partition_point(|&x| self.dist[x as usize] <= d);
            self.nodes_within.push(n);
            self.edges_within.push(self.in_start[n] as usize);
        }
        // Candidate edges (receiver: a robot, distance 0) in the new numbering.
        self.candidates.clear();
        self.fill.clear();
        self.fill.resize(e, u32::MAX);
        for (q, &x) in self.edge_of.iter().enumerate() {
            self.fill[x as usize] = q as u32;
        }
        self.candidates.extend(g.candidate_edges.iter().map(|&x| self.fill[x as usize]));
    }
}

/// Runs `f(row_index, row)` over the `stride`-wide rows of `data`, on rayon's pool for large inputs. Every
/// row is computed by the same code whichever thread runs it, so the result does not depend on the split.
fn par_rows(data: &mut [f32], stride: usize, threads: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) {
    let rows = data.len() / stride;
    if threads <= 1 || rows < PARALLEL_ROWS {
        for (i, row) in data.chunks_exact_mut(stride).enumerate() {
            f(i, row);
        }
        return;
    }
    let per = rows.div_ceil(threads * 2).max(64);
    data.par_chunks_mut(per * stride).enumerate().for_each(|(c, chunk)| {
        for (i, row) in chunk.chunks_exact_mut(stride).enumerate() {
            f(c * per + i, row);
        }
    });
}

/// Like [`par_rows`] over rows of two `L`-wide halves, handed to `f` separately.
fn proj_rows<const L: usize>(
    data: &mut [f32],
    threads: usize,
    f: impl Fn(usize, &mut [f32; L], &mut [f32; L]) + Sync + Send,
) {
    let body = |p: usize, row: &mut [f32]| {
        let (a, b) = row.split_at_mut(L);
        f(p, a.try_into().expect("half row"), b.try_into().expect("half row"));
    };
    let rows = data.len() / (2 * L);
    if threads <= 1 || rows < PARALLEL_ROWS {
        for (i, row) in data.chunks_exact_mut(2 * L).enumerate() {
            body(i, row);
        }
        return;
    }
    let per = rows.div_ceil(threads * 2).max(64);
    data.par_chunks_mut(per * 2 * L).enumerate().for_each(|(c, chunk)| {
        for (i, row) in chunk.chunks_exact_mut(2 * L).enumerate() {
            body(c * per + i, row);
        }
    });
}
