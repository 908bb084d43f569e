//! MuJoCo's own visualiser on an OSMesa context: one [`Renderer`] per thread.

use std::sync::Arc;

use mujoco_rs::mujoco_c::{mjtCatBit, mjtRndFlag};
use mujoco_rs::prelude::*;

use super::gl::{GlBackend, GlContext};
use super::{Camera, Preset, RenderError, RenderOptions};
use crate::sim::{EnvId, PhysicsState, model};

/// Gymnasium's `MujocoRenderer` scene size.
const MAX_GEOM: usize = 1000;

/// Renders physics states of one env into RGB frames (row 0 at the top, as Gymnasium returns
/// them). Field order matters: the MuJoCo render context is dropped while the GL context that
/// made it is still alive.
pub struct Renderer {
    ctx: MjrContext,
    scene: MjvScene,
    _gl: GlContext,
    data: MjData<Arc<MjModel>>,
    opt: MjvOption,
    pert: MjvPerturb,
    cam: MjvCamera,
    /// The gymnasium camera's lookat comes from the first frame of a sequence.
    needs_camera: bool,
    env: EnvId,
    options: RenderOptions,
    viewport: MjrRectangle,
    flipped: Vec<u8>,
}

impl Renderer {
    pub fn new(env: EnvId, options: RenderOptions) -> Result<Self, RenderError> {
        options.check()?;
        if env == EnvId::CartPoleV1 {
            return Err(RenderError::NotRenderable { env });
        }
        let physics = model(env).map_err(RenderError::Sim)?;
        // The renderer's own copy of the model: only visual settings differ from the physics
        // model, as in Gymnasium (which grows the offscreen buffer to the render size).
        let mut m = (*physics).clone();
        {
            // SAFETY: only visual settings are changed, before any context or data uses them.
            let vis = unsafe { &mut m.ffi_mut().vis };
            vis.global.offwidth = vis.global.offwidth.max(options.width as i32);
            vis.global.offheight = vis.global.offheight.max(options.height as i32);
            if options.preset == Preset::Fast {
                vis.quality.offsamples = 0;
                vis.quality.shadowsize = 0;
            }
        }
        let m = Arc::new(m);
        let data = MjData::try_new(m.clone()).map_err(|e| RenderError::Gl(e.to_string()))?;
        let gl = GlContext::new(GlBackend::from_env()?, options.width, options.height)?;
        // SAFETY: `gl` is current on this thread and outlives `ctx` (field order).
        let mut ctx = unsafe { MjrContext::new(&m) };
        ctx.offscreen();
        let mut scene = MjvScene::new(&m, MAX_GEOM);
        if options.preset == Preset::Fast {
            // SAFETY: render flags are plain bytes MuJoCo reads at render time.
            let flags = unsafe { &mut scene.ffi_mut().flags };
            flags[mjtRndFlag::mjRND_SHADOW as usize] = 0;
            flags[mjtRndFlag::mjRND_REFLECTION as usize] = 0;
        }
        let viewport = MjrRectangle::new(0, 0, options.width as i32, options.height as i32);
        Ok(Renderer {
            ctx,
            scene,
            _gl: gl,
            data,
            opt: MjvOption::default(),
            pert: MjvPerturb::default(),
            cam: MjvCamera::default(),
            needs_camera: true,
            env,
            options,
            viewport,
            flipped: Vec::new(),
        })
    }

    pub fn options(&self) -> RenderOptions {
        self.options
    }

    /// Starts a new sequence: the next frame places the camera afresh.
    pub fn start_sequence(&mut self) {
        self.needs_camera = true;
    }

