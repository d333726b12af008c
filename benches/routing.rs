//! Expert planner benchmark: solve time and planned coverage of the solver variants on benchmark scenarios.
//!
//! Run with `cargo bench --bench routing`. The candidates are construction only (no local search) and ruin
//! and recreate with growing iteration budgets, on one and two threads; the coverage of each candidate is
//! printed before its timing. Reads `../shared/bench/scenarios`.

use std::hint::black_box;

use covplan::core::{Simulator, Snapshot, Task};
use covplan::routing::{SolverOptions, Unlimited, solve};
use criterion::{Criterion, criterion_group, criterion_main};

#[path = "../tests/common/mod.rs"]
mod common;
fn snapshots(set: &str, count: usize) -> Vec<(Snapshot, u32)> {
    common::bench_scenarios(set, count)
        .iter()
        .map(|s| (Simulator::new(s, Task::Coverage).expect("scenario").snapshot(), s.horizon()))
        .collect()
}

fn bench_routing(c: &mut Criterion) {
    for (set, count, budgets) in
        [("arl-sub-4r", 10, &[0u64, 500, 2_000, 10_000][..]), ("arl-full-10r", 2, &[0, 2_000, 12_000][..])]
    {
        let cases = snapshots(set, count);
        let mut group = c.benchmark_group(format!("plan-{set}"));
        group.sample_size(10);
        for &iterations in budgets {
            for threads in [1, 2] {
                let options = SolverOptions {
                    seed: 0,
                    threads,
                    max_iterations: Some(iterations),
                    until_stopped: false,
                };
                let covered: usize = cases
                    .iter()
                    .map(|(snap, h)| solve(snap, *h, &options, &Unlimited, &|_| {}).expect("plan").covered)
                    .sum();
                let label = format!("iterations={iterations}/threads={threads}");
                eprintln!("{set} {label}: mean planned coverage {:.2}", covered as f64 / cases.len() as f64);
                group.bench_function(label, |b| {
                    b.iter(|| {
                        for (snap, h) in &cases {
                            black_box(solve(snap, *h, &options, &Unlimited, &|_| {}).expect("plan").covered);
                        }
                    })
                });
            }
        }
        group.finish();
    }
}

criterion_group!(benches, bench_routing);
criterion_main!(benches);
