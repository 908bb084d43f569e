//! The Gaussian MLP of the paper's Pusher model (obs -> 256 ReLU -> 256 ReLU -> action mean, one
//! learnable state-independent log-std), also PPO's tanh actor and SAC's exported actor; and
//! [`Mlp`], the stack of `candle_nn::Linear` layers it is made of (PPO's critic is one too).
//!
//! Weights are initialised from pairlab's own seeded generator (PyTorch's `nn.Linear` law:
//! U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases), so a seed gives the same network.
//! Tensor names: `mlp.{i}.weight`, `mlp.{i}.bias`, `log_std`.

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{Linear, VarBuilder, VarMap};

use super::checkpoint::{Layout, read_config, read_varmap, varmap_of};
use super::gaussian::{Normaliser, gaussian_log_prob, normalise, obs_row, perturb, uniform};
use super::{Activation, GaussianPolicy, ObsNorm, PolicyConfig, PolicyError};
use crate::sim::EnvSpec;
use crate::sim::rng::NpRandom;

/// Linear layers with `activation` between them (none after the last).
pub struct Mlp {
    layers: Vec<Linear>,
    activation: Activation,
}

impl Mlp {
    /// Layers `sizes[0] -> sizes[1] -> ...` named `{i}.weight`, `{i}.bias` under `vb`.
    pub fn new(
        sizes: &[usize],
        activation: Activation,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, s)| candle_nn::linear(s[0], s[1], vb.pp(i)))
            .collect::<candle_core::Result<_>>()?;
        Ok(Mlp { layers, activation })
    }

    /// `(name, shape)` of every tensor of an MLP of `sizes` under `prefix`, weight before bias,
    /// layer by layer.
    pub fn layout(prefix: &str, sizes: &[usize]) -> Layout {
        sizes
            .windows(2)
            .enumerate()
            .flat_map(|(i, s)| {
                [
                    (format!("{prefix}.{i}.weight"), vec![s[1], s[0]]),
                    (format!("{prefix}.{i}.bias"), vec![s[1]]),
                ]
            })
            .collect()
    }

    /// Every weight and bias, layer by layer (weight first).
    pub fn tensors(&self) -> Vec<Tensor> {
        self.layers
            .iter()
            .flat_map(|l| [Some(l.weight().clone()), l.bias().cloned()])
            .flatten()
            .collect()
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = x.clone();
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            let relu = i < last && matches!(self.activation, Activation::Relu);
            x = match layer.bias() {
                Some(b) => super::fused::linear(&x, layer.weight(), b, relu)?,
                None if relu => layer.forward(&x)?.relu()?,
                None => layer.forward(&x)?,
            };
            if i < last && matches!(self.activation, Activation::Tanh) {
                x = x.tanh()?;
            }
        }
        Ok(x)
    }
}

/// The Gaussian MLP policy: its layers over a [`VarMap`] that training optimises and
/// checkpoints save.
pub struct GaussianMlp {
    pub config: PolicyConfig,
    varmap: VarMap,
    mlp: Mlp,
    log_std: Tensor,
    norm: Option<Normaliser>,
    /// `(mid [1, act], half [1, act])` when `config.tanh_mean` is set.
    squash: Option<(Tensor, Tensor)>,
    device: Device,
}

/// The observation and action sizes of a Gaussian policy for `spec`.
pub(crate) fn env_sizes(spec: EnvSpec) -> Result<(usize, usize), PolicyError> {
    let dims = spec.dims().map_err(|e| PolicyError::Env(e.to_string()))?;
    let act_dim = dims.action.ok_or(PolicyError::Discrete { env: spec.id })?;
    Ok((dims.obs, act_dim))
}

impl GaussianMlp {
    /// A fresh network for `spec` with `hidden` layers, weights drawn from `seed`.
    pub fn new(
        spec: EnvSpec,
        hidden: &[usize],
        log_std_init: f32,
        seed: u64,
    ) -> Result<Self, PolicyError> {
        let sizes = env_sizes(spec)?;
        Self::new_sized(spec, sizes, hidden, log_std_init, seed)
    }

