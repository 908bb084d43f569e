-- Every episode's return of an evaluation (a JSON array, episode i from seed + i), so two
-- evaluations on the same seeds can be compared pair by pair in the results table.
ALTER TABLE evaluations ADD COLUMN returns TEXT;
