//! Plan jobs: expert solves that outlive a request. Queued, solved on the job pool, watched through a
//! `watch` channel (every change, then the final state), cancelled cooperatively, expired after a while.
//!
//! With a durable store a job is stored before it is acknowledged, and its start and its end are written
//! as they happen. On start, [`JobRegistry::restore`] brings finished jobs back with their results and
//! queues unfinished ones again from the start (a solve is seeded, so the rerun finds what the lost one
//! would have, given the same time). Shutdown's cancellation is not stored: those jobs run again too.
//!
//! With a shared store (PostgreSQL) the jobs table is the queue: any replica stores a job, and each
//! replica takes the oldest unheld one when it has a free job slot (`FOR UPDATE SKIP LOCKED`), holding it
//! by a lease that the lease loop renews along with the job's progress. A replica that dies loses its
//! leases and another runs its jobs from the start. Reads come from the rows, except for a job running
//! here, whose progress is fresher in memory; cancelling removes the row, and the replica running it
//! stops it at its next renewal.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, watch};

use dashmap::DashMap;
use serde::{Deserialize, Serialize};
use tokio::sync::Semaphore;

use super::engine::{DefaultBudget, Engine, PlanRequest, PlanSpec, RoutePlan};
use super::error::{ServiceError, check_name, quoted};
use super::store::{JobRow, Store, StoredSnapshot, decode, encode};
use crate::core::Snapshot;
use crate::routing::{self, CancelToken, SolveStatus};

/// Where a plan job is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobStatus {
    /// Waiting for a job slot.
    Queued,
    /// Solving.
    Running,
    /// The solver used its iteration budget.
    Completed,
    /// The job's time limit stopped the solver; the result is the best plan found by then.
    TimeLimit,
    /// Cancelled (by a client or by shutdown); a running job keeps its best plan so far.
    Cancelled,
    /// The solver failed; see the error.
    Failed,
}

impl JobStatus {
    /// True for the states a job never leaves.
    pub fn is_final(self) -> bool {
        !matches!(self, Self::Queued | Self::Running)
    }
}

/// A plan job as clients see it.
#[derive(Debug, Clone)]
pub struct JobState {
    /// The job's id.
    pub id: String,
    /// Its status.
    pub status: JobStatus,
    /// Interest waypoints routed as stops in the best plan so far.
    pub best_stops: usize,
    /// Search iterations so far (as of the last improvement).
    pub iterations: u64,
    /// Time since the job was created.
    pub elapsed: Duration,
    /// The plan, once the job has ended with one.
    pub result: Option<Arc<RoutePlan>>,
    /// Why the job failed.
    pub error: Option<String>,
}

impl JobState {
    /// A job just stored, waiting for a slot.
    fn queued(id: String) -> Self {
        Self {
            id,
            status: JobStatus::Queued,
            best_stops: 0,
            iterations: 0,
            elapsed: Duration::ZERO,
            result: None,
            error: None,
        }
    }
}

impl From<SolveStatus> for JobStatus {
    fn from(status: SolveStatus) -> Self {
        match status {
            SolveStatus::Completed => Self::Completed,
            SolveStatus::TimeLimit => Self::TimeLimit,
            SolveStatus::Cancelled => Self::Cancelled,
        }
    }
}

/// A job's request as stored.
#[derive(Serialize, Deserialize)]
struct StoredSpec {
    snapshot: StoredSnapshot,
    horizon: u32,
    time_limit_ms: Option<u64>,
    max_iterations: Option<u64>,
    seed: u64,
    /// A plan by time: `(seconds, speed)`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    time: Option<(f64, f64)>,
}

/// A job's state as stored.
#[derive(Serialize, Deserialize)]
struct StoredState {
    status: JobStatus,
    best_stops: usize,
    iterations: u64,
    elapsed_ms: u64,
    result: Option<StoredPlan>,
    error: Option<String>,
}

#[derive(Serialize, Deserialize)]
struct StoredPlan {
    walks: Vec<(u64, Vec<u64>)>,
    covered: usize,
    upper_bound: usize,
    status: SolveStatus,
    iterations: u64,
    elapsed_ms: u64,
}

