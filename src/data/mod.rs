//! Data formats: trajectories (Parquet and JSON lines), the Minari (HDF5) import, the data dir's
//! content-addressed objects, the preference-dataset export views, segments (the steps a pair
//! shows), and evaluation records with their statistics.

pub mod columnar;
pub mod evaluation;
pub mod export;
pub mod minari;
pub mod objects;
pub mod prefs;
pub mod segment;
pub mod trajectory;
