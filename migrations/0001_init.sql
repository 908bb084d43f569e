-- pairlab's database (SQLite, WAL). Arrays and videos live in the data dir as
-- content-addressed files; these tables hold what points at them and what labelers did.
-- Times are Unix milliseconds.

-- Bearer tokens for the API and the admin page; only the SHA-256 of a token is kept.
CREATE TABLE api_tokens (
    id          INTEGER PRIMARY KEY,
    name        TEXT NOT NULL,
    role        TEXT NOT NULL CHECK (role IN ('admin', 'reader')),
    token_hash  BLOB NOT NULL UNIQUE,
    created_at  INTEGER NOT NULL,
    revoked_at  INTEGER
);

CREATE TABLE labelers (
    id          INTEGER PRIMARY KEY,
    name        TEXT NOT NULL UNIQUE,
    -- The invite link's token, hashed; following the link opens a session.
    invite_hash BLOB NOT NULL UNIQUE,
    created_at  INTEGER NOT NULL,
    disabled_at INTEGER
);

CREATE TABLE sessions (
    token_hash  BLOB PRIMARY KEY,
    labeler_id  INTEGER NOT NULL REFERENCES labelers(id),
    -- Sent back by the page in X-CSRF-Token on every POST.
    csrf        TEXT NOT NULL,
    created_at  INTEGER NOT NULL,
    expires_at  INTEGER NOT NULL
);

-- Policy checkpoints that produced rollouts (path as given; the config is copied in).
CREATE TABLE policies (
    id          INTEGER PRIMARY KEY,
    name        TEXT NOT NULL,
    env_id      TEXT NOT NULL,
    config_json TEXT,
    created_at  INTEGER NOT NULL
);

-- One `pairs add` (or generate-pairs job): trajectories rolled out together.
CREATE TABLE batches (
    id          INTEGER PRIMARY KEY,
    env_id      TEXT NOT NULL,
    policy_id   INTEGER REFERENCES policies(id),
    policy      TEXT NOT NULL,
    temperature REAL,
    source      TEXT NOT NULL,
    created_at  INTEGER NOT NULL
);

CREATE TABLE trajectories (
    id           INTEGER PRIMARY KEY,
    batch_id     INTEGER NOT NULL REFERENCES batches(id),
    env_id       TEXT NOT NULL,
    -- SHA-256 (hex) of the trajectory's JSON in the data dir: objects/<2>/<hash>.json
    object       TEXT NOT NULL,
    seed         INTEGER NOT NULL,
    policy_seed  INTEGER,
    temperature  REAL,
    steps        INTEGER NOT NULL,
    episode_return REAL NOT NULL,
    terminated   INTEGER NOT NULL,
    truncated    INTEGER NOT NULL,
    -- objects/<2>/<hash>.mp4 and .png once rendered
    video        TEXT,
    poster       TEXT,
    created_at   INTEGER NOT NULL
);

-- Two trajectories from the same start state and base policy. `a`/`b` is storage order only:
-- what a labeler sees left is drawn per assignment.
CREATE TABLE pairs (
    id          INTEGER PRIMARY KEY,
    batch_id    INTEGER NOT NULL REFERENCES batches(id),
    traj_a      INTEGER NOT NULL REFERENCES trajectories(id),
    traj_b      INTEGER NOT NULL REFERENCES trajectories(id),
    seed        INTEGER NOT NULL,
    temperature REAL,
    -- Labels wanted (redundancy k) and assignment slots taken (open or answered leases).
    wanted      INTEGER NOT NULL,
    taken       INTEGER NOT NULL DEFAULT 0,
    -- A large return gap: used to check labelers.
    gold        INTEGER NOT NULL DEFAULT 0,
    -- A copy of another pair (sides of storage swapped) for self-consistency.
    repeat_of   INTEGER REFERENCES pairs(id),
    -- Both videos exist; only ready pairs are handed out.
    ready       INTEGER NOT NULL DEFAULT 0,
    created_at  INTEGER NOT NULL,
    CHECK (traj_a <> traj_b)
);
CREATE INDEX pairs_open ON pairs(ready, id) WHERE taken < wanted;

