//! Occupancy grids and their waypoint graphs: the perimeter band, cell-to-metre frames, 4-neighbour edges.

use crate::core::error::{CoreError, Result};
use crate::core::graph::WaypointGraph;

/// A 2-D occupancy grid, row-major (`row * cols + col`), `true` = blocked.
#[derive(Debug, Clone, PartialEq)]
pub struct OccupancyGrid {
    rows: usize,
    cols: usize,
    blocked: Vec<bool>,
    frame: GridFrame,
}

/// Where grid cells sit in the world: the centre of cell (0, 0) and the cell size.
///
/// Cell (row i, column j) has its centre at `x = x0 + j * s`, `y = y0 - i * s`: rows run down
/// (south) as in an image, columns run east. This is the gym-flock convention after its 90 degree
/// rotation (reference 1.3) and the ROS map_server convention alike.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridFrame {
    /// Centre of cell (0, 0) in metres.
    pub cell00: [f64; 2],
    /// Cell edge length in metres.
    pub cell_size: f64,
    /// Rotation of the grid about `cell00`, radians counter-clockwise (ROS `origin` yaw).
    pub yaw: f64,
}

impl GridFrame {
    /// The frame gym-flock uses for `grid_slice*.npy`: its fixed map origin and the given cell size.
    pub fn gym_flock(cell_size: f64) -> Self {
        // From gym-flock's map loader: p = (i, j) * s + ORIGIN + s / 2, then (x, y) = (p_y, -p_x).
        const ORIGIN: [f64; 2] = [-321.0539855957031, -276.5395050048828];
        let half = cell_size / 2.0;
        Self { cell00: [ORIGIN[1] + half, -(ORIGIN[0] + half)], cell_size, yaw: 0.0 }
    }

    /// A frame whose lower-left grid corner is at `lower_left` (ROS map_server and MovingAI style).
    pub fn lower_left(lower_left: [f64; 2], rows: usize, cell_size: f64, yaw: f64) -> Self {
        let local = [cell_size / 2.0, (rows as f64 - 0.5) * cell_size];
        let (s, c) = yaw.sin_cos();
        Self {
            cell00: [
                lower_left[0] + c * local[0] - s * local[1],
                lower_left[1] + s * local[0] + c * local[1],
            ],
            cell_size,
            yaw,
        }
    }

    /// Centre of cell (row, col) in metres.
    pub fn cell_centre(&self, row: usize, col: usize) -> [f64; 2] {
        let dx = col as f64 * self.cell_size;
        let dy = -(row as f64) * self.cell_size;
        if self.yaw == 0.0 {
            return [self.cell00[0] + dx, self.cell00[1] + dy];
        }
        let (s, c) = self.yaw.sin_cos();
        [self.cell00[0] + c * dx - s * dy, self.cell00[1] + s * dx + c * dy]
    }
}

/// How a grid becomes waypoints.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridOptions {
    /// Keep only free cells within this Euclidean distance (in cells) of a blocked cell; `None` keeps
    /// every free cell.
    pub perimeter: Option<f64>,
    /// Keep only the largest connected component.
    pub largest_component: bool,
}

impl Default for GridOptions {
    fn default() -> Self {
        Self { perimeter: None, largest_component: true }
    }
}

/// A waypoint graph built from a grid, with the cell each waypoint came from.
#[derive(Debug, Clone)]
pub struct GridGraph {
    /// The graph; waypoint ids follow the cell enumeration (row fastest, then column).
    pub graph: WaypointGraph,
    /// `(row, col)` of each waypoint.
    pub cells: Vec<(usize, usize)>,
}

