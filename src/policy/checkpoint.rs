//! What a checkpoint directory holds and how it is read and written: `config.json` (a
//! [`PolicyConfig`]) and `model.safetensors`, the policy's [`VarMap`] under the tensor names of
//! docs/formats.md. Reading checks every name, shape, dtype and value before a network is built.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use super::PolicyError;
use crate::sim::{ActionSpace, EnvId, EnvSpec, HumanoidObs};

/// The newest checkpoint format this pairlab reads and writes. Format 1 (the Gaussian MLP and
/// GRU checkpoints) has no `format_version` field, and Gaussian checkpoints are still written
/// without one, so they load and save back byte-identically; format 2 added the categorical
/// MLP, whose `config.json` says `"format_version": 2` so that an older reader cannot take it
/// for a Gaussian one.
pub const CHECKPOINT_FORMAT: u32 = 2;

/// What a checkpoint's `config.json` holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyConfig {
    /// The checkpoint format ([`CHECKPOINT_FORMAT`]); absent: format 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub format_version: Option<u32>,
    /// [`ARCH_GAUSSIAN_MLP`], [`ARCH_GAUSSIAN_GRU`] or [`ARCH_CATEGORICAL_MLP`].
    pub arch: String,
    pub env_id: EnvId,
    #[serde(default)]
    pub obs_layout: HumanoidObs,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Hidden-layer widths of an MLP; the one GRU width of a GRU.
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

/// A Gaussian MLP ([`super::GaussianMlp`]): Box actions.
pub const ARCH_GAUSSIAN_MLP: &str = "gaussian_mlp";
/// A Gaussian GRU ([`super::gru::GaussianGru`]): Box actions.
pub const ARCH_GAUSSIAN_GRU: &str = "gaussian_gru";
/// A categorical MLP ([`super::CategoricalMlp`]): Discrete actions, `act_dim` of them.
pub const ARCH_CATEGORICAL_MLP: &str = "categorical_mlp";

impl PolicyConfig {
    pub fn spec(&self) -> EnvSpec {
        EnvSpec {
            id: self.env_id,
            humanoid_obs: self.obs_layout,
        }
    }

    /// A categorical policy (Discrete actions), not a Gaussian one.
    pub fn is_categorical(&self) -> bool {
        self.arch == ARCH_CATEGORICAL_MLP
    }
}

/// A hidden layer's nonlinearity.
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

/// `clamp((obs - mean) / std, -clip, clip)`, as Stable-Baselines3's VecNormalize does: a
/// dimension that barely varied in the data cannot blow the network's input up later.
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

/// A checkpoint's tensor names with their shapes, in the order they are checked (and drawn
/// when a network is initialised).
pub(crate) type Layout = Vec<(String, Vec<usize>)>;

/// A fresh [`VarMap`] holding `tensors` as trainable variables under their names.
pub(crate) fn varmap_of(tensors: Vec<(String, Tensor)>) -> Result<VarMap, PolicyError> {
    let varmap = VarMap::new();
    {
        let mut data = varmap
            .data()
            .lock()
            .expect("a fresh VarMap is not poisoned");
        for (name, t) in tensors {
            data.insert(name, Var::from_tensor(&t)?);
        }
    }
    Ok(varmap)
}

/// The variables of `varmap` in name order (a `VarMap` is a hash map: this is the one order
/// that is the same in every run).
pub(crate) fn sorted_vars(varmap: &VarMap) -> Vec<Var> {
    let data = varmap.data().lock().expect("VarMap lock");
    let mut named: Vec<(&String, &Var)> = data.iter().collect();
    named.sort_by(|a, b| a.0.cmp(b.0));
    named.into_iter().map(|(_, v)| v.clone()).collect()
}