fn millis(d: Duration) -> u64 {
    u64::try_from(d.as_millis()).unwrap_or(u64::MAX)
}

impl StoredState {
    fn of(s: &JobState) -> Self {
        Self {
            status: s.status,
            best_stops: s.best_stops,
            iterations: s.iterations,
            elapsed_ms: millis(s.elapsed),
            result: s.result.as_deref().map(|p| StoredPlan {
                walks: p.walks.clone(),
                covered: p.covered,
                upper_bound: p.upper_bound,
                status: p.status,
                iterations: p.iterations,
                elapsed_ms: millis(p.elapsed),
            }),
            error: s.error.clone(),
        }
    }

    fn into_state(self, id: String) -> JobState {
        JobState {
            id,
            status: self.status,
            best_stops: self.best_stops,
            iterations: self.iterations,
            elapsed: Duration::from_millis(self.elapsed_ms),
            result: self.result.map(|p| {
                Arc::new(RoutePlan {
                    walks: p.walks,
                    covered: p.covered,
                    upper_bound: p.upper_bound,
                    status: p.status,
                    iterations: p.iterations,
                    elapsed: Duration::from_millis(p.elapsed_ms),
                })
            }),
            error: self.error,
        }
    }
}

/// Writes the job's state (a no-op without a durable store). The solve goes on if the write fails: the
/// job then runs again after a restart.
fn store_state(store: &dyn Store, s: &JobState) {
    if !store.is_durable() {
        return;
    }
    if let Err(e) = store.update_job(&s.id, &encode(&StoredState::of(s)), s.status.is_final()) {
        tracing::warn!(job = %s.id, error = %e, "plan job state not stored");
    }
}

/// One stored job.
#[derive(Debug)]
struct Job {
    created: Instant,
    cancel: CancelToken,
    state: watch::Sender<JobState>,
    /// Set when the job reached a final state, for expiry.
    finished: std::sync::Mutex<Option<Instant>>,
}

impl Job {
    fn new(created: Instant, state: JobState) -> Arc<Self> {
        Arc::new(Self {
            created,
            cancel: CancelToken::new(),
            state: watch::Sender::new(state),
            finished: std::sync::Mutex::new(None),
        })
    }

    /// Asks the job to stop: a queued job is cancelled at once, a running one at the solver's next check.
    fn cancel(&self) {
        self.cancel.cancel();
        let created = self.created;
        let changed = self.state.send_if_modified(|s| {
            if s.status == JobStatus::Queued {
                s.status = JobStatus::Cancelled;
                s.elapsed = created.elapsed();
                true
            } else {
                false
            }
        });
        if changed {
            self.mark_finished();
        }
    }

    fn snapshot(&self) -> JobState {
        let mut s = self.state.borrow().clone();
        if !s.status.is_final() {
            s.elapsed = self.created.elapsed();
        }
        s
    }

    fn mark_finished(&self) {
        let mut f = self.finished.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        f.get_or_insert_with(Instant::now);
    }

    fn finished_at(&self) -> Option<Instant> {
        *self.finished.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn expired(&self, ttl: Duration) -> bool {
        let f = self.finished.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        f.is_some_and(|t| t.elapsed() >= ttl)
    }
}

/// The plan jobs: their store, their slots on the job pool and their limits.
#[derive(Debug)]
pub struct JobRegistry {
    engine: Arc<Engine>,
    jobs: DashMap<String, Arc<Job>>,
    /// Client keys (`request_id`) of the stored jobs, to the job each started.
    request_ids: DashMap<String, String>,
    /// Jobs solving at once (`max_running_jobs`); the rest wait, queued.
    slots: Arc<Semaphore>,
    max_jobs: usize,
    /// Wakes the claim loop (a shared store) when a job is stored here.
    stored: tokio::sync::Notify,
    default_time: Duration,
    max_time: Duration,
    ttl: Duration,
}

impl JobRegistry {
    /// An empty registry on `engine`, with the job limits of its `Limits`.
    pub fn new(engine: Arc<Engine>) -> Self {
        let limits = engine.limits();
        Self {
            slots: Arc::new(Semaphore::new(limits.max_running_jobs.max(1))),
            max_jobs: limits.max_jobs,
            stored: tokio::sync::Notify::new(),
            default_time: limits.default_job_time,
            max_time: limits.max_job_time,
            ttl: limits.job_ttl,
            jobs: DashMap::new(),
            request_ids: DashMap::new(),
            engine,
        }
    }

