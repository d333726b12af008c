//! The shared store: PostgreSQL through a small pool of connections, its schema migrated at open (under
//! an advisory lock, so replicas starting together migrate once).

use std::sync::{Mutex, PoisonError};
use std::time::Duration;

use postgres::error::SqlState;
use postgres::{Client, Config, NoTls};

use super::store::{EVENT_LOG_LEN, JobRow, MissionRow, Store, StoreError, now_ms};

/// The schema, one migration a step, applied in order and recorded in `schema_migrations`. A released
/// migration is never edited: a change is a new file.
const MIGRATIONS: &[(i64, &str, &str)] = &[
    (1, "missions_and_jobs", include_str!("migrations/postgres/0001_missions_and_jobs.sql")),
    (2, "job_request_ids", include_str!("migrations/postgres/0002_job_request_ids.sql")),
];

/// Connections kept open between calls; calls beyond them open their own (and close them after).
const POOL: usize = 8;

/// A key for `pg_advisory_xact_lock`: "covplan" in ASCII.
const MIGRATION_LOCK: i64 = 0x0063_6f76_706c_616e;

/// PostgreSQL behind a pool. A connection that broke (the server restarted) is dropped and the next call
/// connects again, so the service recovers without a restart of its own.
pub(crate) struct PostgresStore {
    config: Config,
    shown: String,
    idle: Mutex<Vec<Client>>,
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
    /// `options=-csearch_path%3Dname` allowed) and migrates the schema.
    pub(crate) fn open(url: &str) -> Result<Self, StoreError> {
        let mut config: Config = url.parse().map_err(|e: postgres::Error| StoreError::Open {
            url: "postgres://...".into(),
            reason: e.to_string(),
        })?;
        // A store that does not answer fails calls in seconds, not after the OS's TCP timeout.
        config.connect_timeout(Duration::from_secs(2));
        let shown = redacted(&config);
        let fail = |reason: String| StoreError::Open { url: shown.clone(), reason };
        let mut client = config.connect(NoTls).map_err(|e| fail(e.to_string()))?;
        migrate(&mut client).map_err(|e| fail(format!("migration: {e}")))?;
        Ok(Self { config, shown, idle: Mutex::new(vec![client]) })
    }

    /// Runs `work` on a pooled connection, retrying once on a fresh one when the pooled one had broken.
    fn with<T>(
        &self,
        mut work: impl FnMut(&mut Client) -> Result<T, postgres::Error>,
    ) -> Result<T, StoreError> {
        let pooled = self.idle.lock().unwrap_or_else(PoisonError::into_inner).pop();
        let mut client = match pooled {
            Some(c) if !c.is_closed() => c,
            _ => self.config.connect(NoTls).map_err(|e| unavailable(&e))?,
        };
        let mut result = work(&mut client);
        // A pooled connection that died while idle fails before anything reaches the server: once more
        // on a fresh one.
        if result.is_err() && client.is_closed() {
            client = self.config.connect(NoTls).map_err(|e| unavailable(&e))?;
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
                "INSERT INTO missions (id, spec, progress, seq, created_ms, updated_ms) VALUES ($1, $2, $3, $4, $5, $5)",
                &[&row.id, &row.spec, &row.progress, &seq, &now_ms()],
            )?;
            tx.execute("INSERT INTO mission_events (mission_id, seq, event) VALUES ($1, $2, $3)", &[&row.id, &seq, &event])?;
            tx.commit()
        })
        .map_err(|e| match e {
            StoreError::Conflict(_) => StoreError::Conflict(format!("a mission `{}`", row.id)),
            other => other,
        })
    }

    fn update_mission(&self, id: &str, progress: &str, seq: u64, event: &str) -> Result<(), StoreError> {
        let (seq, oldest) = (to_i64(seq), to_i64(seq.saturating_sub(EVENT_LOG_LEN)));
        self.with(|c| {
            let mut tx = c.transaction()?;
            let changed = tx.execute(
                "UPDATE missions SET progress = $2, seq = $3, updated_ms = $4 WHERE id = $1",
                &[&id, &progress, &seq, &now_ms()],
            )?;
            if changed == 0 {
                return tx.commit(); // deleted meanwhile: nothing to record
            }
            tx.execute(
                "INSERT INTO mission_events (mission_id, seq, event) VALUES ($1, $2, $3)
                 ON CONFLICT (mission_id, seq) DO UPDATE SET event = excluded.event",
                &[&id, &seq, &event],
            )?;
            if oldest > 0 {
                tx.execute(
                    "DELETE FROM mission_events WHERE mission_id = $1 AND seq <= $2",
                    &[&id, &oldest],
                )?;
            }
            tx.commit()
        })
    }

    fn delete_mission(&self, id: &str) -> Result<(), StoreError> {
        self.with(|c| c.execute("DELETE FROM missions WHERE id = $1", &[&id]).map(|_| ()))
    }

    fn missions(&self) -> Result<Vec<MissionRow>, StoreError> {
        self.with(|c| {
            let rows = c.query("SELECT id, spec, progress, seq FROM missions ORDER BY id", &[])?;
            Ok(rows
                .iter()
                .map(|r| MissionRow {
                    id: r.get(0),
                    spec: r.get(1),
                    progress: r.get(2),
                    seq: to_u64(r.get(3)),
                })
                .collect())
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
                "INSERT INTO plan_jobs (id, spec, state, finished, request_id, created_ms, updated_ms)
                 VALUES ($1, $2, $3, $4, $5, $6, $6)",
                &[&row.id, &row.spec, &row.state, &row.finished, &row.request_id, &now_ms()],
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
                "UPDATE plan_jobs SET state = $2, finished = $3, updated_ms = $4 WHERE id = $1",
                &[&id, &state, &finished, &now_ms()],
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
            Ok(rows
                .iter()
                .map(|r| JobRow {
                    id: r.get(0),
                    spec: r.get(1),
                    state: r.get(2),
                    finished: r.get(3),
                    request_id: r.get(4),
                })
                .collect())
        })
    }
}
