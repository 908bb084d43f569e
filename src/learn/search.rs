//! The paper's coarse-to-fine hyperparameter search for DPO: `trials` random (lr, beta) draws
//! (lr log-uniform, beta uniform in their ranges; with the KL anchor also lambda, log-uniform),
//! then a grid around the best: lr times 1 ± `lr_step`, beta ± `beta_step` (the paper's fine grid
//! stepped lr by 0.5e-6 around 5e-6 and beta by 0.05). Each trial is a DPO run scored by its
//! kept epoch's return on the selection seeds, never by its loss.

use std::ops::ControlFlow;
use std::path::Path;

use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::dpo::{DpoConfig, DpoEpoch, DpoError, Variant, train_dpo};
use crate::data::prefs::LoadedPair;
use crate::policy::Policy;

/// Where the search looks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SearchSpace {
    /// Random draws of the coarse stage.
    pub trials: usize,
    /// Then the 8 neighbours of the best draw on the fine grid.
    pub refine: bool,
    pub lr_min: f64,
    pub lr_max: f64,
    pub beta_min: f64,
    pub beta_max: f64,
    /// The fine grid's relative lr step.
    pub lr_step: f64,
    /// The fine grid's beta step.
    pub beta_step: f64,
    /// The KL weight's range (regularized only; log-uniform), stepped ×/÷ 2 in the grid.
    pub lambda_min: f64,
    pub lambda_max: f64,
}

impl Default for SearchSpace {
    fn default() -> Self {
        SearchSpace {
            trials: 8,
            refine: true,
            lr_min: 1e-6,
            lr_max: 3e-5,
            beta_min: 0.05,
            beta_max: 1.0,
            lr_step: 0.1,
            beta_step: 0.05,
            lambda_min: 0.01,
            lambda_max: 10.0,
        }
    }
}

impl SearchSpace {
    pub fn check(&self) -> Result<(), String> {
        if self.trials == 0 || self.trials > 200 {
            return Err("trials must be 1 to 200".into());
        }
        if !(self.lr_min > 0.0
            && self.lr_min < self.lr_max
            && self.beta_min > 0.0
            && self.beta_min < self.beta_max
            && self.lambda_min > 0.0
            && self.lambda_min <= self.lambda_max
            && self.lambda_max.is_finite())
        {
            return Err(
                "the search ranges need 0 < lr_min < lr_max, 0 < beta_min < beta_max and 0 < lambda_min <= lambda_max"
                    .into(),
            );
        }
        Ok(())
    }

    /// Trials in all: the coarse draws and the fine grid.
    pub fn total(&self) -> usize {
        self.trials + if self.refine { 8 } else { 0 }
    }

    /// The coarse stage's draws, fixed by `seed`; lambda 0 unless `regularized`.
    pub fn coarse(&self, regularized: bool, seed: u64) -> Vec<Trial> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let (l0, l1) = (self.lr_min.ln(), self.lr_max.ln());
        let (k0, k1) = (
            self.lambda_min.max(1e-12).ln(),
            self.lambda_max.max(1e-12).ln(),
        );
        (0..self.trials)
            .map(|_| {
                let lr = (rng.random::<f64>() * (l1 - l0) + l0).exp();
                let beta = rng.random::<f64>() * (self.beta_max - self.beta_min) + self.beta_min;
                let lambda = if regularized {
                    (rng.random::<f64>() * (k1 - k0) + k0).exp()
                } else {
                    0.0
                };
                Trial { lr, beta, lambda }
            })
            .collect()
    }

    /// The fine grid: the 8 neighbours of `best`. With a KL anchor the beta step also scales
    /// lambda, so lambda·beta moves too.
    pub fn fine(&self, best: Trial) -> Vec<Trial> {
        let mut out = Vec::with_capacity(8);
        for dl in [-1.0, 0.0, 1.0] {
            for db in [-1.0, 0.0, 1.0] {
                if dl == 0.0 && db == 0.0 {
                    continue;
                }
                out.push(Trial {
                    lr: best.lr * (1.0 + dl * self.lr_step),
                    beta: (best.beta + db * self.beta_step).max(1e-3),
                    lambda: best.lambda * 2f64.powf(db),
                });
            }
        }
        out
    }
}

/// One point of the search.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Trial {
    pub lr: f64,
    pub beta: f64,
    pub lambda: f64,
}

