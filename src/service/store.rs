//! Durable state behind the mission and job registries: one [`Store`] trait, chosen by `--store`.
//!
//! The registries keep their working state in memory and write every accepted change through to the
//! store before they answer, so a restart loses nothing a client was told had happened. The store only
//! keeps rows: the registries own the (JSON) encoding of what is in them, so a second backend is a second
//! set of SQL, not a second copy of the mission logic.
//!
//! Backends: `memory` (nothing outlives the process: tests, benchmarks, and today's behaviour),
//! `sqlite` (the embedded default, a file in the data directory) and PostgreSQL, which replicas share:
//! it also has [`SharedStore`], and with it the registries read rows back on demand, serialise each
//! mission's steps on its row, and hold plan jobs and simulations by lease.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::error::ServiceError;

/// Events kept per mission for watchers that reconnect; older ones are dropped as new ones arrive.
pub const EVENT_LOG_LEN: u64 = 1000;

/// Why a store call failed.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database cannot be reached or refused the write; retrying later may work.
    #[error("the state store is unavailable: {0}")]
    Unavailable(String),
    /// A row with that id exists already.
    #[error("{0} already exists")]
    Conflict(String),
    /// A stored row does not decode (written by another version, or damaged).
    #[error("stored {what} does not decode: {reason}")]
    Corrupt { what: String, reason: String },
    /// The store could not be opened or migrated.
    #[error("cannot open the state store {url}: {reason}")]
    Open { url: String, reason: String },
}

impl From<StoreError> for ServiceError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::Unavailable(_) => ServiceError::Unavailable(e.to_string()),
            StoreError::Conflict(what) => ServiceError::AlreadyExists(format!("{what} already exists")),
            StoreError::Corrupt { .. } | StoreError::Open { .. } => ServiceError::Internal(e.to_string()),
        }
    }
}

/// A stored mission: its id, what it was created with and where it stands (both JSON, encoded by the
/// mission registry), and the sequence number of its last event.
#[derive(Debug, Clone, PartialEq)]
pub struct MissionRow {
    pub id: String,
    pub spec: String,
    pub progress: String,
    pub seq: u64,
}

/// A stored plan job: its id, request and state (JSON, encoded by the job registry), and whether it has
/// ended.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRow {
    pub id: String,
    pub spec: String,
    pub state: String,
    pub finished: bool,
    /// The client's key for the CreatePlanJob call, unique among stored jobs.
    pub request_id: Option<String>,
}

/// Where the registries keep what must outlive the process. Calls block (a database round trip): make
/// them from a pool thread or `spawn_blocking`, never on an async worker.
pub trait Store: Send + Sync + std::fmt::Debug {
    /// What it is, for logs: `memory`, `sqlite:/path/to/covplan.db`.
    fn describe(&self) -> String;

    /// False when nothing outlives the process; the registries then skip encoding rows.
    fn is_durable(&self) -> bool;

    /// Answers when the store is reachable (readiness).
    fn ping(&self) -> Result<(), StoreError>;

    /// Stores a new mission with its first event (sequence number `row.seq`); [`StoreError::Conflict`]
    /// when the id is taken.
    fn insert_mission(&self, row: &MissionRow, event: &str) -> Result<(), StoreError>;

    /// Replaces the mission's progress and appends its event number `seq`, in one transaction.
    fn update_mission(&self, id: &str, progress: &str, seq: u64, event: &str) -> Result<(), StoreError>;

    /// Removes the mission and its events (no error when it is gone already).
    fn delete_mission(&self, id: &str) -> Result<(), StoreError>;

    /// Every stored mission, by id.
    fn missions(&self) -> Result<Vec<MissionRow>, StoreError>;

    /// The mission's stored events after sequence number `after`, oldest first, at most `limit`.
    fn events_after(&self, id: &str, after: u64, limit: usize) -> Result<Vec<(u64, String)>, StoreError>;

    /// Stores a new job.
    fn insert_job(&self, row: &JobRow) -> Result<(), StoreError>;

