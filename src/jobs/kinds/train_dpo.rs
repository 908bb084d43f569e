//! `train_dpo`: DPO from a base on the stored preferences ([`crate::learn::dpo`]), the result
//! evaluated against its base on the same seeds.

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::jobs::check::{checkpoint_dir, exists, gaussian};
use crate::jobs::ctx::{
    FinalEval, canonical, evaluate_against_base, pair_also, preferences, save_checkpoint, stop,
};
use crate::jobs::limits::{MAX_BATCH, MAX_EPISODES, MAX_EPOCHS, Machine, range};
use crate::jobs::{Ctx, Job, JobEnd, JobError};
use crate::learn::dpo::{DpoConfig, Resumable, train_dpo_resumable};
use crate::project::dataset::Sources;

/// DPO on the stored preferences; every `DpoConfig` field is a parameter.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainDpo {
    /// The base checkpoint on the server (also the frozen reference).
    pub base: String,
    #[serde(flatten)]
    pub dpo: DpoConfig,
    /// Which labels: human, synthetic or both.
    pub labels: Sources,
    /// Only pairs whose labels agree at least this much.
    pub min_agreement: Option<f64>,
    /// Only this labeler's labels.
    pub labeler: Option<String>,
    /// Only this project's labels; absent: every project's (which must then be of one env).
    pub project: Option<String>,
    /// Only labels with ids at most this (a loop round trains on exactly the labels up to
    /// its mark, whatever arrives while the job waits).
    pub labels_upto: Option<i64>,
    /// Another checkpoint the result is also paired against on the final evaluation's seeds
    /// (a loop's base, while the DPO starts from a later round's policy).
    pub also_against: Option<String>,
    #[serde(flatten)]
    pub final_eval: FinalEval,
}

impl Job for TrainDpo {
    const KIND: &'static str = "train_dpo";

    fn check(&self, _: &Machine) -> Result<(), JobError> {
        checkpoint_dir("base checkpoint", Path::new(&self.base))?;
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
        if let Some(o) = &self.also_against {
            checkpoint_dir("also_against", Path::new(o))?;
            exists("also_against", o)?;
        }
        self.dpo.validate()?;
        if let Some(a) = self.min_agreement
            && !(0.0..=1.0).contains(&a)
        {
            return Err(JobError::refused(format!(
                "min_agreement must be in [0, 1], got {a}"
            )));
        }
        Ok(())
    }

    fn run(&self, ctx: &Ctx) -> Result<(), JobEnd> {
        dpo(ctx, self)
    }
}

fn dpo(ctx: &Ctx, t: &TrainDpo) -> Result<(), JobEnd> {
    let pairs = preferences(
        ctx,
        t.labels,
        t.labeler.clone(),
        t.min_agreement,
        t.project.as_deref(),
        t.labels_upto,
    )?;
    // A registered model has no reward to evaluate with: the last epoch is kept, and the job
    // says that it was not evaluated.
    let model = pairs[0].chosen.env_id.model();
    let no_eval = crate::learn::dpo::DpoConfig {
        eval_episodes: 0,
        ..t.dpo.clone()
    };
    let config = if let Some(m) = model {
        ctx.log(format!(
            "{} is a registered model without a reward: no evaluation, the last epoch is kept",
            m.as_str()
        ));
        &no_eval
    } else {
        &t.dpo
    };
    let base = canonical(&t.base);
    // The state after each epoch goes to the object store; an attempt after a worker that
    // stopped goes on from the last one (the same pairs: `labels_upto` pins them; otherwise
    // labels that arrived since make it another run, which starts over).
    let from = if ctx.attempt > 1 {
        ctx.resume_state()
    } else {
        None
    };
    if ctx.attempt > 1 && from.is_none() {
        ctx.log(format!(
            "attempt {} of {}: no saved state, starting from the first epoch",
            ctx.attempt, ctx.max_attempts
        ));
    }
    let mut save = |b: &[u8]| {
        ctx.save_resume(b).map_err(|e| match e {
            JobEnd::Cancelled => "this attempt no longer holds the job".to_string(),
            JobEnd::Failed(m) => m,
        })
    };
    let mut note = |n: String| {
        ctx.log(format!(
            "attempt {} of {}: {n}",
            ctx.attempt, ctx.max_attempts
        ))
    };
    let resumable = Resumable {
        from,
        save: &mut save,
        note: &mut note,
    };
    let r = train_dpo_resumable(Path::new(&base), &pairs, config, None, resumable, |e| {
        let x = e.epoch as f64;
        ctx.point("train_loss", x, e.train_loss);
        if let Some(v) = e.val_loss {
            ctx.point("val_loss", x, v);
        }
        if let Some(v) = e.val_accuracy {
            ctx.point("val_accuracy", x, v);
        }
        if let Some(ev) = &e.eval {
            ctx.point("eval_return", x, ev.mean_return);
        }
        ctx.log(format!(
            "epoch {}: train loss {:.4}, val loss {}, eval return {}",
            e.epoch,
            e.train_loss,
            e.val_loss.map_or("-".into(), |v| format!("{v:.4}")),
            e.eval
                .as_ref()
                .map_or("-".into(), |v| format!("{:.3}", v.mean_return))
        ));
        ctx.progress(
            0.8 * x / config.epochs as f64,
            &format!("epoch {}/{}", e.epoch, config.epochs),
        )
    });
    let (policy, _history, best) = stop(r, ctx.cancelled())?;
    let out = save_checkpoint(ctx, "checkpoint", |d| policy.save(d))?;
    ctx.summary("best_epoch", json!(best));
    ctx.artifact(
        "checkpoint",
        &out,
        Some(pairs[0].chosen.env_id.as_str()),
        &format!(
            "DPO {} (beta {}, lr {}) of {base}, best epoch {best}",
            config.variant, config.beta, config.lr
        ),
    )?;
    ctx.log(format!("checkpoint {} (best epoch {best})", out.display()));
    if model.is_some() {
        return Ok(());
    }
    let tuned = evaluate_against_base(
        ctx,
        &out,
        &base,
        &t.final_eval,
        &format!("DPO {} job {}", config.variant, ctx.id),
        best == 0,
    )?;
    if let (Some(tuned), Some(other)) = (tuned, &t.also_against)
        && canonical(other) != base
    {
        pair_also(ctx, &tuned, other, &t.final_eval)?;
    }
    Ok(())
}
