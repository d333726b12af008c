//! The REST transport: JSON bodies (the protobuf field names) to and from the internal API, and
//! [`ServiceError`] to HTTP statuses with a JSON error body (the one place that mapping lives).

use std::sync::Arc;
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::api::{Planner, ServiceError, SnapshotInput};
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

async fn next_actions(State(planner): State<Arc<Planner>>, body: Bytes) -> Result<Response, ServiceError> {
    let req: NextActionsJson = parse(&body)?;
    let out = planner.next_actions(req.snapshot.input(), Some(&req.model)).await?;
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

async fn plan_routes(State(planner): State<Arc<Planner>>, body: Bytes) -> Result<Response, ServiceError> {
    let req: PlanRoutesJson = parse(&body)?;
    let limit = (req.time_limit_ms > 0).then(|| Duration::from_millis(u64::from(req.time_limit_ms)));
    let plan = planner.plan_routes(req.snapshot.input(), req.horizon, limit, req.seed).await?;
    let walks: Vec<_> = plan
        .walks
        .into_iter()
        .map(|(robot, waypoints)| json!({ "robot": robot, "waypoints": waypoints }))
        .collect();
    Ok(Json(json!({
        "walks": walks,
        "covered": plan.covered,
        "upper_bound": plan.upper_bound,
        "status": plan.status,
        "elapsed_ms": plan.elapsed.as_secs_f64() * 1e3,
    }))
    .into_response())
}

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

async fn readyz(State(planner): State<Arc<Planner>>) -> Response {
    let (models, default) = planner.models();
    Json(json!({ "status": "ready", "default_model": models[default].name })).into_response()
}

/// Every REST route as `(method, path)`, for the route table in the docs and the tests.
pub const ROUTES: &[(&str, &str)] = &[
    ("POST", "/v1/next-actions"),
    ("POST", "/v1/plans"),
    ("GET", "/v1/models"),
    ("GET", "/healthz"),
    ("GET", "/readyz"),
];

/// The REST router over `planner`.
pub fn router(planner: Arc<Planner>) -> Router {
    let limit = planner.limits().max_request_bytes;
    Router::new()
        .route("/v1/next-actions", post(next_actions))
        .route("/v1/plans", post(plan_routes))
        .route("/v1/models", get(list_models))
        .route("/healthz", get(|| async { Json(json!({ "status": "alive" })) }))
        .route("/readyz", get(readyz))
        .layer(DefaultBodyLimit::max(limit))
        .with_state(planner)
}
