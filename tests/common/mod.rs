//! Helpers shared by the integration tests: benchmark scenarios from `../shared`, lattice graphs, an
//! in-process server (`server`), `covplan serve` processes (`process`), their REST calls (`rest`) and
//! PostgreSQL schemas (`pg`).

// Each test crate uses a subset of these helpers.
#![allow(dead_code)]

pub(crate) mod pg;
pub(crate) mod process;
pub(crate) mod rest;
pub(crate) mod server;

use std::path::PathBuf;

use covplan::core::Scenario;
use covplan::core::graph::WaypointGraph;
use covplan::core::scenario::parse_scenarios;

/// Interest waypoints greedy visits in `horizon` steps of `scenario` (coverage), in our own simulator: what
/// a server-simulated greedy mission on that scenario must end with.
pub(crate) fn greedy_visits(scenario: &Scenario, horizon: u32) -> u64 {
    use covplan::control::Controller;
    let mut own = covplan::core::Simulator::new(scenario, covplan::core::Task::Coverage).unwrap();
    let mut greedy = covplan::control::Greedy::new(None);
    greedy.reset(0, horizon);
    for _ in 0..horizon {
        let targets = greedy.next_waypoints(&own.snapshot()).unwrap();
        own.step(&targets).unwrap();
    }
    u64::from(own.total_reward())
}

/// A seeded xorshift64 stream (`seed | 1`, so never stuck at zero): cheap randomness for tests that build
/// their own random graphs.
pub(crate) fn xorshift(seed: u64) -> impl FnMut() -> u64 {
    let mut state = seed | 1;
    move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    }
}

/// The first `count` scenarios of a benchmark set in `../shared/bench/scenarios`.
pub(crate) fn bench_scenarios(set: &str, count: usize) -> Vec<Scenario> {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("../shared/bench/scenarios/{set}.jsonl"));
    let text =
        std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    let lines: Vec<&str> = text.lines().take(count).collect();
    parse_scenarios(&lines.join("\n"), set).unwrap()
}

/// A `w x h` lattice with 5 m spacing and 4-neighbour edges, minus those `cut(a, b)` removes.
pub(crate) fn grid_graph(w: u32, h: u32, cut: impl Fn(u32, u32) -> bool) -> WaypointGraph {
    let positions = (0..w * h).map(|i| [f64::from(i % w) * 5.0, f64::from(i / w) * 5.0]).collect();
    let mut edges = Vec::new();
    for i in 0..w * h {
        if i % w + 1 < w && !cut(i, i + 1) {
            edges.push((i, i + 1));
        }
        if i + w < w * h && !cut(i, i + w) {
            edges.push((i, i + w));
        }
    }
    WaypointGraph::new(positions, &edges).unwrap()
}

/// A `w x h` lattice `spacing` metres apart, each position moved by up to `jitter` metres (x up, y down),
/// with each lattice edge left out once in `cut_one_in` at random: a planar-ish random graph from `seed`.
pub(crate) fn random_lattice(
    w: usize,
    h: usize,
    seed: u64,
    spacing: f64,
    jitter: f64,
    cut_one_in: u64,
) -> WaypointGraph {
    let mut next = xorshift(seed);
    let mut positions = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let moved = (next() % 100) as f64 / 100.0 * jitter;
            positions.push([x as f64 * spacing + moved, y as f64 * spacing - moved]);
        }
    }
    let mut edges = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let v = (y * w + x) as u32;
            if x + 1 < w && !next().is_multiple_of(cut_one_in) {
                edges.push((v, v + 1));
            }
            if y + 1 < h && !next().is_multiple_of(cut_one_in) {
                edges.push((v, v + w as u32));
            }
        }
    }
    WaypointGraph::new(positions, &edges).expect("lattice graph is valid")
}
