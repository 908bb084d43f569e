-- Projects (labeling campaigns): several per server, each with its env, the question and
-- instructions its labelers see, example clips, its batches and its labelers. Everything from
-- before projects belongs to project 1, `default` (any env).
CREATE TABLE projects (
    id           INTEGER PRIMARY KEY,
    name         TEXT NOT NULL UNIQUE,
    -- The one env of the project's batches; NULL: any (the default project).
    env_id       TEXT,
    question     TEXT NOT NULL,
    -- Longer instructions (plain text, paragraphs split by blank lines), shown on a labeler's
    -- first visit and on the `i` key.
    instructions TEXT NOT NULL DEFAULT '',
    -- Human labels wanted per pair of its batches unless a batch says otherwise.
    labels_per_pair INTEGER NOT NULL DEFAULT 1,
    created_at   INTEGER NOT NULL
);
INSERT INTO projects (id, name, env_id, question, instructions, created_at)
VALUES (1, 'default', NULL,
        'Which robot does the task better? Watch both.',
        '', 0);
-- (No REFERENCES on added columns: SQLite allows it only with a NULL default.)
ALTER TABLE batches ADD COLUMN project_id INTEGER NOT NULL DEFAULT 1;
ALTER TABLE labelers ADD COLUMN project_id INTEGER NOT NULL DEFAULT 1;
CREATE INDEX batches_project ON batches(project_id);

-- Example clips of good and bad behaviour shown with a project's instructions.
CREATE TABLE project_examples (
    id         INTEGER PRIMARY KEY,
    project_id INTEGER NOT NULL REFERENCES projects(id),
    kind       TEXT NOT NULL CHECK (kind IN ('good', 'bad')),
    caption    TEXT NOT NULL DEFAULT '',
    -- objects/<2>/<hash>.mp4 and .png
    video      TEXT NOT NULL,
    poster     TEXT NOT NULL,
    created_at INTEGER NOT NULL
);
CREATE INDEX project_examples_by_project ON project_examples(project_id, id);
