//! Simulation: the [`Env`] trait with Gymnasium 1.4.0 semantics and the three environments.
//!
//! Pusher-v5 and Humanoid-v5 run MuJoCo 3.17.0 through `mujoco-rs` and make the same calls in the
//! same order as Gymnasium's `MujocoEnv`, so a trajectory matches Gymnasium's to the last bit
//! (checked by `tests/it/parity.rs` against trajectories Gymnasium recorded). CartPole-v1 is native
//! Rust. Reset noise comes from [`rng::NpRandom`], NumPy's own generator, so `reset(seed)` gives
//! the same initial state as Gymnasium's `env.reset(seed=seed)`.

mod cartpole;
mod humanoid;
pub mod mjcf;
mod model_env;
pub mod models;
mod mujoco;
pub(crate) use mujoco::model;
mod numpy;
mod pusher;
pub mod rng;

use std::fmt;
use std::str::FromStr;

pub use cartpole::CartPole;
pub use humanoid::{Humanoid, HumanoidObs};
pub use model_env::ModelEnv;
pub use models::ModelName;
pub use pusher::Pusher;

/// The environments pairlab knows, by their Gymnasium ids, and the MuJoCo models it can render,
/// label and train on without a native env ([`models`]: Gymnasium's other models, and those a
/// data dir registers).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum EnvId {
    PusherV5,
    HumanoidV5,
    CartPoleV1,
    /// A registered model: rendered, labeled and trained on; rolled out without a reward.
    Model(ModelName),
}

impl EnvId {
    /// The native envs (Gymnasium-exact, with rewards).
    pub const ALL: [EnvId; 3] = [EnvId::PusherV5, EnvId::HumanoidV5, EnvId::CartPoleV1];

    pub fn as_str(self) -> &'static str {
        match self {
            EnvId::PusherV5 => "Pusher-v5",
            EnvId::HumanoidV5 => "Humanoid-v5",
            EnvId::CartPoleV1 => "CartPole-v1",
            EnvId::Model(m) => m.as_str(),
        }
    }

    /// The model, where this is a registered model rather than a native env.
    pub fn model(self) -> Option<ModelName> {
        match self {
            EnvId::Model(m) => Some(m),
            _ => None,
        }
    }

    /// A native env, or an error saying that `what` needs one (a registered model has no
    /// reward and no end condition).
    pub fn native(self, what: &str) -> Result<EnvId, SimError> {
        match self {
            EnvId::Model(m) => Err(SimError::NoNativeEnv {
                model: m.as_str().to_string(),
                what: what.to_string(),
            }),
            e => Ok(e),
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
    /// A native env's id, or a model name (whether it is registered is checked where the model
    /// is used: its registry is the data dir's).
    fn from_str(s: &str) -> Result<Self, SimError> {
        match EnvId::ALL.into_iter().find(|id| id.as_str() == s) {
            Some(id) => Ok(id),
            None => ModelName::parse(s).map(EnvId::Model),
        }
    }
}

impl serde::Serialize for EnvId {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.as_str())
    }
}

impl<'de> serde::Deserialize<'de> for EnvId {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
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

    /// Array sizes of this env, known without building it (checked against the models by a test).
    /// A registered model's come from its registry entry (an error where it is not registered);
    /// its observation size is that of pairlab's own rollouts (qpos then qvel).
    pub fn dims(&self) -> Result<Dims, SimError> {
        Ok(match self.id {
            EnvId::PusherV5 => Dims {
                obs: pusher::OBS_DIM,
                obs_f32: false,
                action: Some(7),
                nq: 11,
                nv: 11,
            },
            EnvId::HumanoidV5 => Dims {
                obs: self.humanoid_obs.dim(),
                obs_f32: false,
                action: Some(17),
                nq: 24,
                nv: 23,
            },
            EnvId::CartPoleV1 => Dims {
                obs: 4,
                obs_f32: true,
                action: None,
                nq: 2,
                nv: 2,
            },
            EnvId::Model(m) => {
                let i = models::info(m)?;
                Dims {
                    obs: i.obs,
                    obs_f32: false,
                    action: Some(i.nu),
                    nq: i.nq,
                    nv: i.nv,
                }
            }
        })
    }

