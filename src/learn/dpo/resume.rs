//! A DPO run's state after an epoch: everything [`super::train_dpo_resumable`] needs to go on
//! from there exactly as if it never stopped (the trained weights, the optimizer's moments and
//! step count, the sampler's RNG and the shuffled order, the history and the kept epoch's
//! weights), as one safetensors file whose metadata holds the numbers. `key` names the run it
//! belongs to (settings, pairs, base): a state of another run is refused, by name.

use std::collections::HashMap;

use candle_core::{Device, Tensor};

use super::DpoEpoch;
use crate::learn::adamw::AdamState;

/// Spelled in the file's metadata; another spelling is not a DPO state.
const FORMAT: &str = "pairlab-dpo-state-1";

pub struct DpoState {
    /// The run: settings, pairs and base, hashed ([`super::run_key`]).
    pub key: String,
    /// The last epoch done (the next one to run is `epoch + 1`).
    pub epoch: usize,
    pub rng: [u64; 4],
    pub train_idx: Vec<usize>,
    pub history: Vec<DpoEpoch>,
    pub best_score: f64,
    pub best_epoch: usize,
    pub best: Vec<Tensor>,
    pub net: Vec<Tensor>,
    pub opt: AdamState,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct Meta {
    format: String,
    key: String,
    epoch: usize,
    rng: [u64; 4],
    train_idx: Vec<usize>,
    history: Vec<DpoEpoch>,
    best_score: f64,
    best_epoch: usize,
    step_t: usize,
    vars: usize,
    moments: usize,
}

impl DpoState {
    pub fn to_bytes(&self) -> Result<Vec<u8>, String> {
        let meta = Meta {
            format: FORMAT.into(),
            key: self.key.clone(),
            epoch: self.epoch,
            rng: self.rng,
            train_idx: self.train_idx.clone(),
            history: self.history.clone(),
            best_score: self.best_score,
            best_epoch: self.best_epoch,
            step_t: self.opt.step_t,
            vars: self.net.len(),
            moments: self.opt.m.len(),
        };
        let mut tensors: Vec<(String, &Tensor)> = Vec::new();
        for (name, ts) in [
            ("net", &self.net),
            ("best", &self.best),
            ("m", &self.opt.m),
            ("v", &self.opt.v),
        ] {
            for (i, t) in ts.iter().enumerate() {
                tensors.push((format!("{name}.{i:04}"), t));
            }
        }
        let info = HashMap::from([(
            "pairlab".to_string(),
            serde_json::to_string(&meta).map_err(|e| e.to_string())?,
        )]);
        safetensors::serialize(tensors, Some(info)).map_err(|e| e.to_string())
    }

    /// Reads a state, which must be of run `key`.
    pub fn from_bytes(bytes: &[u8], key: &str) -> Result<DpoState, String> {
        let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| format!("not a safetensors file: {e}"))?;
        let meta: Meta = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get("pairlab"))
            .ok_or("no pairlab metadata: not a DPO state")
            .and_then(|s| serde_json::from_str(s).map_err(|_| "unreadable pairlab metadata"))?;
        if meta.format != FORMAT {
            return Err(format!("format {:?}, expected {FORMAT:?}", meta.format));
        }
        if meta.key != key {
            return Err(
                "it is of another run (other settings, pairs or base than this job's)".into(),
            );
        }
        let mut all = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)
            .map_err(|e| format!("its tensors: {e}"))?;
        let mut take = |name: &str, n: usize| -> Result<Vec<Tensor>, String> {
            (0..n)
                .map(|i| {
                    all.remove(&format!("{name}.{i:04}"))
                        .ok_or_else(|| format!("tensor {name}.{i:04} is missing"))
                })
                .collect()
        };
        let net = take("net", meta.vars)?;
        let best = take("best", meta.vars)?;
        let m = take("m", meta.moments)?;
        let v = take("v", meta.moments)?;
        Ok(DpoState {
            key: meta.key,
            epoch: meta.epoch,
            rng: meta.rng,
            train_idx: meta.train_idx,
            history: meta.history,
            best_score: meta.best_score,
            best_epoch: meta.best_epoch,
            best,
            net,
            opt: AdamState {
                step_t: meta.step_t,
                m,
                v,
            },
        })
    }
}
