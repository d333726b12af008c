//! The engine under the service: the loaded models, the worker pools with their admission bounds, the
//! shared memory budgets and snapshot validation, which like every other CPU-bound step runs on a pool,
//! never on the async I/O threads. The job and mission registries and the `Planner` sit on it.

use std::cell::RefCell;
use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::{OwnedSemaphorePermit, Semaphore, oneshot};
use tokio_util::sync::CancellationToken;

use super::budget::{MemoryBudget, Reservation, mib};
use super::error::{ServiceError, quoted};
use super::limits::Limits;
use super::metrics::Metrics;
use super::store::{SharedStore, Store, StoreError, StoredSnapshot};
use crate::clock::Deadline;
use crate::core::snapshot::{RobotState, Snapshot, WaypointId, WaypointState};
use crate::core::{CoreError, TaskKind};
use crate::gnn::{
    Architecture, Decision, FeatureSet, Kernel, RepositoryEntry, SHIPPED_MODELS, ShippedModel, Workspace,
};
use crate::routing::{self, SolveStatus, SolverOptions};

/// A snapshot as the transports deliver it, before validation.
#[derive(Debug, Clone, Default)]
pub struct SnapshotInput {
    /// Waypoints.
    pub waypoints: Vec<WaypointState>,
    /// Undirected edges by waypoint id.
    pub edges: Vec<(WaypointId, WaypointId)>,
    /// Metric edges: each edge's length, beside `edges`; empty when every edge is as long as the
    /// distance between its waypoints.
    pub edge_lengths: Vec<f64>,
    /// Robots.
    pub robots: Vec<RobotState>,
}

impl From<&SnapshotInput> for StoredSnapshot {
    fn from(s: &SnapshotInput) -> Self {
        Self {
            waypoints: s
                .waypoints
                .iter()
                .map(|w| (w.id, w.position[0], w.position[1], w.interest, w.frontier))
                .collect(),
            edges: s.edges.clone(),
            robots: s.robots.iter().map(|r| (r.id, r.waypoint)).collect(),
            transit: s.robots.iter().filter_map(|r| r.committed_to.map(|to| (r.id, to))).collect(),
            edge_lengths: s.edge_lengths.clone(),
        }
    }
}

impl From<StoredSnapshot> for SnapshotInput {
    fn from(s: StoredSnapshot) -> Self {
        Self {
            waypoints: s
                .waypoints
                .into_iter()
                .map(|(id, x, y, interest, frontier)| WaypointState {
                    id,
                    position: [x, y],
                    interest,
                    frontier,
                })
                .collect(),
            edges: s.edges,
            edge_lengths: s.edge_lengths,
            robots: s
                .robots
                .into_iter()
                .map(|(id, waypoint)| RobotState {
                    id,
                    waypoint,
                    committed_to: s.transit.iter().find(|&&(r, _)| r == id).map(|&(_, to)| to),
                })
                .collect(),
        }
    }
}

/// A domain snapshot in transport terms, for clients: the demo mission and the wire conversions.
impl From<&Snapshot> for SnapshotInput {
    fn from(snap: &Snapshot) -> Self {
        Self {
            waypoints: snap.waypoint_states().collect(),
            edges: snap.graph().edges().map(|(a, b)| (snap.id(a), snap.id(b))).collect(),
            edge_lengths: if snap.graph().is_metric() {
                snap.graph().edges().map(|(a, b)| snap.graph().edge_length(a, b)).collect()
            } else {
                Vec::new()
            },
            robots: snap
                .robot_ids()
                .iter()
                .enumerate()
                .map(|(r, &id)| RobotState {
                    id,
                    waypoint: snap.id(snap.robot_standing(r)),
                    committed_to: snap.robot_left(r).map(|_| snap.id(snap.robot_waypoints()[r])),
                })
                .collect(),
        }
    }
}

