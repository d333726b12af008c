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
}

fn snapshot_of(path: &PathBuf) -> anyhow::Result<pb::Snapshot> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let first = text.lines().next().unwrap_or_default();
    let scenario = parse_scenarios(first, &path.display().to_string())?.remove(0);
    Ok(pb::Snapshot::from(&Simulator::new(&scenario, Task::Coverage)?.snapshot()))
}

pub(crate) fn run(cmd: LoadgenCmd) -> anyhow::Result<()> {
    let snapshot = snapshot_of(&cmd.scenarios)?;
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
            let request = pb::NextActionsRequest { snapshot: Some(snapshot.clone()), model: String::new() };
            tasks.push(tokio::spawn(async move {
                let (mut latencies, mut errors) = (Vec::new(), 0u64);
                let mut next = Instant::now();
                while Instant::now() < deadline {
                    if let Some(gap) = per_task_gap {
                        tokio::time::sleep_until(next.into()).await;
                        next += gap;
                    }
                    let started = Instant::now();
                    match client.next_actions(request.clone()).await {
                        Ok(_) => latencies.push(started.elapsed()),
                        Err(_) => errors += 1,
                    }
                }
                (latencies, errors)
            }));
        }
        let started = Instant::now();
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
        Ok(())
    })
}
