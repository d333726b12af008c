//! The gRPC transport: protobuf messages to and from the internal API, and [`ServiceError`] to status
//! codes (the one place that mapping lives).

use std::sync::Arc;
use std::time::Duration;

use tonic::{Request, Response, Status};

use super::api::{Planner, ServiceError, SnapshotInput};
use crate::core::{RobotState, Snapshot, WaypointState};

/// The generated protobuf types and service traits.
#[allow(missing_docs, unreachable_pub, clippy::all, clippy::pedantic)]
pub mod pb {
    tonic::include_proto!("covplan.v1");

    /// The encoded file descriptor set, for server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("covplan_descriptor");
}

impl From<ServiceError> for Status {
    fn from(e: ServiceError) -> Self {
        let message = e.to_string();
        match e {
            ServiceError::InvalidArgument { .. } => Status::invalid_argument(message),
            ServiceError::NotFound(_) => Status::not_found(message),
            ServiceError::ResourceExhausted(_) => Status::resource_exhausted(message),
            ServiceError::Unauthenticated(_) => Status::unauthenticated(message),
            ServiceError::Internal(_) => Status::internal(message),
        }
    }
}

/// A domain snapshot as the protobuf message a client sends (the load generator and the tests).
impl From<&Snapshot> for pb::Snapshot {
    fn from(snap: &Snapshot) -> Self {
        pb::Snapshot {
            waypoints: snap
                .waypoint_states()
                .map(|w| pb::Waypoint {
                    id: w.id,
                    x: w.position[0],
                    y: w.position[1],
                    interest: w.interest,
                    frontier: w.frontier,
                })
                .collect(),
            edges: snap.graph().edges().map(|(a, b)| pb::Edge { a: snap.id(a), b: snap.id(b) }).collect(),
            robots: snap
                .robot_ids()
                .iter()
                .zip(snap.robot_waypoints())
                .map(|(&id, &w)| pb::Robot { id, waypoint: snap.id(w) })
                .collect(),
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
    async fn next_actions(
        &self,
        request: Request<pb::NextActionsRequest>,
    ) -> Result<Response<pb::NextActionsResponse>, Status> {
        let req = request.into_inner();
        let input = snapshot_input(req.snapshot)?;
        let out = self.planner.next_actions(input, Some(&req.model)).await?;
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
        let req = request.into_inner();
        let input = snapshot_input(req.snapshot)?;
        let limit = (req.time_limit_ms > 0).then(|| Duration::from_millis(u64::from(req.time_limit_ms)));
        let plan = self.planner.plan_routes(input, req.horizon, limit, req.seed).await?;
        Ok(Response::new(pb::PlanRoutesResponse {
            walks: plan.walks.into_iter().map(|(robot, waypoints)| pb::Walk { robot, waypoints }).collect(),
            covered: plan.covered as u32,
            upper_bound: plan.upper_bound as u32,
            status: plan.status.to_string(),
            elapsed_ms: plan.elapsed.as_secs_f64() * 1e3,
        }))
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
