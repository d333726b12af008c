//! The service's one internal API, [`Planner`]: validated domain requests in, domain results out. gRPC and
//! REST only translate to and from it, so both give the same answers and the same errors. It owns the
//! three parts and joins them where a request needs two (a NextActions call that updates a mission); each
//! part owns its own state.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::budget::Reservation;
use super::engine::{DefaultBudget, Engine, ModelSet, NextActions, PlanSpec, RoutePlan, SnapshotInput};
use super::error::ServiceError;
use super::jobs::{JobRegistry, JobState};
use super::limits::Limits;
use super::missions::{MissionEvent, MissionInfo, MissionRegistry, MissionSpec};
use super::postgres::PostgresStore;
use super::sites::{SiteInfo, Sites};
use super::sqlite::SqliteStore;
use super::store::{MemoryStore, Store, StoreError};

/// The store `--store` names: `memory`, `sqlite` (the file `covplan.db` in `data_dir`), `sqlite:PATH`
/// (that file) or a `postgres://` URL, which replicas share, each holding the plan jobs and simulations
/// it runs by a `lease` it renews (`password`, when given, is its password); opening one migrates its
/// schema.
pub fn open_store(
    url: &str,
    data_dir: &Path,
    lease: Duration,
    password: Option<&str>,
) -> Result<Arc<dyn Store>, StoreError> {
    if url.starts_with("postgres://") || url.starts_with("postgresql://") {
        return Ok(Arc::new(PostgresStore::open(url, lease, password)?));
    }
    let path: PathBuf = match url {
        "memory" => return Ok(Arc::new(MemoryStore)),
        "sqlite" => data_dir.join("covplan.db"),
        other => match other.strip_prefix("sqlite:") {
            Some(path) if !path.is_empty() => PathBuf::from(path.trim_start_matches("//")),
            _ => {
                return Err(StoreError::Open {
                    url: url.into(),
                    reason: "not a store this build knows (memory, sqlite, sqlite:PATH, postgres://...)"
                        .into(),
                });
            }
        },
    };
    Ok(Arc::new(SqliteStore::open(&path)?))
}

/// A NextActions request.
#[derive(Debug, Clone, Default)]
pub struct NextActionsSpec {
    /// The fleet's snapshot.
    pub snapshot: SnapshotInput,
    /// The model (`None`: the mission's, else the server's default).
    pub model: Option<String>,
    /// The mission the snapshot updates.
    pub mission_id: Option<String>,
    /// The robots to decide for (empty: every robot not in transit).
    pub decide_for: Vec<u64>,
    /// Moves the mission has left, when the fleet says.
    pub moves_left: Option<u32>,
}

/// The planner behind both transports: the engine (models, pools, budgets), the plan jobs and the
/// missions.
#[derive(Debug)]
pub struct Planner {
    engine: Arc<Engine>,
    jobs: JobRegistry,
    missions: MissionRegistry,
    sites: Sites,
    /// Whether the store answered the last check ([`Planner::check_store`]); it had at start.
    store_ok: std::sync::atomic::AtomicBool,
}

impl Planner {
    /// Loads every shipped model (the default is `default_model`, or the coverage default), with
    /// `workers` threads for inference; nothing outlives the process (the memory store).
    pub fn new(default_model: Option<&str>, workers: usize, limits: Limits) -> Result<Self, ServiceError> {
        Self::with_store(default_model, None, workers, limits, Arc::new(MemoryStore))
    }

    /// Like [`Planner::new`], also serving the model repository `model_dir` and writing missions and
    /// plan jobs through to `store`; call [`Planner::restore`] before serving to bring back what it
    /// holds.
    pub fn with_store(
        default_model: Option<&str>,
        model_dir: Option<PathBuf>,
        workers: usize,
        limits: Limits,
        store: Arc<dyn Store>,
    ) -> Result<Self, ServiceError> {
        let engine = Arc::new(Engine::new(default_model, model_dir, workers, limits, store)?);
        Ok(Self {
            jobs: JobRegistry::new(engine.clone()),
            missions: MissionRegistry::new(engine.clone()),
            sites: Sites::builtin()?,
            engine,
            store_ok: std::sync::atomic::AtomicBool::new(true),
        })
    }

    /// Offers `graph` as site `name` too (before serving: the sites are fixed from then on).
    pub fn add_site(
        &mut self,
        name: &str,
        description: &str,
        graph: &crate::core::WaypointGraph,
    ) -> Result<(), ServiceError> {
        self.sites.add(name, description, graph)
    }

    /// The sites, by name.
    pub fn list_sites(&self) -> Vec<SiteInfo> {
        self.sites.list()
    }

    /// Site `name`'s snapshot.
    pub fn get_site(&self, name: &str) -> Result<Arc<SnapshotInput>, ServiceError> {
        self.sites.get(name)
    }

    /// The `--demo` mission, on the `city` site (so that a mission made from that site starts as the demo
    /// does), simulated at `tick_hz`.
    pub fn demo_spec(&self, tick_hz: f64) -> Result<MissionSpec, ServiceError> {
        Ok(super::missions::demo_spec(&*self.sites.get("city")?, tick_hz))
    }

