-- Replicas sharing one database: which replica holds a plan job or a simulated mission, and until when
-- (milliseconds on the database's clock, so that replicas' clocks need not agree).
ALTER TABLE missions ADD COLUMN owner TEXT, ADD COLUMN lease_until_ms BIGINT;
ALTER TABLE plan_jobs ADD COLUMN owner TEXT, ADD COLUMN lease_until_ms BIGINT;
CREATE INDEX missions_leased ON missions (lease_until_ms) WHERE lease_until_ms IS NOT NULL;
CREATE INDEX plan_jobs_unfinished ON plan_jobs (created_ms) WHERE NOT finished;
