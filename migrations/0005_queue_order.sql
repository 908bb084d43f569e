-- Lease order shuffled within a batch: each pair gets a random queue key, and open pairs are
-- handed out by (batch, key), so a repeat no longer follows its original by id.
ALTER TABLE pairs ADD COLUMN queue_key INTEGER;
UPDATE pairs SET queue_key = random();
CREATE TRIGGER pair_queue_key AFTER INSERT ON pairs WHEN NEW.queue_key IS NULL
BEGIN
    UPDATE pairs SET queue_key = random() WHERE id = NEW.id;
END;
CREATE INDEX pairs_queue ON pairs(ready, batch_id, queue_key) WHERE taken < wanted;
-- The repeats of a pair (to keep them apart from their original).
CREATE INDEX pairs_repeat_of ON pairs(repeat_of) WHERE repeat_of IS NOT NULL;
CREATE INDEX assignments_recent ON assignments(labeler_id, id);
