//! The REST transport: JSON bodies (the protobuf field names) to and from the internal API, and
//! [`ServiceError`] to HTTP statuses with a JSON error body (the one place that mapping lives).

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, Path, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;

use super::api::{Planner, RoutePlan, ServiceError, SnapshotInput};
use super::jobs::JobState;
use super::missions::{MissionEvent, MissionInfo, MissionSpec, SimulateSpec};
use crate::core::{RobotState, WaypointState};

impl IntoResponse for ServiceError {
    fn into_response(self) -> Response {
        let (status, code, field) = match &self {
            ServiceError::InvalidArgument { field, .. } => {
                (StatusCode::BAD_REQUEST, "INVALID_ARGUMENT", Some(field.clone()))
            }
            ServiceError::NotFound(_) => (StatusCode::NOT_FOUND, "NOT_FOUND", None),
            ServiceError::ResourceExhausted(_) => (StatusCode::TOO_MANY_REQUESTS, "RESOURCE_EXHAUSTED", None),
            ServiceError::Unauthenticated(_) => (StatusCode::UNAUTHORIZED, "UNAUTHENTICATED", None),
            ServiceError::DeadlineExceeded(_) => (StatusCode::GATEWAY_TIMEOUT, "DEADLINE_EXCEEDED", None),
            ServiceError::Unavailable(_) => (StatusCode::SERVICE_UNAVAILABLE, "UNAVAILABLE", None),
            ServiceError::Internal(_) => (StatusCode::INTERNAL_SERVER_ERROR, "INTERNAL", None),
        };
        let body = json!({ "error": { "code": code, "field": field, "message": self.to_string() } });
        (status, Json(body)).into_response()
    }
}

