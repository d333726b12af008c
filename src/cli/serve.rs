//! `covplan serve`: the planning service on one port (gRPC and REST), on the embedded default models;
//! and `covplan healthcheck`, the container's readiness probe.

use std::io::IsTerminal;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use covplan::service::config::{LogFormat, ServeConfig, parse_config, parse_size};
use covplan::service::{self, Limits, Planner, missions};

/// Options of `covplan serve`. Each is also read from a `COVPLAN_*` environment variable and from the
/// config file (`--config`, YAML, the same names with `_`): a flag beats the environment, which beats
/// the file, which beats the default.
#[derive(Debug, Args)]
pub(crate) struct ServeCmd {
    /// A YAML config file with any of the options below (e.g. `addr: 0.0.0.0:8080`).
    #[arg(long, env = "COVPLAN_CONFIG")]
    config: Option<PathBuf>,
    /// Address to listen on (gRPC and REST share it) [default: 127.0.0.1:8080].
    #[arg(long, env = "COVPLAN_ADDR")]
    addr: Option<SocketAddr>,
    /// Worker threads for inference (default: the number of cores).
    #[arg(long, env = "COVPLAN_WORKERS")]
    workers: Option<usize>,
    /// Plan jobs solving at once, each on its own thread [default: 1].
    #[arg(long, env = "COVPLAN_JOB_WORKERS")]
    job_workers: Option<usize>,
    /// The model that answers when a request names none [default: coverage-nl19].
    #[arg(long, env = "COVPLAN_DEFAULT_MODEL")]
    default_model: Option<String>,
    /// Requests computing or queued at once; more are refused at once (RESOURCE_EXHAUSTED / 429)
    /// [default: 256].
    #[arg(long, env = "COVPLAN_MAX_IN_FLIGHT")]
    max_in_flight: Option<usize>,
    /// Most waypoints in a snapshot [default: 100000].
    #[arg(long, env = "COVPLAN_MAX_WAYPOINTS")]
    max_waypoints: Option<usize>,
    /// Most robots in a snapshot [default: 10000].
    #[arg(long, env = "COVPLAN_MAX_ROBOTS")]
    max_robots: Option<usize>,
    /// Most edges in a snapshot [default: 400000].
    #[arg(long, env = "COVPLAN_MAX_EDGES")]
    max_edges: Option<usize>,
    /// Largest request body or gRPC message, in bytes [default: 33554432].
    #[arg(long, env = "COVPLAN_MAX_REQUEST_BYTES")]
    max_request_bytes: Option<usize>,
    /// Deadline of a request that sets none (grpc-timeout, X-Timeout-Ms), in seconds [default: 75].
    #[arg(long, env = "COVPLAN_REQUEST_TIMEOUT")]
    request_timeout: Option<f64>,
    /// Missions kept at once [default: 1000].
    #[arg(long, env = "COVPLAN_MAX_MISSIONS")]
    max_missions: Option<usize>,
    /// Memory all expert solves together may hold (PlanRoutes and running plan jobs), e.g. `4GiB`,
    /// `512MiB` or bytes; a solve that alone needs more is refused [default: 4GiB].
    #[arg(long, env = "COVPLAN_MAX_PLAN_MEMORY", value_parser = parse_size)]
    max_plan_memory: Option<usize>,
    /// Memory all stored missions together may hold (snapshots, visited sets, simulations) [default: 2GiB].
    #[arg(long, env = "COVPLAN_MAX_MISSION_MEMORY", value_parser = parse_size)]
    max_mission_memory: Option<usize>,
    /// Open connections at most; more are closed at once [default: 512].
    #[arg(long, env = "COVPLAN_MAX_CONNECTIONS")]
    max_connections: Option<usize>,
    /// A file holding the bearer token every request except health must send (`Authorization: Bearer`).
    #[arg(long, env = "COVPLAN_AUTH_TOKEN_FILE")]
    auth_token_file: Option<PathBuf>,
    /// Listen on a non-loopback address even though requests are not authenticated.
    #[arg(long, env = "COVPLAN_INSECURE")]
    insecure: bool,
    /// Also run a simulated demo mission, `demo`, on the built-in map (watch it with
    /// `curl -N localhost:8080/v1/missions/demo/events`).
    #[arg(long, env = "COVPLAN_DEMO")]
    demo: bool,
    /// Log format [default: text].
    #[arg(long, env = "COVPLAN_LOG_FORMAT", value_enum)]
    log_format: Option<LogFormat>,
}

