//! `covplan loadgen`: the project's own gRPC load generator for `NextActions`, printing throughput,
//! latency percentiles and errors.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use covplan::core::scenario::parse_scenarios;
use covplan::core::{Simulator, Task};
use covplan::service::SnapshotInput;
use covplan::service::grpc::pb;
use covplan::service::grpc::pb::planner_client::PlannerClient;

/// Options of `covplan loadgen`.
#[derive(Debug, Args)]
pub(crate) struct LoadgenCmd {
    /// The server; several, comma-separated (replicas sharing a store), take the requests in turn.
    #[arg(long, default_value = "http://127.0.0.1:8080", value_delimiter = ',')]
    target: Vec<String>,
    /// Driven missions to create (on the first target) and update: every request then carries the id of
    /// one of them (task `t` drives mission `t % N`), so each call also stores a mission step. 0: none.
    #[arg(long, default_value_t = 0)]
    drive: usize,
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
    /// The starvation benchmark: measure NextActions idle, then again while PlanRoutes calls (a 150 x 150
    /// grid, 200 robots, 15 s each), plan jobs and simulated missions (100 steps/s) keep their own pools
    /// saturated; prints both p99s and their ratio.
    #[arg(long)]
    saturate: bool,
    /// Send the snapshot in the columnar form (`waypoint_columns`, `edge_pairs`), the faster one to
    /// decode for large maps.
    #[arg(long)]
    columns: bool,
    /// Encode each task's request once and send its bytes on every call: measures the server and the
    /// transport without the client's protobuf encoding (which, for a 200 000-waypoint snapshot, costs
    /// prost about as much as the server's decoding).
    #[arg(long)]
    pre_encoded: bool,
    /// Simulated missions the starvation benchmark starts.
    #[arg(long, default_value_t = 40)]
    missions: usize,
}

/// Latencies of the answered calls, and the errors.
type Measured = (Vec<Duration>, u64);

/// Percentile `p` of sorted latencies, in ms.
fn percentile(sorted: &[Duration], p: f64) -> f64 {
    sorted
        .get(((sorted.len() as f64 * p).ceil() as usize).saturating_sub(1))
        .map_or(0.0, |d| d.as_secs_f64() * 1e3)
}

/// Resident memory of `pid` in KiB, from `/proc/PID/status`.
fn rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

fn snapshot_of(path: &PathBuf, columns: bool) -> anyhow::Result<pb::Snapshot> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let first = text.lines().next().unwrap_or_default();
    let scenario = parse_scenarios(first, &path.display().to_string())?.remove(0);
    let snapshot = Simulator::new(&scenario, Task::Coverage)?.snapshot();
    Ok(if columns {
        covplan::service::messages::columnar_pb(&SnapshotInput::from(&snapshot))
    } else {
        pb::Snapshot::from(&snapshot)
    })
}

