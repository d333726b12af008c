//! The wire contract: the protobuf messages generated from `proto/covplan/v1` (prost for gRPC, pbjson
//! for their proto3 JSON mapping, which REST uses), and their one translation to and from the internal
//! API, shared by both transports so that they cannot disagree.

use std::time::Duration;

use super::api::NextActionsSpec;
use super::engine::{ModelSet, NextActions, PlanSpec, RoutePlan, SnapshotInput};
use super::error::ServiceError;
use super::jobs::{JobState, JobStatus};
use super::missions::{MissionEvent, MissionInfo, MissionSpec, MissionStatus, SimulateSpec};
use super::sites::SiteInfo;
use crate::control::ControllerKind;
use crate::core::{RobotState, Snapshot, TaskKind, WaypointState};
use crate::gnn::Architecture;
use crate::routing::SolveStatus;

/// The generated protobuf types and service traits, with serde in the proto3 JSON mapping.
#[allow(missing_docs, unreachable_pub, clippy::all, clippy::pedantic)]
pub mod pb {
    tonic::include_proto!("covplan.v1");
    include!(concat!(env!("OUT_DIR"), "/covplan.v1.serde.rs"));

    /// The encoded file descriptor set, for server reflection and the OpenAPI document.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("covplan_descriptor");
}

/// A domain snapshot as the protobuf message a client sends (the load generator, `covplan request`, the
/// tests).
impl From<&Snapshot> for pb::Snapshot {
    fn from(snap: &Snapshot) -> Self {
        pb::Snapshot::from(&SnapshotInput::from(snap))
    }
}

/// A snapshot as it was sent (a mission's site).
impl From<&SnapshotInput> for pb::Snapshot {
    fn from(input: &SnapshotInput) -> Self {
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
            edges: input
                .edges
                .iter()
                .enumerate()
                .map(|(i, &(a, b))| pb::Edge { a, b, length: input.edge_lengths.get(i).copied() })
                .collect(),
            robots: robots_pb(&input.robots),
            ..pb::Snapshot::default()
        }
    }
}

fn robots_pb(robots: &[RobotState]) -> Vec<pb::Robot> {
    robots
        .iter()
        .map(|r| pb::Robot { id: r.id, waypoint: r.waypoint, committed_to: r.committed_to })
        .collect()
}

/// A snapshot in the columnar form (`waypoint_columns`, `edge_pairs`), the faster one to decode for large
/// maps.
pub fn columnar_pb(input: &SnapshotInput) -> pb::Snapshot {
    let w = &input.waypoints;
    // A flag column is left empty when no waypoint has the flag.
    let flags = |flag: fn(&WaypointState) -> bool| {
        if w.iter().any(flag) { w.iter().map(flag).collect() } else { Vec::new() }
    };
    pb::Snapshot {
        waypoint_columns: Some(pb::WaypointColumns {
            ids: w.iter().map(|w| w.id).collect(),
            x: w.iter().map(|w| w.position[0]).collect(),
            y: w.iter().map(|w| w.position[1]).collect(),
            interest: flags(|w| w.interest),
            frontier: flags(|w| w.frontier),
        }),
        edge_pairs: input.edges.iter().flat_map(|&(a, b)| [a, b]).collect(),
        edge_lengths: input.edge_lengths.clone(),
        robots: robots_pb(&input.robots),
        ..pb::Snapshot::default()
    }
}

