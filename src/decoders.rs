//! Every decoder of outside data, each as one function from bytes that never panics: map files (`.npy`,
//! MovingAI `.map`, ROS YAML and its PGM/PNG image), scenario JSON Lines, REST and protobuf snapshots,
//! the service's config YAML and model weight files. The fuzz targets (`fuzz/`) call these, and
//! `tests/decoders.rs` replays their committed corpus on every test run.
//!
//! Each function goes on past a successful parse to what the service or the CLI does next with the
//! result (validation, the waypoint graph), so that fuzzing reaches those paths too.

use crate::core::map::{GridFrame, GridOptions, OccupancyGrid};
use crate::service::Limits;

/// Builds the waypoint graph of a parsed grid, as `covplan map` and the map sources do.
fn graph_of(grid: &OccupancyGrid) {
    let _ = grid.to_graph(&GridOptions { perimeter: Some(2.0), largest_component: true });
}

/// A `.npy` occupancy grid.
pub fn npy(data: &[u8]) {
    if let Ok(grid) = crate::core::map::npy::parse_npy_grid(data, "fuzz.npy", GridFrame::gym_flock(1.0)) {
        graph_of(&grid);
    }
}

/// A MovingAI `.map` file (both width conventions).
pub fn movingai(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    for width_from_rows in [false, true] {
        if let Ok(grid) = crate::core::map::movingai::parse_movingai(text, "fuzz.map", 1.0, width_from_rows) {
            graph_of(&grid);
        }
    }
}

/// A ROS map_server YAML file.
pub fn ros_yaml(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let _ = crate::core::map::ros::parse_ros_yaml(text, "fuzz.yaml");
}

/// A ROS map image (PGM or PNG) under a fixed, valid YAML.
pub fn ros_image(data: &[u8]) {
    const YAML: &str = "image: m.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n";
    let Ok(meta) = crate::core::map::ros::parse_ros_yaml(YAML, "fuzz.yaml") else { return };
    if let Ok(grid) = crate::core::map::ros::ros_grid(&meta, data, "fuzz.pgm") {
        graph_of(&grid);
    }
}

/// Scenario JSON Lines.
pub fn scenarios(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(scenarios) = crate::core::scenario::parse_scenarios(text, "fuzz.jsonl") {
        for s in &scenarios {
            let _ = crate::core::scenario::scenario_to_json_line(s);
        }
    }
}

/// Size limits small enough that a fuzzer's inputs reach them.
fn fuzz_limits() -> Limits {
    Limits { max_waypoints: 2000, max_edges: 8000, max_robots: 200, ..Limits::default() }
}

/// A REST `NextActions` body, parsed and validated as the service does.
pub fn snapshot_json(data: &[u8]) {
    let _ = crate::service::http::decode_next_actions_json(data, &fuzz_limits());
}

/// A gRPC `NextActions` message: counted in the raw bytes, decoded, converted and validated as the
/// service does.
pub fn snapshot_protobuf(data: &[u8]) {
    let _ = crate::service::grpc::decode_next_actions(data, &fuzz_limits());
}

/// The service's config YAML.
pub fn config_yaml(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let _ = crate::service::settings::parse_config(text);
}

/// A model directory's two files, as one input: two bytes of `config.json` length (little-endian), the
/// config, then the `model.safetensors` bytes; loaded and checked as for the inference kernel.
pub fn weights(data: &[u8]) {
    let Some((len, rest)) = data.split_first_chunk::<2>() else { return };
    let len = usize::from(u16::from_le_bytes(*len)).min(rest.len());
    let (config, weights) = rest.split_at(len);
    let Ok(config) = std::str::from_utf8(config) else { return };
    let _ = crate::gnn::kernel_from_bytes(config, weights);
}

/// A decoder: bytes in, nothing out, never a panic.
pub type Decoder = fn(&[u8]);

/// Every decoder by name, for the corpus replay and the fuzz targets.
pub const ALL: &[(&str, Decoder)] = &[
    ("npy", npy),
    ("movingai", movingai),
    ("ros_yaml", ros_yaml),
    ("ros_image", ros_image),
    ("scenarios", scenarios),
    ("snapshot_json", snapshot_json),
    ("snapshot_protobuf", snapshot_protobuf),
    ("config_yaml", config_yaml),
    ("weights", weights),
];
