//! GNN inference benchmark: the fused kernel against the op-by-op candle model, non-linear K = 19, on one
//! `arl-sub-4r` graph (4 robots) and one `arl-explorefull-100r` graph (100 robots), random weights.
//!
//! Then a behaviour-cloning training step (loss, gradients, AdamW) on 32 `arl-sub-4r` graphs: the
//! hand-written backward pass against candle's autograd. Run with `cargo bench --bench gnn`; ratios of
//! medians are printed after the timings, two threads also after an idle rest (as between a service's
//! requests). The hand-written step is timed for both aggregations (mean, mean-max), interleaved.
//! `GNN_BENCH_TRAINING_ONLY=1` times only the hand-written steps, `GNN_BENCH_INFERENCE_ONLY=1` only the
//! inference passes.

use std::hint::black_box;
use std::time::{Duration, Instant};

use candle_core::{DType, Device, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use covplan::core::{Simulator, Task};
use covplan::gnn::{
    Aggregation, Architecture, GnnConfig, GnnPolicy, GraphTensors, Kernel, Loss, ObsGraph, Workspace,
    policy_from_tensors, random_tensors,
};
use covplan::train::Sample;
use covplan::train::bc::{batch_loss, training_step};

#[path = "../tests/common/mod.rs"]
mod common;
fn graphs(set: &str, count: usize) -> Vec<ObsGraph> {
    common::bench_scenarios(set, count)
        .iter()
        .map(|s| ObsGraph::from_snapshot(&Simulator::new(s, Task::Coverage).expect("scenario").snapshot()))
        .collect()
}

fn graph(set: &str) -> ObsGraph {
    graphs(set, 1).remove(0)
}

fn median(mut f: impl FnMut(), runs: usize) -> Duration {
    interleaved_medians(&mut [(Duration::ZERO, &mut f)], 1, runs)[0]
}

/// The median time of each variant over `blocks * per_block` calls. The variants take turns in blocks,
/// so that a slow spell of a shared machine falls on all of them rather than on whichever ran then; a
/// variant with a rest sleeps that long (untimed) before each call.
fn interleaved_medians(
    variants: &mut [(Duration, &mut dyn FnMut())],
    blocks: usize,
    per_block: usize,
) -> Vec<Duration> {
    let mut times = vec![Vec::new(); variants.len()];
    for (rest, f) in variants.iter_mut() {
        std::thread::sleep(*rest);
        f();
    }
    for _ in 0..blocks {
        for ((rest, f), times) in variants.iter_mut().zip(&mut times) {
            for _ in 0..per_block {
                std::thread::sleep(*rest);
                let t = Instant::now();
                f();
                times.push(t.elapsed());
            }
        }
    }
    times
        .into_iter()
        .map(|mut t| {
            t.sort();
            t[t.len() / 2]
        })
        .collect()
}

fn main() {
    let cfg = GnnConfig::paper(Architecture::NonLinear, 19);
    let tensors = random_tensors(&cfg, 0).expect("weights");
    let kernel = Kernel::from_tensors(&cfg, &tensors).expect("kernel");
    let policy = policy_from_tensors(&cfg, tensors, "bench").expect("model");
    let two = kernel.clone().with_threads(2);
    let only_training = std::env::var_os("GNN_BENCH_TRAINING_ONLY").is_some();
    for (set, runs) in [("arl-sub-4r", 200), ("arl-explorefull-100r", 40)] {
        if only_training {
            break;
        }
        let g = graph(set);
        let mut ws = [(); 4].map(|_| Workspace::default());
        let [ws1, ws2, ws3, ws4] = &mut ws;
        // The last two variants rest 5 ms before each call, as between a service's requests: the pool's
        // workers are parked by then, and waking one is part of the pass. One thread rests too, so that
        // the rested ratio compares passes that start alike (a rested core may also run faster).
        let rest = Duration::from_millis(5);
        let medians = interleaved_medians(
            &mut [
                (Duration::ZERO, &mut || {
                    black_box(kernel.logits(&g, ws1).len());
                }),
                (Duration::ZERO, &mut || {
                    black_box(two.logits(&g, ws2).len());
                }),
                (rest, &mut || {
                    black_box(kernel.logits(&g, ws3).len());
                }),
                (rest, &mut || {
                    black_box(two.logits(&g, ws4).len());
                }),
            ],
            4,
            runs / 4,
        );
        let (fast, fast2, rested1, rested2) = (medians[0], medians[1], medians[2], medians[3]);
        let tensors = GraphTensors::batch(&[&g], &Device::Cpu).expect("tensors");
        let slow = median(|| drop(black_box(policy.forward(&tensors).expect("forward"))), runs.min(20));
        println!(
            "{set}: {} nodes, {} edges, {} robots: kernel {:.3} ms (1 thread), {:.3} ms (2 threads, {:.2}x); after 5 ms idle {:.3} ms (1 thread), {:.3} ms (2 threads, {:.2}x); candle op-by-op {:.3} ms; ratio {:.1}x",
            g.n_nodes,
            g.n_edges(),
            g.n_robots,
            fast.as_secs_f64() * 1e3,
            fast2.as_secs_f64() * 1e3,
            fast.as_secs_f64() / fast2.as_secs_f64(),
            rested1.as_secs_f64() * 1e3,
            rested2.as_secs_f64() * 1e3,
            rested1.as_secs_f64() / rested2.as_secs_f64(),
            slow.as_secs_f64() * 1e3,
            slow.as_secs_f64() / fast.as_secs_f64().min(fast2.as_secs_f64())
        );
    }

    if std::env::var_os("GNN_BENCH_INFERENCE_ONLY").is_some() {
        return;
    }
    // Training step: loss, gradients and one AdamW update for a batch of 32 arl-sub-4r graphs (labels: the
    // own waypoint), the hand-written backward pass against candle's autograd, from the same weights.
    let batch = graphs("arl-sub-4r", 32);
    let samples: Vec<Sample> =
        batch.into_iter().map(|g| Sample { labels: vec![0; g.n_robots], graph: g }).collect();
    let refs: Vec<&Sample> = samples.iter().collect();
    let fresh_for = |cfg: &GnnConfig| {
        let varmap = VarMap::new();
        for (name, t) in random_tensors(cfg, 0).expect("weights") {
            varmap.data().lock().expect("lock").insert(name, Var::from_tensor(&t).expect("var"));
        }
        let opt =
            AdamW::new(varmap.all_vars(), ParamsAdamW { lr: 1e-3, ..ParamsAdamW::default() }).expect("adam");
        (varmap, opt)
    };
    let fresh = || fresh_for(&cfg);
    // The same step under the mean-max aggregation, interleaved with the mean's.
    let cfg_max = GnnConfig { aggregation: Aggregation::MeanMax, ..cfg.clone() };
    let ((varmap, mut opt), (varmap_max, mut opt_max)) = (fresh(), fresh_for(&cfg_max));
    let steps = interleaved_medians(
        &mut [
            (Duration::ZERO, &mut || {
                black_box(training_step(&cfg, &varmap, &refs, Loss::Independent, &mut opt).expect("step"));
            }),
            (Duration::ZERO, &mut || {
                black_box(
                    training_step(&cfg_max, &varmap_max, &refs, Loss::Independent, &mut opt_max)
                        .expect("step"),
                );
            }),
        ],
        5,
        2,
    );
    let hand = steps[0];
    println!(
        "training step, 32 arl-sub-4r graphs, K=19: {:.1} ms (mean), {:.1} ms (mean-max, {:.2}x)",
        hand.as_secs_f64() * 1e3,
        steps[1].as_secs_f64() * 1e3,
        steps[1].as_secs_f64() / hand.as_secs_f64()
    );
    if only_training {
        return;
    }
    let (varmap, mut opt) = fresh();
    let model =
        GnnPolicy::new(&cfg, VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu)).expect("model");
    let candle = median(
        || {
            let loss = batch_loss(&model, &refs, &Device::Cpu).expect("loss");
            opt.backward_step(&loss).expect("step");
        },
        3,
    );
    println!(
        "training step (loss, gradients, AdamW), 32 arl-sub-4r graphs, K=19: hand-written backward {:.1} ms; candle autograd {:.1} ms; ratio {:.1}x",
        hand.as_secs_f64() * 1e3,
        candle.as_secs_f64() * 1e3,
        candle.as_secs_f64() / hand.as_secs_f64()
    );
}
