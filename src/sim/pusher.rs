//! Pusher-v5, as `gymnasium/envs/mujoco/pusher_v5.py` (1.4.0) with default kwargs.

use super::mujoco::MjSim;
use super::numpy;
use super::rng::NpRandom;
use super::{
    Action, ActionSpace, Env, EnvId, EpisodeClock, PhysicsState, SimError, Step, check_box_action,
};

const FRAME_SKIP: usize = 5;
const MAX_EPISODE_STEPS: usize = 100;
const REWARD_NEAR_WEIGHT: f64 = 0.5;
const REWARD_DIST_WEIGHT: f64 = 1.0;
/// Applied in float32, as NumPy does to a float32 action (NEP 50 keeps the Python float weak).
const REWARD_CONTROL_WEIGHT: f32 = 0.1;
pub const OBS_DIM: usize = 23;
pub const REWARD_TERMS: &[&str] = &["reward_dist", "reward_ctrl", "reward_near"];

#[derive(Clone)]
pub struct Pusher {
    pub(super) sim: MjSim,
    rng: NpRandom,
    clock: EpisodeClock,
    tips_arm: usize,
    object: usize,
    goal: usize,
}

impl Pusher {
    pub fn new() -> Result<Self, SimError> {
        let sim = MjSim::new(EnvId::PusherV5, FRAME_SKIP)?;
        Ok(Pusher {
            tips_arm: sim.body("tips_arm")?,
            object: sim.body("object")?,
            goal: sim.body("goal")?,
            sim,
            rng: NpRandom::from_seed(0),
            clock: EpisodeClock::default(),
        })
    }

    fn xpos(&self, body: usize) -> [f64; 3] {
        self.sim.data.xpos()[body]
    }

    /// `_get_rew`: the three terms, with the control cost on the raw float32 action.
    fn reward(&self, action: &[f32]) -> (f64, [f64; 3]) {
        let (obj, tip, goal) = (
            self.xpos(self.object),
            self.xpos(self.tips_arm),
            self.xpos(self.goal),
        );
        let vec_1 = [obj[0] - tip[0], obj[1] - tip[1], obj[2] - tip[2]];
        let vec_2 = [obj[0] - goal[0], obj[1] - goal[1], obj[2] - goal[2]];
        let reward_near = -numpy::norm(&vec_1) * REWARD_NEAR_WEIGHT;
        let reward_dist = -numpy::norm(&vec_2) * REWARD_DIST_WEIGHT;
        // np.square(a).sum() on float32: a sequential float32 sum for 7 entries.
        let sq_sum: f32 = action.iter().fold(0.0f32, |acc, &a| acc + a * a);
        let reward_ctrl = (-sq_sum * REWARD_CONTROL_WEIGHT) as f64;
        let reward = reward_dist + reward_ctrl + reward_near;
        (reward, [reward_dist, reward_ctrl, reward_near])
    }
}

impl Env for Pusher {
    fn id(&self) -> EnvId {
        EnvId::PusherV5
    }
    fn obs_dim(&self) -> usize {
        OBS_DIM
    }
    fn action_space(&self) -> ActionSpace {
        let (low, high) = self.sim.ctrl_range();
        ActionSpace::Box { low, high }
    }
    fn dt(&self) -> f64 {
        self.sim.dt()
    }
    fn max_episode_steps(&self) -> usize {
        MAX_EPISODE_STEPS
    }
    fn reward_terms(&self) -> &'static [&'static str] {
        REWARD_TERMS
    }
    fn ctrl_cost_weight(&self) -> f64 {
        REWARD_CONTROL_WEIGHT as f64
    }

    /// `reset_model`: arm at rest, goal at its origin, the object drawn uniformly from
    /// x in [-0.3, 0), y in [-0.2, 0.2) until it is more than 0.17 from the goal; arm velocity
    /// noise U(-0.005, 0.005).
    fn reset(&mut self, seed: u64) -> Vec<f64> {
        self.rng = NpRandom::from_seed(seed);
        self.sim.reset_data();
        let mut qpos = self.sim.init_qpos();
        let cylinder = loop {
            let c0 = self.rng.uniform(-0.3, 0.0);
            let c1 = self.rng.uniform(-0.2, 0.2);
            if numpy::norm(&[c0, c1]) > 0.17 {
                break [c0, c1];
            }
        };
        let nq = qpos.len();
        qpos[nq - 4] = cylinder[0];
        qpos[nq - 3] = cylinder[1];
        qpos[nq - 2] = 0.0;
        qpos[nq - 1] = 0.0;
        let nv = self.sim.nv();
        let mut qvel = self.rng.uniform_vec(-0.005, 0.005, nv);
        for v in &mut qvel[nv - 4..] {
            *v = 0.0;
        }
        self.sim
            .set_state(&qpos, &qvel)
            .expect("reset state is built with the model's sizes");
        self.clock.reset();
        self.observe()
    }

    fn step(&mut self, action: Action<'_>) -> Result<Step, SimError> {
        let a = check_box_action(EnvId::PusherV5, action, self.sim.nu)?;
        self.clock.check_started(EnvId::PusherV5)?;
        self.sim.do_simulation(a);
        let obs = self.observe();
        let (reward, terms) = self.reward(a);
        Ok(Step {
            obs,
            reward,
            terminated: false,
            truncated: self.clock.tick(MAX_EPISODE_STEPS),
            terms: terms.to_vec(),
        })
    }

    fn state(&self) -> PhysicsState {
        self.sim.state()
    }

    fn set_state(&mut self, state: &PhysicsState) -> Result<(), SimError> {
        self.sim.set_state(&state.qpos, &state.qvel)
    }

    fn snapshot(&self) -> Box<dyn Env> {
        Box::new(self.clone())
    }

    fn observe(&self) -> Vec<f64> {
        let d = &self.sim.data;
        let mut obs = Vec::with_capacity(OBS_DIM);
        obs.extend_from_slice(&d.qpos()[..7]);
        obs.extend_from_slice(&d.qvel()[..7]);
        obs.extend_from_slice(&self.xpos(self.tips_arm));
        obs.extend_from_slice(&self.xpos(self.object));
        obs.extend_from_slice(&self.xpos(self.goal));
        obs
    }
}
