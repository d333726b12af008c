//! `covplan experiment`: runs a named suite resumably (finished points are read back, not rerun), with a
//! progress bar, and writes the suite's CSV, a Markdown table and SVG and PNG plots.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use covplan::eval::experiment::{PointResult, Suite, SuiteInputs, run_point, suite_points};
use indicatif::{ProgressBar, ProgressStyle};

use super::map_source::{MapArgs, load_scenarios};

/// Options of `covplan experiment`.
#[derive(Debug, Args)]
pub(crate) struct ExperimentCmd {
    /// The suite: receptive-field, team-size, diameter, street-map, timing or quadrotor.
    #[arg(value_parser = parse_suite)]
    suite: Suite,
    /// Episodes per point.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Seed of the generated scenarios.
    #[arg(long, default_value_t = 6000)]
    seed: u64,
    /// Output directory: `NAME.csv` (also the resume state), `NAME.md`, `NAME-TASK.svg` and `.png`. A
    /// point counts as done when the CSV has a row with its task, controller, x and episode count: delete
    /// the CSV after changing the code, the models or the seed.
    #[arg(long, default_value = "docs/results")]
    out: PathBuf,
    /// The shared data folder (maps; `receptive-field` runs on its `bench/scenarios/arl-sub-4r.jsonl`).
    #[arg(long, default_value = "../shared")]
    shared: PathBuf,
    /// The sweep models of `receptive-field` and `diameter`, one directory per model named like
    /// `coverage-nl-k7` or `exploration-linear-k19` (see docs/results.md for how they were trained).
    #[arg(long, default_value = "docs/results/models")]
    models: PathBuf,
    /// Published figures to draw dashed beside ours: `DIR/NAME.csv` in the suite's CSV format, when there.
    #[arg(long, default_value = "docs/results/paper")]
    reference: PathBuf,
}

/// The suite's map: the 5659-waypoint ARL map (perimeter band 12, as `arl-explorefull-100r`), the
/// 1266-waypoint one (band 2, whose windows the sub-map scenarios are) for `diameter`,
/// `receptive-field` and `quadrotor`, or the Paris street map merged 3 x 3 (3822 waypoints, 15 m apart).
fn suite_map(suite: Suite, shared: &Path) -> MapArgs {
    let (source, perimeter, downsample) = match suite {
        Suite::StreetMap => (shared.join("maps/movingai/Paris_1_256.map"), None, 3),
        Suite::Diameter | Suite::ReceptiveField | Suite::Quadrotor => {
            (shared.join("maps/arl/grid_slice10.npy"), Some(2.0), 1)
        }
        Suite::TeamSize | Suite::Timing => (shared.join("maps/arl/grid_slice10.npy"), Some(12.0), 1),
    };
    // `file` takes the Paris file's width from its rows: its header says 257 columns where every row has
    // 256.
    MapArgs { perimeter, downsample, ..MapArgs::file(&source) }
}

/// The rows of a results CSV (none when the file is not there yet: nothing is done).
pub(super) fn read_done<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<Vec<T>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    let mut reader =
        csv::Reader::from_path(path).with_context(|| format!("cannot read {}", path.display()))?;
    reader
        .deserialize()
        .collect::<Result<_, _>>()
        .with_context(|| format!("{}: not a results file", path.display()))
}

pub(super) fn write_rows<T: serde::Serialize>(path: &Path, rows: &[T]) -> anyhow::Result<()> {
    let mut w = csv::Writer::from_path(path).with_context(|| format!("cannot write {}", path.display()))?;
    for r in rows {
        w.serialize(r)?;
    }
    w.flush()?;
    Ok(())
}

/// The suite's one spelling.
fn parse_suite(text: &str) -> Result<Suite, String> {
    Suite::parse(text).ok_or_else(|| {
        let known: Vec<&str> = Suite::ALL.iter().map(|s| s.name()).collect();
        format!("`{text}`: expected one of {}", known.join(", "))
    })
}

