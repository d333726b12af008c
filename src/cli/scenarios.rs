//! `covplan scenarios`: generate scenarios on a map and write them as JSON Lines.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use covplan::core::scenario::scenario_to_json_line;

use super::episodes::EpisodeArgs;
use super::map_source::MapArgs;

/// Options of `covplan scenarios`.
#[derive(Debug, Args)]
pub(crate) struct ScenariosCmd {
    #[command(flatten)]
    map: MapArgs,
    #[command(flatten)]
    episodes: EpisodeArgs,
    /// Output file (`-` for standard output).
    #[arg(long, default_value = "-")]
    out: PathBuf,
}

pub(crate) fn run(cmd: ScenariosCmd) -> anyhow::Result<()> {
    let map = cmd.map.load()?;
    let scenarios = cmd.episodes.generate(&map)?;
    let mut text = String::new();
    for s in &scenarios {
        text.push_str(&scenario_to_json_line(s));
        text.push('\n');
    }
    if cmd.out.as_os_str() == "-" {
        std::io::stdout().write_all(text.as_bytes())?;
    } else {
        std::fs::write(&cmd.out, text).with_context(|| format!("cannot write {}", cmd.out.display()))?;
        eprintln!("wrote {} scenarios to {}", scenarios.len(), cmd.out.display());
    }
    Ok(())
}
