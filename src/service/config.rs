//! The service's config file (`covplan serve --config`, YAML): the same options as the flags, parsed
//! here so that the format can be fuzzed with the other decoders of outside data.

use std::net::SocketAddr;
use std::path::PathBuf;

use serde::Deserialize;

/// Log line format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    /// Human-readable lines (plain when stderr is not a terminal).
    Text,
    /// One JSON object a line.
    Json,
}

/// The config file: the same options as the flags.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServeConfig {
    pub addr: Option<SocketAddr>,
    pub workers: Option<usize>,
    pub job_workers: Option<usize>,
    pub default_model: Option<String>,
    pub max_in_flight: Option<usize>,
    pub max_waypoints: Option<usize>,
    pub max_robots: Option<usize>,
    pub max_edges: Option<usize>,
    pub max_request_bytes: Option<usize>,
    pub request_timeout: Option<f64>,
    pub max_missions: Option<usize>,
    #[serde(default, deserialize_with = "size_opt")]
    pub max_plan_memory: Option<usize>,
    #[serde(default, deserialize_with = "size_opt")]
    pub max_mission_memory: Option<usize>,
    pub max_connections: Option<usize>,
    pub auth_token_file: Option<PathBuf>,
    pub insecure: Option<bool>,
    pub demo: Option<bool>,
    pub log_format: Option<LogFormat>,
}

/// A byte size: a whole number of bytes, or one with a unit (`KiB`, `MiB`, `GiB`; also `K`, `M`, `G`).
pub fn parse_size(text: &str) -> Result<usize, String> {
    let text = text.trim();
    let split = text.find(|c: char| !c.is_ascii_digit()).unwrap_or(text.len());
    let (digits, unit) = text.split_at(split);
    let n: usize =
        digits.parse().map_err(|_| format!("`{text}`: expected a size such as 4GiB, 512MiB or 1048576"))?;
    let shift = match unit.trim() {
        "" | "B" => 0,
        "K" | "KiB" => 10,
        "M" | "MiB" => 20,
        "G" | "GiB" => 30,
        other => return Err(format!("`{text}`: unknown unit `{other}` (KiB, MiB or GiB)")),
    };
    n.checked_mul(1 << shift)
        .filter(|&b| b > 0)
        .ok_or_else(|| format!("`{text}`: must be more than 0 and fit in memory"))
}

/// A config-file size: a number of bytes or a string [`parse_size`] reads.
fn size_opt<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<usize>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Size {
        Bytes(usize),
        Text(String),
    }
    match Option::<Size>::deserialize(d)? {
        None => Ok(None),
        Some(Size::Bytes(b)) => Ok(Some(b)),
        Some(Size::Text(t)) => parse_size(&t).map(Some).map_err(serde::de::Error::custom),
    }
}

/// Parses a config file's text; errors say which key is wrong and why.
pub fn parse_config(text: &str) -> Result<ServeConfig, String> {
    serde_norway::from_str(text).map_err(|e| e.to_string())
}