    /// [`GaussianMlp::new`] with the observation and action sizes given: a registered model's
    /// observations are whatever its trajectories hold (BC takes the sizes from them).
    pub fn new_sized(
        spec: EnvSpec,
        (obs_dim, act_dim): (usize, usize),
        hidden: &[usize],
        log_std_init: f32,
        seed: u64,
    ) -> Result<Self, PolicyError> {
        let mut config = Self::fresh_config(spec, hidden, Activation::Relu, seed)?;
        (config.obs_dim, config.act_dim) = (obs_dim, act_dim);
        let device = Device::Cpu;
        let mut rng = NpRandom::from_seed(seed);
        let mut init = Vec::new();
        for (i, w) in sizes(&config).windows(2).enumerate() {
            let (fan_in, out) = (w[0], w[1]);
            let bound = 1.0 / (fan_in as f64).sqrt();
            let weight = uniform(&[out, fan_in], bound, &mut rng, &device)?;
            let bias = uniform(&[out], bound, &mut rng, &device)?;
            init.push((format!("mlp.{i}.weight"), weight));
            init.push((format!("mlp.{i}.bias"), bias));
        }
        init.push((
            "log_std".into(),
            Tensor::full(log_std_init, config.act_dim, &device)?,
        ));
        Self::from_varmap(config, varmap_of(init)?)
    }

    /// A fresh network whose layers and log-std are drawn by `init` (called with each tensor's
    /// name and shape in [`GaussianMlp::layout`] order), e.g. PPO's orthogonal initialisation.
    pub fn with_init(
        spec: EnvSpec,
        hidden: &[usize],
        activation: Activation,
        mut init: impl FnMut(&str, &[usize]) -> candle_core::Result<Tensor>,
    ) -> Result<Self, PolicyError> {
        let mut config = Self::fresh_config(spec, hidden, activation, 0)?;
        config.provenance = serde_json::Value::Null;
        let tensors = Self::layout(&config)
            .into_iter()
            .map(|(name, shape)| Ok((name.clone(), init(&name, &shape)?)))
            .collect::<Result<Vec<_>, PolicyError>>()?;
        Self::from_varmap(config, varmap_of(tensors)?)
    }

    fn fresh_config(
        spec: EnvSpec,
        hidden: &[usize],
        activation: Activation,
        seed: u64,
    ) -> Result<PolicyConfig, PolicyError> {
        let (obs_dim, act_dim) = match spec.id {
            // Sized by the caller (new_sized) where the registry does not know the model.
            crate::sim::EnvId::Model(_) => env_sizes(spec).unwrap_or((0, 0)),
            _ => env_sizes(spec)?,
        };
        Ok(PolicyConfig {
            format_version: None,
            arch: "gaussian_mlp".into(),
            env_id: spec.id,
            obs_layout: spec.humanoid_obs,
            obs_dim,
            act_dim,
            hidden: hidden.to_vec(),
            activation,
            obs_norm: None,
            tanh_mean: None,
            provenance: serde_json::json!({ "init_seed": seed }),
        })
    }

    /// The checkpoint's tensors for `config`: `mlp.{i}.weight` `[out, in]`, `mlp.{i}.bias`
    /// `[out]` per layer (the last one the mean head), then `log_std` `[act_dim]`.
    pub fn layout(config: &PolicyConfig) -> Layout {
        let mut l = Mlp::layout("mlp", &sizes(config));
        l.push(("log_std".into(), vec![config.act_dim]));
        l
    }

