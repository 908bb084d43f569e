//! The categorical MLP: PPO's actor for Discrete action spaces (CartPole-v1). The same [`Mlp`]
//! stack as the Gaussian MLP, its last layer giving one logit per action; no log-std. Acting
//! greedily takes the most likely action (the logits' argmax); sampling draws from
//! `softmax(logits / temperature)` with one uniform draw from the episode's seeded generator
//! per step, exactly as PPO samples while it trains.
//!
//! Tensor names: `mlp.{i}.weight`, `mlp.{i}.bias` (as the Gaussian MLP's, without `log_std`);
//! `config.json` says `"arch": "categorical_mlp"`, `"format_version": 2` and `act_dim` = the
//! number of actions.

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

use super::checkpoint::{
    ARCH_CATEGORICAL_MLP, CHECKPOINT_FORMAT, Layout, read_config, read_varmap, sorted_vars,
    varmap_of, write_checkpoint,
};
use super::gaussian::{Normaliser, normalise, obs_row};
use super::mlp::Mlp;
use super::{Activation, ObsNorm, PolicyConfig, PolicyError};
use crate::sim::rng::NpRandom;
use crate::sim::{ActionSpace, EnvSpec};

/// A policy over `act_dim` discrete actions: logits from an MLP over a [`VarMap`] that
/// training optimises and checkpoints save.
pub struct CategoricalMlp {
    pub config: PolicyConfig,
    varmap: VarMap,
    mlp: Mlp,
    norm: Option<Normaliser>,
    device: Device,
}

impl CategoricalMlp {
    /// A fresh network whose layers are drawn by `init` (called with each tensor's name and
    /// shape in [`CategoricalMlp::layout`] order), e.g. PPO's orthogonal initialisation.
    pub fn with_init(
        spec: EnvSpec,
        hidden: &[usize],
        activation: Activation,
        mut init: impl FnMut(&str, &[usize]) -> candle_core::Result<Tensor>,
    ) -> Result<Self, PolicyError> {
        let env = spec.build().map_err(|e| PolicyError::Checkpoint {
            path: "(in memory)".into(),
            problem: e.to_string(),
        })?;
        let ActionSpace::Discrete(n) = env.action_space() else {
            return Err(PolicyError::NotDiscrete { env: spec.id });
        };
        let config = PolicyConfig {
            format_version: Some(CHECKPOINT_FORMAT),
            arch: ARCH_CATEGORICAL_MLP.into(),
            env_id: spec.id,
            obs_layout: spec.humanoid_obs,
            obs_dim: env.obs_dim(),
            act_dim: n as usize,
            hidden: hidden.to_vec(),
            activation,
            obs_norm: None,
            tanh_mean: None,
            provenance: serde_json::Value::Null,
        };
        let tensors = Self::layout(&config)
            .into_iter()
            .map(|(name, shape)| Ok((name.clone(), init(&name, &shape)?)))
            .collect::<Result<Vec<_>, PolicyError>>()?;
        Self::from_varmap(config, varmap_of(tensors)?)
    }

    /// The checkpoint's tensors for `config`: `mlp.{i}.weight` `[out, in]`, `mlp.{i}.bias`
    /// `[out]` per layer, the last one `act_dim` logits wide.
    pub fn layout(config: &PolicyConfig) -> Layout {
        let mut sizes = vec![config.obs_dim];
        sizes.extend_from_slice(&config.hidden);
        sizes.push(config.act_dim);
        Mlp::layout("mlp", &sizes)
    }

    fn from_varmap(config: PolicyConfig, varmap: VarMap) -> Result<Self, PolicyError> {
        let device = Device::Cpu;
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
        let mut sizes = vec![config.obs_dim];
        sizes.extend_from_slice(&config.hidden);
        sizes.push(config.act_dim);
        let mlp = Mlp::new(&sizes, config.activation, vb.pp("mlp"))?;
        let norm = config.obs_norm.clone();
        let mut p = CategoricalMlp {
            config,
            varmap,
            mlp,
            norm: None,
            device,
        };
        if let Some(n) = norm {
            p.set_obs_norm(n)?;
        }
        Ok(p)
    }

