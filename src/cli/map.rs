//! `covplan map`: build a waypoint graph from a map source and print its figures.

use std::time::{Duration, Instant};

use clap::Args;
use covplan::core::map::MapStats;
use indicatif::{ProgressBar, ProgressStyle};

use super::map_source::MapArgs;

/// Options of `covplan map`.
#[derive(Debug, Args)]
pub(crate) struct MapCmd {
    #[command(flatten)]
    map: MapArgs,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// Stop the exact diameter after this many breadth-first searches and report bounds instead
    /// (`diameter` a lower one, `diameter_upper` an upper one). Without it the diameter is exact.
    #[arg(long)]
    diameter_searches: Option<usize>,
    /// No progress on standard error.
    #[arg(long)]
    quiet: bool,
}

pub(crate) fn run(cmd: MapCmd) -> anyhow::Result<()> {
    let started = Instant::now();
    // A spinner on standard error (drawn only on a terminal), so a large map shows where it is.
    let bar = if cmd.quiet { ProgressBar::hidden() } else { ProgressBar::new_spinner() };
    bar.set_style(ProgressStyle::with_template("{spinner} [{elapsed}] {msg}").expect("a valid template"));
    bar.enable_steady_tick(Duration::from_millis(120));
    bar.set_message(format!("building the waypoint graph of {}", cmd.map.source));
    let map = cmd.map.load()?;
    bar.set_message(format!("{} waypoints; components, degrees, diameter", map.graph.len()));
    let stats = MapStats::with_progress(&map.graph, cmd.diameter_searches, &mut |p| {
        bar.set_message(format!(
            "{} waypoints; diameter between {} and {} after {} searches",
            map.graph.len(),
            p.lower,
            p.upper,
            p.searches
        ));
    });
    bar.finish_and_clear();
    if !cmd.quiet && !bar.is_hidden() {
        eprintln!("built and measured in {:.1} s", started.elapsed().as_secs_f64());
    }
    if cmd.json {
        let mut value = serde_json::to_value(&stats)?;
        value["source"] = serde_json::Value::String(map.label);
        println!("{value}");
    } else {
        println!("source             {}", map.label);
        println!("waypoints          {}", stats.waypoints);
        println!("edges              {}", stats.edges);
        if stats.diameter == stats.diameter_upper {
            println!("diameter           {}", stats.diameter);
        } else {
            println!(
                "diameter           {} to {} (--diameter-searches)",
                stats.diameter, stats.diameter_upper
            );
        }
        println!("components         {} (largest {})", stats.components, stats.largest_component);
        println!("degree histogram   {:?}", stats.degree_histogram);
        println!("median edge        {:.3} m", stats.median_edge_length);
        let [lo, hi] = stats.bounding_box;
        println!("bounding box       x [{:.1}, {:.1}]  y [{:.1}, {:.1}]", lo[0], hi[0], lo[1], hi[1]);
    }
    Ok(())
}
