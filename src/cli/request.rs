//! `covplan request`: prints a NextActions request body (JSON, the REST and grpcurl form) for the start of
//! a scenario, so that a new user can call the service with real data.

use std::path::PathBuf;

use anyhow::bail;
use clap::Args;
use covplan::core::{Simulator, TaskKind};
use covplan::service::messages::pb;

use super::map_source::load_scenarios;

/// Options of `covplan request`.
#[derive(Debug, Args)]
pub(crate) struct RequestCmd {
    /// Scenario file (JSON Lines, e.g. ../shared/bench/scenarios/arl-sub-4r.jsonl).
    #[arg(long)]
    scenarios: PathBuf,
    /// Which scenario of the file.
    #[arg(long, default_value_t = 0)]
    index: usize,
    /// `coverage` (the whole map) or `exploration` (only what the robots have sensed at the start).
    #[arg(long, default_value = "coverage", value_parser = super::parse_task)]
    task: TaskKind,
    /// Also name a mission the call should update.
    #[arg(long)]
    mission_id: Option<String>,
}

pub(crate) fn run(cmd: RequestCmd) -> anyhow::Result<()> {
    let scenarios = load_scenarios(&cmd.scenarios)?;
    let Some(scenario) = scenarios.get(cmd.index) else {
        bail!("--index {}: {} holds {} scenarios", cmd.index, cmd.scenarios.display(), scenarios.len());
    };
    let snapshot = Simulator::new(scenario, cmd.task.task())?.snapshot();
    let request = pb::NextActionsRequest {
        snapshot: Some(pb::Snapshot::from(&snapshot)),
        model: None,
        mission_id: cmd.mission_id,
        decide_for: Vec::new(),
        moves_left: snapshot.moves_left(),
    };
    println!("{}", serde_json::to_string(&request)?);
    Ok(())
}
