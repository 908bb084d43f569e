//! The Gaussian part every policy shares: the log-density of actions under a diagonal Gaussian
//! with a state-independent log-std, sampling around a mean (standard normal draws from
//! pairlab's seeded generator), PyTorch's uniform initialisation law, and the observation
//! normaliser applied before the first layer.

use candle_core::{Device, Tensor};

use super::{ObsNorm, PolicyError};
use crate::sim::rng::NpRandom;

/// `Σ_j log N(a_j; μ_j, exp(log_std_j))` over the last dimension: `[..., d]` -> `[...]`, with
/// one state-independent `log_std` `[d]`.
pub fn gaussian_log_prob(
    mean: &Tensor,
    log_std: &Tensor,
    actions: &Tensor,
) -> candle_core::Result<Tensor> {
    let inv_var = log_std.affine(-2.0, 0.0)?.exp()?; // 1 / sigma^2
    let z2 = (actions - mean)?.sqr()?.broadcast_mul(&inv_var)?;
    let d = log_std.dims1()? as f64;
    let c = log_std
        .sum_all()?
        .affine(1.0, 0.5 * d * (2.0 * std::f64::consts::PI).ln())?;
    z2.sum(z2.rank() - 1)?.affine(-0.5, 0.0)?.broadcast_sub(&c)
}

/// A sampled action from the mean: `mean + temperature * exp(log_std) * N(0, 1)`, one normal
/// draw from `rng` per dimension in order (what every Gaussian policy's `act` does).
pub fn perturb(mean: &[f32], log_std: &[f32], temperature: f32, rng: &mut NpRandom) -> Vec<f32> {
    mean.iter()
        .zip(log_std)
        .map(|(m, ls)| m + temperature * ls.exp() * standard_normal(rng) as f32)
        .collect()
}

/// A standard normal draw (Box-Muller on two uniform doubles from `rng`).
pub fn standard_normal(rng: &mut NpRandom) -> f64 {
    let u1 = 1.0 - rng.next_f64(); // (0, 1]: ln is finite
    let u2 = rng.next_f64();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// A tensor of `shape` drawn from U(-bound, bound) (PyTorch's `nn.Linear` and `nn.GRU` law),
/// in row-major order from `rng`.
pub(crate) fn uniform(
    shape: &[usize],
    bound: f64,
    rng: &mut NpRandom,
    dev: &Device,
) -> candle_core::Result<Tensor> {
    let n = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.uniform(-bound, bound) as f32).collect();
    Tensor::from_vec(v, shape, dev)
}

/// An [`ObsNorm`] as tensors, applied to `[N, obs_dim]` batches.
pub(crate) struct Normaliser {
    mean: Tensor,
    std: Tensor,
    clip: f32,
}

impl Normaliser {
    pub(crate) fn new(norm: &ObsNorm, obs_dim: usize, dev: &Device) -> Result<Self, PolicyError> {
        if norm.mean.len() != obs_dim || norm.std.len() != obs_dim {
            return Err(PolicyError::ObsSize {
                got: norm.mean.len().max(norm.std.len()),
                want: obs_dim,
            });
        }
        Ok(Normaliser {
            mean: Tensor::from_vec(norm.mean.clone(), (1, obs_dim), dev)?,
            std: Tensor::from_vec(norm.std.clone(), (1, obs_dim), dev)?,
            clip: norm.clip,
        })
    }

    pub(crate) fn apply(&self, obs: &Tensor) -> candle_core::Result<Tensor> {
        obs.broadcast_sub(&self.mean)?
            .broadcast_div(&self.std)?
            .clamp(-self.clip, self.clip)
    }
}

/// `norm` applied to `obs` when there is one.
pub(crate) fn normalise(norm: &Option<Normaliser>, obs: &Tensor) -> candle_core::Result<Tensor> {
    match norm {
        Some(n) => n.apply(obs),
        None => Ok(obs.clone()),
    }
}

/// One observation as a `[1, obs_dim]` f32 tensor, its size checked.
pub(crate) fn obs_row(obs: &[f64], obs_dim: usize, dev: &Device) -> Result<Tensor, PolicyError> {
    if obs.len() != obs_dim {
        return Err(PolicyError::ObsSize {
            got: obs.len(),
            want: obs_dim,
        });
    }
    let o: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
    Ok(Tensor::from_vec(o, (1, obs_dim), dev)?)
}