    /// The stored job that the client key `key` started.
    fn by_request_id(&self, key: &str) -> Option<Arc<Job>> {
        let id = self.request_ids.get(key)?.clone();
        self.jobs.get(&id).map(|j| j.clone())
    }

    fn job(&self, id: &str) -> Result<Arc<Job>, ServiceError> {
        self.jobs
            .get(id)
            .map(|j| j.clone())
            .ok_or_else(|| ServiceError::NotFound(format!("no plan job `{}`", quoted(id))))
    }

    /// Jobs that are queued or running.
    pub fn active(&self) -> usize {
        self.jobs.iter().filter(|j| !j.state.borrow().status.is_final()).count()
    }

    /// Cancels every job (shutdown): watchers get the final states.
    pub fn cancel_all(&self) {
        for job in &self.jobs {
            job.cancel();
        }
    }

    /// Validates `spec` (on the worker pool, by `deadline`) and queues its solve; returns at once with
    /// the job queued.
    pub async fn create(&self, spec: PlanSpec, deadline: Instant) -> Result<JobState, ServiceError> {
        let engine = &self.engine;
        engine.refuse_if_shutting_down()?;
        let shared = engine.is_shared();
        if let Some(key) = &spec.request_id {
            check_name("request_id", key, &['-', '_', '.', ':'])?;
            if let Some(job) = self.by_request_id(key) {
                return Ok(job.snapshot());
            }
            if shared {
                let key = key.clone();
                if let Some(row) = engine.shared(move |s| s.job_by_request_id(&key)).await? {
                    return self.state_of_row(&row);
                }
            }
        }
        let request = engine.plan_request(
            (spec.horizon, spec.time),
            spec.time_limit,
            spec.max_iterations,
            spec.seed,
            (self.default_time, self.max_time, DefaultBudget::UntilTimeLimit),
        )?;
        let (durable, limits, input) = (engine.store().is_durable(), engine.limits().clone(), spec.snapshot);
        let (horizon, time_limit_ms, max_iterations, seed) =
            (spec.horizon, spec.time_limit.map(millis), spec.max_iterations, spec.seed);
        let time = spec.time.map(|t| (t.seconds, t.speed));
        // The stored request is encoded beside the validation, on the worker pool: both grow with the
        // snapshot.
        let (snapshot, stored_spec) = engine
            .run(deadline, move || -> Result<_, ServiceError> {
                let snapshot = input.validate(&limits)?;
                let stored = durable.then(|| {
                    let snapshot = StoredSnapshot::from(&input);
                    encode(&StoredSpec { snapshot, horizon, time_limit_ms, max_iterations, seed, time })
                });
                Ok((snapshot, stored))
            })
            .await??;
        let need = engine.check_plan_memory(&snapshot)?;
        let stored_spec = match (shared, stored_spec) {
            (true, Some(json)) => return self.create_shared(spec.request_id, json).await,
            (_, other) => other,
        };
        let evicted = self.make_room()?;
        let id = engine.new_id("job");
        if let Some(key) = &spec.request_id {
            // Claimed before the job exists, so that two calls racing with one key start one job.
            match self.request_ids.entry(key.clone()) {
                dashmap::Entry::Occupied(e) => {
                    let first = e.get().clone();
                    drop(e);
                    return match self.jobs.get(&first) {
                        Some(job) => Ok(job.snapshot()),
                        None => Err(ServiceError::Unavailable(format!(
                            "a plan job with request_id `{key}` is being created; retry"
                        ))),
                    };
                }
                dashmap::Entry::Vacant(v) => {
                    v.insert(id.clone());
                }
            }
        }
        let initial = JobState::queued(id.clone());
        if let Some(stored_spec) = stored_spec {
            let row = JobRow {
                request_id: spec.request_id.clone(),
                id: id.clone(),
                spec: stored_spec,
                state: encode(&StoredState::of(&initial)),
                finished: false,
            };
            let store = engine.store().clone();
            let stored = engine
                .blocking(move || {
                    for id in evicted {
                        store.delete_job(&id)?;
                    }
                    store.insert_job(&row)
                })
                .await
                .and_then(|r| r.map_err(ServiceError::from));
            if let Err(e) = stored {
                if let Some(key) = &spec.request_id {
                    self.request_ids.remove(key);
                }
                return Err(e);
            }
        }
        self.enqueue(initial.clone(), Instant::now(), request, snapshot, need);
        Ok(initial)
    }

