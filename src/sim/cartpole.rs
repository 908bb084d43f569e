//! CartPole-v1 in native Rust, as `gymnasium/envs/classic_control/cartpole.py` (1.4.0): Euler
//! integration in float64, float32 observations, reward 1 on every step up to and including the
//! terminating one, 0 after it.

use super::rng::NpRandom;
use super::{Action, ActionSpace, Env, EnvId, EpisodeClock, PhysicsState, SimError, Step};

const GRAVITY: f64 = 9.8;
const MASS_CART: f64 = 1.0;
const MASS_POLE: f64 = 0.1;
const TOTAL_MASS: f64 = MASS_POLE + MASS_CART;
/// Half the pole's length.
const LENGTH: f64 = 0.5;
const POLEMASS_LENGTH: f64 = MASS_POLE * LENGTH;
const FORCE_MAG: f64 = 10.0;
const TAU: f64 = 0.02;
const THETA_THRESHOLD: f64 = 12.0 * 2.0 * std::f64::consts::PI / 360.0;
const X_THRESHOLD: f64 = 2.4;
const MAX_EPISODE_STEPS: usize = 500;
pub const REWARD_TERMS: &[&str] = &[];

#[derive(Clone, Debug)]
pub struct CartPole {
    /// x, x_dot, theta, theta_dot.
    state: [f64; 4],
    rng: NpRandom,
    clock: EpisodeClock,
    terminated_before: bool,
}

impl Default for CartPole {
    fn default() -> Self {
        Self::new()
    }
}

impl CartPole {
    pub fn new() -> Self {
        CartPole {
            state: [0.0; 4],
            rng: NpRandom::from_seed(0),
            clock: EpisodeClock::default(),
            terminated_before: false,
        }
    }
}

impl Env for CartPole {
    fn id(&self) -> EnvId {
        EnvId::CartPoleV1
    }
    fn obs_dim(&self) -> usize {
        4
    }
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete(2)
    }
    fn dt(&self) -> f64 {
        TAU
    }
    fn max_episode_steps(&self) -> usize {
        MAX_EPISODE_STEPS
    }
    fn reward_terms(&self) -> &'static [&'static str] {
        REWARD_TERMS
    }

    fn reset(&mut self, seed: u64) -> Vec<f64> {
        self.rng = NpRandom::from_seed(seed);
        for s in &mut self.state {
            *s = self.rng.uniform(-0.05, 0.05);
        }
        self.terminated_before = false;
        self.clock.reset();
        self.observe()
    }

    fn step(&mut self, action: Action<'_>) -> Result<Step, SimError> {
        let env = EnvId::CartPoleV1;
        let push_right = match action {
            Action::Discrete(0) => false,
            Action::Discrete(1) => true,
            Action::Discrete(k) => {
                return Err(SimError::ActionKind {
                    env,
                    want: "a discrete action 0 or 1",
                    got: k.to_string(),
                });
            }
            Action::Box(a) => {
                return Err(SimError::ActionKind {
                    env,
                    want: "a discrete action 0 or 1",
                    got: format!("a float vector of length {}", a.len()),
                });
            }
        };
        self.clock.check_started(env)?;
        let [x, x_dot, theta, theta_dot] = self.state;
        let force = if push_right { FORCE_MAG } else { -FORCE_MAG };
        let (sintheta, costheta) = (theta.sin(), theta.cos());
        let temp = (force + POLEMASS_LENGTH * (theta_dot * theta_dot) * sintheta) / TOTAL_MASS;
        let thetaacc = (GRAVITY * sintheta - costheta * temp)
            / (LENGTH * (4.0 / 3.0 - MASS_POLE * (costheta * costheta) / TOTAL_MASS));
        let xacc = temp - POLEMASS_LENGTH * thetaacc * costheta / TOTAL_MASS;
        self.state = [
            x + TAU * x_dot,
            x_dot + TAU * xacc,
            theta + TAU * theta_dot,
            theta_dot + TAU * thetaacc,
        ];
        let [x, _, theta, _] = self.state;
        // Written as Gymnasium writes it (a NaN state does not count as terminated there).
        #[allow(clippy::manual_range_contains)]
        let terminated = x < -X_THRESHOLD
            || x > X_THRESHOLD
            || theta < -THETA_THRESHOLD
            || theta > THETA_THRESHOLD;
        let reward = if !terminated || !self.terminated_before {
            1.0
        } else {
            0.0
        };
        self.terminated_before |= terminated;
        Ok(Step {
            obs: self.observe(),
            reward,
            terminated,
            truncated: self.clock.tick(MAX_EPISODE_STEPS),
            terms: Vec::new(),
        })
    }

    /// CartPole has no MuJoCo state: qpos is (x, theta), qvel is (x_dot, theta_dot).
    fn state(&self) -> PhysicsState {
        let [x, x_dot, theta, theta_dot] = self.state;
        PhysicsState {
            qpos: vec![x, theta],
            qvel: vec![x_dot, theta_dot],
        }
    }

    fn set_state(&mut self, state: &PhysicsState) -> Result<(), SimError> {
        super::check_state_field(EnvId::CartPoleV1, "qpos", &state.qpos, 2)?;
        super::check_state_field(EnvId::CartPoleV1, "qvel", &state.qvel, 2)?;
        self.state = [state.qpos[0], state.qvel[0], state.qpos[1], state.qvel[1]];
        Ok(())
    }

    fn snapshot(&self) -> Box<dyn Env> {
        Box::new(self.clone())
    }

    fn observe(&self) -> Vec<f64> {
        self.state.iter().map(|&s| s as f32 as f64).collect()
    }
}