impl SnapshotInput {
    /// Checks sizes against `limits`, then every id, edge and position; errors name the field. CPU work
    /// that grows with the snapshot: call it on a pool ([`Engine::run`]).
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
        Snapshot::with_lengths(&self.waypoints, &self.edges, &self.edge_lengths, &self.robots).map_err(|e| {
            match e {
                CoreError::Invalid { field, reason } => {
                    ServiceError::invalid(format!("snapshot.{field}"), reason)
                }
                other => ServiceError::invalid("snapshot", other.to_string()),
            }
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
    /// The task it was trained for.
    pub task: TaskKind,
    /// Its aggregation.
    pub architecture: Architecture,
    /// Receptive field.
    pub k: usize,
    /// Weight count.
    pub parameters: usize,
    /// The node features it reads.
    pub features: FeatureSet,
    /// The manifest, as JSON.
    pub manifest: String,
    /// The kernel on one thread, for small teams.
    kernel: Arc<Kernel>,
    /// The same weights split over two threads, for teams of `WIDE_TEAM` robots or more.
    wide: Arc<Kernel>,
}

impl LoadedModel {
    fn load(m: &ShippedModel) -> Result<Self, ServiceError> {
        let kernel = m.kernel().map_err(|e| ServiceError::Internal(format!("model {}: {e}", m.name)))?;
        let cfg = kernel.config().clone();
        Ok(Self {
            name: m.name.to_string(),
            version: crate::gnn::weights_version(m.weights()),
            task: m.task,
            architecture: cfg.architecture,
            k: cfg.k,
            parameters: cfg.parameter_count(),
            features: cfg.features,
            manifest: m.manifest.to_string(),
            wide: Arc::new(kernel.clone().with_threads(2)),
            kernel: Arc::new(kernel),
        })
    }

    /// A model of the `--model-dir` repository.
    fn from_package(entry: &RepositoryEntry) -> Result<Self, crate::gnn::GnnError> {
        let p = crate::gnn::load_package(&entry.dir)?;
        let cfg = p.kernel.config().clone();
        Ok(Self {
            name: entry.name.clone(),
            version: entry.version.clone().unwrap_or(p.weights_version),
            task: p.task,
            architecture: cfg.architecture,
            k: cfg.k,
            parameters: cfg.parameter_count(),
            features: cfg.features,
            manifest: p.manifest,
            wide: Arc::new(p.kernel.clone().with_threads(2)),
            kernel: Arc::new(p.kernel),
        })
    }

    /// A copy of the weights on one thread, for a controller that owns them (a simulated mission).
    pub fn kernel(&self) -> Kernel {
        (*self.kernel).clone()
    }
}

/// Version order: numerically when both are numbers (Triton's version directories), else as text.
fn version_order(a: &str, b: &str) -> std::cmp::Ordering {
    match (a.parse::<u64>(), b.parse::<u64>()) {
        (Ok(x), Ok(y)) => x.cmp(&y),
        _ => a.cmp(b),
    }
}

/// The models the server answers with: the shipped ones, then the `--model-dir` repository's. Swapped
/// whole on a reload, so a request resolves its model in one set and keeps it (an `Arc`) to the end.
#[derive(Debug)]
pub struct ModelSet {
    /// Every model, each version its own entry.
    pub models: Vec<Arc<LoadedModel>>,
    /// Which is the default.
    pub default: usize,
    /// Repository entries that did not load, `(name or name@version, why)`; the others are served.
    pub errors: Vec<(String, String)>,
}

impl ModelSet {
    /// `name@version`, or `name`: its latest version.
    fn find(&self, name: &str) -> Option<&Arc<LoadedModel>> {
        match name.split_once('@') {
            Some((name, version)) => self.models.iter().find(|m| m.name == name && m.version == version),
            None => self
                .models
                .iter()
                .filter(|m| m.name == name)
                .max_by(|a, b| version_order(&a.version, &b.version)),
        }
    }

    /// The shipped models and those of `dir`. A repository model that fails to load is reported and, if
    /// `previous` served that name and version, still served from there.
    fn load(
        default: &str,
        dir: Option<&std::path::Path>,
        previous: Option<&ModelSet>,
    ) -> Result<Self, ServiceError> {
        // The shipped models are embedded and never change: a reload keeps the ones it has (they come
        // first in every set) rather than parsing and hashing their weights again.
        let mut models: Vec<Arc<LoadedModel>> = match previous {
            Some(p) => p.models[..SHIPPED_MODELS.len()].to_vec(),
            None => {
                SHIPPED_MODELS.iter().map(|m| LoadedModel::load(m).map(Arc::new)).collect::<Result<_, _>>()?
            }
        };
        let mut errors = Vec::new();
        if let Some(dir) = dir {
            let (entries, bad) = crate::gnn::scan_repository(dir)
                .map_err(|e| ServiceError::Internal(format!("model directory: {e}")))?;
            errors.extend(bad);
            for entry in entries {
                let label = match &entry.version {
                    Some(v) => format!("{}@{v}", entry.name),
                    None => entry.name.clone(),
                };
                if models.iter().any(|m| m.name == entry.name && entry.version.is_none()) {
                    errors.push((label, "the name of a shipped model".into()));
                    continue;
                }
                match LoadedModel::from_package(&entry) {
                    Ok(m) => models.push(Arc::new(m)),
                    Err(e) => {
                        let kept = previous.and_then(|p| {
                            p.models.iter().find(|m| {
                                m.name == entry.name && entry.version.as_ref().is_none_or(|v| *v == m.version)
                            })
                        });
                        if let Some(m) = kept {
                            models.push(m.clone());
                        }
                        errors.push((label, e.to_string()));
                    }
                }
            }
        }
        let set = Self { models, default: 0, errors };
        let default_model = set.find(default).ok_or_else(|| {
            ServiceError::NotFound(format!(
                "default model `{}` is not a model this server has",
                quoted(default)
            ))
        })?;
        let default = set.models.iter().position(|m| Arc::ptr_eq(m, default_model)).unwrap_or(0);
        Ok(Self { default, ..set })
    }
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

/// A PlanRoutes request or a plan job's, as the client gave it.
#[derive(Debug, Clone, Default)]
pub struct PlanSpec {
    /// The snapshot to plan for.
    pub snapshot: SnapshotInput,
    /// Moves per robot.
    pub horizon: u32,
    /// The solve's time limit (`None`: the server's default for PlanRoutes or for jobs).
    pub time_limit: Option<Duration>,
    /// The search's iteration budget (`None`: PlanRoutes scales it to the instance; a job searches
    /// until its time limit).
    pub max_iterations: Option<u64>,
    /// Seed of the search.
    pub seed: u64,
    /// A plan job's client key: a second job with it is the first (PlanRoutes ignores it).
    pub request_id: Option<String>,
    /// Plan by time instead of moves (`horizon` is then 0).
    pub time: Option<routing::TimeBudget>,
}

/// The longest mission a plan by time may be asked for: a day.
pub const MAX_PLAN_DURATION_S: f64 = 86_400.0;

/// What an expert solve may spend: moves per robot, wall time and search iterations.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanRequest {
    /// Moves per robot.
    pub horizon: u32,
    /// Wall time of the search (the request's, or the server's default).
    pub time_limit: Duration,
    /// Ruin-and-recreate iterations (of each annealing cycle when `until_time_limit`); `None`: scaled to
    /// the instance.
    pub max_iterations: Option<u64>,
    /// Search until the time limit, cycle after cycle, rather than stopping after the iterations.
    pub until_time_limit: bool,
    /// Seed of the search.
    pub seed: u64,
    /// Plan by time instead of moves.
    pub time: Option<routing::TimeBudget>,
}

/// How a client's iteration budget is read when it gives none.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DefaultBudget {
    /// The solver's budget scaled to the instance (PlanRoutes: answers fast).
    Scaled,
    /// Search until the time limit (plan jobs: a job asked for its time).
    UntilTimeLimit,
}

/// The answer to PlanRoutes, and a plan job's result.
#[derive(Debug, Clone)]
pub struct RoutePlan {
    /// Per robot (id), its walk of waypoint ids.
    pub walks: Vec<(u64, Vec<WaypointId>)>,
    /// Interest waypoints covered.
    pub covered: usize,
    /// Upper bound on coverage.
    pub upper_bound: usize,
    /// How the search ended.
    pub status: SolveStatus,
    /// Search iterations run.
    pub iterations: u64,
    /// Time spent.
    pub elapsed: Duration,
}

thread_local! {
    static WORKSPACE: RefCell<Workspace> = RefCell::new(Workspace::default());
}

/// The models, pools and budgets every part of the service shares.
pub struct Engine {
    models: std::sync::RwLock<Arc<ModelSet>>,
    default_name: String,
    /// The model repository, read again on reload.
    model_dir: Option<std::path::PathBuf>,
    limits: Limits,
    /// Inference (NextActions) and request validation, with the `max_in_flight` admission bound.
    pool: rayon::ThreadPool,
    permits: Arc<Semaphore>,
    /// PlanRoutes solves, with their own admission bound.
    plan_pool: rayon::ThreadPool,
    plan_permits: Arc<Semaphore>,
    /// Simulated missions' steps.
    sim_pool: rayon::ThreadPool,
    /// Plan jobs: long expert solves, so they never starve NextActions of workers.
    job_pool: rayon::ThreadPool,
    /// Held by every running solve: PlanRoutes calls and plan jobs.
    plan_memory: Arc<MemoryBudget>,
    /// Held by every request with a snapshot while it is decoded and served.
    decode_memory: Arc<MemoryBudget>,
    /// Fired once by [`Engine::shutdown`].
    shutdown: CancellationToken,
    /// Fired by shutdown: running solves stop and answer with their best plan so far.
    solves: routing::CancelToken,
    metrics: Metrics,
    next_id: AtomicU64,
    /// Where missions and plan jobs outlive the process (or [`super::store::MemoryStore`]: nowhere).
    store: Arc<dyn Store>,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field("models", &self.models().models.len())
            .field("limits", &self.limits)
            .finish()
    }
}

