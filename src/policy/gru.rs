//! The Gaussian GRU policy of the paper's Humanoid model: one GRU layer (PyTorch's equations
//! and tensor layout) -> linear mean head, one global learnable log-std. The hidden state is
//! carried through an episode in rollouts and through a window in training.
//!
//! The GRU's input and hidden projections and the head are `candle_nn::Linear` layers over the
//! policy's [`VarMap`], named as PyTorch's `nn.GRU` (`gru.weight_ih_l0`, ...) and `nn.Linear`
//! (`head.*`). The cell is written out rather than taken from `candle_nn::rnn::GRU`, whose
//! arithmetic (`z h - (z - 1) n`) rounds differently from the checkpoints' training code.

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Linear, VarBuilder, VarMap};

use super::checkpoint::{Layout, read_config, read_varmap, varmap_of};
use super::gaussian::{Normaliser, gaussian_log_prob, normalise, obs_row, perturb, uniform};
use super::{Activation, GaussianPolicy, ObsNorm, PolicyConfig, PolicyError, fused};
use crate::sim::EnvSpec;
use crate::sim::rng::NpRandom;

/// `x Wᵀ + b` of a layer, as one fused node.
fn linear_of(l: &Linear, x: &Tensor) -> Result<Tensor, PolicyError> {
    let b = l.bias().ok_or_else(no_bias)?;
    Ok(fused::linear(x, l.weight(), b, false)?)
}

fn no_bias() -> PolicyError {
    PolicyError::Candle(candle_core::Error::Msg(
        "a GRU layer without its bias".into(),
    ))
}

pub struct GaussianGru {
    pub config: PolicyConfig,
    varmap: VarMap,
    /// `x -> [W_ir; W_iz; W_in] x + b_ih`, `[3H, obs]`.
    ih: Linear,
    /// `h -> [W_hr; W_hz; W_hn] h + b_hh`, `[3H, H]`.
    hh: Linear,
    head: Linear,
    log_std: Tensor,
    norm: Option<Normaliser>,
    device: Device,
}

impl GaussianGru {
    /// A fresh GRU policy with `hidden` units, weights from `seed` (PyTorch's law:
    /// U(-1/sqrt(H), 1/sqrt(H)) for the GRU, U(-1/sqrt(fan_in), ..) for the head).
    pub fn new(
        spec: EnvSpec,
        hidden: usize,
        log_std_init: f32,
        seed: u64,
    ) -> Result<Self, PolicyError> {
        let sizes = super::mlp::env_sizes(spec)?;
        Self::new_sized(spec, sizes, hidden, log_std_init, seed)
    }

    /// [`GaussianGru::new`] with the observation and action sizes given (a registered model's).
    pub fn new_sized(
        spec: EnvSpec,
        (obs_dim, act_dim): (usize, usize),
        hidden: usize,
        log_std_init: f32,
        seed: u64,
    ) -> Result<Self, PolicyError> {
        let config = PolicyConfig {
            format_version: None,
            arch: "gaussian_gru".into(),
            env_id: spec.id,
            obs_layout: spec.humanoid_obs,
            obs_dim,
            act_dim,
            hidden: vec![hidden],
            activation: Activation::Tanh,
            obs_norm: None,
            tanh_mean: None,
            provenance: serde_json::json!({ "init_seed": seed }),
        };
        let device = Device::Cpu;
        let mut rng = NpRandom::from_seed(seed);
        // The head's fan_in is H too: one bound for every tensor but the log-std.
        let k = 1.0 / (hidden as f64).sqrt();
        let mut init = Vec::new();
        for (name, shape) in Self::layout(&config) {
            let t = if name == "log_std" {
                Tensor::full(log_std_init, act_dim, &device)?
            } else {
                uniform(&shape, k, &mut rng, &device)?
            };
            init.push((name, t));
        }
        Self::from_varmap(config, varmap_of(init)?)
    }

