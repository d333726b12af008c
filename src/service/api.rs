//! The service's one internal API: validated domain requests in, domain results out. gRPC and REST only
//! translate to and from it, so both give the same answers and the same errors.

use std::cell::RefCell;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use dashmap::DashMap;
use tokio::sync::{Semaphore, oneshot};
use tokio_util::sync::CancellationToken;

use super::budget::{MemoryBudget, Reservation, mib};
use crate::clock::Deadline;
use crate::core::CoreError;
use crate::core::sim::resolve_moves;
use crate::core::snapshot::{RobotState, Snapshot, WaypointId, WaypointState};
use crate::gnn::{Architecture, Kernel};
use crate::gnn::{
    ObsGraph, SHIPPED_MODELS, ShippedModel, Workspace, candidate_probabilities, decode_with_probabilities,
};
use crate::routing::{self, SolveStatus, SolverOptions};

/// Why a request failed; mapped once to gRPC codes (`grpc.rs`) and once to HTTP statuses (`http.rs`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ServiceError {
    /// The request is malformed or over a limit; nothing was done.
    #[error("invalid {field}: {reason}")]
    InvalidArgument {
        /// The field at fault, e.g. `snapshot.edges[3]`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A named thing does not exist.
    #[error("{0}")]
    NotFound(String),
    /// A thing with that name exists already.
    #[error("{0}")]
    AlreadyExists(String),
    /// A shared budget (worker slots, stored jobs, memory) is spent for now; retry later.
    #[error("{0}")]
    ResourceExhausted(String),
    /// The request body or message is larger than the server accepts.
    #[error("{0}")]
    TooLarge(String),
    /// A REST body that is not declared as JSON.
    #[error("{0}")]
    UnsupportedMediaType(String),
    /// Authentication is required or failed.
    #[error("{0}")]
    Unauthenticated(String),
    /// The request's deadline passed before the answer was ready; the work was abandoned.
    #[error("{0}")]
    DeadlineExceeded(String),
    /// The server is shutting down.
    #[error("{0}")]
    Unavailable(String),
    /// The server failed.
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServiceError {
    /// An invalid-argument error; both parts are cut to a bounded length, since either may carry
    /// client text.
    pub(super) fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::InvalidArgument { field: bounded(&field.into(), 128), reason: bounded(&reason.into(), 512) }
    }
}

/// `text` cut to at most `max` bytes (at a character boundary) with an ellipsis: error messages quote
/// client input, and a 1 MB model name must not come back in full.
pub fn bounded(text: &str, max: usize) -> String {
    if text.len() <= max {
        return text.to_string();
    }
    let mut end = max;
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}... ({} bytes)", &text[..end], text.len())
}

/// A client-given name as error messages quote it: at most 64 bytes.
pub(super) fn quoted(name: &str) -> String {
    bounded(name, 64)
}

