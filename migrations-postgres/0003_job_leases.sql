-- SQLite's 0014: jobs are held by a lease (#30). A claim takes the job's next attempt and a lease until
-- `lease_until` (ms since the epoch, the database's clock) that the worker's heartbeats
-- extend; every write of the job by its worker is fenced by (worker, attempt), so a worker
-- whose lease expired changes nothing. A running job whose lease expired is claimed again,
-- up to `max_attempts` in all, and resumes from `resume_object` (an object id: the state its
-- last attempt saved) where its kind keeps one.
ALTER TABLE jobs ADD COLUMN attempt BIGINT NOT NULL DEFAULT 0;
ALTER TABLE jobs ADD COLUMN max_attempts BIGINT NOT NULL DEFAULT 3;
ALTER TABLE jobs ADD COLUMN lease_until BIGINT;
ALTER TABLE jobs ADD COLUMN resume_object TEXT;
CREATE INDEX jobs_lease ON jobs(lease_until) WHERE state = 'running';
