-- SQLite's 0013: secrets every server of a project shares (`media_key`).
CREATE TABLE secrets (
    name        TEXT PRIMARY KEY,
    value       BYTEA NOT NULL,
    created_at  BIGINT NOT NULL
);
