//! GNN inference benchmark: the fused kernel against the op-by-op candle model, non-linear K = 19, on one
//! `arl-sub-4r` graph (4 robots) and one `arl-explorefull-100r` graph (100 robots), random weights.
//!
//! Run with `cargo bench --bench gnn`; the ratio of medians is printed after the timings.

use std::hint::black_box;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use candle_core::Device;
use covplan::core::scenario::parse_scenarios;
use covplan::core::{Simulator, Task};
use covplan::gnn::{
    Architecture, GnnConfig, GraphTensors, Kernel, ObsGraph, Workspace, policy_from_tensors, random_tensors,
};

fn graphs(set: &str, count: usize) -> Vec<ObsGraph> {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("../shared/bench/scenarios/{set}.jsonl"));
    let text =
        std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    let lines: Vec<&str> = text.lines().take(count).collect();
    parse_scenarios(&lines.join("\n"), set)
        .expect("parses")
        .iter()
        .map(|s| ObsGraph::from_snapshot(&Simulator::new(s, Task::Coverage).expect("scenario").snapshot()))
        .collect()
}

fn graph(set: &str) -> ObsGraph {
    graphs(set, 1).remove(0)
}

fn median(mut f: impl FnMut(), runs: usize) -> Duration {
    f();
    let mut times: Vec<Duration> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed()
        })
        .collect();
    times.sort();
    times[runs / 2]
}

fn main() {
    let cfg = GnnConfig::paper(Architecture::NonLinear, 19);
    let tensors = random_tensors(&cfg, 0).expect("weights");
    let kernel = Kernel::from_tensors(&cfg, &tensors).expect("kernel");
    let policy = policy_from_tensors(&cfg, tensors, "bench").expect("model");
    let two = kernel.clone().with_threads(2);
    let mut ws = Workspace::default();
    for (set, runs) in [("arl-sub-4r", 200), ("arl-explorefull-100r", 20)] {
        let g = graph(set);
        let fast = median(
            || {
                black_box(kernel.logits(&g, &mut ws).len());
            },
            runs,
        );
        let fast2 = median(
            || {
                black_box(two.logits(&g, &mut ws).len());
            },
            runs,
        );
        let tensors = GraphTensors::batch(&[&g], &Device::Cpu).expect("tensors");
        let slow = median(|| drop(black_box(policy.forward(&tensors).expect("forward"))), runs.min(20));
        println!(
            "{set}: {} nodes, {} edges, {} robots: kernel {:.3} ms (1 thread), {:.3} ms (2 threads); candle op-by-op {:.3} ms; ratio {:.1}x",
            g.n_nodes,
            g.n_edges(),
            g.n_robots,
            fast.as_secs_f64() * 1e3,
            fast2.as_secs_f64() * 1e3,
            slow.as_secs_f64() * 1e3,
            slow.as_secs_f64() / fast.as_secs_f64().min(fast2.as_secs_f64())
        );
    }

    // Training step: loss and gradients for a batch of 32 arl-sub-4r graphs (labels: the own waypoint).
    let batch = graphs("arl-sub-4r", 32);
    let labels: Vec<Vec<u32>> = batch.iter().map(|g| vec![0; g.n_robots]).collect();
    let pairs: Vec<(&ObsGraph, &[u32])> = batch.iter().zip(&labels).map(|(g, l)| (g, l.as_slice())).collect();
    let flat: covplan::gnn::grad::FlatParams = random_tensors(&cfg, 0)
        .expect("weights")
        .into_iter()
        .map(|(k, t)| (k, t.flatten_all().expect("flat").to_vec1().expect("values")))
        .collect();
    let hand = median(
        || {
            black_box(covplan::gnn::grad::loss_and_grads(&cfg, &flat, &pairs).0);
        },
        10,
    );
    let refs: Vec<&ObsGraph> = batch.iter().collect();
    let tensors = GraphTensors::batch(&refs, &Device::Cpu).expect("tensors");
    let candle = median(
        || {
            black_box(
                policy
                    .forward(&tensors)
                    .expect("forward")
                    .sum_all()
                    .expect("sum")
                    .backward()
                    .expect("backward"),
            );
        },
        3,
    );
    println!(
        "training step, 32 arl-sub-4r graphs, K=19: hand-written backward {:.1} ms; candle autograd (forward + backward, no optimiser) {:.1} ms; ratio {:.1}x",
        hand.as_secs_f64() * 1e3,
        candle.as_secs_f64() * 1e3,
        candle.as_secs_f64() / hand.as_secs_f64()
    );
}
