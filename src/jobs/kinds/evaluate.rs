//! `evaluate`: a checkpoint's deterministic return, a results-table row.

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::jobs::check::{checkpoint_dir, exists};
use crate::jobs::ctx::canonical;
use crate::jobs::limits::{MAX_EPISODES, Machine, range};
use crate::jobs::{Ctx, Job, JobEnd, JobError};
use crate::learn::eval::EvalConfig;

/// A checkpoint's deterministic return over `episodes` seeds `seed..`, a results-table row.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct Evaluate {
    pub checkpoint: String,
    pub episodes: usize,
    pub seed: u64,
    /// The policy it was fine-tuned from (its change is shown against it).
    pub base: Option<String>,
    /// The row's name (default: the checkpoint's path).
    pub name: Option<String>,
}

impl Default for Evaluate {
    fn default() -> Self {
        Evaluate {
            checkpoint: String::new(),
            episodes: 100,
            seed: 0,
            base: None,
            name: None,
        }
    }
}

impl Job for Evaluate {
    const KIND: &'static str = "evaluate";

    fn check(&self, _: &Machine) -> Result<(), JobError> {
        checkpoint_dir("checkpoint", Path::new(&self.checkpoint))?;
        if let Some(b) = &self.base {
            checkpoint_dir("base checkpoint", Path::new(b))?;
        }
        range("episodes", self.episodes, 2, MAX_EPISODES)?;
        exists("checkpoint", &self.checkpoint)
    }

    fn run(&self, ctx: &Ctx) -> Result<(), JobEnd> {
        eval(ctx, self)
    }
}

fn eval(ctx: &Ctx, e: &Evaluate) -> Result<(), JobEnd> {
    let _ = ctx.progress(0.0, "evaluate");
    let checkpoint = canonical(&e.checkpoint);
    let s = ctx.evaluate(
        Path::new(&checkpoint),
        &EvalConfig::greedy(e.episodes, e.seed),
    )?;
    let base = e.base.as_deref().map(canonical);
    ctx.evaluation(
        e.name.as_deref().unwrap_or(&checkpoint),
        base.as_deref(),
        &s,
    )?;
    ctx.summary("mean_return", json!(s.mean_return));
    ctx.summary("ci95", json!(s.ci95));
    ctx.log(format!(
        "{}: {:.3} ± {:.3} over {} episodes",
        checkpoint, s.mean_return, s.ci95, e.episodes
    ));
    Ok(())
}
