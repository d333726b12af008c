//! `covplan serve`: the planning service on one port (gRPC and REST), on the embedded default models;
//! and `covplan healthcheck`, the container's readiness probe.

use std::io::IsTerminal;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use covplan::service::settings::{LogFormat, Settings, TABLE};
use covplan::service::{self, Planner, store};

use super::map_source::MapArgs;

/// Options of `covplan serve`: the config file, `--print-config`, and one flag per setting of the
/// service's settings table (`covplan::service::settings`), each also read from `COVPLAN_<NAME>` and from
/// the config file (YAML, the same names with `_`): a flag beats the environment, which beats the file,
/// which beats the default.
#[derive(Debug, Args)]
pub(crate) struct ServeCmd {
    /// A YAML config file with any of the settings below (e.g. `addr: 0.0.0.0:8080`).
    #[arg(long, env = "COVPLAN_CONFIG")]
    config: Option<PathBuf>,
    /// Print every setting's effective value and where it came from (as a config file), then exit.
    #[arg(long)]
    print_config: bool,
    #[command(flatten)]
    settings: SettingFlags,
}

/// The settings given as flags, by setting name.
#[derive(Debug, Clone, Default)]
pub(crate) struct SettingFlags(Vec<(&'static str, String)>);

impl clap::FromArgMatches for SettingFlags {
    fn from_arg_matches(matches: &clap::ArgMatches) -> Result<Self, clap::Error> {
        let mut flags = Self::default();
        flags.update_from_arg_matches(matches)?;
        Ok(flags)
    }

    fn update_from_arg_matches(&mut self, matches: &clap::ArgMatches) -> Result<(), clap::Error> {
        for info in TABLE {
            if let Some(text) = matches.get_one::<String>(info.name) {
                self.0.push((info.name, text.clone()));
            }
        }
        Ok(())
    }
}

impl clap::Args for SettingFlags {
    fn augment_args(cmd: clap::Command) -> clap::Command {
        TABLE.iter().fold(cmd, |cmd, info| {
            let shown = if info.default.is_empty() { "none" } else { info.default };
            let help = format!("{} [default: {shown}] [env: {}]", info.help, info.env());
            let mut arg = clap::Arg::new(info.name).long(info.flag).help(help);
            arg = if info.switch {
                arg.num_args(0..=1).default_missing_value("true").value_name("BOOL")
            } else {
                arg.num_args(1).value_name("VALUE")
            };
            cmd.arg(arg)
        })
    }

    fn augment_args_for_update(cmd: clap::Command) -> clap::Command {
        Self::augment_args(cmd)
    }
}

/// The settings from every layer: the config file, the environment, the flags.
fn settings_of(config: Option<&Path>, flags: &SettingFlags) -> anyhow::Result<Settings> {
    let text = match config {
        Some(path) => {
            Some(std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?)
        }
        None => None,
    };
    let file = config.zip(text.as_deref());
    Settings::layered(file, |var| std::env::var(var).ok(), &flags.0)
        .map_err(|e| anyhow::anyhow!("invalid setting: {e}"))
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
    let settings = settings_of(cmd.config.as_deref(), &cmd.settings)?;
    if cmd.print_config {
        print!("{}", settings.describe());
        return Ok(());
    }
    let filter = tracing_subscriber::EnvFilter::try_from_env("COVPLAN_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    match settings.log_format {
        LogFormat::Text => tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_writer(std::io::stderr)
            .with_ansi(std::io::stderr().is_terminal())
            .init(),
        LogFormat::Json => {
            tracing_subscriber::fmt().json().with_env_filter(filter).with_writer(std::io::stderr).init()
        }
    }
    let addr = settings.addr;
    let token = match settings.auth_token_file.as_deref() {
        Some(path) => Some(read_token(path)?),
        None => None,
    };
    if !addr.ip().is_loopback() && token.is_none() && !settings.insecure {
        bail!(
            "refusing to listen on {addr} without authentication; set --auth-token-file, or pass --insecure to \
             accept unauthenticated requests"
        );
    }
    let started = Instant::now();
    let workers = match settings.workers {
        0 => std::thread::available_parallelism().map_or(2, |n| n.get()),
        n => n,
    };
    let connections = settings.connection_limits();
    let data_dir = settings.data_dir.clone().unwrap_or_else(store::default_data_dir);
    let password = match &settings.store_password_file {
        None => None,
        Some(path) => Some(
            std::fs::read_to_string(path)
                .with_context(|| {
                    format!("invalid setting store_password_file: cannot read {}", path.display())
                })?
                .trim_end()
                .to_string(),
        ),
    };
    let store = service::open_store(&settings.store, &data_dir, settings.store_lease, password.as_deref())
        .context("invalid setting store")?;
    let store_name = store.describe();
    let mut planner = Planner::with_store(
        settings.default_model.as_deref(),
        settings.model_dir.clone(),
        workers,
        settings.limits(),
        store,
    )?;
    if let Some(dir) = &settings.site_dir {
        load_sites(&mut planner, dir).context("invalid setting site_dir")?;
    }
    let planner = Arc::new(planner);
    let demo = settings.demo;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("covplan-io")
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(async move {
        let listener =
            tokio::net::TcpListener::bind(addr).await.with_context(|| format!("cannot listen on {addr}"))?;
        let (missions_back, jobs_back) = planner.restore().await?;
        // The demo mission comes back from a durable store like any other.
        if demo && planner.get_mission("demo").await.is_err() {
            // Replicas sharing a store start together: the first one's demo is everyone's.
            match planner.create_mission(planner.demo_spec(2.0)?, planner.deadline(None)).await {
                Ok(_) | Err(service::ServiceError::AlreadyExists(_)) => {}
                Err(e) => return Err(e.into()),
            }
        }
        tokio::spawn(planner.clone().run_shared());
        let models = planner.models();
        #[cfg(unix)]
        tokio::spawn(reload_on_hangup(planner.clone()));
        tracing::info!(
            addr = %listener.local_addr()?,
            default_model = %models.models[models.default].name,
            models = models.models.len(),
            workers,
            auth = token.is_some(),
            demo,
            store = %store_name,
            restored_missions = missions_back,
            restored_jobs = jobs_back,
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

/// Reloads the model repository on every SIGHUP (as Triton and most daemons do), logging the outcome.
#[cfg(unix)]
async fn reload_on_hangup(planner: Arc<Planner>) {
    let Ok(mut hangups) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()) else {
        return;
    };
    while hangups.recv().await.is_some() {
        match planner.reload_models().await {
            Ok(set) => {
                tracing::info!(models = set.models.len(), load_errors = set.errors.len(), "models reloaded")
            }
            Err(e) => tracing::error!(error = %e, "models not reloaded"),
        }
    }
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
        (None, Some(path)) => Some(settings_of(Some(path), &SettingFlags::default())?.addr),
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

/// Offers every map of `dir` as a site named by its file stem (see the `site_dir` setting).
fn load_sites(planner: &mut Planner, dir: &Path) -> anyhow::Result<()> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read {}", dir.display()))?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| {
            let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
            p.is_file() && ["yaml", "yml", "map", "npy", "jsonl"].contains(&ext.as_str())
        })
        .collect();
    // Sorted, so that every replica reading the same directory offers the same sites.
    paths.sort();
    for path in paths {
        let name = path.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_string();
        let map = MapArgs::file(&path).load().with_context(|| format!("site {name}"))?;
        planner
            .add_site(&name, &map.label, &map.graph)
            .with_context(|| format!("site {name} ({})", path.display()))?;
        tracing::info!(site = %name, waypoints = map.graph.len(), "site loaded");
    }
    Ok(())
}
