-- Access that can be taken back: optional token expiry, invite expiry, and an index for
-- purging expired sessions and capping them per labeler.
ALTER TABLE api_tokens ADD COLUMN expires_at INTEGER;
ALTER TABLE labelers ADD COLUMN invite_expires_at INTEGER;
CREATE INDEX sessions_by_labeler ON sessions (labeler_id, created_at);
CREATE INDEX sessions_by_expiry ON sessions (expires_at);
