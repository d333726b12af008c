//! The planning service: gRPC (`covplan.v1.Planner`, health, reflection) and REST on one port, thin
//! layers over one internal API ([`api::Planner`]), with bearer authentication and metrics around both.

pub mod api;
pub mod budget;
mod conn;
mod decode;
pub mod engine;
pub mod error;
pub mod grpc;
pub mod http;
pub mod jobs;
mod json;
pub mod limits;
pub mod messages;
pub mod metrics;
pub mod missions;
pub mod openapi;
mod postgres;
pub mod settings;
pub mod sites;
mod sqlite;
pub mod store;
mod ui;
mod wire;

use std::future::Future;
use std::sync::Arc;
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use tokio::net::TcpListener;

pub use api::{Planner, open_store};
pub use conn::{ConnectionLimits, SHUTDOWN_GRACE};
pub use engine::SnapshotInput;
pub use error::ServiceError;
use grpc::GrpcPlanner;
pub use limits::Limits;
use messages::pb;
use messages::pb::planner_server::PlannerServer;
use wire::is_grpc;

/// Paths that never need a token: liveness and readiness probes, gRPC health, and the dashboard's
/// assets (the page asks for the token and sends it with its API calls).
fn is_open(path: &str) -> bool {
    path == "/healthz"
        || path == "/readyz"
        || path.starts_with("/grpc.health.v1.Health/")
        || matches!(path, "/ui/" | "/ui/app.js" | "/ui/app.css")
}

