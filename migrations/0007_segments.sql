-- Segment labeling (data::segment): a pair shown as clips of the steps
-- [segment_start, segment_end) of both trajectories. NULL: whole episodes.
ALTER TABLE pairs ADD COLUMN segment_start INTEGER;
ALTER TABLE pairs ADD COLUMN segment_end INTEGER;
-- An assignment carries its pair's window (copied when leased), so the lease hands it to the
-- page in the same statement.
ALTER TABLE assignments ADD COLUMN segment_start INTEGER;
ALTER TABLE assignments ADD COLUMN segment_end INTEGER;
