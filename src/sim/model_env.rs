//! A registered model as an env: pairlab's own rollouts of a model that has no native env
//! (`rollout --data DIR --env NAME`). There is no reward (every step's is absent from the
//! trajectory) and no end condition, only the model's time limit; the observation is qpos then
//! qvel; the action goes to `ctrl` as in Gymnasium's `MujocoEnv.do_simulation`.

use super::models::{self, ModelMeta, ModelName};
use super::mujoco::MjSim;
use super::rng::NpRandom;
use super::{
    Action, ActionSpace, Env, EnvId, EpisodeClock, PhysicsState, SimError, Step, check_box_action,
};

#[derive(Clone)]
pub struct ModelEnv {
    name: ModelName,
    sim: MjSim,
    meta: ModelMeta,
    rng: NpRandom,
    clock: EpisodeClock,
}

impl ModelEnv {
    pub fn new(name: ModelName) -> Result<Self, SimError> {
        let meta = models::meta(name)?;
        let sim = MjSim::new(EnvId::Model(name), meta.frame_skip)?;
        Ok(ModelEnv {
            name,
            sim,
            meta,
            rng: NpRandom::from_seed(0),
            clock: EpisodeClock::default(),
        })
    }
}

impl Env for ModelEnv {
    fn id(&self) -> EnvId {
        EnvId::Model(self.name)
    }
    fn obs_dim(&self) -> usize {
        self.sim.nq() + self.sim.nv()
    }
    /// The actuators' control ranges; `[-1, 1]` for an actuator without one.
    fn action_space(&self) -> ActionSpace {
        let (mut low, mut high) = self.sim.ctrl_range();
        for (l, h) in low.iter_mut().zip(high.iter_mut()) {
            if *l >= *h {
                (*l, *h) = (-1.0, 1.0);
            }
        }
        ActionSpace::Box { low, high }
    }
    fn dt(&self) -> f64 {
        self.sim.dt()
    }
    fn max_episode_steps(&self) -> usize {
        self.meta.max_steps
    }
    fn reward_terms(&self) -> &'static [&'static str] {
        &[]
    }
    fn has_reward(&self) -> bool {
        false
    }

    /// `qpos0 + U(-s, s)` and `U(-s, s)` velocities, `s` the model's reset noise.
    fn reset(&mut self, seed: u64) -> Vec<f64> {
        self.rng = NpRandom::from_seed(seed);
        self.sim.reset_data();
        let s = self.meta.reset_noise;
        let qpos: Vec<f64> = self
            .sim
            .init_qpos()
            .iter()
            .map(|q| q + self.rng.uniform(-s, s))
            .collect();
        let qvel = self.rng.uniform_vec(-s, s, self.sim.nv());
        self.sim
            .set_state(&qpos, &qvel)
            .expect("reset state is built with the model's sizes");
        self.clock.reset();
        self.observe()
    }

    fn step(&mut self, action: Action<'_>) -> Result<Step, SimError> {
        let env = self.id();
        let a = check_box_action(env, action, self.sim.nu)?;
        self.clock.check_started(env)?;
        self.sim.do_simulation(a);
        Ok(Step {
            obs: self.observe(),
            reward: 0.0,
            terminated: false,
            truncated: self.clock.tick(self.meta.max_steps),
            terms: Vec::new(),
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
        let mut obs = d.qpos().to_vec();
        obs.extend_from_slice(d.qvel());
        obs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gymnasium_model_rolls_out_without_reward_and_resets_by_seed() {
        let name = ModelName::parse("Hopper-v5").unwrap();
        let mut env = ModelEnv::new(name).unwrap();
        assert!(!env.has_reward());
        assert_eq!(env.max_episode_steps(), 1000);
        let o = env.reset(7);
        assert_eq!(o.len(), 12);
        assert_eq!(env.reset(7), o, "the same seed gives the same start");
        assert_ne!(env.reset(8), o);
        let a = vec![0.5f32; 3];
        let s = env.step(Action::Box(&a)).unwrap();
        assert_eq!((s.reward, s.terminated, s.truncated), (0.0, false, false));
        assert_ne!(s.obs, o);
        let e = env.step(Action::Box(&[0.0; 2])).unwrap_err();
        assert!(e.to_string().contains("Hopper-v5"), "{e}");
    }
}