pub(crate) fn run(cmd: LoadgenCmd) -> anyhow::Result<()> {
    let snapshot = snapshot_of(&cmd.scenarios, cmd.columns)?;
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
        let mut targets = Vec::new();
        for target in &cmd.target {
            let mut channels = Vec::new();
            for _ in 0..cmd.concurrency.div_ceil(8).max(1) {
                let channel = tonic::transport::Channel::from_shared(target.clone())?
                    .connect()
                    .await
                    .with_context(|| format!("cannot connect to {target}"))?;
                channels.push(channel);
            }
            targets.push(channels);
        }
        let channels = targets[0].clone();
        let mut missions = Vec::new();
        let mut creator = PlannerClient::new(channels[0].clone()).max_encoding_message_size(64 << 20);
        for m in 0..cmd.drive {
            let mission = pb::CreateMissionRequest {
                id: Some(format!("load-{m}-{}", std::process::id())),
                snapshot: Some(snapshot.clone()),
                ..Default::default()
            };
            let created = creator.create_mission(authed(&auth, mission)).await.context("creating a mission")?;
            missions.push(created.into_inner().id);
        }
        let request = pb::NextActionsRequest { snapshot: Some(snapshot.clone()), ..Default::default() };
        let load = |seconds: u64| {
            let pace = Pace { concurrency: cmd.concurrency, rate: cmd.rate, pre_encoded: cmd.pre_encoded };
            measure(&targets, &missions, &request, auth.clone(), pace, seconds)
        };
        if cmd.saturate {
            return saturated(&cmd, &channels, &snapshot, auth.clone(), load).await;
        }
        let deadline = Instant::now() + Duration::from_secs(cmd.seconds);
        let tasks = load(cmd.seconds);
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
        let (all, errors) = tasks.await?;
        for id in &missions {
            let _ = creator.delete_mission(authed(&auth, pb::GetMissionRequest { id: id.clone() })).await;
        }
        let elapsed = started.elapsed().as_secs_f64().max(cmd.seconds as f64);
        let pct = |p: f64| percentile(&all, p);
        println!(
            "{} requests in {:.1} s: {:.0} requests/s, p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms, {} errors ({} robots, {} waypoints, concurrency {}, {} targets, {} driven missions)",
            all.len(),
            elapsed,
            all.len() as f64 / elapsed,
            pct(0.5),
            pct(0.99),
            pct(1.0),
            errors,
            snapshot.robots.len(),
            snapshot.waypoints.len() + snapshot.waypoint_columns.as_ref().map_or(0, |c| c.ids.len()),
            cmd.concurrency,
            cmd.target.len(),
            missions.len()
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

/// How [`measure`] sends: tasks, the rate over all of them, and whether each task encodes its request once.
#[derive(Debug, Clone, Copy)]
struct Pace {
    concurrency: usize,
    rate: u64,
    pre_encoded: bool,
}

/// Sends bytes already encoded as a message, and decodes the answer with prost.
#[derive(Debug, Clone, Copy, Default)]
struct PreEncoded;

impl tonic::codec::Codec for PreEncoded {
    type Encode = prost::bytes::Bytes;
    type Decode = pb::NextActionsResponse;
    type Encoder = PreEncoded;
    type Decoder = tonic_prost::ProstDecoder<pb::NextActionsResponse>;

    fn encoder(&mut self) -> Self::Encoder {
        PreEncoded
    }

    fn decoder(&mut self) -> Self::Decoder {
        tonic_prost::ProstDecoder::default()
    }
}

impl tonic::codec::Encoder for PreEncoded {
    type Item = prost::bytes::Bytes;
    type Error = tonic::Status;

    fn encode(&mut self, item: Self::Item, buf: &mut tonic::codec::EncodeBuf<'_>) -> Result<(), Self::Error> {
        prost::bytes::BufMut::put_slice(buf, &item);
        Ok(())
    }
}

/// Starts `concurrency` tasks sending `request` for `seconds` (at `rate` per second over all, 0: as fast
/// as answers come), each task's calls going to the targets in turn and, with `missions`, updating
/// mission `t % missions.len()`; resolves to the sorted latencies and the error count.
fn measure(
    targets: &[Vec<tonic::transport::Channel>],
    missions: &[String],
    request: &pb::NextActionsRequest,
    auth: Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>,
    Pace { concurrency, rate, pre_encoded }: Pace,
    seconds: u64,
) -> tokio::task::JoinHandle<Measured> {
    let deadline = Instant::now() + Duration::from_secs(seconds);
    let per_task_gap = (rate > 0).then(|| Duration::from_secs_f64(concurrency as f64 / rate as f64));
    let mut tasks = Vec::new();
    for t in 0..concurrency.max(1) {
        let mut clients: Vec<_> = targets
            .iter()
            .map(|channels| {
                PlannerClient::new(channels[t % channels.len()].clone())
                    .max_decoding_message_size(64 << 20)
                    .max_encoding_message_size(64 << 20)
            })
            .collect();
        let mut request = request.clone();
        if !missions.is_empty() {
            request.mission_id = Some(missions[t % missions.len()].clone());
        }
        let auth = auth.clone();
        let encoded = pre_encoded.then(|| prost::bytes::Bytes::from(prost::Message::encode_to_vec(&request)));
        // Clients that send the encoded bytes, beside `clients` (none without --pre-encoded).
        let mut raw: Vec<_> = targets
            .iter()
            .filter(|_| pre_encoded)
            .map(|channels| {
                tonic::client::Grpc::new(channels[t % channels.len()].clone())
                    .max_decoding_message_size(64 << 20)
                    .max_encoding_message_size(64 << 20)
            })
            .collect();
        tasks.push(tokio::spawn(async move {
            let (mut latencies, mut errors) = (Vec::new(), 0u64);
            let mut next = Instant::now();
            let mut turn = t;
            while Instant::now() < deadline {
                turn += 1;
                let n = clients.len();
                let client = &mut clients[turn % n];
                if let Some(gap) = per_task_gap {
                    tokio::time::sleep_until(next.into()).await;
                    next += gap;
                }
                let started = Instant::now();
                let answer = match &encoded {
                    None => client.next_actions(authed(&auth, request.clone())).await.map(drop),
                    Some(bytes) => {
                        let grpc = &mut raw[turn % n];
                        match grpc.ready().await {
                            Err(e) => Err(tonic::Status::unavailable(e.to_string())),
                            Ok(()) => grpc
                                .unary(
                                    authed(&auth, bytes.clone()),
                                    tonic::codegen::http::uri::PathAndQuery::from_static(
                                        "/covplan.v1.Planner/NextActions",
                                    ),
                                    PreEncoded,
                                )
                                .await
                                .map(drop),
                        }
                    }
                };
                match answer {
                    Ok(()) => latencies.push(started.elapsed()),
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
    tokio::spawn(async move {
        let (mut all, mut errors) = (Vec::new(), 0u64);
        for task in tasks {
            if let Ok((l, e)) = task.await {
                all.extend(l);
                errors += e;
            }
        }
        all.sort();
        (all, errors)
    })
}

/// The starvation benchmark (see `--saturate`).
async fn saturated(
    cmd: &LoadgenCmd,
    channels: &[tonic::transport::Channel],
    snapshot: &pb::Snapshot,
    auth: Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>,
    load: impl Fn(u64) -> tokio::task::JoinHandle<Measured>,
) -> anyhow::Result<()> {
    let report = |phase: &str, (all, errors): &Measured| {
        println!(
            "{phase}: {} requests, p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms, {errors} errors",
            all.len(),
            percentile(all, 0.5),
            percentile(all, 0.99),
            percentile(all, 1.0)
        );
    };
    let idle = load(cmd.seconds).await?;
    report("idle", &idle);
    // Background work on every other pool, kept busy until the measurement ends.
    let stop = tokio_util::sync::CancellationToken::new();
    let mut background = Vec::new();
    let grid = pb::Snapshot::from(&covplan::core::Snapshot::lattice(150, 200)?);
    for seed in 0..2u64 {
        let mut client = PlannerClient::new(channels[0].clone()).max_encoding_message_size(64 << 20);
        let (grid, stop, auth) = (grid.clone(), stop.clone(), auth.clone());
        background.push(tokio::spawn(async move {
            let mut solves = 0u64;
            while !stop.is_cancelled() {
                let mut call = tonic::Request::new(pb::PlanRoutesRequest {
                    snapshot: Some(grid.clone()),
                    horizon: 49,
                    time_limit_ms: Some(15_000),
                    seed, ..Default::default()
                });
                if let Some(v) = &auth {
                    call.metadata_mut().insert("authorization", v.clone());
                }
                tokio::select! {
                    r = client.plan_routes(call) => {
                        if r.is_ok() { solves += 1 } else { tokio::time::sleep(Duration::from_millis(500)).await }
                    }
                    () = stop.cancelled() => break,
                }
            }
            solves
        }));
    }
    let mut client = PlannerClient::new(channels[0].clone()).max_encoding_message_size(64 << 20);
    let mut jobs = Vec::new();
    for seed in 0..2u64 {
        let job = pb::PlanRoutesRequest {
            snapshot: Some(grid.clone()),
            horizon: 49,
            time_limit_ms: Some(600_000),
            seed,
            ..Default::default()
        };
        jobs.push(
            client.create_plan_job(authed(&auth, job)).await.context("creating a plan job")?.into_inner().id,
        );
    }
    let mut ids = Vec::new();
    for m in 0..cmd.missions {
        let mission = pb::CreateMissionRequest {
            id: Some(format!("starve-{m}-{}", std::process::id())),
            snapshot: Some(snapshot.clone()),
            simulate: Some(pb::Simulate {
                tick_hz: 100.0,
                horizon: Some(10_000),
                speed: None,
                decision_hz: None,
            }),
            ..Default::default()
        };
        ids.push(
            client
                .create_mission(authed(&auth, mission))
                .await
                .context("creating a mission")?
                .into_inner()
                .id,
        );
    }
    let metrics_before = sim_steps(&cmd.target[0], &auth).await;
    // Let the pools fill before measuring.
    tokio::time::sleep(Duration::from_secs(2)).await;
    let t0 = Instant::now();
    let busy = load(cmd.seconds).await?;
    let steps = sim_steps(&cmd.target[0], &auth).await.zip(metrics_before).map(|(a, b)| a - b);
    report("plans, jobs and simulations saturating their pools", &busy);
    stop.cancel();
    for id in ids {
        let _ = client.delete_mission(authed(&auth, pb::GetMissionRequest { id })).await;
    }
    for id in jobs {
        let _ = client.cancel_plan_job(authed(&auth, pb::GetPlanJobRequest { id })).await;
    }
    let mut solves = 0;
    for b in background {
        solves += b.await.unwrap_or(0);
    }
    if let Some(steps) = steps {
        println!(
            "background: {solves} PlanRoutes answered, {} simulation steps/s over {} missions",
            (steps as f64 / (t0.elapsed().as_secs_f64() + 2.0)).round(),
            cmd.missions
        );
    }
    let ratio = percentile(&busy.0, 0.99) / percentile(&idle.0, 0.99).max(1e-9);
    println!("NextActions p99 under saturation / idle p99: {ratio:.2}x");
    Ok(())
}

/// The server's `covplan_simulation_steps_total`, from `/metrics` on the same port.
async fn sim_steps(
    target: &str,
    auth: &Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>,
) -> Option<u64> {
    let authority = target.trim_start_matches("http://").trim_end_matches('/');
    let mut stream = tokio::net::TcpStream::connect(authority).await.ok()?;
    let header = auth
        .as_ref()
        .and_then(|v| v.to_str().ok())
        .map(|v| format!("Authorization: {v}\r\n"))
        .unwrap_or_default();
    let ask = format!("GET /metrics HTTP/1.1\r\nHost: {authority}\r\n{header}Connection: close\r\n\r\n");
    tokio::io::AsyncWriteExt::write_all(&mut stream, ask.as_bytes()).await.ok()?;
    let mut body = String::new();
    tokio::io::AsyncReadExt::read_to_string(&mut stream, &mut body).await.ok()?;
    body.lines()
        .find_map(|l| l.strip_prefix("covplan_simulation_steps_total ")?.trim().parse::<f64>().ok())
        .map(|v| v as u64)
}

/// `message` as a request carrying the bearer token, if there is one.
fn authed<T>(
    auth: &Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>,
    message: T,
) -> tonic::Request<T> {
    let mut r = tonic::Request::new(message);
    if let Some(v) = auth {
        r.metadata_mut().insert("authorization", v.clone());
    }
    r
}
