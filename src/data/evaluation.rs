//! An evaluation's record and the pure statistics over returns: the mean's 95% interval
//! (Student's t) and the paired comparison of two policies on the same seeds.
//!
//! A leaf module (serde only) so that both `store` (which keeps evaluations and builds the
//! results table's paired column) and `learn` (which runs evaluations) use it without the store
//! importing `learn`: the data flow is sim -> rollout -> data -> store -> learn -> jobs -> web,
//! and a record with its arithmetic belongs at the bottom of it. `learn::eval` re-exports these
//! names, so its callers are unchanged.

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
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
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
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