    /// The checkpoint's tensors for `config`, in PyTorch's layout.
    pub fn layout(config: &PolicyConfig) -> Layout {
        let (h, o, a) = (config.hidden[0], config.obs_dim, config.act_dim);
        [
            ("gru.weight_ih_l0", vec![3 * h, o]),
            ("gru.weight_hh_l0", vec![3 * h, h]),
            ("gru.bias_ih_l0", vec![3 * h]),
            ("gru.bias_hh_l0", vec![3 * h]),
            ("head.weight", vec![a, h]),
            ("head.bias", vec![a]),
            ("log_std", vec![a]),
        ]
        .into_iter()
        .map(|(n, s)| (n.to_string(), s))
        .collect()
    }

    /// Builds the layers over `varmap` (which holds the tensors of [`GaussianGru::layout`]).
    fn from_varmap(config: PolicyConfig, varmap: VarMap) -> Result<Self, PolicyError> {
        let device = Device::Cpu;
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
        let (h, o, a) = (config.hidden[0], config.obs_dim, config.act_dim);
        let g = vb.pp("gru");
        let ih = Linear::new(
            g.get((3 * h, o), "weight_ih_l0")?,
            Some(g.get(3 * h, "bias_ih_l0")?),
        );
        let hh = Linear::new(
            g.get((3 * h, h), "weight_hh_l0")?,
            Some(g.get(3 * h, "bias_hh_l0")?),
        );
        let head = candle_nn::linear(h, a, vb.pp("head"))?;
        let log_std = vb.get(a, "log_std")?;
        let norm = config.obs_norm.clone();
        let mut p = GaussianGru {
            config,
            varmap,
            ih,
            hh,
            head,
            log_std,
            norm: None,
            device,
        };
        if let Some(n) = norm {
            p.set_obs_norm(n)?;
        }
        Ok(p)
    }

    /// Writes `dir/model.safetensors` and `dir/config.json`: [`GaussianPolicy::save`], callable
    /// without the trait in scope.
    pub fn save(&self, dir: &Path) -> Result<(), PolicyError> {
        GaussianPolicy::save(self, dir)
    }

    pub fn hidden(&self) -> usize {
        self.config.hidden[0]
    }

    /// One GRU step from an input projection `gi = x W_ih^T + b_ih` (`[B, 3H]`).
    fn cell(&self, gi: &Tensor, h: &Tensor) -> Result<Tensor, PolicyError> {
        let hd = self.hidden();
        let gh = self.hh.forward(h)?;
        let part = |t: &Tensor, k: usize| t.narrow(1, k * hd, hd);
        let r = candle_nn::ops::sigmoid(&(part(gi, 0)? + part(&gh, 0)?)?)?;
        let z = candle_nn::ops::sigmoid(&(part(gi, 1)? + part(&gh, 1)?)?)?;
        let n = (part(gi, 2)? + (r * part(&gh, 2)?)?)?.tanh()?;
        // h' = (1 - z) n + z h = n + z (h - n)
        Ok((&n + (z * (h - &n)?)?)?)
    }

    /// Means for windows `obs` `[B, T, obs_dim]`, each starting from a zero hidden state:
    /// `[B, T, act_dim]`. The input projection of every step at once, then the recurrence as
    /// one node ([`fused::gru_sequence`], backpropagation through time in its own backward
    /// pass), then the head.
    pub fn means(&self, obs: &Tensor) -> Result<Tensor, PolicyError> {
        let (b, t, d) = obs.dims3()?;
        let hd = self.hidden();
        let x = normalise(&self.norm, &obs.reshape((b * t, d))?)?;
        let gi = linear_of(&self.ih, &x)?.reshape((b, t, 3 * hd))?;
        let hh_bias = self.hh.bias().ok_or_else(no_bias)?;
        let hs = fused::gru_sequence(&gi, self.hh.weight(), hh_bias)?;
        let m = linear_of(&self.head, &hs.reshape((b * t, hd))?)?;
        Ok(m.reshape((b, t, self.config.act_dim))?)
    }

