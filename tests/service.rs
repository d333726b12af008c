//! The planning service end to end: an in-process server on 127.0.0.1:0 driven by a real tonic client and
//! a real HTTP client, for every RPC and route: answers, parity between the transports, validation errors,
//! health, reflection and the in-flight bound.

use std::sync::Arc;

use covplan::core::sim::resolve_moves;
use covplan::core::{Scenario, Simulator, Task};
use covplan::service::grpc::pb;
use covplan::service::grpc::pb::planner_client::PlannerClient;
use covplan::service::{Limits, Planner};
use tonic::Code;

mod common;

struct Server {
    addr: std::net::SocketAddr,
    _shutdown: tokio::sync::oneshot::Sender<()>,
}

async fn start(limits: Limits) -> Server {
    let planner = Arc::new(Planner::new(None, 2, limits).unwrap());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(covplan::service::serve(listener, planner, async {
        let _ = rx.await;
    }));
    Server { addr, _shutdown: tx }
}

fn sub_map(index: usize) -> Scenario {
    common::bench_scenarios("arl-sub-4r", index + 1).remove(index)
}

/// The scenario's start as a protobuf snapshot.
fn pb_snapshot(s: &Scenario) -> pb::Snapshot {
    pb::Snapshot::from(&Simulator::new(s, Task::Coverage).unwrap().snapshot())
}

fn json_snapshot(s: &pb::Snapshot) -> serde_json::Value {
    serde_json::json!({
        "waypoints": s.waypoints.iter().map(|w| serde_json::json!({
            "id": w.id, "x": w.x, "y": w.y, "interest": w.interest, "frontier": w.frontier
        })).collect::<Vec<_>>(),
        "edges": s.edges.iter().map(|e| serde_json::json!({"a": e.a, "b": e.b})).collect::<Vec<_>>(),
        "robots": s.robots.iter().map(|r| serde_json::json!({"id": r.id, "waypoint": r.waypoint})).collect::<Vec<_>>(),
    })
}

async fn grpc(addr: std::net::SocketAddr) -> PlannerClient<tonic::transport::Channel> {
    PlannerClient::connect(format!("http://{addr}")).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn next_actions_over_grpc_and_rest_agree_and_are_conflict_free() {
    let server = start(Limits::default()).await;
    let mut client = grpc(server.addr).await;
    let http = reqwest::Client::new();
    for index in [0, 7] {
        let snapshot = pb_snapshot(&sub_map(index));
        let reply = client
            .next_actions(pb::NextActionsRequest { snapshot: Some(snapshot.clone()), model: String::new() })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(reply.model, "coverage-nl19");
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
            assert_eq!(b["next_waypoint"].as_u64().unwrap(), a.next_waypoint);
            assert_eq!(b["held_back"].as_bool().unwrap(), a.held_back);
            for (x, y) in a.candidates.iter().zip(b["candidates"].as_array().unwrap()) {
                assert_eq!(y["score"].as_f64().unwrap() as f32, x.score);
            }
        }
        assert_eq!(rest["model"], reply.model);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_are_rejected_naming_the_field() {
    let server = start(Limits { max_robots: 3, ..Limits::default() }).await;
    let mut client = grpc(server.addr).await;
    let four = pb_snapshot(&sub_map(1));
    let mut good = four.clone();
    good.robots.truncate(2);
    let mut cases: Vec<(pb::NextActionsRequest, &str)> =
        vec![(pb::NextActionsRequest { snapshot: None, model: String::new() }, "snapshot")];
    let mut dangling = good.clone();
    dangling.edges.push(pb::Edge { a: good.waypoints[0].id, b: 999_999 });
    cases.push((pb::NextActionsRequest { snapshot: Some(dangling), model: String::new() }, "snapshot.edges"));
    let mut duplicate = good.clone();
    duplicate.waypoints.push(duplicate.waypoints[3]);
    cases.push((
        pb::NextActionsRequest { snapshot: Some(duplicate), model: String::new() },
        "snapshot.waypoints",
    ));
    let mut lost = good.clone();
    lost.robots[0].waypoint = 123_456_789;
    cases.push((pb::NextActionsRequest { snapshot: Some(lost), model: String::new() }, "snapshot.robots"));
    let mut nan = good.clone();
    nan.waypoints[2].x = f64::NAN;
    cases.push((pb::NextActionsRequest { snapshot: Some(nan), model: String::new() }, "snapshot"));
    cases.push((
        pb::NextActionsRequest { snapshot: Some(good.clone()), model: "no-such-model".into() },
        "model",
    ));
    // Four robots, over this server's limit of three.
    cases.push((
        pb::NextActionsRequest { snapshot: Some(four.clone()), model: String::new() },
        "snapshot.robots",
    ));
    let mut empty = good.clone();
    empty.waypoints.clear();
    cases
        .push((pb::NextActionsRequest { snapshot: Some(empty), model: String::new() }, "snapshot.waypoints"));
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
    for name in ["coverage-nl19", "exploration-nl19", "coverage-linear19"] {
        let m = models.iter().find(|m| m.name == name).unwrap_or_else(|| panic!("{name} missing"));
        assert_eq!(m.k, 19);
        assert!(serde_json::from_str::<serde_json::Value>(&m.manifest_json).is_ok());
    }

    let http = reqwest::Client::new();
    for path in ["/healthz", "/readyz", "/v1/models"] {
        let response = http.get(format!("http://{}{path}", server.addr)).send().await.unwrap();
        assert_eq!(response.status(), 200, "{path}");
    }
    for (method, path) in covplan::service::http::ROUTES {
        // Every documented route exists (a wrong method or path would be 404 or 405 before the body is read).
        let url = format!("http://{}{path}", server.addr);
        let response = match *method {
            "GET" => http.get(&url).send().await.unwrap(),
            _ => http.post(&url).body("{}").send().await.unwrap(),
        };
        assert!(
            response.status() == 200 || response.status() == 400,
            "{method} {path}: {}",
            response.status()
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plan_routes_and_the_in_flight_bound() {
    let server = start(Limits { max_in_flight: 1, ..Limits::default() }).await;
    let mut client = grpc(server.addr).await;
    let snapshot = pb_snapshot(&sub_map(2));
    let plan = client
        .plan_routes(pb::PlanRoutesRequest {
            snapshot: Some(snapshot.clone()),
            horizon: 49,
            time_limit_ms: 300,
            seed: 1,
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
    assert!(plan.status == "completed" || plan.status == "time_limit");

    // A horizon of zero is refused before any work.
    let status = client
        .plan_routes(pb::PlanRoutesRequest {
            snapshot: Some(snapshot.clone()),
            horizon: 0,
            time_limit_ms: 0,
            seed: 0,
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().contains("horizon"));

    // With one slot, a second request while a long solve runs is refused at once, over both transports.
    // The whole-map 100-robot instance needs more than its time limit, so the solve holds the slot.
    let mut busy = client.clone();
    let long = pb_snapshot(&common::bench_scenarios("arl-explorefull-100r", 1).remove(0));
    let running = tokio::spawn(async move {
        busy.plan_routes(pb::PlanRoutesRequest {
            snapshot: Some(long),
            horizon: 49,
            time_limit_ms: 1500,
            seed: 2,
        })
        .await
    });
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let status = client
        .next_actions(pb::NextActionsRequest { snapshot: Some(snapshot.clone()), model: String::new() })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted);
    let response = reqwest::Client::new()
        .post(format!("http://{}/v1/plans", server.addr))
        .json(&serde_json::json!({ "snapshot": json_snapshot(&snapshot), "horizon": 10 }))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 429);
    assert!(running.await.unwrap().is_ok());
}
