//! The service's settings, each defined once (name, type, default, meaning) in one table that the flags,
//! the environment, the YAML config file, `covplan serve --print-config` and [`Limits::default`] all
//! come from. Layers, later ones winning: the defaults, the config file, `COVPLAN_*` variables, flags.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use super::conn::{ConnectionLimits, SHUTDOWN_GRACE};
use super::limits::Limits;

/// Log line format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogFormat {
    /// Human-readable lines (plain when stderr is not a terminal).
    Text,
    /// One JSON object a line.
    Json,
}

/// A byte size: parsed from a number of bytes or one with a unit (`KiB`, `MiB`, `GiB`; also `K`, `M`,
/// `G`), shown with the largest unit that divides it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bytes(pub usize);

/// A value type of the settings table: read from text (a flag, a variable, a YAML scalar) and shown.
pub trait Setting: Sized {
    /// Reads the value; the error says what was expected.
    fn parse(text: &str) -> Result<Self, String>;
    /// The value as `parse` reads it back.
    fn show(&self) -> String;
}

impl Setting for usize {
    fn parse(text: &str) -> Result<Self, String> {
        text.trim().parse().map_err(|_| format!("`{text}`: expected a whole number"))
    }
    fn show(&self) -> String {
        self.to_string()
    }
}

impl Setting for u32 {
    fn parse(text: &str) -> Result<Self, String> {
        text.trim().parse().map_err(|_| format!("`{text}`: expected a whole number up to {}", u32::MAX))
    }
    fn show(&self) -> String {
        self.to_string()
    }
}

impl Setting for f64 {
    fn parse(text: &str) -> Result<Self, String> {
        text.trim()
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite() && *v > 0.0)
            .ok_or_else(|| format!("`{text}`: expected a positive number"))
    }
    fn show(&self) -> String {
        self.to_string()
    }
}

impl Setting for bool {
    fn parse(text: &str) -> Result<Self, String> {
        match text.trim() {
            "true" | "1" | "yes" | "on" => Ok(true),
            "false" | "0" | "no" | "off" => Ok(false),
            _ => Err(format!("`{text}`: expected true or false")),
        }
    }
    fn show(&self) -> String {
        self.to_string()
    }
}

impl Setting for SocketAddr {
    fn parse(text: &str) -> Result<Self, String> {
        text.trim().parse().map_err(|_| format!("`{text}`: expected an address such as 127.0.0.1:8080"))
    }
    fn show(&self) -> String {
        self.to_string()
    }
}

/// A duration in seconds (fractions allowed), at most a day.
impl Setting for Duration {
    fn parse(text: &str) -> Result<Self, String> {
        text.trim()
            .parse::<f64>()
            .ok()
            .filter(|s| s.is_finite() && *s > 0.0 && *s <= 86_400.0)
            .map(Duration::from_secs_f64)
            .ok_or_else(|| format!("`{text}`: expected seconds, more than 0 and at most 86400"))
    }
    fn show(&self) -> String {
        self.as_secs_f64().to_string()
    }
}

impl Setting for Bytes {
    fn parse(text: &str) -> Result<Self, String> {
        parse_size(text).map(Bytes)
    }
    fn show(&self) -> String {
        let n = self.0;
        for (shift, unit) in [(30, "GiB"), (20, "MiB"), (10, "KiB")] {
            if n >= 1 << shift && n.is_multiple_of(1 << shift) {
                return format!("{}{unit}", n >> shift);
            }
        }
        n.to_string()
    }
}

impl Setting for String {
    fn parse(text: &str) -> Result<Self, String> {
        Ok(text.trim().to_string())
    }
    fn show(&self) -> String {
        self.clone()
    }
}

/// Empty text is none.
impl Setting for Option<String> {
    fn parse(text: &str) -> Result<Self, String> {
        Ok((!text.trim().is_empty()).then(|| text.trim().to_string()))
    }
    fn show(&self) -> String {
        self.clone().unwrap_or_default()
    }
}

/// Empty text is none.
impl Setting for Option<PathBuf> {
    fn parse(text: &str) -> Result<Self, String> {
        Ok((!text.trim().is_empty()).then(|| PathBuf::from(text.trim())))
    }
    fn show(&self) -> String {
        self.as_ref().map(|p| p.display().to_string()).unwrap_or_default()
    }
}

