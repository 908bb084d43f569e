-- Segment labeling (data::segment): a pair shown as clips of the steps
-- [segment_start, segment_end) of both trajectories. NULL: whole episodes.
ALTER TABLE pairs ADD COLUMN segment_start INTEGER;
ALTER TABLE pairs ADD COLUMN segment_end INTEGER;
