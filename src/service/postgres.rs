//! The shared store: PostgreSQL through a small pool of connections, its schema migrated at open (under
//! an advisory lock, so replicas starting together migrate once). Replicas on one database share its
//! missions and plan jobs ([`SharedStore`]): a mission's steps take its row lock, leases are times on
//! the database's clock, and every mission change is announced on the channel `covplan_missions`
//! (`NOTIFY`, delivered at commit) to every replica's listening connection.

use std::sync::{Mutex, PoisonError};
use std::time::Duration;

use postgres::error::SqlState;
use postgres::fallible_iterator::FallibleIterator;
use postgres::{Client, Config, NoTls};

use super::store::{
    Change, EVENT_LOG_LEN, JobRow, MissionRow, SharedStore, StepFn, Store, StoreError, now_ms,
};

/// The schema, one migration a step, applied in order and recorded in `schema_migrations`. A released
/// migration is never edited: a change is a new file.
const MIGRATIONS: &[(i64, &str, &str)] = &[
    (1, "missions_and_jobs", include_str!("migrations/postgres/0001_missions_and_jobs.sql")),
    (2, "job_request_ids", include_str!("migrations/postgres/0002_job_request_ids.sql")),
    (3, "leases", include_str!("migrations/postgres/0003_leases.sql")),
];

/// Now in milliseconds on the database's clock: leases and expiry compare times of one clock.
const NOW: &str = "(EXTRACT(EPOCH FROM clock_timestamp()) * 1000)::BIGINT";

/// The channel mission changes are announced on; the payload is the mission id.
const CHANNEL: &str = "covplan_missions";

/// Connections kept open between calls; calls beyond them open their own (and close them after).
const POOL: usize = 8;

/// A key for `pg_advisory_xact_lock`: "covplan" in ASCII.
const MIGRATION_LOCK: i64 = 0x0063_6f76_706c_616e;

/// PostgreSQL behind a pool. A connection that broke (the server restarted) is dropped and the next call
/// connects again, so the service recovers without a restart of its own.
pub(crate) struct PostgresStore {
    config: Config,
    shown: String,
    idle: Mutex<Vec<Conn>>,
    replica: String,
    lease: Duration,
}

impl std::fmt::Debug for PostgresStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PostgresStore").field("url", &self.shown).finish_non_exhaustive()
    }
}

fn unavailable(e: &postgres::Error) -> StoreError {
    StoreError::Unavailable(e.to_string())
}

fn to_u64(v: i64) -> u64 {
    u64::try_from(v).unwrap_or(0)
}

fn to_i64(v: u64) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

/// `url` without its password, for logs and `/readyz`.
fn redacted(config: &Config) -> String {
    let host = config
        .get_hosts()
        .first()
        .map(|h| match h {
            postgres::config::Host::Tcp(name) => name.clone(),
            postgres::config::Host::Unix(path) => path.display().to_string(),
        })
        .unwrap_or_default();
    let port = config.get_ports().first().copied().unwrap_or(5432);
    let user = config.get_user().unwrap_or("");
    let db = config.get_dbname().unwrap_or("");
    format!("postgres://{user}@{host}:{port}/{db}")
}

impl PostgresStore {
    /// Connects to `url` (`postgres://user:password@host:port/db`, libpq's parameters such as
    /// `options=-csearch_path%3Dname` allowed) and migrates the schema; `lease` is how long this
    /// replica's hold on a job or simulation lasts without renewal.
    pub(crate) fn open(url: &str, lease: Duration, password: Option<&str>) -> Result<Self, StoreError> {
        let mut config: Config = url.parse().map_err(|e: postgres::Error| StoreError::Open {
            url: "postgres://...".into(),
            reason: e.to_string(),
        })?;
        if let Some(password) = password {
            config.password(password);
        }
        // A store that does not answer fails calls in seconds, not after the OS's TCP timeout.
        config.connect_timeout(Duration::from_secs(2));
        let shown = redacted(&config);
        let fail = |reason: String| StoreError::Open { url: shown.clone(), reason };
        let mut client = config.connect(NoTls).map_err(|e| fail(e.to_string()))?;
        migrate(&mut client).map_err(|e| fail(format!("migration: {e}")))?;
        let host = std::fs::read_to_string("/etc/hostname")
            .ok()
            .map(|h| h.trim().to_string())
            .filter(|h| !h.is_empty())
            .or_else(|| std::env::var("HOSTNAME").ok())
            .unwrap_or_else(|| "replica".into());
        let replica = format!("{host}/{}/{}", std::process::id(), now_ms());
        Ok(Self { config, shown, idle: Mutex::new(vec![Conn::from(client)]), replica, lease })
    }

