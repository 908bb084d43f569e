//! Data formats: trajectories (JSON lines), the data dir's content-addressed objects, and
//! the preference-dataset export views.

pub mod export;
pub mod objects;
pub mod trajectory;