/// Sizes the service accepts, and its concurrency bounds.
#[derive(Debug, Clone)]
pub struct Limits {
    /// Most waypoints in a snapshot.
    pub max_waypoints: usize,
    /// Most robots in a snapshot.
    pub max_robots: usize,
    /// Most edges in a snapshot.
    pub max_edges: usize,
    /// Largest request body in bytes (gRPC message or JSON body).
    pub max_request_bytes: usize,
    /// Requests computing or waiting for a worker at once; beyond it requests fail at once with
    /// `RESOURCE_EXHAUSTED` / 429.
    pub max_in_flight: usize,
    /// Longest expert solve a request may ask for.
    pub max_plan_time: Duration,
    /// Solve time when a request gives none.
    pub default_plan_time: Duration,
    /// Longest plan horizon.
    pub max_horizon: u32,
    /// Plan jobs kept at once (queued, running, or finished and not yet expired).
    pub max_jobs: usize,
    /// Plan jobs solving at once (each on its own thread of the job pool); the rest wait, queued.
    pub max_running_jobs: usize,
    /// Solve time of a plan job that gives none.
    pub default_job_time: Duration,
    /// Longest solve a plan job may ask for.
    pub max_job_time: Duration,
    /// How long a finished plan job stays readable.
    pub job_ttl: Duration,
    /// Missions kept at once.
    pub max_missions: usize,
    /// A mission with no update (no NextActions call, no simulated step) for this long is removed.
    pub mission_ttl: Duration,
    /// Fastest simulation tick rate, steps per second.
    pub max_tick_hz: f64,
    /// Longest simulated mission, in steps.
    pub max_sim_steps: u32,
    /// Deadline of a request that carries none (`grpc-timeout` or `X-Timeout-Ms`).
    pub request_timeout: Duration,
    /// Memory all expert solves together may hold (PlanRoutes calls and running plan jobs), by
    /// [`routing::memory_estimate`]; a solve that alone needs more is refused.
    pub max_plan_memory: usize,
    /// Memory all stored missions together may hold (their snapshots, visited sets and simulations).
    pub max_mission_memory: usize,
    /// Most interest waypoints one mission tracks (its starting ones and those later snapshots add).
    pub max_mission_interest: usize,
    /// Memory all requests being decoded and served together may hold for their bodies and decoded
    /// snapshots (estimated from the body size and, for gRPC, the counts in the raw message).
    pub max_decode_memory: usize,
    /// Most missions one `ListMissions` page holds.
    pub max_page_size: usize,
    /// Threads solving PlanRoutes calls (at low priority, so NextActions keeps its workers).
    pub plan_workers: usize,
    /// PlanRoutes calls solving or queued at once; more are refused at once.
    pub max_plans_in_flight: usize,
    /// Threads stepping simulated missions (at low priority).
    pub sim_workers: usize,
}

impl Limits {
    /// The longest list any snapshot may hold: the largest of the three size limits. JSON parsing stops a
    /// longer list while reading it; each list is then checked against its own limit.
    pub fn max_list_len(&self) -> usize {
        self.max_waypoints.max(self.max_edges).max(self.max_robots)
    }
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_waypoints: 100_000,
            max_robots: 10_000,
            max_edges: 400_000,
            max_request_bytes: 32 * 1024 * 1024,
            max_in_flight: 256,
            max_plan_time: Duration::from_secs(60),
            default_plan_time: Duration::from_secs(2),
            max_horizon: 10_000,
            max_jobs: 256,
            max_running_jobs: 1,
            default_job_time: Duration::from_secs(10),
            max_job_time: Duration::from_secs(600),
            job_ttl: Duration::from_secs(600),
            max_missions: 1000,
            mission_ttl: Duration::from_secs(3600),
            max_tick_hz: 100.0,
            max_sim_steps: 10_000,
            request_timeout: Duration::from_secs(75),
            max_plan_memory: 4 << 30,
            max_mission_memory: 2 << 30,
            max_mission_interest: 100_000,
            max_decode_memory: 1 << 30,
            max_page_size: 100,
            plan_workers: 1,
            max_plans_in_flight: 4,
            sim_workers: 1,
        }
    }
}

/// A snapshot as the transports deliver it, before validation.
#[derive(Debug, Clone, Default)]
pub struct SnapshotInput {
    /// Waypoints.
    pub waypoints: Vec<WaypointState>,
    /// Undirected edges by waypoint id.
    pub edges: Vec<(WaypointId, WaypointId)>,
    /// Robots.
    pub robots: Vec<RobotState>,
}

/// A domain snapshot in transport terms, for clients: the demo mission and the wire conversions.
impl From<&Snapshot> for SnapshotInput {
    fn from(snap: &Snapshot) -> Self {
        Self {
            waypoints: snap.waypoint_states().collect(),
            edges: snap.graph().edges().map(|(a, b)| (snap.id(a), snap.id(b))).collect(),
            robots: snap
                .robot_ids()
                .iter()
                .zip(snap.robot_waypoints())
                .map(|(&id, &w)| RobotState { id, waypoint: snap.id(w) })
                .collect(),
        }
    }
}

