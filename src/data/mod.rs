//! Data formats: trajectories (JSON lines), the Minari (HDF5) import, the data dir's
//! content-addressed objects, and the preference-dataset export views.

pub mod export;
pub mod minari;
pub mod objects;
pub mod prefs;
pub mod trajectory;