    /// A policy from given parameters: `layers` as (weight [out, in], bias [out]), shapes as
    /// `config` says (checked).
    pub fn from_parts(
        config: PolicyConfig,
        layers: Vec<(Var, Var)>,
        log_std: Var,
    ) -> Result<Self, PolicyError> {
        let tensors: Vec<Tensor> = layers
            .iter()
            .flat_map(|(w, b)| [w.as_tensor().clone(), b.as_tensor().clone()])
            .chain([log_std.as_tensor().clone()])
            .collect();
        let layout = Self::layout(&config);
        let fits = tensors.len() == layout.len()
            && tensors.iter().zip(&layout).all(|(t, (_, s))| t.dims() == s);
        if !fits {
            return Err(PolicyError::Checkpoint {
                path: "(in memory)".into(),
                problem: "layer shapes do not fit the config".into(),
            });
        }
        let named = layout.into_iter().map(|(n, _)| n).zip(tensors).collect();
        Self::from_varmap(config, varmap_of(named)?)
    }

    /// Builds the layers over `varmap` (which holds the tensors of [`GaussianMlp::layout`]).
    fn from_varmap(config: PolicyConfig, varmap: VarMap) -> Result<Self, PolicyError> {
        let device = Device::Cpu;
        let bad = |problem: String| PolicyError::Checkpoint {
            path: "(in memory)".into(),
            problem,
        };
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
        let mlp = Mlp::new(&sizes(&config), config.activation, vb.pp("mlp"))?;
        let log_std = vb.get(config.act_dim, "log_std")?;
        let squash = squash_tensors(&config, &device).map_err(bad)?;
        let norm = config.obs_norm.clone();
        let mut p = GaussianMlp {
            config,
            varmap,
            mlp,
            log_std,
            norm: None,
            squash,
            device,
        };
        if let Some(n) = norm {
            p.set_obs_norm(n)?;
        }
        Ok(p)
    }

    /// Reads a checkpoint directory written by [`GaussianPolicy::save`], checking every shape.
    pub fn load(dir: &Path) -> Result<Self, PolicyError> {
        let bad = |problem: String| PolicyError::Checkpoint {
            path: dir.to_path_buf(),
            problem,
        };
        let config = read_config(dir)?;
        if config.arch != "gaussian_mlp" {
            return Err(bad(format!(
                "architecture {:?}, expected gaussian_mlp",
                config.arch
            )));
        }
        let varmap = read_varmap(dir, &Self::layout(&config))?;
        squash_tensors(&config, &Device::Cpu).map_err(bad)?;
        if let Some(n) = &config.obs_norm
            && (n.mean.len() != config.obs_dim || n.std.len() != config.obs_dim)
        {
            return Err(bad("obs_norm sizes do not fit obs_dim".into()));
        }
        Self::from_varmap(config, varmap)
    }

