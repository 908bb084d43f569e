//! Policies on candle: the Gaussian MLP of the paper's Pusher model (obs -> 256 ReLU -> 256 ReLU
//! -> action mean, one learnable state-independent log-std), its checkpoints, and sampling with
//! a temperature.
//!
//! Weights are initialised from pairlab's own seeded generator (PyTorch's `nn.Linear` law:
//! U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases), so a seed gives the same network.
//! Checkpoints are a directory with `model.safetensors` (tensor names in docs/formats.md) and
//! `config.json`.

pub mod gru;

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::sim::rng::NpRandom;
use crate::sim::{EnvId, EnvSpec, HumanoidObs};

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("tensor: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {source}")]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a pairlab policy config: {source}")]
    Config {
        path: std::path::PathBuf,
        source: serde_json::Error,
    },
    #[error("checkpoint {path}: {problem}")]
    Checkpoint {
        path: std::path::PathBuf,
        problem: String,
    },
    #[error("{env} has a discrete action space; the Gaussian MLP needs a Box space")]
    Discrete { env: EnvId },
    #[error("observation has {got} entries, the policy takes {want}")]
    ObsSize { got: usize, want: usize },
}

/// What a checkpoint's `config.json` holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyConfig {
    /// Always `"gaussian_mlp"` for now.
    pub arch: String,
    pub env_id: EnvId,
    #[serde(default)]
    pub obs_layout: HumanoidObs,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub hidden: Vec<usize>,
    /// Hidden-layer nonlinearity: `relu` (the paper's BC model) or `tanh` (PPO's actor).
    #[serde(default)]
    pub activation: Activation,
    /// Per-dimension observation normalisation `(obs - mean) / std`, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obs_norm: Option<ObsNorm>,
    /// The mean squashed into the action bounds, `mid + half * tanh(x)` of the last layer's
    /// output `x` (SAC's deterministic actor); absent: the last layer's output is the mean.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tanh_mean: Option<TanhBounds>,
    /// Where the weights came from (free-form: command, data, seed, epochs...).
    #[serde(default)]
    pub provenance: serde_json::Value,
}

/// `clamp((obs - mean) / std, -clip, clip)`, as Stable-Baselines3's VecNormalize does: a
/// dimension that barely varied in the data cannot blow the network's input up later.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    #[default]
    Relu,
    Tanh,
}

/// Box bounds for [`PolicyConfig::tanh_mean`]: `mid = (high + low) / 2`, `half = (high - low) / 2`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TanhBounds {
    pub low: Vec<f32>,
    pub high: Vec<f32>,
}

