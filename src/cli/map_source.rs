//! Map source options shared by every subcommand that needs a map, and loading them from disk.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Args;
use covplan::core::map::movingai::parse_movingai;
use covplan::core::map::npy::parse_npy_grid;
use covplan::core::map::ros::{parse_ros_yaml, ros_grid};
use covplan::core::map::{
    CITY_PERIMETER, CityOptions, GridFrame, GridOptions, LatticeOptions, OccupancyGrid, city_grid,
};
use covplan::core::scenario::parse_scenarios;
use covplan::core::{Scenario, WaypointGraph};

/// Where a map comes from and how it becomes waypoints.
#[derive(Debug, Clone, Args)]
pub(crate) struct MapArgs {
    /// Map source: `city` (the built-in procedural city, the default), or a file: `.npy` occupancy grid,
    /// MovingAI `.map`, ROS map_server `.yaml`, or a scenario `.jsonl` file.
    #[arg(long, default_value = "city")]
    pub(crate) source: String,
    /// Cell size in metres of a `.npy` or `.map` grid (ROS maps take theirs from the YAML).
    #[arg(long)]
    pub(crate) cell_size: Option<f64>,
    /// Centre of cell (0, 0) of a `.npy` grid as `X,Y` metres (default: gym-flock's map origin).
    #[arg(long, value_parser = parse_xy)]
    pub(crate) origin: Option<[f64; 2]>,
    /// Keep only free cells within this many cells of an obstacle (the perimeter band). Default: none for
    /// files, 2 for the city.
    #[arg(long)]
    pub(crate) perimeter: Option<f64>,
    /// Merge FACTOR x FACTOR cells into one before building waypoints (free only if all are free).
    #[arg(long, default_value_t = 1)]
    pub(crate) downsample: usize,
    /// Keep every connected component instead of only the largest.
    #[arg(long)]
    pub(crate) all_components: bool,
    /// Grid sources: waypoints on a lattice this many metres apart instead of one per cell (for maps at
    /// native resolution), each with `--clearance` to the nearest obstacle, joined to its lattice
    /// neighbours when the corridor between them has that clearance too.
    #[arg(long)]
    pub(crate) lattice: Option<f64>,
    /// With `--lattice`: the least distance in metres from a waypoint, or an edge, to an obstacle.
    #[arg(long, default_value_t = 0.0, requires = "lattice")]
    pub(crate) clearance: f64,
    /// Seed of the built-in city layout.
    #[arg(long, default_value_t = 0)]
    pub(crate) city_seed: u64,
    /// MovingAI maps: when every row has the same width but the header says otherwise, use the rows' width.
    #[arg(long)]
    pub(crate) width_from_rows: bool,
    /// Which scenario of a `.jsonl` source supplies the graph.
    #[arg(long, default_value_t = 0)]
    pub(crate) scenario_index: usize,
}

fn parse_xy(text: &str) -> Result<[f64; 2], String> {
    let parts: Vec<&str> = text.split(',').collect();
    let [x, y] = parts.as_slice() else {
        return Err(format!("expected X,Y, got `{text}`"));
    };
    let num = |s: &str| s.trim().parse::<f64>().map_err(|_| format!("`{s}` is not a number"));
    Ok([num(x)?, num(y)?])
}

/// A map ready to use: the waypoint graph and a label saying where it came from.
#[derive(Debug, Clone)]
pub(crate) struct LoadedMap {
    pub(crate) graph: WaypointGraph,
    pub(crate) label: String,
}

fn read(path: &Path) -> anyhow::Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))
}

/// Reads a scenario file.
pub(crate) fn load_scenarios(path: &Path) -> anyhow::Result<Vec<Scenario>> {
    let bytes = read(path)?;
    let text = String::from_utf8(bytes).with_context(|| format!("{}: not UTF-8 text", path.display()))?;
    Ok(parse_scenarios(&text, &path.display().to_string())?)
}

