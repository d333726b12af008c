//! `covplan map`: build a waypoint graph from a map source and print its figures.

use clap::Args;
use covplan::core::map::MapStats;

use super::map_source::MapArgs;

/// Options of `covplan map`.
#[derive(Debug, Args)]
pub(crate) struct MapCmd {
    #[command(flatten)]
    map: MapArgs,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(cmd: MapCmd) -> anyhow::Result<()> {
    let map = cmd.map.load()?;
    let stats = MapStats::of(&map.graph);
    if cmd.json {
        let mut value = serde_json::to_value(&stats)?;
        value["source"] = serde_json::Value::String(map.label);
        println!("{value}");
    } else {
        println!("source             {}", map.label);
        println!("waypoints          {}", stats.waypoints);
        println!("edges              {}", stats.edges);
        println!("diameter           {}", stats.diameter);
        println!("components         {} (largest {})", stats.components, stats.largest_component);
        println!("degree histogram   {:?}", stats.degree_histogram);
        println!("median edge        {:.3} m", stats.median_edge_length);
        let [lo, hi] = stats.bounding_box;
        println!("bounding box       x [{:.1}, {:.1}]  y [{:.1}, {:.1}]", lo[0], hi[0], lo[1], hi[1]);
    }
    Ok(())
}