    /// Reads a checkpoint directory written by [`CategoricalMlp::save`], checking every shape.
    pub fn load(dir: &Path) -> Result<Self, PolicyError> {
        let bad = |problem: String| PolicyError::Checkpoint {
            path: dir.to_path_buf(),
            problem,
        };
        let config = read_config(dir)?;
        if config.arch != ARCH_CATEGORICAL_MLP {
            return Err(bad(format!(
                "architecture {:?}, expected {ARCH_CATEGORICAL_MLP}",
                config.arch
            )));
        }
        if config.tanh_mean.is_some() {
            return Err(bad(
                "tanh_mean bounds a Gaussian mean; a categorical policy has none".into(),
            ));
        }
        if let Some(n) = &config.obs_norm
            && (n.mean.len() != config.obs_dim || n.std.len() != config.obs_dim)
        {
            return Err(bad("obs_norm sizes do not fit obs_dim".into()));
        }
        let varmap = read_varmap(dir, &Self::layout(&config))?;
        Self::from_varmap(config, varmap)
    }

    /// Writes `dir/model.safetensors` and `dir/config.json`, each atomically.
    pub fn save(&self, dir: &Path) -> Result<(), PolicyError> {
        write_checkpoint(dir, &self.varmap, &self.config)
    }

    pub fn spec(&self) -> EnvSpec {
        self.config.spec()
    }

    /// The named parameters: what `model.safetensors` holds.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Every trainable parameter, in name order.
    pub fn vars(&self) -> Vec<Var> {
        sorted_vars(&self.varmap)
    }

    /// The layers (for their tensors in layer order).
    pub fn mlp(&self) -> &Mlp {
        &self.mlp
    }

    /// Sets the observation normalisation used by every forward pass.
    pub fn set_obs_norm(&mut self, norm: ObsNorm) -> Result<(), PolicyError> {
        self.norm = Some(Normaliser::new(&norm, self.config.obs_dim, &self.device)?);
        self.config.obs_norm = Some(norm);
        Ok(())
    }

    /// Logits `[N, act_dim]` for a batch of observations `[N, obs_dim]` (f32).
    pub fn logits(&self, obs: &Tensor) -> Result<Tensor, PolicyError> {
        Ok(self.mlp.forward(&normalise(&self.norm, obs)?)?)
    }

    /// Log-probabilities `[N]` of `actions` (`[N]` u32) and the entropies `[N]` of the
    /// distributions at `obs`.
    pub fn log_prob_entropy(
        &self,
        obs: &Tensor,
        actions: &Tensor,
    ) -> Result<(Tensor, Tensor), PolicyError> {
        let logp_all = candle_nn::ops::log_softmax(&self.logits(obs)?, 1)?;
        let logp = logp_all.gather(&actions.unsqueeze(1)?, 1)?.squeeze(1)?;
        let ent = (logp_all.exp()? * &logp_all)?.sum(1)?.neg()?;
        Ok((logp, ent))
    }

    /// One action for one observation: the most likely one (`deterministic`, or temperature
    /// 0), or a draw from `softmax(logits / temperature)` taking one uniform from `rng`.
    pub fn act(
        &self,
        obs: &[f64],
        temperature: f32,
        deterministic: bool,
        rng: &mut NpRandom,
    ) -> Result<u32, PolicyError> {
        let o = obs_row(obs, self.config.obs_dim, &self.device)?;
        let logits = self.logits(&o)?;
        if deterministic || temperature == 0.0 {
            return Ok(logits.squeeze(0)?.argmax(0)?.to_scalar::<u32>()?);
        }
        let scaled = if temperature == 1.0 {
            logits
        } else {
            logits.affine(1.0 / temperature as f64, 0.0)?
        };
        let probs: Vec<f32> = candle_nn::ops::softmax(&scaled, 1)?.squeeze(0)?.to_vec1()?;
        Ok(sample(&probs, rng))
    }
}