    /// Replaces the job's state (nothing when it is gone).
    fn update_job(&self, id: &str, state: &str, finished: bool) -> Result<(), StoreError>;

    /// Removes the job (no error when it is gone already).
    fn delete_job(&self, id: &str) -> Result<(), StoreError>;

    /// Every stored job, by id.
    fn jobs(&self) -> Result<Vec<JobRow>, StoreError>;

    /// What replicas sharing this store need, when they can share it.
    fn shared(&self) -> Option<&dyn SharedStore> {
        None
    }
}

/// A change another replica (or this one) made, as [`SharedStore::listen`] reports it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Change {
    /// Mission `id` took a step or was deleted: its watchers read the events table again.
    Mission(String),
    /// The connection that listens was lost and is back: anything may have changed meanwhile.
    Reconnected,
}

/// A step of one mission under its row lock, given the stored progress when another replica moved it
/// since `seen`: returns the new progress, its event number and its event, or `None` to write nothing.
pub type StepFn<'a> = dyn FnMut(Option<&str>) -> Option<(String, u64, String)> + 'a;

/// What several replicas on one database need beyond [`Store`]. Every replica keeps only a cache: any of
/// them reads a mission or job it has not seen from the rows, steps a mission under the row's lock, and
/// runs plan jobs and simulations it holds by a lease that it renews and another replica takes when it
/// runs out.
pub trait SharedStore: Send + Sync {
    /// This replica's name in the leases it holds (host, process and start time).
    fn replica(&self) -> &str;

    /// How long a lease lasts without renewal.
    fn lease(&self) -> std::time::Duration;

    /// The stored mission.
    fn mission(&self, id: &str) -> Result<Option<MissionRow>, StoreError>;

    /// Up to `limit` missions with ids after `after` (empty: from the first), by id.
    fn mission_page(&self, after: &str, limit: usize) -> Result<Vec<MissionRow>, StoreError>;

    /// The sequence number of the mission's last event; `None` when it is gone.
    fn mission_seq(&self, id: &str) -> Result<Option<u64>, StoreError>;

