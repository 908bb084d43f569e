-- The labeling queue ordered by what the current policy would learn most from: each pair's
-- priority, higher first. 0 until scored, so a project that never scores keeps the order of
-- 0005 (batch, then the random queue key). `pairlab pairs score` writes it; each scoring is
-- recorded (which policy, which strategy, how many pairs) for the admin to see.
ALTER TABLE pairs ADD COLUMN priority REAL NOT NULL DEFAULT 0;
DROP INDEX pairs_queue;
CREATE INDEX pairs_queue ON pairs(ready, priority DESC, batch_id, queue_key) WHERE taken < wanted;
CREATE TABLE queue_scorings (
    id INTEGER PRIMARY KEY,
    project_id INTEGER NOT NULL REFERENCES projects(id),
    policy TEXT NOT NULL,
    strategy TEXT NOT NULL,
    pairs INTEGER NOT NULL,
    created_at INTEGER NOT NULL
);
CREATE INDEX queue_scorings_project ON queue_scorings(project_id, id);