    /// Means for whole episodes `obs` `[B, T, obs_dim]` (the hidden state carried from a zero
    /// state at reset through all T steps): `[B, T, act_dim]`, the same as [`Self::means`],
    /// whose recurrence makes the input projection's gradient once for all T steps (a per-step
    /// slice of it would be padded back to `[B, T, 3H]` in the backward pass: T² work).
    pub fn episode_means(&self, obs: &Tensor) -> Result<Tensor, PolicyError> {
        self.means(obs)
    }

    /// Gaussian log-densities `[B, T]` of `actions` `[B, T, act_dim]` given windows `obs`.
    pub fn log_prob(&self, obs: &Tensor, actions: &Tensor) -> Result<Tensor, PolicyError> {
        Ok(gaussian_log_prob(
            &self.means(obs)?,
            &self.log_std,
            actions,
        )?)
    }

    pub fn load(dir: &Path) -> Result<Self, PolicyError> {
        let config = read_config(dir)?;
        if config.arch != "gaussian_gru" || config.hidden.len() != 1 || config.tanh_mean.is_some() {
            return Err(PolicyError::Checkpoint {
                path: dir.to_path_buf(),
                problem: format!(
                    "architecture {:?} with hidden {:?}, expected gaussian_gru with one layer (and no tanh_mean)",
                    config.arch, config.hidden
                ),
            });
        }
        let varmap = read_varmap(dir, &Self::layout(&config))?;
        Self::from_varmap(config, varmap)
    }
}

impl GaussianPolicy for GaussianGru {
    fn config(&self) -> &PolicyConfig {
        &self.config
    }

    fn config_mut(&mut self) -> &mut PolicyConfig {
        &mut self.config
    }

    fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    fn log_std(&self) -> &Tensor {
        &self.log_std
    }

    fn set_obs_norm(&mut self, norm: ObsNorm) -> Result<(), PolicyError> {
        self.norm = Some(Normaliser::new(&norm, self.config.obs_dim, &self.device)?);
        self.config.obs_norm = Some(norm);
        Ok(())
    }

    /// A zero vector of [`GaussianGru::hidden`] entries.
    fn initial_state(&self) -> Vec<f32> {
        vec![0.0; self.hidden()]
    }