fn read_config(path: &Path) -> anyhow::Result<ServeConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse_config(&text).map_err(|e| anyhow::anyhow!("{}: invalid config: {e}", path.display()))
}

fn read_token(path: &Path) -> anyhow::Result<String> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let token = text.trim().to_string();
    if token.len() < 16 || token.chars().any(|c| c.is_whitespace() || c.is_control()) {
        bail!("{}: the token must be at least 16 characters, without spaces", path.display());
    }
    Ok(token)
}

pub(crate) fn run(cmd: ServeCmd) -> anyhow::Result<()> {
    let file = match &cmd.config {
        Some(path) => read_config(path)?,
        None => ServeConfig::default(),
    };
    let log_format = cmd.log_format.or(file.log_format).unwrap_or(LogFormat::Text);
    let filter = tracing_subscriber::EnvFilter::try_from_env("COVPLAN_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    match log_format {
        LogFormat::Text => tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_writer(std::io::stderr)
            .with_ansi(std::io::stderr().is_terminal())
            .init(),
        LogFormat::Json => {
            tracing_subscriber::fmt().json().with_env_filter(filter).with_writer(std::io::stderr).init()
        }
    }
    let addr = cmd.addr.or(file.addr).unwrap_or_else(|| SocketAddr::from(([127, 0, 0, 1], 8080)));
    let token = match cmd.auth_token_file.as_deref().or(file.auth_token_file.as_deref()) {
        Some(path) => Some(read_token(path)?),
        None => None,
    };
    let insecure = cmd.insecure || file.insecure.unwrap_or(false);
    if !addr.ip().is_loopback() && token.is_none() && !insecure {
        bail!(
            "refusing to listen on {addr} without authentication; set --auth-token-file, or pass --insecure to \
             accept unauthenticated requests"
        );
    }
    let started = Instant::now();
    let defaults = Limits::default();
    let request_timeout = match cmd.request_timeout.or(file.request_timeout) {
        None => defaults.request_timeout,
        Some(s) if s.is_finite() && s > 0.0 && s <= 3600.0 => Duration::from_secs_f64(s),
        Some(s) => bail!("--request-timeout {s}: must be more than 0 and at most 3600 seconds"),
    };
    let limits = Limits {
        max_in_flight: cmd.max_in_flight.or(file.max_in_flight).unwrap_or(defaults.max_in_flight),
        max_waypoints: cmd.max_waypoints.or(file.max_waypoints).unwrap_or(defaults.max_waypoints),
        max_robots: cmd.max_robots.or(file.max_robots).unwrap_or(defaults.max_robots),
        max_edges: cmd.max_edges.or(file.max_edges).unwrap_or(defaults.max_edges),
        max_request_bytes: cmd
            .max_request_bytes
            .or(file.max_request_bytes)
            .unwrap_or(defaults.max_request_bytes),
        max_running_jobs: cmd.job_workers.or(file.job_workers).unwrap_or(defaults.max_running_jobs),
        max_missions: cmd.max_missions.or(file.max_missions).unwrap_or(defaults.max_missions),
        max_plan_memory: cmd.max_plan_memory.or(file.max_plan_memory).unwrap_or(defaults.max_plan_memory),
        max_mission_memory: cmd
            .max_mission_memory
            .or(file.max_mission_memory)
            .unwrap_or(defaults.max_mission_memory),
        request_timeout,
        ..defaults
    };
    let workers = cmd
        .workers
        .or(file.workers)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
    let default_connections = service::ConnectionLimits::default();
    let connections = service::ConnectionLimits {
        max_connections: cmd
            .max_connections
            .or(file.max_connections)
            .unwrap_or(default_connections.max_connections),
        ..default_connections
    };
    let default_model = cmd.default_model.or(file.default_model);
    let planner = Arc::new(Planner::new(default_model.as_deref(), workers, limits)?);
    let demo = cmd.demo || file.demo.unwrap_or(false);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("covplan-io")
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(async move {
        let listener =
            tokio::net::TcpListener::bind(addr).await.with_context(|| format!("cannot listen on {addr}"))?;
        if demo {
            planner.create_mission(missions::demo_spec(2.0)?)?;
        }
        let (models, default) = planner.models();
        tracing::info!(
            addr = %listener.local_addr()?,
            default_model = %models[default].name,
            workers,
            auth = token.is_some(),
            demo,
            ready_ms = started.elapsed().as_millis() as u64,
            "covplan serving gRPC and REST"
        );
        service::serve_with(listener, planner, token, connections, shutdown_signal())
            .await
            .context("server failed")?;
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
    tracing::info!("shutting down: cancelling plan jobs, finishing in-flight requests");
}

/// Options of `covplan healthcheck`.
#[derive(Debug, Args)]
pub(crate) struct HealthcheckCmd {
    /// The service's address [default: the address `covplan serve` listens on, from `COVPLAN_ADDR` or
    /// the `--config`/`COVPLAN_CONFIG` file, with an unspecified IP as loopback; else 127.0.0.1:8080].
    #[arg(long, env = "COVPLAN_HEALTHCHECK_ADDR")]
    addr: Option<SocketAddr>,
    /// The server's config file, for its address.
    #[arg(long, env = "COVPLAN_CONFIG")]
    config: Option<PathBuf>,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 3.0)]
    timeout: f64,
}

