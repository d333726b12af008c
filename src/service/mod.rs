//! The planning service: gRPC (`covplan.v1.Planner`, health, reflection) and REST on one port, thin
//! layers over one internal API ([`api::Planner`]).

pub mod api;
pub mod grpc;
pub mod http;

use std::future::Future;
use std::sync::Arc;

use tokio::net::TcpListener;

pub use api::{Limits, Planner, ServiceError, SnapshotInput};
use grpc::pb::planner_server::PlannerServer;
use grpc::{GrpcPlanner, pb};

/// The whole router: the gRPC services (routed by their `/package.Service/` paths) and the REST routes.
/// Health reports `covplan.v1.Planner` (and the server as a whole) SERVING: the planner exists only
/// once its models are loaded.
pub async fn router(planner: Arc<Planner>) -> Result<axum::Router, ServiceError> {
    let max = planner.limits().max_request_bytes;
    let grpc = PlannerServer::new(GrpcPlanner::new(planner.clone()))
        .max_decoding_message_size(max)
        .max_encoding_message_size(max);
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter.set_serving::<PlannerServer<GrpcPlanner>>().await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| ServiceError::Internal(format!("reflection: {e}")))?;
    let grpc_routes = tonic::service::Routes::new(grpc).add_service(health).add_service(reflection);
    Ok(grpc_routes.into_axum_router().merge(http::router(planner)))
}

/// Serves `planner` on `listener` until `shutdown` completes, then finishes in-flight requests.
pub async fn serve(
    listener: TcpListener,
    planner: Arc<Planner>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    use axum::serve::ListenerExt;
    let app = router(planner).await.map_err(std::io::Error::other)?;
    // Without TCP_NODELAY a small HTTP/2 frame written after another waits for the peer's delayed ACK
    // (up to 40 ms): measured, every NextActions answer took 44 ms at the median instead of under 1 ms.
    let listener = listener.tap_io(|tcp| {
        if let Err(e) = tcp.set_nodelay(true) {
            tracing::warn!("cannot set TCP_NODELAY: {e}");
        }
    });
    axum::serve(listener, app).with_graceful_shutdown(shutdown).await
}
