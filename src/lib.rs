//! pairlab: human preferences in, better robot policies out.
//!
//! See docs/architecture.md for the map. Data flows one way:
//! `sim` (environments) -> `rollout` (episodes) -> `data` (trajectory files) -> `ingest` ->
//! `store` (SQLite) -> `web` (labeling pages, API) -> `quality` / `data::export` -> `learn`.
//! `loops` drives rounds of that flow through `jobs`; `app` starts the server, the workers and
//! the loops' supervisor on top of them all.

pub mod app;
pub mod data;
pub mod jobs;
pub mod learn;
pub mod loops;
pub mod names;
pub mod policy;
pub mod project;
pub mod render;
pub mod rollout;
pub mod sim;
pub mod store;
pub mod web;
