//! Data formats: trajectories (JSON lines) and the Minari (HDF5) import. Dataset export comes
//! later.

pub mod minari;
pub mod trajectory;
