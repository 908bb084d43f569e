//! Data formats: trajectories (JSON lines). Minari import and dataset export come later.

pub mod trajectory;