impl Engine {
    /// Loads every shipped model and those of the repository `model_dir` (the default is `default_model`,
    /// or the coverage default), with `workers` threads for inference; missions and jobs are written
    /// through to `store`.
    pub fn new(
        default_model: Option<&str>,
        model_dir: Option<std::path::PathBuf>,
        workers: usize,
        limits: Limits,
        store: Arc<dyn Store>,
    ) -> Result<Self, ServiceError> {
        let default_name =
            default_model.unwrap_or(ShippedModel::default_for(TaskKind::Coverage).name).to_string();
        let models = ModelSet::load(&default_name, model_dir.as_deref(), None)?;
        for (model, error) in &models.errors {
            tracing::error!(%model, %error, "model not loaded");
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(workers.max(1))
            .thread_name(|i| format!("covplan-worker-{i}"))
            .build()
            .map_err(|e| ServiceError::Internal(e.to_string()))?;
        Ok(Self {
            models: std::sync::RwLock::new(Arc::new(models)),
            default_name,
            model_dir,
            pool,
            permits: Arc::new(Semaphore::new(limits.max_in_flight.max(1))),
            plan_pool: background_pool("plan", limits.plan_workers)?,
            plan_permits: Arc::new(Semaphore::new(limits.max_plans_in_flight.max(1))),
            sim_pool: background_pool("sim", limits.sim_workers)?,
            job_pool: background_pool("job", limits.max_running_jobs)?,
            plan_memory: MemoryBudget::new("max_plan_memory", limits.max_plan_memory),
            decode_memory: MemoryBudget::new("max_decode_memory", limits.max_decode_memory),
            shutdown: CancellationToken::new(),
            solves: routing::CancelToken::new(),
            metrics: Metrics::default(),
            next_id: AtomicU64::new(1),
            limits,
            store,
        })
    }

    /// The limits in force.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// The models now (a reload swaps in a new set; this one stays valid for its holder).
    pub fn models(&self) -> Arc<ModelSet> {
        self.models.read().unwrap_or_else(std::sync::PoisonError::into_inner).clone()
    }

    /// Reads the shipped models and the repository again and swaps the new set in; requests in flight
    /// finish on the models they resolved. A repository model that no longer loads is reported and, when
    /// it was served before, still served. Blocking file I/O: call it from a blocking thread.
    pub fn reload_models(&self) -> Result<Arc<ModelSet>, ServiceError> {
        let previous = self.models();
        let next = Arc::new(ModelSet::load(&self.default_name, self.model_dir.as_deref(), Some(&previous))?);
        for (model, error) in &next.errors {
            tracing::error!(%model, %error, "model not loaded");
        }
        *self.models.write().unwrap_or_else(std::sync::PoisonError::into_inner) = next.clone();
        self.metrics.observe_model_reload();
        Ok(next)
    }

    /// The state store.
    pub fn store(&self) -> &Arc<dyn Store> {
        &self.store
    }

    /// Whether the store is shared with other replicas (PostgreSQL).
    pub fn is_shared(&self) -> bool {
        self.store.shared().is_some()
    }

    /// Runs `work` on the shared store, on tokio's blocking threads.
    pub async fn shared<T: Send + 'static>(
        &self,
        work: impl FnOnce(&dyn SharedStore) -> Result<T, StoreError> + Send + 'static,
    ) -> Result<T, ServiceError> {
        let store = self.store.clone();
        self.blocking(move || match store.shared() {
            Some(shared) => work(shared),
            None => Err(StoreError::Unavailable("the state store is not shared".into())),
        })
        .await?
        .map_err(Into::into)
    }