    pub fn build(&self) -> Result<Box<dyn Env>, SimError> {
        Ok(match self.id {
            EnvId::PusherV5 => Box::new(Pusher::new()?),
            EnvId::HumanoidV5 => Box::new(Humanoid::new(self.humanoid_obs)?),
            EnvId::CartPoleV1 => Box::new(CartPole::new()),
            EnvId::Model(m) => Box::new(ModelEnv::new(m)?),
        })
    }
}

/// Sizes of an env's arrays.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    pub obs: usize,
    /// Gymnasium's observation dtype is float32 (CartPole), not float64 (the MuJoCo envs).
    pub obs_f32: bool,
    /// Components of a Box action; `None` for a discrete action.
    pub action: Option<usize>,
    pub nq: usize,
    pub nv: usize,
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
    #[error(
        "{0:?} is neither an env id (Pusher-v5, Humanoid-v5, CartPole-v1) nor a model name \
         ([A-Za-z0-9._-], up to 64 characters)"
    )]
    UnknownEnv(String),
    #[error(
        "no env or model named {name:?}; known: {known} (register one with `pairlab models add`)"
    )]
    UnknownModel { name: String, known: String },
    #[error(
        "{model} is not a native env: {what} needs one of Pusher-v5, Humanoid-v5, CartPole-v1 (a registered model, or any other name, has no reward)"
    )]
    NoNativeEnv { model: String, what: String },
    #[error("model file {path}: {reason}")]
    ModelFile { path: String, reason: String },
    #[error("{0}")]
    ModelExists(String),
    /// A model refused before or while compiling: a file reference it may not make, a size
    /// over a limit, a compile over its memory or time.
    #[error("{0}")]
    ModelRefused(String),
    #[error("{0}")]
    BadModelOptions(String),
    #[error("{env}: action has {got} components, the action space has {want}")]
    ActionLength { env: EnvId, got: usize, want: usize },
    #[error("{env}: action component {index} is {value}, which is not a finite number")]
    ActionNotFinite {
        env: EnvId,
        index: usize,
        value: f32,
    },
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
    /// Weight `w` of the reward's control cost `-w |a|^2` (0 where there is none): what the
    /// injected action noise costs by itself, `w |a - mean|^2`, is measured with it.
    fn ctrl_cost_weight(&self) -> f64 {
        0.0
    }
    /// Whether steps earn a reward (a registered model's do not: its trajectories have none).
    fn has_reward(&self) -> bool {
        true
    }
    /// Reseeds the env's RNG from `seed` and starts an episode; returns the first observation.
    fn reset(&mut self, seed: u64) -> Vec<f64>;
    fn step(&mut self, action: Action<'_>) -> Result<Step, SimError>;
    fn state(&self) -> PhysicsState;
    /// Puts the physics exactly into `state` (then recomputes derived quantities, as Gymnasium's
    /// `set_state` does with `mj_forward`). Does not change the step count.
    fn set_state(&mut self, state: &PhysicsState) -> Result<(), SimError>;
    /// The observation of the current state.
    fn observe(&self) -> Vec<f64>;
    /// A copy of this env as it is now (MuJoCo's whole `mjData`, warm start included, and the
    /// step count): stepped with the same actions, it gives the same states bit for bit.
    /// Branch pairs continue from one instead of re-simulating the shared prefix.
    fn snapshot(&self) -> Box<dyn Env>;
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

#[cfg(test)]
mod tests {
    use super::*;

    fn all_envs() -> Vec<Box<dyn Env>> {
        EnvId::ALL
            .iter()
            .map(|id| EnvSpec::new(*id).build().unwrap())
            .collect()
    }

    #[test]
    fn env_ids_parse_and_unknown_ids_are_named() {
        for id in EnvId::ALL {
            assert_eq!(id.as_str().parse::<EnvId>().unwrap(), id);
        }
        // Any other name is a model's, found (or not) in the registry where it is used.
        let hopper = "Hopper-v5".parse::<EnvId>().unwrap();
        assert_eq!(hopper.model().map(|m| m.as_str()), Some("Hopper-v5"));
        let e = "a b".parse::<EnvId>().unwrap_err();
        assert_eq!(e, SimError::UnknownEnv("a b".into()));
        assert!(e.to_string().contains("\"a b\"") && e.to_string().contains("Pusher-v5"));
        let e = EnvSpec::new("Pusher-v6".parse().unwrap())
            .build()
            .err()
            .unwrap();
        assert!(e.to_string().contains("Pusher-v6") && e.to_string().contains("Pusher-v5"));
    }

    #[test]
    fn spaces_and_limits_are_gymnasiums() {
        let p = Pusher::new().unwrap();
        assert_eq!(p.obs_dim(), 23);
        assert_eq!(
            p.action_space(),
            ActionSpace::Box {
                low: vec![-2.0; 7],
                high: vec![2.0; 7]
            }
        );
        assert!((p.dt() - 0.05).abs() < 1e-15);
        assert_eq!(p.max_episode_steps(), 100);
        let h = Humanoid::new(HumanoidObs::V5).unwrap();
        assert_eq!(h.obs_dim(), 348);
        assert_eq!(Humanoid::new(HumanoidObs::V4).unwrap().obs_dim(), 376);
        assert_eq!(h.action_space().dim(), 17);
        assert!((h.dt() - 0.015).abs() < 1e-15);
        assert_eq!(h.max_episode_steps(), 1000);
        let c = CartPole::new();
        assert_eq!(c.action_space(), ActionSpace::Discrete(2));
        assert_eq!(c.max_episode_steps(), 500);
        for mut env in all_envs() {
            assert_eq!(env.reset(3).len(), env.obs_dim(), "{}", env.id());
        }
    }

    #[test]
    fn dims_match_the_built_envs() {
        for id in EnvId::ALL {
            for layout in [HumanoidObs::V5, HumanoidObs::V4] {
                let spec = EnvSpec {
                    id,
                    humanoid_obs: layout,
                };
                let mut env = spec.build().unwrap();
                let d = spec.dims().unwrap();
                assert_eq!(env.reset(0).len(), d.obs, "{id}");
                let s = env.state();
                assert_eq!((s.qpos.len(), s.qvel.len()), (d.nq, d.nv), "{id}");
                match env.action_space() {
                    ActionSpace::Box { low, .. } => assert_eq!(Some(low.len()), d.action),
                    ActionSpace::Discrete(_) => assert_eq!(d.action, None),
                }
            }
        }
    }

    #[test]
    fn bad_actions_are_refused_with_the_reason() {
        let mut p = Pusher::new().unwrap();
        let a = [0.0f32; 7];
        assert_eq!(
            p.step(Action::Box(&a)).unwrap_err(),
            SimError::NotReset {
                env: EnvId::PusherV5
            }
        );
        p.reset(0);
        let e = p.step(Action::Box(&[0.0; 6])).unwrap_err();
        assert_eq!(
            e,
            SimError::ActionLength {
                env: EnvId::PusherV5,
                got: 6,
                want: 7
            }
        );
        assert!(e.to_string().contains("6 components") && e.to_string().contains("7"));
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut a = [0.1f32; 7];
            a[3] = bad;
            let e = p.step(Action::Box(&a)).unwrap_err();
            assert!(
                matches!(e, SimError::ActionNotFinite { index: 3, .. }),
                "{e}"
            );
        }
        assert!(matches!(
            p.step(Action::Discrete(1)).unwrap_err(),
            SimError::ActionKind { .. }
        ));
        // The refused steps changed nothing: the next good step is the first one.
        let before = p.state();
        let mut q = Pusher::new().unwrap();
        q.reset(0);
        assert_eq!(before, q.state());

        let mut c = CartPole::new();
        c.reset(0);
        assert!(
            c.step(Action::Discrete(2))
                .unwrap_err()
                .to_string()
                .contains("0 or 1")
        );
        assert!(matches!(
            c.step(Action::Box(&[1.0])).unwrap_err(),
            SimError::ActionKind { .. }
        ));
    }

    #[test]
    fn out_of_range_actions_are_not_clamped_in_the_cost() {
        // MuJoCo clamps the control to ctrlrange; Gymnasium's control cost uses the raw action.
        let mut p = Pusher::new().unwrap();
        p.reset(0);
        let s = p.step(Action::Box(&[10.0; 7])).unwrap();
        let ctrl = s.terms[1];
        assert!((ctrl - (-0.1 * 700.0)).abs() < 1e-4, "{ctrl}");
        let mut h = Humanoid::new(HumanoidObs::V5).unwrap();
        h.reset(0);
        let s = h.step(Action::Box(&[1.0; 17])).unwrap();
        assert!((s.terms[2] - (-0.1 * 17.0)).abs() < 1e-12, "{}", s.terms[2]);
    }

    #[test]
    fn bad_states_are_refused_and_good_ones_round_trip() {
        for mut env in all_envs() {
            env.reset(1);
            let s = env.state();
            let mut short = s.clone();
            short.qpos.pop();
            let e = env.set_state(&short).unwrap_err();
            assert!(
                matches!(e, SimError::StateLength { field: "qpos", .. }),
                "{e}"
            );
            let mut long = s.clone();
            long.qvel.push(0.0);
            assert!(matches!(
                env.set_state(&long).unwrap_err(),
                SimError::StateLength { field: "qvel", .. }
            ));
            let mut nan = s.clone();
            nan.qvel[0] = f64::NAN;
            assert!(matches!(
                env.set_state(&nan).unwrap_err(),
                SimError::StateNotFinite {
                    field: "qvel",
                    index: 0,
                    ..
                }
            ));
            env.set_state(&s).unwrap();
            assert_eq!(env.state(), s, "{}", env.id());
        }
    }

    #[test]
    fn set_state_resumes_an_episode_exactly() {
        // Pusher has no contacts, so qpos and qvel are its whole state: restoring a mid-episode
        // state and replaying the remaining actions gives the same steps bit for bit.
        let mut a = Pusher::new().unwrap();
        a.reset(4);
        let actions: Vec<Vec<f32>> = (0..20)
            .map(|t| (0..7).map(|j| ((t * 7 + j) as f32 * 0.37).sin()).collect())
            .collect();
        for act in &actions[..10] {
            a.step(Action::Box(act)).unwrap();
        }
        let mid = a.state();
        let rest_a: Vec<Step> = actions[10..]
            .iter()
            .map(|act| a.step(Action::Box(act)).unwrap())
            .collect();
        let mut b = Pusher::new().unwrap();
        b.reset(99);
        b.set_state(&mid).unwrap();
        for (act, sa) in actions[10..].iter().zip(&rest_a) {
            let sb = b.step(Action::Box(act)).unwrap();
            assert_eq!(sa.obs, sb.obs);
            assert_eq!(sa.reward, sb.reward);
        }
    }

    #[test]
    fn episodes_truncate_at_the_time_limit_and_humanoid_terminates_when_it_falls() {
        let mut p = Pusher::new().unwrap();
        p.reset(0);
        let zero = [0.0f32; 7];
        for t in 1..=100 {
            let s = p.step(Action::Box(&zero)).unwrap();
            assert!(!s.terminated);
            assert_eq!(s.truncated, t == 100, "step {t}");
        }
        let mut h = Humanoid::new(HumanoidObs::V5).unwrap();
        h.reset(0);
        let zero = [0.0f32; 17];
        let mut fell = None;
        for t in 0..1000 {
            let s = h.step(Action::Box(&zero)).unwrap();
            if s.terminated {
                assert_eq!(s.terms[0], 0.0, "no survival reward once unhealthy");
                fell = Some(t);
                break;
            }
            assert_eq!(s.terms[0], 5.0);
        }
        assert!(fell.is_some(), "a humanoid with zero torques falls");
        assert!(h.state().qpos[2] <= 1.0);
    }

    fn uniform_check(samples: &[f64], low: f64, high: f64, what: &str) {
        let n = samples.len() as f64;
        assert!(
            samples.iter().all(|x| (low..high).contains(x)),
            "{what}: out of range"
        );
        let mean = samples.iter().sum::<f64>() / n;
        let sd = (high - low) / 12f64.sqrt() / n.sqrt();
        assert!(
            ((mean - (low + high) / 2.0) / sd).abs() < 5.0,
            "{what}: mean {mean}"
        );
        // Ten equal bins, each within 5 sigma of n/10.
        let mut bins = [0usize; 10];
        for x in samples {
            bins[(((x - low) / (high - low)) * 10.0).min(9.0) as usize] += 1;
        }
        let expect = n / 10.0;
        for (i, b) in bins.iter().enumerate() {
            assert!(
                (*b as f64 - expect).abs() < 5.0 * (expect * 0.9).sqrt(),
                "{what}: bin {i} has {b}, expected {expect}"
            );
        }
    }

    #[test]
    fn pusher_reset_distribution() {
        let mut p = Pusher::new().unwrap();
        let init = p.sim.init_qpos();
        let (mut arm_v, mut accepted) = (Vec::new(), Vec::new());
        for seed in 0..4000 {
            p.reset(seed);
            let s = p.state();
            assert!(
                s.qpos[..7].iter().zip(&init).all(|(q, i)| q == i),
                "arm at rest"
            );
            assert_eq!(&s.qpos[9..], &[0.0, 0.0], "goal fixed");
            assert_eq!(&s.qvel[7..], &[0.0; 4], "object and goal at rest");
            arm_v.extend_from_slice(&s.qvel[..7]);
            let (c0, c1) = (s.qpos[7], s.qpos[8]);
            assert!((-0.3..0.0).contains(&c0) && (-0.2..0.2).contains(&c1));
            assert!((c0 * c0 + c1 * c1).sqrt() > 0.17, "rejection radius");
            accepted.push((c0, c1));
        }
        uniform_check(&arm_v, -0.005, 0.005, "arm qvel");
        // Uniform on the rectangle minus the half disc of radius 0.17: the share of samples with
        // c0 > -0.17 is that strip's area outside the disc over the whole accepted area.
        let half_disc = std::f64::consts::PI * 0.17 * 0.17 / 2.0;
        let area = 0.3 * 0.4 - half_disc;
        let strip = 0.17 * 0.4 - half_disc;
        let share = accepted.iter().filter(|(c0, _)| *c0 > -0.17).count() as f64 / 4000.0;
        let expect = strip / area;
        let sd = (expect * (1.0 - expect) / 4000.0).sqrt();
        assert!(
            (share - expect).abs() < 5.0 * sd,
            "share {share}, expected {expect}"
        );
        // Object world position = body offset + slide joints.
        let obs = p.reset(11);
        let s = p.state();
        assert!((obs[17] - (0.45 + s.qpos[8])).abs() < 1e-12);
        assert!((obs[18] - (-0.05 + s.qpos[7])).abs() < 1e-12);
    }

    #[test]
    fn humanoid_and_cartpole_reset_distributions() {
        let mut h = Humanoid::new(HumanoidObs::V5).unwrap();
        let init = h.sim.init_qpos();
        let (mut qn, mut vn) = (Vec::new(), Vec::new());
        for seed in 0..400 {
            h.reset(seed);
            let s = h.state();
            qn.extend(s.qpos.iter().zip(&init).map(|(q, i)| q - i));
            vn.extend_from_slice(&s.qvel);
        }
        // Every qpos entry gets noise, the quaternion included (not renormalised).
        uniform_check(&qn, -0.01 - 1e-12, 0.01 + 1e-12, "humanoid qpos noise");
        uniform_check(&vn, -0.01, 0.01, "humanoid qvel");
        let mut c = CartPole::new();
        let mut cs = Vec::new();
        for seed in 0..2000 {
            c.reset(seed);
            let s = c.state();
            cs.extend(s.qpos.iter().chain(&s.qvel));
        }
        uniform_check(&cs, -0.05, 0.05, "cartpole state");
    }

    #[test]
    fn envs_are_send() {
        fn is_send<T: Send>(_: &T) {}
        for env in all_envs() {
            is_send(&env);
        }
        let handles: Vec<_> = all_envs()
            .into_iter()
            .map(|mut env| std::thread::spawn(move || env.reset(5)))
            .collect();
        for h in handles {
            assert!(!h.join().unwrap().is_empty());
        }
    }
}
