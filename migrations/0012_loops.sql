-- The loop (`pairlab loop start`, `POST /api/v1/loops`): per project, rounds of pairs from the
-- current policy, labels, a DPO job from it and a paired evaluation against it, promoted or
-- kept. Everything the supervisor knows is in these rows and the jobs they name, so a loop
-- goes on where it was after a restart.
CREATE TABLE loops (
    id          INTEGER PRIMARY KEY,
    project_id  INTEGER NOT NULL REFERENCES projects(id),
    state       TEXT NOT NULL CHECK (state IN ('running', 'paused', 'stopped', 'finished')),
    -- The policy it started from and the one its rounds now start from (the last promoted).
    base        TEXT NOT NULL,
    current     TEXT NOT NULL,
    -- The loop's settings as JSON (`loops::LoopConfig`).
    config_json TEXT NOT NULL,
    -- Why it is paused or stopped when the supervisor did it (a job that kept failing).
    reason      TEXT,
    created_at  INTEGER NOT NULL,
    updated_at  INTEGER NOT NULL
);
-- At most one live loop per project.
CREATE UNIQUE INDEX loops_live ON loops(project_id) WHERE state IN ('running', 'paused');

CREATE TABLE loop_rounds (
    id            INTEGER PRIMARY KEY,
    loop_id       INTEGER NOT NULL REFERENCES loops(id),
    round         INTEGER NOT NULL,
    -- The policy its pairs come from and its DPO starts from (and is anchored to).
    parent        TEXT NOT NULL,
    stage         TEXT NOT NULL CHECK (stage IN ('pairs', 'scoring', 'labeling', 'training', 'done')),
    -- The round counts the usable labels with ids above this (the previous round's mark).
    labels_after  INTEGER NOT NULL,
    -- Training used the live labels with ids up to this, and how many of them were usable.
    labels_upto   INTEGER,
    labels_used   INTEGER,
    pairs_job     INTEGER REFERENCES jobs(id),
    score_job     INTEGER REFERENCES jobs(id),
    train_job     INTEGER REFERENCES jobs(id),
    -- The latest job that tops the queue up while labelers work (pairs, then their scoring).
    refill_job    INTEGER REFERENCES jobs(id),
    -- How many times the current stage's job was queued again after failing.
    retries       INTEGER NOT NULL DEFAULT 0,
    checkpoint    TEXT,
    outcome       TEXT CHECK (outcome IN ('promoted', 'kept')),
    -- The paired evaluation against the parent (JSON `Paired`), the same against the loop's
    -- base on the same seeds, and the decision in words.
    paired_json   TEXT,
    paired_base_json TEXT,
    reason        TEXT,
    created_at    INTEGER NOT NULL,
    ended_at      INTEGER,
    UNIQUE (loop_id, round)
);
