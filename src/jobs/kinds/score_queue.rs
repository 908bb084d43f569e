//! `score_queue`: orders a project's labeling queue by what a policy would learn most from
//! (`project::queue`; the CLI's `pairs score`). The loop runs it after each promoted round.

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::jobs::check::{checkpoint_dir, exists};
use crate::jobs::ctx::canonical;
use crate::jobs::limits::Machine;
use crate::jobs::{Ctx, Job, JobEnd, JobError};
use crate::learn::select::Strategy;
use crate::store::projects;

/// Ranks every pair of `project` that still wants labels by `strategy` (with `policy` for
/// `uncertainty`) and writes the ranks as the queue's priorities.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScoreQueue {
    /// The project whose queue is ordered.
    pub project: String,
    pub strategy: Strategy,
    /// The policy checkpoint `uncertainty` asks (the project's current policy).
    pub policy: Option<String>,
    /// Seed of the `random` order.
    pub seed: u64,
}

impl Default for ScoreQueue {
    fn default() -> Self {
        ScoreQueue {
            project: projects::DEFAULT.to_string(),
            strategy: Strategy::Uncertainty,
            policy: None,
            seed: 0,
        }
    }
}

impl Job for ScoreQueue {
    const KIND: &'static str = "score_queue";

    fn check(&self, _: &Machine) -> Result<(), JobError> {
        if let Some(p) = &self.policy {
            checkpoint_dir("policy", Path::new(p))?;
        }
        if self.project.trim().is_empty() {
            return Err(JobError::refused("project is required"));
        }
        match (&self.strategy, &self.policy) {
            (Strategy::Uncertainty, None) => Err(JobError::refused(
                "the uncertainty strategy needs a policy (the checkpoint to score with)",
            )),
            (_, Some(p)) => exists("policy", p),
            _ => Ok(()),
        }
    }

    fn run(&self, ctx: &Ctx) -> Result<(), JobEnd> {
        let _ = ctx.progress(0.0, "score the queue");
        let project = ctx.db(projects::named(&ctx.store.read, &self.project))?;
        let policy = self.policy.as_deref().map(canonical);
        let s = ctx.db(crate::project::queue::score(
            &ctx.store,
            &ctx.objects,
            project.id,
            self.strategy,
            policy.as_deref().map(Path::new),
            self.seed,
        ))?;
        ctx.summary("pairs", json!(s.pairs));
        ctx.log(format!(
            "scored {} pairs of project {} by {}",
            s.pairs, project.name, s.strategy
        ));
        Ok(())
    }
}
