//! Humanoid-v5, as `gymnasium/envs/mujoco/humanoid_v5.py` (1.4.0) with default kwargs, plus the
//! 376-entry observation layout of Humanoid-v4 that the seed paper quotes.

use super::mujoco::MjSim;
use super::numpy;
use super::rng::NpRandom;
use super::{
    Action, ActionSpace, Env, EnvId, EpisodeClock, PhysicsState, SimError, Step, check_box_action,
};

const FRAME_SKIP: usize = 5;
const MAX_EPISODE_STEPS: usize = 1000;
const FORWARD_REWARD_WEIGHT: f64 = 1.25;
const CTRL_COST_WEIGHT: f64 = 0.1;
const CONTACT_COST_WEIGHT: f64 = 5e-7;
const CONTACT_COST_MAX: f64 = 10.0;
const HEALTHY_REWARD: f64 = 5.0;
const HEALTHY_Z: (f64, f64) = (1.0, 2.0);
const RESET_NOISE_SCALE: f64 = 0.01;
pub const REWARD_TERMS: &[&str] = &[
    "reward_survive",
    "reward_forward",
    "reward_ctrl",
    "reward_contact",
];

/// Observation layout.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum HumanoidObs {
    /// Humanoid-v5's default, 348 entries: the world body's rows and the root's actuator forces
    /// are left out.
    #[default]
    #[serde(rename = "v5-348")]
    V5,
    /// Humanoid-v4's 376 entries: full `cinert`, `cvel`, `qfrc_actuator` and `cfrc_ext`, in the
    /// same order (the 28 extra entries are always 0).
    #[serde(rename = "v4-376")]
    V4,
}

impl HumanoidObs {
    pub fn dim(self) -> usize {
        match self {
            HumanoidObs::V5 => 348,
            HumanoidObs::V4 => 376,
        }
    }
}

#[derive(Clone)]
pub struct Humanoid {
    pub(super) sim: MjSim,
    rng: NpRandom,
    clock: EpisodeClock,
    layout: HumanoidObs,
    total_mass: f64,
}

impl Humanoid {
    pub fn new(layout: HumanoidObs) -> Result<Self, SimError> {
        let sim = MjSim::new(EnvId::HumanoidV5, FRAME_SKIP)?;
        let total_mass = sim.model.body_mass().iter().sum();
        Ok(Humanoid {
            sim,
            rng: NpRandom::from_seed(0),
            clock: EpisodeClock::default(),
            layout,
            total_mass,
        })
    }

    /// `mass_center`: mass-weighted mean of the bodies' COMs (`xipos`), x and y.
    fn mass_center(&self) -> [f64; 2] {
        let mass = self.sim.model.body_mass();
        let xipos = self.sim.data.xipos();
        let mut num = [0.0; 2];
        for (m, p) in mass.iter().zip(xipos) {
            num[0] += m * p[0];
            num[1] += m * p[1];
        }
        [num[0] / self.total_mass, num[1] / self.total_mass]
    }

    fn is_healthy(&self) -> bool {
        let z = self.sim.data.qpos()[2];
        HEALTHY_Z.0 < z && z < HEALTHY_Z.1
    }
}

impl Env for Humanoid {
    fn id(&self) -> EnvId {
        EnvId::HumanoidV5
    }
    fn obs_dim(&self) -> usize {
        self.layout.dim()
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
        CTRL_COST_WEIGHT
    }

    /// `reset_model`: U(-0.01, 0.01) on every qpos entry (the quaternion is not renormalised),
    /// then on every qvel entry.
    fn reset(&mut self, seed: u64) -> Vec<f64> {
        self.rng = NpRandom::from_seed(seed);
        self.sim.reset_data();
        let (nq, nv) = (self.sim.nq(), self.sim.nv());
        let mut qpos = self.sim.init_qpos();
        let noise = self
            .rng
            .uniform_vec(-RESET_NOISE_SCALE, RESET_NOISE_SCALE, nq);
        for (q, n) in qpos.iter_mut().zip(noise) {
            *q += n;
        }
        // init_qvel is zeros: 0 + noise.
        let qvel: Vec<f64> = self
            .rng
            .uniform_vec(-RESET_NOISE_SCALE, RESET_NOISE_SCALE, nv)
            .into_iter()
            .map(|n| 0.0 + n)
            .collect();
        self.sim
            .set_state(&qpos, &qvel)
            .expect("reset state is built with the model's sizes");
        self.clock.reset();
        self.observe()
    }

    fn step(&mut self, action: Action<'_>) -> Result<Step, SimError> {
        let a = check_box_action(EnvId::HumanoidV5, action, self.sim.nu)?;
        self.clock.check_started(EnvId::HumanoidV5)?;
        let before = self.mass_center();
        self.sim.do_simulation(a);
        let after = self.mass_center();
        let dt = self.dt();
        let x_velocity = (after[0] - before[0]) / dt;
        let obs = self.observe();

        let forward_reward = FORWARD_REWARD_WEIGHT * x_velocity;
        let healthy = self.is_healthy();
        let healthy_reward = if healthy { HEALTHY_REWARD } else { 0.0 };
        let rewards = forward_reward + healthy_reward;
        let d = &self.sim.data;
        let ctrl_sq: Vec<f64> = d.ctrl().iter().map(|c| c * c).collect();
        let ctrl_cost = CTRL_COST_WEIGHT * numpy::sum(&ctrl_sq);
        let contact_sq: Vec<f64> = d.cfrc_ext().iter().flatten().map(|f| f * f).collect();
        let contact_cost = CONTACT_COST_WEIGHT * numpy::sum(&contact_sq);
        let contact_cost = contact_cost.min(CONTACT_COST_MAX);
        let costs = ctrl_cost + contact_cost;
        let reward = rewards - costs;
        Ok(Step {
            obs,
            reward,
            terminated: !healthy,
            truncated: self.clock.tick(MAX_EPISODE_STEPS),
            terms: vec![healthy_reward, forward_reward, -ctrl_cost, -contact_cost],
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
        // v5 drops row 0 (the world body) and the root's 6 actuator dofs; v4 keeps them.
        let (body0, dof0) = match self.layout {
            HumanoidObs::V5 => (1, 6),
            HumanoidObs::V4 => (0, 0),
        };
        let mut obs = Vec::with_capacity(self.layout.dim());
        obs.extend_from_slice(&d.qpos()[2..]);
        obs.extend_from_slice(d.qvel());
        obs.extend(d.cinert()[body0..].iter().flatten());
        obs.extend(d.cvel()[body0..].iter().flatten());
        obs.extend_from_slice(&d.qfrc_actuator()[dof0..]);
        obs.extend(d.cfrc_ext()[body0..].iter().flatten());
        obs
    }
}