impl SnapshotInput {
    /// Checks sizes against `limits`, then every id, edge and position; errors name the field.
    pub fn validate(&self, limits: &Limits) -> Result<Snapshot, ServiceError> {
        for (field, len, max) in [
            ("snapshot.waypoints", self.waypoints.len(), limits.max_waypoints),
            ("snapshot.edges", self.edges.len(), limits.max_edges),
            ("snapshot.robots", self.robots.len(), limits.max_robots),
        ] {
            if len > max {
                return Err(ServiceError::invalid(field, format!("{len} entries, the limit is {max}")));
            }
        }
        Snapshot::new(&self.waypoints, &self.edges, &self.robots).map_err(|e| match e {
            CoreError::Invalid { field, reason } => {
                ServiceError::invalid(format!("snapshot.{field}"), reason)
            }
            other => ServiceError::invalid("snapshot", other.to_string()),
        })
    }
}

/// A model the server answers with.
#[derive(Debug, Clone)]
pub struct LoadedModel {
    /// Its name (a shipped model's directory name).
    pub name: String,
    /// The first 12 hex digits of its weights' sha256.
    pub version: String,
    /// `coverage` or `exploration`.
    pub task: String,
    /// `linear` or `non-linear`.
    pub architecture: String,
    /// Receptive field.
    pub k: usize,
    /// Weight count.
    pub parameters: usize,
    /// The manifest, as JSON.
    pub manifest: String,
    /// The kernel on one thread, for small teams.
    pub(super) kernel: Arc<Kernel>,
    /// The same weights split over two threads, for teams of `WIDE_TEAM` robots or more.
    wide: Arc<Kernel>,
}

/// Teams at least this large are scored on two threads (smaller cones do not pay for the split).
const WIDE_TEAM: usize = 50;

/// One robot's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotAction {
    /// The robot's id.
    pub robot: u64,
    /// Where it should go next.
    pub next_waypoint: WaypointId,
    /// Its candidates (own waypoint first) with logit and probability.
    pub candidates: Vec<(WaypointId, f32, f32)>,
    /// It did not get its best-scoring candidate.
    pub held_back: bool,
}

/// The answer to NextActions.
#[derive(Debug, Clone)]
pub struct NextActions {
    /// Per robot, in request order.
    pub actions: Vec<RobotAction>,
    /// The model that answered.
    pub model: String,
    /// Its version.
    pub model_version: String,
    /// Time spent, including waiting for a worker.
    pub elapsed: Duration,
}

/// The answer to PlanRoutes.
#[derive(Debug, Clone)]
pub struct RoutePlan {
    /// Per robot (id), its walk of waypoint ids.
    pub walks: Vec<(u64, Vec<WaypointId>)>,
    /// Interest waypoints covered.
    pub covered: usize,
    /// Upper bound on coverage.
    pub upper_bound: usize,
    /// `completed` or `time_limit`.
    pub status: &'static str,
    /// Time spent.
    pub elapsed: Duration,
}

thread_local! {
    static WORKSPACE: RefCell<Workspace> = RefCell::new(Workspace::default());
}

/// The planner behind both transports: the models, a worker pool for CPU-bound work, plan jobs,
/// missions, and the limits.
pub struct Planner {
    pub(super) models: Vec<LoadedModel>,
    pub(super) default_model: usize,
    pub(super) pool: Arc<rayon::ThreadPool>,
    permits: Arc<Semaphore>,
    pub(super) limits: Limits,
    /// PlanRoutes solves, with their own admission bound.
    plan_pool: Arc<rayon::ThreadPool>,
    plan_permits: Arc<Semaphore>,
    /// Simulated missions' steps.
    pub(super) sim_pool: Arc<rayon::ThreadPool>,
    /// Long expert solves run here, so they never starve NextActions of workers.
    pub(super) job_pool: Arc<rayon::ThreadPool>,
    pub(super) job_slots: Arc<Semaphore>,
    pub(super) jobs: DashMap<String, Arc<super::jobs::Job>>,
    pub(super) missions: DashMap<String, Arc<super::missions::Mission>>,
    pub(super) next_id: AtomicU64,
    /// Fired once by [`Planner::shutdown`]: jobs are cancelled, simulations and event streams end.
    pub(super) shutdown: CancellationToken,
    pub(super) metrics: super::metrics::Metrics,
    /// Fired by shutdown: running PlanRoutes solves stop and answer with their best plan so far.
    solves: routing::CancelToken,
    /// Held by every running solve: PlanRoutes calls and plan jobs.
    pub(super) plan_memory: Arc<MemoryBudget>,
    /// Held by every stored mission.
    pub(super) mission_memory: Arc<MemoryBudget>,
    /// Held by every request with a snapshot while it is decoded and served.
    pub(super) decode_memory: Arc<MemoryBudget>,
}

