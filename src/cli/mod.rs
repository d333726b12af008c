//! Command-line interface: subcommand definitions and dispatch. The only place that reads files.

mod ablation;
mod episodes;
mod eval;
mod experiment;
mod finetune;
mod fit;
mod loadgen;
mod map;
mod map_source;
mod package;
mod plan;
mod record;
mod request;
mod scenarios;
mod serve;
mod train;

use clap::{Parser, Subcommand};

/// Multi-robot coverage and exploration planning on waypoint graphs.
#[derive(Debug, Parser)]
#[command(name = "covplan", version, about, long_about = None)]
pub(crate) struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Build a waypoint graph from a map source and print its figures.
    Map(map::MapCmd),
    /// Run a controller on scenarios (from a file or generated) and report checked rewards.
    Eval(eval::EvalCmd),
    /// Solve the expert routing problem on each scenario and report checked coverage and solve time.
    Plan(plan::PlanCmd),
    /// Record expert demonstrations for imitation learning (resumable).
    Record(record::RecordCmd),
    /// Train a GNN policy by behaviour cloning on recorded demonstrations (resumable).
    Train(train::TrainCmd),
    /// Fine-tune a trained model with the simulator's reward (policy gradient; resumable).
    Finetune(finetune::FinetuneCmd),
    /// Package a finished training run as a model directory with its manifest (evaluated, hashed).
    Package(package::PackageCmd),
    /// Fit a model to one map in one command: record, train with DAgger, package, and compare with the
    /// baselines on held-out episodes (resumable).
    Fit(fit::FitCmd),
    /// Run a named experiment suite (resumable) and write its CSV, Markdown table and SVG plots.
    Experiment(experiment::ExperimentCmd),
    /// Measure every learned-policy variant of the ablation suite on the shared sets (resumable).
    Ablation(ablation::AblationCmd),
    /// Generate scenarios on a map and write them as JSON Lines.
    Scenarios(scenarios::ScenariosCmd),
    /// Load-test a running service's NextActions over gRPC: throughput, latency percentiles, errors.
    Loadgen(loadgen::LoadgenCmd),
    /// Run the planning service (gRPC and REST on one port) on the embedded models.
    Serve(serve::ServeCmd),
    /// Print a NextActions request body (JSON) for the start of a scenario.
    Request(request::RequestCmd),
    /// Check that a running service is ready (GET /readyz); for container health checks.
    Healthcheck(serve::HealthcheckCmd),
}

/// `--task`'s value parser: the task's one spelling.
pub(crate) fn parse_task(text: &str) -> Result<covplan::core::TaskKind, String> {
    covplan::core::TaskKind::parse(text).ok_or_else(|| format!("`{text}`: expected coverage or exploration"))
}

/// `--controller`'s value parser: the controller's one spelling.
pub(crate) fn parse_controller(text: &str) -> Result<covplan::control::ControllerKind, String> {
    use covplan::control::ControllerKind;
    ControllerKind::parse(text).ok_or_else(|| {
        let known: Vec<&str> = ControllerKind::ALL.iter().map(|k| k.name()).collect();
        format!("`{text}`: expected one of {}", known.join(", "))
    })
}

/// `--arch`'s value parser: the architecture's one spelling.
pub(crate) fn parse_architecture(text: &str) -> Result<covplan::gnn::Architecture, String> {
    covplan::gnn::Architecture::parse(text).ok_or_else(|| format!("`{text}`: expected linear or non-linear"))
}

/// Runs the parsed command.
pub(crate) fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Map(cmd) => map::run(cmd),
        Command::Eval(cmd) => eval::run(cmd),
        Command::Plan(cmd) => plan::run(cmd),
        Command::Record(cmd) => record::run(cmd),
        Command::Train(cmd) => train::run(cmd),
        Command::Finetune(cmd) => finetune::run(cmd),
        Command::Package(cmd) => package::run(cmd),
        Command::Fit(cmd) => fit::run(cmd),
        Command::Experiment(cmd) => experiment::run(cmd),
        Command::Ablation(cmd) => ablation::run(cmd),
        Command::Scenarios(cmd) => scenarios::run(cmd),
        Command::Serve(cmd) => serve::run(cmd),
        Command::Request(cmd) => request::run(cmd),
        Command::Healthcheck(cmd) => serve::healthcheck(cmd),
        Command::Loadgen(cmd) => loadgen::run(cmd),
    }
}