/// Compares in time independent of where the first difference is, so the token cannot be guessed byte
/// by byte from response times.
fn same_token(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The credentials of an `Authorization: Bearer <token>` header; the scheme name is case-insensitive
/// (RFC 7235, section 2.1).
fn bearer_credentials(value: &str) -> Option<&str> {
    let (scheme, credentials) = value.trim_start().split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then_some(credentials)
}

#[derive(Clone)]
struct Guard {
    planner: Arc<Planner>,
    token: Option<Arc<str>>,
}

async fn authenticate(State(guard): State<Guard>, request: Request, next: Next) -> Response {
    let Some(token) = guard.token.as_deref() else { return next.run(request).await };
    if is_open(request.uri().path()) {
        return next.run(request).await;
    }
    let presented = request
        .headers()
        .get(axum::http::header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(bearer_credentials);
    match presented {
        Some(p) if same_token(p.trim().as_bytes(), token.as_bytes()) => next.run(request).await,
        _ => {
            guard.planner.observe_unauthenticated();
            let why =
                if presented.is_some() { "the bearer token is wrong" } else { "a bearer token is required" };
            let error = ServiceError::Unauthenticated(why.into());
            if is_grpc(&request) {
                tonic::Status::from(error).into_http::<axum::body::Body>()
            } else {
                error.into_response()
            }
        }
    }
}

/// The operation label of a request: the RPC of a known gRPC service, or the method and route of a known
/// REST route; anything else is `unknown`, so that clients cannot grow the label set.
fn operation_of(request: &Request, grpc: bool) -> String {
    if grpc {
        let path = request.uri().path();
        return match grpc::KNOWN_RPCS.iter().find(|(p, _)| *p == path) {
            Some((_, name)) => (*name).to_string(),
            None => "unknown".into(),
        };
    }
    let known_method = matches!(
        *request.method(),
        axum::http::Method::GET | axum::http::Method::POST | axum::http::Method::DELETE
    );
    match request.extensions().get::<MatchedPath>() {
        Some(path) if known_method && http::route_paths().contains(&path.as_str()) => {
            format!("{} {}", request.method(), path.as_str())
        }
        _ => "unknown".into(),
    }
}

/// The request's id: the client's `x-request-id` when it is short and printable, else a fresh one.
fn request_id(request: &Request, planner: &Planner) -> String {
    request
        .headers()
        .get("x-request-id")
        .and_then(|v| v.to_str().ok())
        .filter(|v| !v.is_empty() && v.len() <= 128 && v.bytes().all(|b| b.is_ascii_graphic()))
        .map_or_else(|| planner.new_id("req"), str::to_string)
}

/// Counts every authenticated request with its latency, by operation and status, and logs one line per
/// request with its id (returned as `x-request-id`).
async fn record(State(guard): State<Guard>, mut request: Request, next: Next) -> Response {
    let started = Instant::now();
    let grpc = is_grpc(&request);
    let operation = operation_of(&request, grpc);
    let id = request_id(&request, &guard.planner);
    let id_value = axum::http::HeaderValue::from_str(&id).ok();
    if let Some(v) = &id_value {
        request.headers_mut().insert("x-request-id", v.clone());
    }
    let mut response = next.run(request).await;
    let code = if grpc {
        // A failed unary call answers trailers-only, with the status in the headers; otherwise the
        // status travels in the trailers after the body, and the call started well.
        let status = response.headers().get("grpc-status").and_then(|v| v.to_str().ok()?.parse::<i32>().ok());
        format!("{:?}", tonic::Code::from_i32(status.unwrap_or(0)))
    } else {
        response.status().as_u16().to_string()
    };
    let elapsed = started.elapsed();
    guard.planner.observe_request(&operation, if grpc { "grpc" } else { "http" }, &code, elapsed);
    tracing::info!(
        request_id = %id,
        operation = %operation,
        transport = if grpc { "grpc" } else { "http" },
        status = %code,
        duration_ms = elapsed.as_secs_f64() * 1e3,
        "request"
    );
    if let Some(v) = id_value {
        response.headers_mut().insert("x-request-id", v);
    }
    response
}

/// Unknown paths: gRPC's `UNIMPLEMENTED` for gRPC requests, the JSON 404 for everything else.
async fn not_found(request: Request) -> Response {
    if is_grpc(&request) {
        return tonic::Status::unimplemented("no such gRPC method").into_http::<axum::body::Body>();
    }
    let message = format!("no route {}", error::bounded(request.uri().path(), 128));
    http::error_response(axum::http::StatusCode::NOT_FOUND, "NOT_FOUND", None, &message)
}

/// The whole router: the gRPC services (routed by their `/package.Service/` paths) and the REST routes,
/// behind authentication (when `auth_token` is set) and metrics. Health reports `covplan.v1.Planner`
/// (and the server as a whole) SERVING while the planner runs (it exists only once its models are
/// loaded) and its state store answers, NOT_SERVING while the store does not and once it shuts down.
pub async fn router(planner: Arc<Planner>, auth_token: Option<String>) -> Result<axum::Router, ServiceError> {
    let max = wire::max_message_bytes(planner.limits());
    let grpc = PlannerServer::new(GrpcPlanner::new(planner.clone()))
        .max_decoding_message_size(max)
        .max_encoding_message_size(max);
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter.set_serving::<PlannerServer<GrpcPlanner>>().await;
    let stopping = planner.shutdown_token();
    let watched = planner.clone();
    tokio::spawn(async move {
        // The one store check, every 2 s: gRPC health (what gRPC-aware balancers probe) and /readyz
        // follow it (NOT_SERVING / 503 while the store does not answer, ready again once it does).
        let mut serving = true;
        let mut every = tokio::time::interval(std::time::Duration::from_secs(2));
        loop {
            tokio::select! {
                () = stopping.cancelled() => break,
                _ = every.tick() => {}
            }
            let ready = watched.check_store().await;
            if ready != serving {
                serving = ready;
                let status = if ready {
                    tonic_health::ServingStatus::Serving
                } else {
                    tonic_health::ServingStatus::NotServing
                };
                reporter.set_service_status("", status).await;
                let planner = <PlannerServer<GrpcPlanner> as tonic::server::NamedService>::NAME;
                reporter.set_service_status(planner, status).await;
            }
        }
        reporter.set_not_serving::<PlannerServer<GrpcPlanner>>().await;
        reporter.set_service_status("", tonic_health::ServingStatus::NotServing).await;
    });
    // v1 for current tools, v1alpha for those a user can still install (grpcurl 1.8, grpcio-reflection).
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 =
        reflection().build_v1().map_err(|e| ServiceError::Internal(format!("reflection: {e}")))?;
    let reflection_v1alpha =
        reflection().build_v1alpha().map_err(|e| ServiceError::Internal(format!("reflection: {e}")))?;
    let grpc_routes = tonic::service::Routes::new(grpc)
        .add_service(health)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha);
    let guard = Guard { planner: planner.clone(), token: auth_token.map(Arc::from) };
    let planner_for_wire = planner.clone();
    // Metrics count only authenticated requests: `record` runs inside `authenticate`.
    Ok(grpc_routes
        .into_axum_router()
        .merge(http::router(planner))
        .fallback(not_found)
        .layer(middleware::from_fn_with_state(planner_for_wire, wire::precheck))
        .layer(middleware::from_fn_with_state(guard.clone(), record))
        .layer(middleware::from_fn_with_state(guard, authenticate)))
}

/// Serves `planner` on `listener` with the default [`ConnectionLimits`] until `shutdown` completes; see
/// [`serve_with`].
pub async fn serve(
    listener: TcpListener,
    planner: Arc<Planner>,
    auth_token: Option<String>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    serve_with(listener, planner, auth_token, ConnectionLimits::default(), shutdown).await
}

/// Serves `planner` on `listener` until `shutdown` completes. Then readiness fails at once (health
/// NOT_SERVING, `/readyz` 503), running solves stop with their best plan so far and answer, plan jobs are
/// cancelled (their watchers get the final state), mission streams end with `UNAVAILABLE` (gRPC) or a
/// final `error` event (SSE); after `drain_delay` the connections drain, and within `grace` it returns.
pub async fn serve_with(
    listener: TcpListener,
    planner: Arc<Planner>,
    auth_token: Option<String>,
    limits: ConnectionLimits,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let app = router(planner.clone(), auth_token).await.map_err(std::io::Error::other)?;
    let stopping = tokio_util::sync::CancellationToken::new();
    let trigger = stopping.clone();
    let stopper = planner.clone();
    tokio::spawn(async move {
        shutdown.await;
        stopper.shutdown();
        trigger.cancel();
    });
    conn::serve_connections(listener, app, limits, stopping).await
}