/// Parses a JSON body; errors name the path of the offending field.
fn parse<T: DeserializeOwned>(body: &Bytes) -> Result<T, ServiceError> {
    let mut de = serde_json::Deserializer::from_slice(body);
    serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        ServiceError::InvalidArgument {
            field: if path == "." { "body".into() } else { path },
            reason: e.into_inner().to_string(),
        }
    })
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct WaypointJson {
    id: u64,
    x: f64,
    y: f64,
    #[serde(default)]
    interest: bool,
    #[serde(default)]
    frontier: bool,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct EdgeJson {
    a: u64,
    b: u64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RobotJson {
    id: u64,
    waypoint: u64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SnapshotJson {
    waypoints: Vec<WaypointJson>,
    #[serde(default)]
    edges: Vec<EdgeJson>,
    robots: Vec<RobotJson>,
}

impl SnapshotJson {
    fn input(self) -> SnapshotInput {
        SnapshotInput {
            waypoints: self
                .waypoints
                .into_iter()
                .map(|w| WaypointState {
                    id: w.id,
                    position: [w.x, w.y],
                    interest: w.interest,
                    frontier: w.frontier,
                })
                .collect(),
            edges: self.edges.into_iter().map(|e| (e.a, e.b)).collect(),
            robots: self.robots.into_iter().map(|r| RobotState { id: r.id, waypoint: r.waypoint }).collect(),
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct NextActionsJson {
    snapshot: SnapshotJson,
    #[serde(default)]
    model: String,
    #[serde(default)]
    mission_id: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SimulateJson {
    tick_hz: f64,
    #[serde(default)]
    horizon: u32,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CreateMissionJson {
    #[serde(default)]
    id: String,
    snapshot: SnapshotJson,
    #[serde(default)]
    task: String,
    #[serde(default)]
    controller: String,
    #[serde(default)]
    model: String,
    #[serde(default)]
    simulate: Option<SimulateJson>,
}

/// The request's deadline from its `X-Timeout-Ms` header (the server's default without one).
fn deadline_of(planner: &Planner, headers: &HeaderMap) -> Result<Instant, ServiceError> {
    let Some(value) = headers.get("x-timeout-ms") else {
        return Ok(planner.deadline(None));
    };
    let ms: u64 = value.to_str().ok().and_then(|v| v.trim().parse().ok()).ok_or_else(|| {
        ServiceError::InvalidArgument {
            field: "X-Timeout-Ms".into(),
            reason: "expected a whole number of milliseconds".into(),
        }
    })?;
    Ok(planner.deadline(Some(Duration::from_millis(ms))))
}

fn walks_json(plan: &RoutePlan) -> Vec<Value> {
    plan.walks.iter().map(|(robot, waypoints)| json!({ "robot": robot, "waypoints": waypoints })).collect()
}

fn job_json(job: JobState) -> Value {
    json!({
        "id": job.id,
        "status": job.status.name(),
        "best_stops": job.best_stops,
        "iterations": job.iterations,
        "elapsed_ms": job.elapsed.as_secs_f64() * 1e3,
        "result": job.result.map(|plan| json!({
            "walks": walks_json(&plan),
            "covered": plan.covered,
            "upper_bound": plan.upper_bound,
        })),
        "error": job.error.unwrap_or_default(),
    })
}

fn event_json(e: MissionEvent) -> Value {
    let robots: Vec<Value> =
        e.robots.iter().map(|(robot, waypoint)| json!({ "robot": robot, "waypoint": waypoint })).collect();
    json!({
        "mission_id": e.mission_id,
        "step": e.step,
        "visited": e.visited,
        "remaining": e.remaining,
        "coverage": e.coverage,
        "robots": robots,
        "newly_visited": e.newly_visited,
        "status": e.status.name(),
    })
}

fn mission_json(m: MissionInfo) -> Value {
    json!({
        "id": m.id,
        "task": m.task,
        "controller": m.controller,
        "model": m.model,
        "simulated": m.simulated,
        "state": event_json(m.state),
    })
}

/// A Server-Sent Events response: one `event` per item, JSON data, keep-alive comments.
fn sse<T: Send + 'static>(
    rx: tokio::sync::mpsc::Receiver<T>,
    name: &'static str,
    f: fn(T) -> Value,
) -> Response {
    let stream = ReceiverStream::new(rx).map(move |item| Event::default().event(name).json_data(f(item)));
    Sse::new(stream).keep_alive(KeepAlive::default()).into_response()
}

#[derive(Debug, Serialize)]
struct CandidateJson {
    waypoint: u64,
    score: f32,
    probability: f32,
}

#[derive(Debug, Serialize)]
struct ActionJson {
    robot: u64,
    next_waypoint: u64,
    candidates: Vec<CandidateJson>,
    held_back: bool,
}

#[derive(Debug, Serialize)]
struct NextActionsOut {
    actions: Vec<ActionJson>,
    model: String,
    model_version: String,
    elapsed_ms: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PlanRoutesJson {
    snapshot: SnapshotJson,
    horizon: u32,
    #[serde(default)]
    time_limit_ms: u32,
    #[serde(default)]
    seed: u64,
}

async fn next_actions(
    State(planner): State<Arc<Planner>>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Response, ServiceError> {
    let deadline = deadline_of(&planner, &headers)?;
    let req: NextActionsJson = parse(&body)?;
    let out =
        planner.next_actions(req.snapshot.input(), Some(&req.model), Some(&req.mission_id), deadline).await?;
    Ok(Json(NextActionsOut {
        actions: out
            .actions
            .into_iter()
            .map(|a| ActionJson {
                robot: a.robot,
                next_waypoint: a.next_waypoint,
                candidates: a
                    .candidates
                    .into_iter()
                    .map(|(waypoint, score, probability)| CandidateJson { waypoint, score, probability })
                    .collect(),
                held_back: a.held_back,
            })
            .collect(),
        model: out.model,
        model_version: out.model_version,
        elapsed_ms: out.elapsed.as_secs_f64() * 1e3,
    })
    .into_response())
}

async fn plan_routes(
    State(planner): State<Arc<Planner>>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Response, ServiceError> {
    let deadline = deadline_of(&planner, &headers)?;
    let req: PlanRoutesJson = parse(&body)?;
    let limit = (req.time_limit_ms > 0).then(|| Duration::from_millis(u64::from(req.time_limit_ms)));
    let plan = planner.plan_routes(req.snapshot.input(), req.horizon, limit, req.seed, deadline).await?;
    Ok(Json(json!({
        "walks": walks_json(&plan),
        "covered": plan.covered,
        "upper_bound": plan.upper_bound,
        "status": plan.status,
        "elapsed_ms": plan.elapsed.as_secs_f64() * 1e3,
    }))
    .into_response())
}

async fn create_plan_job(State(planner): State<Arc<Planner>>, body: Bytes) -> Result<Response, ServiceError> {
    let req: PlanRoutesJson = parse(&body)?;
    let limit = (req.time_limit_ms > 0).then(|| Duration::from_millis(u64::from(req.time_limit_ms)));
    let job = planner.create_plan_job(req.snapshot.input(), req.horizon, limit, req.seed)?;
    Ok(Json(job_json(job)).into_response())
}

async fn get_plan_job(
    State(planner): State<Arc<Planner>>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    Ok(Json(job_json(planner.get_plan_job(&id)?)).into_response())
}

async fn cancel_plan_job(
    State(planner): State<Arc<Planner>>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    Ok(Json(job_json(planner.cancel_plan_job(&id).await?)).into_response())
}

async fn plan_job_events(
    State(planner): State<Arc<Planner>>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    Ok(sse(planner.watch_plan_job(&id)?, "job", job_json))
}

async fn create_mission(State(planner): State<Arc<Planner>>, body: Bytes) -> Result<Response, ServiceError> {
    let req: CreateMissionJson = parse(&body)?;
    let spec = MissionSpec {
        id: (!req.id.is_empty()).then_some(req.id),
        snapshot: req.snapshot.input(),
        task: req.task,
        controller: req.controller,
        model: req.model,
        simulate: req.simulate.map(|s| SimulateSpec { tick_hz: s.tick_hz, horizon: s.horizon }),
        repeat: false,
    };
    Ok(Json(mission_json(planner.create_mission(spec)?)).into_response())
}

async fn list_missions(State(planner): State<Arc<Planner>>) -> Response {
    let missions: Vec<Value> = planner.list_missions().into_iter().map(mission_json).collect();
    Json(json!({ "missions": missions })).into_response()
}

async fn get_mission(
    State(planner): State<Arc<Planner>>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    Ok(Json(mission_json(planner.get_mission(&id)?)).into_response())
}

async fn delete_mission(
    State(planner): State<Arc<Planner>>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    Ok(Json(mission_json(planner.delete_mission(&id)?)).into_response())
}

async fn mission_events(
    State(planner): State<Arc<Planner>>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    Ok(sse(planner.watch_mission(&id)?, "step", event_json))
}

async fn metrics(State(planner): State<Arc<Planner>>) -> Response {
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")], planner.metrics_text())
        .into_response()
}

/// The OpenAPI 3 document of the REST API (hand-written; `tests/service.rs` checks it lists every route).
pub const OPENAPI: &str = include_str!("openapi.json");

async fn list_models(State(planner): State<Arc<Planner>>) -> Response {
    let (models, default) = planner.models();
    let models: Vec<_> = models
        .iter()
        .enumerate()
        .map(|(i, m)| {
            json!({
                "name": m.name,
                "version": m.version,
                "task": m.task,
                "architecture": m.architecture,
                "k": m.k,
                "parameters": m.parameters,
                "is_default": i == default,
                "manifest_json": m.manifest,
            })
        })
        .collect();
    Json(json!({ "models": models })).into_response()
}

/// Ready once the models are loaded (the planner exists only then); 503 once shutting down.
async fn readyz(State(planner): State<Arc<Planner>>) -> Response {
    if planner.is_shutting_down() {
        return (StatusCode::SERVICE_UNAVAILABLE, Json(json!({ "status": "shutting_down" }))).into_response();
    }
    let (models, default) = planner.models();
    Json(json!({ "status": "ready", "default_model": models[default].name })).into_response()
}

/// Every REST route as `(method, path, the RPC it mirrors or "")`, for the docs and the tests.
pub const ROUTES: &[(&str, &str, &str)] = &[
    ("POST", "/v1/next-actions", "NextActions"),
    ("POST", "/v1/plans", "PlanRoutes"),
    ("POST", "/v1/plan-jobs", "CreatePlanJob"),
    ("GET", "/v1/plan-jobs/{id}", "GetPlanJob"),
    ("GET", "/v1/plan-jobs/{id}/events", "WatchPlanJob"),
    ("DELETE", "/v1/plan-jobs/{id}", "CancelPlanJob"),
    ("POST", "/v1/missions", "CreateMission"),
    ("GET", "/v1/missions", "ListMissions"),
    ("GET", "/v1/missions/{id}", "GetMission"),
    ("DELETE", "/v1/missions/{id}", "DeleteMission"),
    ("GET", "/v1/missions/{id}/events", "WatchMission"),
    ("GET", "/v1/models", "ListModels"),
    ("GET", "/healthz", ""),
    ("GET", "/readyz", ""),
    ("GET", "/metrics", ""),
    ("GET", "/openapi.json", ""),
];

/// The REST router over `planner`.
pub fn router(planner: Arc<Planner>) -> Router {
    let limit = planner.limits().max_request_bytes;
    Router::new()
        .route("/v1/next-actions", post(next_actions))
        .route("/v1/plans", post(plan_routes))
        .route("/v1/plan-jobs", post(create_plan_job))
        .route("/v1/plan-jobs/{id}", get(get_plan_job).delete(cancel_plan_job))
        .route("/v1/plan-jobs/{id}/events", get(plan_job_events))
        .route("/v1/missions", post(create_mission).get(list_missions))
        .route("/v1/missions/{id}", get(get_mission).delete(delete_mission))
        .route("/v1/missions/{id}/events", get(mission_events))
        .route("/v1/models", get(list_models))
        .route("/healthz", get(|| async { Json(json!({ "status": "alive" })) }))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(|| async { ([(header::CONTENT_TYPE, "application/json")], OPENAPI) }))
        .layer(DefaultBodyLimit::max(limit))
        .with_state(planner)
}

/// A domain snapshot in the REST wire form (the `snapshot` field of a request), for clients: the
/// `covplan request` command and the tests.
pub fn snapshot_json(snap: &crate::core::Snapshot) -> Value {
    let input = SnapshotInput::from(snap);
    let waypoints: Vec<Value> = input
        .waypoints
        .iter()
        .map(|w| json!({ "id": w.id, "x": w.position[0], "y": w.position[1], "interest": w.interest, "frontier": w.frontier }))
        .collect();
    let edges: Vec<Value> = input.edges.iter().map(|&(a, b)| json!({ "a": a, "b": b })).collect();
    let robots: Vec<Value> =
        input.robots.iter().map(|r| json!({ "id": r.id, "waypoint": r.waypoint })).collect();
    json!({ "waypoints": waypoints, "edges": edges, "robots": robots })
}
