-- Lease order shuffled within a batch: each pair gets a queue key, and open pairs are handed
-- out by (batch, key), so a repeat no longer follows its original by id. The key is random
-- within consecutive blocks of 256 pair ids (the high bits are id / 256): a shuffle over the
-- whole table made every lease update a random page of `pairs` and cut the labeling
-- throughput by a third (docs/perf.md); within a block the order is random and the repeat
-- gap (labels.rs) keeps repeats apart from their originals.
ALTER TABLE pairs ADD COLUMN queue_key INTEGER;
UPDATE pairs SET queue_key = ((id / 256) << 32) + (random() & 2147483647);
CREATE TRIGGER pair_queue_key AFTER INSERT ON pairs WHEN NEW.queue_key IS NULL
BEGIN
    UPDATE pairs SET queue_key = ((NEW.id / 256) << 32) + (random() & 2147483647)
    WHERE id = NEW.id;
END;
CREATE INDEX pairs_queue ON pairs(ready, batch_id, queue_key) WHERE taken < wanted;
-- The repeats of a pair (to keep them apart from their original).
CREATE INDEX pairs_repeat_of ON pairs(repeat_of) WHERE repeat_of IS NOT NULL;
CREATE INDEX assignments_recent ON assignments(labeler_id, id);
