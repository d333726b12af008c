//! `covplan record`: run the expert on generated (or given) episodes and append demonstrations to a dataset.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use covplan::control::ControllerKind;
use covplan::core::rng::derive_seed;
use covplan::core::sim::Task;
use covplan::eval::{ControllerSpec, build_controller};
use covplan::routing::SolverOptions;
use covplan::train::{ExpertView, demonstration_to_json_line, record_episode};
use indicatif::{ProgressBar, ProgressStyle};

use super::episodes::{ScenarioSource, TaskArgs};

/// Options of `covplan record`.
#[derive(Debug, Args)]
pub(crate) struct RecordCmd {
    #[command(flatten)]
    pub(super) task: TaskArgs,
    /// The expert: expert-open-loop (default for coverage) or expert (default for exploration).
    #[arg(long, value_parser = super::parse_controller)]
    pub(super) expert: Option<ControllerKind>,
    /// Expert lookahead for `expert`.
    #[arg(long, default_value_t = 19)]
    pub(super) lookahead: u32,
    /// Ruin-and-recreate iterations per solve (default: scaled to the instance).
    #[arg(long)]
    pub(super) expert_iterations: Option<u64>,
    /// Exploration: the expert sees the whole map and every interest waypoint (a privileged teacher; the
    /// recorded observations are still the explorer's).
    #[arg(long)]
    pub(super) privileged: bool,
    #[command(flatten)]
    pub(super) source: ScenarioSource,
    /// Dataset file (JSON Lines). Episodes already in it are kept and not recorded again.
    #[arg(long)]
    pub(super) out: PathBuf,
}

pub(crate) fn run(cmd: RecordCmd) -> anyhow::Result<()> {
    let scenarios = cmd.source.load()?;
    let task = cmd.task.task();
    let expert = cmd.expert.unwrap_or(match task {
        Task::Coverage => ControllerKind::ExpertOpenLoop,
        Task::Exploration { .. } => ControllerKind::Expert,
    });
    anyhow::ensure!(
        matches!(expert, ControllerKind::Expert | ControllerKind::ExpertOpenLoop),
        "--expert {}: expected expert or expert-open-loop",
        expert.name()
    );
    let spec = ControllerSpec {
        kind: expert,
        lookahead: Some(cmd.lookahead),
        seed: cmd.source.episodes.seed,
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
        let demo = record_episode(
            scenario,
            task,
            controller.as_mut(),
            if cmd.privileged { ExpertView::Privileged } else { ExpertView::Observed },
            None,
            derive_seed(cmd.source.episodes.seed, i as u64),
        )
        .map_err(|e| anyhow::anyhow!("episode {}: {e}", scenario.name()))?;
        reward_sum += u64::from(demo.reward);
        writeln!(file, "{}", demonstration_to_json_line(&demo))?;
        bar.set_message(format!("expert mean {:.2}", reward_sum as f64 / (i + 1 - done) as f64));
        bar.inc(1);
    }
    bar.finish_and_clear();
    eprintln!("{}: {} episodes ({} new)", cmd.out.display(), scenarios.len(), scenarios.len() - done);
    Ok(())
}
