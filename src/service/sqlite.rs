//! The embedded store: one SQLite file (WAL journal), its schema migrated at open.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard, PoisonError};
use std::time::Duration;

use rusqlite::{Connection, ErrorCode, OptionalExtension, params};

use super::store::{EVENT_LOG_LEN, JobRow, MissionRow, Store, StoreError, now_ms};

/// The schema, one migration a step, applied in order and recorded in `schema_migrations`. A released
/// migration is never edited: a change is a new file.
const MIGRATIONS: &[(i64, &str, &str)] = &[
    (1, "missions_and_jobs", include_str!("migrations/sqlite/0001_missions_and_jobs.sql")),
    (2, "job_request_ids", include_str!("migrations/sqlite/0002_job_request_ids.sql")),
];

/// A SQLite file behind one connection. Writes are serialised by SQLite anyway; one connection behind a
/// mutex keeps that explicit and each call a short critical section.
#[derive(Debug)]
pub(crate) struct SqliteStore {
    path: PathBuf,
    conn: Mutex<Connection>,
}

fn unavailable(e: rusqlite::Error) -> StoreError {
    StoreError::Unavailable(e.to_string())
}

fn is_constraint(e: &rusqlite::Error) -> bool {
    matches!(e, rusqlite::Error::SqliteFailure(f, _) if f.code == ErrorCode::ConstraintViolation)
}

fn to_u64(v: i64) -> u64 {
    u64::try_from(v).unwrap_or(0)
}

fn to_i64(v: u64) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

impl SqliteStore {
    /// Opens (creating when missing) the database at `path` and its directory, and migrates it.
    pub(crate) fn open(path: &Path) -> Result<Self, StoreError> {
        let fail = |reason: String| StoreError::Open { url: format!("sqlite:{}", path.display()), reason };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .map_err(|e| fail(format!("cannot create {}: {e}", dir.display())))?;
        }
        let mut conn = Connection::open(path).map_err(|e| fail(e.to_string()))?;
        conn.busy_timeout(Duration::from_secs(5)).map_err(|e| fail(e.to_string()))?;
        // WAL: readers do not wait for the writer. NORMAL sync: a committed step survives a crash of the
        // process (the kill the restart tests make); only a power cut can lose the last transactions.
        conn.execute_batch(
            "PRAGMA journal_mode = WAL; PRAGMA synchronous = NORMAL; PRAGMA foreign_keys = ON;",
        )
        .map_err(|e| fail(e.to_string()))?;
        migrate(&mut conn).map_err(|e| fail(format!("migration: {e}")))?;
        Ok(Self { path: path.to_path_buf(), conn: Mutex::new(conn) })
    }

    fn conn(&self) -> MutexGuard<'_, Connection> {
        self.conn.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

/// Applies the migrations `conn` has not seen, each in its own transaction.
fn migrate(conn: &mut Connection) -> rusqlite::Result<()> {
    conn.execute_batch(
        "CREATE TABLE IF NOT EXISTS schema_migrations (
             version INTEGER PRIMARY KEY, name TEXT NOT NULL, applied_ms INTEGER NOT NULL)",
    )?;
    for &(version, name, sql) in MIGRATIONS {
        let tx = conn.transaction()?;
        let done: Option<i64> = tx
            .query_row("SELECT version FROM schema_migrations WHERE version = ?1", [version], |r| r.get(0))
            .optional()?;
        if done.is_none() {
            tx.execute_batch(sql)?;
            tx.execute(
                "INSERT INTO schema_migrations (version, name, applied_ms) VALUES (?1, ?2, ?3)",
                params![version, name, now_ms()],
            )?;
        }
        tx.commit()?;
    }
    Ok(())
}

impl Store for SqliteStore {
    fn describe(&self) -> String {
        format!("sqlite:{}", self.path.display())
    }

    fn is_durable(&self) -> bool {
        true
    }

    fn ping(&self) -> Result<(), StoreError> {
        self.conn().query_row("SELECT 1", [], |_| Ok(())).map_err(unavailable)
    }

