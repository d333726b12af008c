//! Snapshot benchmark: validating a 208 849-waypoint, 50-robot snapshot as the service does before any
//! decision (ids, edges, positions, the waypoint graph), and the median edge length the GNN's features
//! scale by.
//!
//! Run with `cargo bench --bench snapshot`. The snapshot is a 457 x 457 lattice, about the size of the
//! large-snapshot benchmark's map (README, "Large maps").

use std::hint::black_box;

use covplan::core::Snapshot;
use covplan::service::{Limits, SnapshotInput};
use criterion::{Criterion, criterion_group, criterion_main};

fn bench_snapshot(c: &mut Criterion) {
    let snapshot = Snapshot::lattice(457, 50).expect("lattice");
    let input = SnapshotInput::from(&snapshot);
    let limits = Limits::default();
    let mut group = c.benchmark_group("snapshot-208849wp-50r");
    group.sample_size(20);
    group.bench_function("validate", |b| b.iter(|| black_box(&input).validate(&limits).expect("valid")));
    group.bench_function("median-edge-length", |b| {
        b.iter(|| black_box(snapshot.graph()).median_edge_length())
    });
    group.finish();
}

criterion_group!(benches, bench_snapshot);
criterion_main!(benches);