/// Writes `dir/model.safetensors` (the VarMap) and `dir/config.json`, each atomically.
pub(crate) fn write_checkpoint(
    dir: &Path,
    varmap: &VarMap,
    config: &PolicyConfig,
) -> Result<(), PolicyError> {
    let io = |path: &Path, source| PolicyError::Io {
        path: path.to_path_buf(),
        source,
    };
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let weights = dir.join("model.safetensors");
    let tmp = dir.join(".model.safetensors.partial");
    varmap.save(&tmp)?;
    std::fs::rename(&tmp, &weights).map_err(|e| io(&weights, e))?;
    let path = dir.join("config.json");
    let tmp = dir.join(".config.json.partial");
    let text = serde_json::to_vec_pretty(config).expect("config serialises");
    std::fs::write(&tmp, text).map_err(|e| io(&tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| io(&path, e))
}

/// Reads and checks `dir/config.json`: its format version, its architecture, and its sizes
/// and kind of actions against the env.
pub fn read_config(dir: &Path) -> Result<PolicyConfig, PolicyError> {
    let path = dir.join("config.json");
    let text = std::fs::read(&path).map_err(|source| PolicyError::Io {
        path: path.clone(),
        source,
    })?;
    let config: PolicyConfig =
        serde_json::from_slice(&text).map_err(|source| PolicyError::Config { path, source })?;
    let bad = |problem: String| PolicyError::Checkpoint {
        path: dir.to_path_buf(),
        problem,
    };
    let version = config.format_version.unwrap_or(1);
    if !(1..=CHECKPOINT_FORMAT).contains(&version) {
        return Err(bad(format!(
            "format_version {version}: this pairlab reads checkpoint formats 1 to {CHECKPOINT_FORMAT}"
        )));
    }
    let categorical = match config.arch.as_str() {
        ARCH_GAUSSIAN_MLP | ARCH_GAUSSIAN_GRU => false,
        ARCH_CATEGORICAL_MLP => true,
        other => {
            return Err(bad(format!(
                "unknown architecture {other:?} (expected {ARCH_GAUSSIAN_MLP}, {ARCH_GAUSSIAN_GRU} or {ARCH_CATEGORICAL_MLP})"
            )));
        }
    };
    if categorical && version < 2 {
        return Err(bad(format!(
            "{ARCH_CATEGORICAL_MLP} needs format_version 2, the config says {version}"
        )));
    }
    if config.env_id.model().is_some() {
        // A registered model's policy: its sizes are its data's (checked against trajectories
        // and envs where it meets them), so only their sanity is checked here.
        if categorical || config.obs_dim == 0 || config.act_dim == 0 {
            return Err(bad(format!(
                "a policy for model {} needs a Gaussian head and non-zero sizes (obs {}, action {})",
                config.env_id, config.obs_dim, config.act_dim
            )));
        }
        return Ok(config);
    }
    let dims = config.spec().dims().map_err(|e| bad(e.to_string()))?;
    // A categorical head has one logit per discrete action; a Gaussian one a mean per Box
    // component.
    let actions = match (categorical, dims.action) {
        (false, Some(d)) => d,
        (true, None) => match config.spec().build() {
            Ok(env) => match env.action_space() {
                ActionSpace::Discrete(n) => n as usize,
                ActionSpace::Box { .. } => unreachable!("dims say the space is discrete"),
            },
            Err(e) => return Err(bad(e.to_string())),
        },
        (false, None) => {
            return Err(bad(format!(
                "{} {} has a discrete action space; a Gaussian policy needs a Box space",
                config.arch, config.env_id
            )));
        }
        (true, Some(_)) => {
            return Err(bad(format!(
                "{ARCH_CATEGORICAL_MLP} is for discrete actions; {} has a Box action space",
                config.env_id
            )));
        }
    };
    if dims.obs != config.obs_dim || actions != config.act_dim {
        return Err(bad(format!(
            "config sizes obs {} / action {} do not fit {}",
            config.obs_dim, config.act_dim, config.env_id
        )));
    }
    Ok(config)
}

/// Reads `dir/model.safetensors` into a [`VarMap`] holding exactly the tensors of `layout`,
/// each checked to be there, of its shape, f32 and finite.
pub(crate) fn read_varmap(dir: &Path, layout: &Layout) -> Result<VarMap, PolicyError> {
    let mut tensors = read_tensors(dir)?;
    let mut taken = Vec::with_capacity(layout.len());
    for (name, shape) in layout {
        taken.push((name.clone(), take(dir, &mut tensors, name, shape)?));
    }
    varmap_of(taken)
}

fn read_tensors(dir: &Path) -> Result<HashMap<String, Tensor>, PolicyError> {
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
            .and_then(|t| t.to_dtype(DType::F64))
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
fn take(
    dir: &Path,
    tensors: &mut HashMap<String, Tensor>,
    name: &str,
    shape: &[usize],
) -> Result<Tensor, PolicyError> {
    let bad = |problem: String| PolicyError::Checkpoint {
        path: dir.to_path_buf(),
        problem,
    };
    let tensor = tensors
        .remove(name)
        .ok_or_else(|| bad(format!("no tensor {name}")))?;
    if tensor.dims() != shape || tensor.dtype() != DType::F32 {
        return Err(bad(format!(
            "{name} is {:?} {:?}, expected {shape:?} f32",
            tensor.dims(),
            tensor.dtype()
        )));
    }
    Ok(tensor)
}
