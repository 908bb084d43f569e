//! Durable jobs: what the admin page launches. A job is a row in the database
//! ([`crate::store::jobs`]); a worker ([`worker`]) claims it atomically, runs it (in a
//! supervised child process, never on the async runtime), reports progress, metrics and log
//! lines, heartbeats, and leaves a final state: succeeded, failed (with the error and its
//! causes) or cancelled. Files a job makes go to `<data>/jobs/<id>/` and are recorded as
//! artifacts once complete.
//!
//! This module is orchestration only: [`spec`] parses what is asked and `check` bounds it, [`ctx`] is what a running
//! job reports through, and one file per family runs it ([`pairs`], [`train`], [`active`]) by
//! calling into `learn`, `project`, `render` and `store`.

mod active;
mod check;
pub mod ctx;
pub mod eval_cache;
pub mod limits;
mod pairs;
pub mod spec;
mod train;
pub mod worker;

pub use ctx::{Ctx, JobEnd};
pub use spec::{JobSpec, defaults};

/// Runs `spec` to its end. Called on a blocking thread.
pub fn run(ctx: &Ctx, spec: &JobSpec) -> Result<(), JobEnd> {
    std::fs::create_dir_all(&ctx.dir)?;
    match spec {
        JobSpec::GeneratePairs(g) => pairs::generate_pairs(ctx, g),
        JobSpec::ImportMinari(m) => pairs::minari(ctx, m),
        JobSpec::RenderPairs(r) => pairs::render_pairs(ctx, r),
        JobSpec::TrainDpo(t) => train::dpo(ctx, t),
        JobSpec::DpoSearch(s) => train::dpo_search(ctx, s),
        JobSpec::TrainBc(b) => train::bc(ctx, b),
        JobSpec::TrainPpo(p) => train::ppo(ctx, p),
        JobSpec::TrainSac(t) => train::sac(ctx, t),
        JobSpec::Evaluate(e) => train::eval(ctx, e),
        JobSpec::ActiveLearning(a) => active::active_learning(ctx, a),
    }
}