    /// [`Self::create`] on a shared store: the job is stored, unheld, for the first replica with a free
    /// slot to take (this one is woken to try at once).
    async fn create_shared(
        &self,
        request_id: Option<String>,
        spec: String,
    ) -> Result<JobState, ServiceError> {
        let engine = &self.engine;
        let unfinished = engine.shared(|s| s.unfinished_jobs()).await?;
        if unfinished >= self.max_jobs {
            return Err(ServiceError::ResourceExhausted(format!(
                "{} plan jobs queued or running over all replicas, the limit; retry when one finishes",
                self.max_jobs
            )));
        }
        let initial = JobState::queued(engine.new_id("job"));
        let row = JobRow {
            request_id: request_id.clone(),
            id: initial.id.clone(),
            spec,
            state: encode(&StoredState::of(&initial)),
            finished: false,
        };
        let store = engine.store().clone();
        match engine.blocking(move || store.insert_job(&row)).await? {
            Ok(()) => {}
            // Another replica stored a job with this key meanwhile: that one is the answer.
            Err(super::store::StoreError::Conflict(_)) if request_id.is_some() => {
                let key = request_id.unwrap_or_default();
                let row = engine.shared(move |s| s.job_by_request_id(&key)).await?;
                return match row {
                    Some(row) => self.state_of_row(&row),
                    None => Err(ServiceError::Unavailable(
                        "a plan job with this request_id is being created; retry".into(),
                    )),
                };
            }
            Err(e) => return Err(e.into()),
        }
        self.stored.notify_one();
        Ok(initial)
    }

    /// A stored job's state as clients see it.
    fn state_of_row(&self, row: &JobRow) -> Result<JobState, ServiceError> {
        let state: StoredState = decode("plan job state", &row.state)?;
        Ok(state.into_state(row.id.clone()))
    }

    /// Takes stored jobs nobody holds whenever a job slot is free, and runs them here (a shared store;
    /// runs until shutdown).
    pub async fn claim_loop(&self) {
        let shutdown = self.engine.shutdown_token();
        while !shutdown.is_cancelled() {
            if self.slots.available_permits() == 0 {
                tokio::select! {
                    () = tokio::time::sleep(Duration::from_millis(200)) => {}
                    () = shutdown.cancelled() => return,
                }
                continue;
            }
            match self.engine.shared(|s| s.claim_job()).await {
                Ok(Some(row)) => {
                    let id = row.id.clone();
                    if let Err(e) = self.restore_one(row).await {
                        tracing::error!(job = %id, error = %e, "claimed plan job not started");
                    }
                    continue;
                }
                Ok(None) => {}
                Err(e) => tracing::warn!(error = %e, "cannot look for plan jobs to run"),
            }
            tokio::select! {
                () = self.stored.notified() => {}
                () = tokio::time::sleep(Duration::from_secs(1)) => {}
                () = shutdown.cancelled() => return,
            }
        }
    }

    /// The jobs this replica runs, each with its state now as stored: for the lease loop to renew. Jobs
    /// that ended here a while ago are dropped from the map first: their rows answer for them.
    pub fn held(&self) -> Vec<(String, String)> {
        let settled = Duration::from_secs(5);
        self.jobs.retain(|_, j| j.finished_at().is_none_or(|t| t.elapsed() < settled));
        self.request_ids.retain(|_, id| self.jobs.contains_key(id));
        self.jobs
            .iter()
            .filter(|j| !j.state.borrow().status.is_final())
            .map(|j| (j.key().clone(), encode(&StoredState::of(&j.snapshot()))))
            .collect()
    }

