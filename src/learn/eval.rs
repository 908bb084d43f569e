//! Evaluating a policy: episodes in parallel (same numbers whatever the thread count), return
//! statistics with a 95% confidence interval, the return of every episode (episode `i` resets
//! with seed `seed + i`), and the paired comparison of two policies on the same seeds, which is
//! what can see a small effect: the difference of two policies' returns on one start state has
//! far less spread than either return.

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
    /// Every episode's return, in episode order: `returns[i]` is the episode reset with seed
    /// `seed + i`.
    #[serde(default)]
    pub returns: Vec<f64>,
}

/// Policy A against policy B on the same seeds: statistics of the per-episode differences
/// `return_A(seed) - return_B(seed)`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Paired {
    pub episodes: usize,
    pub mean_diff: f64,
    /// Half-width of the 95% confidence interval of `mean_diff` (Student's t on the n
    /// differences).
    pub ci95: f64,
    /// Share of episodes where A did better; ties count a half.
    pub win_rate: f64,
    /// `mean_diff` relative to B's mean return magnitude, in percent (the paper's "+4.5%").
    pub change_pct: f64,
}

impl Paired {
    /// Whether the 95% interval excludes zero (the effect is larger than its noise).
    pub fn significant(&self) -> bool {
        self.mean_diff.abs() > self.ci95
    }
}

/// Compares `a` with `b` episode by episode. Both must come from the same seeds, episode count
/// and mode, or the comparison means nothing: that is checked.
pub fn paired(a: &EvalSummary, b: &EvalSummary) -> Result<Paired, String> {
    if a.seed != b.seed || a.returns.len() != b.returns.len() || a.env_id != b.env_id {
        return Err(format!(
            "a paired comparison needs the same env, seeds and episodes: {} from seed {} ({} episodes) vs {} from seed {} ({} episodes)",
            a.env_id,
            a.seed,
            a.returns.len(),
            b.env_id,
            b.seed,
            b.returns.len()
        ));
    }
    paired_returns(&a.returns, &b.returns, b.mean_return)
}

/// [`paired`] on two lists of returns, episode `i` of each from the same seed.
pub fn paired_returns(a: &[f64], b: &[f64], b_mean: f64) -> Result<Paired, String> {
    if a.len() != b.len() || a.len() < 2 {
        return Err(format!(
            "a paired comparison needs two equally long lists of at least 2 returns, got {} and {}",
            a.len(),
            b.len()
        ));
    }
    let n = a.len() as f64;
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    let mean = d.iter().sum::<f64>() / n;
    let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    let wins = d
        .iter()
        .map(|&x| {
            if x > 0.0 {
                1.0
            } else if x == 0.0 {
                0.5
            } else {
                0.0
            }
        })
        .sum::<f64>();
    Ok(Paired {
        episodes: a.len(),
        mean_diff: mean,
        ci95: t975(a.len() - 1) * (var / n).sqrt(),
        win_rate: wins / n,
        change_pct: if b_mean != 0.0 {
            100.0 * mean / b_mean.abs()
        } else {
            f64::NAN
        },
    })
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

/// How a policy is evaluated: `episodes` episodes reset with seeds `seed..`, acting with its
/// mean (deterministic, the default) or sampling at `temperature`.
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

pub fn evaluate(checkpoint: &Path, c: &EvalConfig) -> Result<EvalSummary, RolloutError> {
    let net = Policy::load(checkpoint)?;
    evaluate_net(&net, checkpoint, c)
}

/// [`evaluate`] for a network in memory; `name` is what the summary calls it.
pub fn evaluate_net(
    net: &Policy,
    name: &Path,
    c: &EvalConfig,
) -> Result<EvalSummary, RolloutError> {
    let EvalConfig {
        episodes,
        seed,
        deterministic,
        temperature,
        threads,
    } = c.clone();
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paired_differences_by_hand() {
        // d = [1, 2, 3, -1]: mean 1.25, sample var 2.9167, se 0.8539, t(3) = 3.182.
        let a = [1.0, 4.0, 6.0, 0.0];
        let b = [0.0, 2.0, 3.0, 1.0];
        let p = paired_returns(&a, &b, -10.0).unwrap();
        assert_eq!(p.episodes, 4);
        assert!((p.mean_diff - 1.25).abs() < 1e-12);
        assert!((p.ci95 - 3.182 * (2.916_666_666_666_667f64 / 4.0).sqrt()).abs() < 1e-9);
        assert!((p.win_rate - 0.75).abs() < 1e-12);
        assert!((p.change_pct - 12.5).abs() < 1e-9);
        assert!(!p.significant());
        // A constant improvement has no spread at all: significant however small.
        let c: Vec<f64> = b.iter().map(|x| x + 0.01).collect();
        let q = paired_returns(&c, &b, -10.0).unwrap();
        assert!(q.significant() && q.win_rate == 1.0);
        assert!(paired_returns(&a[..3], &b, 1.0).is_err());
    }
}
