-- Durable jobs: a job is a row; workers (in the server, or `pairlab worker` processes) claim
-- queued rows atomically, heartbeat while running, and leave a final state.
CREATE TABLE jobs (
    id           INTEGER PRIMARY KEY,
    kind         TEXT NOT NULL,
    params_json  TEXT NOT NULL,
    state        TEXT NOT NULL CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    -- 0..1, the current stage's name, seconds left (estimated)
    progress     REAL NOT NULL DEFAULT 0,
    stage        TEXT,
    eta_s        REAL,
    -- Curves and summary numbers: {"series": {name: [[x, y], ...]}, "summary": {...}}
    metrics_json TEXT,
    error        TEXT,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    -- host:pid:start:slot of the worker running it
    worker       TEXT,
    heartbeat_at INTEGER,
    created_at   INTEGER NOT NULL,
    started_at   INTEGER,
    finished_at  INTEGER
);
CREATE INDEX jobs_queued ON jobs(id) WHERE state = 'queued';
CREATE INDEX jobs_running ON jobs(id) WHERE state = 'running';

CREATE TABLE job_logs (
    id      INTEGER PRIMARY KEY,
    job_id  INTEGER NOT NULL REFERENCES jobs(id),
    at      INTEGER NOT NULL,
    line    TEXT NOT NULL
);
CREATE INDEX job_logs_job ON job_logs(job_id, id);

-- What jobs made: checkpoints, trajectory files, preference files.
CREATE TABLE artifacts (
    id          INTEGER PRIMARY KEY,
    job_id      INTEGER REFERENCES jobs(id),
    kind        TEXT NOT NULL CHECK (kind IN ('checkpoint', 'trajectories', 'preferences')),
    path        TEXT NOT NULL,
    env_id      TEXT,
    description TEXT NOT NULL,
    created_at  INTEGER NOT NULL
);

-- Evaluations of checkpoints in the environment (the results table).
CREATE TABLE evaluations (
    id              INTEGER PRIMARY KEY,
    job_id          INTEGER REFERENCES jobs(id),
    checkpoint      TEXT NOT NULL,
    name            TEXT NOT NULL,
    -- The policy this one was fine-tuned from, if any (its change is reported against it).
    base_checkpoint TEXT,
    env_id          TEXT NOT NULL,
    episodes        INTEGER NOT NULL,
    seed            INTEGER NOT NULL,
    deterministic   INTEGER NOT NULL,
    mean_return     REAL NOT NULL,
    std_return      REAL NOT NULL,
    ci95            REAL NOT NULL,
    mean_length     REAL NOT NULL,
    created_at      INTEGER NOT NULL
);
