//! The gRPC transport: protobuf messages to and from the internal API, and [`ServiceError`] to status
//! codes (the one place that mapping lives).

use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status};

use super::api::Planner;
use super::error::ServiceError;
use super::limits::Limits;
pub use super::messages::pb;
use super::messages::{self as m};
use crate::core::Snapshot;

/// Every gRPC method the server answers, as `(path, metrics label)`; other paths are `unknown`.
pub const KNOWN_RPCS: &[(&str, &str)] = &[
    ("/covplan.v1.Planner/NextActions", "NextActions"),
    ("/covplan.v1.Planner/PlanRoutes", "PlanRoutes"),
    ("/covplan.v1.Planner/CreatePlanJob", "CreatePlanJob"),
    ("/covplan.v1.Planner/GetPlanJob", "GetPlanJob"),
    ("/covplan.v1.Planner/WatchPlanJob", "WatchPlanJob"),
    ("/covplan.v1.Planner/CancelPlanJob", "CancelPlanJob"),
    ("/covplan.v1.Planner/CreateMission", "CreateMission"),
    ("/covplan.v1.Planner/GetMission", "GetMission"),
    ("/covplan.v1.Planner/ListMissions", "ListMissions"),
    ("/covplan.v1.Planner/DeleteMission", "DeleteMission"),
    ("/covplan.v1.Planner/WatchMission", "WatchMission"),
    ("/covplan.v1.Planner/ListModels", "ListModels"),
    ("/grpc.health.v1.Health/Check", "grpc.health.v1.Health/Check"),
    ("/grpc.health.v1.Health/Watch", "grpc.health.v1.Health/Watch"),
    (
        "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
        "grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
    ),
    (
        "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
        "grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
    ),
];

impl From<ServiceError> for Status {
    fn from(e: ServiceError) -> Self {
        let message = e.to_string();
        match e {
            ServiceError::InvalidArgument { .. } | ServiceError::UnsupportedMediaType(_) => {
                Status::invalid_argument(message)
            }
            ServiceError::NotFound(_) => Status::not_found(message),
            ServiceError::AlreadyExists(_) => Status::already_exists(message),
            ServiceError::ResourceExhausted(_) | ServiceError::TooLarge(_) => {
                Status::resource_exhausted(message)
            }
            ServiceError::Unauthenticated(_) => Status::unauthenticated(message),
            ServiceError::DeadlineExceeded(_) => Status::deadline_exceeded(message),
            ServiceError::Unavailable(_) => Status::unavailable(message),
            ServiceError::Internal(_) => Status::internal(message),
        }
    }
}

/// The request's deadline from its `grpc-timeout` header (the server's default without one).
fn deadline_of<T>(planner: &Planner, request: &Request<T>) -> Result<Instant, ServiceError> {
    let Some(value) = request.metadata().get("grpc-timeout") else {
        return Ok(planner.deadline(None));
    };
    let bad =
        || ServiceError::invalid("grpc-timeout", "expected 1 to 8 digits and a unit (H, M, S, m, u, n)");
    let text = value.to_str().map_err(|_| bad())?;
    if text.len() < 2 || text.len() > 9 {
        return Err(bad());
    }
    let (digits, unit) = text.split_at(text.len() - 1);
    let n: u64 = digits.parse().map_err(|_| bad())?;
    let timeout = match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return Err(bad()),
    };
    Ok(planner.deadline(Some(timeout)))
}

type EventStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

/// The `covplan.v1.Planner` service over a shared [`Planner`].
#[derive(Debug, Clone)]
pub struct GrpcPlanner {
    planner: Arc<Planner>,
}

impl GrpcPlanner {
    /// Serves `planner`.
    pub fn new(planner: Arc<Planner>) -> Self {
        Self { planner }
    }
}

#[tonic::async_trait]
impl pb::planner_server::Planner for GrpcPlanner {
    type WatchPlanJobStream = EventStream<pb::PlanJob>;
    type WatchMissionStream = EventStream<pb::MissionEvent>;

    async fn next_actions(
        &self,
        request: Request<pb::NextActionsRequest>,
    ) -> Result<Response<pb::NextActionsResponse>, Status> {
        let deadline = deadline_of(&self.planner, &request)?;
        let spec = m::next_actions_spec(request.into_inner())?;
        Ok(Response::new(m::next_actions_pb(self.planner.next_actions(spec, deadline).await?)))
    }

    async fn plan_routes(
        &self,
        request: Request<pb::PlanRoutesRequest>,
    ) -> Result<Response<pb::PlanRoutesResponse>, Status> {
        let deadline = deadline_of(&self.planner, &request)?;
        let spec = m::plan_spec(request.into_inner())?;
        Ok(Response::new(m::plan_pb(&self.planner.plan_routes(spec, deadline).await?)))
    }

