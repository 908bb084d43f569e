//! `train_ppo`: PPO from scratch on an env with a reward ([`crate::learn::ppo`]).

use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::jobs::ctx::{save_checkpoint, stop};
use crate::jobs::limits::{self, Estimate, MAX_EPISODES, MAX_STEPS, Machine, range};
use crate::jobs::{Ctx, Job, JobEnd, JobError};
use crate::learn::ppo::{PpoConfig, train_ppo};
use crate::sim::{EnvId, EnvSpec};

/// PPO from scratch; every `PpoConfig` field is a parameter.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainPpo {
    pub env: EnvId,
    #[serde(flatten)]
    pub ppo: PpoConfig,
    /// Deterministic evaluation episodes at the end.
    pub eval_episodes: usize,
}

impl Default for TrainPpo {
    fn default() -> Self {
        TrainPpo {
            env: EnvId::PusherV5,
            ppo: PpoConfig::default(),
            eval_episodes: 20,
        }
    }
}

impl Job for TrainPpo {
    const KIND: &'static str = "train_ppo";

    /// Training from scratch needs an env's reward: a registered model has none.
    fn admit(&self) -> Result<(), JobError> {
        self.env
            .native("PPO")
            .map(|_| ())
            .map_err(|e| JobError::NotAJob(e.to_string()))
    }

    fn check(&self, m: &Machine) -> Result<(), JobError> {
        let p = self;
        range("steps", p.ppo.steps, 1, MAX_STEPS)?;
        range("n_envs", p.ppo.n_envs, 1, 4_096)?;
        range("eval_episodes", p.eval_episodes, 0, MAX_EPISODES)?;
        if let Ok(e) = EnvSpec::new(p.env).build() {
            Estimate::ppo(p.ppo.n_envs, e.obs_dim(), e.action_space().dim())
                .fits(&format!("train_ppo with {} envs", p.ppo.n_envs), m)?;
            let (obs, act) = (e.obs_dim(), e.action_space().dim());
            limits::ppo_networks(&p.ppo.hidden, obs, act, p.ppo.batch, m)
        } else {
            limits::ppo_networks(&p.ppo.hidden, 1, 1, p.ppo.batch, m)
        }
    }

    fn run(&self, ctx: &Ctx) -> Result<(), JobEnd> {
        ppo(ctx, self)
    }
}

fn ppo(ctx: &Ctx, p: &TrainPpo) -> Result<(), JobEnd> {
    let (env, steps) = (p.env, p.ppo.steps);
    ctx.log(format!("PPO on {env} for {steps} steps"));
    let r = train_ppo(EnvSpec::new(env), &p.ppo, |u| {
        if let Some(r) = u.mean_episode_return {
            ctx.point("episode_return", u.steps as f64, r);
        }
        ctx.progress(u.steps as f64 / steps as f64, &format!("{} steps", u.steps))
    });
    let result = stop(r, ctx.cancelled())?;
    let returns = result.evaluate(p.eval_episodes, 0)?;
    let mean = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
    ctx.summary("eval_return", json!(mean));
    ctx.log(format!(
        "deterministic evaluation over {} episodes: {mean:.3}",
        p.eval_episodes
    ));
    let policy = &result.policy;
    let out = save_checkpoint(ctx, "checkpoint", |d| policy.save(d))?;
    ctx.artifact(
        "checkpoint",
        &out,
        Some(env.as_str()),
        &format!(
            "PPO actor ({}), {steps} steps, seed {}",
            policy.config().arch,
            p.ppo.seed
        ),
    )?;
    ctx.log(format!("checkpoint {}", out.display()));
    Ok(())
}
