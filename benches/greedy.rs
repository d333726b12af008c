//! Greedy benchmark: one decision step and a whole 49-move episode on the 5659-waypoint map, 100 robots.
//!
//! Run with `cargo bench --bench greedy`. Reads `../shared/maps/arl/grid_slice10.npy` (perimeter 12).

use std::hint::black_box;
use std::path::PathBuf;

use covplan::control::{Controller, Greedy};
use covplan::core::map::npy::parse_npy_grid;
use covplan::core::map::{GridFrame, GridOptions};
use covplan::core::sim::{EpisodeOptions, Simulator, Task, generate_scenario};
use covplan::eval::run_episode;
use criterion::{Criterion, criterion_group, criterion_main};

fn scenario() -> covplan::core::Scenario {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/maps/arl/grid_slice10.npy");
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    let grid = parse_npy_grid(&bytes, "grid_slice10.npy", GridFrame::gym_flock(5.0)).expect("map parses");
    let graph =
        grid.to_graph(&GridOptions { perimeter: Some(12.0), largest_component: true }).expect("graph").graph;
    assert_eq!(graph.len(), 5659);
    let options = EpisodeOptions { robots: 100, ..EpisodeOptions::default() };
    generate_scenario(&graph, &options, 1, "bench".into(), "grid_slice10 d12".into()).expect("scenario")
}

fn bench_greedy(c: &mut Criterion) {
    let scenario = scenario();
    let mut group = c.benchmark_group("greedy-5659wp-100r");
    for (name, make) in
        [("greedy", Greedy::new as fn(Option<u32>) -> Greedy), ("greedy-claim", Greedy::with_claims)]
    {
        let mut sim = Simulator::new(&scenario, Task::Coverage).expect("sim");
        let mut controller = make(None);
        let early = sim.snapshot();
        group.bench_function(format!("{name}/step-at-t0"), |b| {
            b.iter(|| controller.next_waypoints(black_box(&early)))
        });
        // Late in the episode the nearby interest waypoints are gone and the searches reach much further.
        for _ in 0..40 {
            let targets = controller.next_waypoints(&sim.snapshot()).expect("targets");
            sim.step(&targets).expect("step");
        }
        let late = sim.snapshot();
        group.bench_function(format!("{name}/step-at-t40"), |b| {
            b.iter(|| controller.next_waypoints(black_box(&late)))
        });
        group.bench_function(format!("{name}/episode-49-moves"), |b| {
            b.iter(|| {
                run_episode(&scenario, Task::Coverage, &mut make(None), 0).expect("episode").simulated_reward
            })
        });
    }
    group.bench_function("simulator/snapshot+step", |b| {
        let mut sim = Simulator::new(&scenario, Task::Coverage).expect("sim");
        let stay: Vec<u64> = sim.positions().iter().map(|&p| u64::from(p)).collect();
        b.iter(|| {
            if sim.done() {
                sim = Simulator::new(&scenario, Task::Coverage).expect("sim");
            }
            black_box(sim.snapshot());
            sim.step(&stay).expect("step")
        })
    });
    group.bench_function("exploration/greedy-episode-49-moves", |b| {
        b.iter(|| {
            run_episode(&scenario, Task::exploration(), &mut Greedy::new(None), 0)
                .expect("episode")
                .simulated_reward
        })
    });
    group.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(4));
    targets = bench_greedy
}
criterion_main!(benches);
