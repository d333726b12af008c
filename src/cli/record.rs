//! `covplan record`: run the expert on generated (or given) episodes and append demonstrations to a dataset.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use covplan::control::ControllerKind;
use covplan::core::rng::derive_seed;
use covplan::core::scenario::Scenario;
use covplan::core::sim::Task;
use covplan::eval::{ControllerSpec, build_controller};
use covplan::routing::SolverOptions;
use covplan::train::{ExpertView, demonstration_to_json_line, parse_demonstrations, record_episode};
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
    /// Dataset file (JSON Lines). A run resumes it: the episodes already in it are kept and not recorded
    /// again, a line cut short is dropped, and a file another command wrote (other episodes or task) is
    /// refused.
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
    let done = episodes_done(&cmd.out, &scenarios, task)?;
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

/// How to get past a refused resume.
const ONE_COMMAND: &str =
    "a resumed run appends only to a file of the same command: delete it or record to another --out";

/// The task's name, with the sensing radius in exploration (two explorations may differ only in it).
fn task_name(task: Task) -> String {
    match task {
        Task::Exploration { sensing_radius } => {
            format!("{} (sensing radius {sensing_radius} m)", task.name())
        }
        Task::Coverage => task.name().into(),
    }
}

/// The episodes of `out` a resumed run keeps: its complete lines, each of which must be the episode this
/// command generates at that position, with the same task. Appending to a file another command (another
/// map, seed or task) wrote would make one dataset of two without a word, so that is refused. A line cut
/// short by an interruption is dropped.
fn episodes_done(out: &Path, scenarios: &[Scenario], task: Task) -> anyhow::Result<usize> {
    let text = match std::fs::read_to_string(out) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", out.display())),
    };
    let complete = text.rfind('\n').map_or(0, |end| end + 1);
    let name = out.display().to_string();
    let demos = parse_demonstrations(&text[..complete], &name)
        .with_context(|| format!("{name} cannot be resumed; {ONE_COMMAND}"))?;
    anyhow::ensure!(
        demos.len() <= scenarios.len(),
        "{name} holds {} episodes, more than the {} asked for",
        demos.len(),
        scenarios.len()
    );
    for (i, (demo, scenario)) in demos.iter().zip(scenarios).enumerate() {
        let line = i + 1;
        anyhow::ensure!(
            demo.scenario == *scenario,
            "{name} line {line}: episode {} ({}) is not the one this command records there ({}, {}); {ONE_COMMAND}",
            demo.scenario.name(),
            demo.scenario.source(),
            scenario.name(),
            scenario.source(),
        );
        anyhow::ensure!(
            demo.task == task,
            "{name} line {line}: episode {} was recorded for {}, this command records {}; {ONE_COMMAND}",
            demo.scenario.name(),
            task_name(demo.task),
            task_name(task),
        );
    }
    if complete < text.len() {
        eprintln!("{name}: dropping an unfinished last line");
        let file = std::fs::OpenOptions::new().write(true).open(out)?;
        file.set_len(complete as u64).with_context(|| format!("cannot truncate {name}"))?;
    }
    Ok(demos.len())
}