/// An action drawn from `probs` with one uniform draw from `rng` (inverse CDF in f32; the
/// last action if rounding leaves the sum below the draw).
pub fn sample(probs: &[f32], rng: &mut NpRandom) -> u32 {
    let u = rng.next_f64() as f32;
    let mut acc = 0.0;
    for (k, q) in probs.iter().enumerate() {
        acc += q;
        if u < acc {
            return k as u32;
        }
    }
    probs.len().saturating_sub(1) as u32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::EnvId;

    fn tiny(seed: u64) -> CategoricalMlp {
        let mut rng = NpRandom::from_seed(seed);
        CategoricalMlp::with_init(
            EnvSpec::new(EnvId::CartPoleV1),
            &[5],
            Activation::Tanh,
            |_, shape| {
                let n = shape.iter().product();
                let v: Vec<f32> = (0..n).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
                Tensor::from_vec(v, shape, &Device::Cpu)
            },
        )
        .unwrap()
    }

    #[test]
    fn greedy_is_the_argmax_and_sampling_follows_the_softmax() {
        let p = tiny(3);
        let obs = [0.02, -0.3, 0.04, 0.5];
        let o = obs_row(&obs, 4, &Device::Cpu).unwrap();
        let logits: Vec<f32> = p.logits(&o).unwrap().squeeze(0).unwrap().to_vec1().unwrap();
        let best = if logits[1] > logits[0] { 1 } else { 0 };
        let mut rng = NpRandom::from_seed(0);
        assert_eq!(p.act(&obs, 1.0, true, &mut rng).unwrap(), best);
        assert_eq!(p.act(&obs, 0.0, false, &mut rng).unwrap(), best);
        // Sampled: the frequency of action 1 is its softmax probability (at T = 1 and T = 2).
        for t in [1.0f32, 2.0] {
            let (a, b) = (logits[0] as f64 / t as f64, logits[1] as f64 / t as f64);
            let p1 = b.exp() / (a.exp() + b.exp());
            let mut rng = NpRandom::from_seed(11);
            let n = 20_000;
            let ones = (0..n)
                .filter(|_| p.act(&obs, t, false, &mut rng).unwrap() == 1)
                .count();
            let f = ones as f64 / n as f64;
            let se = (p1 * (1.0 - p1) / n as f64).sqrt();
            assert!((f - p1).abs() < 5.0 * se, "T={t}: {f} vs {p1}");
        }
        // The same generator state gives the same action.
        let draw = |s| {
            p.act(&obs, 1.0, false, &mut NpRandom::from_seed(s))
                .unwrap()
        };
        assert_eq!(
            (0..50).map(draw).collect::<Vec<_>>(),
            (0..50).map(draw).collect::<Vec<_>>()
        );
    }

    #[test]
    fn checkpoints_round_trip_and_say_what_they_are() {
        let dir = tempfile::tempdir().unwrap();
        let p = tiny(5);
        p.save(dir.path()).unwrap();
        let cfg: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("config.json")).unwrap())
                .unwrap();
        assert_eq!(cfg["arch"], "categorical_mlp");
        assert_eq!(cfg["format_version"], CHECKPOINT_FORMAT);
        assert_eq!(cfg["act_dim"], 2);
        let back = CategoricalMlp::load(dir.path()).unwrap();
        assert_eq!(back.config, p.config);
        let obs = [0.1, 0.2, -0.05, -0.4];
        let (x, y) = (
            p.logits(&obs_row(&obs, 4, &Device::Cpu).unwrap()).unwrap(),
            back.logits(&obs_row(&obs, 4, &Device::Cpu).unwrap())
                .unwrap(),
        );
        assert_eq!(
            x.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            y.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        // Saved back byte-identically.
        let again = tempfile::tempdir().unwrap();
        back.save(again.path()).unwrap();
        for f in ["config.json", "model.safetensors"] {
            assert_eq!(
                std::fs::read(dir.path().join(f)).unwrap(),
                std::fs::read(again.path().join(f)).unwrap(),
                "{f}"
            );
        }
    }

    #[test]
    fn wrong_configs_are_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        tiny(1).save(dir.path()).unwrap();
        let path = dir.path().join("config.json");
        let original: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        let with = |f: &dyn Fn(&mut serde_json::Value)| {
            let mut c = original.clone();
            f(&mut c);
            std::fs::write(&path, c.to_string()).unwrap();
            CategoricalMlp::load(dir.path()).err().unwrap().to_string()
        };
        let e = with(&|c| c["format_version"] = 3.into());
        assert!(e.contains("format_version 3"), "{e}");
        let e = with(&|c| {
            c.as_object_mut().unwrap().remove("format_version");
        });
        assert!(e.contains("needs format_version 2"), "{e}");
        let e = with(&|c| c["env_id"] = "Pusher-v5".into());
        assert!(e.contains("Pusher-v5 has a Box action space"), "{e}");
        let e = with(&|c| c["act_dim"] = 3.into());
        assert!(e.contains("action 3 do not fit CartPole-v1"), "{e}");
        let e = with(&|c| c["hidden"] = serde_json::json!([6]));
        assert!(e.contains("mlp.0.weight is [5, 4]"), "{e}");
        // A Gaussian loader refuses it too, without reading it as a Gaussian MLP.
        std::fs::write(&path, original.to_string()).unwrap();
        let e = super::super::GaussianMlp::load(dir.path()).err().unwrap();
        assert!(e.to_string().contains("expected gaussian_mlp"), "{e}");
    }
}