    /// Stops the jobs among `held` whose leases did not hold (`kept` are those that did): cancelled
    /// (their rows removed) or taken over by another replica.
    pub fn drop_lost(&self, held: &[(String, String)], kept: &[String]) {
        for (id, _) in held.iter().filter(|(id, _)| !kept.contains(id)) {
            if let Some((_, job)) = self.jobs.remove(id) {
                if !job.state.borrow().status.is_final() {
                    tracing::info!(job = %id, "plan job cancelled or taken over elsewhere; stopping it here");
                }
                job.cancel();
            }
        }
    }

    /// Stores the job in the registry and starts its life: waiting for a slot and for plan memory, then
    /// solving on the job pool.
    fn enqueue(
        &self,
        initial: JobState,
        created: Instant,
        request: PlanRequest,
        snapshot: Snapshot,
        need: usize,
    ) {
        let job = Job::new(created, initial.clone());
        self.jobs.insert(initial.id, job.clone());
        let (engine, slots) = (self.engine.clone(), self.slots.clone());
        tokio::spawn(async move {
            let Ok(slot) = slots.acquire_owned().await else { return };
            // A job whose solve does not fit the plan memory budget now waits, queued, until it does.
            let reservation = loop {
                if job.cancel.is_cancelled() {
                    return;
                }
                match engine.reserve_plan_memory(need) {
                    Ok(r) => break r,
                    Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
                }
            };
            let started = job.state.send_if_modified(|s| {
                let queued = s.status == JobStatus::Queued;
                if queued {
                    s.status = JobStatus::Running;
                }
                queued
            });
            if !started {
                return; // cancelled while queued
            }
            let worker = engine.clone();
            engine.spawn_job(move || {
                let store = worker.store().clone();
                store_state(&*store, &job.snapshot());
                let created = job.created;
                let progress = |p: &routing::Progress| {
                    job.state.send_modify(|s| {
                        s.best_stops = s.best_stops.max(p.best_stops);
                        s.iterations = p.iterations;
                        s.elapsed = created.elapsed();
                    });
                };
                let outcome = worker.solve(&snapshot, &request, Some(job.cancel.clone()), &progress);
                drop(reservation);
                let mut last = None;
                // Finished (evictable, expiring) before watchers hear of it, so that a client that saw the
                // final state finds the job counted as finished.
                job.mark_finished();
                job.state.send_modify(|s| {
                    s.elapsed = created.elapsed();
                    match outcome {
                        Ok(mut plan) => {
                            s.iterations = plan.iterations;
                            s.status = plan.status.into();
                            plan.elapsed = created.elapsed();
                            s.result = Some(Arc::new(plan));
                        }
                        Err(e) => {
                            s.status = JobStatus::Failed;
                            s.error = Some(e.to_string());
                        }
                    }
                    last = Some(s.clone());
                });
                // A job that shutdown cancelled stays stored as running, to run again after the restart.
                if let Some(last) =
                    last.filter(|s| !(s.status == JobStatus::Cancelled && worker.is_shutting_down()))
                {
                    store_state(&*store, &last);
                }
                drop(slot);
            });
        });
    }

    /// Brings back the store's jobs (at start, before serving): finished ones with their results,
    /// unfinished ones queued again from the start. A job whose request no longer passes this server's
    /// limits is stored as failed, saying why. Returns how many came back.
    pub async fn restore(&self) -> Result<usize, ServiceError> {
        let store = self.engine.store().clone();
        // Shared: the claim loop takes unfinished jobs as their leases run out.
        if !store.is_durable() || store.shared().is_some() {
            return Ok(0);
        }
        let rows = self.engine.blocking(move || store.jobs()).await??;
        let mut restored = 0;
        for row in rows {
            let id = row.id.clone();
            match self.restore_one(row).await {
                Ok(()) => restored += 1,
                Err(e) => tracing::error!(job = %id, error = %e, "stored plan job not restored"),
            }
        }
        Ok(restored)
    }

