//! Policies on candle: a Gaussian over actions whose mean comes from a network, a Gaussian MLP
//! ([`GaussianMlp`], the paper's Pusher model) or a Gaussian GRU ([`gru::GaussianGru`], its
//! Humanoid model), each with one learnable state-independent log-std; their checkpoints; and
//! sampling with a temperature.
//!
//! A network is a struct of `candle_nn` layers built through a `VarBuilder` over its own
//! `VarMap`: the VarMap is what optimizers train (`vars()`) and what `model.safetensors` holds
//! (tensor names in docs/formats.md). Checkpoints are a directory with `model.safetensors` and
//! `config.json`.
//!
//! - [`checkpoint`]: the config, reading and writing a checkpoint directory;
//! - [`gaussian`]: log-density, sampling, normal draws, initialisation, observation normaliser;
//! - [`mlp`]: the Gaussian MLP and its `Linear` stack;
//! - [`gru`]: the Gaussian GRU.

pub mod checkpoint;
pub mod gaussian;
pub mod gru;
pub mod mlp;

use std::path::Path;

use candle_core::{Tensor, Var};
use candle_nn::VarMap;

pub use checkpoint::{Activation, ObsNorm, PolicyConfig, TanhBounds, read_config};
pub use gaussian::{gaussian_log_prob, perturb, standard_normal};
pub use mlp::GaussianMlp;

use crate::sim::rng::NpRandom;
use crate::sim::{EnvId, EnvSpec};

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
    #[error("{env} has a discrete action space; a Gaussian policy needs a Box space")]
    Discrete { env: EnvId },
    #[error("observation has {got} entries, the policy takes {want}")]
    ObsSize { got: usize, want: usize },
}

/// What every Gaussian policy is, whatever computes its mean: rollouts, evaluation and
/// training use policies through this (or through [`Policy`], which derefs to it).
pub trait GaussianPolicy {
    fn config(&self) -> &PolicyConfig;
    fn config_mut(&mut self) -> &mut PolicyConfig;
    /// The named parameters: what `model.safetensors` holds.
    fn varmap(&self) -> &VarMap;
    /// The state-independent log standard deviation `[act_dim]`.
    fn log_std(&self) -> &Tensor;
    /// Sets the observation normalisation used by every forward pass.
    fn set_obs_norm(&mut self, norm: ObsNorm) -> Result<(), PolicyError>;
    /// The recurrent state at the start of an episode (empty for an MLP).
    fn initial_state(&self) -> Vec<f32>;
    /// One action for one observation: the mean (`deterministic`), or mean + temperature *
    /// std * N(0, 1) with the normal draws taken from `rng`; `state` is the episode's
    /// recurrent state, advanced in place.
    fn act(
        &self,
        obs: &[f64],
        state: &mut Vec<f32>,
        temperature: f32,
        deterministic: bool,
        rng: &mut NpRandom,
    ) -> Result<Vec<f32>, PolicyError>;

    fn spec(&self) -> EnvSpec {
        self.config().spec()
    }

    /// Every trainable parameter, in name order.
    fn vars(&self) -> Vec<Var> {
        checkpoint::sorted_vars(self.varmap())
    }

    /// Writes `dir/model.safetensors` and `dir/config.json`.
    fn save(&self, dir: &Path) -> Result<(), PolicyError> {
        checkpoint::write_checkpoint(dir, self.varmap(), self.config())
    }
}

/// Any policy checkpoint: what rollouts and evaluation act with. It derefs to
/// [`GaussianPolicy`]; match on it for what only one architecture has.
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
}

impl std::ops::Deref for Policy {
    type Target = dyn GaussianPolicy;

    fn deref(&self) -> &Self::Target {
        match self {
            Policy::Mlp(p) => p,
            Policy::Gru(p) => p,
        }
    }
}

impl std::ops::DerefMut for Policy {
    fn deref_mut(&mut self) -> &mut Self::Target {
        match self {
            Policy::Mlp(p) => p,
            Policy::Gru(p) => p,
        }
    }
}
