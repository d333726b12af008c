-- Missions, their event logs and plan jobs. JSON columns are encoded by the registries
-- (src/service/missions.rs, src/service/jobs.rs).
CREATE TABLE missions (
    id          TEXT PRIMARY KEY,
    spec        TEXT NOT NULL,
    progress    TEXT NOT NULL,
    seq         BIGINT NOT NULL,
    created_ms  BIGINT NOT NULL,
    updated_ms  BIGINT NOT NULL
);

CREATE TABLE mission_events (
    mission_id  TEXT NOT NULL REFERENCES missions (id) ON DELETE CASCADE,
    seq         BIGINT NOT NULL,
    event       TEXT NOT NULL,
    PRIMARY KEY (mission_id, seq)
);

CREATE TABLE plan_jobs (
    id          TEXT PRIMARY KEY,
    spec        TEXT NOT NULL,
    state       TEXT NOT NULL,
    finished    BOOLEAN NOT NULL,
    created_ms  BIGINT NOT NULL,
    updated_ms  BIGINT NOT NULL
);
