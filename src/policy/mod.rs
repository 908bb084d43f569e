//! Policies on candle: a Gaussian over actions whose mean comes from a network, a Gaussian MLP
//! ([`GaussianMlp`], the paper's Pusher model) or a Gaussian GRU ([`gru::GaussianGru`], its
//! Humanoid model), each with one learnable state-independent log-std; a categorical MLP over
//! discrete actions ([`CategoricalMlp`], PPO's CartPole actor); their checkpoints; and sampling
//! with a temperature.
//!
//! [`Policy`] is a Gaussian checkpoint (what DPO, BC and the selection strategies need: a
//! log-std and continuous log-likelihoods); [`AnyPolicy`] is any checkpoint (what rollouts and
//! evaluation act with). Loading a categorical checkpoint as a [`Policy`] is refused by name.
//!
//! A network is a struct of `candle_nn` layers built through a `VarBuilder` over its own
//! `VarMap`: the VarMap is what optimizers train (`vars()`) and what `model.safetensors` holds
//! (tensor names in docs/formats.md). Checkpoints are a directory with `model.safetensors` and
//! `config.json`.
//!
//! - [`checkpoint`]: the config, reading and writing a checkpoint directory;
//! - [`gaussian`]: log-density, sampling, normal draws, initialisation, observation normaliser;
//! - [`mlp`]: the Gaussian MLP and its `Linear` stack;
//! - [`gru`]: the Gaussian GRU;
//! - [`categorical`]: the categorical MLP.

pub mod categorical;
pub mod checkpoint;
pub mod fused;
pub mod gaussian;
pub mod gru;
pub mod mlp;

use std::path::Path;

use candle_core::{Tensor, Var};
use candle_nn::VarMap;

pub use categorical::CategoricalMlp;
pub use checkpoint::{
    ARCH_CATEGORICAL_MLP, ARCH_GAUSSIAN_GRU, ARCH_GAUSSIAN_MLP, Activation, CHECKPOINT_FORMAT,
    ObsNorm, PolicyConfig, TanhBounds, read_config,
};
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
    #[error("{0}")]
    Env(String),
    #[error("{env} has a Box action space; a categorical policy needs a discrete one")]
    NotDiscrete { env: EnvId },
    #[error(
        "{path}: a categorical policy for {env} (discrete actions), but this needs a Gaussian policy (Box actions): DPO, BC and the selection strategies work on Gaussian policies only"
    )]
    NotGaussian {
        path: std::path::PathBuf,
        env: EnvId,
    },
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
    /// Loads a Gaussian checkpoint directory of either architecture; a categorical one is
    /// refused ([`PolicyError::NotGaussian`]).
    pub fn load(dir: &Path) -> Result<Self, PolicyError> {
        let config = read_config(dir)?;
        match config.arch.as_str() {
            ARCH_GAUSSIAN_GRU => Ok(Policy::Gru(gru::GaussianGru::load(dir)?)),
            ARCH_CATEGORICAL_MLP => Err(PolicyError::NotGaussian {
                path: dir.to_path_buf(),
                env: config.env_id,
            }),
            _ => Ok(Policy::Mlp(GaussianMlp::load(dir)?)),
        }
    }
}

/// Any policy checkpoint: a Gaussian one (Box actions) or a categorical one (Discrete).
pub enum AnyPolicy {
    Gaussian(Policy),
    Categorical(CategoricalMlp),
}

impl AnyPolicy {
    /// Loads a checkpoint directory of any architecture.
    pub fn load(dir: &Path) -> Result<Self, PolicyError> {
        if read_config(dir)?.is_categorical() {
            Ok(AnyPolicy::Categorical(CategoricalMlp::load(dir)?))
        } else {
            Ok(AnyPolicy::Gaussian(Policy::load(dir)?))
        }
    }

    pub fn as_policy_ref(&self) -> PolicyRef<'_> {
        match self {
            AnyPolicy::Gaussian(p) => PolicyRef::Gaussian(p),
            AnyPolicy::Categorical(p) => PolicyRef::Categorical(p),
        }
    }

    pub fn config(&self) -> &PolicyConfig {
        self.as_policy_ref().config()
    }

    pub fn spec(&self) -> EnvSpec {
        self.config().spec()
    }

    /// Writes `dir/model.safetensors` and `dir/config.json`.
    pub fn save(&self, dir: &Path) -> Result<(), PolicyError> {
        match self {
            AnyPolicy::Gaussian(p) => p.save(dir),
            AnyPolicy::Categorical(p) => p.save(dir),
        }
    }
}

/// A borrowed [`AnyPolicy`]: what a rollout acts with (a [`Policy`] converts into it).
#[derive(Clone, Copy)]
pub enum PolicyRef<'a> {
    Gaussian(&'a Policy),
    Categorical(&'a CategoricalMlp),
}

impl<'a> PolicyRef<'a> {
    pub fn config(&self) -> &'a PolicyConfig {
        match self {
            PolicyRef::Gaussian(p) => p.config(),
            PolicyRef::Categorical(p) => &p.config,
        }
    }

    pub fn spec(&self) -> EnvSpec {
        self.config().spec()
    }
}

impl<'a> From<&'a Policy> for PolicyRef<'a> {
    fn from(p: &'a Policy) -> Self {
        PolicyRef::Gaussian(p)
    }
}

impl<'a> From<&'a CategoricalMlp> for PolicyRef<'a> {
    fn from(p: &'a CategoricalMlp) -> Self {
        PolicyRef::Categorical(p)
    }
}

impl<'a> From<&'a AnyPolicy> for PolicyRef<'a> {
    fn from(p: &'a AnyPolicy) -> Self {
        p.as_policy_ref()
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