    /// Runs `step` on mission `id` under its row lock (so steps through different replicas are applied
    /// one at a time, in the order they took the lock), writing what it returns with its event in the same
    /// transaction. `step` gets the stored progress when the stored sequence number is not `seen`.
    /// Returns false when the mission is gone.
    fn step_mission(&self, id: &str, seen: u64, step: &mut StepFn<'_>) -> Result<bool, StoreError>;

    /// Takes the lease of a simulated mission this replica just created and runs.
    fn hold_mission(&self, id: &str) -> Result<(), StoreError>;

    /// Gives up the lease of a simulated mission that has ended: nobody runs it again.
    fn release_mission(&self, id: &str) -> Result<(), StoreError>;

    /// Up to `limit` simulated missions whose lease ran out, now leased to this replica.
    fn claim_missions(&self, limit: usize) -> Result<Vec<MissionRow>, StoreError>;

    /// Renews the leases this replica holds: the missions it simulates and the jobs it runs, each job
    /// with its state now (so other replicas see its progress). Returns the missions and jobs whose
    /// leases held; the others were taken or deleted, and this replica stops them.
    fn renew(
        &self,
        missions: &[String],
        jobs: &[(String, String)],
    ) -> Result<(Vec<String>, Vec<String>), StoreError>;

    /// The stored job.
    fn job(&self, id: &str) -> Result<Option<JobRow>, StoreError>;

    /// The stored job that the client key `key` started.
    fn job_by_request_id(&self, key: &str) -> Result<Option<JobRow>, StoreError>;

    /// The oldest unfinished job nobody holds (or whose lease ran out), now leased to this replica.
    fn claim_job(&self) -> Result<Option<JobRow>, StoreError>;

    /// Removes the job and answers with it as it was (`None`: there was none).
    fn take_job(&self, id: &str) -> Result<Option<JobRow>, StoreError>;

    /// Jobs not finished, over all replicas.
    fn unfinished_jobs(&self) -> Result<usize, StoreError>;

    /// Removes missions with no update for `mission_ttl` and jobs finished for `job_ttl`.
    fn sweep(&self, mission_ttl: std::time::Duration, job_ttl: std::time::Duration)
    -> Result<(), StoreError>;

    /// Calls `on_change` (on a thread of its own) for every change any replica makes to a mission.
    fn listen(&self, on_change: Box<dyn Fn(Change) + Send + Sync>);
}

/// The store that keeps nothing: the registries' own maps are all the state (`--store memory`).
#[derive(Debug, Default)]
pub struct MemoryStore;

impl Store for MemoryStore {
    fn describe(&self) -> String {
        "memory".into()
    }
    fn is_durable(&self) -> bool {
        false
    }
    fn ping(&self) -> Result<(), StoreError> {
        Ok(())
    }
    fn insert_mission(&self, _: &MissionRow, _: &str) -> Result<(), StoreError> {
        Ok(())
    }
    fn update_mission(&self, _: &str, _: &str, _: u64, _: &str) -> Result<(), StoreError> {
        Ok(())
    }
    fn delete_mission(&self, _: &str) -> Result<(), StoreError> {
        Ok(())
    }
    fn missions(&self) -> Result<Vec<MissionRow>, StoreError> {
        Ok(Vec::new())
    }
    fn events_after(&self, _: &str, _: u64, _: usize) -> Result<Vec<(u64, String)>, StoreError> {
        Ok(Vec::new())
    }
    fn insert_job(&self, _: &JobRow) -> Result<(), StoreError> {
        Ok(())
    }
    fn update_job(&self, _: &str, _: &str, _: bool) -> Result<(), StoreError> {
        Ok(())
    }
    fn delete_job(&self, _: &str) -> Result<(), StoreError> {
        Ok(())
    }
    fn jobs(&self) -> Result<Vec<JobRow>, StoreError> {
        Ok(Vec::new())
    }
}

/// The default data directory: `$COVPLAN_DATA_DIR`'s default is `$XDG_DATA_HOME/covplan`, else
/// `~/.local/share/covplan`, else `./covplan-data`.
pub fn default_data_dir() -> PathBuf {
    if let Some(xdg) = std::env::var_os("XDG_DATA_HOME").filter(|v| !v.is_empty()) {
        return PathBuf::from(xdg).join("covplan");
    }
    if let Some(home) = std::env::var_os("HOME").filter(|v| !v.is_empty()) {
        return PathBuf::from(home).join(".local/share/covplan");
    }
    PathBuf::from("covplan-data")
}

/// Milliseconds since the Unix epoch, for the rows' timestamps.
pub(crate) fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_millis()).unwrap_or(i64::MAX))
}

/// A snapshot as the registries store it: compact rows (JSON arrays), positions exact (`float_roundtrip`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct StoredSnapshot {
    /// `(id, x, y, interest, frontier)`.
    pub(crate) waypoints: Vec<(u64, f64, f64, bool, bool)>,
    pub(crate) edges: Vec<(u64, u64)>,
    /// `(id, waypoint)`.
    pub(crate) robots: Vec<(u64, u64)>,
    /// `(robot id, committed_to)` of the robots in transit.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub(crate) transit: Vec<(u64, u64)>,
    /// Metric edges: each edge's length, beside `edges` (empty: Euclidean).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub(crate) edge_lengths: Vec<f64>,
}

/// `value` as stored JSON.
pub(crate) fn encode<T: Serialize>(value: &T) -> String {
    // The stored types are plain data (no maps with non-string keys): encoding cannot fail.
    serde_json::to_string(value).unwrap_or_default()
}

/// Stored JSON back, naming the row on failure.
pub(crate) fn decode<T: serde::de::DeserializeOwned>(what: &str, json: &str) -> Result<T, StoreError> {
    serde_json::from_str(json).map_err(|e| StoreError::Corrupt { what: what.into(), reason: e.to_string() })
}