    /// Stores a job that has ended (brought back from the store).
    fn insert_finished(&self, created: Instant, state: JobState) {
        let id = state.id.clone();
        let job = Job::new(created, state);
        job.mark_finished();
        self.jobs.insert(id, job);
    }

    async fn restore_one(&self, row: JobRow) -> Result<(), ServiceError> {
        if let Some(key) = &row.request_id {
            self.request_ids.insert(key.clone(), row.id.clone());
        }
        let state: StoredState = decode("plan job state", &row.state)?;
        let mut state = state.into_state(row.id.clone());
        let created = Instant::now().checked_sub(state.elapsed).unwrap_or_else(Instant::now);
        if row.finished {
            self.insert_finished(created, state);
            return Ok(());
        }
        let spec: StoredSpec = decode("plan job request", &row.spec)?;
        let engine = &self.engine;
        let checked = async {
            let time = spec.time.map(|(seconds, speed)| crate::routing::TimeBudget { seconds, speed });
            let request = engine.plan_request(
                (spec.horizon, time),
                spec.time_limit_ms.map(Duration::from_millis),
                spec.max_iterations,
                spec.seed,
                (self.default_time, self.max_time, DefaultBudget::UntilTimeLimit),
            )?;
            let deadline = Instant::now() + Duration::from_secs(60);
            let snapshot = engine.validate(spec.snapshot.into(), deadline).await?;
            let need = engine.check_plan_memory(&snapshot)?;
            Ok::<_, ServiceError>((request, snapshot, need))
        };
        match checked.await {
            Ok((request, snapshot, need)) => {
                // From the start: its progress went with the process that ran it.
                state.status = JobStatus::Queued;
                state.best_stops = 0;
                state.iterations = 0;
                self.enqueue(state, Instant::now(), request, snapshot, need);
            }
            Err(e) => {
                state.status = JobStatus::Failed;
                state.error = Some(format!("not restarted after a restart of the server: {e}"));
                let (store, stored) = (engine.store().clone(), state.clone());
                engine.blocking(move || store_state(&*store, &stored)).await?;
                self.insert_finished(created, state);
            }
        }
        Ok(())
    }

    /// Drops expired jobs, then, when the store is full, the finished job that ended first; refuses only
    /// when every stored job is queued or running. Returns the ids dropped (for the state store).
    fn make_room(&self) -> Result<Vec<String>, ServiceError> {
        // Keys of jobs that are gone (cancelled, expired, evicted) start new jobs again.
        self.request_ids.retain(|_, id| self.jobs.contains_key(id));
        let ttl = self.ttl;
        let mut dropped = Vec::new();
        self.jobs.retain(|id, j| {
            let keep = !j.expired(ttl);
            if !keep {
                dropped.push(id.clone());
            }
            keep
        });
        while self.jobs.len() >= self.max_jobs {
            let oldest = self
                .jobs
                .iter()
                .filter_map(|j| j.finished_at().map(|t| (t, j.key().clone())))
                .min()
                .map(|(_, id)| id);
            match oldest {
                Some(id) => {
                    self.jobs.remove(&id);
                    dropped.push(id);
                }
                None => {
                    return Err(ServiceError::ResourceExhausted(format!(
                        "{} plan jobs queued or running, the limit; retry when one finishes",
                        self.max_jobs
                    )));
                }
            }
        }
        Ok(dropped)
    }

    /// The job's state now.
    pub async fn get(&self, id: &str) -> Result<JobState, ServiceError> {
        if self.engine.is_shared() {
            if let Some(job) = self.jobs.get(id).filter(|j| !j.state.borrow().status.is_final()) {
                return Ok(job.snapshot());
            }
            return self.state_of_row(&self.read_row(id).await?);
        }
        Ok(self.job(id)?.snapshot())
    }

    /// The stored row of job `id` (a shared store).
    async fn read_row(&self, id: &str) -> Result<JobRow, ServiceError> {
        let key = id.to_string();
        self.engine
            .shared(move |s| s.job(&key))
            .await?
            .ok_or_else(|| ServiceError::NotFound(format!("no plan job `{}`", quoted(id))))
    }

