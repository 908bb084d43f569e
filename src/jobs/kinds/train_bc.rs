//! `train_bc`: behaviour cloning on a trajectory file on the server ([`crate::learn::bc`]).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::jobs::check::{exists, regular_file};
use crate::jobs::ctx::{save_checkpoint, stop};
use crate::jobs::limits::{self, MAX_BATCH, MAX_EPOCHS, Machine, range};
use crate::jobs::{Ctx, Job, JobEnd, JobError};
use crate::learn::bc::{BcConfig, train_bc};

/// Behaviour cloning; every `BcConfig` field is a parameter.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainBc {
    /// A pairlab trajectory file on the server.
    pub data: String,
    #[serde(flatten)]
    pub bc: BcConfig,
}

impl Job for TrainBc {
    const KIND: &'static str = "train_bc";

    fn check(&self, m: &Machine) -> Result<(), JobError> {
        regular_file("demonstrations", Path::new(&self.data))?;
        range("epochs", self.bc.epochs, 1, MAX_EPOCHS)?;
        range("batch", self.bc.batch, 1, MAX_BATCH)?;
        limits::bc_network(&self.bc, m)?;
        exists("demonstrations", &self.data)
    }

    fn run(&self, ctx: &Ctx) -> Result<(), JobEnd> {
        bc(ctx, self)
    }
}

fn bc(ctx: &Ctx, b: &TrainBc) -> Result<(), JobEnd> {
    let demos = crate::data::trajectory::read_file(Path::new(&b.data))?;
    // The entry check of a job's data (values the network can use, a known env).
    for (i, t) in demos.iter().enumerate() {
        t.admit()
            .map_err(|e| JobEnd::Failed(format!("{}: trajectory {i}: {e}", b.data)))?;
    }
    let config = &b.bc;
    ctx.log(format!(
        "behaviour cloning on {} demonstrations from {}",
        demos.len(),
        b.data
    ));
    let r = train_bc(&demos, config, |e| {
        ctx.point("train_nll", e.epoch as f64, e.train_nll);
        if let Some(v) = e.val_nll {
            ctx.point("val_nll", e.epoch as f64, v);
        }
        ctx.progress(
            e.epoch as f64 / config.epochs as f64,
            &format!("epoch {}/{}", e.epoch, config.epochs),
        )
    });
    let (policy, _) = stop(r, ctx.cancelled())?;
    let out = save_checkpoint(ctx, "checkpoint", |d| policy.save(d))?;
    let env = demos.first().map(|t| t.env_id.to_string());
    ctx.artifact(
        "checkpoint",
        &out,
        env.as_deref(),
        &format!("BC ({}) on {}", config.arch, b.data),
    )?;
    ctx.log(format!("checkpoint {}", out.display()));
    Ok(())
}