impl MapArgs {
    /// A map file as it is, with every option at its default except one: a MovingAI file whose rows
    /// disagree with its width header takes the rows' width (the shared Paris map is such a file).
    pub(crate) fn file(path: &Path) -> Self {
        Self {
            source: path.display().to_string(),
            cell_size: None,
            origin: None,
            perimeter: None,
            downsample: 1,
            all_components: false,
            lattice: None,
            clearance: 0.0,
            city_seed: 0,
            width_from_rows: true,
            scenario_index: 0,
        }
    }

    /// Loads and builds the map.
    pub(crate) fn load(&self) -> anyhow::Result<LoadedMap> {
        if self.source == "city" || self.source == "builtin:city" {
            let grid = city_grid(&CityOptions { seed: self.city_seed, ..CityOptions::default() })?;
            let perimeter = Some(self.perimeter.unwrap_or(CITY_PERIMETER));
            return self.grid_to_map(grid, perimeter, format!("city(seed={})", self.city_seed));
        }
        let path = PathBuf::from(&self.source);
        let name = path.display().to_string();
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        let cell_size = self.cell_size.unwrap_or(5.0);
        match ext.as_str() {
            "npy" => {
                let frame = match self.origin {
                    Some(cell00) => GridFrame { cell00, cell_size, yaw: 0.0 },
                    None => GridFrame::gym_flock(cell_size),
                };
                let grid = parse_npy_grid(&read(&path)?, &name, frame)?;
                self.grid_to_map(grid, self.perimeter, name)
            }
            "map" => {
                let bytes = read(&path)?;
                let text = String::from_utf8(bytes).with_context(|| format!("{name}: not UTF-8 text"))?;
                let grid = parse_movingai(&text, &name, cell_size, self.width_from_rows)?;
                self.grid_to_map(grid, self.perimeter, name)
            }
            "yaml" | "yml" => {
                if self.cell_size.is_some() || self.origin.is_some() {
                    bail!("{name}: --cell-size and --origin do not apply to ROS maps (the YAML sets them)");
                }
                let bytes = read(&path)?;
                let text = String::from_utf8(bytes).with_context(|| format!("{name}: not UTF-8 text"))?;
                let meta = parse_ros_yaml(&text, &name)?;
                let ignored = meta.ignored_keys();
                if !ignored.is_empty() {
                    eprintln!(
                        "warning: {name}: ignoring keys this reader does not use: {}",
                        ignored.join(", ")
                    );
                }
                let image_path = path.parent().unwrap_or(Path::new(".")).join(&meta.image);
                let grid = ros_grid(&meta, &read(&image_path)?, &image_path.display().to_string())?;
                self.grid_to_map(grid, self.perimeter, name)
            }
            "jsonl" | "json" => {
                let scenarios = load_scenarios(&path)?;
                let Some(s) = scenarios.get(self.scenario_index) else {
                    bail!(
                        "{name}: --scenario-index {} but the file holds {}",
                        self.scenario_index,
                        scenarios.len()
                    );
                };
                Ok(LoadedMap { graph: (**s.graph()).clone(), label: format!("{name}#{}", s.name()) })
            }
            _ => bail!("{name}: unknown map format `.{ext}` (expected .npy, .map, .yaml, .jsonl or `city`)"),
        }
    }

    fn grid_to_map(
        &self,
        grid: OccupancyGrid,
        perimeter: Option<f64>,
        label: String,
    ) -> anyhow::Result<LoadedMap> {
        let grid = if self.downsample > 1 { grid.downsample(self.downsample)? } else { grid };
        let built = match self.lattice {
            None => grid.to_graph(&GridOptions { perimeter, largest_component: !self.all_components }),
            Some(spacing) => {
                if self.perimeter.is_some() {
                    bail!("--perimeter keeps a band of cells; --lattice places its own waypoints: give one");
                }
                let cell = grid.frame().cell_size;
                if !(spacing.is_finite() && spacing >= cell) {
                    bail!("--lattice {spacing}: at least the cell size, {cell} m");
                }
                let options = LatticeOptions {
                    stride: (spacing / cell).round() as usize,
                    clearance: self.clearance / cell,
                    largest_component: !self.all_components,
                };
                grid.to_lattice_graph(&options)
            }
        }
        .with_context(|| format!("building waypoints from {label}"))?;
        Ok(LoadedMap { graph: built.graph, label })
    }
}