/// A required message field: absent is "missing". Either form of the waypoints and of the edges, not
/// both.
pub fn snapshot_input(snapshot: Option<pb::Snapshot>) -> Result<SnapshotInput, ServiceError> {
    let s = snapshot.ok_or_else(|| ServiceError::invalid("snapshot", "missing"))?;
    let waypoints = match s.waypoint_columns {
        None => s
            .waypoints
            .iter()
            .map(|w| WaypointState {
                id: w.id,
                position: [w.x, w.y],
                interest: w.interest,
                frontier: w.frontier,
            })
            .collect(),
        Some(_) if !s.waypoints.is_empty() => {
            return Err(ServiceError::invalid(
                "snapshot.waypoint_columns",
                "send the waypoints as `waypoints` or as `waypoint_columns`, not both",
            ));
        }
        Some(c) => {
            let n = c.ids.len();
            for (field, len, optional) in [
                ("x", c.x.len(), false),
                ("y", c.y.len(), false),
                ("interest", c.interest.len(), true),
                ("frontier", c.frontier.len(), true),
            ] {
                if len != n && !(optional && len == 0) {
                    return Err(ServiceError::invalid(
                        format!("snapshot.waypoint_columns.{field}"),
                        format!(
                            "{len} entries for {n} ids (one per id{})",
                            if optional { ", or none" } else { "" }
                        ),
                    ));
                }
            }
            let flag = |column: &[bool], i: usize| column.get(i).copied().unwrap_or(false);
            c.ids
                .iter()
                .zip(c.x.iter().zip(&c.y))
                .enumerate()
                .map(|(i, (&id, (&x, &y)))| WaypointState {
                    id,
                    position: [x, y],
                    interest: flag(&c.interest, i),
                    frontier: flag(&c.frontier, i),
                })
                .collect()
        }
    };
    let (edges, edge_lengths) = if s.edge_pairs.is_empty() {
        let metric = s.edges.iter().filter(|e| e.length.is_some()).count();
        if metric != 0 && metric != s.edges.len() {
            let i = s.edges.iter().position(|e| e.length.is_none()).unwrap_or(0);
            return Err(ServiceError::invalid(
                format!("snapshot.edges[{i}].length"),
                "missing: give every edge a length, or none",
            ));
        }
        let lengths =
            if metric == 0 { Vec::new() } else { s.edges.iter().filter_map(|e| e.length).collect() };
        (s.edges.iter().map(|e| (e.a, e.b)).collect(), lengths)
    } else if !s.edges.is_empty() {
        return Err(ServiceError::invalid(
            "snapshot.edge_pairs",
            "send the edges as `edges` or as `edge_pairs`, not both",
        ));
    } else if s.edge_pairs.len() % 2 != 0 {
        return Err(ServiceError::invalid(
            "snapshot.edge_pairs",
            format!("{} ids do not make pairs", s.edge_pairs.len()),
        ));
    } else if !s.edge_lengths.is_empty() && s.edge_lengths.len() * 2 != s.edge_pairs.len() {
        return Err(ServiceError::invalid(
            "snapshot.edge_lengths",
            format!(
                "{} lengths for {} pairs (one per pair, or none)",
                s.edge_lengths.len(),
                s.edge_pairs.len() / 2
            ),
        ));
    } else {
        (s.edge_pairs.chunks_exact(2).map(|p| (p[0], p[1])).collect(), s.edge_lengths)
    };
    Ok(SnapshotInput {
        waypoints,
        edges,
        edge_lengths,
        robots: s
            .robots
            .iter()
            .map(|r| RobotState { id: r.id, waypoint: r.waypoint, committed_to: r.committed_to })
            .collect(),
    })
}

/// An enum field's number as its proto enum: an unknown number names the field.
fn known<E: TryFrom<i32>>(field: &str, value: i32) -> Result<E, ServiceError> {
    E::try_from(value).map_err(|_| ServiceError::invalid(field, format!("unknown value {value}")))
}

fn task_of(value: i32) -> Result<TaskKind, ServiceError> {
    Ok(match known::<pb::Task>("task", value)? {
        pb::Task::Unspecified | pb::Task::Coverage => TaskKind::Coverage,
        pb::Task::Exploration => TaskKind::Exploration,
    })
}

fn task_pb(task: TaskKind) -> pb::Task {
    match task {
        TaskKind::Coverage => pb::Task::Coverage,
        TaskKind::Exploration => pb::Task::Exploration,
    }
}

fn controller_of(value: i32) -> Result<ControllerKind, ServiceError> {
    Ok(match known::<pb::Controller>("controller", value)? {
        pb::Controller::Unspecified | pb::Controller::Gnn => ControllerKind::Gnn,
        pb::Controller::Greedy => ControllerKind::Greedy,
        pb::Controller::GreedyClaim => ControllerKind::GreedyClaim,
    })
}

