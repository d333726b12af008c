//! The REST transport: JSON bodies (the protobuf field names) to and from the internal API, and
//! [`ServiceError`] to HTTP statuses with a JSON error body (the one place that mapping lives).

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::{DefaultBodyLimit, Path, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;

use super::api::{Planner, RoutePlan, ServiceError, SnapshotInput};
use super::jobs::JobState;
use super::json::{F64, JsonBody, List, Obj, Or, U32, U64, parse};
use super::missions::{MissionEvent, MissionInfo, MissionSpec, SimulateSpec};
use crate::core::{RobotState, WaypointState};

/// The HTTP status, the error code and the field at fault of `e`: the one place this mapping lives.
fn status_of(e: &ServiceError) -> (StatusCode, &'static str, Option<String>) {
    match e {
        ServiceError::InvalidArgument { field, .. } => {
            (StatusCode::BAD_REQUEST, "INVALID_ARGUMENT", Some(field.clone()))
        }
        ServiceError::NotFound(_) => (StatusCode::NOT_FOUND, "NOT_FOUND", None),
        ServiceError::AlreadyExists(_) => (StatusCode::CONFLICT, "ALREADY_EXISTS", None),
        ServiceError::ResourceExhausted(_) => (StatusCode::TOO_MANY_REQUESTS, "RESOURCE_EXHAUSTED", None),
        ServiceError::TooLarge(_) => (StatusCode::PAYLOAD_TOO_LARGE, "RESOURCE_EXHAUSTED", None),
        ServiceError::UnsupportedMediaType(_) => {
            (StatusCode::UNSUPPORTED_MEDIA_TYPE, "INVALID_ARGUMENT", Some("content-type".into()))
        }
        ServiceError::Unauthenticated(_) => (StatusCode::UNAUTHORIZED, "UNAUTHENTICATED", None),
        ServiceError::DeadlineExceeded(_) => (StatusCode::GATEWAY_TIMEOUT, "DEADLINE_EXCEEDED", None),
        ServiceError::Unavailable(_) => (StatusCode::SERVICE_UNAVAILABLE, "UNAVAILABLE", None),
        ServiceError::Internal(_) => (StatusCode::INTERNAL_SERVER_ERROR, "INTERNAL", None),
    }
}

impl IntoResponse for ServiceError {
    fn into_response(self) -> Response {
        let (status, code, field) = status_of(&self);
        let mut response = error_response(status, code, field, &self.to_string());
        if status == StatusCode::TOO_MANY_REQUESTS {
            // Every budget behind a 429 frees within seconds (a worker slot, a finished job's storage).
            response.headers_mut().insert(header::RETRY_AFTER, header::HeaderValue::from_static("1"));
        }
        response
    }
}

/// The documented error body of `e`, as JSON (for a stream's final event).
fn error_json(e: &ServiceError) -> Value {
    let (_, code, field) = status_of(e);
    json!({ "error": { "code": code, "field": field, "message": e.to_string() } })
}

/// The documented error body, `{"error": {"code", "field", "message"}}`, with `status`.
pub(super) fn error_response(
    status: StatusCode,
    code: &str,
    field: Option<String>,
    message: &str,
) -> Response {
    let body = json!({ "error": { "code": code, "field": field, "message": message } });
    (status, Json(body)).into_response()
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct WaypointJson {
    #[serde(default)]
    id: U64,
    #[serde(default)]
    x: F64,
    #[serde(default)]
    y: F64,
    #[serde(default)]
    interest: Or<bool>,
    #[serde(default)]
    frontier: Or<bool>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct EdgeJson {
    #[serde(default)]
    a: U64,
    #[serde(default)]
    b: U64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RobotJson {
    #[serde(default)]
    id: U64,
    #[serde(default)]
    waypoint: U64,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct SnapshotJson {
    #[serde(default)]
    waypoints: List<Obj<WaypointJson>>,
    #[serde(default)]
    edges: List<Obj<EdgeJson>>,
    #[serde(default)]
    robots: List<Obj<RobotJson>>,
}

impl SnapshotJson {
    fn input(self) -> SnapshotInput {
        SnapshotInput {
            waypoints: self
                .waypoints
                .0
                .into_iter()
                .map(|Obj(w)| WaypointState {
                    id: w.id.0,
                    position: [w.x.0, w.y.0],
                    interest: w.interest.0,
                    frontier: w.frontier.0,
                })
                .collect(),
            edges: self.edges.0.into_iter().map(|Obj(e)| (e.a.0, e.b.0)).collect(),
            robots: self
                .robots
                .0
                .into_iter()
                .map(|Obj(r)| RobotState { id: r.id.0, waypoint: r.waypoint.0 })
                .collect(),
        }
    }
}

/// A required message field: proto3 JSON may omit it or send `null`, and either is "missing".
fn required(snapshot: Option<Obj<SnapshotJson>>) -> Result<SnapshotInput, ServiceError> {
    snapshot.map(|Obj(s)| s.input()).ok_or_else(|| ServiceError::invalid("snapshot", "missing"))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct NextActionsJson {
    #[serde(default)]
    snapshot: Option<Obj<SnapshotJson>>,
    #[serde(default)]
    model: Or<String>,
    #[serde(default, alias = "missionId")]
    mission_id: Or<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SimulateJson {
    #[serde(default, alias = "tickHz")]
    tick_hz: F64,
    #[serde(default)]
    horizon: U32,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CreateMissionJson {
    #[serde(default)]
    id: Or<String>,
    #[serde(default)]
    snapshot: Option<Obj<SnapshotJson>>,
    #[serde(default)]
    task: Or<String>,
    #[serde(default)]
    controller: Or<String>,
    #[serde(default)]
    model: Or<String>,
    #[serde(default)]
    simulate: Option<Obj<SimulateJson>>,
}

/// The shortest `X-Timeout-Ms`: below it a request could time out on scheduling noise alone, which a
/// client would read as the server's failure (504).
const MIN_TIMEOUT_MS: u64 = 100;

/// The longest `X-Timeout-Ms`: an hour.
const MAX_TIMEOUT_MS: u64 = 3_600_000;

/// The request's deadline from its `X-Timeout-Ms` header (the server's default without one).
fn deadline_of(planner: &Planner, headers: &HeaderMap) -> Result<Instant, ServiceError> {
    let Some(value) = headers.get("x-timeout-ms") else {
        return Ok(planner.deadline(None));
    };
    let ms: u64 = value
        .to_str()
        .ok()
        .and_then(|v| v.trim().parse().ok())
        .filter(|ms| (MIN_TIMEOUT_MS..=MAX_TIMEOUT_MS).contains(ms))
        .ok_or_else(|| {
            ServiceError::invalid(
                "X-Timeout-Ms",
                format!("expected a whole number of milliseconds from {MIN_TIMEOUT_MS} to {MAX_TIMEOUT_MS}"),
            )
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
    #[serde(default)]
    snapshot: Option<Obj<SnapshotJson>>,
    #[serde(default)]
    horizon: U32,
    #[serde(default, alias = "timeLimitMs")]
    time_limit_ms: U32,
    #[serde(default)]
    seed: U64,
}

impl PlanRoutesJson {
    fn time_limit(&self) -> Option<Duration> {
        (self.time_limit_ms.0 > 0).then(|| Duration::from_millis(u64::from(self.time_limit_ms.0)))
    }
}

async fn next_actions(
    State(planner): State<Arc<Planner>>,
    headers: HeaderMap,
    JsonBody(body, _held): JsonBody,
) -> Result<Response, ServiceError> {
    let deadline = deadline_of(&planner, &headers)?;
    let req: NextActionsJson = parse(&body, planner.limits().max_list_len())?;
    let out = planner
        .next_actions(required(req.snapshot)?, Some(&req.model.0), Some(&req.mission_id.0), deadline)
        .await?;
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
    JsonBody(body, _held): JsonBody,
) -> Result<Response, ServiceError> {
    let deadline = deadline_of(&planner, &headers)?;
    let req: PlanRoutesJson = parse(&body, planner.limits().max_list_len())?;
    let limit = req.time_limit();
    let plan =
        planner.plan_routes(required(req.snapshot)?, req.horizon.0, limit, req.seed.0, deadline).await?;
    Ok(Json(json!({
        "walks": walks_json(&plan),
        "covered": plan.covered,
        "upper_bound": plan.upper_bound,
        "status": plan.status,
        "elapsed_ms": plan.elapsed.as_secs_f64() * 1e3,
    }))
    .into_response())
}

async fn create_plan_job(
    State(planner): State<Arc<Planner>>,
    JsonBody(body, _held): JsonBody,
) -> Result<Response, ServiceError> {
    let req: PlanRoutesJson = parse(&body, planner.limits().max_list_len())?;
    let limit = req.time_limit();
    let job = planner.create_plan_job(required(req.snapshot)?, req.horizon.0, limit, req.seed.0)?;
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

async fn create_mission(
    State(planner): State<Arc<Planner>>,
    JsonBody(body, _held): JsonBody,
) -> Result<Response, ServiceError> {
    let req: CreateMissionJson = parse(&body, planner.limits().max_list_len())?;
    let spec = MissionSpec {
        id: (!req.id.0.is_empty()).then_some(req.id.0),
        snapshot: required(req.snapshot)?,
        task: req.task.0,
        controller: req.controller.0,
        model: req.model.0,
        simulate: req.simulate.map(|Obj(s)| SimulateSpec { tick_hz: s.tick_hz.0, horizon: s.horizon.0 }),
        repeat: false,
    };
    Ok(Json(mission_json(planner.create_mission(spec)?)).into_response())
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ListQuery {
    #[serde(default, alias = "pageSize")]
    page_size: Option<String>,
    #[serde(default, alias = "pageToken")]
    page_token: Option<String>,
}

async fn list_missions(
    State(planner): State<Arc<Planner>>,
    query: Result<axum::extract::Query<ListQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ServiceError> {
    let axum::extract::Query(query) = query.map_err(|e| ServiceError::invalid("query", e.body_text()))?;
    let page_size = match query.page_size.as_deref() {
        None => 0,
        Some(text) => text
            .parse::<u32>()
            .map_err(|_| ServiceError::invalid("page_size", "expected a whole number from 0 to 4294967295"))?
            as usize,
    };
    let (page, next) = planner.list_missions(page_size, query.page_token.as_deref().unwrap_or(""))?;
    let missions: Vec<Value> = page.into_iter().map(mission_json).collect();
    Ok(Json(json!({ "missions": missions, "next_page_token": next })).into_response())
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
    let rx = planner.watch_mission(&id)?;
    // A final `error` event (the documented error body) tells a watcher why the stream ends early.
    let stream = ReceiverStream::new(rx).map(|item| match item {
        Ok(e) => Event::default().event("step").json_data(event_json(e)),
        Err(e) => Event::default().event("error").json_data(error_json(&e)),
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()).into_response())
}

/// OpenMetrics for scrapers that ask for it (Prometheus does), the Prometheus text format otherwise;
/// each labelled with its own content type.
async fn metrics(State(planner): State<Arc<Planner>>, headers: HeaderMap) -> Response {
    use super::metrics::{OPENMETRICS_CONTENT_TYPE, PROMETHEUS_CONTENT_TYPE, prometheus_text};
    let wants_openmetrics = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.contains("application/openmetrics-text"));
    let text = planner.metrics_text();
    if wants_openmetrics {
        ([(header::CONTENT_TYPE, OPENMETRICS_CONTENT_TYPE)], text).into_response()
    } else {
        ([(header::CONTENT_TYPE, PROMETHEUS_CONTENT_TYPE)], prometheus_text(&text)).into_response()
    }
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

/// A wrong method on a known route gets the JSON error body too (axum's 405 has an empty body); the
/// `Allow` header stays.
async fn json_method_not_allowed(request: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let method = request.method().clone();
    let response = next.run(request).await;
    if response.status() != StatusCode::METHOD_NOT_ALLOWED
        || response.headers().contains_key(header::CONTENT_TYPE)
    {
        return response;
    }
    let (mut parts, _) = response.into_parts();
    let message = format!("method {} is not allowed here", super::api::bounded(method.as_str(), 32));
    let json = error_response(StatusCode::METHOD_NOT_ALLOWED, "METHOD_NOT_ALLOWED", None, &message);
    let (json_parts, body) = json.into_parts();
    parts.headers.extend(json_parts.headers);
    Response::from_parts(parts, body)
}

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
        .layer(axum::middleware::from_fn(json_method_not_allowed))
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

/// A `POST /v1/next-actions` body parsed and its snapshot validated, as the route does before any work:
/// for the fuzz target of the REST decoder.
pub fn decode_next_actions_json(
    body: &[u8],
    limits: &super::Limits,
) -> Result<crate::core::Snapshot, ServiceError> {
    let req: NextActionsJson = parse(&axum::body::Bytes::copy_from_slice(body), limits.max_list_len())?;
    required(req.snapshot)?.validate(limits)
}