    /// Runs `work` (a store call: it blocks on the database) on tokio's blocking threads.
    pub async fn blocking<T: Send + 'static>(
        &self,
        work: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, ServiceError> {
        tokio::task::spawn_blocking(work)
            .await
            .map_err(|e| ServiceError::Internal(format!("store call: {e}")))
    }

    /// The metrics registry.
    pub fn metrics(&self) -> &Metrics {
        &self.metrics
    }

    /// The model `name` names (`name@version`, or `name`: its latest version; `None`: `fallback`, else
    /// the default).
    pub fn model(
        &self,
        name: Option<&str>,
        fallback: Option<&str>,
    ) -> Result<Arc<LoadedModel>, ServiceError> {
        let set = self.models();
        let Some(name) = name.or(fallback) else {
            return Ok(set.models[set.default].clone());
        };
        set.find(name).cloned().ok_or_else(|| {
            let mut known: Vec<&str> = set.models.iter().map(|m| m.name.as_str()).collect();
            known.dedup();
            ServiceError::invalid(
                "model",
                format!(
                    "unknown model `{}` (known: {}; `name@version` picks a version)",
                    quoted(name),
                    known.join(", ")
                ),
            )
        })
    }

    /// The model a mission of `task` runs when it names none: the server's default when it serves that
    /// task, else the task's shipped default.
    pub fn default_model_for(&self, task: TaskKind) -> String {
        let set = self.models();
        let default = &set.models[set.default];
        if default.task == task {
            default.name.clone()
        } else {
            ShippedModel::default_for(task).name.to_string()
        }
    }

