-- Jobs also list images among their artifacts (a batch's contact sheet of poster thumbnails).
-- SQLite cannot change a CHECK constraint in place: the table is rebuilt with the same rows.
CREATE TABLE artifacts_new (
    id          INTEGER PRIMARY KEY,
    job_id      INTEGER REFERENCES jobs(id),
    kind        TEXT NOT NULL CHECK (kind IN ('checkpoint', 'trajectories', 'preferences', 'image')),
    path        TEXT NOT NULL,
    env_id      TEXT,
    description TEXT NOT NULL,
    created_at  INTEGER NOT NULL
);
INSERT INTO artifacts_new (id, job_id, kind, path, env_id, description, created_at)
    SELECT id, job_id, kind, path, env_id, description, created_at FROM artifacts;
DROP TABLE artifacts;
ALTER TABLE artifacts_new RENAME TO artifacts;