impl std::fmt::Debug for Planner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Planner").field("models", &self.models.len()).field("limits", &self.limits).finish()
    }
}

impl Planner {
    /// Loads every shipped model (the default first is `default_model`, or the coverage default), with
    /// `workers` threads for inference and planning.
    pub fn new(default_model: Option<&str>, workers: usize, limits: Limits) -> Result<Self, ServiceError> {
        let mut models = Vec::new();
        for m in SHIPPED_MODELS {
            models.push(Self::load(m)?);
        }
        let default_name = default_model.unwrap_or(ShippedModel::default_for("coverage").name);
        let default_model = models.iter().position(|m| m.name == default_name).ok_or_else(|| {
            ServiceError::NotFound(format!("default model `{default_name}` is not a shipped model"))
        })?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(workers.max(1))
            .thread_name(|i| format!("covplan-worker-{i}"))
            .build()
            .map_err(|e| ServiceError::Internal(e.to_string()))?;
        let job_pool = background_pool("job", limits.max_running_jobs)?;
        let plan_pool = background_pool("plan", limits.plan_workers)?;
        let sim_pool = background_pool("sim", limits.sim_workers)?;
        let plan_permits = Arc::new(Semaphore::new(limits.max_plans_in_flight.max(1)));
        let permits = Arc::new(Semaphore::new(limits.max_in_flight.max(1)));
        let plan_memory = MemoryBudget::new("max_plan_memory", limits.max_plan_memory);
        let mission_memory = MemoryBudget::new("max_mission_memory", limits.max_mission_memory);
        let decode_memory = MemoryBudget::new("max_decode_memory", limits.max_decode_memory);
        let job_slots = Arc::new(Semaphore::new(limits.max_running_jobs.max(1)));
        Ok(Self {
            models,
            default_model,
            pool: Arc::new(pool),
            permits,
            limits,
            plan_pool: Arc::new(plan_pool),
            plan_permits,
            sim_pool: Arc::new(sim_pool),
            job_pool: Arc::new(job_pool),
            job_slots,
            jobs: DashMap::new(),
            missions: DashMap::new(),
            next_id: AtomicU64::new(1),
            shutdown: CancellationToken::new(),
            metrics: super::metrics::Metrics::default(),
            solves: routing::CancelToken::new(),
            plan_memory,
            mission_memory,
            decode_memory,
        })
    }

