//! Sub-map windows: random axis-aligned windows of a map, as the paper samples its training graphs.

use rand::Rng;

use crate::core::error::{CoreError, Result};
use crate::core::graph::WaypointGraph;

/// How windows are drawn (reference 1.4).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowOptions {
    /// The window side is the map's extent divided by this (3 in the paper).
    pub divisor: f64,
    /// A window (after keeping its largest component) needs at least this many waypoints (200).
    pub min_waypoints: usize,
    /// Draws before giving up.
    pub max_attempts: usize,
}

impl Default for WindowOptions {
    fn default() -> Self {
        Self { divisor: 3.0, min_waypoints: 200, max_attempts: 10_000 }
    }
}

/// Draws a window of `graph` and returns the largest component inside it, with the original index of
/// each kept waypoint.
pub fn sample_window(
    graph: &WaypointGraph,
    options: &WindowOptions,
    rng: &mut impl Rng,
) -> Result<(WaypointGraph, Vec<u32>)> {
    if !(options.divisor.is_finite() && options.divisor >= 1.0) {
        return Err(CoreError::invalid(
            "window",
            format!("divisor must be at least 1, got {}", options.divisor),
        ));
    }
    let Some((lo, hi)) = graph.bounding_box() else {
        return Err(CoreError::invalid("graph", "empty graph"));
    };
    let size = [(hi[0] - lo[0]) / options.divisor, (hi[1] - lo[1]) / options.divisor];
    for _ in 0..options.max_attempts {
        let mut start = [0.0; 2];
        for axis in 0..2 {
            let span = hi[axis] - size[axis] - lo[axis];
            start[axis] = lo[axis] + if span > 0.0 { rng.random_range(0.0..span) } else { 0.0 };
        }
        let inside: Vec<u32> = (0..graph.len() as u32)
            .filter(|&v| {
                let p = graph.position(v);
                // The window is closed at the bottom and open at the top, as in the reference.
                (0..2).all(|a| p[a] >= start[a] && (p[a] < start[a] + size[a] || options.divisor == 1.0))
            })
            .collect();
        if inside.len() < options.min_waypoints {
            continue;
        }
        let window = graph.induced_subgraph(&inside);
        let (sub, keep) = window.largest_component_graph();
        if sub.len() >= options.min_waypoints {
            return Ok((sub, keep.iter().map(|&v| inside[v as usize]).collect()));
        }
    }
    Err(CoreError::Sampling(format!(
        "no window of 1/{} of the map held {} connected waypoints in {} draws",
        options.divisor, options.min_waypoints, options.max_attempts
    )))
}