    fn lease_ms(&self) -> i64 {
        i64::try_from(self.lease.as_millis()).unwrap_or(i64::MAX)
    }

    /// Runs `work` on a pooled connection, retrying once on a fresh one when the pooled one had broken.
    fn with<T>(&self, work: impl FnMut(&mut Conn) -> Result<T, postgres::Error>) -> Result<T, StoreError> {
        self.on_connection(true, work)
    }

    /// [`Self::with`], retrying only when `retry` (work with side effects outside the database must not
    /// run twice).
    fn on_connection<T>(
        &self,
        retry: bool,
        mut work: impl FnMut(&mut Conn) -> Result<T, postgres::Error>,
    ) -> Result<T, StoreError> {
        let pooled = self.idle.lock().unwrap_or_else(PoisonError::into_inner).pop();
        let mut client = match pooled {
            Some(c) if !c.is_closed() => c,
            _ => Conn::from(self.config.connect(NoTls).map_err(|e| unavailable(&e))?),
        };
        let mut result = work(&mut client);
        // A pooled connection that died while idle fails before anything reaches the server: once more
        // on a fresh one.
        if retry && result.is_err() && client.is_closed() {
            client = Conn::from(self.config.connect(NoTls).map_err(|e| unavailable(&e))?);
            result = work(&mut client);
        }
        if !client.is_closed() {
            let mut idle = self.idle.lock().unwrap_or_else(PoisonError::into_inner);
            if idle.len() < POOL {
                idle.push(client);
            }
        }
        result.map_err(|e| {
            if e.code() == Some(&SqlState::UNIQUE_VIOLATION) {
                StoreError::Conflict("a row with that id".into())
            } else {
                unavailable(&e)
            }
        })
    }
}

/// A pooled connection and the statements prepared on it: the hot calls (a mission step) skip the parse
/// and a round trip each.
struct Conn {
    client: Client,
    prepared: std::collections::HashMap<&'static str, postgres::Statement>,
}

impl From<Client> for Conn {
    fn from(client: Client) -> Self {
        Self { client, prepared: std::collections::HashMap::new() }
    }
}

impl std::ops::Deref for Conn {
    type Target = Client;
    fn deref(&self) -> &Client {
        &self.client
    }
}

impl std::ops::DerefMut for Conn {
    fn deref_mut(&mut self) -> &mut Client {
        &mut self.client
    }
}

impl Conn {
    /// `sql` prepared on this connection (once).
    fn prepared(&mut self, sql: &'static str) -> Result<postgres::Statement, postgres::Error> {
        if let Some(statement) = self.prepared.get(sql) {
            return Ok(statement.clone());
        }
        let statement = self.client.prepare(sql)?;
        self.prepared.insert(sql, statement.clone());
        Ok(statement)
    }
}

/// Applies the migrations the database has not seen, all in one transaction under an advisory lock.
fn migrate(client: &mut Client) -> Result<(), postgres::Error> {
    let mut tx = client.transaction()?;
    tx.execute("SELECT pg_advisory_xact_lock($1)", &[&MIGRATION_LOCK])?;
    tx.batch_execute(
        "CREATE TABLE IF NOT EXISTS schema_migrations (
             version BIGINT PRIMARY KEY, name TEXT NOT NULL, applied_ms BIGINT NOT NULL)",
    )?;
    for &(version, name, sql) in MIGRATIONS {
        let done = tx.query_opt("SELECT version FROM schema_migrations WHERE version = $1", &[&version])?;
        if done.is_none() {
            tx.batch_execute(sql)?;
            tx.execute(
                "INSERT INTO schema_migrations (version, name, applied_ms) VALUES ($1, $2, $3)",
                &[&version, &name, &now_ms()],
            )?;
        }
    }
    tx.commit()
}

