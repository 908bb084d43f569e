//! `dpo_search`: the paper's coarse-to-fine DPO search ([`crate::learn::search`]) on the stored
//! preferences; the best trial's policy is kept and evaluated against the base.

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::jobs::check::{checkpoint_dir, exists, gaussian};
use crate::jobs::ctx::{
    FinalEval, canonical, evaluate_against_base, preferences, save_checkpoint, stop,
};
use crate::jobs::limits::{MAX_BATCH, MAX_EPISODES, MAX_EPOCHS, Machine, range};
use crate::jobs::{Ctx, Job, JobEnd, JobError};
use crate::learn::dpo::{DpoConfig, DpoView};
use crate::learn::search::{SearchSpace, search};
use crate::project::dataset::Sources;

/// The paper's coarse-to-fine search ([`crate::learn::search`]): each trial a DPO run scored by
/// its kept epoch's return on the selection seeds; the best trial's policy is kept and
/// evaluated against the base.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct DpoSearch {
    pub base: String,
    pub labels: Sources,
    pub min_agreement: Option<f64>,
    /// Only this project's labels.
    pub project: Option<String>,
    #[serde(flatten)]
    pub space: SearchSpace,
    /// Each trial's DPO settings before the search sets its lr, beta and lambda ([`DPO`]):
    /// `epochs` (the paper's 10; every epoch, 0 included, is a candidate, so the search also
    /// chooses how long to train), `batch` and `max_grad_norm` as `train_dpo`'s,
    /// `eval_episodes` per epoch on the selection seeds, and `seed` (also the coarse draws').
    #[serde(flatten, with = "dpo_params")]
    pub dpo: DpoConfig,
    #[serde(flatten)]
    pub final_eval: FinalEval,
}

/// The `DpoConfig` fields a search takes; the rest are `DpoConfig`'s defaults.
pub const DPO: DpoView = DpoView {
    fields: &[
        ("variant", "variant"),
        ("epochs", "epochs"),
        ("loss", "loss"),
        ("length_norm", "length_norm"),
        ("batch", "batch"),
        ("max_grad_norm", "max_grad_norm"),
        ("eval_episodes", "eval_episodes"),
        ("seed", "seed"),
    ],
    defaults: DpoConfig::default,
};

crate::learn::dpo::dpo_view_serde!(dpo_params, DPO);

impl Default for DpoSearch {
    fn default() -> Self {
        DpoSearch {
            base: String::new(),
            labels: Sources::Human,
            min_agreement: None,
            project: None,
            space: SearchSpace::default(),
            dpo: (DPO.defaults)(),
            final_eval: FinalEval::default(),
        }
    }
}

impl Job for DpoSearch {
    const KIND: &'static str = "dpo_search";

    fn check(&self, _: &Machine) -> Result<(), JobError> {
        checkpoint_dir("base checkpoint", Path::new(&self.base))?;
        range("trials", self.space.trials, 1, 200)?;
        range("epochs", self.dpo.epochs, 1, MAX_EPOCHS)?;
        range("batch", self.dpo.batch, 1, MAX_BATCH)?;
        range("eval_episodes", self.dpo.eval_episodes, 0, MAX_EPISODES)?;
        range(
            "final_eval_episodes",
            self.final_eval.episodes,
            0,
            MAX_EPISODES,
        )?;
        exists("base checkpoint", &self.base)?;
        gaussian("base checkpoint", &self.base)?;
        self.dpo.validate()?;
        self.space.check().map_err(JobError::Refused)
    }

    fn run(&self, ctx: &Ctx) -> Result<(), JobEnd> {
        dpo_search(ctx, self)
    }
}

fn dpo_search(ctx: &Ctx, s: &DpoSearch) -> Result<(), JobEnd> {
    let pairs = preferences(
        ctx,
        s.labels,
        None,
        s.min_agreement,
        s.project.as_deref(),
        None,
    )?;
    let base = canonical(&s.base);
    let total = s.space.total();
    let epochs = s.dpo.epochs;
    let r = search(
        Path::new(&base),
        &pairs,
        &s.dpo,
        &s.space,
        |trial, e| {
            ctx.progress(
                0.85 * (trial as f64 + e.epoch as f64 / epochs as f64) / total as f64,
                &format!("trial {}/{total}, epoch {}", trial + 1, e.epoch),
            )
        },
        |t| {
            ctx.point("trial_score", t.index as f64 + 1.0, t.score);
            ctx.log(format!(
                "trial {}: lr {:.3e}, beta {:.3}, lambda {:.3}: score {:.3} (epoch {})",
                t.index + 1,
                t.trial.lr,
                t.trial.beta,
                t.trial.lambda,
                t.score,
                t.epoch
            ));
        },
    );
    let (best, policy) = stop(r, ctx.cancelled())?;
    let (lr, beta, lambda) = (best.trial.lr, best.trial.beta, best.trial.lambda);
    ctx.summary(
        "best",
        json!({"trial": best.index + 1, "lr": lr, "beta": beta, "lambda": lambda, "score": best.score}),
    );
    ctx.log(format!(
        "best: trial {} (lr {lr:.3e}, beta {beta:.3}), score {:.3}",
        best.index + 1,
        best.score
    ));
    let out = save_checkpoint(ctx, "checkpoint", |d| policy.save(d))?;
    ctx.artifact(
        "checkpoint",
        &out,
        Some(pairs[0].chosen.env_id.as_str()),
        &format!(
            "DPO {} search best: lr {lr:.3e}, beta {beta:.3} of {base}",
            s.dpo.variant
        ),
    )?;
    evaluate_against_base(
        ctx,
        &out,
        &base,
        &s.final_eval,
        &format!(
            "DPO {} search job {} (lr {lr:.2e}, beta {beta:.2})",
            s.dpo.variant, ctx.id
        ),
        best.epoch == 0,
    )
    .map(|_| ())
}
