//! Durable jobs: what the admin page launches. A job is a row in the database
//! ([`crate::store::jobs`]); a worker ([`worker`]) claims it atomically, runs it (in a
//! supervised child process, never on the async runtime), reports progress, metrics and log
//! lines, heartbeats, and leaves a final state: succeeded, failed (with the error and its
//! causes) or cancelled. Files a job makes go to `<data>/jobs/<id>/` and are recorded as
//! artifacts once complete.
//!
//! This module is orchestration only. Each kind is one file under [`kinds`]: its parameters,
//! its check and its runner, top to bottom, behind the [`Job`] trait, calling into `learn`,
//! `project`, `render` and `store`; [`JobSpec`] is the enum of them, its dispatch written once
//! by the list in `kinds/mod.rs`. [`spec`] parses what is asked and keeps the stored form,
//! `check` and [`limits`] hold the checks the kinds share, [`ctx`] is what a running job
//! reports through.
//!
//! A new kind: a file under `kinds/` with its parameters (`Serialize`, `Deserialize`,
//! `Default`) and `impl Job`, and one line in the list in `kinds/mod.rs`.

mod check;
pub mod ctx;
mod error;
pub mod eval_cache;
pub mod kinds;
pub mod limits;
pub mod spec;
pub mod worker;

pub use ctx::{Ctx, JobEnd};
pub use error::JobError;
pub use kinds::JobSpec;
pub use spec::defaults;

/// One kind of job: its parameters are the implementing type.
pub trait Job: Clone + std::fmt::Debug + Default + serde::Serialize {
    /// The kind's name, `{"kind": KIND, ...}` in the API and the job row: serde's snake_case
    /// spelling of its [`JobSpec`] variant (a test holds the two equal).
    const KIND: &'static str;

    /// What parsing refuses beyond the parameters' types (a `NotAJob`).
    fn admit(&self) -> Result<(), JobError> {
        Ok(())
    }

    /// Checked before queueing and again before running, in this order: the inputs that exist
    /// are regular files (the other checks read some of them), every count in its range and
    /// the memory and disk planned against what `m` has free ([`limits`]), then the settings
    /// that could only fail later and the files that must exist.
    fn check(&self, m: &limits::Machine) -> Result<(), JobError>;

    /// Runs the job to its end, on a blocking thread, writing under `ctx.dir`.
    fn run(&self, ctx: &Ctx) -> Result<(), JobEnd>;
}

/// Runs `spec` to its end. Called on a blocking thread.
pub fn run(ctx: &Ctx, spec: &JobSpec) -> Result<(), JobEnd> {
    std::fs::create_dir_all(&ctx.dir)?;
    spec.run(ctx)
}