impl Store for PostgresStore {
    fn describe(&self) -> String {
        self.shown.clone()
    }

    fn is_durable(&self) -> bool {
        true
    }

    fn ping(&self) -> Result<(), StoreError> {
        self.with(|c| c.simple_query("SELECT 1").map(|_| ()))
    }

    fn insert_mission(&self, row: &MissionRow, event: &str) -> Result<(), StoreError> {
        let seq = to_i64(row.seq);
        self.with(|c| {
            let mut tx = c.transaction()?;
            tx.execute(
                &format!(
                    "INSERT INTO missions (id, spec, progress, seq, created_ms, updated_ms)
                     VALUES ($1, $2, $3, $4, {NOW}, {NOW})"
                ),
                &[&row.id, &row.spec, &row.progress, &seq],
            )?;
            tx.execute(
                "INSERT INTO mission_events (mission_id, seq, event) VALUES ($1, $2, $3)",
                &[&row.id, &seq, &event],
            )?;
            tx.commit()
        })
        .map_err(|e| match e {
            StoreError::Conflict(_) => StoreError::Conflict(format!("a mission `{}`", row.id)),
            other => other,
        })
    }

    fn update_mission(&self, id: &str, progress: &str, seq: u64, event: &str) -> Result<(), StoreError> {
        self.with(|c| {
            let mut tx = c.transaction()?;
            // Fenced: a replica whose lease on a simulation was taken writes nothing.
            let changed = tx.execute(
                &format!(
                    "UPDATE missions SET progress = $2, seq = $3, updated_ms = {NOW}
                     WHERE id = $1 AND (owner IS NULL OR owner = $4)"
                ),
                &[&id, &progress, &to_i64(seq), &self.replica],
            )?;
            if changed > 0 {
                record_event(&mut tx, id, seq, event)?;
            }
            tx.commit()
        })
    }

    fn delete_mission(&self, id: &str) -> Result<(), StoreError> {
        self.with(|c| {
            let mut tx = c.transaction()?;
            tx.execute("DELETE FROM missions WHERE id = $1", &[&id])?;
            tx.execute("SELECT pg_notify($1, $2)", &[&CHANNEL, &id])?;
            tx.commit()
        })
    }

    fn missions(&self) -> Result<Vec<MissionRow>, StoreError> {
        self.with(|c| {
            let rows = c.query("SELECT id, spec, progress, seq FROM missions ORDER BY id", &[])?;
            Ok(rows.iter().map(mission_row).collect())
        })
    }

    fn events_after(&self, id: &str, after: u64, limit: usize) -> Result<Vec<(u64, String)>, StoreError> {
        let (after, limit) = (to_i64(after), i64::try_from(limit).unwrap_or(i64::MAX));
        self.with(|c| {
            let rows = c.query(
                "SELECT seq, event FROM mission_events WHERE mission_id = $1 AND seq > $2 ORDER BY seq LIMIT $3",
                &[&id, &after, &limit],
            )?;
            Ok(rows.iter().map(|r| (to_u64(r.get(0)), r.get(1))).collect())
        })
    }

    fn insert_job(&self, row: &JobRow) -> Result<(), StoreError> {
        self.with(|c| {
            c.execute(
                &format!(
                    "INSERT INTO plan_jobs (id, spec, state, finished, request_id, created_ms, updated_ms)
                     VALUES ($1, $2, $3, $4, $5, {NOW}, {NOW})"
                ),
                &[&row.id, &row.spec, &row.state, &row.finished, &row.request_id],
            )
            .map(|_| ())
        })
        .map_err(|e| match e {
            StoreError::Conflict(_) => StoreError::Conflict(format!("a plan job `{}`", row.id)),
            other => other,
        })
    }