impl Setting for LogFormat {
    fn parse(text: &str) -> Result<Self, String> {
        match text.trim() {
            "text" => Ok(Self::Text),
            "json" => Ok(Self::Json),
            _ => Err(format!("`{text}`: expected text or json")),
        }
    }
    fn show(&self) -> String {
        match self {
            Self::Text => "text".into(),
            Self::Json => "json".into(),
        }
    }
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

/// Where a setting's effective value came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Origin {
    /// Its default.
    Default,
    /// The config file.
    File(PathBuf),
    /// This environment variable.
    Env(String),
    /// A command-line flag.
    Flag,
}

/// One row of the settings table.
#[derive(Debug, Clone, Copy)]
pub struct SettingInfo {
    /// The config-file key (also the flag, with `-`, and the variable, upper case with `COVPLAN_`).
    pub name: &'static str,
    /// The flag, `--` and this.
    pub flag: &'static str,
    /// The default, as text.
    pub default: &'static str,
    /// What it means.
    pub help: &'static str,
    /// A switch: its flag takes no value.
    pub switch: bool,
}

impl SettingInfo {
    /// Its environment variable.
    pub fn env(&self) -> String {
        format!("COVPLAN_{}", self.name.to_ascii_uppercase())
    }
}

macro_rules! settings {
    ($( $(#[doc = $doc:literal])+ $name:ident ($flag:literal): $ty:ty = $default:literal $(, $switch:ident)?; )+) => {
        /// Every setting of `covplan serve`, effective values after all layers.
        #[derive(Debug, Clone)]
        pub struct Settings {
            $( $(#[doc = $doc])+ pub $name: $ty, )+
            origins: BTreeMap<&'static str, Origin>,
        }

        /// The settings table.
        pub const TABLE: &[SettingInfo] = &[
            $( SettingInfo {
                name: stringify!($name),
                flag: $flag,
                default: $default,
                help: concat!($($doc),+),
                switch: settings!(@switch $($switch)?),
            }, )+
        ];

        impl Settings {
            /// Every setting at its default.
            pub fn defaults() -> Self {
                Self {
                    // The table's defaults are literals checked by the tests; a bad one is a build bug.
                    $( $name: <$ty as Setting>::parse($default).unwrap_or_else(|e| panic!("default of {}: {e}", stringify!($name))), )+
                    origins: BTreeMap::new(),
                }
            }

            /// Sets `name` from `text`; false for a name the table lacks.
            fn assign(&mut self, name: &str, text: &str) -> Result<bool, String> {
                match name {
                    $( stringify!($name) => { self.$name = <$ty as Setting>::parse(text)?; Ok(true) } )+
                    _ => Ok(false),
                }
            }

            /// The effective value of `name`, as text.
            pub fn value(&self, name: &str) -> Option<String> {
                match name {
                    $( stringify!($name) => Some(Setting::show(&self.$name)), )+
                    _ => None,
                }
            }
        }
    };
    (@switch switch) => { true };
    (@switch) => { false };
}

settings! {
    /// Address to listen on (gRPC and REST share it).
    addr ("addr"): SocketAddr = "127.0.0.1:8080";
    /// Worker threads for inference (0: the number of cores).
    workers ("workers"): usize = "0";
    /// The model that answers when a request names none (empty: the coverage default).
    default_model ("default-model"): Option<String> = "";
    /// A model repository served beside the shipped models: `DIR/NAME/` (a `covplan package` directory)
    /// or `DIR/NAME/VERSION/`; read again on SIGHUP or a ReloadModels call.
    model_dir ("model-dir"): Option<PathBuf> = "";
    /// A directory of maps offered as sites (ListSites) beside the built-in city: each `NAME.yaml` (ROS
    /// map_server), `NAME.map` (MovingAI, 5 m cells), `NAME.npy` (occupancy grid) or `NAME.jsonl`
    /// (scenario set: its first scenario's graph) becomes site NAME; other files are skipped.
    site_dir ("site-dir"): Option<PathBuf> = "";
    /// A file holding the bearer token every request except health must send (`Authorization: Bearer`).
    auth_token_file ("auth-token-file"): Option<PathBuf> = "";
    /// Listen on a non-loopback address even though requests are not authenticated.
    insecure ("insecure"): bool = "false", switch;
    /// Also run a simulated demo mission, `demo`, on the built-in map.
    demo ("demo"): bool = "false", switch;
    /// Log format: text or json.
    log_format ("log-format"): LogFormat = "text";
    /// Where missions and plan jobs are kept: `sqlite` (covplan.db in the data directory), `sqlite:PATH`,
    /// `postgres://user:password@host:port/db`, or `memory` (nothing outlives the process).
    store ("store"): String = "sqlite";
    /// The data directory of the `sqlite` store (empty: $XDG_DATA_HOME/covplan, else
    /// ~/.local/share/covplan).
    data_dir ("data-dir"): Option<PathBuf> = "";
    /// A file holding the PostgreSQL password, so that the `store` URL need not carry it (a Docker or
    /// Kubernetes secret); trailing whitespace is ignored.
    store_password_file ("store-password-file"): Option<PathBuf> = "";
    /// With a shared (PostgreSQL) store: how long a replica's hold on a plan job or a simulated mission
    /// lasts without renewal, in seconds; another replica takes over what a dead one held after this.
    store_lease ("store-lease"): Duration = "10";
    /// Most waypoints in a snapshot.
    max_waypoints ("max-waypoints"): usize = "250000";
    /// Most robots in a snapshot.
    max_robots ("max-robots"): usize = "10000";
    /// Most edges in a snapshot.
    max_edges ("max-edges"): usize = "1000000";
    /// Largest request body or gRPC message (a gRPC message also at most what the three size limits allow).
    max_request_bytes ("max-request-bytes"): Bytes = "32MiB";
    /// Requests computing or queued at once; more are refused at once (RESOURCE_EXHAUSTED / 429).
    max_in_flight ("max-in-flight"): usize = "256";
    /// Deadline of a request that sets none (grpc-timeout, X-Timeout-Ms), in seconds.
    request_timeout ("request-timeout"): Duration = "75";
    /// Longest PlanRoutes solve a request may ask for, in seconds.
    max_plan_time ("max-plan-time"): Duration = "60";
    /// PlanRoutes solve time when a request gives none, in seconds.
    default_plan_time ("default-plan-time"): Duration = "2";
    /// Longest plan horizon, in moves.
    max_horizon ("max-horizon"): u32 = "10000";
    /// Threads solving PlanRoutes calls (at low priority).
    plan_workers ("plan-workers"): usize = "1";
    /// PlanRoutes calls solving or queued at once; more are refused at once.
    max_plans_in_flight ("max-plans-in-flight"): usize = "4";
    /// Memory all expert solves together may hold (PlanRoutes and running plan jobs), by estimate.
    max_plan_memory ("max-plan-memory"): Bytes = "4GiB";
    /// Plan jobs kept at once (queued, running, or finished and not yet expired).
    max_jobs ("max-jobs"): usize = "256";
    /// Plan jobs solving at once, each on its own thread (at low priority).
    job_workers ("job-workers"): usize = "1";
    /// Solve time of a plan job that gives none, in seconds.
    default_job_time ("default-job-time"): Duration = "10";
    /// Longest solve a plan job may ask for, in seconds.
    max_job_time ("max-job-time"): Duration = "600";
    /// How long a finished plan job stays readable, in seconds.
    job_ttl ("job-ttl"): Duration = "600";
    /// Missions kept at once.
    max_missions ("max-missions"): usize = "1000";
    /// A mission with no update for this long is removed, in seconds.
    mission_ttl ("mission-ttl"): Duration = "3600";
    /// Memory all stored missions together may hold (tracked sets, simulations), by estimate.
    max_mission_memory ("max-mission-memory"): Bytes = "2GiB";
    /// Most interest waypoints one mission tracks.
    max_mission_interest ("max-mission-interest"): usize = "100000";
    /// Fastest simulation tick rate, steps per second.
    max_tick_hz ("max-tick-hz"): f64 = "100";
    /// Longest simulated mission, in steps.
    max_sim_steps ("max-sim-steps"): u32 = "10000";
    /// Threads stepping simulated missions (at low priority).
    sim_workers ("sim-workers"): usize = "1";
    /// Memory all requests being decoded and served may hold for their bodies and snapshots, by estimate.
    max_decode_memory ("max-decode-memory"): Bytes = "1GiB";
    /// Most missions one ListMissions page holds.
    max_page_size ("max-page-size"): usize = "100";
    /// Open connections at most; more are closed at once.
    max_connections ("max-connections"): usize = "512";
    /// A new connection must send its first request within this, in seconds.
    header_timeout ("header-timeout"): Duration = "10";
    /// A connection with no bytes either way for this long is closed, in seconds.
    idle_timeout ("idle-timeout"): Duration = "120";
}

/// A YAML scalar as the text a flag would carry.
fn scalar_text(key: &str, value: &serde_norway::Value) -> Result<String, String> {
    match value {
        serde_norway::Value::String(s) => Ok(s.clone()),
        serde_norway::Value::Number(n) => Ok(n.to_string()),
        serde_norway::Value::Bool(b) => Ok(b.to_string()),
        _ => Err(format!("{key}: expected a single value (a string, number or boolean)")),
    }
}

impl Settings {
    /// Reads the layers over the defaults: the config file's text (`path` names it in errors and
    /// origins), then the environment (`env` looks a variable up), then the flags given (name and text).
    pub fn layered(
        file: Option<(&std::path::Path, &str)>,
        env: impl Fn(&str) -> Option<String>,
        flags: &[(&'static str, String)],
    ) -> Result<Self, String> {
        let mut s = Self::defaults();
        if let Some((path, text)) = file {
            let pairs = parse_file(text).map_err(|e| format!("{}: {e}", path.display()))?;
            for (key, value) in pairs {
                s.set(&key, &value, Origin::File(path.to_path_buf()))
                    .map_err(|e| format!("{}: {e}", path.display()))?;
            }
        }
        for info in TABLE {
            let var = info.env();
            if let Some(text) = env(&var).filter(|t| !t.is_empty()) {
                s.set(info.name, &text, Origin::Env(var.clone())).map_err(|e| format!("{var}: {e}"))?;
            }
        }
        for (name, text) in flags {
            let flag = TABLE.iter().find(|i| i.name == *name).map_or(*name, |i| i.flag);
            s.set(name, text, Origin::Flag).map_err(|e| format!("--{flag}: {e}"))?;
        }
        Ok(s)
    }

    fn set(&mut self, name: &str, text: &str, origin: Origin) -> Result<(), String> {
        match self.assign(name, text) {
            Ok(true) => {
                let key = TABLE.iter().find(|i| i.name == name).map_or("", |i| i.name);
                self.origins.insert(key, origin);
                Ok(())
            }
            Ok(false) => Err(format!("unknown setting `{name}`")),
            Err(e) => Err(format!("{name}: {e}")),
        }
    }

    /// Where `name`'s value came from.
    pub fn origin(&self, name: &str) -> Origin {
        self.origins.get(name).cloned().unwrap_or(Origin::Default)
    }

    /// Every setting with its effective value and origin, as a YAML config file (origins as comments).
    pub fn describe(&self) -> String {
        let mut out = String::new();
        for info in TABLE {
            let value = self.value(info.name).unwrap_or_default();
            let origin = match self.origin(info.name) {
                Origin::Default => "default".to_string(),
                Origin::File(path) => format!("file {}", path.display()),
                Origin::Env(var) => format!("env {var}"),
                Origin::Flag => format!("flag --{}", info.flag),
            };
            let shown = if value.is_empty() { "\"\"".to_string() } else { value };
            let _ = writeln!(out, "{}: {shown}  # {origin}", info.name);
        }
        out
    }

    /// The service's limits.
    pub fn limits(&self) -> Limits {
        Limits {
            max_waypoints: self.max_waypoints,
            max_robots: self.max_robots,
            max_edges: self.max_edges,
            max_request_bytes: self.max_request_bytes.0,
            max_in_flight: self.max_in_flight,
            max_plan_time: self.max_plan_time,
            default_plan_time: self.default_plan_time,
            max_horizon: self.max_horizon,
            max_jobs: self.max_jobs,
            max_running_jobs: self.job_workers,
            default_job_time: self.default_job_time,
            max_job_time: self.max_job_time,
            job_ttl: self.job_ttl,
            max_missions: self.max_missions,
            mission_ttl: self.mission_ttl,
            max_tick_hz: self.max_tick_hz,
            max_sim_steps: self.max_sim_steps,
            request_timeout: self.request_timeout,
            max_plan_memory: self.max_plan_memory.0,
            max_mission_memory: self.max_mission_memory.0,
            max_mission_interest: self.max_mission_interest,
            max_decode_memory: self.max_decode_memory.0,
            max_page_size: self.max_page_size,
            plan_workers: self.plan_workers,
            max_plans_in_flight: self.max_plans_in_flight,
            sim_workers: self.sim_workers,
        }
    }

    /// The accept loop's limits.
    pub fn connection_limits(&self) -> ConnectionLimits {
        ConnectionLimits {
            max_connections: self.max_connections,
            header_timeout: self.header_timeout,
            idle_timeout: self.idle_timeout,
            drain_delay: Duration::from_millis(1000),
            grace: SHUTDOWN_GRACE,
        }
    }
}

/// The defaults of the settings table.
impl Default for ConnectionLimits {
    fn default() -> Self {
        Settings::defaults().connection_limits()
    }
}

/// The defaults of the settings table.
impl Default for Limits {
    fn default() -> Self {
        Settings::defaults().limits()
    }
}

/// A config file's keys and values as text, in file order; errors name the key.
pub fn parse_file(text: &str) -> Result<Vec<(String, String)>, String> {
    if text.trim().is_empty() {
        return Ok(Vec::new());
    }
    let map: BTreeMap<String, serde_norway::Value> =
        serde_norway::from_str(text).map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    for (key, value) in map {
        if !TABLE.iter().any(|i| i.name == key) {
            return Err(format!("unknown setting `{}`", super::error::bounded(&key, 64)));
        }
        out.push((key.clone(), scalar_text(&key, &value)?));
    }
    Ok(out)
}

/// Parses a config file's text and applies it over the defaults, as `covplan serve --config` does: for
/// the fuzz target of the config decoder.
pub fn parse_config(text: &str) -> Result<Settings, String> {
    Settings::layered(Some((std::path::Path::new("config"), text)), |_| None, &[])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_default_parses_and_shows_as_it_reads() {
        let s = Settings::defaults();
        for info in TABLE {
            let shown = s.value(info.name).unwrap();
            let mut again = Settings::defaults();
            again.assign(info.name, &shown).unwrap();
            assert_eq!(again.value(info.name).unwrap(), shown, "{}", info.name);
            assert_eq!(s.origin(info.name), Origin::Default);
            assert!(info.flag.replace('-', "_") == info.name, "{}: flag {}", info.name, info.flag);
        }
        let limits = Limits::default();
        assert_eq!((limits.max_waypoints, limits.max_plan_memory), (250_000, 4 << 30));
        assert_eq!(limits.request_timeout, Duration::from_secs(75));
    }

    #[test]
    fn later_layers_win_and_say_where_they_came_from() {
        let file = "max_robots: 5\nmax_edges: 7\nmax_plan_memory: 512MiB\ninsecure: true\n";
        let env = |var: &str| (var == "COVPLAN_MAX_ROBOTS").then(|| "6".to_string());
        let s = Settings::layered(
            Some((std::path::Path::new("c.yaml"), file)),
            env,
            &[("max_edges", "8".into())],
        )
        .unwrap();
        assert_eq!(
            (s.max_robots, s.max_edges, s.max_plan_memory, s.insecure),
            (6, 8, Bytes(512 << 20), true)
        );
        assert_eq!(s.origin("max_robots"), Origin::Env("COVPLAN_MAX_ROBOTS".into()));
        assert_eq!(s.origin("max_edges"), Origin::Flag);
        assert_eq!(s.origin("max_plan_memory"), Origin::File("c.yaml".into()));
        let described = s.describe();
        assert!(described.contains("max_robots: 6  # env COVPLAN_MAX_ROBOTS"), "{described}");
        assert!(described.contains("max_plan_memory: 512MiB  # file c.yaml"), "{described}");
        // The description is itself a config file that gives the same values.
        let again = parse_config(&described).unwrap();
        assert_eq!(again.describe().lines().count(), TABLE.len());
        assert_eq!(again.max_edges, 8);
    }

    #[test]
    fn bad_settings_name_the_setting_and_the_layer() {
        let err = parse_config("max_robotz: 5\n").unwrap_err();
        assert!(err.contains("max_robotz"), "{err}");
        let err = parse_config("max_robots: many\n").unwrap_err();
        assert!(err.contains("max_robots") && err.contains("many"), "{err}");
        let err = parse_config("max_robots: [1]\n").unwrap_err();
        assert!(err.contains("max_robots"), "{err}");
        let env = |var: &str| (var == "COVPLAN_REQUEST_TIMEOUT").then(|| "-1".to_string());
        let err = Settings::layered(None, env, &[]).unwrap_err();
        assert!(err.starts_with("COVPLAN_REQUEST_TIMEOUT"), "{err}");
        let err = Settings::layered(None, |_| None, &[("max_plan_memory", "3 parsecs".into())]).unwrap_err();
        assert!(err.starts_with("--max-plan-memory"), "{err}");
    }
}
