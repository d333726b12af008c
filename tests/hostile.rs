//! The service against a hostile or careless client: requests within every documented limit that used
//! to exhaust memory, messages that inflate before they are checked, unbounded metric labels, lists,
//! mission growth and job storage, starved workers, silent connections, shutdown mid-solve, and the
//! protocol details standard tools depend on (JSON error bodies for every status, proto3 JSON, gRPC codes,
//! bounded error messages, bearer case, unguessable ids, reflection v1alpha, request ids).

use std::io::{Read, Write};
use std::time::{Duration, Instant};

use covplan::service::grpc::pb;
use covplan::service::{ConnectionLimits, Limits};
use serde_json::{Value, json};
use tonic::Code;
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};

mod common;

use common::server::{grpc, json_snapshot, pb_snapshot, request, start, start_full, start_with, sub_map};

/// A `side x side` lattice, every waypoint of interest, one robot in a corner.
fn grid(side: u64) -> pb::Snapshot {
    pb::Snapshot::from(&covplan::core::Snapshot::lattice(side, 1).unwrap())
}

/// Sends raw bytes as a gRPC message, for messages no generated client would write.
#[derive(Debug, Clone, Copy, Default)]
struct RawCodec;

impl Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawCodec;
    type Decoder = RawCodec;

    fn encoder(&mut self) -> RawCodec {
        RawCodec
    }

    fn decoder(&mut self) -> RawCodec {
        RawCodec
    }
}

impl Encoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;

    fn encode(&mut self, item: Vec<u8>, buf: &mut EncodeBuf<'_>) -> Result<(), tonic::Status> {
        bytes::BufMut::put_slice(buf, &item);
        Ok(())
    }
}

impl Decoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<Vec<u8>>, tonic::Status> {
        use bytes::Buf;
        let out = buf.chunk().to_vec();
        buf.advance(out.len());
        Ok(Some(out))
    }
}

async fn raw_call(addr: std::net::SocketAddr, method: &'static str, message: Vec<u8>) -> tonic::Status {
    let channel =
        tonic::transport::Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
    let mut client = tonic::client::Grpc::new(channel);
    client.ready().await.unwrap();
    let path = tonic::codegen::http::uri::PathAndQuery::from_static(method);
    client.unary(tonic::Request::new(message), path, RawCodec).await.unwrap_err()
}

/// A length-delimited protobuf field.
fn len_field(field: u8, payload: &[u8]) -> Vec<u8> {
    let mut out = vec![(field << 3) | 2];
    let mut n = payload.len();
    loop {
        let b = (n & 0x7f) as u8;
        n >>= 7;
        if n == 0 {
            out.push(b);
            break;
        }
        out.push(b | 0x80);
    }
    out.extend_from_slice(payload);
    out
}