pub(crate) fn run(cmd: ExperimentCmd) -> anyhow::Result<()> {
    std::fs::create_dir_all(&cmd.out).with_context(|| format!("cannot create {}", cmd.out.display()))?;
    let suite = cmd.suite;
    let name = suite.name();
    let map = suite_map(suite, &cmd.shared).load()?;
    let scenarios = if suite == Suite::ReceptiveField {
        load_scenarios(&cmd.shared.join("bench/scenarios/arl-sub-4r.jsonl"))?
    } else {
        Vec::new()
    };
    match scenarios.len() {
        0 => eprintln!("{name}: map {} ({} waypoints)", map.label, map.graph.len()),
        n => eprintln!("{name}: {n} scenarios of arl-sub-4r"),
    }
    let inputs = SuiteInputs { graph: &map.graph, scenarios: &scenarios, models: &cmd.models };
    let plan = suite_points(suite, &inputs, cmd.episodes, cmd.seed).map_err(anyhow::Error::msg)?;
    for dir in &plan.missing_models {
        eprintln!("warning: no model in {}: its points are left out", dir.display());
    }
    let points = plan.points;
    if suite == Suite::Diameter {
        let first = points.first().map(|p| p.task.name());
        let mut bins: Vec<(f64, usize)> = points
            .iter()
            .filter(|p| Some(p.task.name()) == first)
            .map(|p| (p.x, p.scenarios.len()))
            .collect();
        bins.dedup();
        let bins: Vec<String> = bins.iter().map(|(d, n)| format!("{d} ({n})")).collect();
        eprintln!("diameter bins (windows): {}", bins.join(", "));
    }
    let csv_path = cmd.out.join(format!("{name}.csv"));
    let mut rows: Vec<PointResult> = read_done(&csv_path)?;
    let total: usize = points.iter().map(|p| p.scenarios.len()).sum();
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} episodes, {msg} ({elapsed}, eta {eta})",
        )?
        .progress_chars("=> "),
    );
    bar.set_prefix(name);
    for point in &points {
        let key = point.key(suite);
        if rows.iter().any(|r| r.key() == key && r.episodes == point.scenarios.len()) {
            bar.inc(point.scenarios.len() as u64);
            continue;
        }
        bar.set_message(format!("{} {} {}={}", point.task.name(), point.label, point.x_name, point.x));
        let results = run_point(suite, point, || bar.inc(1))?;
        let keys = point.keys(suite);
        rows.retain(|r| !keys.contains(&r.key()));
        rows.extend(results);
        // Written after every point, so an interrupted run resumes where it stopped.
        write_rows(&csv_path, &rows)?;
    }
    bar.finish_and_clear();
    let order: Vec<_> = points.iter().flat_map(|p| p.keys(suite)).collect();
    rows.retain(|r| order.contains(&r.key()));
    rows.sort_by_key(|r| order.iter().position(|k| *k == r.key()));
    write_rows(&csv_path, &rows)?;
    let table = markdown(&rows);
    std::fs::write(cmd.out.join(format!("{name}.md")), &table)?;
    let reference: Vec<PointResult> = read_done(&cmd.reference.join(format!("{name}.csv")))?;
    for task in ["coverage", "exploration"] {
        let of_task: Vec<&PointResult> = rows.iter().filter(|r| r.task == task).collect();
        let reference: Vec<&PointResult> = reference.iter().filter(|r| r.task == task).collect();
        if !of_task.is_empty() {
            let stem = cmd.out.join(format!("{name}-{task}"));
            let title = format!("{name} ({task})");
            plot(&stem, &title, &of_task, &reference, suite == Suite::Timing)?;
        }
    }
    print!("{table}");
    eprintln!("wrote {} and its table and plots to {}", csv_path.display(), cmd.out.display());
    Ok(())
}

/// The controllers of `rows`, in the order they first appear.
fn controllers_of<'a>(rows: &[&'a PointResult]) -> Vec<&'a str> {
    let mut out: Vec<&str> = Vec::new();
    for r in rows {
        if !out.contains(&r.controller.as_str()) {
            out.push(&r.controller);
        }
    }
    out
}

/// The rows of controller `c`, by x.
fn series<'a>(rows: &[&'a PointResult], c: &str) -> Vec<&'a PointResult> {
    let mut s: Vec<&PointResult> = rows.iter().copied().filter(|r| r.controller == c).collect();
    s.sort_by(|a, b| a.x.total_cmp(&b.x));
    s
}

/// One table per task: a row per x, a column per controller (mean ± sem, decision time).
fn markdown(rows: &[PointResult]) -> String {
    let mut out = String::new();
    for task in ["coverage", "exploration"] {
        let of_task: Vec<&PointResult> = rows.iter().filter(|r| r.task == task).collect();
        let Some(first) = of_task.first() else { continue };
        let controllers = controllers_of(&of_task);
        let mut by_x: BTreeMap<i64, Vec<&PointResult>> = BTreeMap::new();
        for r in &of_task {
            by_x.entry(r.x as i64).or_default().push(r);
        }
        out.push_str(&format!("\n{task}: mean reward ± SEM (episodes; ms per step)\n\n| {} |", first.x_name));
        for c in &controllers {
            out.push_str(&format!(" {c} |"));
        }
        out.push_str(&format!("\n|---|{}\n", "---|".repeat(controllers.len())));
        for (x, points) in &by_x {
            out.push_str(&format!("| {x} |"));
            for c in &controllers {
                match points.iter().find(|r| r.controller == *c) {
                    Some(r) => out.push_str(&format!(
                        " {:.1} ± {:.1} ({}; {:.2} ms) |",
                        r.mean, r.sem, r.episodes, r.decision_ms
                    )),
                    None => out.push_str(" |"),
                }
            }
            out.push('\n');
        }
    }
    out
}

