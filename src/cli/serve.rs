//! `covplan serve`: the planning service on one port (gRPC and REST), on the embedded default models.

use std::io::IsTerminal;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use clap::{Args, ValueEnum};
use covplan::service::{self, Limits, Planner};

/// Log line format.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum LogFormat {
    Text,
    Json,
}

/// Options of `covplan serve` (each also read from a `COVPLAN_*` environment variable).
#[derive(Debug, Args)]
pub(crate) struct ServeCmd {
    /// Address to listen on (gRPC and REST share it).
    #[arg(long, env = "COVPLAN_ADDR", default_value = "127.0.0.1:8080")]
    addr: SocketAddr,
    /// Worker threads for inference and planning (default: the number of cores).
    #[arg(long, env = "COVPLAN_WORKERS")]
    workers: Option<usize>,
    /// The model that answers when a request names none.
    #[arg(long, env = "COVPLAN_DEFAULT_MODEL")]
    default_model: Option<String>,
    /// Requests computing or queued at once; more are refused at once (RESOURCE_EXHAUSTED / 429).
    #[arg(long, env = "COVPLAN_MAX_IN_FLIGHT", default_value_t = 256)]
    max_in_flight: usize,
    /// Most waypoints in a snapshot.
    #[arg(long, env = "COVPLAN_MAX_WAYPOINTS", default_value_t = 100_000)]
    max_waypoints: usize,
    /// Most robots in a snapshot.
    #[arg(long, env = "COVPLAN_MAX_ROBOTS", default_value_t = 10_000)]
    max_robots: usize,
    /// Listen on a non-loopback address even though requests are not authenticated.
    #[arg(long, env = "COVPLAN_INSECURE")]
    insecure: bool,
    /// Log format.
    #[arg(long, env = "COVPLAN_LOG_FORMAT", value_enum, default_value = "text")]
    log_format: LogFormat,
}

pub(crate) fn run(cmd: ServeCmd) -> anyhow::Result<()> {
    let filter = tracing_subscriber::EnvFilter::try_from_env("COVPLAN_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    match cmd.log_format {
        LogFormat::Text => tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_writer(std::io::stderr)
            .with_ansi(std::io::stderr().is_terminal())
            .init(),
        LogFormat::Json => {
            tracing_subscriber::fmt().json().with_env_filter(filter).with_writer(std::io::stderr).init()
        }
    }
    anyhow::ensure!(
        cmd.addr.ip().is_loopback() || cmd.insecure,
        "refusing to listen on {} without authentication; pass --insecure to accept that",
        cmd.addr
    );
    let started = Instant::now();
    let workers = cmd.workers.unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
    let limits = Limits {
        max_in_flight: cmd.max_in_flight,
        max_waypoints: cmd.max_waypoints,
        max_robots: cmd.max_robots,
        ..Limits::default()
    };
    let planner = Arc::new(Planner::new(cmd.default_model.as_deref(), workers, limits)?);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("covplan-io")
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(cmd.addr)
            .await
            .with_context(|| format!("cannot listen on {}", cmd.addr))?;
        let (models, default) = planner.models();
        tracing::info!(
            addr = %listener.local_addr()?,
            default_model = %models[default].name,
            workers,
            ready_ms = started.elapsed().as_millis() as u64,
            "covplan serving gRPC and REST"
        );
        service::serve(listener, planner, shutdown_signal()).await.context("server failed")?;
        tracing::info!("stopped");
        Ok(())
    })
}

/// Resolves on SIGTERM or Ctrl-C.
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {}
        () = term => {}
    }
    tracing::info!("shutting down: finishing in-flight requests");
}
