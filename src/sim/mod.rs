//! Simulation: the [`Env`] trait with Gymnasium 1.4.0 semantics and the three environments.
//!
//! Pusher-v5 and Humanoid-v5 run MuJoCo 3.17.0 through `mujoco-rs` and make the same calls in the
//! same order as Gymnasium's `MujocoEnv`, so a trajectory matches Gymnasium's to the last bit
//! (checked by `tests/parity.rs` against trajectories Gymnasium recorded). CartPole-v1 is native
//! Rust. Reset noise comes from [`rng::NpRandom`], NumPy's own generator, so `reset(seed)` gives
//! the same initial state as Gymnasium's `env.reset(seed=seed)`.

mod cartpole;
mod humanoid;
mod mujoco;
mod pusher;
pub mod rng;

use std::fmt;
use std::str::FromStr;

pub use cartpole::CartPole;
pub use humanoid::{Humanoid, HumanoidObs};
pub use pusher::Pusher;

/// The environments pairlab knows, by their Gymnasium ids.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum EnvId {
    #[serde(rename = "Pusher-v5")]
    PusherV5,
    #[serde(rename = "Humanoid-v5")]
    HumanoidV5,
    #[serde(rename = "CartPole-v1")]
    CartPoleV1,
}

impl EnvId {
    pub const ALL: [EnvId; 3] = [EnvId::PusherV5, EnvId::HumanoidV5, EnvId::CartPoleV1];

    pub fn as_str(self) -> &'static str {
        match self {
            EnvId::PusherV5 => "Pusher-v5",
            EnvId::HumanoidV5 => "Humanoid-v5",
            EnvId::CartPoleV1 => "CartPole-v1",
        }
    }
}

impl fmt::Display for EnvId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for EnvId {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, SimError> {
        EnvId::ALL
            .into_iter()
            .find(|id| id.as_str() == s)
            .ok_or_else(|| SimError::UnknownEnv(s.to_string()))
    }
}

/// Which env to build, with the options Gymnasium's defaults leave open.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct EnvSpec {
    pub id: EnvId,
    /// Humanoid only: the observation layout (348 entries by default, or v4's 376).
    #[serde(default)]
    pub humanoid_obs: HumanoidObs,
}

impl EnvSpec {
    pub fn new(id: EnvId) -> Self {
        EnvSpec {
            id,
            humanoid_obs: HumanoidObs::default(),
        }
    }

    pub fn build(&self) -> Result<Box<dyn Env>, SimError> {
        Ok(match self.id {
            EnvId::PusherV5 => Box::new(Pusher::new()?),
            EnvId::HumanoidV5 => Box::new(Humanoid::new(self.humanoid_obs)?),
            EnvId::CartPoleV1 => Box::new(CartPole::new()),
        })
    }
}

/// `gymnasium.spaces.Box` (float32) or `Discrete(n)`.
#[derive(Clone, Debug, PartialEq)]
pub enum ActionSpace {
    Box { low: Vec<f32>, high: Vec<f32> },
    Discrete(u32),
}

impl ActionSpace {
    /// Number of action components (1 for a discrete action).
    pub fn dim(&self) -> usize {
        match self {
            ActionSpace::Box { low, .. } => low.len(),
            ActionSpace::Discrete(_) => 1,
        }
    }
}

/// One action as given to [`Env::step`].
#[derive(Clone, Copy, Debug)]
pub enum Action<'a> {
    /// A float32 vector, as Gymnasium's Box action spaces hold them.
    Box(&'a [f32]),
    Discrete(u32),
}

/// The full physics state: with it, an env can be put back exactly where it was.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PhysicsState {
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
}

/// What [`Env::step`] returns (Gymnasium's `obs, reward, terminated, truncated, info`).
#[derive(Clone, Debug)]
pub struct Step {
    pub obs: Vec<f64>,
    pub reward: f64,
    pub terminated: bool,
    /// The episode hit `max_episode_steps` (Gymnasium's TimeLimit).
    pub truncated: bool,
    /// The reward terms, in the order of [`Env::reward_terms`].
    pub terms: Vec<f64>,
}