/// Waits until `n` PlanRoutes calls are in flight on the server.
async fn wait_for_plans(planner: &covplan::service::Planner, n: usize) {
    let started = Instant::now();
    while planner.plans_in_flight() < n {
        assert!(started.elapsed() < Duration::from_secs(30), "{n} solves never started");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

async fn ready(addr: std::net::SocketAddr) -> u16 {
    reqwest::get(format!("http://{addr}/readyz")).await.unwrap().status().as_u16()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_plan_too_large_for_the_memory_budget_is_refused_and_the_server_stays_ready() {
    let server = start(Limits::default()).await;
    let mut client = grpc(server.addr).await;
    // 99 856 waypoints, all of interest: within every size limit, but its hop tables would take ~40 GB.
    let huge = grid(316);
    let status = client
        .plan_routes(pb::PlanRoutesRequest {
            snapshot: Some(huge.clone()),
            horizon: 10_000,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument, "{}", status.message());
    assert!(status.message().contains("max_plan_memory"), "{}", status.message());
    let status = client
        .create_plan_job(pb::PlanRoutesRequest {
            snapshot: Some(huge),
            horizon: 10_000,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert_eq!(ready(server.addr).await, 200);
    assert_eq!(server.planner.active_jobs(), 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_solves_share_one_plan_memory_budget() {
    let long = pb_snapshot(&common::bench_scenarios("arl-explorefull-100r", 1).remove(0));
    let domain = covplan::service::SnapshotInput::from(
        &covplan::core::Simulator::new(
            &common::bench_scenarios("arl-explorefull-100r", 1).remove(0),
            covplan::core::Task::Coverage,
        )
        .unwrap()
        .snapshot(),
    )
    .validate(&Limits::default())
    .unwrap();
    // Room for one such solve, not two.
    let need = covplan::routing::memory_estimate(&domain);
    let server = start(Limits { max_plan_memory: need + need / 2, ..Limits::default() }).await;
    let mut first = grpc(server.addr).await;
    let snapshot = long.clone();
    let running = tokio::spawn(async move {
        first
            .plan_routes(pb::PlanRoutesRequest {
                snapshot: Some(snapshot),
                horizon: 49,
                time_limit_ms: Some(2000),
                seed: 1,
                max_iterations: None,
                request_id: None,
                duration_s: None,
                speed: None,
            })
            .await
    });
    wait_for_plans(&server.planner, 1).await;
    let http = reqwest::Client::new();
    let second = http
        .post(format!("http://{}/v1/plans", server.addr))
        .json(&json!({ "snapshot": json_snapshot(&long), "horizon": 49, "timeLimitMs": 100 }))
        .send()
        .await
        .unwrap();
    assert_eq!(second.status(), 429);
    assert_eq!(second.headers()["retry-after"], "1");
    let body: Value = second.json().await.unwrap();
    assert!(body["error"]["message"].as_str().unwrap().contains("plan memory budget"), "{body}");
    assert!(running.await.unwrap().is_ok());
    // Freed once the first solve answered.
    let mut client = grpc(server.addr).await;
    let ok = client
        .plan_routes(pb::PlanRoutesRequest {
            snapshot: Some(long),
            horizon: 49,
            time_limit_ms: Some(100),
            seed: 2,
            max_iterations: None,
            request_id: None,
            duration_s: None,
            speed: None,
        })
        .await;
    assert!(ok.is_ok(), "{ok:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_messages_are_checked_before_they_are_decoded() {
    let server = start(Limits { max_waypoints: 1000, ..Limits::default() }).await;
    // 16 M empty waypoints, 32 MB: over the decode limit the size limits imply, so refused unread.
    let waypoints: Vec<u8> = [0x0a, 0x00].repeat(16 << 20);
    let message = len_field(1, &waypoints);
    let status = raw_call(server.addr, "/covplan.v1.Planner/NextActions", message).await;
    assert_eq!(status.code(), Code::ResourceExhausted, "{}", status.message());
    // 100 000 empty waypoints fit in 200 kB but are over max_waypoints: counted, not decoded.
    let message = len_field(1, &[0x0a, 0x00].repeat(100_000));
    let status = raw_call(server.addr, "/covplan.v1.Planner/NextActions", message).await;
    assert_eq!(status.code(), Code::InvalidArgument, "{}", status.message());
    assert!(status.message().contains("snapshot.waypoints"), "{}", status.message());
    // The same in the columnar form: 100 000 packed ids, or 1 200 000 edge pairs (max_edges is 1 000 000 by default).
    let ids = len_field(1, &[0x00].repeat(100_000));
    let message = len_field(1, &len_field(4, &ids));
    let status = raw_call(server.addr, "/covplan.v1.Planner/NextActions", message).await;
    assert_eq!(status.code(), Code::InvalidArgument, "{}", status.message());
    assert!(status.message().contains("snapshot.waypoint_columns: 100000 entries"), "{}", status.message());
    let message = len_field(1, &len_field(5, &[0x01].repeat(2_400_000)));
    let status = raw_call(server.addr, "/covplan.v1.Planner/NextActions", message).await;
    assert!(status.message().contains("snapshot.edge_pairs: 1200000 pairs"), "{}", status.message());
    // Corrupt protobuf is the client's error, not the server's.
    for corrupt in [vec![0x0a, 0x05, 0x01], vec![0x0f, 0x01], vec![0x12, 0xff, 0xff, 0xff, 0xff, 0xff]] {
        let status = raw_call(server.addr, "/covplan.v1.Planner/NextActions", corrupt.clone()).await;
        assert_eq!(status.code(), Code::InvalidArgument, "{corrupt:?}: {}", status.message());
    }
    // A snapshot whose waypoint is corrupt deep inside passes the count, then fails to decode.
    let status =
        raw_call(server.addr, "/covplan.v1.Planner/PlanRoutes", len_field(1, &len_field(1, &[0x08]))).await;
    assert_eq!(status.code(), Code::InvalidArgument, "{}", status.message());
    assert_eq!(ready(server.addr).await, 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_being_decoded_share_one_memory_budget() {
    // 2 MiB for every body and decoded snapshot in flight: a sub-map fits, a 100 x 100 grid does not.
    let server = start(Limits { max_decode_memory: 2 << 20, ..Limits::default() }).await;
    let mut client = grpc(server.addr).await;
    let small = pb_snapshot(&sub_map(0));
    assert!(client.next_actions(request(&small)).await.is_ok());
    let big = grid(100);
    let status = client.next_actions(request(&big)).await.unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted, "{}", status.message());
    assert!(status.message().contains("max_decode_memory"), "{}", status.message());
    let http = reqwest::Client::new();
    let refused = http
        .post(format!("http://{}/v1/next-actions", server.addr))
        .json(&json!({ "snapshot": json_snapshot(&big) }))
        .send()
        .await
        .unwrap();
    assert_eq!(refused.status(), 429);
    // Nothing stays held once the answers are out.
    assert!(client.next_actions(request(&small)).await.is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metric_labels_stay_bounded_whatever_the_paths_and_methods() {
    let token = "0123456789abcdef-token";
    let server = start_with(Limits::default(), Some(token)).await;
    let http = reqwest::Client::new();
    let base = format!("http://{}", server.addr);
    let metrics = || async {
        http.get(format!("{base}/metrics")).bearer_auth(token).send().await.unwrap().text().await.unwrap()
    };
    // Warm every label a normal client would create, then measure.
    for _ in 0..2 {
        let _ = http.get(format!("{base}/nope-0")).bearer_auth(token).send().await.unwrap();
        let _ = http
            .post(format!("{base}/x.Y/m-0"))
            .bearer_auth(token)
            .header("content-type", "application/grpc")
            .send()
            .await
            .unwrap();
        let _ = http
            .request(reqwest::Method::from_bytes(b"BREW").unwrap(), format!("{base}/v1/models"))
            .bearer_auth(token)
            .send()
            .await
            .unwrap();
        let _ = metrics().await;
    }
    let before = metrics().await.len();
    for i in 0..1500 {
        let path = format!("{base}/x.Y{i}/method-{i}");
        let grpc_like = http.post(&path).header("content-type", "application/grpc");
        // A third without a token, a third with one, a third with a custom method.
        let response = match i % 3 {
            0 => grpc_like.send().await.unwrap(),
            1 => grpc_like.bearer_auth(token).send().await.unwrap(),
            _ => {
                let method = reqwest::Method::from_bytes(format!("M{i}").as_bytes()).unwrap();
                http.request(method, format!("{base}/v1/models/{i}")).bearer_auth(token).send().await.unwrap()
            }
        };
        let _ = response.bytes().await;
    }
    let after = metrics().await;
    assert!(after.len() < before + 10 * 1024, "metrics grew from {before} to {} bytes", after.len());
    assert!(after.contains("operation=\"unknown\""), "{after}");
    assert!(after.contains("covplan_unauthenticated_requests_total 500"), "{after}");
}

/// A four-waypoint mission snapshot with robots at waypoints 1 and 2 (both of interest) and waypoints
/// 3, 4 of interest.
fn small_site() -> pb::Snapshot {
    pb::Snapshot {
        waypoints: (1..=4)
            .map(|id| pb::Waypoint { id, x: id as f64, y: 0.0, interest: true, frontier: false })
            .collect(),
        edges: vec![
            pb::Edge { a: 1, b: 2, length: None },
            pb::Edge { a: 2, b: 3, length: None },
            pb::Edge { a: 3, b: 4, length: None },
        ],
        robots: vec![
            pb::Robot { id: 10, waypoint: 1, committed_to: None },
            pb::Robot { id: 11, waypoint: 2, committed_to: None },
        ],
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mission_lists_are_paginated_and_leave_robots_out() {
    let server = start(Limits::default()).await;
    let mut client = grpc(server.addr).await;
    for i in 0..120 {
        client
            .create_mission(pb::CreateMissionRequest {
                id: Some(format!("m-{i:03}")),
                snapshot: Some(small_site()),
                ..Default::default()
            })
            .await
            .unwrap();
    }
    let mut seen = Vec::new();
    let mut token = String::new();
    let mut pages = 0;
    loop {
        let page = client
            .list_missions(pb::ListMissionsRequest { page_size: 50, page_token: token.clone() })
            .await
            .unwrap()
            .into_inner();
        assert!(page.missions.len() <= 50);
        for m in &page.missions {
            assert!(m.state.as_ref().unwrap().robots.is_empty(), "list views carry no robot positions");
        }
        seen.extend(page.missions.into_iter().map(|m| m.id));
        pages += 1;
        if page.next_page_token.is_empty() {
            break;
        }
        token = page.next_page_token;
    }
    assert_eq!(pages, 3);
    let expected: Vec<String> = (0..120).map(|i| format!("m-{i:03}")).collect();
    assert_eq!(seen, expected);
    // REST: the same pages; oversize pages are cut to the maximum; a made-up token is refused.
    let http = reqwest::Client::new();
    let base = format!("http://{}", server.addr);
    let page: Value =
        http.get(format!("{base}/v1/missions?page_size=1000")).send().await.unwrap().json().await.unwrap();
    assert_eq!(page["missions"].as_array().unwrap().len(), 100);
    let next = page["nextPageToken"].as_str().unwrap();
    let rest: Value =
        http.get(format!("{base}/v1/missions?pageToken={next}")).send().await.unwrap().json().await.unwrap();
    assert_eq!(rest["missions"].as_array().unwrap().len(), 20);
    assert_eq!(rest["nextPageToken"], "");
    let bad = http.get(format!("{base}/v1/missions?page_token=zzz")).send().await.unwrap();
    assert_eq!(bad.status(), 400);
    assert_eq!(bad.json::<Value>().await.unwrap()["error"]["field"], "page_token");
    // GetMission keeps the positions.
    let one = client.get_mission(pb::GetMissionRequest { id: "m-007".into() }).await.unwrap().into_inner();
    assert_eq!(one.state.unwrap().robots.len(), 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mission_interest_set_is_capped_and_missions_share_a_memory_budget() {
    let server = start(Limits { max_mission_interest: 6, ..Limits::default() }).await;
    let mut client = grpc(server.addr).await;
    let site = small_site();
    client
        .create_mission(pb::CreateMissionRequest {
            id: Some("grow".into()),
            snapshot: Some(site.clone()),
            ..Default::default()
        })
        .await
        .unwrap();
    // Start waypoints are visited at step 0 without reward: the mission's own first snapshot reports no
    // new visits and leaves the interest total as it was.
    let before = client.get_mission(pb::GetMissionRequest { id: "grow".into() }).await.unwrap().into_inner();
    let before = before.state.unwrap();
    assert_eq!((before.visited, before.remaining), (0, 2));
    client
        .next_actions(pb::NextActionsRequest { mission_id: Some("grow".into()), ..request(&site) })
        .await
        .unwrap();
    let after = client.get_mission(pb::GetMissionRequest { id: "grow".into() }).await.unwrap().into_inner();
    let after = after.state.unwrap();
    assert!(after.newly_visited.is_empty(), "{:?}", after.newly_visited);
    assert_eq!(after.visited + after.remaining, 2);
    // A snapshot that would take the interest set past the cap is refused whole: nothing changes.
    let mut bigger = site.clone();
    for id in 5..=9 {
        bigger.waypoints.push(pb::Waypoint { id, x: id as f64, y: 0.0, interest: true, frontier: false });
        bigger.edges.push(pb::Edge { a: id - 1, b: id, length: None });
    }
    let status = client
        .next_actions(pb::NextActionsRequest { mission_id: Some("grow".into()), ..request(&bigger) })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().contains("max_mission_interest"), "{}", status.message());
    let same = client.get_mission(pb::GetMissionRequest { id: "grow".into() }).await.unwrap().into_inner();
    assert_eq!(same.state.unwrap(), after);

    // Simulated missions are charged their graph and controller: a small budget holds one, not two.
    let scenario = sub_map(3);
    let start_snapshot = pb_snapshot(&scenario);
    let budget_server = start(Limits { max_mission_memory: 4 << 20, ..Limits::default() }).await;
    let mut client = grpc(budget_server.addr).await;
    let sim = |id: &str| pb::CreateMissionRequest {
        id: Some(id.into()),
        snapshot: Some(start_snapshot.clone()),
        simulate: Some(pb::Simulate { tick_hz: 1.0, horizon: Some(10), speed: None, decision_hz: None }),
        ..Default::default()
    };
    let mut created = 0;
    let refused = loop {
        match client.create_mission(sim(&format!("sim-{created}"))).await {
            Ok(_) => created += 1,
            Err(status) => break status,
        }
        assert!(created < 1000, "the mission memory budget never filled");
    };
    assert!(created >= 1);
    assert_eq!(refused.code(), Code::ResourceExhausted);
    assert!(refused.message().contains("max_mission_memory"), "{}", refused.message());
    // Deleting one frees its share.
    client.delete_mission(pb::GetMissionRequest { id: "sim-0".into() }).await.unwrap();
    assert!(client.create_mission(sim("again")).await.is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn finished_jobs_make_room_deleted_jobs_are_gone_and_429_says_when_to_retry() {
    let server = start(Limits { max_jobs: 3, ..Limits::default() }).await;
    let mut client = grpc(server.addr).await;
    let snapshot = pb_snapshot(&sub_map(1));
    let job = |time_limit_ms| pb::PlanRoutesRequest {
        snapshot: Some(snapshot.clone()),
        horizon: 20,
        time_limit_ms: Some(time_limit_ms),
        seed: 1,
        max_iterations: None,
        request_id: None,
        duration_s: None,
        speed: None,
    };
    let mut ids = Vec::new();
    for _ in 0..3 {
        ids.push(client.create_plan_job(job(50)).await.unwrap().into_inner().id);
    }
    for id in &ids {
        let mut stream =
            client.watch_plan_job(pb::GetPlanJobRequest { id: id.clone() }).await.unwrap().into_inner();
        while stream.message().await.unwrap().is_some() {}
    }
    // The store is full of finished jobs: a new one evicts the oldest.
    let fresh = client.create_plan_job(job(30_000)).await.unwrap().into_inner().id;
    let evicted = client.get_plan_job(pb::GetPlanJobRequest { id: ids[0].clone() }).await.unwrap_err();
    assert_eq!(evicted.code(), Code::NotFound);
    // Ids are random, not a counter.
    assert_ne!(ids[0], ids[1]);
    for id in &ids {
        let hex = id.strip_prefix("job-").unwrap();
        assert!(hex.len() == 32 && hex.bytes().all(|b| b.is_ascii_hexdigit()), "{id}");
    }
    // Deleting cancels and frees: the job is gone afterwards.
    let http = reqwest::Client::new();
    let base = format!("http://{}", server.addr);
    let deleted: Value =
        http.delete(format!("{base}/v1/plan-jobs/{fresh}")).send().await.unwrap().json().await.unwrap();
    assert_eq!(deleted["status"], "JOB_STATUS_CANCELLED");
    assert_eq!(http.get(format!("{base}/v1/plan-jobs/{fresh}")).send().await.unwrap().status(), 404);
    // Every slot held by a live job: 429 with Retry-After.
    for _ in 0..3 {
        client.create_plan_job(job(30_000)).await.unwrap();
    }
    let full = http
        .post(format!("{base}/v1/plan-jobs"))
        .json(&json!({ "snapshot": json_snapshot(&snapshot), "horizon": 20 }))
        .send()
        .await
        .unwrap();
    assert_eq!(full.status(), 429);
    assert_eq!(full.headers()["retry-after"], "1");
}

/// Reads from `stream` until the server closes it or `limit` passes; true when it closed.
fn closed_within(stream: &mut std::net::TcpStream, limit: Duration) -> bool {
    stream.set_read_timeout(Some(limit)).unwrap();
    let mut buf = [0u8; 256];
    let started = Instant::now();
    loop {
        match stream.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => {}
            Err(e)
                if e.kind() == std::io::ErrorKind::WouldBlock || e.kind() == std::io::ErrorKind::TimedOut =>
            {
                return false;
            }
            Err(_) => return true,
        }
        if started.elapsed() > limit {
            return false;
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_and_slow_connections_are_closed_and_health_keeps_answering() {
    let connections = ConnectionLimits {
        max_connections: 16,
        header_timeout: Duration::from_millis(600),
        idle_timeout: Duration::from_secs(2),
        ..ConnectionLimits::default()
    };
    let server = start_full(Limits::default(), connections, None).await;
    let addr = server.addr;
    let outcome = tokio::task::spawn_blocking(move || {
        // Every slot taken by a connection that never speaks, and one that sends half its headers.
        let mut silent: Vec<std::net::TcpStream> =
            (0..16).map(|_| std::net::TcpStream::connect(addr).unwrap()).collect();
        let mut partial = std::net::TcpStream::connect(addr).unwrap();
        partial.write_all(b"GET /readyz HTTP/1.1\r\nHost: x\r\n").unwrap();
        let silent_closed = silent.iter_mut().all(|s| closed_within(s, Duration::from_secs(5)));
        let partial_closed = closed_within(&mut partial, Duration::from_secs(5));
        (silent_closed, partial_closed)
    })
    .await
    .unwrap();
    assert_eq!(outcome, (true, true), "silent and half-sent connections are closed by the server");
    assert_eq!(ready(addr).await, 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_answers_running_solves_fails_readiness_first_and_ends_streams_with_unavailable() {
    let server = start(Limits::default()).await;
    let long = pb_snapshot(&common::bench_scenarios("arl-explorefull-100r", 1).remove(0));
    let mut solves = Vec::new();
    for seed in 0..2 {
        let mut client = grpc(server.addr).await;
        let snapshot = long.clone();
        solves.push(tokio::spawn(async move {
            client
                .plan_routes(pb::PlanRoutesRequest {
                    snapshot: Some(snapshot),
                    horizon: 49,
                    time_limit_ms: Some(20_000),
                    seed,
                    max_iterations: None,
                    request_id: None,
                    duration_s: None,
                    speed: None,
                })
                .await
        }));
    }
    // A mission watched over gRPC and over SSE.
    let mut client = grpc(server.addr).await;
    client
        .create_mission(pb::CreateMissionRequest {
            id: Some("watched".into()),
            snapshot: Some(small_site()),
            ..Default::default()
        })
        .await
        .unwrap();
    let mut watch = client
        .watch_mission(pb::WatchMissionRequest { id: "watched".into(), after_event_id: None })
        .await
        .unwrap()
        .into_inner();
    assert!(watch.message().await.unwrap().is_some());
    let http = reqwest::Client::new();
    let base = format!("http://{}", server.addr);
    let mut sse = http.get(format!("{base}/v1/missions/watched/events")).send().await.unwrap();
    // A keep-alive connection opened before the signal.
    assert_eq!(http.get(format!("{base}/readyz")).send().await.unwrap().status(), 200);
    wait_for_plans(&server.planner, 2).await;

    let mut server = server;
    let started = Instant::now();
    server.shutdown.take().unwrap().send(()).unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
    // Readiness fails while connections are still served.
    assert_eq!(http.get(format!("{base}/readyz")).send().await.unwrap().status(), 503);
    for solve in solves {
        let plan = solve.await.unwrap().expect("a running solve answers with its best plan");
        let plan = plan.into_inner();
        assert_eq!(plan.status(), pb::PlanStatus::Cancelled);
        assert_eq!(plan.walks.len(), long.robots.len());
    }
    assert!(started.elapsed() < Duration::from_secs(4), "solves answered in {:?}", started.elapsed());
    let end = loop {
        match watch.message().await {
            Ok(Some(_)) => {}
            Ok(None) => panic!("the gRPC stream ended without a status"),
            Err(status) => break status,
        }
    };
    assert_eq!(end.code(), Code::Unavailable);
    let mut text = String::new();
    while let Ok(Some(chunk)) = tokio::time::timeout(Duration::from_secs(5), sse.chunk()).await.unwrap() {
        text.push_str(std::str::from_utf8(&chunk).unwrap());
    }
    assert!(text.contains("event: error") && text.contains("UNAVAILABLE"), "{text}");
    tokio::time::timeout(Duration::from_secs(6), &mut server.handle).await.unwrap().unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rest_errors_are_json_for_every_status_and_bodies_follow_the_proto3_mapping() {
    let server = start(Limits { max_request_bytes: 64 * 1024, ..Limits::default() }).await;
    let http = reqwest::Client::new();
    let base = format!("http://{}", server.addr);
    let error_of = |response: reqwest::Response| async move {
        let status = response.status().as_u16();
        assert!(response.headers()["content-type"].to_str().unwrap().starts_with("application/json"));
        let body: Value = response.json().await.unwrap();
        (status, body["error"]["code"].as_str().unwrap().to_string())
    };
    // Unknown route, wrong method, oversize body, wrong content type, trailing garbage.
    let r = http.post(format!("{base}/v1/next-action")).json(&json!({})).send().await.unwrap();
    assert_eq!(error_of(r).await, (404, "NOT_FOUND".into()));
    let r = http.put(format!("{base}/v1/models")).send().await.unwrap();
    assert!(r.headers()["allow"].to_str().unwrap().contains("GET"));
    assert_eq!(error_of(r).await, (405, "METHOD_NOT_ALLOWED".into()));
    let big = format!("{{\"snapshot\": {{\"waypoints\": [{}]}}}}", vec!["{}"; 40_000].join(","));
    let r = http
        .post(format!("{base}/v1/next-actions"))
        .header("content-type", "application/json")
        .body(big)
        .send()
        .await
        .unwrap();
    assert_eq!(error_of(r).await, (413, "RESOURCE_EXHAUSTED".into()));
    let snapshot = pb_snapshot(&sub_map(4));
    let body = json!({ "snapshot": json_snapshot(&snapshot) }).to_string();
    let r = http
        .post(format!("{base}/v1/next-actions"))
        .header("content-type", "text/plain")
        .body(body.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(error_of(r).await, (415, "INVALID_ARGUMENT".into()));
    let r = http
        .post(format!("{base}/v1/next-actions"))
        .header("content-type", "application/json")
        .body(format!("{body} trailing"))
        .send()
        .await
        .unwrap();
    assert_eq!(error_of(r).await, (400, "INVALID_ARGUMENT".into()));

    // MessageToJson's form: 64-bit integers as strings, lowerCamelCase names, defaults omitted.
    let camel = json!({
        "snapshot": {
            "waypoints": snapshot.waypoints.iter().map(|w| {
                let mut v = json!({ "id": w.id.to_string(), "x": w.x, "y": w.y });
                if w.interest { v["interest"] = json!(true); }
                v
            }).collect::<Vec<_>>(),
            "edges": snapshot.edges.iter().map(|e| json!({ "a": e.a.to_string(), "b": e.b.to_string() })).collect::<Vec<_>>(),
            "robots": snapshot.robots.iter().map(|r| json!({ "id": r.id.to_string(), "waypoint": r.waypoint.to_string() })).collect::<Vec<_>>(),
        },
    });
    let plain: Value = http
        .post(format!("{base}/v1/next-actions"))
        .json(&json!({ "snapshot": json_snapshot(&snapshot) }))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let mapped = http.post(format!("{base}/v1/next-actions")).json(&camel).send().await.unwrap();
    assert_eq!(mapped.status(), 200);
    let mapped: Value = mapped.json().await.unwrap();
    assert_eq!(mapped["actions"], plain["actions"]);
    // A plan request with its uint32 and uint64 fields as strings and camelCase names.
    let plan = http
        .post(format!("{base}/v1/plans"))
        .json(&json!({ "snapshot": camel["snapshot"], "horizon": "12", "timeLimitMs": "200", "seed": "18446744073709551615" }))
        .send()
        .await
        .unwrap();
    assert_eq!(plan.status(), 200, "{:?}", plan.text().await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_codes_bounded_messages_bearer_case_request_ids_and_reflection_v1alpha() {
    let token = "0123456789abcdef-token";
    let server = start_with(Limits::default(), Some(token)).await;
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", server.addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let auth = format!("bearer {token}");
    let mut client = pb::planner_client::PlannerClient::with_interceptor(
        channel.clone(),
        move |mut r: tonic::Request<()>| {
            r.metadata_mut().insert("authorization", auth.parse().unwrap());
            Ok(r)
        },
    );
    // A lower-case scheme is accepted (RFC 7235); a 1 MB model name does not come back in full.
    let snapshot = pb_snapshot(&sub_map(2));
    let status = client
        .next_actions(pb::NextActionsRequest { model: Some("m".repeat(1 << 20)), ..request(&snapshot) })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().len() < 1024, "{} bytes", status.message().len());
    let status = client.get_plan_job(pb::GetPlanJobRequest { id: "j".repeat(1 << 20) }).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound);
    assert!(status.message().len() < 1024);

    // Request ids: the client's is echoed, one is made up otherwise.
    let http = reqwest::Client::new();
    let base = format!("http://{}", server.addr);
    let r = http
        .get(format!("{base}/v1/models"))
        .header("authorization", format!("BEARER {token}"))
        .header("x-request-id", "abc-123")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["x-request-id"], "abc-123");
    let r = http.get(format!("{base}/v1/models")).bearer_auth(token).send().await.unwrap();
    assert!(r.headers()["x-request-id"].to_str().unwrap().starts_with("req-"));

    // Reflection v1alpha, the version older grpcurl and grpcio-reflection ask for.
    use tonic_reflection::pb::v1alpha::ServerReflectionRequest;
    use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse;
    let auth = format!("Bearer {token}");
    let mut reflection =
        ServerReflectionClient::with_interceptor(channel, move |mut r: tonic::Request<()>| {
            r.metadata_mut().insert("authorization", auth.parse().unwrap());
            Ok(r)
        });
    let ask = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut answers = reflection.server_reflection_info(tokio_stream::once(ask)).await.unwrap().into_inner();
    let answer = answers.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = answer.message_response else {
        panic!("{answer:?}")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"covplan.v1.Planner".to_string()), "{names:?}");
}