-- One pair shown to one labeler. `public_id` is the opaque id the page and video URLs use.
CREATE TABLE assignments (
    id          INTEGER PRIMARY KEY,
    public_id   TEXT NOT NULL UNIQUE,
    pair_id     INTEGER NOT NULL REFERENCES pairs(id),
    labeler_id  INTEGER NOT NULL REFERENCES labelers(id),
    -- Which stored trajectory was on the left: 'a' or 'b' (drawn with a CSPRNG).
    left_is     TEXT NOT NULL CHECK (left_is IN ('a', 'b')),
    state       TEXT NOT NULL CHECK (state IN ('open', 'answered', 'expired')),
    leased_at   INTEGER NOT NULL,
    lease_until INTEGER NOT NULL,
    created_at  INTEGER NOT NULL
);
CREATE INDEX assignments_labeler ON assignments(labeler_id, pair_id);
CREATE INDEX assignments_open ON assignments(lease_until) WHERE state = 'open';
-- What a labeler holds right now, without reading their history.
CREATE INDEX assignments_held ON assignments(labeler_id, leased_at) WHERE state = 'open';

-- A pair's `taken` counts its open and answered assignments; the triggers keep it so inside
-- the statement that changes an assignment (one round trip less per lease and per expiry).
CREATE TRIGGER assignment_taken AFTER INSERT ON assignments
BEGIN
    UPDATE pairs SET taken = taken + 1 WHERE id = NEW.pair_id;
END;
CREATE TRIGGER assignment_expired AFTER UPDATE OF state ON assignments
    WHEN OLD.state = 'open' AND NEW.state = 'expired'
BEGIN
    UPDATE pairs SET taken = taken - 1 WHERE id = NEW.pair_id AND taken > 0;
END;

CREATE TABLE labels (
    id           INTEGER PRIMARY KEY,
    assignment_id INTEGER NOT NULL REFERENCES assignments(id),
    pair_id      INTEGER NOT NULL REFERENCES pairs(id),
    labeler_id   INTEGER NOT NULL REFERENCES labelers(id),
    -- What was pressed, by side; and what it means for the pair.
    choice       TEXT NOT NULL CHECK (choice IN ('left', 'right', 'equal', 'cant_tell')),
    left_is      TEXT NOT NULL CHECK (left_is IN ('a', 'b')),
    -- The preferred stored trajectory (NULL for equal / can't tell).
    chosen_traj  INTEGER REFERENCES trajectories(id),
    key          TEXT NOT NULL,
    decision_ms  INTEGER NOT NULL,
    created_at   INTEGER NOT NULL,
    -- Undone labels stay for the record and are left out of everything else.
    undone_at    INTEGER
);
CREATE UNIQUE INDEX labels_live ON labels(assignment_id) WHERE undone_at IS NULL;
CREATE INDEX labels_labeler ON labels(labeler_id, created_at);
-- Counting a labeler's live labels from the index alone.
CREATE INDEX labels_live_by_labeler ON labels(labeler_id) WHERE undone_at IS NULL;
CREATE INDEX labels_pair ON labels(pair_id);

-- A live label answers its assignment; undoing it reopens it (the undo sets the new lease).
CREATE TRIGGER label_answers AFTER INSERT ON labels
BEGIN
    UPDATE assignments SET state = 'answered' WHERE id = NEW.assignment_id;
END;

-- The higher environment return wins (equal returns: a tie).
CREATE TABLE synthetic_labels (
    pair_id     INTEGER PRIMARY KEY REFERENCES pairs(id),
    chosen_traj INTEGER REFERENCES trajectories(id),
    return_a    REAL NOT NULL,
    return_b    REAL NOT NULL,
    created_at  INTEGER NOT NULL
);