    /// A fresh, unguessable id such as `job-5f0c...` (128 random bits): ids never repeat across
    /// restarts, and one client cannot guess another's jobs or missions.
    pub(super) fn new_id(&self, prefix: &str) -> String {
        let mut bytes = [0u8; 16];
        let n = self.next_id.fetch_add(1, Ordering::Relaxed);
        // The OS generator; should it fail, a counter mixed with the clock keeps ids unique if guessable.
        if getrandom::fill(&mut bytes).is_err() {
            let nanos = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos());
            bytes.copy_from_slice(&(nanos ^ u128::from(n)).to_le_bytes());
        }
        let hex: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
        format!("{prefix}-{hex}")
    }

    /// Stops accepting jobs, missions and plans, cancels running jobs (their watchers get the final event),
    /// stops running PlanRoutes solves (they answer with their best plan so far) and ends simulations and
    /// event streams. In-flight NextActions calls finish.
    pub fn shutdown(&self) {
        self.shutdown.cancel();
        self.solves.cancel();
        for job in &self.jobs {
            job.cancel();
        }
    }

    /// A token that fires when [`Planner::shutdown`] is called.
    pub fn shutdown_token(&self) -> CancellationToken {
        self.shutdown.clone()
    }

    /// True once [`Planner::shutdown`] was called.
    pub fn is_shutting_down(&self) -> bool {
        self.shutdown.is_cancelled()
    }

    pub(super) fn refuse_if_shutting_down(&self) -> Result<(), ServiceError> {
        if self.is_shutting_down() {
            return Err(ServiceError::Unavailable("the server is shutting down".into()));
        }
        Ok(())
    }

    /// The model index for `name` (empty or `None`: `fallback`, else the default).
    pub(super) fn model_index(
        &self,
        name: Option<&str>,
        fallback: Option<&str>,
    ) -> Result<usize, ServiceError> {
        let Some(name) = name.filter(|m| !m.is_empty()).or(fallback.filter(|m| !m.is_empty())) else {
            return Ok(self.default_model);
        };
        self.models.iter().position(|m| m.name == name).ok_or_else(|| {
            let known: Vec<&str> = self.models.iter().map(|m| m.name.as_str()).collect();
            ServiceError::invalid(
                "model",
                format!("unknown model `{}` (known: {})", quoted(name), known.join(", ")),
            )
        })
    }

    /// The metrics registry's text exposition (Prometheus format), with the gauges read now.
    pub fn metrics_text(&self) -> String {
        self.metrics.encode(self.in_flight(), self.active_jobs(), self.missions.len())
    }

    /// Counts one request refused for its missing or wrong token.
    pub fn observe_unauthenticated(&self) {
        self.metrics.observe_unauthenticated();
    }

    /// Records one finished request for the metrics.
    pub fn observe_request(&self, operation: &str, transport: &'static str, code: &str, elapsed: Duration) {
        self.metrics.observe_request(operation, transport, code, elapsed);
    }

    fn load(m: &ShippedModel) -> Result<LoadedModel, ServiceError> {
        let kernel = m.kernel().map_err(|e| ServiceError::Internal(format!("model {}: {e}", m.name)))?;
        let cfg = kernel.config().clone();
        Ok(LoadedModel {
            name: m.name.to_string(),
            version: crate::gnn::sha256_hex(m.weights())[..12].to_string(),
            task: m.task.to_string(),
            architecture: match cfg.architecture {
                Architecture::Linear => "linear".into(),
                Architecture::NonLinear => "non-linear".into(),
            },
            k: cfg.k,
            parameters: cfg.parameter_count(),
            manifest: m.manifest.to_string(),
            wide: Arc::new(kernel.clone().with_threads(2)),
            kernel: Arc::new(kernel),
        })
    }

    /// The limits in force.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Every model, and which is the default.
    pub fn models(&self) -> (&[LoadedModel], usize) {
        (&self.models, self.default_model)
    }

    /// PlanRoutes calls in flight (solving or queued for the plan pool).
    pub fn plans_in_flight(&self) -> usize {
        self.limits.max_plans_in_flight.max(1) - self.plan_permits.available_permits()
    }

    /// Requests in flight (computing or queued for a worker).
    pub fn in_flight(&self) -> usize {
        self.limits.max_in_flight.max(1) - self.permits.available_permits()
    }

    /// Runs `work` on the worker pool, or fails at once when `max_in_flight` requests are in flight.
    /// Work whose `deadline` passed while it waited for a worker is skipped, and the caller stops waiting
    /// at the deadline.
    async fn run<T: Send + 'static>(
        &self,
        deadline: Instant,
        work: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, ServiceError> {
        let permit = self.permits.clone().try_acquire_owned().map_err(|_| {
            ServiceError::ResourceExhausted(format!(
                "{} requests in flight, the limit; retry later",
                self.limits.max_in_flight
            ))
        })?;
        run_on(&self.pool, permit, deadline, work).await
    }

    /// [`Planner::run`] for PlanRoutes: its own pool and admission bound (`max_plans_in_flight`).
    async fn run_plan<T: Send + 'static>(
        &self,
        deadline: Instant,
        work: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, ServiceError> {
        let permit = self.plan_permits.clone().try_acquire_owned().map_err(|_| {
            ServiceError::ResourceExhausted(format!(
                "{} PlanRoutes calls in flight, the limit (max_plans_in_flight); retry later or use a plan job",
                self.limits.max_plans_in_flight
            ))
        })?;
        run_on(&self.plan_pool, permit, deadline, work).await
    }

    /// The deadline of a request that arrived now with `timeout` (None: the server's default).
    pub fn deadline(&self, timeout: Option<Duration>) -> Instant {
        Instant::now() + timeout.unwrap_or(self.limits.request_timeout)
    }

    /// Each robot's next waypoint from `model` (empty or `None`: the mission's model, else the default).
    /// With a `mission_id`, the snapshot then updates that mission (see [`super::missions`]).
    pub async fn next_actions(
        &self,
        input: SnapshotInput,
        model: Option<&str>,
        mission_id: Option<&str>,
        deadline: Instant,
    ) -> Result<NextActions, ServiceError> {
        let started = Instant::now();
        let mission = match mission_id.filter(|m| !m.is_empty()) {
            Some(id) => {
                let m = self.mission(id)?;
                if m.simulated {
                    return Err(ServiceError::invalid(
                        "mission_id",
                        format!("mission `{id}` is simulated by the server; it takes no NextActions updates"),
                    ));
                }
                Some(m)
            }
            None => None,
        };
        let index = self.model_index(model, mission.as_ref().map(|m| m.model.as_str()))?;
        let snapshot = Arc::new(input.validate(&self.limits)?);
        if let Some(mission) = &mission {
            mission.admit(&snapshot, self.limits.max_mission_interest)?;
        }
        let loaded = &self.models[index];
        // Shared, not cloned: a clone would copy every weight on each request.
        let kernel =
            if snapshot.num_robots() >= WIDE_TEAM { loaded.wide.clone() } else { loaded.kernel.clone() };
        let snap = snapshot.clone();
        let (actions, inference) = self
            .run(deadline, move || {
                let t = Instant::now();
                let actions = actions_of(&snap, &kernel);
                (actions, t.elapsed())
            })
            .await?;
        self.metrics.observe_inference(&loaded.name, inference);
        // Only a request that succeeded updates its mission: a rejected one changes nothing.
        if let Some(mission) = mission {
            mission.observe_snapshot(&snapshot);
        }
        Ok(NextActions {
            actions,
            model: loaded.name.clone(),
            model_version: loaded.version.clone(),
            elapsed: started.elapsed(),
        })
    }

    /// Checks a plan request's horizon and time limit (`default` when `None`, at most `max`).
    pub(super) fn check_plan_request(
        &self,
        horizon: u32,
        time_limit: Option<Duration>,
        default: Duration,
        max: Duration,
    ) -> Result<Duration, ServiceError> {
        if horizon == 0 || horizon > self.limits.max_horizon {
            return Err(ServiceError::invalid(
                "horizon",
                format!("{horizon} moves; must be 1 to {}", self.limits.max_horizon),
            ));
        }
        let limit = time_limit.unwrap_or(default);
        if limit > max {
            return Err(ServiceError::invalid(
                "time_limit_ms",
                format!("{} ms, the limit is {} ms", limit.as_millis(), max.as_millis()),
            ));
        }
        Ok(limit)
    }

    /// The expert plan for `input` within `time_limit` (the default when `None`), cut short so that it
    /// answers before `deadline`.
    pub async fn plan_routes(
        &self,
        input: SnapshotInput,
        horizon: u32,
        time_limit: Option<Duration>,
        seed: u64,
        deadline: Instant,
    ) -> Result<RoutePlan, ServiceError> {
        let started = Instant::now();
        let limit = self.check_plan_request(
            horizon,
            time_limit,
            self.limits.default_plan_time,
            self.limits.max_plan_time,
        )?;
        self.refuse_if_shutting_down()?;
        let snapshot = input.validate(&self.limits)?;
        let reservation = self.reserve_plan_memory(&snapshot)?;
        let cancel = self.solves.clone();
        // Leave a little of the request's time for the answer to travel back.
        let remaining = deadline.saturating_duration_since(Instant::now());
        let limit = limit.min(remaining.saturating_sub(remaining / 20));
        let (snapshot, plan) = self
            .run_plan(deadline, move || {
                let _held = reservation;
                let options = SolverOptions { seed, threads: 1, ..SolverOptions::default() };
                let quota = Deadline::new(Some(limit)).with_cancel(cancel);
                routing::solve(&snapshot, horizon, &options, &quota, &|_| {}).map(|p| (snapshot, p))
            })
            .await?
            .map_err(|e| ServiceError::Internal(e.to_string()))?;
        Ok(route_plan(&snapshot, plan, started.elapsed()))
    }
}

