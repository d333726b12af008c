//! The planning service: gRPC (`covplan.v1.Planner`, health, reflection) and REST on one port, thin
//! layers over one internal API ([`api::Planner`]), with bearer authentication and metrics around both.

pub mod api;
pub mod grpc;
pub mod http;
pub mod jobs;
pub mod metrics;
pub mod missions;

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use tokio::net::TcpListener;

pub use api::{Limits, Planner, ServiceError, SnapshotInput};
use grpc::pb::planner_server::PlannerServer;
use grpc::{GrpcPlanner, pb};

/// Paths that never need a token: liveness and readiness probes, and gRPC health.
fn is_health(path: &str) -> bool {
    path == "/healthz" || path == "/readyz" || path.starts_with("/grpc.health.v1.Health/")
}

fn is_grpc(request: &Request) -> bool {
    request
        .headers()
        .get(axum::http::header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/grpc"))
}

/// Compares in time independent of where the first difference is, so the token cannot be guessed byte
/// by byte from response times.
fn same_token(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[derive(Clone)]
struct Guard {
    planner: Arc<Planner>,
    token: Option<Arc<str>>,
}

async fn authenticate(State(guard): State<Guard>, request: Request, next: Next) -> Response {
    let Some(token) = guard.token.as_deref() else { return next.run(request).await };
    if is_health(request.uri().path()) {
        return next.run(request).await;
    }
    let presented = request
        .headers()
        .get(axum::http::header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "));
    match presented {
        Some(p) if same_token(p.trim().as_bytes(), token.as_bytes()) => next.run(request).await,
        _ => {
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

/// Counts every request with its latency, by operation (the RPC name or the REST route) and status.
async fn record(State(guard): State<Guard>, request: Request, next: Next) -> Response {
    let started = Instant::now();
    let grpc = is_grpc(&request);
    let operation = if grpc {
        request.uri().path().rsplit('/').next().unwrap_or("").to_string()
    } else {
        let path = request.extensions().get::<MatchedPath>().map_or("unmatched", MatchedPath::as_str);
        format!("{} {path}", request.method())
    };
    let response = next.run(request).await;
    let code = if grpc {
        // A failed unary call answers trailers-only, with the status in the headers; otherwise the
        // status travels in the trailers after the body, and the call started well.
        let status = response.headers().get("grpc-status").and_then(|v| v.to_str().ok()?.parse::<i32>().ok());
        format!("{:?}", tonic::Code::from_i32(status.unwrap_or(0)))
    } else {
        response.status().as_u16().to_string()
    };
    guard.planner.observe_request(&operation, if grpc { "grpc" } else { "http" }, &code, started.elapsed());
    response
}

/// The whole router: the gRPC services (routed by their `/package.Service/` paths) and the REST routes,
/// behind authentication (when `auth_token` is set) and metrics. Health reports `covplan.v1.Planner`
/// (and the server as a whole) SERVING while the planner runs (it exists only once its models are
/// loaded) and NOT_SERVING once it shuts down.
pub async fn router(planner: Arc<Planner>, auth_token: Option<String>) -> Result<axum::Router, ServiceError> {
    let max = planner.limits().max_request_bytes;
    let grpc = PlannerServer::new(GrpcPlanner::new(planner.clone()))
        .max_decoding_message_size(max)
        .max_encoding_message_size(max);
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter.set_serving::<PlannerServer<GrpcPlanner>>().await;
    let stopping = planner.shutdown_token();
    tokio::spawn(async move {
        stopping.cancelled().await;
        reporter.set_not_serving::<PlannerServer<GrpcPlanner>>().await;
        reporter.set_service_status("", tonic_health::ServingStatus::NotServing).await;
    });
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| ServiceError::Internal(format!("reflection: {e}")))?;
    let grpc_routes = tonic::service::Routes::new(grpc).add_service(health).add_service(reflection);
    let guard = Guard { planner: planner.clone(), token: auth_token.map(Arc::from) };
    Ok(grpc_routes
        .into_axum_router()
        .merge(http::router(planner))
        .layer(middleware::from_fn_with_state(guard.clone(), authenticate))
        .layer(middleware::from_fn_with_state(guard, record)))
}

/// How long shutdown may take in all: after it, open streams and connections are dropped.
pub const SHUTDOWN_GRACE: Duration = Duration::from_millis(4500);

/// Serves `planner` on `listener` until `shutdown` completes; then stops accepting, cancels plan jobs
/// (their watchers get the final event), ends event streams, finishes in-flight requests and returns,
/// within [`SHUTDOWN_GRACE`].
pub async fn serve(
    listener: TcpListener,
    planner: Arc<Planner>,
    auth_token: Option<String>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    use axum::serve::ListenerExt;
    let app = router(planner.clone(), auth_token).await.map_err(std::io::Error::other)?;
    // Without TCP_NODELAY a small HTTP/2 frame written after another waits for the peer's delayed ACK
    // (up to 40 ms): measured, every NextActions answer took 44 ms at the median instead of under 1 ms.
    let listener = listener.tap_io(|tcp| {
        if let Err(e) = tcp.set_nodelay(true) {
            tracing::warn!("cannot set TCP_NODELAY: {e}");
        }
    });
    let (stopped_tx, stopped_rx) = tokio::sync::oneshot::channel::<()>();
    let stopper = planner.clone();
    let graceful = async move {
        shutdown.await;
        stopper.shutdown();
        let _ = stopped_tx.send(());
    };
    let server = axum::serve(listener, app).with_graceful_shutdown(graceful).into_future();
    tokio::pin!(server);
    tokio::select! {
        result = &mut server => result,
        () = async {
            let _ = stopped_rx.await;
            tokio::time::sleep(SHUTDOWN_GRACE).await;
        } => {
            tracing::warn!("shutdown grace period over; dropping open connections");
            Ok(())
        }
    }
}