/// The font the plots' text is laid out with (plotters measures text with it in SVG too): DejaVu Sans,
/// shipped in `assets/fonts` with its licence, so that plots do not depend on the machine's fonts.
const PLOT_FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Registers [`PLOT_FONT`] once for the process.
fn register_plot_font() -> anyhow::Result<()> {
    static REGISTERED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font("sans-serif", plotters::style::FontStyle::Normal, PLOT_FONT).is_ok()
    });
    anyhow::ensure!(ok, "the plot font (assets/fonts/DejaVuSans.ttf) could not be loaded");
    Ok(())
}

/// Writes the plot of `rows` (and dashed, of the published `reference` figures) as `STEM.svg` and
/// `STEM.png`.
fn plot(
    stem: &Path,
    title: &str,
    rows: &[&PointResult],
    reference: &[&PointResult],
    timing: bool,
) -> anyhow::Result<()> {
    use plotters::prelude::*;
    register_plot_font()?;
    let svg = stem.with_extension("svg");
    draw(SVGBackend::new(&svg, (720, 480)).into_drawing_area(), title, rows, reference, timing)
        .map_err(|e| anyhow::anyhow!("{}: {e}", svg.display()))?;
    let png = stem.with_extension("png");
    draw(BitMapBackend::new(&png, (720, 480)).into_drawing_area(), title, rows, reference, timing)
        .map_err(|e| anyhow::anyhow!("{}: {e}", png.display()))?;
    Ok(())
}

/// Mean reward (or, for timing, decision time per step on a log scale) against x, one line per
/// controller, with ± SEM bars on rewards; `reference` rewards dashed, in the colour of our controller of
/// the same name.
fn draw<DB: plotters::prelude::DrawingBackend>(
    root: plotters::prelude::DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    rows: &[&PointResult],
    reference: &[&PointResult],
    timing: bool,
) -> Result<(), String> {
    use plotters::prelude::*;
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let xs: Vec<f64> = rows.iter().map(|r| r.x).collect();
    let (x0, x1) = (xs.iter().copied().fold(f64::INFINITY, f64::min), xs.iter().copied().fold(0.0, f64::max));
    let value = |r: &PointResult| if timing { r.decision_ms.max(1e-4) } else { r.mean };
    let reference = if timing { &[][..] } else { reference };
    let y1 =
        rows.iter().chain(reference).map(|r| value(r) + if timing { 0.0 } else { r.sem }).fold(0.0, f64::max)
            * 1.1;
    root.fill(&WHITE).map_err(err)?;
    let controllers = controllers_of(rows);
    let mut builder = ChartBuilder::on(&root);
    builder.caption(title, ("sans-serif", 20)).margin(12).x_label_area_size(36).y_label_area_size(64);
    let x_range = (x0 * 0.9)..(x1 * 1.05);
    if timing {
        let mut chart = builder.build_cartesian_2d(x_range, (1e-4..y1.max(1.0)).log_scale()).map_err(err)?;
        chart.configure_mesh().x_desc(rows[0].x_name.as_str()).y_desc("ms per step").draw().map_err(err)?;
        for (i, c) in controllers.iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            chart
                .draw_series(LineSeries::new(
                    series(rows, c).iter().map(|r| (r.x, value(r))),
                    color.stroke_width(2),
                ))
                .map_err(err)?
                .label(c.to_string())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
    } else {
        let mut chart = builder.build_cartesian_2d(x_range, 0.0..y1.max(1.0)).map_err(err)?;
        chart
            .configure_mesh()
            .x_desc(rows[0].x_name.as_str())
            .y_desc("mean episode reward")
            .draw()
            .map_err(err)?;
        for (i, c) in controllers.iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            let ours = series(rows, c);
            chart
                .draw_series(LineSeries::new(ours.iter().map(|r| (r.x, r.mean)), color.stroke_width(2)))
                .map_err(err)?
                .label(c.to_string())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color.stroke_width(2)));
            chart
                .draw_series(ours.iter().map(|r| Circle::new((r.x, r.mean), 3, color.filled())))
                .map_err(err)?;
            chart
                .draw_series(ours.iter().map(|r| {
                    PathElement::new(
                        vec![(r.x, r.mean - r.sem), (r.x, r.mean + r.sem)],
                        color.stroke_width(1),
                    )
                }))
                .map_err(err)?;
        }
        for (j, c) in controllers_of(reference).iter().enumerate() {
            let index = controllers.iter().position(|o| o == c).unwrap_or(controllers.len() + j);
            let color = Palette99::pick(index).to_rgba();
            chart
                .draw_series(DashedLineSeries::new(
                    series(reference, c).iter().map(|r| (r.x, r.mean)),
                    6,
                    4,
                    color.stroke_width(1),
                ))
                .map_err(err)?
                .label(format!("paper: {c}"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color.stroke_width(1)));
            // A published figure may be a single point (the quadrotor run's final counts).
            chart
                .draw_series(
                    series(reference, c).iter().map(|r| Cross::new((r.x, r.mean), 5, color.stroke_width(2))),
                )
                .map_err(err)?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}
