//! Evaluating a policy: episodes in parallel (same numbers whatever the thread count), return
//! statistics with a 95% confidence interval.

use std::path::Path;

use crate::policy::Policy;
use crate::rollout::{PolicyChoice, RolloutConfig, RolloutError, rollout_with};

#[derive(Clone, Debug, serde::Serialize)]
pub struct EvalSummary {
    pub env_id: String,
    pub checkpoint: String,
    pub episodes: usize,
    pub seed: u64,
    pub deterministic: bool,
    pub temperature: f32,
    pub mean_return: f64,
    /// Sample standard deviation (n - 1).
    pub std_return: f64,
    /// Half-width of the 95% confidence interval of the mean (Student's t).
    pub ci95: f64,
    pub min_return: f64,
    pub max_return: f64,
    pub mean_length: f64,
    /// Share of episodes that ran to the time limit (Humanoid: the paper's success proxy).
    pub time_limit_share: f64,
}

/// Two-sided 97.5% quantile of Student's t with `df` degrees of freedom.
pub fn t975(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::NAN,
        1..=30 => T[df - 1],
        31..=60 => 2.000 + (2.042 - 2.000) * (60 - df) as f64 / 30.0,
        61..=120 => 1.980 + (2.000 - 1.980) * (120 - df) as f64 / 60.0,
        _ => 1.960,
    }
}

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
    })
}
