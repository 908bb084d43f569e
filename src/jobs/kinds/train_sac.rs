//! `train_sac`: SAC into a named run under `<data>/runs/`, resumed by the next job with the same
//! run ([`crate::learn::sac`]).

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::jobs::ctx::stop;
use crate::jobs::limits::{self, Estimate, MAX_BATCH, MAX_EPISODES, MAX_STEPS, Machine, range};
use crate::jobs::{Ctx, Job, JobEnd, JobError};
use crate::learn::eval::{EvalConfig, evaluate};
use crate::learn::sac::{SacConfig, resume_dir, train_sac};
use crate::sim::{EnvId, EnvSpec};

/// SAC from scratch into a named run, `<data>/runs/<run>/`: the deterministic actor as a
/// checkpoint, `metrics.json`, and the resume state in `resume/`. A run that exists is resumed
/// where its last checkpoint left it (bit for bit as if never stopped), so a cancelled, failed
/// or killed job loses at most `checkpoint_every` steps and the next job with the same `run`
/// goes on; the settings that shape the run must then be the same. Every `SacConfig` field is a
/// parameter (`total_steps`: how far the run goes).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainSac {
    pub env: EnvId,
    /// The run's name: letters, digits, `-` and `_`.
    pub run: String,
    #[serde(flatten)]
    pub sac: SacConfig,
    /// Deterministic evaluation episodes at the end (seeds 1,000,000..), a results-table row.
    pub eval_episodes: usize,
}

impl Default for TrainSac {
    fn default() -> Self {
        TrainSac {
            env: EnvId::HumanoidV5,
            run: String::new(),
            sac: SacConfig::default(),
            eval_episodes: 10,
        }
    }
}

impl Job for TrainSac {
    const KIND: &'static str = "train_sac";

    /// Training from scratch needs an env's reward: a registered model has none.
    fn admit(&self) -> Result<(), JobError> {
        self.env
            .native("SAC")
            .map(|_| ())
            .map_err(|e| JobError::NotAJob(e.to_string()))
    }

    fn check(&self, m: &Machine) -> Result<(), JobError> {
        let t = self;
        range("total_steps", t.sac.total_steps, 1, MAX_STEPS)?;
        range("buffer_size", t.sac.buffer_size, 1, MAX_STEPS)?;
        range("batch", t.sac.batch, 1, MAX_BATCH)?;
        range("utd", t.sac.utd, 1, 64)?;
        range("log_every", t.sac.log_every, 1, MAX_STEPS)?;
        range("eval_episodes", t.eval_episodes, 0, MAX_EPISODES)?;
        if let Ok(e) = EnvSpec::new(t.env).build() {
            Estimate::sac(
                t.sac.buffer_size.min(t.sac.total_steps),
                e.obs_dim(),
                e.action_space().dim(),
            )
            .fits(
                &format!("train_sac with a {}-transition buffer", t.sac.buffer_size),
                m,
            )?;
            let (obs, act) = (e.obs_dim(), e.action_space().dim());
            limits::sac_networks(&t.sac.hidden, obs, act, t.sac.batch, m)?;
        } else {
            limits::sac_networks(&t.sac.hidden, 1, 1, t.sac.batch, m)?;
        }
        let ok = !t.run.is_empty()
            && t.run.len() <= 64
            && t.run
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if !ok {
            return Err(JobError::refused(format!(
                "run must be 1 to 64 letters, digits, '-' or '_', got {:?}",
                t.run
            )));
        }
        if let Ok(e) = EnvSpec::new(t.env).build()
            && !matches!(e.action_space(), crate::sim::ActionSpace::Box { .. })
        {
            return Err(JobError::refused(format!(
                "SAC needs Box actions; {} has discrete ones",
                t.env
            )));
        }
        Ok(())
    }

    fn run(&self, ctx: &Ctx) -> Result<(), JobEnd> {
        sac(ctx, self)
    }
}

fn sac(ctx: &Ctx, t: &TrainSac) -> Result<(), JobEnd> {
    let runs = ctx.objects.root().join("runs");
    std::fs::create_dir_all(&runs)?;
    let out = runs.join(&t.run);
    // One job at a time per run: the lock goes with the process, however it ends.
    let _lock = lock_run(&runs.join(format!("{}.lock", t.run)))
        .map_err(|e| JobEnd::failed(format!("run {:?}: {e}", t.run)))?;
    let resume = resume_dir(&out).is_some();
    let steps = t.sac.total_steps;
    ctx.log(if resume {
        format!(
            "SAC on {}: resuming run {} ({})",
            t.env,
            t.run,
            out.display()
        )
    } else {
        format!("SAC on {}: new run {} ({})", t.env, t.run, out.display())
    });
    let r = train_sac(EnvSpec::new(t.env), &t.sac, &out, resume, |l| {
        if let Some(r) = l.mean_episode_return {
            ctx.point("episode_return", l.steps as f64, r);
        }
        if let Some(q) = l.q_loss {
            ctx.point("q_loss", l.steps as f64, q);
        }
        ctx.progress(
            0.95 * l.steps as f64 / steps as f64,
            &format!("{} steps ({:.0}/s)", l.steps, l.steps_per_second),
        )
    });
    let result = stop(r, ctx.cancelled())?;
    ctx.summary("steps", json!(result.steps));
    ctx.summary("resumed_from", json!(result.resumed_from));
    if let Some(r) = &result.rebuilt {
        ctx.summary("rebuilt", json!(r));
    }
    ctx.artifact(
        "checkpoint",
        &out,
        Some(t.env.as_str()),
        &format!("SAC actor, run {}, {} steps", t.run, result.steps),
    )?;
    if t.eval_episodes >= 2 {
        if ctx.progress(0.95, "evaluate").is_break() {
            return Err(JobEnd::Cancelled);
        }
        let e = evaluate(&out, &EvalConfig::greedy(t.eval_episodes, 1_000_000))?;
        ctx.evaluation(
            &format!("SAC run {} at {} steps", t.run, result.steps),
            None,
            &e,
        )?;
        ctx.summary("eval_return", json!(e.mean_return));
        ctx.log(format!(
            "evaluation over {} episodes (seeds 1000000..): {:.3} ± {:.3}, mean length {:.1}",
            e.episodes, e.mean_return, e.ci95, e.mean_length
        ));
    }
    Ok(())
}

/// An exclusive `flock` on `path`, held while the returned file is open.
fn lock_run(path: &Path) -> Result<std::fs::File, String> {
    use std::os::fd::AsRawFd;
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(path)
        .map_err(|e| format!("cannot open {}: {e}", path.display()))?;
    // SAFETY: a valid open descriptor; flock only takes an advisory lock on it.
    let r = unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if r != 0 {
        return Err("another job is training this run now".into());
    }
    Ok(f)
}