    /// Cancels the job, waits up to a second for it to stop and removes it (its storage is free at once;
    /// watchers still get its final state); returns its state then. Afterwards the job is not found.
    pub async fn cancel(&self, id: &str) -> Result<JobState, ServiceError> {
        let store = self.engine.store().clone();
        if self.engine.is_shared() {
            let key = id.to_string();
            let row = self.engine.shared(move |s| s.take_job(&key)).await?;
            let row = row.ok_or_else(|| ServiceError::NotFound(format!("no plan job `{}`", quoted(id))))?;
            if self.jobs.contains_key(id) {
                return self.stop_here(id).await;
            }
            // Running elsewhere: that replica stops it at its next renewal.
            let mut state = self.state_of_row(&row)?;
            if !state.status.is_final() {
                state.status = JobStatus::Cancelled;
            }
            return Ok(state);
        }
        self.job(id)?;
        if store.is_durable() {
            let id = id.to_string();
            self.engine.blocking(move || store.delete_job(&id)).await??;
        }
        self.stop_here(id).await
    }

    /// Removes job `id` from this replica, stopping it, and answers with its final state.
    async fn stop_here(&self, id: &str) -> Result<JobState, ServiceError> {
        let (_, job) = self
            .jobs
            .remove(id)
            .ok_or_else(|| ServiceError::NotFound(format!("no plan job `{}`", quoted(id))))?;
        if !job.state.borrow().status.is_final() {
            job.cancel();
            let mut rx = job.state.subscribe();
            let _ = tokio::time::timeout(Duration::from_secs(1), rx.wait_for(|s| s.status.is_final())).await;
        }
        Ok(job.snapshot())
    }

    /// The job's state now, then every change until it ends (the last item is final).
    pub async fn watch(&self, id: &str) -> Result<mpsc::Receiver<JobState>, ServiceError> {
        if self.engine.is_shared() && self.jobs.get(id).is_none_or(|j| j.state.borrow().status.is_final()) {
            return self.watch_row(id).await;
        }
        let job = self.job(id)?;
        let (tx, rx) = mpsc::channel(16);
        let mut changes = job.state.subscribe();
        tokio::spawn(async move {
            loop {
                changes.borrow_and_update();
                let state = job.snapshot();
                let done = state.status.is_final();
                if tx.send(state).await.is_err() || done {
                    break;
                }
                // Shutdown cancels every job, so this ends with the final state then too.
                tokio::select! {
                    changed = changes.changed() => {
                        if changed.is_err() {
                            break;
                        }
                    }
                    () = tx.closed() => break,
                }
            }
        });
        Ok(rx)
    }

    /// [`Self::watch`] of a job another replica runs (a shared store): its row, read every 300 ms (the
    /// runner stores its progress at each lease renewal), until it ends or is removed.
    async fn watch_row(&self, id: &str) -> Result<mpsc::Receiver<JobState>, ServiceError> {
        let row = self.read_row(id).await?;
        let mut state = self.state_of_row(&row)?;
        let (tx, rx) = mpsc::channel(16);
        let (engine, key, mut seen) = (self.engine.clone(), id.to_string(), row.state);
        tokio::spawn(async move {
            loop {
                let done = state.status.is_final();
                if tx.send(state.clone()).await.is_err() || done {
                    return;
                }
                loop {
                    tokio::select! {
                        () = tokio::time::sleep(Duration::from_millis(300)) => {}
                        () = tx.closed() => return,
                    }
                    let k = key.clone();
                    match engine.shared(move |s| s.job(&k)).await {
                        Ok(Some(row)) if row.state != seen => {
                            let Ok(stored) = decode::<StoredState>("plan job state", &row.state) else {
                                return;
                            };
                            state = stored.into_state(key.clone());
                            seen = row.state;
                            break;
                        }
                        Ok(Some(_)) | Err(_) => {}
                        // Removed (cancelled): the stream ends as a cancelled job's does.
                        Ok(None) => {
                            if !state.status.is_final() {
                                state.status = JobStatus::Cancelled;
                                let _ = tx.send(state).await;
                            }
                            return;
                        }
                    }
                }
            }
        });
        Ok(rx)
    }
}