/// Probes `GET /readyz` with a plain HTTP/1.1 request (the runtime image has no curl); exits non-zero
/// unless the service answers 200.
pub(crate) fn healthcheck(cmd: HealthcheckCmd) -> anyhow::Result<()> {
    use std::io::{Read, Write};
    let addr = probe_addr(&cmd)?;
    let timeout = Duration::from_secs_f64(cmd.timeout.clamp(0.1, 60.0));
    let mut stream = std::net::TcpStream::connect_timeout(&addr, timeout)
        .with_context(|| format!("cannot connect to {addr}"))?;
    stream.set_read_timeout(Some(timeout))?;
    stream.set_write_timeout(Some(timeout))?;
    write!(stream, "GET /readyz HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n")?;
    let mut answer = String::new();
    stream.read_to_string(&mut answer).context("no answer from /readyz")?;
    let status = answer.lines().next().unwrap_or("");
    if status.split_whitespace().nth(1) != Some("200") {
        bail!("not ready: {status}");
    }
    println!("ready");
    Ok(())
}

/// Where the probe connects: the explicit address, else where the server was told to listen (its
/// environment, then its config file), with an unspecified IP (`0.0.0.0`, `::`) as the loopback.
fn probe_addr(cmd: &HealthcheckCmd) -> anyhow::Result<SocketAddr> {
    if let Some(addr) = cmd.addr {
        return Ok(addr);
    }
    let from_env = match std::env::var("COVPLAN_ADDR") {
        Ok(text) => Some(text.parse::<SocketAddr>().with_context(|| format!("COVPLAN_ADDR={text}"))?),
        Err(_) => None,
    };
    let from_file = match (&from_env, &cmd.config) {
        (None, Some(path)) => read_config(path)?.addr,
        _ => None,
    };
    let mut addr = from_env.or(from_file).unwrap_or_else(|| SocketAddr::from(([127, 0, 0, 1], 8080)));
    if addr.ip().is_unspecified() {
        addr.set_ip(if addr.is_ipv4() {
            std::net::Ipv4Addr::LOCALHOST.into()
        } else {
            std::net::Ipv6Addr::LOCALHOST.into()
        });
    }
    Ok(addr)
}
