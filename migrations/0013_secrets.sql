-- Secrets every server of a project shares (0013). `media_key`: the 32 bytes that fix each
-- assignment's media padding, so that any server on the database pads the same assignment the
-- same way (a Range request may reach any of them). Imported from `<data>/media.key` where a
-- data dir has one.
CREATE TABLE secrets (
    name        TEXT PRIMARY KEY,
    value       BLOB NOT NULL,
    created_at  INTEGER NOT NULL
);