/// A mission's controller on the wire; only the missions' kinds reach here.
fn controller_pb(controller: ControllerKind) -> pb::Controller {
    match controller {
        ControllerKind::Gnn => pb::Controller::Gnn,
        ControllerKind::Greedy => pb::Controller::Greedy,
        ControllerKind::GreedyClaim => pb::Controller::GreedyClaim,
        ControllerKind::Random | ControllerKind::Expert | ControllerKind::ExpertOpenLoop => {
            pb::Controller::Unspecified
        }
    }
}

fn plan_status_pb(status: SolveStatus) -> pb::PlanStatus {
    match status {
        SolveStatus::Completed => pb::PlanStatus::Completed,
        SolveStatus::TimeLimit => pb::PlanStatus::TimeLimit,
        SolveStatus::Cancelled => pb::PlanStatus::Cancelled,
    }
}

fn job_status_pb(status: JobStatus) -> pb::JobStatus {
    match status {
        JobStatus::Queued => pb::JobStatus::Queued,
        JobStatus::Running => pb::JobStatus::Running,
        JobStatus::Completed => pb::JobStatus::Completed,
        JobStatus::TimeLimit => pb::JobStatus::TimeLimit,
        JobStatus::Cancelled => pb::JobStatus::Cancelled,
        JobStatus::Failed => pb::JobStatus::Failed,
    }
}

fn mission_status_pb(status: MissionStatus) -> pb::MissionStatus {
    match status {
        MissionStatus::Active => pb::MissionStatus::Active,
        MissionStatus::Completed => pb::MissionStatus::Completed,
        MissionStatus::Deleted => pb::MissionStatus::Deleted,
        MissionStatus::Failed => pb::MissionStatus::Failed,
    }
}

fn millis(value: Option<u32>) -> Option<Duration> {
    value.map(|ms| Duration::from_millis(u64::from(ms)))
}

/// A NextActions request in the API's terms.
pub fn next_actions_spec(req: pb::NextActionsRequest) -> Result<NextActionsSpec, ServiceError> {
    Ok(NextActionsSpec {
        snapshot: snapshot_input(req.snapshot)?,
        model: req.model,
        mission_id: req.mission_id,
        decide_for: req.decide_for,
        moves_left: req.moves_left,
    })
}

/// A PlanRoutes or CreatePlanJob request in the API's terms.
pub fn plan_spec(req: pb::PlanRoutesRequest) -> Result<PlanSpec, ServiceError> {
    if req.speed.is_some() && req.duration_s.is_none() {
        return Err(ServiceError::invalid("speed", "applies to a plan by time only: give duration_s too"));
    }
    Ok(PlanSpec {
        snapshot: snapshot_input(req.snapshot)?,
        horizon: req.horizon,
        time_limit: millis(req.time_limit_ms),
        max_iterations: req.max_iterations,
        seed: req.seed,
        request_id: req.request_id,
        time: req
            .duration_s
            .map(|seconds| crate::routing::TimeBudget { seconds, speed: req.speed.unwrap_or(1.0) }),
    })
}

/// A CreateMission request in the API's terms.
pub fn mission_spec(req: pb::CreateMissionRequest) -> Result<MissionSpec, ServiceError> {
    Ok(MissionSpec {
        id: req.id,
        task: task_of(req.task)?,
        controller: controller_of(req.controller)?,
        snapshot: snapshot_input(req.snapshot)?,
        model: req.model,
        simulate: match req.simulate {
            Some(s) if s.decision_hz.is_some() && s.speed.is_none() => {
                return Err(ServiceError::invalid(
                    "simulate.decision_hz",
                    "applies to continuous time only: give simulate.speed too",
                ));
            }
            Some(s) => Some(SimulateSpec {
                tick_hz: s.tick_hz,
                horizon: s.horizon,
                continuous: s.speed.map(|v| (v, s.decision_hz.unwrap_or(10.0))),
            }),
            None => None,
        },
        repeat: false,
    })
}

/// The NextActions answer.
pub fn next_actions_pb(out: NextActions) -> pb::NextActionsResponse {
    pb::NextActionsResponse {
        actions: out
            .actions
            .into_iter()
            .map(|a| pb::RobotAction {
                robot: a.robot,
                next_waypoint: a.next_waypoint,
                candidates: a
                    .candidates
                    .into_iter()
                    .map(|(waypoint, score, probability)| pb::CandidateScore { waypoint, score, probability })
                    .collect(),
                held_back: a.held_back,
            })
            .collect(),
        model: out.model,
        model_version: out.model_version,
        elapsed_ms: out.elapsed.as_secs_f64() * 1e3,
    }
}