    /// Brings back the store's missions (simulated ones tick on) and plan jobs (unfinished ones run
    /// again from the start); returns how many of each.
    pub async fn restore(&self) -> Result<(usize, usize), ServiceError> {
        let missions = self.missions.restore().await?;
        let jobs = self.jobs.restore().await?;
        Ok((missions, jobs))
    }

    /// With a shared store, what makes this replica one of several, until shutdown: it takes plan jobs
    /// from the stored queue when it has a free slot, and every third of a lease it renews the leases it
    /// holds (storing its jobs' progress), stops what it lost, takes over simulations whose leases ran
    /// out, and every minute removes expired rows. Without one it returns at once.
    pub async fn run_shared(self: Arc<Self>) {
        let Some(lease) = self.engine.store().shared().map(|s| s.lease()) else { return };
        let claims = self.clone();
        let claiming = tokio::spawn(async move { claims.jobs.claim_loop().await });
        let shutdown = self.shutdown_token();
        let mut ticks = tokio::time::interval(lease / 3);
        ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut last_sweep = Instant::now();
        loop {
            tokio::select! {
                _ = ticks.tick() => {}
                () = shutdown.cancelled() => break,
            }
            let (missions, jobs) = (self.missions.leased(), self.jobs.held());
            if !missions.is_empty() || !jobs.is_empty() {
                let (m, j) = (missions.clone(), jobs.clone());
                match self.engine.shared(move |s| s.renew(&m, &j)).await {
                    Ok((kept_missions, kept_jobs)) => {
                        self.missions.drop_lost(&missions, &kept_missions);
                        self.jobs.drop_lost(&jobs, &kept_jobs);
                    }
                    // Not renewed: they run on, and are stopped at the first renewal that finds them
                    // taken over.
                    Err(e) => tracing::warn!(error = %e, "leases not renewed"),
                }
            }
            if let Err(e) = self.missions.claim().await {
                tracing::debug!(error = %e, "cannot look for simulations to take over");
            }
            if last_sweep.elapsed() >= Duration::from_secs(60) {
                last_sweep = Instant::now();
                let limits = self.engine.limits();
                let (mission_ttl, job_ttl) = (limits.mission_ttl, limits.job_ttl);
                if let Err(e) = self.engine.shared(move |s| s.sweep(mission_ttl, job_ttl)).await {
                    tracing::warn!(error = %e, "expired missions and jobs not removed");
                }
            }
        }
        let _ = claiming.await;
    }

    /// What the state store is (`memory`, `sqlite:PATH`).
    pub fn store_description(&self) -> String {
        self.engine.store().describe()
    }

    /// Pings the state store (an answer within a second counts) and records the outcome for
    /// [`Planner::store_ready`]. The server's health loop calls it every 2 s, so that readiness probes,
    /// which anyone may send, never wait on the store.
    pub async fn check_store(&self) -> bool {
        let store = self.engine.store().clone();
        let ping = self.engine.blocking(move || store.ping());
        let ok = matches!(tokio::time::timeout(Duration::from_secs(1), ping).await, Ok(Ok(Ok(()))));
        self.store_ok.store(ok, std::sync::atomic::Ordering::Relaxed);
        ok
    }

