//! The gRPC transport: protobuf messages to and from the internal API, and [`ServiceError`] to status
//! codes (the one place that mapping lives).

use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status};

use super::api::{Planner, RoutePlan, ServiceError, SnapshotInput};
use super::jobs::JobState;
use super::missions::{MissionEvent, MissionInfo, MissionSpec, SimulateSpec};
use crate::core::{RobotState, Snapshot, WaypointState};

/// The generated protobuf types and service traits.
#[allow(missing_docs, unreachable_pub, clippy::all, clippy::pedantic)]
pub mod pb {
    tonic::include_proto!("covplan.v1");

    /// The encoded file descriptor set, for server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("covplan_descriptor");
}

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

/// A domain snapshot as the protobuf message a client sends (the load generator and the tests).
impl From<&Snapshot> for pb::Snapshot {
    fn from(snap: &Snapshot) -> Self {
        let input = SnapshotInput::from(snap);
        pb::Snapshot {
            waypoints: input
                .waypoints
                .iter()
                .map(|w| pb::Waypoint {
                    id: w.id,
                    x: w.position[0],
                    y: w.position[1],
                    interest: w.interest,
                    frontier: w.frontier,
                })
                .collect(),
            edges: input.edges.iter().map(|&(a, b)| pb::Edge { a, b }).collect(),
            robots: input.robots.iter().map(|r| pb::Robot { id: r.id, waypoint: r.waypoint }).collect(),
        }
    }
}

