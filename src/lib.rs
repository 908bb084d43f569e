//! pairlab: human preferences in, better robot policies out.
//!
//! See docs/architecture.md for the map. Data flows one way:
//! `sim` (environments) -> `rollout` (episodes) -> `data` (trajectory files).

pub mod data;
pub mod learn;
pub mod policy;
pub mod render;
pub mod rollout;
pub mod sim;