    /// Whether the state store answered its last check: readiness.
    pub fn store_ready(&self) -> bool {
        self.store_ok.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The limits in force.
    pub fn limits(&self) -> &Limits {
        self.engine.limits()
    }

    /// Every model now, and which is the default.
    pub fn models(&self) -> Arc<ModelSet> {
        self.engine.models()
    }

    /// Reads the model repository again and serves what it holds now (SIGHUP, `ReloadModels`); requests
    /// in flight finish on the models they started with. Returns the new set.
    pub async fn reload_models(&self) -> Result<Arc<ModelSet>, ServiceError> {
        let engine = self.engine.clone();
        self.engine.blocking(move || engine.reload_models()).await?
    }

    /// A fresh random id with `prefix`.
    pub fn new_id(&self, prefix: &str) -> String {
        self.engine.new_id(prefix)
    }

    /// Requests in flight (computing or queued for a worker).
    pub fn in_flight(&self) -> usize {
        self.engine.in_flight()
    }

    /// PlanRoutes calls in flight (solving or queued for the plan pool).
    pub fn plans_in_flight(&self) -> usize {
        self.engine.plans_in_flight()
    }

    /// Plan jobs queued or running.
    pub fn active_jobs(&self) -> usize {
        self.jobs.active()
    }

    /// The deadline of a request that arrived now with `timeout` (None: the server's default).
    pub fn deadline(&self, timeout: Option<Duration>) -> Instant {
        self.engine.deadline(timeout)
    }

    /// Holds `bytes` of the decode memory budget while a request's body is decoded and served.
    pub fn reserve_decode_memory(&self, bytes: usize) -> Result<Reservation, ServiceError> {
        self.engine.reserve_decode_memory(bytes)
    }

    /// Stops accepting jobs, missions and plans, cancels running jobs (their watchers get the final event),
    /// stops running PlanRoutes solves (they answer with their best plan so far) and ends simulations and
    /// event streams. In-flight NextActions calls finish.
    pub fn shutdown(&self) {
        self.engine.shutdown();
        self.jobs.cancel_all();
    }

    /// A token that fires when [`Planner::shutdown`] is called.
    pub fn shutdown_token(&self) -> CancellationToken {
        self.engine.shutdown_token()
    }

    /// True once [`Planner::shutdown`] was called.
    pub fn is_shutting_down(&self) -> bool {
        self.engine.is_shutting_down()
    }

    /// The metrics registry's text exposition (OpenMetrics), with the gauges read now.
    pub fn metrics_text(&self) -> String {
        self.engine.metrics().encode(self.in_flight(), self.active_jobs(), self.missions.len())
    }

    /// Counts one request refused for its missing or wrong token.
    pub fn observe_unauthenticated(&self) {
        self.engine.metrics().observe_unauthenticated();
    }

    /// Records one finished request for the metrics.
    pub fn observe_request(&self, operation: &str, transport: &'static str, code: &str, elapsed: Duration) {
        self.engine.metrics().observe_request(operation, transport, code, elapsed);
    }

    /// Each robot's next waypoint. With a `mission_id`, the snapshot then updates that mission, but only
    /// when the whole call succeeds.
    pub async fn next_actions(
        &self,
        spec: NextActionsSpec,
        deadline: Instant,
    ) -> Result<NextActions, ServiceError> {
        let mission = match spec.mission_id.as_deref() {
            Some(id) => Some(self.missions.driven(id).await?),
            None => None,
        };
        let model = self.engine.model(spec.model.as_deref(), mission.as_ref().map(|m| m.model()))?;
        let max_interest = self.missions.max_interest();
        let (admitting, committing) = (mission.clone(), mission);
        self.engine
            .next_actions(
                (spec.snapshot, spec.moves_left),
                spec.decide_for,
                model,
                deadline,
                move |snapshot| admitting.map_or(Ok(()), |m| m.admit(snapshot, max_interest)),
                move |snapshot| committing.map_or(Ok(()), |m| m.observe_snapshot(snapshot)),
            )
            .await
    }

    /// The expert plan within the request's time limit (the default when none), cut short so that it
    /// answers before `deadline`.
    pub async fn plan_routes(&self, spec: PlanSpec, deadline: Instant) -> Result<RoutePlan, ServiceError> {
        let limits = self.engine.limits();
        let request = self.engine.plan_request(
            (spec.horizon, spec.time),
            spec.time_limit,
            spec.max_iterations,
            spec.seed,
            (limits.default_plan_time, limits.max_plan_time, DefaultBudget::Scaled),
        )?;
        self.engine.plan_routes(spec.snapshot, request, deadline).await
    }

    /// Queues a plan job; returns at once with the job queued.
    pub async fn create_plan_job(&self, spec: PlanSpec, deadline: Instant) -> Result<JobState, ServiceError> {
        self.jobs.create(spec, deadline).await
    }

    /// The job's state now.
    pub async fn get_plan_job(&self, id: &str) -> Result<JobState, ServiceError> {
        self.jobs.get(id).await
    }

    /// Cancels and removes the job, answering with its final state.
    pub async fn cancel_plan_job(&self, id: &str) -> Result<JobState, ServiceError> {
        self.jobs.cancel(id).await
    }

    /// The job's state now, then every change until it ends.
    pub async fn watch_plan_job(&self, id: &str) -> Result<mpsc::Receiver<JobState>, ServiceError> {
        self.jobs.watch(id).await
    }

    /// Creates a mission (and starts its simulation when asked).
    pub async fn create_mission(
        &self,
        spec: MissionSpec,
        deadline: Instant,
    ) -> Result<MissionInfo, ServiceError> {
        self.missions.create(spec, deadline).await
    }

    /// The mission's state now.
    pub async fn get_mission(&self, id: &str) -> Result<MissionInfo, ServiceError> {
        self.missions.get(id).await
    }

    /// The site the mission was created on.
    pub async fn get_mission_site(&self, id: &str) -> Result<Arc<SnapshotInput>, ServiceError> {
        self.missions.site(id).await
    }

    /// One page of missions by id, and the next page's token (empty after the last page).
    pub async fn list_missions(
        &self,
        page_size: usize,
        page_token: &str,
    ) -> Result<(Vec<MissionInfo>, String), ServiceError> {
        self.missions.list(page_size, page_token).await
    }

    /// Removes the mission, answering with its last state.
    pub async fn delete_mission(&self, id: &str) -> Result<MissionInfo, ServiceError> {
        self.missions.delete(id).await
    }

    /// The mission's state now (or its stored events after `after`), then one event per step.
    pub async fn watch_mission(
        &self,
        id: &str,
        after: Option<u64>,
    ) -> Result<mpsc::Receiver<Result<MissionEvent, ServiceError>>, ServiceError> {
        self.missions.watch(id, after).await
    }
}