    fn insert_mission(&self, row: &MissionRow, event: &str) -> Result<(), StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction().map_err(unavailable)?;
        let now = now_ms();
        tx.execute(
            "INSERT INTO missions (id, spec, progress, seq, created_ms, updated_ms) VALUES (?1, ?2, ?3, ?4, ?5, ?5)",
            params![row.id, row.spec, row.progress, to_i64(row.seq), now],
        )
        .map_err(|e| {
            if is_constraint(&e) { StoreError::Conflict(format!("a mission `{}`", row.id)) } else { unavailable(e) }
        })?;
        tx.execute(
            "INSERT INTO mission_events (mission_id, seq, event) VALUES (?1, ?2, ?3)",
            params![row.id, to_i64(row.seq), event],
        )
        .map_err(unavailable)?;
        tx.commit().map_err(unavailable)
    }

    fn update_mission(&self, id: &str, progress: &str, seq: u64, event: &str) -> Result<(), StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction().map_err(unavailable)?;
        let changed = tx
            .execute(
                "UPDATE missions SET progress = ?2, seq = ?3, updated_ms = ?4 WHERE id = ?1",
                params![id, progress, to_i64(seq), now_ms()],
            )
            .map_err(unavailable)?;
        if changed == 0 {
            // Deleted meanwhile: nothing to record.
            return Ok(());
        }
        tx.execute(
            "INSERT OR REPLACE INTO mission_events (mission_id, seq, event) VALUES (?1, ?2, ?3)",
            params![id, to_i64(seq), event],
        )
        .map_err(unavailable)?;
        if seq > EVENT_LOG_LEN {
            tx.execute(
                "DELETE FROM mission_events WHERE mission_id = ?1 AND seq <= ?2",
                params![id, to_i64(seq - EVENT_LOG_LEN)],
            )
            .map_err(unavailable)?;
        }
        tx.commit().map_err(unavailable)
    }

    fn delete_mission(&self, id: &str) -> Result<(), StoreError> {
        self.conn().execute("DELETE FROM missions WHERE id = ?1", [id]).map(|_| ()).map_err(unavailable)
    }

    fn missions(&self) -> Result<Vec<MissionRow>, StoreError> {
        let conn = self.conn();
        let mut stmt =
            conn.prepare("SELECT id, spec, progress, seq FROM missions ORDER BY id").map_err(unavailable)?;
        let rows = stmt
            .query_map([], |r| {
                Ok(MissionRow { id: r.get(0)?, spec: r.get(1)?, progress: r.get(2)?, seq: to_u64(r.get(3)?) })
            })
            .map_err(unavailable)?;
        rows.collect::<Result<_, _>>().map_err(unavailable)
    }

    fn events_after(&self, id: &str, after: u64, limit: usize) -> Result<Vec<(u64, String)>, StoreError> {
        let conn = self.conn();
        let mut stmt = conn
            .prepare_cached(
                "SELECT seq, event FROM mission_events WHERE mission_id = ?1 AND seq > ?2 ORDER BY seq LIMIT ?3",
            )
            .map_err(unavailable)?;
        let rows = stmt
            .query_map(params![id, to_i64(after), i64::try_from(limit).unwrap_or(i64::MAX)], |r| {
                Ok((to_u64(r.get(0)?), r.get(1)?))
            })
            .map_err(unavailable)?;
        rows.collect::<Result<_, _>>().map_err(unavailable)
    }

    fn insert_job(&self, row: &JobRow) -> Result<(), StoreError> {
        self.conn()
            .execute(
                "INSERT INTO plan_jobs (id, spec, state, finished, request_id, created_ms, updated_ms)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?6)",
                params![row.id, row.spec, row.state, row.finished, row.request_id, now_ms()],
            )
            .map(|_| ())
            .map_err(|e| {
                if is_constraint(&e) {
                    StoreError::Conflict(format!("a plan job `{}`", row.id))
                } else {
                    unavailable(e)
                }
            })
    }

    fn update_job(&self, id: &str, state: &str, finished: bool) -> Result<(), StoreError> {
        self.conn()
            .execute(
                "UPDATE plan_jobs SET state = ?2, finished = ?3, updated_ms = ?4 WHERE id = ?1",
                params![id, state, finished, now_ms()],
            )
            .map(|_| ())
            .map_err(unavailable)
    }

    fn delete_job(&self, id: &str) -> Result<(), StoreError> {
        self.conn().execute("DELETE FROM plan_jobs WHERE id = ?1", [id]).map(|_| ()).map_err(unavailable)
    }

    fn jobs(&self) -> Result<Vec<JobRow>, StoreError> {
        let conn = self.conn();
        let mut stmt = conn
            .prepare("SELECT id, spec, state, finished, request_id FROM plan_jobs ORDER BY id")
            .map_err(unavailable)?;
        let rows = stmt
            .query_map([], |r| {
                Ok(JobRow {
                    id: r.get(0)?,
                    spec: r.get(1)?,
                    state: r.get(2)?,
                    finished: r.get(3)?,
                    request_id: r.get(4)?,
                })
            })
            .map_err(unavailable)?;
        rows.collect::<Result<_, _>>().map_err(unavailable)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_db(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("covplan-sqlite-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir.join("nested").join("covplan.db")
    }

    #[test]
    fn rows_survive_reopening_and_conflicts_are_named() {
        let path = temp_db("reopen");
        {
            let store = SqliteStore::open(&path).unwrap();
            let row = MissionRow { id: "m1".into(), spec: "{}".into(), progress: "{\"a\":1}".into(), seq: 1 };
            store.insert_mission(&row, "e1").unwrap();
            assert!(matches!(store.insert_mission(&row, "e1"), Err(StoreError::Conflict(_))));
            store.update_mission("m1", "{\"a\":2}", 2, "e2").unwrap();
            let key = Some("retry-1".to_string());
            let job = JobRow {
                id: "j1".into(),
                spec: "s".into(),
                state: "q".into(),
                finished: false,
                request_id: key,
            };
            store.insert_job(&job).unwrap();
            assert!(matches!(store.insert_job(&job), Err(StoreError::Conflict(_))));
            // The request id is unique too: another job with it is refused.
            let twin = JobRow { id: "j2".into(), ..job.clone() };
            assert!(matches!(store.insert_job(&twin), Err(StoreError::Conflict(_))));
            store.update_job("j1", "done", true).unwrap();
        }
        let store = SqliteStore::open(&path).unwrap();
        let missions = store.missions().unwrap();
        assert_eq!(missions.len(), 1);
        assert_eq!((missions[0].progress.as_str(), missions[0].seq), ("{\"a\":2}", 2));
        assert_eq!(store.events_after("m1", 0, 10).unwrap(), vec![(1, "e1".into()), (2, "e2".into())]);
        assert_eq!(store.events_after("m1", 1, 10).unwrap(), vec![(2, "e2".into())]);
        let jobs = store.jobs().unwrap();
        assert_eq!((jobs[0].state.as_str(), jobs[0].finished), ("done", true));
        assert_eq!(jobs[0].request_id.as_deref(), Some("retry-1"));
        store.delete_mission("m1").unwrap();
        assert!(store.missions().unwrap().is_empty());
        assert!(store.events_after("m1", 0, 10).unwrap().is_empty(), "events go with their mission");
        store.delete_job("j1").unwrap();
        assert!(store.jobs().unwrap().is_empty());
        let _ = std::fs::remove_dir_all(path.parent().unwrap().parent().unwrap());
    }

    #[test]
    fn the_event_log_keeps_the_last_events() {
        let path = temp_db("log");
        let store = SqliteStore::open(&path).unwrap();
        let row = MissionRow { id: "m".into(), spec: "{}".into(), progress: "{}".into(), seq: 1 };
        store.insert_mission(&row, "e").unwrap();
        for seq in 2..=EVENT_LOG_LEN + 5 {
            store.update_mission("m", "{}", seq, "e").unwrap();
        }
        let events = store.events_after("m", 0, usize::MAX).unwrap();
        assert_eq!(events.len() as u64, EVENT_LOG_LEN);
        assert_eq!(events[0].0, 6);
        let _ = std::fs::remove_dir_all(path.parent().unwrap().parent().unwrap());
    }
}