impl Planner {
    /// Holds `bytes` of the decode memory budget for a request's body and decoded snapshot, or refuses
    /// with `RESOURCE_EXHAUSTED` (429, retry soon) while other requests hold it.
    pub(super) fn reserve_decode_memory(&self, bytes: usize) -> Result<Reservation, ServiceError> {
        self.decode_memory.try_reserve(bytes).map_err(|_| {
            ServiceError::ResourceExhausted(format!(
                "requests being decoded hold the max_decode_memory of {} MiB (this one needs {} MiB); retry later",
                mib(self.decode_memory.limit()),
                mib(bytes)
            ))
        })
    }

    /// The plan memory a solve of `snapshot` needs; refuses one that alone needs more than the whole
    /// budget (`InvalidArgument`: it can never run here).
    pub(super) fn check_plan_memory(&self, snapshot: &Snapshot) -> Result<usize, ServiceError> {
        let need = routing::memory_estimate(snapshot);
        if need > self.plan_memory.limit() {
            return Err(ServiceError::invalid(
                "snapshot",
                format!(
                    "planning it needs about {} MiB (hop tables of {} waypoints), over the {} of {} MiB",
                    mib(need),
                    snapshot.len(),
                    self.plan_memory.name(),
                    mib(self.plan_memory.limit())
                ),
            ));
        }
        Ok(need)
    }

