//! The named sites the service offers to start missions and plans on: the built-in city, and the maps an
//! operator lists with `serve --site-dir`. Each is a snapshot with a default team, the same for every
//! replica and restart (the team and the interest waypoints come from a fixed seed).

use std::collections::BTreeMap;
use std::sync::Arc;

use super::engine::SnapshotInput;
use super::error::{ServiceError, check_name, quoted};
use crate::core::map::{CITY_PERIMETER, CityOptions, GridOptions, city_grid};
use crate::core::sim::{EpisodeOptions, generate_scenario};
use crate::core::{CoreError, Simulator, Task, WaypointGraph};

/// The team a site starts with, unless a client places its own.
pub const SITE_ROBOTS: usize = 10;

/// The seed of a site's team and interest waypoints.
const SITE_SEED: u64 = 1;

/// Most sites one server offers.
pub const MAX_SITES: usize = 256;

/// A site as listed.
#[derive(Debug, Clone, PartialEq)]
pub struct SiteInfo {
    /// Its name (letters, digits, `-`, `_`, `.`).
    pub name: String,
    /// Where it comes from.
    pub description: String,
    /// Waypoints, edges and robots in its snapshot.
    pub waypoints: usize,
    pub edges: usize,
    pub robots: usize,
}

/// The sites, by name.
#[derive(Debug, Default)]
pub struct Sites {
    sites: BTreeMap<String, (SiteInfo, Arc<SnapshotInput>)>,
}

/// A site's snapshot: `graph` with [`SITE_ROBOTS`] robots (fewer on a small graph) started near each
/// other and half the waypoints of interest, as the paper's episodes start.
fn site_snapshot(graph: &WaypointGraph, name: &str) -> Result<SnapshotInput, CoreError> {
    let options = EpisodeOptions {
        robots: SITE_ROBOTS.min(graph.len().max(1)),
        horizon: 200,
        ..EpisodeOptions::default()
    };
    let scenario = generate_scenario(graph, &options, SITE_SEED, name.into(), name.into())?;
    Ok(SnapshotInput::from(&Simulator::new(&scenario, Task::Coverage)?.snapshot()))
}

/// The built-in city's waypoint graph (the default layout): the `city` site, which `--demo` runs on.
fn city_graph() -> Result<WaypointGraph, CoreError> {
    let grid = city_grid(&CityOptions::default())?;
    Ok(grid.to_graph(&GridOptions { perimeter: Some(CITY_PERIMETER), largest_component: true })?.graph)
}

impl Sites {
    /// The built-in sites: `city`.
    pub fn builtin() -> Result<Self, ServiceError> {
        let internal = |e: CoreError| ServiceError::Internal(format!("built-in site: {e}"));
        let mut sites = Self::default();
        let city = city_graph().map_err(internal)?;
        sites.add("city", "the built-in procedural city (seed 0)", &city)?;
        Ok(sites)
    }

    /// Adds `graph` as site `name`; refused when the name is taken or not a plain name, or when there
    /// are [`MAX_SITES`] already.
    pub fn add(&mut self, name: &str, description: &str, graph: &WaypointGraph) -> Result<(), ServiceError> {
        check_name("site", name, &['-', '_', '.'])?;
        if self.sites.contains_key(name) {
            return Err(ServiceError::AlreadyExists(format!("a site `{name}` already exists")));
        }
        if self.sites.len() >= MAX_SITES {
            return Err(ServiceError::ResourceExhausted(format!("at most {MAX_SITES} sites")));
        }
        let snapshot = site_snapshot(graph, name)
            .map_err(|e| ServiceError::invalid("site", format!("`{name}`: {e}")))?;
        let info = SiteInfo {
            name: name.into(),
            description: description.into(),
            waypoints: snapshot.waypoints.len(),
            edges: snapshot.edges.len(),
            robots: snapshot.robots.len(),
        };
        self.sites.insert(name.into(), (info, Arc::new(snapshot)));
        Ok(())
    }

    /// Every site, by name.
    pub fn list(&self) -> Vec<SiteInfo> {
        self.sites.values().map(|(info, _)| info.clone()).collect()
    }

    /// Site `name`'s snapshot.
    pub fn get(&self, name: &str) -> Result<Arc<SnapshotInput>, ServiceError> {
        self.sites.get(name).map(|(_, s)| s.clone()).ok_or_else(|| {
            ServiceError::NotFound(format!(
                "no site `{}` (ListSites, GET /v1/sites, lists them)",
                quoted(name)
            ))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_city_site_is_the_same_every_time_and_names_are_checked() {
        let a = Sites::builtin().unwrap();
        let b = Sites::builtin().unwrap();
        let (sa, sb) = (a.get("city").unwrap(), b.get("city").unwrap());
        assert_eq!(format!("{sa:?}"), format!("{sb:?}"));
        let info = &a.list()[0];
        assert_eq!((info.name.as_str(), info.robots), ("city", SITE_ROBOTS));
        assert!(info.waypoints > 1000 && info.edges > info.waypoints, "{info:?}");
        assert!(matches!(a.get("nowhere"), Err(ServiceError::NotFound(_))));
        let mut c = Sites::default();
        let graph = city_graph().unwrap();
        assert!(matches!(c.add("a/b", "", &graph), Err(ServiceError::InvalidArgument { .. })));
        c.add("x", "", &graph).unwrap();
        assert!(matches!(c.add("x", "", &graph), Err(ServiceError::AlreadyExists(_))));
    }
}