    /// A fresh, unguessable id such as `job-5f0c...` (128 random bits): ids never repeat across
    /// restarts, and one client cannot guess another's jobs or missions.
    pub fn new_id(&self, prefix: &str) -> String {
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

    /// Stops running solves (they answer with their best plan so far) and fires the shutdown token.
    pub fn shutdown(&self) {
        self.shutdown.cancel();
        self.solves.cancel();
    }

    /// A token that fires when [`Engine::shutdown`] is called.
    pub fn shutdown_token(&self) -> CancellationToken {
        self.shutdown.clone()
    }

    /// True once [`Engine::shutdown`] was called.
    pub fn is_shutting_down(&self) -> bool {
        self.shutdown.is_cancelled()
    }

    /// `Unavailable` once shutting down.
    pub fn refuse_if_shutting_down(&self) -> Result<(), ServiceError> {
        if self.is_shutting_down() {
            return Err(ServiceError::Unavailable("the server is shutting down".into()));
        }
        Ok(())
    }

    /// Requests in flight (computing or queued for a worker).
    pub fn in_flight(&self) -> usize {
        self.limits.max_in_flight.max(1) - self.permits.available_permits()
    }

    /// PlanRoutes calls in flight (solving or queued for the plan pool).
    pub fn plans_in_flight(&self) -> usize {
        self.limits.max_plans_in_flight.max(1) - self.plan_permits.available_permits()
    }

    /// The deadline of a request that arrived now with `timeout` (None: the server's default).
    pub fn deadline(&self, timeout: Option<Duration>) -> Instant {
        Instant::now() + timeout.unwrap_or(self.limits.request_timeout)
    }

    /// Runs `work` on the worker pool, or fails at once when `max_in_flight` requests are in flight.
    /// Work whose `deadline` passed while it waited for a worker is skipped, and the caller stops waiting
    /// at the deadline.
    pub async fn run<T: Send + 'static>(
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

    /// Validates `input` on the worker pool.
    pub async fn validate(&self, input: SnapshotInput, deadline: Instant) -> Result<Snapshot, ServiceError> {
        let limits = self.limits.clone();
        self.run(deadline, move || input.validate(&limits)).await?
    }

    /// Runs `work` on the simulation pool and waits for it.
    pub async fn run_sim<T: Send + 'static>(
        &self,
        work: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, ServiceError> {
        let (tx, rx) = oneshot::channel();
        self.sim_pool.spawn(move || {
            let _ = tx.send(work());
        });
        rx.await.map_err(|_| ServiceError::Internal("a simulation worker stopped".into()))
    }

    /// Runs `work` on the job pool, without waiting.
    pub fn spawn_job(&self, work: impl FnOnce() + Send + 'static) {
        self.job_pool.spawn(work);
    }

    /// Validates `input` (the snapshot, with its moves left when the fleet says), passes the snapshot to
    /// `admit` (a refusal ends the call, with nothing changed), scores it with `loaded` and decides the
    /// move of each robot of `decide_for` (empty: of each robot not in transit), then hands the snapshot
    /// to `commit`: all on the worker pool.
    pub async fn next_actions(
        &self,
        (input, moves_left): (SnapshotInput, Option<u32>),
        decide_for: Vec<u64>,
        loaded: Arc<LoadedModel>,
        deadline: Instant,
        admit: impl FnOnce(&Snapshot) -> Result<(), ServiceError> + Send + 'static,
        commit: impl FnOnce(&Snapshot) -> Result<(), ServiceError> + Send + 'static,
    ) -> Result<NextActions, ServiceError> {
        let started = Instant::now();
        // Shared, not cloned: a clone would copy every weight on each request.
        let (narrow, wide) = (loaded.kernel.clone(), loaded.wide.clone());
        let limits = self.limits.clone();
        let (actions, inference) = self
            .run(deadline, move || -> Result<_, ServiceError> {
                let snapshot = input.validate(&limits)?.with_moves_left(moves_left);
                let deciding = deciding(&snapshot, &decide_for)?;
                admit(&snapshot)?;
                let kernel = if snapshot.num_robots() >= WIDE_TEAM { &wide } else { &narrow };
                let t = Instant::now();
                let decision = WORKSPACE
                    .with(|ws| crate::gnn::decide_for(kernel, &snapshot, &deciding, &mut ws.borrow_mut()));
                let inference = t.elapsed();
                let actions = actions_of(&snapshot, &deciding, decision);
                // Only a request that succeeded updates its mission: a rejected one changes nothing.
                commit(&snapshot)?;
                Ok((actions, inference))
            })
            .await??;
        self.metrics.observe_inference(&loaded.name, inference);
        Ok(NextActions {
            actions,
            model: loaded.name.clone(),
            model_version: loaded.version.clone(),
            elapsed: started.elapsed(),
        })
    }

    /// Checks a plan request against the limits: `horizon` 1 to `max_horizon`, or 0 with a `time`
    /// budget (a duration up to [`MAX_PLAN_DURATION_S`] and a speed, both positive); `time_limit`
    /// (`None`: `default`) at least 1 ms and at most `max`; `max_iterations` at least 1 (`None`:
    /// `budget`).
    pub fn plan_request(
        &self,
        (horizon, time): (u32, Option<routing::TimeBudget>),
        time_limit: Option<Duration>,
        max_iterations: Option<u64>,
        seed: u64,
        (default, max, budget): (Duration, Duration, DefaultBudget),
    ) -> Result<PlanRequest, ServiceError> {
        if let Some(t) = time {
            if horizon != 0 {
                return Err(ServiceError::invalid(
                    "horizon",
                    format!("{horizon} moves beside duration_s; plan by moves or by time, not both"),
                ));
            }
            if !(t.seconds.is_finite() && t.seconds > 0.0 && t.seconds <= MAX_PLAN_DURATION_S) {
                return Err(ServiceError::invalid(
                    "duration_s",
                    format!("{} s; must be above 0 and at most {MAX_PLAN_DURATION_S}", t.seconds),
                ));
            }
            if !(t.speed.is_finite() && t.speed > 0.0) {
                return Err(ServiceError::invalid("speed", format!("{} m/s; must be above 0", t.speed)));
            }
        } else if horizon == 0 || horizon > self.limits.max_horizon {
            return Err(ServiceError::invalid(
                "horizon",
                format!("{horizon} moves; must be 1 to {}", self.limits.max_horizon),
            ));
        }
        let time_limit = time_limit.unwrap_or(default);
        if time_limit.is_zero() || time_limit > max {
            return Err(ServiceError::invalid(
                "time_limit_ms",
                format!("{} ms; must be 1 to {} ms", time_limit.as_millis(), max.as_millis()),
            ));
        }
        if max_iterations == Some(0) {
            return Err(ServiceError::invalid("max_iterations", "0; must be at least 1 (or absent)"));
        }
        let until_time_limit = max_iterations.is_none() && budget == DefaultBudget::UntilTimeLimit;
        Ok(PlanRequest { horizon, time_limit, max_iterations, until_time_limit, seed, time })
    }

    /// The plan memory a solve of `snapshot` needs; refuses one that alone needs more than the whole
    /// budget (`InvalidArgument`: it can never run here).
    pub fn check_plan_memory(&self, snapshot: &Snapshot) -> Result<usize, ServiceError> {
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

    /// Holds `need` bytes of plan memory, or refuses with `ResourceExhausted` while other solves hold it.
    pub fn reserve_plan_memory(&self, need: usize) -> Result<Reservation, ServiceError> {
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

    /// Holds `bytes` of the decode memory budget for a request's body and decoded snapshot, or refuses
    /// with `RESOURCE_EXHAUSTED` (429, retry soon) while other requests hold it.
    pub fn reserve_decode_memory(&self, bytes: usize) -> Result<Reservation, ServiceError> {
        self.decode_memory.try_reserve(bytes).map_err(|_| {
            ServiceError::ResourceExhausted(format!(
                "requests being decoded hold the max_decode_memory of {} MiB (this one needs {} MiB); retry later",
                mib(self.decode_memory.limit()),
                mib(bytes)
            ))
        })
    }

    /// Solves `request` on the calling thread (a pool's), stopping at its time limit, its iteration
    /// budget, `cancel` or shutdown, whichever comes first; `progress` hears of every improvement.
    pub fn solve(
        &self,
        snapshot: &Snapshot,
        request: &PlanRequest,
        cancel: Option<routing::CancelToken>,
        progress: &(dyn Fn(&routing::Progress) + Sync),
    ) -> Result<RoutePlan, ServiceError> {
        let started = Instant::now();
        let options = SolverOptions {
            seed: request.seed,
            threads: 1,
            max_iterations: request.max_iterations,
            until_stopped: request.until_time_limit,
        };
        let mut quota = Deadline::new(Some(request.time_limit)).with_cancel(self.solves.clone());
        if let Some(cancel) = cancel {
            quota = quota.with_cancel(cancel);
        }
        let plan = match request.time {
            None => routing::solve(snapshot, request.horizon, &options, &quota, progress),
            Some(budget) => routing::solve_timed(snapshot, budget, &options, &quota, progress),
        }
        .map_err(|e| ServiceError::Internal(e.to_string()))?;
        Ok(RoutePlan {
            walks: snapshot.robot_ids().iter().copied().zip(plan.walks).collect(),
            covered: plan.covered,
            upper_bound: plan.upper_bound,
            status: plan.status,
            iterations: plan.iterations,
            elapsed: started.elapsed(),
        })
    }

    /// The expert plan for `input`: validated on the worker pool (so that a bad request is refused at
    /// once, not after the solves queued before it), priced against the plan memory, which it holds from
    /// then on, and solved on the plan pool (admission bound `max_plans_in_flight`), cut short so that it
    /// answers before `deadline`.
    pub async fn plan_routes(
        self: &Arc<Self>,
        input: SnapshotInput,
        mut request: PlanRequest,
        deadline: Instant,
    ) -> Result<RoutePlan, ServiceError> {
        let started = Instant::now();
        self.refuse_if_shutting_down()?;
        // Leave a little of the request's time for the answer to travel back.
        let remaining = deadline.saturating_duration_since(Instant::now());
        request.time_limit = request.time_limit.min(remaining.saturating_sub(remaining / 20));
        let permit = self.plan_permits.clone().try_acquire_owned().map_err(|_| {
            ServiceError::ResourceExhausted(format!(
                "{} PlanRoutes calls in flight, the limit (max_plans_in_flight); retry later or use a plan job",
                self.limits.max_plans_in_flight
            ))
        })?;
        let snapshot = self.validate(input, deadline).await?;
        let reservation = self.reserve_plan_memory(self.check_plan_memory(&snapshot)?)?;
        let engine = self.clone();
        let mut plan = run_on(&self.plan_pool, permit, deadline, move || {
            let _held = reservation;
            engine.solve(&snapshot, &request, None, &|_| {})
        })
        .await??;
        plan.elapsed = started.elapsed();
        Ok(plan)
    }
}

/// Runs `work` on `pool` holding `permit`; skipped when `deadline` passed while it waited, and the caller
/// stops waiting at the deadline.
async fn run_on<T: Send + 'static>(
    pool: &rayon::ThreadPool,
    permit: OwnedSemaphorePermit,
    deadline: Instant,
    work: impl FnOnce() -> T + Send + 'static,
) -> Result<T, ServiceError> {
    let (tx, rx) = oneshot::channel();
    pool.spawn(move || {
        let out = (Instant::now() < deadline).then(work);
        // The slot is free before the answer leaves: a client that sends its next call once it has the
        // answer must find it free, even when this low-priority thread is preempted right after the send
        // (CI once refused a one-slot client's next plan that way).
        drop(permit);
        if let Some(out) = out {
            let _ = tx.send(out);
        }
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

/// The policy's decision in the API's terms (ids, candidates with scores and probabilities).
/// Which robots a NextActions call decides for: those `decide_for` names (each once, standing on its
/// waypoint), or when it names none every robot not in transit.
fn deciding(snapshot: &Snapshot, decide_for: &[u64]) -> Result<Vec<bool>, ServiceError> {
    let robots = snapshot.robot_ids();
    if decide_for.is_empty() {
        return Ok((0..robots.len()).map(|r| snapshot.robot_left(r).is_none()).collect());
    }
    let index: HashMap<u64, usize> = robots.iter().enumerate().map(|(i, &id)| (id, i)).collect();
    let mut deciding = vec![false; robots.len()];
    for (i, id) in decide_for.iter().enumerate() {
        let field = || format!("decide_for[{i}]");
        let &r = index
            .get(id)
            .ok_or_else(|| ServiceError::invalid(field(), format!("no robot {id} in the snapshot")))?;
        if snapshot.robot_left(r).is_some() {
            let to = snapshot.id(snapshot.robot_waypoints()[r]);
            return Err(ServiceError::invalid(
                field(),
                format!("robot {id} is in transit to waypoint {to}; it is decided for once it arrives"),
            ));
        }
        if std::mem::replace(&mut deciding[r], true) {
            return Err(ServiceError::invalid(field(), format!("robot {id} is named twice")));
        }
    }
    Ok(deciding)
}

fn actions_of(snapshot: &Snapshot, deciding: &[bool], decision: Decision) -> Vec<RobotAction> {
    (0..snapshot.num_robots())
        .filter(|&r| deciding[r])
        .map(|r| RobotAction {
            robot: snapshot.robot_ids()[r],
            next_waypoint: snapshot.id(decision.targets[r]),
            candidates: decision
                .candidates(r)
                .map(|(w, score, probability)| (snapshot.id(w), score, probability))
                .collect(),
            held_back: decision.held_back[r],
        })
        .collect()
}
