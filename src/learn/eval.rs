//! Evaluating a policy: episodes in parallel (same numbers whatever the thread count), return
//! statistics with a 95% confidence interval, the return of every episode (episode `i` resets
//! with seed `seed + i`), and the paired comparison of two policies on the same seeds, which is
//! what can see a small effect: the difference of two policies' returns on one start state has
//! far less spread than either return. The record and the statistics live in
//! [`crate::data::evaluation`] (re-exported here), so the store can use them without importing
//! `learn`.

use std::path::Path;

pub use crate::data::evaluation::{EvalSummary, Paired, paired, paired_returns, t975};
use crate::policy::{AnyPolicy, PolicyRef};
use crate::rollout::{PolicyChoice, RolloutConfig, RolloutError, rollout_with};

/// How a policy is evaluated: `episodes` episodes reset with seeds `seed..`, acting with its
/// mean (deterministic, the default; a categorical policy's most likely action) or sampling at
/// `temperature` (a categorical policy: from `softmax(logits / temperature)`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, clap::Args)]
#[serde(default)]
pub struct EvalConfig {
    #[arg(long, default_value_t = EvalConfig::default().episodes)]
    pub episodes: usize,
    /// Episode i resets with seed + i.
    #[arg(long, default_value_t = EvalConfig::default().seed)]
    pub seed: u64,
    /// Act with the mean (default); `--sampled` draws actions at `--temperature`.
    #[arg(long = "sampled", action = clap::ArgAction::SetFalse)]
    pub deterministic: bool,
    #[arg(long, default_value_t = EvalConfig::default().temperature)]
    pub temperature: f32,
    /// Rollout threads (default: all cores); the result does not depend on it.
    #[arg(long)]
    #[serde(skip)]
    pub threads: Option<usize>,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            episodes: 20,
            seed: 0,
            deterministic: true,
            temperature: 1.0,
            threads: None,
        }
    }
}

impl EvalConfig {
    /// The deterministic evaluation every results-table row uses.
    pub fn greedy(episodes: usize, seed: u64) -> EvalConfig {
        EvalConfig {
            episodes,
            seed,
            ..EvalConfig::default()
        }
    }
}

/// Evaluates the checkpoint in directory `checkpoint`, of any architecture.
pub fn evaluate(checkpoint: &Path, c: &EvalConfig) -> Result<EvalSummary, RolloutError> {
    let net = AnyPolicy::load(checkpoint)?;
    evaluate_net(&net, checkpoint, c)
}

/// [`evaluate`] for a network in memory; `name` is what the summary calls it.
pub fn evaluate_net<'a>(
    net: impl Into<PolicyRef<'a>>,
    name: &Path,
    c: &EvalConfig,
) -> Result<EvalSummary, RolloutError> {
    let net = net.into();
    let EvalConfig {
        episodes,
        seed,
        deterministic,
        temperature,
        threads,
    } = c.clone();
    let checkpoint = name;
    // A registered model has no reward to evaluate with.
    net.spec().id.native("evaluation")?;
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
        branch_before_end: None,
    };
    let mut returns = Vec::with_capacity(episodes);
    let mut lengths = 0usize;
    let mut at_limit = 0usize;
    rollout_with(&config, Some(net), |t| {
        returns.push(
            t.episode_return()
                .expect("a native env's trajectories have rewards (checked above)"),
        );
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