impl TanhBounds {
    /// `(mid, half)` per dimension, in f32 as every user of the bounds computes them.
    pub fn mid_half(&self) -> (Vec<f32>, Vec<f32>) {
        self.low
            .iter()
            .zip(&self.high)
            .map(|(l, h)| ((h + l) * 0.5, (h - l) * 0.5))
            .unzip()
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObsNorm {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    #[serde(default = "default_clip")]
    pub clip: f32,
}

fn default_clip() -> f32 {
    10.0
}

/// The Gaussian MLP policy. Parameters are candle `Var`s, so training can take gradients.
pub struct GaussianMlp {
    pub config: PolicyConfig,
    /// (weight [out, in], bias [out]) per layer, the last one being the mean head.
    layers: Vec<(Var, Var)>,
    log_std: Var,
    norm: Option<Normaliser>,
    /// `(mid [1, act], half [1, act])` when `config.tanh_mean` is set.
    squash: Option<(Tensor, Tensor)>,
    device: Device,
}

impl GaussianMlp {
    /// A fresh network for `spec` with `hidden` layers, weights drawn from `seed`.
    pub fn new(
        spec: EnvSpec,
        hidden: &[usize],
        log_std_init: f32,
        seed: u64,
    ) -> Result<Self, PolicyError> {
        let dims = spec.dims();
        let act_dim = dims.action.ok_or(PolicyError::Discrete { env: spec.id })?;
        let device = Device::Cpu;
        let mut rng = NpRandom::from_seed(seed);
        let mut sizes = vec![dims.obs];
        sizes.extend_from_slice(hidden);
        sizes.push(act_dim);
        let mut layers = Vec::new();
        for w in sizes.windows(2) {
            let (fan_in, out) = (w[0], w[1]);
            let bound = 1.0 / (fan_in as f64).sqrt();
            let mut draw = |n: usize| -> Vec<f32> {
                (0..n).map(|_| rng.uniform(-bound, bound) as f32).collect()
            };
            let weight = Tensor::from_vec(draw(out * fan_in), (out, fan_in), &device)?;
            let bias = Tensor::from_vec(draw(out), out, &device)?;
            layers.push((Var::from_tensor(&weight)?, Var::from_tensor(&bias)?));
        }
        let log_std = Var::from_tensor(&Tensor::full(log_std_init, act_dim, &device)?)?;
        Ok(GaussianMlp {
            config: PolicyConfig {
                arch: "gaussian_mlp".into(),
                env_id: spec.id,
                obs_layout: spec.humanoid_obs,
                obs_dim: dims.obs,
                act_dim,
                hidden: hidden.to_vec(),
                activation: Activation::Relu,
                obs_norm: None,
                tanh_mean: None,
                provenance: serde_json::json!({ "init_seed": seed }),
            },
            layers,
            log_std,
            norm: None,
            squash: None,
            device,
        })
    }

    /// A policy from given parameters: `layers` as (weight [out, in], bias [out]), shapes as
    /// `config` says (checked).
    pub fn from_parts(
        config: PolicyConfig,
        layers: Vec<(Var, Var)>,
        log_std: Var,
    ) -> Result<Self, PolicyError> {
        let mut sizes = vec![config.obs_dim];
        sizes.extend_from_slice(&config.hidden);
        sizes.push(config.act_dim);
        let ok = layers.len() + 1 == sizes.len()
            && layers.iter().zip(sizes.windows(2)).all(|((w, b), s)| {
                w.as_tensor().dims() == [s[1], s[0]] && b.as_tensor().dims() == [s[1]]
            })
            && log_std.as_tensor().dims() == [config.act_dim];
        if !ok {
            return Err(PolicyError::Checkpoint {
                path: "(in memory)".into(),
                problem: "layer shapes do not fit the config".into(),
            });
        }
        let norm = config.obs_norm.clone();
        let squash =
            squash_tensors(&config, &Device::Cpu).map_err(|problem| PolicyError::Checkpoint {
                path: "(in memory)".into(),
                problem,
            })?;
        let mut p = GaussianMlp {
            config,
            layers,
            log_std,
            norm: None,
            squash,
            device: Device::Cpu,
        };
        if let Some(n) = norm {
            p.set_obs_norm(n)?;
        }
        Ok(p)
    }

    /// Sets the observation normalisation used by every forward pass.
    pub fn set_obs_norm(&mut self, norm: ObsNorm) -> Result<(), PolicyError> {
        self.norm = Some(Normaliser::new(&norm, self.config.obs_dim, &self.device)?);
        self.config.obs_norm = Some(norm);
        Ok(())
    }

    pub fn spec(&self) -> EnvSpec {
        EnvSpec {
            id: self.config.env_id,
            humanoid_obs: self.config.obs_layout,
        }
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Every trainable parameter.
    pub fn vars(&self) -> Vec<Var> {
        let mut v: Vec<Var> = self
            .layers
            .iter()
            .flat_map(|(w, b)| [w.clone(), b.clone()])
            .collect();
        v.push(self.log_std.clone());
        v
    }

    pub fn log_std(&self) -> &Tensor {
        self.log_std.as_tensor()
    }

    /// Action means for a batch of observations `[N, obs_dim]` (f32).
    pub fn mean(&self, obs: &Tensor) -> Result<Tensor, PolicyError> {
        let mut x = match &self.norm {
            Some(n) => n.apply(obs)?,
            None => obs.clone(),
        };
        let last = self.layers.len() - 1;
        for (i, (w, b)) in self.layers.iter().enumerate() {
            x = x
                .matmul(&w.as_tensor().t()?)?
                .broadcast_add(b.as_tensor())?;
            if i < last {
                x = match self.config.activation {
                    Activation::Relu => x.relu()?,
                    Activation::Tanh => x.tanh()?,
                };
            }
        }
        if let Some((mid, half)) = &self.squash {
            x = x.tanh()?.broadcast_mul(half)?.broadcast_add(mid)?;
        }
        Ok(x)
    }

    /// Gaussian log-density of `actions` `[N, act_dim]` under the policy at `obs`, per row `[N]`.
    pub fn log_prob(&self, obs: &Tensor, actions: &Tensor) -> Result<Tensor, PolicyError> {
        Ok(gaussian_log_prob(
            &self.mean(obs)?,
            self.log_std.as_tensor(),
            actions,
        )?)
    }

    /// One action for one observation: the mean (`deterministic`), or mean + temperature *
    /// std * N(0, 1) with the normal draws taken from `rng`.
    pub fn act(
        &self,
        obs: &[f64],
        temperature: f32,
        deterministic: bool,
        rng: &mut NpRandom,
    ) -> Result<Vec<f32>, PolicyError> {
        if obs.len() != self.config.obs_dim {
            return Err(PolicyError::ObsSize {
                got: obs.len(),
                want: self.config.obs_dim,
            });
        }
        let o: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
        let o = Tensor::from_vec(o, (1, self.config.obs_dim), &self.device)?;
        let mean: Vec<f32> = self.mean(&o)?.flatten_all()?.to_vec1()?;
        if deterministic {
            return Ok(mean);
        }
        let log_std: Vec<f32> = self.log_std.as_tensor().to_vec1()?;
        Ok(perturb(&mean, &log_std, temperature, rng))
    }

    /// Writes `dir/model.safetensors` and `dir/config.json`.
    pub fn save(&self, dir: &Path) -> Result<(), PolicyError> {
        let mut tensors: HashMap<String, Tensor> = HashMap::new();
        for (i, (w, b)) in self.layers.iter().enumerate() {
            tensors.insert(format!("mlp.{i}.weight"), w.as_tensor().clone());
            tensors.insert(format!("mlp.{i}.bias"), b.as_tensor().clone());
        }
        tensors.insert("log_std".into(), self.log_std.as_tensor().clone());
        write_checkpoint(dir, &tensors, &self.config)
    }

    /// Reads a checkpoint directory written by [`GaussianMlp::save`], checking every shape.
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
        let device = Device::Cpu;
        let mut tensors = read_tensors(dir)?;
        let mut take = |name: String, shape: &[usize]| take_var(dir, &mut tensors, name, shape);
        let mut sizes = vec![config.obs_dim];
        sizes.extend_from_slice(&config.hidden);
        sizes.push(config.act_dim);
        let mut layers = Vec::new();
        for (i, w) in sizes.windows(2).enumerate() {
            layers.push((
                take(format!("mlp.{i}.weight"), &[w[1], w[0]])?,
                take(format!("mlp.{i}.bias"), &[w[1]])?,
            ));
        }
        let log_std = take("log_std".into(), &[config.act_dim])?;
        let norm = config.obs_norm.clone();
        let squash = squash_tensors(&config, &device).map_err(bad)?;
        let mut p = GaussianMlp {
            config,
            layers,
            log_std,
            norm: None,
            squash,
            device,
        };
        if let Some(n) = norm {
            if n.mean.len() != p.config.obs_dim || n.std.len() != p.config.obs_dim {
                return Err(bad("obs_norm sizes do not fit obs_dim".into()));
            }
            p.set_obs_norm(n)?;
        }
        Ok(p)
    }
}

/// Any policy checkpoint: what rollouts and evaluation act with.
pub enum Policy {
    Mlp(GaussianMlp),
    Gru(gru::GaussianGru),
}

impl Policy {
    /// Loads a checkpoint directory of either architecture.
    pub fn load(dir: &Path) -> Result<Self, PolicyError> {
        match read_config(dir)?.arch.as_str() {
            "gaussian_gru" => Ok(Policy::Gru(gru::GaussianGru::load(dir)?)),
            _ => Ok(Policy::Mlp(GaussianMlp::load(dir)?)),
        }
    }

    pub fn config(&self) -> &PolicyConfig {
        match self {
            Policy::Mlp(p) => &p.config,
            Policy::Gru(p) => &p.config,
        }
    }

    pub fn spec(&self) -> EnvSpec {
        match self {
            Policy::Mlp(p) => p.spec(),
            Policy::Gru(p) => p.spec(),
        }
    }

    /// The recurrent state at the start of an episode (empty for an MLP).
    pub fn initial_state(&self) -> Vec<f32> {
        match self {
            Policy::Mlp(_) => Vec::new(),
            Policy::Gru(p) => vec![0.0; p.hidden()],
        }
    }

    /// One action; `state` is the episode's recurrent state, advanced in place.
    pub fn act(
        &self,
        obs: &[f64],
        state: &mut Vec<f32>,
        temperature: f32,
        deterministic: bool,
        rng: &mut NpRandom,
    ) -> Result<Vec<f32>, PolicyError> {
        match self {
            Policy::Mlp(p) => p.act(obs, temperature, deterministic, rng),
            Policy::Gru(p) => p.act(obs, state, temperature, deterministic, rng),
        }
    }

    pub fn config_mut(&mut self) -> &mut PolicyConfig {
        match self {
            Policy::Mlp(p) => &mut p.config,
            Policy::Gru(p) => &mut p.config,
        }
    }

    /// Every trainable parameter.
    pub fn vars(&self) -> Vec<Var> {
        match self {
            Policy::Mlp(p) => p.vars(),
            Policy::Gru(p) => p.vars(),
        }
    }

    /// The state-independent log standard deviation `[act_dim]`.
    pub fn log_std(&self) -> &Tensor {
        match self {
            Policy::Mlp(p) => p.log_std(),
            Policy::Gru(p) => p.log_std(),
        }
    }

    pub fn save(&self, dir: &Path) -> Result<(), PolicyError> {
        match self {
            Policy::Mlp(p) => p.save(dir),
            Policy::Gru(p) => p.save(dir),
        }
    }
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

/// Writes `dir/model.safetensors` and `dir/config.json`, each atomically.
pub(crate) fn write_checkpoint(
    dir: &Path,
    tensors: &HashMap<String, Tensor>,
    config: &PolicyConfig,
) -> Result<(), PolicyError> {
    let io = |path: &Path, source| PolicyError::Io {
        path: path.to_path_buf(),
        source,
    };
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let weights = dir.join("model.safetensors");
    let tmp = dir.join(".model.safetensors.partial");
    candle_core::safetensors::save(tensors, &tmp)?;
    std::fs::rename(&tmp, &weights).map_err(|e| io(&weights, e))?;
    let path = dir.join("config.json");
    let tmp = dir.join(".config.json.partial");
    let text = serde_json::to_vec_pretty(config).expect("config serialises");
    std::fs::write(&tmp, text).map_err(|e| io(&tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| io(&path, e))
}

/// Reads and checks `dir/config.json` (sizes against the env).
pub(crate) fn read_config(dir: &Path) -> Result<PolicyConfig, PolicyError> {
    let path = dir.join("config.json");
    let text = std::fs::read(&path).map_err(|source| PolicyError::Io {
        path: path.clone(),
        source,
    })?;
    let config: PolicyConfig =
        serde_json::from_slice(&text).map_err(|source| PolicyError::Config { path, source })?;
    let spec = EnvSpec {
        id: config.env_id,
        humanoid_obs: config.obs_layout,
    };
    let dims = spec.dims();
    if dims.obs != config.obs_dim || dims.action != Some(config.act_dim) {
        return Err(PolicyError::Checkpoint {
            path: dir.to_path_buf(),
            problem: format!(
                "config sizes obs {} / action {} do not fit {}",
                config.obs_dim, config.act_dim, config.env_id
            ),
        });
    }
    Ok(config)
}

pub(crate) fn read_tensors(dir: &Path) -> Result<HashMap<String, Tensor>, PolicyError> {
    let bad = |problem: String| PolicyError::Checkpoint {
        path: dir.to_path_buf(),
        problem,
    };
    let tensors = candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu)
        .map_err(|e| bad(format!("model.safetensors: {e}")))?;
    // Every weight finite: a NaN would make every action NaN.
    for (name, t) in &tensors {
        let v = t
            .flatten_all()
            .and_then(|t| t.to_dtype(candle_core::DType::F64))
            .and_then(|t| t.to_vec1::<f64>())
            .map_err(|e| bad(format!("model.safetensors: {name}: {e}")))?;
        if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
            return Err(bad(format!(
                "model.safetensors: {name}[{i}] is {x}, not a finite number"
            )));
        }
    }
    Ok(tensors)
}

/// Takes tensor `name` of exactly `shape` (f32) out of a loaded checkpoint.
pub(crate) fn take_var(
    dir: &Path,
    tensors: &mut HashMap<String, Tensor>,
    name: String,
    shape: &[usize],
) -> Result<Var, PolicyError> {
    let bad = |problem: String| PolicyError::Checkpoint {
        path: dir.to_path_buf(),
        problem,
    };
    let tensor = tensors
        .remove(&name)
        .ok_or_else(|| bad(format!("no tensor {name}")))?;
    if tensor.dims() != shape || tensor.dtype() != DType::F32 {
        return Err(bad(format!(
            "{name} is {:?} {:?}, expected {shape:?} f32",
            tensor.dims(),
            tensor.dtype()
        )));
    }
    Ok(Var::from_tensor(&tensor)?)
}

/// A standard normal draw (Box-Muller on two uniform doubles from `rng`).
/// A sampled action from the mean: `mean + temperature * exp(log_std) * N(0, 1)`, one normal
/// draw from `rng` per dimension in order (what every Gaussian policy's `act` does).
pub fn perturb(mean: &[f32], log_std: &[f32], temperature: f32, rng: &mut NpRandom) -> Vec<f32> {
    mean.iter()
        .zip(log_std)
        .map(|(m, ls)| m + temperature * ls.exp() * standard_normal(rng) as f32)
        .collect()
}

pub fn standard_normal(rng: &mut NpRandom) -> f64 {
    let u1 = 1.0 - rng.next_f64(); // (0, 1]: ln is finite
    let u2 = rng.next_f64();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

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