    /// Sets up the camera from the current state, as Gymnasium's `OffScreenViewer._init_camera`
    /// and `MujocoRenderer._set_cam_config` do at the first render.
    fn place_camera(&mut self) {
        let mut cam = MjvCamera::default();
        match self.options.camera {
            Camera::Gymnasium => {
                cam.type_ = MjtCamera::mjCAMERA_FREE as i32;
                cam.fixedcamid = -1;
                let xpos = self.data.geom_xpos();
                for axis in 0..3 {
                    let mut v: Vec<f64> = xpos.iter().map(|p| p[axis]).collect();
                    cam.lookat[axis] = median(&mut v);
                }
                cam.distance = self.data.model().ffi().stat.extent;
                // DEFAULT_CAMERA_CONFIG of each env.
                match self.env {
                    EnvId::PusherV5 => {
                        cam.trackbodyid = -1;
                        cam.distance = 4.0;
                    }
                    EnvId::HumanoidV5 => {
                        cam.trackbodyid = 1;
                        cam.distance = 4.0;
                        cam.lookat = [0.0, 0.0, 2.0];
                        cam.elevation = -20.0;
                    }
                    // A model has no DEFAULT_CAMERA_CONFIG: MuJoCo's free camera as above.
                    EnvId::CartPoleV1 | EnvId::Model(_) => {}
                }
            }
            Camera::Task => match self.env {
                EnvId::PusherV5 => {
                    let v = super::PUSHER_TASK_VIEW;
                    cam.type_ = MjtCamera::mjCAMERA_FREE as i32;
                    cam.fixedcamid = -1;
                    cam.trackbodyid = -1;
                    cam.lookat = v.lookat;
                    cam.distance = v.distance;
                    cam.azimuth = v.azimuth;
                    cam.elevation = v.elevation;
                }
                EnvId::Model(_) => {
                    // The robot, not the floor: the box around every geom that is not the
                    // world's own (floors and scenery are), from the side and above, following
                    // the first body (it stays put for a fixed-base arm, walks with a walker).
                    let m = self.data.model();
                    let (xpos, body, rbound) =
                        (self.data.geom_xpos(), m.geom_bodyid(), m.geom_rbound());
                    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
                    for g in (0..xpos.len()).filter(|&g| body[g] != 0) {
                        for a in 0..3 {
                            lo[a] = lo[a].min(xpos[g][a] - rbound[g]);
                            hi[a] = hi[a].max(xpos[g][a] + rbound[g]);
                        }
                    }
                    let stat = &m.ffi().stat;
                    let (center, size) = if lo[0].is_finite() {
                        let size = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
                        ([0, 1, 2].map(|a| (lo[a] + hi[a]) / 2.0), size)
                    } else {
                        (stat.center, stat.extent)
                    };
                    cam.type_ = if m.ffi().nbody > 1 {
                        MjtCamera::mjCAMERA_TRACKING as i32
                    } else {
                        MjtCamera::mjCAMERA_FREE as i32
                    };
                    cam.trackbodyid = if m.ffi().nbody > 1 { 1 } else { -1 };
                    cam.fixedcamid = -1;
                    cam.lookat = center;
                    cam.distance = 2.2 * size.max(0.2);
                    cam.azimuth = 90.0;
                    cam.elevation = -30.0;
                }
                _ => {
                    self.options.camera = Camera::Track;
                    self.place_camera();
                    self.options.camera = Camera::Task;
                    return;
                }
            },
            Camera::Track => match self.env {
                EnvId::HumanoidV5 => {
                    // Follows the torso from the side, at Gymnasium's distance and elevation.
                    cam.type_ = MjtCamera::mjCAMERA_TRACKING as i32;
                    cam.trackbodyid = 1;
                    cam.fixedcamid = -1;
                    cam.distance = 4.0;
                    cam.elevation = -20.0;
                    cam.azimuth = 90.0;
                }
                _ => {
                    // Pusher's arm stays in place: the gymnasium view is the tracking view.
                    self.options.camera = Camera::Gymnasium;
                    self.place_camera();
                    self.options.camera = Camera::Track;
                    return;
                }
            },
        }
        self.cam = cam;
    }

    /// Renders one physics state into `rgb` (width*height*3 bytes, row 0 at the top).
    pub fn render(&mut self, state: &PhysicsState, rgb: &mut Vec<u8>) -> Result<(), RenderError> {
        let (nq, nv) = (self.data.qpos().len(), self.data.qvel().len());
        if state.qpos.len() != nq || state.qvel.len() != nv {
            return Err(RenderError::StateSize {
                env: self.env,
                qpos: state.qpos.len(),
                qvel: state.qvel.len(),
                nq,
                nv,
            });
        }
        self.data.qpos_mut().copy_from_slice(&state.qpos);
        self.data.qvel_mut().copy_from_slice(&state.qvel);
        self.data.forward();
        if self.needs_camera {
            self.place_camera();
            self.needs_camera = false;
        }
        self.scene.update_with_catmask(
            &mut self.data,
            &self.opt,
            &self.pert,
            &mut self.cam,
            mjtCatBit::mjCAT_ALL as i32,
        );
        self.scene.render(&self.viewport, &self.ctx);
        let (w, h) = (self.options.width as usize, self.options.height as usize);
        self.flipped.resize(w * h * 3, 0);
        self.ctx
            .read_pixels(Some(&mut self.flipped), None, &self.viewport)
            .map_err(|e| RenderError::Gl(e.to_string()))?;
        // OpenGL rows come bottom-up.
        rgb.resize(w * h * 3, 0);
        for (dst, src) in rgb
            .chunks_exact_mut(w * 3)
            .zip(self.flipped.chunks_exact(w * 3).rev())
        {
            dst.copy_from_slice(src);
        }
        Ok(())
    }
}

/// `np.median`: the middle value, or the mean of the two middle values.
fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if !n.is_multiple_of(2) {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}