fn snapshot_input(snapshot: Option<pb::Snapshot>) -> Result<SnapshotInput, ServiceError> {
    let s = snapshot.ok_or_else(|| ServiceError::InvalidArgument {
        field: "snapshot".into(),
        reason: "missing".into(),
    })?;
    Ok(SnapshotInput {
        waypoints: s
            .waypoints
            .iter()
            .map(|w| WaypointState {
                id: w.id,
                position: [w.x, w.y],
                interest: w.interest,
                frontier: w.frontier,
            })
            .collect(),
        edges: s.edges.iter().map(|e| (e.a, e.b)).collect(),
        robots: s.robots.iter().map(|r| RobotState { id: r.id, waypoint: r.waypoint }).collect(),
    })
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

fn walks_pb(plan: &RoutePlan) -> Vec<pb::Walk> {
    plan.walks
        .iter()
        .map(|(robot, waypoints)| pb::Walk { robot: *robot, waypoints: waypoints.clone() })
        .collect()
}

fn job_pb(job: JobState) -> pb::PlanJob {
    pb::PlanJob {
        id: job.id,
        status: job.status.name().to_string(),
        best_stops: job.best_stops as u32,
        iterations: job.iterations,
        elapsed_ms: job.elapsed.as_secs_f64() * 1e3,
        result: job.result.map(|plan| pb::PlanJobResult {
            walks: walks_pb(&plan),
            covered: plan.covered as u32,
            upper_bound: plan.upper_bound as u32,
        }),
        error: job.error.unwrap_or_default(),
    }
}

fn event_pb(e: MissionEvent) -> pb::MissionEvent {
    pb::MissionEvent {
        mission_id: e.mission_id,
        step: e.step,
        visited: e.visited as u32,
        remaining: e.remaining as u32,
        coverage: e.coverage,
        robots: e.robots.into_iter().map(|(robot, waypoint)| pb::RobotPosition { robot, waypoint }).collect(),
        newly_visited: e.newly_visited,
        status: e.status.name().to_string(),
    }
}

fn mission_pb(m: MissionInfo) -> pb::Mission {
    pb::Mission {
        id: m.id,
        task: m.task,
        controller: m.controller,
        model: m.model,
        simulated: m.simulated,
        state: Some(event_pb(m.state)),
    }
}

type EventStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

fn stream_of<T: Send + 'static, U: Send + 'static>(
    rx: tokio::sync::mpsc::Receiver<T>,
    f: fn(T) -> U,
) -> EventStream<U> {
    Box::pin(ReceiverStream::new(rx).map(move |item| Ok(f(item))))
}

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
        let req = request.into_inner();
        let input = snapshot_input(req.snapshot)?;
        let out = self.planner.next_actions(input, Some(&req.model), Some(&req.mission_id), deadline).await?;
        Ok(Response::new(pb::NextActionsResponse {
            actions: out
                .actions
                .into_iter()
                .map(|a| pb::RobotAction {
                    robot: a.robot,
                    next_waypoint: a.next_waypoint,
                    candidates: a
                        .candidates
                        .into_iter()
                        .map(|(waypoint, score, probability)| pb::CandidateScore {
                            waypoint,
                            score,
                            probability,
                        })
                        .collect(),
                    held_back: a.held_back,
                })
                .collect(),
            model: out.model,
            model_version: out.model_version,
            elapsed_ms: out.elapsed.as_secs_f64() * 1e3,
        }))
    }

    async fn plan_routes(
        &self,
        request: Request<pb::PlanRoutesRequest>,
    ) -> Result<Response<pb::PlanRoutesResponse>, Status> {
        let deadline = deadline_of(&self.planner, &request)?;
        let req = request.into_inner();
        let input = snapshot_input(req.snapshot)?;
        let limit = (req.time_limit_ms > 0).then(|| Duration::from_millis(u64::from(req.time_limit_ms)));
        let plan = self.planner.plan_routes(input, req.horizon, limit, req.seed, deadline).await?;
        Ok(Response::new(pb::PlanRoutesResponse {
            walks: walks_pb(&plan),
            covered: plan.covered as u32,
            upper_bound: plan.upper_bound as u32,
            status: plan.status.to_string(),
            elapsed_ms: plan.elapsed.as_secs_f64() * 1e3,
        }))
    }

    async fn create_plan_job(
        &self,
        request: Request<pb::CreatePlanJobRequest>,
    ) -> Result<Response<pb::PlanJob>, Status> {
        let req = request.into_inner();
        let input = snapshot_input(req.snapshot)?;
        let limit = (req.time_limit_ms > 0).then(|| Duration::from_millis(u64::from(req.time_limit_ms)));
        Ok(Response::new(job_pb(self.planner.create_plan_job(input, req.horizon, limit, req.seed)?)))
    }

    async fn get_plan_job(
        &self,
        request: Request<pb::GetPlanJobRequest>,
    ) -> Result<Response<pb::PlanJob>, Status> {
        Ok(Response::new(job_pb(self.planner.get_plan_job(&request.into_inner().id)?)))
    }

    async fn watch_plan_job(
        &self,
        request: Request<pb::GetPlanJobRequest>,
    ) -> Result<Response<Self::WatchPlanJobStream>, Status> {
        let rx = self.planner.watch_plan_job(&request.into_inner().id)?;
        Ok(Response::new(stream_of(rx, job_pb)))
    }

    async fn cancel_plan_job(
        &self,
        request: Request<pb::GetPlanJobRequest>,
    ) -> Result<Response<pb::PlanJob>, Status> {
        Ok(Response::new(job_pb(self.planner.cancel_plan_job(&request.into_inner().id).await?)))
    }

    async fn create_mission(
        &self,
        request: Request<pb::CreateMissionRequest>,
    ) -> Result<Response<pb::Mission>, Status> {
        let req = request.into_inner();
        let spec = MissionSpec {
            id: (!req.id.is_empty()).then_some(req.id),
            snapshot: snapshot_input(req.snapshot)?,
            task: req.task,
            controller: req.controller,
            model: req.model,
            simulate: req.simulate.map(|s| SimulateSpec { tick_hz: s.tick_hz, horizon: s.horizon }),
            repeat: false,
        };
        Ok(Response::new(mission_pb(self.planner.create_mission(spec)?)))
    }

    async fn get_mission(
        &self,
        request: Request<pb::GetMissionRequest>,
    ) -> Result<Response<pb::Mission>, Status> {
        Ok(Response::new(mission_pb(self.planner.get_mission(&request.into_inner().id)?)))
    }

    async fn list_missions(
        &self,
        request: Request<pb::ListMissionsRequest>,
    ) -> Result<Response<pb::ListMissionsResponse>, Status> {
        let req = request.into_inner();
        let (page, next_page_token) = self.planner.list_missions(req.page_size as usize, &req.page_token)?;
        Ok(Response::new(pb::ListMissionsResponse {
            missions: page.into_iter().map(mission_pb).collect(),
            next_page_token,
        }))
    }

    async fn delete_mission(
        &self,
        request: Request<pb::GetMissionRequest>,
    ) -> Result<Response<pb::Mission>, Status> {
        Ok(Response::new(mission_pb(self.planner.delete_mission(&request.into_inner().id)?)))
    }

    async fn watch_mission(
        &self,
        request: Request<pb::GetMissionRequest>,
    ) -> Result<Response<Self::WatchMissionStream>, Status> {
        let rx = self.planner.watch_mission(&request.into_inner().id)?;
        Ok(Response::new(Box::pin(
            ReceiverStream::new(rx).map(|item| item.map(event_pb).map_err(Status::from)),
        )))
    }

    async fn list_models(
        &self,
        _request: Request<pb::ListModelsRequest>,
    ) -> Result<Response<pb::ListModelsResponse>, Status> {
        let (models, default) = self.planner.models();
        Ok(Response::new(pb::ListModelsResponse {
            models: models
                .iter()
                .enumerate()
                .map(|(i, m)| pb::Model {
                    name: m.name.clone(),
                    version: m.version.clone(),
                    task: m.task.clone(),
                    architecture: m.architecture.clone(),
                    k: m.k as u32,
                    parameters: m.parameters as u32,
                    is_default: i == default,
                    manifest_json: m.manifest.clone(),
                })
                .collect(),
        }))
    }
}

/// A `NextActions` message counted in the raw bytes, decoded and its snapshot validated, as the service
/// does before any work: for the fuzz target of the protobuf decoder.
pub fn decode_next_actions(message: &[u8], limits: &super::Limits) -> Result<Snapshot, ServiceError> {
    let _ = super::wire::check_request(message, 1, limits)?;
    let req = <pb::NextActionsRequest as prost::Message>::decode(message)
        .map_err(|e| ServiceError::invalid("message", format!("malformed protobuf: {e}")))?;
    snapshot_input(req.snapshot)?.validate(limits)
}
