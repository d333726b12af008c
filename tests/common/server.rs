//! An in-process planning server on 127.0.0.1:0 for the service and hostile-client tests, and the
//! snapshots they send.

use std::sync::Arc;

use covplan::core::{Scenario, Simulator, Task};
use covplan::service::grpc::pb;
use covplan::service::grpc::pb::planner_client::PlannerClient;
use covplan::service::{ConnectionLimits, Limits, Planner};
use serde_json::{Value, json};

pub(crate) struct Server {
    pub(crate) addr: std::net::SocketAddr,
    pub(crate) planner: Arc<Planner>,
    pub(crate) shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    pub(crate) handle: tokio::task::JoinHandle<std::io::Result<()>>,
}

/// A server with `limits`, `connections` and an optional bearer token.
pub(crate) async fn start_full(limits: Limits, connections: ConnectionLimits, token: Option<&str>) -> Server {
    let planner = Arc::new(Planner::new(None, 2, limits).unwrap());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let handle = tokio::spawn(covplan::service::serve_with(
        listener,
        planner.clone(),
        token.map(str::to_string),
        connections,
        async {
            let _ = rx.await;
        },
    ));
    Server { addr, planner, shutdown: Some(tx), handle }
}

pub(crate) async fn start_with(limits: Limits, token: Option<&str>) -> Server {
    start_full(limits, ConnectionLimits::default(), token).await
}

pub(crate) async fn start(limits: Limits) -> Server {
    start_with(limits, None).await
}

pub(crate) fn request(snapshot: &pb::Snapshot) -> pb::NextActionsRequest {
    pb::NextActionsRequest { snapshot: Some(snapshot.clone()), ..Default::default() }
}

pub(crate) async fn grpc(addr: std::net::SocketAddr) -> PlannerClient<tonic::transport::Channel> {
    PlannerClient::connect(format!("http://{addr}")).await.unwrap()
}

pub(crate) fn sub_map(index: usize) -> Scenario {
    super::bench_scenarios("arl-sub-4r", index + 1).remove(index)
}

/// The scenario's start as a protobuf snapshot.
pub(crate) fn pb_snapshot(s: &Scenario) -> pb::Snapshot {
    pb::Snapshot::from(&Simulator::new(s, Task::Coverage).unwrap().snapshot())
}

/// A double in the proto3 JSON mapping: non-finite values as the strings `NaN`, `Infinity`, `-Infinity`.
fn json_double(v: f64) -> Value {
    match v {
        v if v.is_nan() => json!("NaN"),
        f64::INFINITY => json!("Infinity"),
        f64::NEG_INFINITY => json!("-Infinity"),
        v => json!(v),
    }
}

/// A protobuf snapshot in the REST JSON form.
pub(crate) fn json_snapshot(s: &pb::Snapshot) -> Value {
    json!({
        "waypoints": s.waypoints.iter().map(|w| json!({
            "id": w.id, "x": json_double(w.x), "y": json_double(w.y), "interest": w.interest, "frontier": w.frontier
        })).collect::<Vec<_>>(),
        "edges": s.edges.iter().map(|e| json!({"a": e.a, "b": e.b})).collect::<Vec<_>>(),
        "robots": s.robots.iter().map(|r| json!({"id": r.id, "waypoint": r.waypoint})).collect::<Vec<_>>(),
    })
}
