-- A client's key for a CreatePlanJob call: a retry with the same key finds the job the first call made.
ALTER TABLE plan_jobs ADD COLUMN request_id TEXT;
CREATE UNIQUE INDEX plan_jobs_request_id ON plan_jobs (request_id) WHERE request_id IS NOT NULL;