    fn update_job(&self, id: &str, state: &str, finished: bool) -> Result<(), StoreError> {
        self.with(|c| {
            c.execute(
                &format!(
                    "UPDATE plan_jobs SET state = $2, finished = $3, updated_ms = {NOW}
                     WHERE id = $1 AND (owner IS NULL OR owner = $4)"
                ),
                &[&id, &state, &finished, &self.replica],
            )
            .map(|_| ())
        })
    }

    fn delete_job(&self, id: &str) -> Result<(), StoreError> {
        self.with(|c| c.execute("DELETE FROM plan_jobs WHERE id = $1", &[&id]).map(|_| ()))
    }

    fn jobs(&self) -> Result<Vec<JobRow>, StoreError> {
        self.with(|c| {
            let rows =
                c.query("SELECT id, spec, state, finished, request_id FROM plan_jobs ORDER BY id", &[])?;
            Ok(rows.iter().map(job_row).collect())
        })
    }

    fn shared(&self) -> Option<&dyn SharedStore> {
        Some(self)
    }
}

fn mission_row(r: &postgres::Row) -> MissionRow {
    MissionRow { id: r.get(0), spec: r.get(1), progress: r.get(2), seq: to_u64(r.get(3)) }
}

fn job_row(r: &postgres::Row) -> JobRow {
    JobRow { id: r.get(0), spec: r.get(1), state: r.get(2), finished: r.get(3), request_id: r.get(4) }
}

const JOB_COLUMNS: &str = "id, spec, state, finished, request_id";

/// Appends event `seq` to the mission's log (replacing one with that number), drops what falls out of
/// the log, and announces the change at commit.
fn record_event(
    tx: &mut postgres::Transaction<'_>,
    id: &str,
    seq: u64,
    event: &str,
) -> Result<(), postgres::Error> {
    let (oldest, seq) = (to_i64(seq.saturating_sub(EVENT_LOG_LEN)), to_i64(seq));
    tx.execute(
        "INSERT INTO mission_events (mission_id, seq, event) VALUES ($1, $2, $3)
         ON CONFLICT (mission_id, seq) DO UPDATE SET event = excluded.event",
        &[&id, &seq, &event],
    )?;
    if oldest > 0 {
        tx.execute("DELETE FROM mission_events WHERE mission_id = $1 AND seq <= $2", &[&id, &oldest])?;
    }
    tx.execute("SELECT pg_notify($1, $2)", &[&CHANNEL, &id])?;
    Ok(())
}

impl SharedStore for PostgresStore {
    fn replica(&self) -> &str {
        &self.replica
    }

    fn lease(&self) -> Duration {
        self.lease
    }

    fn mission(&self, id: &str) -> Result<Option<MissionRow>, StoreError> {
        self.with(|c| {
            let row = c.query_opt("SELECT id, spec, progress, seq FROM missions WHERE id = $1", &[&id])?;
            Ok(row.as_ref().map(mission_row))
        })
    }

    fn mission_page(&self, after: &str, limit: usize) -> Result<Vec<MissionRow>, StoreError> {
        let limit = i64::try_from(limit).unwrap_or(i64::MAX);
        self.with(|c| {
            let rows = c.query(
                "SELECT id, spec, progress, seq FROM missions WHERE id > $1 ORDER BY id LIMIT $2",
                &[&after, &limit],
            )?;
            Ok(rows.iter().map(mission_row).collect())
        })
    }

    fn mission_seq(&self, id: &str) -> Result<Option<u64>, StoreError> {
        self.with(|c| {
            let row = c.query_opt("SELECT seq FROM missions WHERE id = $1", &[&id])?;
            Ok(row.map(|r| to_u64(r.get(0))))
        })
    }

