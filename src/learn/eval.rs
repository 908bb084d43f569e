//! Evaluating a policy: episodes in parallel (same numbers whatever the thread count), return
//! statistics with a 95% confidence interval, the return of every episode (episode `i` resets
//! with seed `seed + i`), and the paired comparison of two policies on the same seeds, which is
//! what can see a small effect: the difference of two policies' returns on one start state has
//! far less spread than either return. The record and the statistics live in
//! [`crate::data::evaluation`] (re-exported here), so the store can use them without importing
//! `learn`.

use std::path::Path;

pub use crate::data::evaluation::{EvalSummary, Paired, paired, paired_returns, t975};
use crate::policy::Policy;
use crate::rollout::{PolicyChoice, RolloutConfig, RolloutError, rollout_with};

pub fn evaluate(
    checkpoint: &Path,
    episodes: usize,
    seed: u64,
    deterministic: bool,
    temperature: f32,
    threads: Option<usize>,
) -> Result<EvalSummary, RolloutError> {
    let net = Policy::load(checkpoint)?;
    evaluate_net(
        &net,
        checkpoint,
        episodes,
        seed,
        deterministic,
        temperature,
        threads,
    )
}

/// [`evaluate`] for a network in memory; `name` is what the summary calls it.
pub fn evaluate_net(
    net: &Policy,
    name: &Path,
    episodes: usize,
    seed: u64,
    deterministic: bool,
    temperature: f32,
    threads: Option<usize>,
) -> Result<EvalSummary, RolloutError> {
    let checkpoint = name;
    let config = RolloutConfig {
        spec: net.spec(),
        policy: PolicyChoice::Checkpoint(checkpoint.to_path_buf()),
        episodes,
        seed,
        threads,
        temperature,
        deterministic,
        group: 1,
        branch: None,
    };
    let mut returns = Vec::with_capacity(episodes);
    let mut lengths = 0usize;
    let mut at_limit = 0usize;
    rollout_with(&config, Some(net), |t| {
        returns.push(t.episode_return());
        lengths += t.len();
        at_limit += t.truncated as usize;
        Ok(())
    })?;
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let var = if returns.len() > 1 {
        returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    let std = var.sqrt();
    Ok(EvalSummary {
        env_id: config.spec.id.to_string(),
        checkpoint: checkpoint.display().to_string(),
        episodes: returns.len(),
        seed,
        deterministic,
        temperature,
        mean_return: mean,
        std_return: std,
        ci95: if returns.len() > 1 {
            t975(returns.len() - 1) * std / n.sqrt()
        } else {
            f64::NAN
        },
        min_return: returns.iter().copied().fold(f64::INFINITY, f64::min),
        max_return: returns.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        mean_length: lengths as f64 / n,
        time_limit_share: at_limit as f64 / n,
        returns,
    })
}
