//! The planning service end to end: an in-process server on 127.0.0.1:0 driven by a real tonic client and
//! a real HTTP client, for every RPC and route: answers, parity between the transports, plan jobs and
//! missions streamed to the end, cancellation, validation errors (and 1000 random malformed requests),
//! authentication, deadlines, health transitions, metrics, the OpenAPI document, reflection, the
//! in-flight bound and shutdown.

use std::time::{Duration, Instant};

use covplan::core::sim::resolve_moves;
use covplan::core::{Simulator, Task};
use covplan::service::Limits;
use covplan::service::grpc::pb;
use covplan::service::grpc::pb::planner_client::PlannerClient;
use serde_json::{Value, json};
use tonic::Code;

mod common;

use common::server::{grpc, json_snapshot, pb_snapshot, request, start, start_with, sub_map};

/// The Server-Sent Events of `response` as `(event name, JSON data)`, until the stream ends or
/// `until` accepts one.
async fn read_sse(mut response: reqwest::Response, until: impl Fn(&Value) -> bool) -> Vec<(String, Value)> {
    let mut buffer = String::new();
    let mut events = Vec::new();
    while let Some(chunk) =
        tokio::time::timeout(Duration::from_secs(30), response.chunk()).await.unwrap().unwrap()
    {
        buffer.push_str(std::str::from_utf8(&chunk).unwrap());
        while let Some(end) = buffer.find("\n\n") {
            let block: String = buffer.drain(..end + 2).collect();
            let mut name = String::new();
            let mut data = String::new();
            for line in block.lines() {
                if let Some(v) = line.strip_prefix("event:") {
                    name = v.trim().to_string();
                } else if let Some(v) = line.strip_prefix("data:") {
                    data.push_str(v.trim());
                }
            }
            if data.is_empty() {
                continue; // a keep-alive comment
            }
            let value: Value = serde_json::from_str(&data).unwrap();
            let stop = until(&value);
            events.push((name, value));
            if stop {
                return events;
            }
        }
    }
    events
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn next_actions_over_grpc_and_rest_agree_and_are_conflict_free() {
    let server = start(Limits::default()).await;
    let mut client = grpc(server.addr).await;
    let http = reqwest::Client::new();
    for index in [0, 7] {
        let snapshot = pb_snapshot(&sub_map(index));
        let reply = client.next_actions(request(&snapshot)).await.unwrap().into_inner();
        assert_eq!(reply.model, "coverage-nl24-v6");
        assert_eq!(reply.model_version.len(), 12);
        assert_eq!(reply.actions.len(), snapshot.robots.len());
        // Each move is to a candidate (own waypoint or a neighbour), and the simulator's rule holds none back.
        let index_of = |id: u64| snapshot.waypoints.iter().position(|w| w.id == id).unwrap() as u32;
        let current: Vec<u32> = snapshot.robots.iter().map(|r| index_of(r.waypoint)).collect();
        let mut targets: Vec<u32> = reply.actions.iter().map(|a| index_of(a.next_waypoint)).collect();
        for (a, r) in reply.actions.iter().zip(&snapshot.robots) {
            assert_eq!(a.robot, r.id);
            assert_eq!(a.candidates[0].waypoint, r.waypoint, "own waypoint first");
            assert!(a.candidates.iter().any(|c| c.waypoint == a.next_waypoint));
            let total: f32 = a.candidates.iter().map(|c| c.probability).sum();
            assert!((total - 1.0).abs() < 1e-4, "{total}");
        }
        assert!(resolve_moves(&current, &mut targets).iter().all(|&h| !h));

        let rest: serde_json::Value = http
            .post(format!("http://{}/v1/next-actions", server.addr))
            .json(&serde_json::json!({ "snapshot": json_snapshot(&snapshot) }))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let rest_actions = rest["actions"].as_array().unwrap();
        for (a, b) in reply.actions.iter().zip(rest_actions) {
            assert_eq!(b["nextWaypoint"], a.next_waypoint.to_string());
            assert_eq!(b["heldBack"].as_bool().unwrap(), a.held_back);
            for (x, y) in a.candidates.iter().zip(b["candidates"].as_array().unwrap()) {
                assert_eq!(y["score"].as_f64().unwrap() as f32, x.score);
            }
        }
        assert_eq!(rest["model"], reply.model);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_columnar_snapshot_form_gives_the_same_answer() {
    let server = start(Limits::default()).await;
    let mut client = grpc(server.addr).await;
    let http = reqwest::Client::new();
    let snapshot = pb_snapshot(&sub_map(3));
    let columns = covplan::service::messages::columnar_pb(
        &covplan::service::messages::snapshot_input(Some(snapshot.clone())).unwrap(),
    );
    assert!(columns.waypoints.is_empty() && columns.edges.is_empty());
    let by_messages = client.next_actions(request(&snapshot)).await.unwrap().into_inner();
    let by_columns = client.next_actions(request(&columns)).await.unwrap().into_inner();
    assert_eq!(by_columns.actions, by_messages.actions);
    // Over REST, in the proto3 JSON mapping of the same message.
    let body = serde_json::json!({ "snapshot": serde_json::to_value(&columns).unwrap() });
    assert!(body["snapshot"]["waypointColumns"]["ids"].is_array(), "{body}");
    let rest: serde_json::Value = http
        .post(format!("http://{}/v1/next-actions", server.addr))
        .json(&body)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let rest_next: Vec<String> = rest["actions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["nextWaypoint"].as_str().unwrap().into())
        .collect();
    let grpc_next: Vec<String> = by_columns.actions.iter().map(|a| a.next_waypoint.to_string()).collect();
    assert_eq!(rest_next, grpc_next);
    // Every column has an entry per id (flags may be left empty); one form of each, not both; pairs.
    let mut cases: Vec<(pb::Snapshot, &str)> = Vec::new();
    let mut short = columns.clone();
    short.waypoint_columns.as_mut().unwrap().y.pop();
    cases.push((short, "snapshot.waypoint_columns.y"));
    let mut flags = columns.clone();
    flags.waypoint_columns.as_mut().unwrap().interest.truncate(3);
    cases.push((flags, "snapshot.waypoint_columns.interest"));
    let both = pb::Snapshot { waypoints: snapshot.waypoints.clone(), ..columns.clone() };
    cases.push((both, "snapshot.waypoint_columns"));
    let both = pb::Snapshot { edges: snapshot.edges.clone(), ..columns.clone() };
    cases.push((both, "snapshot.edge_pairs"));
    let mut odd = columns.clone();
    odd.edge_pairs.pop();
    cases.push((odd, "snapshot.edge_pairs"));
    // Metric edges: every edge a length or none, each finite and positive, one per pair.
    let mut partly = snapshot.clone();
    partly.edges[0].length = Some(5.0);
    cases.push((partly, "snapshot.edges[1].length"));
    let mut negative = snapshot.clone();
    negative.edges.iter_mut().for_each(|e| e.length = Some(5.0));
    negative.edges[2].length = Some(-1.0);
    cases.push((negative, "snapshot.edges[2].length"));
    let mut unpaired = columns.clone();
    unpaired.edge_lengths = vec![5.0; 3];
    cases.push((unpaired, "snapshot.edge_lengths"));
    for (bad, field) in cases {
        let status = client.next_actions(request(&bad)).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{}", status.message());
        assert!(status.message().contains(field), "{field}: {}", status.message());
    }
    // Metric edges, in both forms: the same answer; the model reads lengths over their median, so edges
    // all as long as the distance between their waypoints give the Euclidean answer.
    let mut metric = snapshot.clone();
    for e in &mut metric.edges {
        let at = |id: u64| snapshot.waypoints.iter().find(|w| w.id == id).unwrap();
        let (a, b) = (at(e.a), at(e.b));
        e.length = Some((a.x - b.x).hypot(a.y - b.y));
    }
    let by_metric = client.next_actions(request(&metric)).await.unwrap().into_inner();
    assert_eq!(by_metric.actions, by_messages.actions);
    let metric_columns = covplan::service::messages::columnar_pb(
        &covplan::service::messages::snapshot_input(Some(metric.clone())).unwrap(),
    );
    assert_eq!(metric_columns.edge_lengths.len(), metric.edges.len());
    let by_metric_columns = client.next_actions(request(&metric_columns)).await.unwrap().into_inner();
    assert_eq!(by_metric_columns.actions, by_messages.actions);
    // No interest column: nothing needs a visit, which is valid.
    let mut none = columns.clone();
    none.waypoint_columns.as_mut().unwrap().interest.clear();
    assert!(client.next_actions(request(&none)).await.is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_are_rejected_naming_the_field() {
    let server = start(Limits { max_robots: 3, ..Limits::default() }).await;
    let mut client = grpc(server.addr).await;
    let four = pb_snapshot(&sub_map(1));
    let mut good = four.clone();
    good.robots.truncate(2);
    let mut cases: Vec<(pb::NextActionsRequest, &str)> =
        vec![(pb::NextActionsRequest::default(), "snapshot")];
    let mut dangling = good.clone();
    dangling.edges.push(pb::Edge { a: good.waypoints[0].id, b: 999_999, length: None });
    cases.push((request(&dangling), "snapshot.edges"));
    let mut duplicate = good.clone();
    duplicate.waypoints.push(duplicate.waypoints[3]);
    cases.push((request(&duplicate), "snapshot.waypoints"));
    let mut lost = good.clone();
    lost.robots[0].waypoint = 123_456_789;
    cases.push((request(&lost), "snapshot.robots"));
    let mut nan = good.clone();
    nan.waypoints[2].x = f64::NAN;
    cases.push((request(&nan), "snapshot"));
    cases.push((pb::NextActionsRequest { model: Some("no-such-model".into()), ..request(&good) }, "model"));
    // Four robots, over this server's limit of three.
    cases.push((request(&four), "snapshot.robots"));
    let mut empty = good.clone();
    empty.waypoints.clear();
    cases.push((request(&empty), "snapshot.waypoints"));
    for (request, field) in cases {
        let status = client.next_actions(request).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{}", status.message());
        assert!(status.message().contains(field), "{field}: {}", status.message());
    }

    let http = reqwest::Client::new();
    let url = format!("http://{}/v1/next-actions", server.addr);
    let small = good.clone();
    let bodies: Vec<(String, &str)> = vec![
        ("{\"snapshot\": ".to_string(), "snapshot"),
        (serde_json::json!({ "snapshot": json_snapshot(&small), "extra": 1 }).to_string(), "extra"),
        (
            serde_json::json!({ "snapshot": { "waypoints": [{"id": 1, "x": "east", "y": 0}], "robots": [] } })
                .to_string(),
            "snapshot.waypoints[0].x",
        ),
        (serde_json::json!({ "snapshot": json_snapshot(&four) }).to_string(), "snapshot.robots"),
    ];
    for (body, field) in bodies {
        let response =
            http.post(&url).header("content-type", "application/json").body(body).send().await.unwrap();
        assert_eq!(response.status(), 400);
        let error: serde_json::Value = response.json().await.unwrap();
        assert_eq!(error["error"]["code"], "INVALID_ARGUMENT");
        let named = error["error"]["field"].as_str().unwrap_or_default().to_string();
        assert!(named.starts_with(field), "{field} vs {error}");
    }
    // The server is still ready and answers a good request.
    let ok =
        http.post(&url).json(&serde_json::json!({ "snapshot": json_snapshot(&small) })).send().await.unwrap();
    assert_eq!(ok.status(), 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_readiness_reflection_and_models() {
    let server = start(Limits::default()).await;
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", server.addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    for service in ["covplan.v1.Planner", ""] {
        let reply = health
            .check(tonic_health::pb::HealthCheckRequest { service: service.into() })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(reply.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    }

    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut reflection = ServerReflectionClient::new(channel.clone());
    let request = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream =
        reflection.server_reflection_info(tokio_stream::iter([request])).await.unwrap().into_inner();
    let reply = stream.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = reply.message_response else {
        panic!("not a service list: {reply:?}");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    for expected in ["covplan.v1.Planner", "grpc.health.v1.Health"] {
        assert!(names.iter().any(|n| n == expected), "{names:?}");
    }

    let mut client = PlannerClient::new(channel);
    let models = client.list_models(pb::ListModelsRequest {}).await.unwrap().into_inner().models;
    assert_eq!(models.iter().filter(|m| m.is_default).count(), 1);
    for name in [
        "coverage-nl24-v6",
        "coverage-nl19-v5",
        "coverage-nl19-v4",
        "coverage-nl19-v3",
        "coverage-nl19-v2",
        "coverage-nl19",
        "exploration-nl24-v5",
        "exploration-nl24-v4",
        "exploration-nl19-v3",
        "exploration-nl19-v2",
        "exploration-nl19",
        "coverage-linear19",
    ] {
        let m = models.iter().find(|m| m.name == name).unwrap_or_else(|| panic!("{name} missing"));
        assert_eq!(m.k, if name.contains("nl24") { 24 } else { 19 }, "{name}");
        assert!(serde_json::from_str::<serde_json::Value>(&m.manifest_json).is_ok());
    }

    let http = reqwest::Client::new();
    for path in ["/healthz", "/readyz", "/v1/models"] {
        let response = http.get(format!("http://{}{path}", server.addr)).send().await.unwrap();
        assert_eq!(response.status(), 200, "{path}");
    }
    for route in covplan::service::http::routes() {
        let (method, path) = (route.verb.name(), route.path);
        // Every documented route exists: a wrong method or path is 405 or an empty 404 before any handler
        // runs, whereas an unknown id is a 404 with a JSON error body.
        let url = format!("http://{}{}", server.addr, path.replace("{id}", "no-such-id"));
        let response = match method {
            "GET" => http.get(&url).send().await.unwrap(),
            "DELETE" => http.delete(&url).send().await.unwrap(),
            _ => http.post(&url).header("content-type", "application/json").body("{}").send().await.unwrap(),
        };
        let status = response.status().as_u16();
        let body = response.text().await.unwrap();
        match status {
            200 | 400 => {}
            404 => assert!(body.contains("NOT_FOUND"), "{method} {path}: 404 without an error body"),
            other => panic!("{method} {path}: {other}"),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn continuous_time_missions_stream_positions_along_edges() {
    let server = start(Limits::default()).await;
    let mut client = grpc(server.addr).await;
    let scenario = sub_map(5);
    let snapshot = pb_snapshot(&scenario);
    // 2 m/s on 5 m edges at 4 decisions a second: an edge takes 10 ticks; 60 ticks are 15 s.
    let simulate =
        pb::Simulate { tick_hz: 100.0, horizon: Some(60), speed: Some(2.0), decision_hz: Some(4.0) };
    let create = pb::CreateMissionRequest {
        id: Some("glide".into()),
        snapshot: Some(snapshot.clone()),
        controller: pb::Controller::Greedy.into(),
        simulate: Some(simulate),
        ..Default::default()
    };
    client.create_mission(create.clone()).await.unwrap();
    let mut watch = client
        .watch_mission(pb::WatchMissionRequest { id: "glide".into(), after_event_id: Some(0) })
        .await
        .unwrap()
        .into_inner();
    let position = |id: u64| {
        let w = snapshot.waypoints.iter().find(|w| w.id == id).unwrap();
        (w.x, w.y)
    };
    let (mut in_transit, mut last) = (0, None);
    while let Some(event) = watch.message().await.unwrap() {
        for r in event.robots.iter().filter(|_| event.step > 0) {
            let (x, y) = (r.x.expect("a position"), r.y.expect("a position"));
            let (ax, ay) = position(r.waypoint);
            match r.committed_to {
                // In transit: on the segment from the waypoint it left to the one it heads for.
                Some(to) => {
                    in_transit += 1;
                    let (bx, by) = position(to);
                    let along = ((x - ax) * (bx - ax) + (y - ay) * (by - ay))
                        / ((bx - ax).powi(2) + (by - ay).powi(2));
                    assert!(along > 0.0 && along < 1.0, "{r:?}");
                    let off = (ax + along * (bx - ax) - x).hypot(ay + along * (by - ay) - y);
                    assert!(off < 1e-6, "{r:?}");
                }
                None => assert!((x - ax).abs() < 1e-9 && (y - ay).abs() < 1e-9, "{r:?}"),
            }
        }
        if event.status() != pb::MissionStatus::Active {
            last = Some(event);
            break;
        }
    }
    let last = last.unwrap();
    assert_eq!((last.status(), last.step), (pb::MissionStatus::Completed, 60));
    assert!(in_transit > 0);
    // Greedy in our own continuous-time simulator visits as many waypoints in the same 15 s.
    let options = covplan::core::continuous::TimeOptions { speed: 2.0, duration: 15.0, decision_hz: 4.0 };
    let mut greedy = covplan::control::Greedy::new(None);
    let own =
        covplan::eval::run_continuous_episode(&scenario, Task::Coverage, options, &mut greedy, 0).unwrap();
    assert_eq!(u64::from(last.visited), u64::from(own.simulated_reward));
    // decision_hz needs a speed; a speed must be positive.
    for (simulate, field) in [
        (
            pb::Simulate { tick_hz: 10.0, decision_hz: Some(4.0), ..Default::default() },
            "simulate.decision_hz",
        ),
        (pb::Simulate { tick_hz: 10.0, speed: Some(0.0), ..Default::default() }, "simulate.speed"),
        (
            pb::Simulate { tick_hz: 10.0, speed: Some(1.0), decision_hz: Some(1000.0), ..Default::default() },
            "simulate.decision_hz",
        ),
    ] {
        let bad = pb::CreateMissionRequest { id: None, simulate: Some(simulate), ..create.clone() };
        let status = client.create_mission(bad).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{}", status.message());
        assert!(status.message().contains(field), "{field}: {}", status.message());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plans_by_time_fit_their_duration() {
    let server = start(Limits::default()).await;
    let mut client = grpc(server.addr).await;
    let scenario = sub_map(4);
    let snapshot = pb_snapshot(&scenario);
    let by_time = |duration_s: Option<f64>, speed: Option<f64>, horizon: u32| pb::PlanRoutesRequest {
        snapshot: Some(snapshot.clone()),
        horizon,
        max_iterations: Some(500),
        duration_s,
        speed,
        ..Default::default()
    };
    // 60 s at 0.5 m/s on 5 m edges: six moves a robot.
    let plan = client.plan_routes(by_time(Some(60.0), Some(0.5), 0)).await.unwrap().into_inner();
    let domain = Simulator::new(&scenario, Task::Coverage).unwrap().snapshot();
    let walks: Vec<Vec<u64>> = plan.walks.iter().map(|w| w.waypoints.clone()).collect();
    let covered = covplan::eval::check_timed_plan(&domain, 60.0, 0.5, &walks).unwrap();
    assert_eq!(covered, plan.covered as usize);
    assert!(walks.iter().any(|w| w.len() == 7), "some robot makes all six moves: {walks:?}");
    // The same plan by moves covers the same: every edge here takes the same time.
    let moves = client.plan_routes(by_time(None, None, 6)).await.unwrap().into_inner();
    assert_eq!(moves.covered, plan.covered);
    for (bad, field) in [
        (by_time(Some(60.0), None, 49), "horizon"),
        (by_time(None, Some(2.0), 49), "speed"),
        (by_time(Some(0.0), None, 0), "duration_s"),
        (by_time(Some(60.0), Some(-1.0), 0), "speed"),
    ] {
        let status = client.plan_routes(bad).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{}", status.message());
        assert!(status.message().contains(field), "{field}: {}", status.message());
    }
    // Over REST, in the JSON mapping's spelling.
    let rest: serde_json::Value = reqwest::Client::new()
        .post(format!("http://{}/v1/plans", server.addr))
        .json(&serde_json::json!({
            "snapshot": json_snapshot(&snapshot), "durationS": 60.0, "speed": 0.5, "maxIterations": "500",
        }))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(rest["covered"], serde_json::json!(plan.covered), "{rest}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plan_routes_and_the_in_flight_bound() {
    let server = start(Limits { max_plans_in_flight: 1, ..Limits::default() }).await;
    let mut client = grpc(server.addr).await;
    let snapshot = pb_snapshot(&sub_map(2));
    let plan = client
        .plan_routes(pb::PlanRoutesRequest {
            snapshot: Some(snapshot.clone()),
            horizon: 49,
            time_limit_ms: Some(300),
            seed: 1,
            max_iterations: None,
            request_id: None,
            duration_s: None,
            speed: None,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(plan.walks.len(), snapshot.robots.len());
    for (walk, robot) in plan.walks.iter().zip(&snapshot.robots) {
        assert_eq!(walk.robot, robot.id);
        assert_eq!(walk.waypoints[0], robot.waypoint);
        assert!(walk.waypoints.len() <= 50);
    }
    assert!(plan.covered > 0 && plan.covered <= plan.upper_bound);
    assert!(plan.status() == pb::PlanStatus::Completed || plan.status() == pb::PlanStatus::TimeLimit);

    // A horizon of zero is refused before any work.
    let status = client
        .plan_routes(pb::PlanRoutesRequest {
            snapshot: Some(snapshot.clone()),
            horizon: 0,
            time_limit_ms: None,
            seed: 0,
            max_iterations: None,
            request_id: None,
            duration_s: None,
            speed: None,
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().contains("horizon"));

    // With one PlanRoutes slot, a second plan while a long solve runs is refused at once, over both
    // transports, while NextActions, on its own pool, still answers. The whole-map 100-robot instance needs
    // more than its time limit, so the solve holds the slot.
    let mut busy = client.clone();
    let long = pb_snapshot(&common::bench_scenarios("arl-explorefull-100r", 1).remove(0));
    let running = tokio::spawn(async move {
        busy.plan_routes(pb::PlanRoutesRequest {
            snapshot: Some(long),
            horizon: 49,
            time_limit_ms: Some(1500),
            seed: 2,
            max_iterations: None,
            request_id: None,
            duration_s: None,
            speed: None,
        })
        .await
    });
    let waiting = Instant::now();
    while server.planner.plans_in_flight() == 0 {
        assert!(waiting.elapsed() < Duration::from_secs(20), "the long solve never started");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let status = client
        .plan_routes(pb::PlanRoutesRequest {
            snapshot: Some(snapshot.clone()),
            horizon: 10,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted);
    assert_eq!(
        client.next_actions(request(&snapshot)).await.unwrap().into_inner().actions.len(),
        snapshot.robots.len()
    );
    let response = reqwest::Client::new()
        .post(format!("http://{}/v1/plans", server.addr))
        .json(&serde_json::json!({ "snapshot": json_snapshot(&snapshot), "horizon": 10 }))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 429);
    assert_eq!(response.headers()["retry-after"], "1");
    assert!(running.await.unwrap().is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plan_jobs_stream_to_their_result_and_cancel() {
    let server = start(Limits::default()).await;
    let mut client = grpc(server.addr).await;
    let snapshot = pb_snapshot(&sub_map(3));
    let job = client
        .create_plan_job(pb::PlanRoutesRequest {
            snapshot: Some(snapshot.clone()),
            horizon: 49,
            time_limit_ms: Some(2000),
            seed: 4,
            max_iterations: None,
            request_id: None,
            duration_s: None,
            speed: None,
        })
        .await
        .unwrap()
        .into_inner();
    assert!(
        job.status() == pb::JobStatus::Queued || job.status() == pb::JobStatus::Running,
        "{}",
        job.status
    );
    let mut stream =
        client.watch_plan_job(pb::GetPlanJobRequest { id: job.id.clone() }).await.unwrap().into_inner();
    let mut seen = Vec::new();
    while let Some(event) = stream.message().await.unwrap() {
        seen.push(event);
    }
    let last = seen.last().unwrap();
    assert!(
        last.status() == pb::JobStatus::Completed || last.status() == pb::JobStatus::TimeLimit,
        "{}",
        last.status
    );
    assert!(
        seen[..seen.len() - 1]
            .iter()
            .all(|e| e.status() == pb::JobStatus::Queued || e.status() == pb::JobStatus::Running)
    );
    let result = last.result.as_ref().unwrap();
    assert_eq!(result.walks.len(), snapshot.robots.len());
    assert!(result.covered > 0 && result.covered <= result.upper_bound);
    // Same snapshot, horizon and seed through the synchronous call: the same plan when neither was cut short.
    let got = client.get_plan_job(pb::GetPlanJobRequest { id: job.id.clone() }).await.unwrap().into_inner();
    assert_eq!(got.result, last.result);
    if last.status() == pb::JobStatus::Completed {
        let plan = client
            .plan_routes(pb::PlanRoutesRequest {
                snapshot: Some(snapshot.clone()),
                horizon: 49,
                time_limit_ms: Some(10_000),
                seed: 4,
                max_iterations: None,
                request_id: None,
                duration_s: None,
                speed: None,
            })
            .await
            .unwrap()
            .into_inner();
        if plan.status() == pb::PlanStatus::Completed {
            assert_eq!(plan.walks, result.walks);
        }
    }

    // A long solve, cancelled: the watcher gets the final `cancelled` state with the best plan so far.
    let long = pb_snapshot(&common::bench_scenarios("arl-explorefull-100r", 1).remove(0));
    let job = client
        .create_plan_job(pb::PlanRoutesRequest {
            snapshot: Some(long),
            horizon: 49,
            time_limit_ms: Some(60_000),
            seed: 1,
            max_iterations: None,
            request_id: None,
            duration_s: None,
            speed: None,
        })
        .await
        .unwrap()
        .into_inner();
    let mut stream =
        client.watch_plan_job(pb::GetPlanJobRequest { id: job.id.clone() }).await.unwrap().into_inner();
    let first = stream.message().await.unwrap().unwrap();
    assert_eq!(first.id, job.id);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let cancelled =
        client.cancel_plan_job(pb::GetPlanJobRequest { id: job.id.clone() }).await.unwrap().into_inner();
    assert_eq!(cancelled.status(), pb::JobStatus::Cancelled);
    let mut last = first;
    while let Some(event) = stream.message().await.unwrap() {
        last = event;
    }
    assert_eq!(last.status(), pb::JobStatus::Cancelled);
    assert!(last.result.is_some());

    // The REST mirror: create, read, events to the end, cancel a finished job (no change), unknown ids.
    let http = reqwest::Client::new();
    let base = format!("http://{}", server.addr);
    let body = json!({ "snapshot": json_snapshot(&snapshot), "horizon": 20, "timeLimitMs": 500, "seed": 2 });
    let job: Value =
        http.post(format!("{base}/v1/plan-jobs")).json(&body).send().await.unwrap().json().await.unwrap();
    let id = job["id"].as_str().unwrap().to_string();
    let events = http.get(format!("{base}/v1/plan-jobs/{id}/events")).send().await.unwrap();
    assert_eq!(events.headers()["content-type"], "text/event-stream");
    let events = read_sse(events, |_| false).await;
    let (name, last) = events.last().unwrap();
    assert_eq!(name, "job");
    assert!(last["status"] == "JOB_STATUS_COMPLETED" || last["status"] == "JOB_STATUS_TIME_LIMIT", "{last}");
    assert_eq!(last["result"]["walks"].as_array().unwrap().len(), snapshot.robots.len());
    let got: Value =
        http.get(format!("{base}/v1/plan-jobs/{id}")).send().await.unwrap().json().await.unwrap();
    assert_eq!(got["result"], last["result"]);
    let after: Value =
        http.delete(format!("{base}/v1/plan-jobs/{id}")).send().await.unwrap().json().await.unwrap();
    assert_eq!(after["status"], last["status"]);
    let missing = http.get(format!("{base}/v1/plan-jobs/job-999999")).send().await.unwrap();
    assert_eq!(missing.status(), 404);
    let status = client.get_plan_job(pb::GetPlanJobRequest { id: "nope".into() }).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound);
    let status = client
        .create_plan_job(pb::PlanRoutesRequest {
            snapshot: Some(snapshot),
            horizon: 0,
            time_limit_ms: None,
            seed: 0,
            max_iterations: None,
            request_id: None,
            duration_s: None,
            speed: None,
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn missions_follow_next_actions_and_stream_every_step() {
    let server = start(Limits::default()).await;
    let mut client = grpc(server.addr).await;
    let scenario = sub_map(4);
    let mut sim = Simulator::new(&scenario, Task::Coverage).unwrap();
    let start_snapshot = pb::Snapshot::from(&sim.snapshot());
    let mission = client
        .create_mission(pb::CreateMissionRequest {
            id: Some("site-a".into()),
            snapshot: Some(start_snapshot.clone()),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(mission.id, "site-a");
    assert_eq!(mission.model, "coverage-nl24-v6");
    let state = mission.state.unwrap();
    assert_eq!((state.step, state.visited, state.status()), (0, 0, pb::MissionStatus::Active));
    let mut watch = client
        .watch_mission(pb::WatchMissionRequest { id: "site-a".into(), after_event_id: None })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(watch.message().await.unwrap().unwrap().step, 0);

    // The fleet drives with NextActions, naming the mission; the simulator stands in for the robots.
    let mut rewards = Vec::new();
    for step in 1..=3u32 {
        let snapshot = pb::Snapshot::from(&sim.snapshot());
        let reply = client
            .next_actions(pb::NextActionsRequest { mission_id: Some("site-a".into()), ..request(&snapshot) })
            .await
            .unwrap()
            .into_inner();
        let event = watch.message().await.unwrap().unwrap();
        assert_eq!(event.step, step);
        // A snapshot reports where the robots stand before they move, so after `step` calls the mission
        // has seen the first `step - 1` moves.
        assert_eq!(event.visited as u32, rewards.iter().sum::<u32>(), "step {step}");
        assert_eq!(event.robots.len(), snapshot.robots.len());
        let targets: Vec<u64> = reply.actions.iter().map(|a| a.next_waypoint).collect();
        rewards.push(sim.step(&targets).unwrap().reward);
    }
    let got = client.get_mission(pb::GetMissionRequest { id: "site-a".into() }).await.unwrap().into_inner();
    assert_eq!(got.state.unwrap().step, 3);
    // A rejected request changes nothing.
    let mut bad = start_snapshot.clone();
    bad.robots[0].waypoint = 987_654_321;
    let status = client
        .next_actions(pb::NextActionsRequest { mission_id: Some("site-a".into()), ..request(&bad) })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert_eq!(
        client
            .get_mission(pb::GetMissionRequest { id: "site-a".into() })
            .await
            .unwrap()
            .into_inner()
            .state
            .unwrap()
            .step,
        3
    );
    let status = client
        .next_actions(pb::NextActionsRequest { mission_id: Some("nope".into()), ..request(&start_snapshot) })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::NotFound);

    // Invalid missions are refused naming the field; the id is taken.
    let base = pb::CreateMissionRequest { snapshot: Some(start_snapshot.clone()), ..Default::default() };
    let invalid: Vec<(pb::CreateMissionRequest, &str)> = vec![
        (pb::CreateMissionRequest { id: Some("bad id!".into()), ..base.clone() }, "id"),
        (pb::CreateMissionRequest { task: 9, ..base.clone() }, "task"),
        (pb::CreateMissionRequest { controller: 9, ..base.clone() }, "controller"),
        (pb::CreateMissionRequest { model: Some("nope".into()), ..base.clone() }, "model"),
        (
            pb::CreateMissionRequest {
                simulate: Some(pb::Simulate {
                    tick_hz: 0.0,
                    horizon: Some(10),
                    speed: None,
                    decision_hz: None,
                }),
                ..base.clone()
            },
            "simulate.tick_hz",
        ),
        (pb::CreateMissionRequest::default(), "snapshot"),
    ];
    for (req, field) in invalid {
        let status = client.create_mission(req).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{field}: {}", status.message());
        assert!(status.message().contains(field), "{field}: {}", status.message());
    }
    let taken = client
        .create_mission(pb::CreateMissionRequest { id: Some("site-a".into()), ..base.clone() })
        .await
        .unwrap_err();
    assert_eq!(taken.code(), Code::AlreadyExists, "{}", taken.message());

    // A simulated mission over REST: every step streamed as SSE until it completes.
    let http = reqwest::Client::new();
    let base = format!("http://{}", server.addr);
    let body = json!({
        "id": "sim-1",
        "snapshot": json_snapshot(&start_snapshot),
        "controller": "CONTROLLER_GREEDY",
        "simulate": { "tickHz": 50.0, "horizon": 12 },
    });
    let created = http.post(format!("{base}/v1/missions")).json(&body).send().await.unwrap();
    assert_eq!(created.status(), 200);
    let events = read_sse(http.get(format!("{base}/v1/missions/sim-1/events")).send().await.unwrap(), |e| {
        e["status"] != "MISSION_STATUS_ACTIVE"
    })
    .await;
    let last = &events.last().unwrap().1;
    assert_eq!(last["status"], "MISSION_STATUS_COMPLETED");
    assert_eq!(last["step"], 12);
    let steps: Vec<u64> = events.iter().map(|(_, e)| e["step"].as_u64().unwrap()).collect();
    assert!(steps.windows(2).all(|w| w[1] == w[0] + 1), "{steps:?}");
    // Greedy on the same scenario in our own simulator visits the same waypoints.
    assert_eq!(last["visited"].as_u64().unwrap(), common::greedy_visits(&scenario, 12));
    let status = client
        .next_actions(pb::NextActionsRequest { mission_id: Some("sim-1".into()), ..request(&start_snapshot) })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);

    let list: Value = http.get(format!("{base}/v1/missions")).send().await.unwrap().json().await.unwrap();
    let ids: Vec<&str> =
        list["missions"].as_array().unwrap().iter().map(|m| m["id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["sim-1", "site-a"]);
    let listed = client.list_missions(pb::ListMissionsRequest::default()).await.unwrap().into_inner();
    assert_eq!(listed.missions.len(), 2);

    // Deleting ends the watchers' streams with a `deleted` event; the id is gone.
    let deleted =
        client.delete_mission(pb::GetMissionRequest { id: "site-a".into() }).await.unwrap().into_inner();
    assert_eq!(deleted.state.unwrap().status(), pb::MissionStatus::Deleted);
    let mut last = None;
    while let Some(event) = watch.message().await.unwrap() {
        last = Some(event);
    }
    assert_eq!(last.unwrap().status(), pb::MissionStatus::Deleted);
    let gone = http.get(format!("{base}/v1/missions/site-a")).send().await.unwrap();
    assert_eq!(gone.status(), 404);
    let gone = http.delete(format!("{base}/v1/missions/sim-1")).send().await.unwrap();
    assert_eq!(gone.status(), 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_demo_mission_streams_progress_on_the_built_in_map() {
    let server = start(Limits::default()).await;
    server
        .planner
        .create_mission(server.planner.demo_spec(50.0).unwrap(), server.planner.deadline(None))
        .await
        .unwrap();
    let response = reqwest::get(format!("http://{}/v1/missions/demo/events", server.addr)).await.unwrap();
    let events = read_sse(response, |e| e["step"].as_u64().unwrap() >= 5).await;
    assert_eq!(events[0].1["step"], 0);
    let last = &events.last().unwrap().1;
    assert_eq!(last["robots"].as_array().unwrap().len(), 10);
    assert!(last["visited"].as_u64().unwrap() > 0, "{last}");
    assert!(last["coverage"].as_f64().unwrap() > 0.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn asynchronous_next_actions_decide_for_the_robots_that_arrived() {
    let server = start(Limits::default()).await;
    let mut client = grpc(server.addr).await;
    let http = reqwest::Client::new();
    let base = format!("http://{}", server.addr);
    let mut snapshot = pb_snapshot(&sub_map(0));
    let held: std::collections::HashSet<u64> = snapshot.robots.iter().map(|r| r.waypoint).collect();
    let neighbours = |w: u64| -> Vec<u64> {
        snapshot
            .edges
            .iter()
            .filter_map(|e| {
                if e.a == w {
                    Some(e.b)
                } else if e.b == w {
                    Some(e.a)
                } else {
                    None
                }
            })
            .collect()
    };
    // Robot 0 is on its way to a free neighbour.
    let (left, to) = (
        snapshot.robots[0].waypoint,
        *neighbours(snapshot.robots[0].waypoint).iter().find(|w| !held.contains(w)).unwrap(),
    );
    let far = snapshot
        .waypoints
        .iter()
        .map(|w| w.id)
        .find(|w| !neighbours(left).contains(w) && *w != left)
        .unwrap();
    snapshot.robots[0].committed_to = Some(to);
    let ids: Vec<u64> = snapshot.robots.iter().map(|r| r.id).collect();

    // Asked for two of the standing robots: their answers only, avoiding the committed waypoint and the
    // waypoint of the standing robot not asked.
    let asked = pb::NextActionsRequest { decide_for: vec![ids[2], ids[1]], ..request(&snapshot) };
    let answer = client.next_actions(asked.clone()).await.unwrap().into_inner();
    let robots: Vec<u64> = answer.actions.iter().map(|a| a.robot).collect();
    assert_eq!(robots, [ids[1], ids[2]]);
    let mut ends = std::collections::HashSet::from([to, snapshot.robots[3].waypoint]);
    for a in &answer.actions {
        assert!(ends.insert(a.next_waypoint), "{a:?} ends where another robot is or goes");
    }
    // The same over REST, with the JSON names.
    let mut body = json!({ "snapshot": json_snapshot(&snapshot), "decideFor": [ids[2].to_string(), ids[1]] });
    body["snapshot"]["robots"][0]["committedTo"] = json!(to);
    let rest: Value =
        http.post(format!("{base}/v1/next-actions")).json(&body).send().await.unwrap().json().await.unwrap();
    let rest_targets: Vec<u64> =
        rest["actions"].as_array().unwrap().iter().map(|a| common::rest::int(&a["nextWaypoint"])).collect();
    assert_eq!(rest_targets, answer.actions.iter().map(|a| a.next_waypoint).collect::<Vec<_>>());
    // Naming nobody decides for every robot that stands.
    let all = client.next_actions(request(&snapshot)).await.unwrap().into_inner();
    assert_eq!(all.actions.iter().map(|a| a.robot).collect::<Vec<_>>(), ids[1..]);
    assert!(all.actions.iter().all(|a| a.next_waypoint != to));

    // What is refused, naming the field.
    let refused = |req: pb::NextActionsRequest| {
        let mut client = client.clone();
        async move { client.next_actions(req).await.unwrap_err() }
    };
    for (req, field, words) in [
        (
            pb::NextActionsRequest { decide_for: vec![ids[0]], ..request(&snapshot) },
            "decide_for[0]",
            "in transit",
        ),
        (
            pb::NextActionsRequest { decide_for: vec![ids[1], 999_999], ..request(&snapshot) },
            "decide_for[1]",
            "no robot",
        ),
        (
            pb::NextActionsRequest { decide_for: vec![ids[1], ids[1]], ..request(&snapshot) },
            "decide_for[1]",
            "twice",
        ),
    ] {
        let status = refused(req).await;
        assert_eq!(status.code(), Code::InvalidArgument, "{field}");
        assert!(status.message().contains(field) && status.message().contains(words), "{}", status.message());
    }
    for (committed, words) in [(far, "not a neighbour"), (snapshot.robots[1].waypoint, "already holds robot")]
    {
        let mut bad = snapshot.clone();
        bad.robots[0].committed_to = Some(committed);
        if words == "already holds robot" {
            // Robot 1 must stand next to robot 0's waypoint for that: put it there.
            bad.robots[1].waypoint = to;
            bad.robots[0].committed_to = Some(to);
        }
        let status = refused(request(&bad)).await;
        assert_eq!(status.code(), Code::InvalidArgument);
        assert!(
            status.message().contains("snapshot.robots[0].committed_to") && status.message().contains(words),
            "{}",
            status.message()
        );
    }

    // A driven mission counts a waypoint visited when a robot arrives there, not when it sets off.
    let mut start = snapshot.clone();
    start.robots[0].committed_to = None;
    for w in &mut start.waypoints {
        w.interest = w.id == to;
    }
    client
        .create_mission(pb::CreateMissionRequest {
            id: Some("fleet".into()),
            snapshot: Some(start.clone()),
            ..Default::default()
        })
        .await
        .unwrap();
    let mut on_the_way = start.clone();
    on_the_way.robots[0].committed_to = Some(to);
    let step = |s: &pb::Snapshot| pb::NextActionsRequest {
        mission_id: Some("fleet".into()),
        decide_for: vec![ids[1]],
        ..request(s)
    };
    client.next_actions(step(&on_the_way)).await.unwrap();
    let mission =
        client.get_mission(pb::GetMissionRequest { id: "fleet".into() }).await.unwrap().into_inner();
    assert_eq!(mission.state.as_ref().unwrap().visited, 0, "visited before arriving");
    let mut arrived = start.clone();
    arrived.robots[0].waypoint = to;
    client.next_actions(step(&arrived)).await.unwrap();
    let mission =
        client.get_mission(pb::GetMissionRequest { id: "fleet".into() }).await.unwrap().into_inner();
    assert_eq!(mission.state.unwrap().visited, 1, "arrived");
    // A simulated mission moves in steps from waypoints: robots in transit are refused there.
    let status = client
        .create_mission(pb::CreateMissionRequest {
            snapshot: Some(on_the_way),
            simulate: Some(pb::Simulate { tick_hz: 10.0, horizon: Some(5), speed: None, decision_hz: None }),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().contains("committed_to"), "{}", status.message());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sites_are_offered_and_a_simulated_exploration_streams_what_it_discovers() {
    let server = start(Limits::default()).await;
    let mut client = grpc(server.addr).await;
    let http = reqwest::Client::new();
    let base = format!("http://{}", server.addr);

    // The built-in city is a site, the same over both transports; an unknown one is NOT_FOUND.
    let sites = client.list_sites(pb::ListSitesRequest {}).await.unwrap().into_inner().sites;
    let city = sites.iter().find(|s| s.name == "city").expect("the city site");
    let over_grpc = client.get_site(pb::GetSiteRequest { name: "city".into() }).await.unwrap().into_inner();
    assert_eq!((over_grpc.waypoints.len(), over_grpc.robots.len()), (city.waypoints as usize, 10));
    assert_eq!(over_grpc.edges.len(), city.edges as usize);
    let over_rest: Value =
        http.get(format!("{base}/v1/sites/city")).send().await.unwrap().json().await.unwrap();
    assert_eq!(serde_json::from_value::<pb::Snapshot>(over_rest.clone()).unwrap(), over_grpc);
    let missing = client.get_site(pb::GetSiteRequest { name: "nowhere".into() }).await.unwrap_err();
    assert_eq!(missing.code(), Code::NotFound);
    let missing = http.get(format!("{base}/v1/sites/nowhere")).send().await.unwrap();
    assert_eq!(missing.status(), 404);

    // An exploration mission simulated on it: each event lists what its step discovered, each waypoint
    // once, and the robots only ever stand on, and visit, discovered waypoints.
    let create = |id: &str, task: &str| {
        json!({
            "id": id,
            "snapshot": over_rest.clone(),
            "task": task,
            "controller": "CONTROLLER_GREEDY",
            "simulate": { "tickHz": 50.0, "horizon": 15 },
        })
    };
    for (id, task) in [("explore", "TASK_EXPLORATION"), ("cover", "TASK_COVERAGE")] {
        let created = http.post(format!("{base}/v1/missions")).json(&create(id, task)).send().await.unwrap();
        assert_eq!(created.status(), 200, "{id}");
    }
    let ids = |e: &Value, field: &str| -> Vec<u64> {
        e[field].as_array().map(|a| a.iter().map(common::rest::int).collect()).unwrap_or_default()
    };
    let events = read_sse(
        http.get(format!("{base}/v1/missions/explore/events?afterEventId=0")).send().await.unwrap(),
        |e| e["status"] != "MISSION_STATUS_ACTIVE",
    )
    .await;
    assert_eq!(events.last().unwrap().1["step"], 15);
    let mut known = std::collections::HashSet::new();
    for (i, (_, e)) in events.iter().enumerate() {
        for w in ids(e, "newlyDiscovered") {
            assert!(known.insert(w), "waypoint {w} discovered twice (event {i})");
        }
        for w in ids(e, "newlyVisited") {
            assert!(known.contains(&w), "waypoint {w} visited undiscovered (event {i})");
        }
        for r in e["robots"].as_array().unwrap() {
            assert!(known.contains(&common::rest::int(&r["waypoint"])), "a robot off the known graph: {r}");
        }
    }
    assert!(!ids(&events[0].1, "newlyDiscovered").is_empty(), "the start discovers the robots' surroundings");
    assert!(known.len() > ids(&events[0].1, "newlyDiscovered").len(), "the robots discovered nothing");
    assert!(known.len() < over_grpc.waypoints.len(), "15 steps discovered the whole city");
    // Coverage knows the whole site from the start: no event lists discoveries.
    let events = read_sse(
        http.get(format!("{base}/v1/missions/cover/events?afterEventId=0")).send().await.unwrap(),
        |e| e["status"] != "MISSION_STATUS_ACTIVE",
    )
    .await;
    assert!(events.iter().all(|(_, e)| ids(e, "newlyDiscovered").is_empty()));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_token_guards_every_operation_but_health() {
    let token = "s3cret-token-for-tests";
    let server = start_with(Limits::default(), Some(token)).await;
    let snapshot = pb_snapshot(&sub_map(0));
    let mut client = grpc(server.addr).await;
    let status = client.next_actions(request(&snapshot)).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated);
    let mut wrong = tonic::Request::new(request(&snapshot));
    wrong.metadata_mut().insert("authorization", "Bearer not-the-token-at-all".parse().unwrap());
    assert_eq!(client.next_actions(wrong).await.unwrap_err().code(), Code::Unauthenticated);
    let mut right = tonic::Request::new(request(&snapshot));
    right.metadata_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
    assert_eq!(client.next_actions(right).await.unwrap().into_inner().actions.len(), 4);
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", server.addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    assert!(health.check(tonic_health::pb::HealthCheckRequest { service: String::new() }).await.is_ok());

    let http = reqwest::Client::new();
    let base = format!("http://{}", server.addr);
    for path in ["/healthz", "/readyz"] {
        assert_eq!(http.get(format!("{base}{path}")).send().await.unwrap().status(), 200, "{path}");
    }
    for path in ["/v1/models", "/metrics", "/v1/missions"] {
        let response = http.get(format!("{base}{path}")).send().await.unwrap();
        assert_eq!(response.status(), 401, "{path}");
        let body: Value = response.json().await.unwrap();
        assert_eq!(body["error"]["code"], "UNAUTHENTICATED");
        let ok = http.get(format!("{base}{path}")).bearer_auth(token).send().await.unwrap();
        assert_eq!(ok.status(), 200, "{path}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deadlines_metrics_openapi_and_health_transitions() {
    let server = start(Limits::default()).await;
    let http = reqwest::Client::new();
    let base = format!("http://{}", server.addr);
    let snapshot = pb_snapshot(&sub_map(5));
    // A deadline that has passed when a worker picks the request up: DEADLINE_EXCEEDED, no answer.
    let input = covplan::service::SnapshotInput::from(
        &Simulator::new(&sub_map(5), Task::Coverage).unwrap().snapshot(),
    );
    let spec = covplan::service::api::NextActionsSpec { snapshot: input, ..Default::default() };
    let late = server.planner.next_actions(spec, Instant::now()).await.unwrap_err();
    assert!(matches!(late, covplan::service::ServiceError::DeadlineExceeded(_)), "{late}");
    // REST deadlines are 100 ms to an hour: shorter ones would fail on scheduling noise alone.
    let short = http
        .post(format!("{base}/v1/next-actions"))
        .header("x-timeout-ms", "0")
        .json(&json!({ "snapshot": json_snapshot(&snapshot) }))
        .send()
        .await
        .unwrap();
    assert_eq!(short.status(), 400);
    let bad = http
        .post(format!("{base}/v1/next-actions"))
        .header("x-timeout-ms", "soon")
        .json(&json!({ "snapshot": json_snapshot(&snapshot) }))
        .send()
        .await
        .unwrap();
    assert_eq!(bad.status(), 400);
    assert_eq!(bad.json::<Value>().await.unwrap()["error"]["field"], "X-Timeout-Ms");
    // A solve asked for 20 s under a 1 s grpc-timeout stops in time, with its best plan so far.
    let mut client = grpc(server.addr).await;
    let long = pb_snapshot(&common::bench_scenarios("arl-explorefull-100r", 1).remove(0));
    let mut req = tonic::Request::new(pb::PlanRoutesRequest {
        snapshot: Some(long),
        horizon: 49,
        time_limit_ms: Some(20_000),
        seed: 0,
        max_iterations: None,
        request_id: None,
        duration_s: None,
        speed: None,
    });
    req.set_timeout(Duration::from_secs(1));
    let started = Instant::now();
    let outcome = client.plan_routes(req).await;
    match outcome {
        // Stopped by the deadline, or (an optimised build on a quiet machine) done with its default
        // iteration budget before it.
        Ok(plan) => {
            let status = plan.into_inner().status();
            assert!(
                status == pb::PlanStatus::TimeLimit
                    || (status == pb::PlanStatus::Completed && started.elapsed() < Duration::from_secs(1)),
                "{status:?} after {:?}",
                started.elapsed()
            );
        }
        // The server's answer, or, on a loaded machine where the low-priority solve answers a little
        // late, the client's own timer; either way the call ends at its deadline.
        Err(status) => assert!(
            status.code() == Code::DeadlineExceeded
                || (status.code() == Code::Cancelled && status.message().contains("Timeout")),
            "{status:?}"
        ),
    }
    assert!(started.elapsed() < Duration::from_secs(10), "the deadline was ignored");
    // And the server stopped solving then, instead of running the 20 s it was asked for.
    let stopping = Instant::now();
    while server.planner.plans_in_flight() > 0 {
        assert!(stopping.elapsed() < Duration::from_secs(5), "the solve outlived its deadline");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }

    // Metrics count what was answered.
    client.next_actions(request(&snapshot)).await.unwrap();
    let text = http.get(format!("{base}/metrics")).send().await.unwrap().text().await.unwrap();
    for needle in [
        "covplan_requests_total{operation=\"NextActions\",transport=\"grpc\",code=\"Ok\"} 1",
        "covplan_requests_total{operation=\"POST /v1/next-actions\",transport=\"http\",code=\"400\"} 2",
        "covplan_request_duration_seconds_bucket{",
        "covplan_inference_duration_seconds_count{model=\"coverage-nl24-v6\"}",
        "covplan_queue_depth",
        "covplan_plan_jobs_active 0",
        "covplan_missions 0",
    ] {
        assert!(text.contains(needle), "{needle} missing from\n{text}");
    }

    // The served OpenAPI document is the one generated from the proto and the route table (whose
    // coverage of the proto `tests/contract.rs` checks).
    let doc: Value = http.get(format!("{base}/openapi.json")).send().await.unwrap().json().await.unwrap();
    assert_eq!(doc, covplan::service::http::openapi_document().unwrap());

    // Health: SERVING now, NOT_SERVING (and /readyz 503) once the planner shuts down.
    let channel = tonic::transport::Channel::from_shared(base.clone()).unwrap().connect().await.unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let check = |service: &str| tonic_health::pb::HealthCheckRequest { service: service.into() };
    use tonic_health::pb::health_check_response::ServingStatus;
    assert_eq!(
        health.check(check("covplan.v1.Planner")).await.unwrap().into_inner().status,
        ServingStatus::Serving as i32
    );
    server.planner.shutdown();
    tokio::time::sleep(Duration::from_millis(100)).await;
    for service in ["covplan.v1.Planner", ""] {
        assert_eq!(
            health.check(check(service)).await.unwrap().into_inner().status,
            ServingStatus::NotServing as i32
        );
    }
    assert_eq!(http.get(format!("{base}/readyz")).send().await.unwrap().status(), 503);
    let refused = client
        .create_plan_job(pb::PlanRoutesRequest {
            snapshot: Some(snapshot),
            horizon: 5,
            time_limit_ms: None,
            seed: 0,
            max_iterations: None,
            request_id: None,
            duration_s: None,
            speed: None,
        })
        .await
        .unwrap_err();
    assert_eq!(refused.code(), Code::Unavailable);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_cancels_jobs_with_a_final_event_and_returns_in_time() {
    let mut server = start(Limits::default()).await;
    let mut client = grpc(server.addr).await;
    let long = pb_snapshot(&common::bench_scenarios("arl-explorefull-100r", 1).remove(0));
    let job = client
        .create_plan_job(pb::PlanRoutesRequest {
            snapshot: Some(long),
            horizon: 49,
            time_limit_ms: Some(120_000),
            seed: 0,
            max_iterations: None,
            request_id: None,
            duration_s: None,
            speed: None,
        })
        .await
        .unwrap()
        .into_inner();
    let mut stream = client.watch_plan_job(pb::GetPlanJobRequest { id: job.id }).await.unwrap().into_inner();
    stream.message().await.unwrap().unwrap();
    let started = Instant::now();
    server.shutdown.take().unwrap().send(()).unwrap();
    let mut last = None;
    while let Ok(Some(event)) = stream.message().await {
        last = Some(event);
    }
    assert_eq!(last.unwrap().status(), pb::JobStatus::Cancelled);
    tokio::time::timeout(Duration::from_secs(6), &mut server.handle)
        .await
        .expect("serve returned")
        .unwrap()
        .unwrap();
    assert!(started.elapsed() < Duration::from_secs(6));
}

/// A valid snapshot with one random corruption that validation must catch.
fn corrupt(good: &pb::Snapshot, rng: &mut impl rand::Rng) -> pb::Snapshot {
    let mut s = good.clone();
    let n = s.waypoints.len();
    match rng.random_range(0..9) {
        0 => {
            let r = rng.random_range(0..s.robots.len());
            s.robots[r].waypoint = 1_000_000 + rng.random_range(0..1000);
        }
        1 => {
            let w = s.waypoints[rng.random_range(0..n)];
            s.waypoints.push(w);
        }
        2 => {
            let a = s.waypoints[rng.random_range(0..n)].id;
            s.edges.push(pb::Edge { a, b: 2_000_000 + rng.random_range(0..1000), length: None });
        }
        3 => {
            s.waypoints[rng.random_range(0..n)].x =
                [f64::NAN, f64::INFINITY, f64::NEG_INFINITY][rng.random_range(0..3)]
        }
        4 => s.waypoints[rng.random_range(0..n)].y = f64::NAN,
        5 => s.waypoints.clear(),
        6 => {
            let r = s.robots[0];
            s.robots.push(pb::Robot {
                id: r.id,
                waypoint: s.waypoints[rng.random_range(0..n)].id,
                committed_to: None,
            });
        }
        7 => {
            let w = s.robots[0].waypoint;
            s.robots[1].waypoint = w;
        }
        _ => {
            let i = rng.random_range(0..n);
            let a = s.waypoints[i].id;
            s.edges.push(pb::Edge { a, b: a, length: None });
        }
    }
    s
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_thousand_malformed_requests_are_all_rejected_and_the_service_stays_ready() {
    use rand::{Rng, SeedableRng};
    let server = start(Limits::default()).await;
    let mut client = grpc(server.addr).await;
    let http = reqwest::Client::new();
    let url = format!("http://{}/v1/next-actions", server.addr);
    let good = pb_snapshot(&sub_map(6));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for i in 0..1000 {
        if i % 2 == 0 {
            let status = client.next_actions(request(&corrupt(&good, &mut rng))).await.unwrap_err();
            assert_eq!(status.code(), Code::InvalidArgument, "request {i}: {}", status.message());
        } else {
            // REST also gets corruptions of the JSON itself: cut short, wrong types, unknown fields.
            let mut body = json!({ "snapshot": json_snapshot(&corrupt(&good, &mut rng)) }).to_string();
            match rng.random_range(0..4) {
                0 => body.truncate(rng.random_range(0..body.len())),
                1 => body = body.replacen("\"x\":", "\"x\":\"", 1),
                2 => body = body.replacen("\"robots\"", "\"robotz\"", 1),
                _ => {}
            }
            // NaN and infinity travel as proto3 JSON's strings and are rejected as non-finite positions.
            let response =
                http.post(&url).header("content-type", "application/json").body(body).send().await.unwrap();
            assert_eq!(response.status(), 400, "request {i}");
            let error: Value = response.json().await.unwrap();
            assert_eq!(error["error"]["code"], "INVALID_ARGUMENT");
        }
    }
    assert_eq!(http.get(format!("http://{}/readyz", server.addr)).send().await.unwrap().status(), 200);
    assert_eq!(
        client.next_actions(request(&good)).await.unwrap().into_inner().actions.len(),
        good.robots.len()
    );
}