    fn step_mission(&self, id: &str, seen: u64, step: &mut StepFn<'_>) -> Result<bool, StoreError> {
        // The hot path of a driven mission: two prepared statements in a transaction. The write
        // replaces the row, appends the event, drops what fell out of the log and announces the change.
        const LOCK: &str = "SELECT progress, seq FROM missions WHERE id = $1 FOR UPDATE";
        const WRITE: &str = "WITH row AS (
                 UPDATE missions SET progress = $2, seq = $3,
                     updated_ms = (EXTRACT(EPOCH FROM clock_timestamp()) * 1000)::BIGINT
                 WHERE id = $1 RETURNING id),
             added AS (
                 INSERT INTO mission_events (mission_id, seq, event) SELECT id, $3, $4 FROM row
                 ON CONFLICT (mission_id, seq) DO UPDATE SET event = excluded.event RETURNING seq),
             dropped AS (
                 DELETE FROM mission_events WHERE mission_id = $1 AND seq <= $5 RETURNING seq)
             SELECT pg_notify('covplan_missions', id) FROM row";
        // Not retried: `step` changes the caller's copy of the mission.
        self.on_connection(false, |c| {
            let (lock, write) = (c.prepared(LOCK)?, c.prepared(WRITE)?);
            let mut tx = c.transaction()?;
            let Some(row) = tx.query_opt(&lock, &[&id])? else {
                return Ok(false);
            };
            let (progress, seq): (String, i64) = (row.get(0), row.get(1));
            let moved = (to_u64(seq) != seen).then_some(progress.as_str());
            if let Some((progress, seq, event)) = step(moved) {
                let oldest = to_i64(seq.saturating_sub(EVENT_LOG_LEN));
                tx.query(&write, &[&id, &progress, &to_i64(seq), &event, &oldest])?;
            }
            tx.commit()?;
            Ok(true)
        })
    }

    fn hold_mission(&self, id: &str) -> Result<(), StoreError> {
        self.with(|c| {
            c.execute(
                &format!("UPDATE missions SET owner = $2, lease_until_ms = {NOW} + $3 WHERE id = $1"),
                &[&id, &self.replica, &self.lease_ms()],
            )
            .map(|_| ())
        })
    }

    fn release_mission(&self, id: &str) -> Result<(), StoreError> {
        self.with(|c| {
            c.execute(
                "UPDATE missions SET owner = NULL, lease_until_ms = NULL WHERE id = $1 AND owner = $2",
                &[&id, &self.replica],
            )
            .map(|_| ())
        })
    }

    fn claim_missions(&self, limit: usize) -> Result<Vec<MissionRow>, StoreError> {
        let limit = i64::try_from(limit).unwrap_or(i64::MAX);
        self.with(|c| {
            let rows = c.query(
                &format!(
                    "UPDATE missions SET owner = $1, lease_until_ms = {NOW} + $2 WHERE id IN (
                         SELECT id FROM missions WHERE lease_until_ms IS NOT NULL AND lease_until_ms < {NOW}
                         ORDER BY id FOR UPDATE SKIP LOCKED LIMIT $3)
                     RETURNING id, spec, progress, seq"
                ),
                &[&self.replica, &self.lease_ms(), &limit],
            )?;
            Ok(rows.iter().map(mission_row).collect())
        })
    }

    fn renew(
        &self,
        missions: &[String],
        jobs: &[(String, String)],
    ) -> Result<(Vec<String>, Vec<String>), StoreError> {
        self.with(|c| {
            let mut tx = c.transaction()?;
            let kept_missions = if missions.is_empty() {
                Vec::new()
            } else {
                tx.query(
                    &format!(
                        "UPDATE missions SET lease_until_ms = {NOW} + $2 WHERE owner = $1 AND id = ANY($3)
                         RETURNING id"
                    ),
                    &[&self.replica, &self.lease_ms(), &missions],
                )?
                .iter()
                .map(|r| r.get(0))
                .collect()
            };
            let mut kept_jobs = Vec::new();
            for (id, state) in jobs {
                let held = tx.execute(
                    &format!(
                        "UPDATE plan_jobs SET lease_until_ms = {NOW} + $3, state = $4, updated_ms = {NOW}
                         WHERE id = $1 AND owner = $2 AND NOT finished"
                    ),
                    &[id, &self.replica, &self.lease_ms(), state],
                )?;
                if held > 0 {
                    kept_jobs.push(id.clone());
                }
            }
            tx.commit()?;
            Ok((kept_missions, kept_jobs))
        })
    }

    fn job(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        self.with(|c| {
            let row = c.query_opt(&format!("SELECT {JOB_COLUMNS} FROM plan_jobs WHERE id = $1"), &[&id])?;
            Ok(row.as_ref().map(job_row))
        })
    }

    fn job_by_request_id(&self, key: &str) -> Result<Option<JobRow>, StoreError> {
        self.with(|c| {
            let row =
                c.query_opt(&format!("SELECT {JOB_COLUMNS} FROM plan_jobs WHERE request_id = $1"), &[&key])?;
            Ok(row.as_ref().map(job_row))
        })
    }

    fn claim_job(&self) -> Result<Option<JobRow>, StoreError> {
        self.with(|c| {
            let row = c.query_opt(
                &format!(
                    "UPDATE plan_jobs SET owner = $1, lease_until_ms = {NOW} + $2 WHERE id = (
                         SELECT id FROM plan_jobs
                         WHERE NOT finished AND (owner IS NULL OR lease_until_ms < {NOW})
                         ORDER BY created_ms, id FOR UPDATE SKIP LOCKED LIMIT 1)
                     RETURNING {JOB_COLUMNS}"
                ),
                &[&self.replica, &self.lease_ms()],
            )?;
            Ok(row.as_ref().map(job_row))
        })
    }

    fn take_job(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        self.with(|c| {
            let row =
                c.query_opt(&format!("DELETE FROM plan_jobs WHERE id = $1 RETURNING {JOB_COLUMNS}"), &[&id])?;
            Ok(row.as_ref().map(job_row))
        })
    }

    fn unfinished_jobs(&self) -> Result<usize, StoreError> {
        self.with(|c| {
            let row = c.query_one("SELECT count(*) FROM plan_jobs WHERE NOT finished", &[])?;
            Ok(usize::try_from(row.get::<_, i64>(0)).unwrap_or(0))
        })
    }

    fn sweep(&self, mission_ttl: Duration, job_ttl: Duration) -> Result<(), StoreError> {
        let ms = |d: Duration| i64::try_from(d.as_millis()).unwrap_or(i64::MAX);
        self.with(|c| {
            c.execute(&format!("DELETE FROM missions WHERE updated_ms < {NOW} - $1"), &[&ms(mission_ttl)])?;
            c.execute(
                &format!("DELETE FROM plan_jobs WHERE finished AND updated_ms < {NOW} - $1"),
                &[&ms(job_ttl)],
            )?;
            Ok(())
        })
    }

    fn listen(&self, on_change: Box<dyn Fn(Change) + Send + Sync>) {
        let config = self.config.clone();
        let spawned = std::thread::Builder::new().name("covplan-listen".into()).spawn(move || {
            let mut first = true;
            loop {
                let Ok(mut client) = config.connect(NoTls) else {
                    std::thread::sleep(Duration::from_secs(1));
                    continue;
                };
                if client.batch_execute(&format!("LISTEN {CHANNEL}")).is_err() {
                    std::thread::sleep(Duration::from_secs(1));
                    continue;
                }
                if !first {
                    on_change(Change::Reconnected);
                }
                first = false;
                'listening: loop {
                    {
                        let mut notes = client.notifications();
                        let mut it = notes.timeout_iter(Duration::from_secs(5));
                        loop {
                            match it.next() {
                                Ok(Some(n)) => on_change(Change::Mission(n.payload().to_string())),
                                Err(_) => break 'listening,
                                Ok(None) => break,
                            }
                        }
                    }
                    // Quiet for a while: is the connection still there?
                    if client.simple_query("SELECT 1").is_err() {
                        break 'listening;
                    }
                }
                std::thread::sleep(Duration::from_millis(500));
            }
        });
        if let Err(e) = spawned {
            tracing::error!(error = %e, "cannot start the store's listening thread; watchers poll instead");
        }
    }
}