    /// One action for one observation, advancing the episode's hidden state `h` (from
    /// [`GaussianPolicy::initial_state`] at reset).
    fn act(
        &self,
        obs: &[f64],
        h: &mut Vec<f32>,
        temperature: f32,
        deterministic: bool,
        rng: &mut NpRandom,
    ) -> Result<Vec<f32>, PolicyError> {
        let x = normalise(
            &self.norm,
            &obs_row(obs, self.config.obs_dim, &self.device)?,
        )?;
        let gi = self.ih.forward(&x)?;
        let hp = Tensor::from_vec(h.clone(), (1, self.hidden()), &self.device)?;
        let hn = self.cell(&gi, &hp)?;
        let mean: Vec<f32> = self.head.forward(&hn)?.flatten_all()?.to_vec1()?;
        *h = hn.flatten_all()?.to_vec1()?;
        if deterministic {
            return Ok(mean);
        }
        let ls: Vec<f32> = self.log_std.to_vec1()?;
        Ok(perturb(&mean, &ls, temperature, rng))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::EnvId;

    #[test]
    fn the_cell_follows_pytorchs_equations_and_windows_match_step_by_step_acting() {
        let p = GaussianGru::new(EnvSpec::new(EnvId::PusherV5), 5, -0.5, 3).unwrap();
        let mut rng = NpRandom::from_seed(1);
        let obs: Vec<Vec<f64>> = (0..4).map(|_| rng.uniform_vec(-1.0, 1.0, 23)).collect();
        // Acting step by step with a carried hidden state gives the window's means.
        let mut h = vec![0f32; 5];
        let stepped: Vec<Vec<f32>> = obs
            .iter()
            .map(|o| p.act(o, &mut h, 1.0, true, &mut rng).unwrap())
            .collect();
        let flat: Vec<f32> = obs.iter().flatten().map(|&x| x as f32).collect();
        let win: Vec<Vec<Vec<f32>>> = p
            .means(&Tensor::from_vec(flat, (1, 4, 23), &Device::Cpu).unwrap())
            .unwrap()
            .to_vec3()
            .unwrap();
        for (a, b) in stepped.iter().zip(&win[0]) {
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() < 1e-5, "{x} vs {y}");
            }
        }
        // The whole-episode forward (input projections in blocks of 32 steps) gives the means
        // of acting step by step, over several blocks and for every sequence of a batch.
        let long: Vec<Vec<f64>> = (0..2 * 70)
            .map(|_| rng.uniform_vec(-1.0, 1.0, 23))
            .collect();
        let flat: Vec<f32> = long.iter().flatten().map(|&x| x as f32).collect();
        let episode: Vec<Vec<Vec<f32>>> = p
            .episode_means(&Tensor::from_vec(flat, (2, 70, 23), &Device::Cpu).unwrap())
            .unwrap()
            .to_vec3()
            .unwrap();
        for (seq, rows) in long.chunks(70).zip(&episode) {
            let mut h = vec![0f32; 5];
            for (o, b) in seq.iter().zip(rows) {
                let a = p.act(o, &mut h, 1.0, true, &mut rng).unwrap();
                for (x, y) in a.iter().zip(b) {
                    assert!((x - y).abs() < 1e-5, "{x} vs {y}");
                }
            }
        }
        // One step by hand: h0 = 0, so h1 = (1 - z) n with n = tanh(W_in x + b_in + r b_hn).
        let w_ih: Vec<Vec<f32>> = p.ih.weight().to_vec2().unwrap();
        let b_ih: Vec<f32> = p.ih.bias().unwrap().to_vec1().unwrap();
        let b_hh: Vec<f32> = p.hh.bias().unwrap().to_vec1().unwrap();
        let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
        let dot = |row: &[f32]| {
            row.iter()
                .zip(&obs[0])
                .map(|(w, x)| *w as f64 * x)
                .sum::<f64>()
        };
        let h1: Vec<f64> = (0..5)
            .map(|j| {
                let r = sig(dot(&w_ih[j]) + b_ih[j] as f64 + b_hh[j] as f64);
                let z = sig(dot(&w_ih[5 + j]) + b_ih[5 + j] as f64 + b_hh[5 + j] as f64);
                let n = (dot(&w_ih[10 + j]) + b_ih[10 + j] as f64 + r * b_hh[10 + j] as f64).tanh();
                (1.0 - z) * n
            })
            .collect();
        let hw: Vec<Vec<f32>> = p.head.weight().to_vec2().unwrap();
        let hb: Vec<f32> = p.head.bias().unwrap().to_vec1().unwrap();
        for k in 0..7 {
            let m: f64 = hw[k]
                .iter()
                .zip(&h1)
                .map(|(w, h)| *w as f64 * h)
                .sum::<f64>()
                + hb[k] as f64;
            assert!(
                (m - stepped[0][k] as f64).abs() < 1e-5,
                "{m} vs {}",
                stepped[0][k]
            );
        }
    }

    #[test]
    fn checkpoints_round_trip_bit_for_bit() {
        let p = GaussianGru::new(EnvSpec::new(EnvId::PusherV5), 8, 0.0, 4).unwrap();
        let dir = tempfile::tempdir().unwrap();
        p.save(dir.path()).unwrap();
        let q = GaussianGru::load(dir.path()).unwrap();
        let obs = vec![0.3; 23];
        let (mut h1, mut h2) = (vec![0f32; 8], vec![0f32; 8]);
        for s in 0..3 {
            let a = p
                .act(&obs, &mut h1, 1.0, false, &mut NpRandom::from_seed(s))
                .unwrap();
            let b = q
                .act(&obs, &mut h2, 1.0, false, &mut NpRandom::from_seed(s))
                .unwrap();
            assert_eq!(a, b);
        }
        assert!(
            super::super::GaussianMlp::load(dir.path()).is_err(),
            "an MLP loader refuses a GRU"
        );
    }
}
