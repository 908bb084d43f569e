-- Trajectories of a registered model (bring your own robot) have no reward: their return is
-- absent, not zero. `episode_return` stays NOT NULL (0 for them); `has_reward` says which.
ALTER TABLE trajectories ADD COLUMN has_reward INTEGER NOT NULL DEFAULT 1;
