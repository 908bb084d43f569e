//! What Pusher and Humanoid share: Gymnasium's `MujocoEnv` machinery on `mujoco-rs`.
//!
//! Model files are Gymnasium 1.4.0's own, embedded at build time from `.deps/gymnasium-assets`
//! (see build.rs); each model is compiled once per process and shared by every env through an
//! `Arc`, so building an env for another thread costs one `MjData`.

use std::sync::{Arc, OnceLock};

use mujoco_rs::prelude::*;

use super::{EnvId, PhysicsState, SimError, check_state_field};

const PUSHER_XML: &str = include_str!(concat!(env!("PAIRLAB_ASSETS"), "/pusher_v5.xml"));
const HUMANOID_XML: &str = include_str!(concat!(env!("PAIRLAB_ASSETS"), "/humanoid.xml"));

/// The compiled model of a MuJoCo env, loaded once.
pub(crate) fn model(env: EnvId) -> Result<Arc<MjModel>, SimError> {
    static PUSHER: OnceLock<Result<Arc<MjModel>, String>> = OnceLock::new();
    static HUMANOID: OnceLock<Result<Arc<MjModel>, String>> = OnceLock::new();
    let (cell, xml) = match env {
        EnvId::Model(m) => return super::models::model(m),
        EnvId::PusherV5 => (&PUSHER, PUSHER_XML),
        EnvId::HumanoidV5 => (&HUMANOID, HUMANOID_XML),
        EnvId::CartPoleV1 => {
            return Err(SimError::Model {
                env,
                reason: "CartPole-v1 has no MuJoCo model".into(),
            });
        }
    };
    cell.get_or_init(|| {
        MjModel::from_xml_string(xml)
            .map(Arc::new)
            .map_err(|e| e.to_string())
    })
    .clone()
    .map_err(|reason| SimError::Model { env, reason })
}

/// One simulation: model, data and frame skip. A clone copies the data (`mj_copyData`).
#[derive(Clone)]
pub(crate) struct MjSim {
    pub(crate) env: EnvId,
    pub(crate) model: Arc<MjModel>,
    pub(crate) data: MjData<Arc<MjModel>>,
    pub(crate) frame_skip: usize,
    pub(crate) nu: usize,
}

impl MjSim {
    pub(crate) fn new(env: EnvId, frame_skip: usize) -> Result<Self, SimError> {
        let model = model(env)?;
        let data = MjData::try_new(model.clone()).map_err(|e| SimError::Model {
            env,
            reason: e.to_string(),
        })?;
        let nu = model.ffi().nu as usize;
        Ok(MjSim {
            env,
            model,
            data,
            frame_skip,
            nu,
        })
    }

    pub(crate) fn nq(&self) -> usize {
        self.model.ffi().nq as usize
    }

    pub(crate) fn nv(&self) -> usize {
        self.model.ffi().nv as usize
    }

    pub(crate) fn dt(&self) -> f64 {
        self.model.ffi().opt.timestep * self.frame_skip as f64
    }

    pub(crate) fn ctrl_range(&self) -> (Vec<f32>, Vec<f32>) {
        let r = self.model.actuator_ctrlrange();
        (
            r.iter().map(|x| x[0] as f32).collect(),
            r.iter().map(|x| x[1] as f32).collect(),
        )
    }

    pub(crate) fn body(&self, name: &str) -> Result<usize, SimError> {
        self.model
            .name_to_id(MjtObjBase::mjOBJ_BODY, name)
            .ok_or_else(|| SimError::Model {
                env: self.env,
                reason: format!("the model has no body named {name:?}"),
            })
    }

    /// `MujocoEnv.do_simulation`: `ctrl[:] = action` (float32 to float64, not clipped: MuJoCo
    /// clamps to ctrlrange inside actuation while `ctrl` keeps the raw value), `mj_step` ×
    /// frame_skip, then `mj_rnePostConstraint` for `cfrc_ext` and friends.
    pub(crate) fn do_simulation(&mut self, action: &[f32]) {
        for (c, &a) in self.data.ctrl_mut().iter_mut().zip(action) {
            *c = a as f64;
        }
        for _ in 0..self.frame_skip {
            self.data.step();
        }
        self.data.rne_post_constraint();
    }

    /// `mj_resetData`, as `MujocoEnv.reset` does before `reset_model`.
    pub(crate) fn reset_data(&mut self) {
        self.data.reset();
    }

    /// `MujocoEnv.set_state`: copy qpos and qvel, then `mj_forward`.
    pub(crate) fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<(), SimError> {
        check_state_field(self.env, "qpos", qpos, self.nq())?;
        check_state_field(self.env, "qvel", qvel, self.nv())?;
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        Ok(())
    }

    pub(crate) fn state(&self) -> PhysicsState {
        PhysicsState {
            qpos: self.data.qpos().to_vec(),
            qvel: self.data.qvel().to_vec(),
        }
    }

    pub(crate) fn init_qpos(&self) -> Vec<f64> {
        self.model.qpos0().to_vec()
    }
}