    /// Holds the plan memory a solve of `snapshot` needs, or refuses: `InvalidArgument` when it can never
    /// fit, `ResourceExhausted` while other solves hold the budget.
    pub(super) fn reserve_plan_memory(&self, snapshot: &Snapshot) -> Result<Reservation, ServiceError> {
        let need = self.check_plan_memory(snapshot)?;
        // `check_plan_memory` refused what can never fit, so a refusal here is the budget in use.
        self.plan_memory.try_reserve(need).map_err(|_| {
            ServiceError::ResourceExhausted(format!(
                "other solves hold the plan memory budget ({} of {} MiB in use, this one needs {} MiB); \
                 retry later",
                mib(self.plan_memory.used()),
                mib(self.plan_memory.limit()),
                mib(need)
            ))
        })
    }
}

/// Runs `work` on `pool` holding `permit`; skipped when `deadline` passed while it waited, and the caller
/// stops waiting at the deadline.
async fn run_on<T: Send + 'static>(
    pool: &rayon::ThreadPool,
    permit: tokio::sync::OwnedSemaphorePermit,
    deadline: Instant,
    work: impl FnOnce() -> T + Send + 'static,
) -> Result<T, ServiceError> {
    let (tx, rx) = oneshot::channel();
    pool.spawn(move || {
        if Instant::now() < deadline {
            let _ = tx.send(work());
        }
        drop(permit);
    });
    let expired = || ServiceError::DeadlineExceeded("the request's deadline passed".into());
    match tokio::time::timeout_at(deadline.into(), rx).await {
        Ok(Ok(out)) => Ok(out),
        Ok(Err(_)) if Instant::now() >= deadline => Err(expired()),
        Ok(Err(_)) => Err(ServiceError::Internal("a worker stopped".into())),
        Err(_) => Err(expired()),
    }
}

