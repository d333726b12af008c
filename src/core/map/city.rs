//! The built-in procedural city: a seeded grid of streets and building blocks, our default map.
//!
//! It is generated, not shipped, so the project carries no map data of its own. The defaults give a map
//! of about the paper's size (the gym-flock map has 1266 perimeter waypoints, diameter 140).

use rand::Rng;

use super::grid::{GridFrame, OccupancyGrid};
use crate::core::error::Result;
use crate::core::rng::seeded;

/// Parameters of the procedural city.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CityOptions {
    /// Seed of the layout.
    pub seed: u64,
    /// Grid rows (north-south cells).
    pub rows: usize,
    /// Grid columns (east-west cells).
    pub cols: usize,
    /// Cell size in metres.
    pub cell_size: f64,
    /// Smallest and largest block side, in cells.
    pub block: (usize, usize),
    /// Smallest and largest street width, in cells.
    pub street: (usize, usize),
    /// Probability that a block is a park (no building).
    pub park_probability: f64,
}

impl Default for CityOptions {
    fn default() -> Self {
        Self {
            seed: 0,
            rows: 70,
            cols: 68,
            cell_size: 5.0,
            block: (6, 14),
            street: (3, 4),
            park_probability: 0.12,
        }
    }
}

/// The perimeter band the built-in map uses by default (cells), as the paper's map does.
pub const CITY_PERIMETER: f64 = 2.0;

/// Generates the city's occupancy grid. The same options always give the same grid.
pub fn city_grid(options: &CityOptions) -> Result<OccupancyGrid> {
    let mut rng = seeded(options.seed);
    let (rows, cols) = (options.rows, options.cols);
    let mut blocked = vec![false; rows * cols];
    let row_blocks = split_axis(rows, options, &mut rng);
    let col_blocks = split_axis(cols, options, &mut rng);
    for &(r0, r1) in &row_blocks {
        for &(c0, c1) in &col_blocks {
            if rng.random_bool(options.park_probability.clamp(0.0, 1.0)) {
                continue;
            }
            // Long blocks are often two buildings with a one-cell passage between them.
            let (h, w) = (r1 - r0, c1 - c0);
            let mut fill = |ra: usize, rb: usize, ca: usize, cb: usize| {
                for r in ra..rb {
                    for c in ca..cb {
                        blocked[r * cols + c] = true;
                    }
                }
            };
            if w >= 9 && w >= h && rng.random_bool(0.5) {
                let cut = c0 + rng.random_range(3..w - 3);
                fill(r0, r1, c0, cut);
                fill(r0, r1, cut + 1, c1);
            } else if h >= 9 && rng.random_bool(0.5) {
                let cut = r0 + rng.random_range(3..h - 3);
                fill(r0, cut, c0, c1);
                fill(cut + 1, r1, c0, c1);
            } else {
                fill(r0, r1, c0, c1);
            }
        }
    }
    // The city is centred on the origin, y up.
    let half = [cols as f64 * options.cell_size / 2.0, rows as f64 * options.cell_size / 2.0];
    let frame = GridFrame::lower_left([-half[0], -half[1]], rows, options.cell_size, 0.0);
    OccupancyGrid::new(rows, cols, blocked, frame)
}

/// Splits `0..len` into blocks `[start, end)` separated by streets; a street also runs along both edges.
fn split_axis(len: usize, options: &CityOptions, rng: &mut impl Rng) -> Vec<(usize, usize)> {
    let (bmin, bmax) = (options.block.0.max(1), options.block.1.max(options.block.0.max(1)));
    let (smin, smax) = (options.street.0.max(1), options.street.1.max(options.street.0.max(1)));
    let mut blocks = Vec::new();
    let mut at = rng.random_range(smin..=smax);
    loop {
        let size = rng.random_range(bmin..=bmax);
        let street = rng.random_range(smin..=smax);
        if at + size + street > len {
            break;
        }
        blocks.push((at, at + size));
        at += size + street;
    }
    blocks
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::map::grid::GridOptions;

    #[test]
    fn city_is_seeded_and_about_the_papers_size() {
        let a = city_grid(&CityOptions::default()).unwrap();
        assert_eq!(a, city_grid(&CityOptions::default()).unwrap());
        assert_ne!(a, city_grid(&CityOptions { seed: 1, ..CityOptions::default() }).unwrap());
        let g =
            a.to_graph(&GridOptions { perimeter: Some(CITY_PERIMETER), largest_component: true }).unwrap();
        assert!((900..=1800).contains(&g.graph.len()), "{} waypoints", g.graph.len());
    }
}
