//! What a checkpoint directory holds and how it is read and written: `config.json` (a
//! [`PolicyConfig`]) and `model.safetensors`, the policy's [`VarMap`] under the tensor names of
//! docs/formats.md. Reading checks every name, shape, dtype and value before a network is built.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use super::PolicyError;
use crate::sim::{EnvId, EnvSpec, HumanoidObs};

/// What a checkpoint's `config.json` holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyConfig {
    /// `"gaussian_mlp"` or `"gaussian_gru"`.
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

impl PolicyConfig {
    pub fn spec(&self) -> EnvSpec {
        EnvSpec {
            id: self.env_id,
            humanoid_obs: self.obs_layout,
        }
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

/// Reads and checks `dir/config.json` (sizes against the env).
pub fn read_config(dir: &Path) -> Result<PolicyConfig, PolicyError> {
    let path = dir.join("config.json");
    let text = std::fs::read(&path).map_err(|source| PolicyError::Io {
        path: path.clone(),
        source,
    })?;
    let config: PolicyConfig =
        serde_json::from_slice(&text).map_err(|source| PolicyError::Config { path, source })?;
    let dims = config.spec().dims();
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