/// Nice 10 on Linux (`Crossplatform(22)` maps to it): a tenth of the CPU weight of a normal thread, so a
/// NextActions worker that wakes up preempts background work at once, while background work still gets
/// a steady share and meets its own deadlines (at the lowest priority, nice 19, a 1 s PlanRoutes on a
/// loaded machine missed its deadline).
const BACKGROUND_PRIORITY: u8 = 22;

/// A pool for background work (expert solves, simulations): its threads run at a low scheduling
/// priority ([`BACKGROUND_PRIORITY`]), so that while they saturate the cores NextActions still gets a
/// worker at once.
fn background_pool(name: &'static str, threads: usize) -> Result<rayon::ThreadPool, ServiceError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .thread_name(move |i| format!("covplan-{name}-{i}"))
        .start_handler(|_| {
            // Not fatal: without it the pools still bound the work, only less strictly.
            let lowered = thread_priority::ThreadPriorityValue::try_from(BACKGROUND_PRIORITY)
                .map_err(|e| format!("{e:?}"))
                .and_then(|p| {
                    thread_priority::set_current_thread_priority(
                        thread_priority::ThreadPriority::Crossplatform(p),
                    )
                    .map_err(|e| format!("{e:?}"))
                });
            if let Err(e) = lowered {
                tracing::debug!("cannot lower a background thread's priority: {e}");
            }
        })
        .build()
        .map_err(|e| ServiceError::Internal(e.to_string()))
}

/// The solver's plan in the API's terms (walks keyed by robot id).
pub(super) fn route_plan(snapshot: &Snapshot, plan: routing::Plan, elapsed: Duration) -> RoutePlan {
    RoutePlan {
        walks: snapshot.robot_ids().iter().copied().zip(plan.walks).collect(),
        covered: plan.covered,
        upper_bound: plan.upper_bound,
        status: match plan.status {
            SolveStatus::Completed => "completed",
            SolveStatus::TimeLimit => "time_limit",
            SolveStatus::Cancelled => "cancelled",
        },
        elapsed,
    }
}

/// The policy's moves for `snapshot`, made conflict-free and checked against the simulator's move rule.
fn actions_of(snapshot: &Snapshot, kernel: &Kernel) -> Vec<RobotAction> {
    let graph = ObsGraph::from_snapshot(snapshot);
    let scores = WORKSPACE.with(|ws| kernel.logits(&graph, &mut ws.borrow_mut()).to_vec());
    let probabilities = candidate_probabilities(&graph, &scores);
    let mut targets = decode_with_probabilities(&graph, &scores, &probabilities);
    let current = snapshot.robot_waypoints().to_vec();
    // The decoder never asks for a conflicting move; the rule is applied anyway, so the answer holds by
    // construction of the simulator's own check.
    let held_by_rule = resolve_moves(&current, &mut targets);
    (0..snapshot.num_robots())
        .map(|r| {
            let range = graph.candidate_offsets[r] as usize..graph.candidate_offsets[r + 1] as usize;
            let best = range.clone().fold(range.start, |b, c| if scores[c] > scores[b] { c } else { b });
            RobotAction {
                robot: snapshot.robot_ids()[r],
                next_waypoint: snapshot.id(targets[r]),
                candidates: range
                    .map(|c| (snapshot.id(graph.candidate_waypoints[c]), scores[c], probabilities[c]))
                    .collect(),
                held_back: held_by_rule[r] || graph.candidate_waypoints[best] != targets[r],
            }
        })
        .collect()
}
