-- Labels kept out of training: a whole labeler's, or single labels, each with who excluded it,
-- when and why. Never deleted: including again stamps the row (who, when, why), so the table
-- is the history and the live exclusions are the rows not yet included again. Exports and DPO
-- jobs leave the live ones out by default (project::dataset) and record what they left out.
-- A labeler belongs to one project (labelers.project_id), so a labeler's exclusion is theirs,
-- not per project.
CREATE TABLE exclusions (
    id            INTEGER PRIMARY KEY,
    -- Exactly one of the two: a labeler (all their labels, also those made later) or a label.
    labeler_id    INTEGER REFERENCES labelers(id),
    label_id      INTEGER REFERENCES labels(id),
    reason        TEXT NOT NULL DEFAULT '',
    -- Who: an API token's name, or `cli:<user>`.
    excluded_by   TEXT NOT NULL,
    excluded_at   INTEGER NOT NULL,
    included_by   TEXT,
    included_at   INTEGER,
    include_reason TEXT,
    CHECK ((labeler_id IS NULL) <> (label_id IS NULL)),
    CHECK ((included_at IS NULL) = (included_by IS NULL))
);
-- At most one live exclusion of each labeler and each label.
CREATE UNIQUE INDEX exclusions_live_labeler ON exclusions(labeler_id)
    WHERE included_at IS NULL AND labeler_id IS NOT NULL;
CREATE UNIQUE INDEX exclusions_live_label ON exclusions(label_id)
    WHERE included_at IS NULL AND label_id IS NOT NULL;