fn walks_pb(plan: &RoutePlan) -> Vec<pb::Walk> {
    plan.walks
        .iter()
        .map(|(robot, waypoints)| pb::Walk { robot: *robot, waypoints: waypoints.clone() })
        .collect()
}

/// The PlanRoutes answer.
pub fn plan_pb(plan: &RoutePlan) -> pb::PlanRoutesResponse {
    pb::PlanRoutesResponse {
        walks: walks_pb(plan),
        covered: plan.covered as u32,
        upper_bound: plan.upper_bound as u32,
        status: plan_status_pb(plan.status).into(),
        elapsed_ms: plan.elapsed.as_secs_f64() * 1e3,
    }
}

/// A plan job's state.
pub fn job_pb(job: JobState) -> pb::PlanJob {
    pb::PlanJob {
        id: job.id,
        status: job_status_pb(job.status).into(),
        best_stops: job.best_stops as u32,
        iterations: job.iterations,
        elapsed_ms: job.elapsed.as_secs_f64() * 1e3,
        result: job.result.map(|plan| pb::PlanJobResult {
            walks: walks_pb(&plan),
            covered: plan.covered as u32,
            upper_bound: plan.upper_bound as u32,
        }),
        error: job.error,
    }
}

/// The sites.
pub fn sites_pb(sites: Vec<SiteInfo>) -> pb::ListSitesResponse {
    let n = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
    pb::ListSitesResponse {
        sites: sites
            .into_iter()
            .map(|s| pb::Site {
                name: s.name,
                description: s.description,
                waypoints: n(s.waypoints),
                edges: n(s.edges),
                robots: n(s.robots),
            })
            .collect(),
    }
}

/// One mission event.
pub fn event_pb(e: MissionEvent) -> pb::MissionEvent {
    pb::MissionEvent {
        mission_id: e.mission_id,
        step: e.step,
        visited: e.visited as u32,
        remaining: e.remaining as u32,
        coverage: e.coverage,
        robots: e
            .robots
            .into_iter()
            .enumerate()
            .map(|(i, (robot, waypoint))| {
                let m = e.motion.get(i);
                pb::RobotPosition {
                    robot,
                    waypoint,
                    x: m.map(|m| m.position[0]),
                    y: m.map(|m| m.position[1]),
                    committed_to: m.and_then(|m| m.committed_to),
                }
            })
            .collect(),
        newly_visited: e.newly_visited,
        newly_discovered: e.newly_discovered,
        status: mission_status_pb(e.status).into(),
        event_id: e.event_id,
    }
}

/// A mission.
pub fn mission_pb(m: MissionInfo) -> pb::Mission {
    pb::Mission {
        id: m.id,
        task: task_pb(m.task).into(),
        controller: controller_pb(m.controller).into(),
        model: m.model,
        simulated: m.simulated,
        state: Some(event_pb(m.state)),
    }
}

/// A page of missions.
pub fn missions_pb((page, next_page_token): (Vec<MissionInfo>, String)) -> pb::ListMissionsResponse {
    pb::ListMissionsResponse { missions: page.into_iter().map(mission_pb).collect(), next_page_token }
}

/// The model list.
pub fn models_pb(set: &ModelSet) -> pb::ListModelsResponse {
    let default = set.default;
    pb::ListModelsResponse {
        load_errors: set
            .errors
            .iter()
            .map(|(model, error)| pb::ModelLoadError { model: model.clone(), error: error.clone() })
            .collect(),
        models: set
            .models
            .iter()
            .enumerate()
            .map(|(i, m)| pb::Model {
                name: m.name.clone(),
                version: m.version.clone(),
                task: task_pb(m.task).into(),
                architecture: match m.architecture {
                    Architecture::Linear => pb::Architecture::Linear,
                    Architecture::NonLinear => pb::Architecture::NonLinear,
                }
                .into(),
                k: m.k as u32,
                parameters: m.parameters as u32,
                features: m.features.name().to_string(),
                is_default: i == default,
                manifest_json: m.manifest.clone(),
            })
            .collect(),
    }
}