impl OccupancyGrid {
    /// A grid of `rows x cols` cells from row-major blocked flags.
    pub fn new(rows: usize, cols: usize, blocked: Vec<bool>, frame: GridFrame) -> Result<Self> {
        if rows == 0 || cols == 0 {
            return Err(CoreError::invalid("grid", format!("empty grid ({rows} x {cols})")));
        }
        // Checked: a file's header can name dimensions whose product wraps around to the cell count.
        if rows.checked_mul(cols) != Some(blocked.len()) {
            return Err(CoreError::invalid(
                "grid",
                format!("{} cells given for a {rows} x {cols} grid", blocked.len()),
            ));
        }
        if !(frame.cell_size.is_finite() && frame.cell_size > 0.0) {
            return Err(CoreError::invalid(
                "cell_size",
                format!("must be positive, got {}", frame.cell_size),
            ));
        }
        if !(frame.cell00.iter().all(|c| c.is_finite()) && frame.yaw.is_finite()) {
            return Err(CoreError::invalid("origin", "must be finite"));
        }
        Ok(Self { rows, cols, blocked, frame })
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// The placement of the grid in the world.
    pub fn frame(&self) -> GridFrame {
        self.frame
    }

    /// True when cell (row, col) is blocked.
    pub fn is_blocked(&self, row: usize, col: usize) -> bool {
        self.blocked[row * self.cols + col]
    }

    /// Number of blocked cells.
    pub fn blocked_count(&self) -> usize {
        self.blocked.iter().filter(|&&b| b).count()
    }

    /// A coarser grid: each coarse cell covers `factor x factor` fine cells and is free only when all of
    /// them are. Rows and columns that do not fill a whole coarse cell are dropped.
    pub fn downsample(&self, factor: usize) -> Result<Self> {
        if factor == 0 {
            return Err(CoreError::invalid("downsample", "must be at least 1"));
        }
        let (rows, cols) = (self.rows / factor, self.cols / factor);
        if rows == 0 || cols == 0 {
            return Err(CoreError::invalid(
                "downsample",
                format!("factor {factor} is larger than the {} x {} grid", self.rows, self.cols),
            ));
        }
        let mut blocked = vec![false; rows * cols];
        for r in 0..rows {
            for c in 0..cols {
                blocked[r * cols + c] = (0..factor)
                    .any(|dr| (0..factor).any(|dc| self.is_blocked(r * factor + dr, c * factor + dc)));
            }
        }
        let s = self.frame.cell_size * factor as f64;
        // The coarse cell centre sits at the middle of its fine cells.
        let shift = (factor as f64 - 1.0) / 2.0 * self.frame.cell_size;
        let (sn, cs) = self.frame.yaw.sin_cos();
        let cell00 =
            [self.frame.cell00[0] + cs * shift + sn * shift, self.frame.cell00[1] + sn * shift - cs * shift];
        Self::new(rows, cols, blocked, GridFrame { cell00, cell_size: s, yaw: self.frame.yaw })
    }

    /// Squared Euclidean distance, in cells, from every cell to the nearest blocked cell (exact
    /// distance transform; `f64::INFINITY` when the grid has no blocked cell).
    pub fn squared_distance_to_blocked(&self) -> Vec<f64> {
        let (rows, cols) = (self.rows, self.cols);
        // A finite sentinel above any real squared distance keeps the parabola arithmetic NaN-free.
        let big = 4.0 * ((rows + cols) * (rows + cols)) as f64 + 1.0;
        let mut grid: Vec<f64> = self.blocked.iter().map(|&b| if b { 0.0 } else { big }).collect();
        let mut buf_in = Vec::new();
        let mut buf_out = Vec::new();
        // Columns first, then rows (Felzenszwalb and Huttenlocher's separable transform).
        for c in 0..cols {
            buf_in.clear();
            buf_in.extend((0..rows).map(|r| grid[r * cols + c]));
            edt_1d(&buf_in, big, &mut buf_out);
            for r in 0..rows {
                grid[r * cols + c] = buf_out[r];
            }
        }
        for r in 0..rows {
            buf_in.clear();
            buf_in.extend_from_slice(&grid[r * cols..(r + 1) * cols]);
            edt_1d(&buf_in, big, &mut buf_out);
            grid[r * cols..(r + 1) * cols].copy_from_slice(&buf_out);
        }
        for d in &mut grid {
            if *d >= big {
                *d = f64::INFINITY;
            }
        }
        grid
    }

    /// The waypoint graph of this grid: free cells (optionally only those in the perimeter band), joined
    /// to their free 4-neighbours, optionally reduced to the largest component.
    pub fn to_graph(&self, options: &GridOptions) -> Result<GridGraph> {
        if let Some(d) = options.perimeter
            && !(d.is_finite() && d >= 0.0)
        {
            return Err(CoreError::invalid("perimeter", format!("must be a non-negative distance, got {d}")));
        }
        let sq = options.perimeter.map(|_| self.squared_distance_to_blocked());
        let limit = options.perimeter.map(|d| d * d);
        let keep_cell = |r: usize, c: usize| -> bool {
            if self.is_blocked(r, c) {
                return false;
            }
            match (&sq, limit) {
                (Some(sq), Some(limit)) => sq[r * self.cols + c] <= limit + 1e-9,
                _ => true,
            }
        };
        // Enumerate with the row index fastest (flat index = col * rows + row), as the reference does,
        // so that waypoint ids match gym-flock's and the benchmark scenarios'.
        let mut index = vec![u32::MAX; self.rows * self.cols];
        let mut cells = Vec::new();
        let mut positions = Vec::new();
        for c in 0..self.cols {
            for r in 0..self.rows {
                if keep_cell(r, c) {
                    index[r * self.cols + c] = cells.len() as u32;
                    cells.push((r, c));
                    positions.push(self.frame.cell_centre(r, c));
                }
            }
        }
        let mut edges = Vec::new();
        for (v, &(r, c)) in cells.iter().enumerate() {
            if r + 1 < self.rows {
                let w = index[(r + 1) * self.cols + c];
                if w != u32::MAX {
                    edges.push((v as u32, w));
                }
            }
            if c + 1 < self.cols {
                let w = index[r * self.cols + c + 1];
                if w != u32::MAX {
                    edges.push((v as u32, w));
                }
            }
        }
        let graph = WaypointGraph::new(positions, &edges)?;
        if graph.is_empty() {
            return Err(CoreError::invalid("grid", "no free cell becomes a waypoint (empty graph)"));
        }
        if !options.largest_component {
            return Ok(GridGraph { graph, cells });
        }
        let (graph, keep) = graph.largest_component_graph();
        let cells = keep.iter().map(|&v| cells[v as usize]).collect();
        Ok(GridGraph { graph, cells })
    }
}

/// One-dimensional squared distance transform of `f` (lower envelope of parabolas). Entries of `f` at
/// or above `big` stand for "no blocked cell"; they stay at or above `big` in the output.
fn edt_1d(f: &[f64], big: f64, out: &mut Vec<f64>) {
    let n = f.len();
    out.clear();
    out.resize(n, big);
    let mut v = vec![0usize; n];
    let mut z = vec![0f64; n + 1];
    let mut k = 0usize;
    z[0] = f64::NEG_INFINITY;
    z[1] = f64::INFINITY;
    for q in 1..n {
        loop {
            let p = v[k];
            let s = ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * (q - p) as f64);
            if s <= z[k] && k > 0 {
                k -= 1;
                continue;
            }
            if s <= z[k] {
                v[0] = q;
                z[1] = f64::INFINITY;
            } else {
                k += 1;
                v[k] = q;
                z[k] = s;
                z[k + 1] = f64::INFINITY;
            }
            break;
        }
    }
    let mut k = 0usize;
    for (q, o) in out.iter_mut().enumerate() {
        while z[k + 1] < q as f64 {
            k += 1;
        }
        let d = q as f64 - v[k] as f64;
        *o = d * d + f[v[k]];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute_force(grid: &OccupancyGrid) -> Vec<f64> {
        let mut out = vec![f64::INFINITY; grid.rows * grid.cols];
        for r in 0..grid.rows {
            for c in 0..grid.cols {
                for br in 0..grid.rows {
                    for bc in 0..grid.cols {
                        if grid.is_blocked(br, bc) {
                            let d = (r as f64 - br as f64).powi(2) + (c as f64 - bc as f64).powi(2);
                            out[r * grid.cols + c] = out[r * grid.cols + c].min(d);
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn distance_transform_matches_brute_force() {
        let mut state = 12345u64;
        for _ in 0..20 {
            let (rows, cols) = (7, 9);
            let blocked: Vec<bool> = (0..rows * cols)
                .map(|_| {
                    state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    (state >> 33).is_multiple_of(7)
                })
                .collect();
            let grid = OccupancyGrid::new(rows, cols, blocked, GridFrame::gym_flock(5.0)).unwrap();
            assert_eq!(grid.squared_distance_to_blocked(), brute_force(&grid));
        }
    }

    #[test]
    fn perimeter_band_and_edges() {
        // A 5x5 grid with one blocked centre cell: distance <= 1 keeps its 4 neighbours only.
        let mut blocked = vec![false; 25];
        blocked[12] = true;
        let grid = OccupancyGrid::new(5, 5, blocked, GridFrame::lower_left([0.0, 0.0], 5, 1.0, 0.0)).unwrap();
        let opts = GridOptions { perimeter: Some(1.0), largest_component: false };
        let g = grid.to_graph(&opts).unwrap();
        assert_eq!(g.graph.len(), 4);
        assert_eq!(g.graph.num_edges(), 0);
        let opts = GridOptions { perimeter: Some(2f64.sqrt()), largest_component: true };
        let g = grid.to_graph(&opts).unwrap();
        assert_eq!(g.graph.len(), 8);
        assert_eq!(g.graph.num_edges(), 8);
        // Lower-left frame: cell (4, 0) is the bottom-left cell, centred at (0.5, 0.5).
        assert_eq!(grid.frame().cell_centre(4, 0), [0.5, 0.5]);
    }

    #[test]
    fn downsample_blocks_any_blocked_fine_cell() {
        let mut blocked = vec![false; 16];
        blocked[5] = true; // (1, 1)
        let grid = OccupancyGrid::new(4, 4, blocked, GridFrame::lower_left([0.0, 0.0], 4, 1.0, 0.0)).unwrap();
        let coarse = grid.downsample(2).unwrap();
        assert_eq!((coarse.rows(), coarse.cols()), (2, 2));
        assert!(coarse.is_blocked(0, 0));
        assert!(!coarse.is_blocked(1, 1));
        assert_eq!(coarse.frame().cell_centre(1, 0), [1.0, 1.0]);
        assert!(grid.downsample(5).is_err());
    }
}
