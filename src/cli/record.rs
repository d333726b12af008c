//! `covplan record`: run the expert on generated (or given) episodes and append demonstrations to a dataset.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use covplan::core::rng::derive_seed;
use covplan::core::sim::{DEFAULT_SENSING_RADIUS, Task};
use covplan::eval::{ControllerSpec, build_controller};
use covplan::routing::SolverOptions;
use covplan::train::{demonstration_to_json_line, record_episode};
use indicatif::{ProgressBar, ProgressStyle};

use super::episodes::EpisodeArgs;
use super::map_source::{MapArgs, load_scenarios};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum TaskArg {
    Coverage,
    Exploration,
}

/// Options of `covplan record`.
#[derive(Debug, Args)]
pub(crate) struct RecordCmd {
    /// Task to record.
    #[arg(long, value_enum, default_value_t = TaskArg::Coverage)]
    task: TaskArg,
    /// The expert: `expert-open-loop` (default for coverage) or `expert` (default for exploration).
    #[arg(long)]
    expert: Option<String>,
    /// Expert lookahead for `expert`.
    #[arg(long, default_value_t = 19)]
    lookahead: u32,
    /// Ruin-and-recreate iterations per solve (default: scaled to the instance).
    #[arg(long)]
    expert_iterations: Option<u64>,
    /// Scenario file to record on; without it episodes are generated on --source.
    #[arg(long)]
    scenarios: Option<PathBuf>,
    #[command(flatten)]
    map: MapArgs,
    #[command(flatten)]
    episodes: EpisodeArgs,
    /// Dataset file (JSON Lines). Episodes already in it are kept and not recorded again.
    #[arg(long)]
    out: PathBuf,
}

pub(crate) fn run(cmd: RecordCmd) -> anyhow::Result<()> {
    let scenarios = match &cmd.scenarios {
        Some(path) => load_scenarios(path)?,
        None => cmd.episodes.generate(&cmd.map.load()?)?,
    };
    let task = match cmd.task {
        TaskArg::Coverage => Task::Coverage,
        TaskArg::Exploration => Task::Exploration { sensing_radius: DEFAULT_SENSING_RADIUS },
    };
    let expert = cmd.expert.clone().unwrap_or_else(|| match cmd.task {
        TaskArg::Coverage => "expert-open-loop".to_string(),
        TaskArg::Exploration => "expert".to_string(),
    });
    let spec = ControllerSpec {
        name: expert,
        k: Some(cmd.lookahead),
        seed: cmd.episodes.seed,
        solver: SolverOptions {
            threads: 1,
            max_iterations: cmd.expert_iterations,
            ..SolverOptions::default()
        },
        ..ControllerSpec::default()
    };
    let mut controller = build_controller(&spec).map_err(anyhow::Error::msg)?;
    // Resume: every complete line already written is an episode done (episodes are generated in order).
    let done = match std::fs::read_to_string(&cmd.out) {
        Ok(text) => text.lines().filter(|l| l.ends_with('}')).count(),
        Err(_) => 0,
    };
    anyhow::ensure!(
        done <= scenarios.len(),
        "{} holds {done} episodes, more than the {} asked for",
        cmd.out.display(),
        scenarios.len()
    );
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&cmd.out)
        .with_context(|| format!("cannot open {}", cmd.out.display()))?;
    let bar = ProgressBar::new(scenarios.len() as u64);
    bar.set_style(ProgressStyle::with_template(
        "record [{bar:30}] {pos}/{len} episodes, {msg} ({elapsed}, eta {eta})",
    )?);
    bar.set_position(done as u64);
    let mut reward_sum = 0u64;
    for (i, scenario) in scenarios.iter().enumerate().skip(done) {
        let demo =
            record_episode(scenario, task, controller.as_mut(), derive_seed(cmd.episodes.seed, i as u64))
                .map_err(|e| anyhow::anyhow!("episode {}: {e}", scenario.name))?;
        reward_sum += u64::from(demo.reward);
        writeln!(file, "{}", demonstration_to_json_line(&demo))?;
        bar.set_message(format!("expert mean {:.2}", reward_sum as f64 / (i + 1 - done) as f64));
        bar.inc(1);
    }
    bar.finish_and_clear();
    eprintln!("{}: {} episodes ({} new)", cmd.out.display(), scenarios.len(), scenarios.len() - done);
    Ok(())
}
