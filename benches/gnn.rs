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

fn graph(set: &str) -> ObsGraph {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("../shared/bench/scenarios/{set}.jsonl"));
    let text =
        std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    let scenario = parse_scenarios(text.lines().next().expect("a scenario"), set).expect("parses").remove(0);
    ObsGraph::from_snapshot(&Simulator::new(&scenario, Task::Coverage).expect("scenario").snapshot())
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
}