/// A trial that ran: its kept epoch and that epoch's selection return.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Scored {
    /// 0-based, in the order run.
    pub index: usize,
    pub trial: Trial,
    pub score: f64,
    pub epoch: usize,
}

/// Runs the search from `base` on `pairs`, each trial with `config`'s other settings.
/// `on_epoch(trial index, epoch)` may stop it; `on_trial` hears each result. Returns the best
/// trial and its policy.
pub fn search(
    base: &Path,
    pairs: &[LoadedPair],
    config: &DpoConfig,
    space: &SearchSpace,
    mut on_epoch: impl FnMut(usize, &DpoEpoch) -> ControlFlow<()>,
    mut on_trial: impl FnMut(&Scored),
) -> Result<(Scored, Policy), DpoError> {
    let mut trials = space.coarse(config.variant == Variant::Regularized, config.seed);
    let mut best: Option<(Scored, Policy)> = None;
    let mut i = 0;
    while i < trials.len() {
        let t = trials[i];
        let c = DpoConfig {
            lr: t.lr,
            beta: t.beta,
            lambda: t.lambda,
            ..config.clone()
        };
        let (policy, history, epoch) = train_dpo(base, pairs, &c, None, |e| on_epoch(i, e))?;
        let score = history
            .iter()
            .find(|e| e.epoch == epoch)
            .and_then(|e| e.eval.as_ref().map(|v| v.mean_return))
            .unwrap_or(f64::NEG_INFINITY);
        let s = Scored {
            index: i,
            trial: t,
            score,
            epoch,
        };
        on_trial(&s);
        if best.as_ref().is_none_or(|(b, _)| score > b.score) {
            best = Some((s, policy));
        }
        i += 1;
        if i == space.trials
            && space.refine
            && let Some((b, _)) = &best
        {
            trials.extend(space.fine(b.trial));
        }
    }
    best.ok_or_else(|| DpoError::Setting("the search ran no trial".into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coarse_draws_lie_in_their_ranges_and_follow_the_seed() {
        let s = SearchSpace::default();
        let a = s.coarse(true, 7);
        assert_eq!(a.len(), s.trials);
        assert_eq!(a, s.coarse(true, 7));
        assert_ne!(a, s.coarse(true, 8));
        for t in &a {
            assert!((s.lr_min..s.lr_max).contains(&t.lr), "{t:?}");
            assert!((s.beta_min..s.beta_max).contains(&t.beta), "{t:?}");
            assert!((s.lambda_min..s.lambda_max).contains(&t.lambda), "{t:?}");
        }
        assert!(s.coarse(false, 7).iter().all(|t| t.lambda == 0.0));
    }

    #[test]
    fn the_fine_grid_is_the_eight_neighbours_of_the_best() {
        let s = SearchSpace::default();
        let best = Trial {
            lr: 5e-6,
            beta: 0.3,
            lambda: 1.0,
        };
        let g = s.fine(best);
        assert_eq!(g.len(), 8);
        assert!(!g.contains(&best));
        let lrs: Vec<f64> = g.iter().map(|t| t.lr).collect();
        for want in [4.5e-6, 5e-6, 5.5e-6] {
            assert!(lrs.iter().any(|l| (l - want).abs() < 1e-15), "{lrs:?}");
        }
        // A beta step down halves lambda, a step up doubles it.
        assert!(
            g.iter()
                .any(|t| (t.beta - 0.25).abs() < 1e-12 && (t.lambda - 0.5).abs() < 1e-12)
        );
        assert!(
            g.iter()
                .any(|t| (t.beta - 0.35).abs() < 1e-12 && (t.lambda - 2.0).abs() < 1e-12)
        );
        // Beta never reaches 0.
        let low = s.fine(Trial { beta: 0.01, ..best });
        assert!(low.iter().all(|t| t.beta >= 1e-3));
    }

    #[test]
    fn bad_ranges_are_refused() {
        let bad = SearchSpace {
            lr_min: 1e-4,
            lr_max: 1e-5,
            ..SearchSpace::default()
        };
        assert!(bad.check().is_err());
        assert!(
            SearchSpace {
                trials: 0,
                ..SearchSpace::default()
            }
            .check()
            .is_err()
        );
        assert!(SearchSpace::default().check().is_ok());
    }
}
