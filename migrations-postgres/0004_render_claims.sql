-- SQLite's 0015: rendering is shared pair by pair (#30): a render job claims one pair at a time until
-- `render_until` (ms since the epoch, the database's clock), so render jobs on many workers
-- split a backlog between them, and a pair whose render job's worker stopped is claimed
-- again once that claim ends. `render_by`: the job and attempt holding it (`job:attempt`).
ALTER TABLE pairs ADD COLUMN render_by TEXT;
ALTER TABLE pairs ADD COLUMN render_until BIGINT;