    /// Writes `dir/model.safetensors` and `dir/config.json`: [`GaussianPolicy::save`], callable
    /// without the trait in scope.
    pub fn save(&self, dir: &Path) -> Result<(), PolicyError> {
        GaussianPolicy::save(self, dir)
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The layers without the Gaussian (PPO's critic is the same kind of stack).
    pub fn mlp(&self) -> &Mlp {
        &self.mlp
    }

    /// Action means for a batch of observations `[N, obs_dim]` (f32).
    pub fn mean(&self, obs: &Tensor) -> Result<Tensor, PolicyError> {
        let mut x = self.mlp.forward(&normalise(&self.norm, obs)?)?;
        if let Some((mid, half)) = &self.squash {
            x = x.tanh()?.broadcast_mul(half)?.broadcast_add(mid)?;
        }
        Ok(x)
    }

    /// Gaussian log-density of `actions` `[N, act_dim]` under the policy at `obs`, per row `[N]`.
    pub fn log_prob(&self, obs: &Tensor, actions: &Tensor) -> Result<Tensor, PolicyError> {
        Ok(gaussian_log_prob(&self.mean(obs)?, &self.log_std, actions)?)
    }

    /// One action for one observation: the mean (`deterministic`), or mean + temperature *
    /// std * N(0, 1) with the normal draws taken from `rng`. (An MLP has no recurrent state:
    /// this is [`GaussianPolicy::act`] without one.)
    pub fn act(
        &self,
        obs: &[f64],
        temperature: f32,
        deterministic: bool,
        rng: &mut NpRandom,
    ) -> Result<Vec<f32>, PolicyError> {
        let o = obs_row(obs, self.config.obs_dim, &self.device)?;
        let mean: Vec<f32> = self.mean(&o)?.flatten_all()?.to_vec1()?;
        if deterministic {
            return Ok(mean);
        }
        let log_std: Vec<f32> = self.log_std.to_vec1()?;
        Ok(perturb(&mean, &log_std, temperature, rng))
    }
}

impl GaussianPolicy for GaussianMlp {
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

    fn initial_state(&self) -> Vec<f32> {
        Vec::new()
    }

    fn act(
        &self,
        obs: &[f64],
        _state: &mut Vec<f32>,
        temperature: f32,
        deterministic: bool,
        rng: &mut NpRandom,
    ) -> Result<Vec<f32>, PolicyError> {
        GaussianMlp::act(self, obs, temperature, deterministic, rng)
    }
}

/// Layer sizes `obs, hidden..., act`.
fn sizes(config: &PolicyConfig) -> Vec<usize> {
    let mut s = vec![config.obs_dim];
    s.extend_from_slice(&config.hidden);
    s.push(config.act_dim);
    s
}

/// `config.tanh_mean` as `(mid, half)` tensors `[1, act_dim]`, sizes checked.
fn squash_tensors(config: &PolicyConfig, dev: &Device) -> Result<Option<(Tensor, Tensor)>, String> {
    let Some(b) = &config.tanh_mean else {
        return Ok(None);
    };
    if b.low.len() != config.act_dim || b.high.len() != config.act_dim {
        return Err("tanh_mean bounds do not fit act_dim".into());
    }
    let (mid, half) = b.mid_half();
    let t = |v: Vec<f32>| Tensor::from_vec(v, (1, config.act_dim), dev).map_err(|e| e.to_string());
    Ok(Some((t(mid)?, t(half)?)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::EnvId;

    fn tiny() -> GaussianMlp {
        GaussianMlp::new(EnvSpec::new(EnvId::PusherV5), &[4, 3], -0.5, 7).unwrap()
    }

    #[test]
    fn log_prob_matches_the_gaussian_formula() {
        let p = tiny();
        let obs = Tensor::from_vec(
            (0..46).map(|i| i as f32 * 0.01).collect(),
            (2, 23),
            &Device::Cpu,
        )
        .unwrap();
        let mean: Vec<Vec<f32>> = p.mean(&obs).unwrap().to_vec2().unwrap();
        let acts = vec![0.3f32; 14];
        let at = Tensor::from_vec(acts.clone(), (2, 7), &Device::Cpu).unwrap();
        let lp: Vec<f32> = p.log_prob(&obs, &at).unwrap().to_vec1().unwrap();
        for row in 0..2 {
            let sigma = (-0.5f64).exp();
            let want: f64 = (0..7)
                .map(|j| {
                    let z = (0.3 - mean[row][j] as f64) / sigma;
                    -0.5 * z * z - sigma.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
                })
                .sum();
            assert!(
                (lp[row] as f64 - want).abs() < 1e-4,
                "{} vs {want}",
                lp[row]
            );
        }
    }

    #[test]
    fn same_seed_same_network_and_checkpoints_round_trip_bit_for_bit() {
        let a = tiny();
        let b = tiny();
        let obs: Vec<f64> = (0..23).map(|i| (i as f64 * 0.37).sin()).collect();
        let mut r = NpRandom::from_seed(1);
        assert_eq!(
            a.act(&obs, 1.0, true, &mut r).unwrap(),
            b.act(&obs, 1.0, true, &mut r).unwrap()
        );
        let dir = tempfile::tempdir().unwrap();
        let mut a = a;
        a.set_obs_norm(ObsNorm {
            mean: vec![0.1; 23],
            std: vec![2.0; 23],
            clip: 10.0,
        })
        .unwrap();
        a.save(dir.path()).unwrap();
        let c = GaussianMlp::load(dir.path()).unwrap();
        assert_eq!(c.config, a.config);
        for (s1, s2) in [(3u64, 3u64), (9, 9)] {
            let x = a
                .act(&obs, 1.25, false, &mut NpRandom::from_seed(s1))
                .unwrap();
            let y = c
                .act(&obs, 1.25, false, &mut NpRandom::from_seed(s2))
                .unwrap();
            assert_eq!(x, y, "sampled actions differ after a round trip");
        }
    }

    #[test]
    fn broken_checkpoints_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let e = GaussianMlp::load(dir.path()).err().unwrap();
        assert!(e.to_string().contains("config.json"), "{e}");
        let p = tiny();
        p.save(dir.path()).unwrap();
        let mut cfg: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("config.json")).unwrap())
                .unwrap();
        cfg["hidden"] = serde_json::json!([5, 3]);
        std::fs::write(dir.path().join("config.json"), cfg.to_string()).unwrap();
        let e = GaussianMlp::load(dir.path()).err().unwrap();
        assert!(e.to_string().contains("mlp.0.weight is [4, 23]"), "{e}");
        std::fs::write(dir.path().join("model.safetensors"), b"junk").unwrap();
        let e = GaussianMlp::load(dir.path()).err().unwrap();
        assert!(e.to_string().contains("model.safetensors"), "{e}");
    }

    #[test]
    fn gradients_match_finite_differences() {
        let p = GaussianMlp::new(EnvSpec::new(EnvId::PusherV5), &[5], 0.2, 3).unwrap();
        let dev = Device::Cpu;
        let obs = Tensor::from_vec(
            (0..69).map(|i| ((i * 7 % 11) as f32 - 5.0) * 0.1).collect(),
            (3, 23),
            &dev,
        )
        .unwrap();
        let act = Tensor::from_vec(
            (0..21).map(|i| ((i % 5) as f32 - 2.0) * 0.3).collect(),
            (3, 7),
            &dev,
        )
        .unwrap();
        let loss = |p: &GaussianMlp| {
            p.log_prob(&obs, &act)
                .unwrap()
                .mean_all()
                .unwrap()
                .neg()
                .unwrap()
        };
        let grads = loss(&p).backward().unwrap();
        for var in p.vars() {
            let g: Vec<f32> = grads
                .get(var.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let base: Vec<f32> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            // A few entries of every parameter tensor, central differences in f64 of f32 sums.
            for k in [0, base.len() / 2, base.len() - 1] {
                let eps = 3e-3f32;
                let at = |d: f32| {
                    let mut v = base.clone();
                    v[k] += d;
                    var.set(&Tensor::from_vec(v, var.as_tensor().shape(), &dev).unwrap())
                        .unwrap();
                    loss(&p).to_scalar::<f32>().unwrap() as f64
                };
                let fd = (at(eps) - at(-eps)) / (2.0 * eps as f64);
                var.set(&Tensor::from_vec(base.clone(), var.as_tensor().shape(), &dev).unwrap())
                    .unwrap();
                // f32 losses: central differences carry ~1e-4 of rounding noise.
                let tol = 3e-2 * fd.abs().max(g[k].abs() as f64).max(1e-2);
                assert!(
                    (fd - g[k] as f64).abs() < tol,
                    "entry {k}: autograd {} vs fd {fd}",
                    g[k]
                );
            }
        }
    }

    #[test]
    fn temperature_scales_the_noise() {
        let p = tiny();
        let obs = vec![0.0; 23];
        let mean = p.act(&obs, 1.0, true, &mut NpRandom::from_seed(0)).unwrap();
        let spread = |t: f32| -> f64 {
            let mut r = NpRandom::from_seed(5);
            (0..2000)
                .map(|_| {
                    let a = p.act(&obs, t, false, &mut r).unwrap();
                    ((a[0] - mean[0]) as f64).powi(2)
                })
                .sum::<f64>()
                / 2000.0
        };
        let (s1, s2) = (spread(1.0).sqrt(), spread(0.33).sqrt());
        let sigma = (-0.5f64).exp();
        assert!((s1 / sigma - 1.0).abs() < 0.08, "{s1}");
        assert!((s2 / (0.33 * sigma) - 1.0).abs() < 0.08, "{s2}");
    }
}
