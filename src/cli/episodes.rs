//! Episode options shared by the subcommands that run episodes: where scenarios come from and which task.

use std::path::PathBuf;

use clap::Args;
use covplan::core::Scenario;
use covplan::core::TaskKind;
use covplan::core::continuous::TimeOptions;
use covplan::core::map::WindowOptions;
use covplan::core::rng::derive_seed;
use covplan::core::sim::{DEFAULT_SENSING_RADIUS, Task};
use covplan::core::sim::{EpisodeOptions, generate_scenario};
use covplan::eval::Time;

use super::map_source::{LoadedMap, MapArgs, load_scenarios};

/// How episodes advance in time.
#[derive(Debug, Clone, Args)]
pub(crate) struct TimeArgs {
    /// `discrete`: lock-step moves for the scenario's horizon (the paper's simulator); `continuous`:
    /// robots cross edges at --speed, decide when they arrive in a loop at --decision-hz, for --duration
    /// seconds (reward: interest waypoints reached within it).
    #[arg(long, default_value = "discrete", value_parser = ["discrete", "continuous"])]
    pub(crate) time: String,
    /// Continuous time: every robot's speed along an edge, m/s [default: 1].
    #[arg(long)]
    pub(crate) speed: Option<f64>,
    /// Continuous time: the episode's length in seconds [default: 400].
    #[arg(long)]
    pub(crate) duration: Option<f64>,
    /// Continuous time: decisions per second [default: 10].
    #[arg(long)]
    pub(crate) decision_hz: Option<f64>,
}

impl TimeArgs {
    /// The time mode; the continuous options are checked here, and are an error in discrete time.
    pub(crate) fn time(&self) -> anyhow::Result<Time> {
        let given =
            [("--speed", self.speed), ("--duration", self.duration), ("--decision-hz", self.decision_hz)];
        if self.time == "discrete" {
            if let Some((flag, _)) = given.iter().find(|(_, v)| v.is_some()) {
                anyhow::bail!("{flag} applies to --time continuous only");
            }
            return Ok(Time::Discrete);
        }
        let options = TimeOptions {
            speed: self.speed.unwrap_or(1.0),
            duration: self.duration.unwrap_or(400.0),
            decision_hz: self.decision_hz.unwrap_or(10.0),
        };
        options.validate().map_err(|e| anyhow::anyhow!("--time continuous: {e}"))?;
        Ok(Time::Continuous(options))
    }
}

/// How generated episodes are laid out (defaults: the paper's).
#[derive(Debug, Clone, Args)]
pub(crate) struct EpisodeArgs {
    /// Number of episodes to generate.
    #[arg(long, default_value_t = 100)]
    pub(crate) episodes: usize,
    /// Seed of the episode set; episode i uses a seed derived from it and i.
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// Team size.
    #[arg(long, default_value_t = 4)]
    pub(crate) robots: usize,
    /// Moves per robot.
    #[arg(long, default_value_t = 49)]
    pub(crate) horizon: u32,
    /// Fraction of waypoints that need a visit.
    #[arg(long, default_value_t = 0.5)]
    pub(crate) interest_fraction: f64,
    /// Draw each episode on a random window 1/DIVISOR of the map wide (the paper uses 3), keeping its
    /// largest component of at least --min-waypoints waypoints.
    #[arg(long)]
    pub(crate) window: Option<f64>,
    /// Smallest window graph accepted.
    #[arg(long, default_value_t = 200)]
    pub(crate) min_waypoints: usize,
    /// Place robots anywhere instead of in a breadth-first ball of 5 x robots waypoints.
    #[arg(long)]
    pub(crate) spread_starts: bool,
}

impl EpisodeArgs {
    /// Generates the episodes on `map`.
    pub(crate) fn generate(&self, map: &LoadedMap) -> anyhow::Result<Vec<Scenario>> {
        let options = EpisodeOptions {
            robots: self.robots,
            interest_fraction: self.interest_fraction,
            horizon: self.horizon,
            nearby_starts: !self.spread_starts,
            window: self.window.map(|divisor| WindowOptions {
                divisor,
                min_waypoints: self.min_waypoints,
                ..WindowOptions::default()
            }),
            ..EpisodeOptions::default()
        };
        (0..self.episodes)
            .map(|i| {
                let name = format!("gen-{}-{i:03}", self.seed);
                let source = format!("{} seed={} episode={i}", map.label, self.seed);
                Ok(generate_scenario(&map.graph, &options, derive_seed(self.seed, i as u64), name, source)?)
            })
            .collect()
    }
}

/// Scenarios from a file, or generated on a map.
#[derive(Debug, Clone, Args)]
pub(crate) struct ScenarioSource {
    /// Scenario file (JSON Lines). Without it, episodes are generated on the map given by --source. Each
    /// scenario carries its own team, horizon and interest waypoints, so the generation options are an
    /// error beside it (instead of being silently ignored).
    #[arg(
        long,
        conflicts_with_all = [
            "episodes", "seed", "robots", "horizon", "interest_fraction", "window", "min_waypoints", "spread_starts",
        ]
    )]
    pub(crate) scenarios: Option<PathBuf>,
    #[command(flatten)]
    pub(crate) map: MapArgs,
    #[command(flatten)]
    pub(crate) episodes: EpisodeArgs,
}

impl ScenarioSource {
    /// Reads or generates the scenarios.
    pub(crate) fn load(&self) -> anyhow::Result<Vec<Scenario>> {
        match &self.scenarios {
            Some(path) => load_scenarios(path),
            None => self.episodes.generate(&self.map.load()?),
        }
    }
}

/// The task and its parameters.
#[derive(Debug, Clone, Args)]
pub(crate) struct TaskArgs {
    /// Task to run: coverage or exploration.
    #[arg(long, default_value = "coverage", value_parser = super::parse_task)]
    pub(crate) task: TaskKind,
    /// Exploration sensing radius in metres.
    #[arg(long, default_value_t = DEFAULT_SENSING_RADIUS)]
    pub(crate) sensing_radius: f64,
}

impl TaskArgs {
    /// The task the flags describe.
    pub(crate) fn task(&self) -> Task {
        match self.task {
            TaskKind::Coverage => Task::Coverage,
            TaskKind::Exploration => Task::Exploration { sensing_radius: self.sensing_radius },
        }
    }
}
