//! Map sources: occupancy grids (NumPy, MovingAI, ROS map_server), the procedural city, sub-map windows.
//!
//! Every source ends in an [`OccupancyGrid`] and then a [`WaypointGraph`], so each works wherever a map is
//! asked for. Parsers take bytes and a label for error messages; reading files is the caller's job.

pub mod city;
pub mod grid;
pub mod movingai;
pub mod npy;
pub mod ros;
pub mod window;

pub use city::{CITY_PERIMETER, CityOptions, city_grid};
pub use grid::{GridFrame, GridGraph, GridOptions, LatticeOptions, OccupancyGrid};
pub use window::{WindowOptions, sample_window};

use crate::core::graph::WaypointGraph;

/// Summary figures of a waypoint graph, as `covplan map` prints them.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MapStats {
    /// Number of waypoints.
    pub waypoints: usize,
    /// Number of undirected edges.
    pub edges: usize,
    /// Largest finite hop distance (exact, unless the search was capped: then a lower bound).
    pub diameter: u32,
    /// An upper bound on the diameter: equal to it when it is exact.
    pub diameter_upper: u32,
    /// Number of connected components.
    pub components: usize,
    /// Waypoints in the largest component.
    pub largest_component: usize,
    /// Count of waypoints by degree, index = degree.
    pub degree_histogram: Vec<usize>,
    /// Median edge length in metres (0 without edges).
    pub median_edge_length: f64,
    /// `[[min_x, min_y], [max_x, max_y]]` in metres.
    pub bounding_box: [[f64; 2]; 2],
}

impl MapStats {
    /// Computes the figures, the diameter exact.
    pub fn of(graph: &WaypointGraph) -> Self {
        Self::with_progress(graph, None, &mut |_| {})
    }

    /// [`MapStats::of`], with the diameter's breadth-first searches capped at `max_searches` (then
    /// `diameter` and `diameter_upper` bound it) and reported to `progress`.
    pub fn with_progress(
        graph: &WaypointGraph,
        max_searches: Option<usize>,
        progress: &mut dyn FnMut(crate::core::graph::DiameterProgress),
    ) -> Self {
        let (labels, components) = graph.components();
        let mut sizes = vec![0usize; components];
        for l in labels {
            sizes[l as usize] += 1;
        }
        let max_degree = (0..graph.len() as u32).map(|v| graph.degree(v)).max().unwrap_or(0);
        let mut degree_histogram = vec![0; max_degree + 1];
        for v in 0..graph.len() as u32 {
            degree_histogram[graph.degree(v)] += 1;
        }
        let (lo, hi) = graph.bounding_box().unwrap_or(([0.0; 2], [0.0; 2]));
        let (diameter, diameter_upper) = graph.diameter_bounds(max_searches, progress);
        Self {
            waypoints: graph.len(),
            edges: graph.num_edges(),
            diameter,
            diameter_upper,
            components,
            largest_component: sizes.into_iter().max().unwrap_or(0),
            degree_histogram,
            median_edge_length: graph.median_edge_length().unwrap_or(0.0),
            bounding_box: [lo, hi],
        }
    }
}