#[derive(Clone, Debug, thiserror::Error, PartialEq)]
pub enum SimError {
    #[error("unknown env id {0:?}; known ids: Pusher-v5, Humanoid-v5, CartPole-v1")]
    UnknownEnv(String),
    #[error("{env}: action has {got} components, the action space has {want}")]
    ActionLength {
        env: EnvId,
        got: usize,
        want: usize,
    },
    #[error("{env}: action component {index} is {value}, which is not a finite number")]
    ActionNotFinite { env: EnvId, index: usize, value: f32 },
    #[error("{env}: this env takes {want}, got {got}")]
    ActionKind {
        env: EnvId,
        want: &'static str,
        got: String,
    },
    #[error("{env}: {field} has {got} entries, the model has {want}")]
    StateLength {
        env: EnvId,
        field: &'static str,
        got: usize,
        want: usize,
    },
    #[error("{env}: state entry {field}[{index}] is {value}, which is not a finite number")]
    StateNotFinite {
        env: EnvId,
        field: &'static str,
        index: usize,
        value: f64,
    },
    #[error("{env}: step() called before reset()")]
    NotReset { env: EnvId },
    #[error("cannot load the MuJoCo model for {env}: {reason}")]
    Model { env: EnvId, reason: String },
}

/// An environment with Gymnasium semantics (TimeLimit included).
///
/// Stepping past `terminated` is allowed, as in Gymnasium (the physics goes on); stepping before
/// the first `reset` is an error.
pub trait Env: Send {
    fn id(&self) -> EnvId;
    fn obs_dim(&self) -> usize;
    fn action_space(&self) -> ActionSpace;
    /// Seconds of simulated time per `step` (`timestep * frame_skip`).
    fn dt(&self) -> f64;
    fn max_episode_steps(&self) -> usize;
    /// Names of the per-step reward terms, as Gymnasium's `info` keys.
    fn reward_terms(&self) -> &'static [&'static str];
    /// Reseeds the env's RNG from `seed` and starts an episode; returns the first observation.
    fn reset(&mut self, seed: u64) -> Vec<f64>;
    fn step(&mut self, action: Action<'_>) -> Result<Step, SimError>;
    fn state(&self) -> PhysicsState;
    /// Puts the physics exactly into `state` (then recomputes derived quantities, as Gymnasium's
    /// `set_state` does with `mj_forward`). Does not change the step count.
    fn set_state(&mut self, state: &PhysicsState) -> Result<(), SimError>;
    /// The observation of the current state.
    fn observe(&self) -> Vec<f64>;
}

/// Gymnasium's TimeLimit and OrderEnforcing wrappers: counts steps since reset.
#[derive(Clone, Debug, Default)]
pub(crate) struct EpisodeClock {
    started: bool,
    elapsed: usize,
}

impl EpisodeClock {
    pub(crate) fn reset(&mut self) {
        self.started = true;
        self.elapsed = 0;
    }

    pub(crate) fn check_started(&self, env: EnvId) -> Result<(), SimError> {
        if self.started {
            Ok(())
        } else {
            Err(SimError::NotReset { env })
        }
    }

    /// Counts one step; true when the time limit is reached.
    pub(crate) fn tick(&mut self, max_steps: usize) -> bool {
        self.elapsed += 1;
        self.elapsed >= max_steps
    }
}

/// Checks a continuous action against a Box space's size; NaN and infinities are refused (MuJoCo
/// would clamp an infinite control silently and propagate a NaN into the whole state).
pub(crate) fn check_box_action<'a>(
    env: EnvId,
    action: Action<'a>,
    dim: usize,
) -> Result<&'a [f32], SimError> {
    let a = match action {
        Action::Box(a) => a,
        Action::Discrete(k) => {
            return Err(SimError::ActionKind {
                env,
                want: "a float32 vector",
                got: format!("the discrete action {k}"),
            });
        }
    };
    if a.len() != dim {
        return Err(SimError::ActionLength {
            env,
            got: a.len(),
            want: dim,
        });
    }
    if let Some((index, &value)) = a.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(SimError::ActionNotFinite { env, index, value });
    }
    Ok(a)
}

pub(crate) fn check_state_field(
    env: EnvId,
    field: &'static str,
    values: &[f64],
    want: usize,
) -> Result<(), SimError> {
    if values.len() != want {
        return Err(SimError::StateLength {
            env,
            field,
            got: values.len(),
            want,
        });
    }
    if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(SimError::StateNotFinite {
            env,
            field,
            index,
            value,
        });
    }
    Ok(())
}
