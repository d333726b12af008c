//! `covplan loadgen`: the project's own gRPC load generator for `NextActions`, printing throughput,
//! latency percentiles and errors.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use covplan::core::scenario::parse_scenarios;
use covplan::core::{Simulator, Task};
use covplan::service::grpc::pb;
use covplan::service::grpc::pb::planner_client::PlannerClient;

/// Options of `covplan loadgen`.
#[derive(Debug, Args)]
pub(crate) struct LoadgenCmd {
    /// The server.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    target: String,
    /// Scenario file; the start of its first scenario is the snapshot sent.
    #[arg(long)]
    scenarios: PathBuf,
    /// Requests in flight at once (each on its own task, sharing one HTTP/2 connection per 8 tasks).
    #[arg(long, default_value_t = 16)]
    concurrency: usize,
    /// How long to send, in seconds.
    #[arg(long, default_value_t = 10)]
    seconds: u64,
    /// Target rate in requests per second over all tasks (0: as fast as answers come).
    #[arg(long, default_value_t = 0)]
    rate: u64,
    /// The server's process id (Linux): sample its resident memory every second and report it after the
    /// first minute and at the end, for soak tests.
    #[arg(long)]
    server_pid: Option<u32>,
    /// A file holding the server's bearer token (when it runs with --auth-token-file).
    #[arg(long, env = "COVPLAN_AUTH_TOKEN_FILE")]
    auth_token_file: Option<PathBuf>,
}

/// Resident memory of `pid` in KiB, from `/proc/PID/status`.
fn rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

fn snapshot_of(path: &PathBuf) -> anyhow::Result<pb::Snapshot> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let first = text.lines().next().unwrap_or_default();
    let scenario = parse_scenarios(first, &path.display().to_string())?.remove(0);
    Ok(pb::Snapshot::from(&Simulator::new(&scenario, Task::Coverage)?.snapshot()))
}

pub(crate) fn run(cmd: LoadgenCmd) -> anyhow::Result<()> {
    let snapshot = snapshot_of(&cmd.scenarios)?;
    let auth: Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>> = match &cmd.auth_token_file {
        None => None,
        Some(path) => {
            let token =
                std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            Some(
                format!("Bearer {}", token.trim())
                    .parse()
                    .context("the token is not a valid header value")?,
            )
        }
    };
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    runtime.block_on(async move {
        let mut channels = Vec::new();
        for _ in 0..cmd.concurrency.div_ceil(8).max(1) {
            let channel = tonic::transport::Channel::from_shared(cmd.target.clone())?
                .connect()
                .await
                .with_context(|| format!("cannot connect to {}", cmd.target))?;
            channels.push(channel);
        }
        let deadline = Instant::now() + Duration::from_secs(cmd.seconds);
        let per_task_gap = (cmd.rate > 0).then(|| Duration::from_secs_f64(cmd.concurrency as f64 / cmd.rate as f64));
        let mut tasks = Vec::new();
        for t in 0..cmd.concurrency.max(1) {
            let mut client = PlannerClient::new(channels[t % channels.len()].clone())
                .max_decoding_message_size(64 << 20)
                .max_encoding_message_size(64 << 20);
            let request = pb::NextActionsRequest { snapshot: Some(snapshot.clone()), ..Default::default() };
            let auth = auth.clone();
            tasks.push(tokio::spawn(async move {
                let (mut latencies, mut errors) = (Vec::new(), 0u64);
                let mut next = Instant::now();
                while Instant::now() < deadline {
                    if let Some(gap) = per_task_gap {
                        tokio::time::sleep_until(next.into()).await;
                        next += gap;
                    }
                    let started = Instant::now();
                    let mut call = tonic::Request::new(request.clone());
                    if let Some(value) = &auth {
                        call.metadata_mut().insert("authorization", value.clone());
                    }
                    match client.next_actions(call).await {
                        Ok(_) => latencies.push(started.elapsed()),
                        Err(status) => {
                            if errors == 0 {
                                eprintln!("first error: {status}");
                            }
                            errors += 1;
                        }
                    }
                }
                (latencies, errors)
            }));
        }
        let started = Instant::now();
        let sampler = cmd.server_pid.map(|pid| {
            tokio::spawn(async move {
                let mut samples = Vec::new();
                let mut ticks = tokio::time::interval(Duration::from_secs(1));
                while Instant::now() < deadline {
                    ticks.tick().await;
                    if let Some(kib) = rss_kib(pid) {
                        samples.push((started.elapsed().as_secs_f64(), kib));
                    }
                }
                samples
            })
        });
        let (mut all, mut errors) = (Vec::new(), 0u64);
        for task in tasks {
            let (l, e) = task.await?;
            all.extend(l);
            errors += e;
        }
        let elapsed = started.elapsed().as_secs_f64().max(cmd.seconds as f64);
        all.sort();
        let pct = |p: f64| {
            all.get(((all.len() as f64 * p).ceil() as usize).saturating_sub(1)).map_or(0.0, |d| d.as_secs_f64() * 1e3)
        };
        println!(
            "{} requests in {:.1} s: {:.0} requests/s, p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms, {} errors ({} robots, {} waypoints, concurrency {})",
            all.len(),
            elapsed,
            all.len() as f64 / elapsed,
            pct(0.5),
            pct(0.99),
            pct(1.0),
            errors,
            snapshot.robots.len(),
            snapshot.waypoints.len(),
            cmd.concurrency
        );
        if let Some(sampler) = sampler {
            let samples = sampler.await?;
            let at = |t: f64| samples.iter().find(|s| s.0 >= t).or(samples.last()).map(|s| s.1);
            let (Some(first_minute), Some(end)) = (at(60.0), samples.last().map(|s| s.1)) else {
                anyhow::bail!("could not read the resident memory of process {}", cmd.server_pid.unwrap_or(0));
            };
            let max = samples.iter().map(|s| s.1).max().unwrap_or(end);
            println!(
                "server resident memory: {:.1} MiB after the first minute, {:.1} MiB at the end ({:+.1} %), max {:.1} MiB, {} samples",
                first_minute as f64 / 1024.0,
                end as f64 / 1024.0,
                (end as f64 / first_minute as f64 - 1.0) * 100.0,
                max as f64 / 1024.0,
                samples.len()
            );
        }
        Ok(())
    })
}