    async fn create_plan_job(
        &self,
        request: Request<pb::PlanRoutesRequest>,
    ) -> Result<Response<pb::PlanJob>, Status> {
        let deadline = deadline_of(&self.planner, &request)?;
        let spec = m::plan_spec(request.into_inner())?;
        Ok(Response::new(m::job_pb(self.planner.create_plan_job(spec, deadline).await?)))
    }

    async fn get_plan_job(
        &self,
        request: Request<pb::GetPlanJobRequest>,
    ) -> Result<Response<pb::PlanJob>, Status> {
        Ok(Response::new(m::job_pb(self.planner.get_plan_job(&request.into_inner().id).await?)))
    }

    async fn watch_plan_job(
        &self,
        request: Request<pb::GetPlanJobRequest>,
    ) -> Result<Response<Self::WatchPlanJobStream>, Status> {
        let rx = self.planner.watch_plan_job(&request.into_inner().id).await?;
        Ok(Response::new(Box::pin(ReceiverStream::new(rx).map(|job| Ok(m::job_pb(job))))))
    }

    async fn cancel_plan_job(
        &self,
        request: Request<pb::GetPlanJobRequest>,
    ) -> Result<Response<pb::PlanJob>, Status> {
        Ok(Response::new(m::job_pb(self.planner.cancel_plan_job(&request.into_inner().id).await?)))
    }

    async fn create_mission(
        &self,
        request: Request<pb::CreateMissionRequest>,
    ) -> Result<Response<pb::Mission>, Status> {
        let deadline = deadline_of(&self.planner, &request)?;
        let spec = m::mission_spec(request.into_inner())?;
        Ok(Response::new(m::mission_pb(self.planner.create_mission(spec, deadline).await?)))
    }

    async fn get_mission(
        &self,
        request: Request<pb::GetMissionRequest>,
    ) -> Result<Response<pb::Mission>, Status> {
        Ok(Response::new(m::mission_pb(self.planner.get_mission(&request.into_inner().id).await?)))
    }

    async fn get_mission_site(
        &self,
        request: Request<pb::GetMissionRequest>,
    ) -> Result<Response<pb::Snapshot>, Status> {
        let site = self.planner.get_mission_site(&request.into_inner().id).await?;
        Ok(Response::new(pb::Snapshot::from(&*site)))
    }

    async fn list_missions(
        &self,
        request: Request<pb::ListMissionsRequest>,
    ) -> Result<Response<pb::ListMissionsResponse>, Status> {
        let req = request.into_inner();
        Ok(Response::new(m::missions_pb(
            self.planner.list_missions(req.page_size as usize, &req.page_token).await?,
        )))
    }

    async fn delete_mission(
        &self,
        request: Request<pb::GetMissionRequest>,
    ) -> Result<Response<pb::Mission>, Status> {
        Ok(Response::new(m::mission_pb(self.planner.delete_mission(&request.into_inner().id).await?)))
    }

    async fn watch_mission(
        &self,
        request: Request<pb::WatchMissionRequest>,
    ) -> Result<Response<Self::WatchMissionStream>, Status> {
        let request = request.into_inner();
        let rx = self.planner.watch_mission(&request.id, request.after_event_id).await?;
        Ok(Response::new(Box::pin(
            ReceiverStream::new(rx).map(|item| item.map(m::event_pb).map_err(Status::from)),
        )))
    }

    async fn list_sites(
        &self,
        _request: Request<pb::ListSitesRequest>,
    ) -> Result<Response<pb::ListSitesResponse>, Status> {
        Ok(Response::new(m::sites_pb(self.planner.list_sites())))
    }

    async fn get_site(&self, request: Request<pb::GetSiteRequest>) -> Result<Response<pb::Snapshot>, Status> {
        let site = self.planner.get_site(&request.into_inner().name)?;
        Ok(Response::new(pb::Snapshot::from(&*site)))
    }

    async fn list_models(
        &self,
        _request: Request<pb::ListModelsRequest>,
    ) -> Result<Response<pb::ListModelsResponse>, Status> {
        Ok(Response::new(m::models_pb(&self.planner.models())))
    }

    async fn reload_models(
        &self,
        _request: Request<pb::ReloadModelsRequest>,
    ) -> Result<Response<pb::ListModelsResponse>, Status> {
        let set = self.planner.reload_models().await?;
        Ok(Response::new(m::models_pb(&set)))
    }
}

/// A `NextActions` message counted in the raw bytes, decoded and its snapshot validated, as the service
/// does before any work: for the fuzz target of the protobuf decoder.
pub fn decode_next_actions(message: &[u8], limits: &Limits) -> Result<Snapshot, ServiceError> {
    let _ = super::wire::check_request(message, 1, limits)?;
    let req = super::decode::decode_message::<pb::NextActionsRequest>(message)
        .map_err(|e| ServiceError::invalid("message", format!("malformed protobuf: {e}")))?;
    m::snapshot_input(req.snapshot)?.validate(limits)
}
