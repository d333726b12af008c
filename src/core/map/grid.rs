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

/// How a grid becomes a sparse lattice of waypoints, for robots on a map at native resolution (a ROS map
/// at 0.05 m has a waypoint every 5 cm otherwise): points every `stride` cells, kept only where a robot
/// of radius `clearance` fits, joined to their lattice neighbours when the straight corridor between
/// them is clear too.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatticeOptions {
    /// Cells between neighbouring points (at least 1; 1 is every free cell with enough clearance).
    pub stride: usize,
    /// Least distance from a point, or from any cell of an edge's corridor, to a blocked cell, in cells.
    pub clearance: f64,
    /// Keep only the largest connected component.
    pub largest_component: bool,
}

impl OccupancyGrid {
    /// The lattice waypoint graph ([`LatticeOptions`]). Points sit at the cells `(offset + i stride,
    /// offset + j stride)` with `offset = stride / 2`, so that a stride's block is centred on its point;
    /// edges are metric (their length is the points' distance, `stride` cells).
    pub fn to_lattice_graph(&self, options: &LatticeOptions) -> Result<GridGraph> {
        let LatticeOptions { stride, clearance, largest_component } = *options;
        if stride == 0 {
            return Err(CoreError::invalid("stride", "must be at least 1 cell"));
        }
        if !(clearance.is_finite() && clearance >= 0.0) {
            return Err(CoreError::invalid(
                "clearance",
                format!("must be a non-negative distance, got {clearance}"),
            ));
        }
        let sq = self.squared_distance_to_blocked();
        let need = clearance * clearance - 1e-9;
        let clear = |r: usize, c: usize| !self.is_blocked(r, c) && sq[r * self.cols + c] >= need;
        let offset = stride / 2;
        let (lat_rows, lat_cols) = (
            self.rows.saturating_sub(offset).div_ceil(stride),
            self.cols.saturating_sub(offset).div_ceil(stride),
        );
        let cell = |i: usize, j: usize| (offset + i * stride, offset + j * stride);
        // Enumerated column by column, rows fastest, as `to_graph` does.
        let mut index = vec![u32::MAX; lat_rows * lat_cols];
        let mut cells = Vec::new();
        let mut positions = Vec::new();
        for j in 0..lat_cols {
            for i in 0..lat_rows {
                let (r, c) = cell(i, j);
                if clear(r, c) {
                    index[i * lat_cols + j] = cells.len() as u32;
                    cells.push((r, c));
                    positions.push(self.frame.cell_centre(r, c));
                }
            }
        }
        let mut edges = Vec::new();
        for i in 0..lat_rows {
            for j in 0..lat_cols {
                let v = index[i * lat_cols + j];
                if v == u32::MAX {
                    continue;
                }
                let (r, c) = cell(i, j);
                if i + 1 < lat_rows
                    && index[(i + 1) * lat_cols + j] != u32::MAX
                    && (1..stride).all(|k| clear(r + k, c))
                {
                    edges.push((v, index[(i + 1) * lat_cols + j]));
                }
                if j + 1 < lat_cols
                    && index[i * lat_cols + j + 1] != u32::MAX
                    && (1..stride).all(|k| clear(r, c + k))
                {
                    edges.push((v, index[i * lat_cols + j + 1]));
                }
            }
        }
        let graph = WaypointGraph::new(positions, &edges)?;
        if graph.is_empty() {
            return Err(CoreError::invalid(
                "clearance",
                format!("no lattice point has {clearance} cells of clearance (empty graph)"),
            ));
        }
        if !largest_component {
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
    fn the_lattice_keeps_its_clearance_and_at_stride_one_is_the_plain_graph() {
        // 24 x 24, a wall down column 12 with a door in rows 8 to 15.
        let (rows, cols) = (24, 24);
        let blocked: Vec<bool> =
            (0..rows * cols).map(|i| i % cols == 12 && !(8..16).contains(&(i / cols))).collect();
        let grid = OccupancyGrid::new(rows, cols, blocked, GridFrame::lower_left([0.0, 0.0], rows, 0.5, 0.0))
            .unwrap();
        let plain = grid.to_graph(&GridOptions { perimeter: None, largest_component: false }).unwrap();
        let one = grid
            .to_lattice_graph(&LatticeOptions { stride: 1, clearance: 0.0, largest_component: false })
            .unwrap();
        assert_eq!(one.cells, plain.cells);
        for v in 0..plain.graph.len() as u32 {
            assert_eq!(one.graph.neighbours(v), plain.graph.neighbours(v));
        }
        let sq = grid.squared_distance_to_blocked();
        let lattice = grid
            .to_lattice_graph(&LatticeOptions { stride: 3, clearance: 1.5, largest_component: true })
            .unwrap();
        assert!(lattice.graph.len() > 20, "{}", lattice.graph.len());
        for &(r, c) in &lattice.cells {
            assert!(sq[r * cols + c] >= 2.25 - 1e-9 && (r % 3, c % 3) == (1, 1), "({r}, {c})");
        }
        for (a, b) in lattice.graph.edges() {
            let ((ra, ca), (rb, cb)) = (lattice.cells[a as usize], lattice.cells[b as usize]);
            assert_eq!(ra.abs_diff(rb) + ca.abs_diff(cb), 3, "lattice neighbours only");
            // The corridor: every cell between the two points is clear.
            for k in 0..=3 {
                let (r, c) =
                    (ra.min(rb) + if ra == rb { 0 } else { k }, ca.min(cb) + if ca == cb { 0 } else { k });
                assert!(sq[r * cols + c] >= 2.25 - 1e-9, "edge through ({r}, {c})");
            }
        }
        // Through the door only: the largest component spans both sides.
        let xs: Vec<f64> = (0..lattice.graph.len() as u32).map(|v| lattice.graph.position(v)[0]).collect();
        assert!(xs.iter().any(|&x| x < 6.0) && xs.iter().any(|&x| x > 6.5));
        let err =
            grid.to_lattice_graph(&LatticeOptions { stride: 3, clearance: 50.0, largest_component: true });
        assert!(err.unwrap_err().to_string().contains("clearance"));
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
