//! The integration tests, one binary (one link of MuJoCo, candle and HDF5): each module runs
//! the real `pairlab` binary or the real server, as a user would.

mod api_client;
mod branch_snapshots;
mod browser_label;
mod common;
mod data_files;
mod events;
mod exclusions;
mod hardening;
mod hostile_models;
mod hung_jobs;
mod job_limits;
mod jobs;
mod learn;
mod leases;
mod loops;
mod minari;
mod models;
mod objects;
mod parity;
mod pg;
mod postgres;
mod projects;
mod queue;
mod render;
mod revocation;
mod rollout_cli;
mod router;
mod s3;
mod sac;
mod segments;
mod server;
mod simulated_labelers;
mod upload_memory;
mod validation;
mod video;
