//! Rendering: stored physics states -> RGB frames (MuJoCo's visualiser on OSMesa) -> videos.
//!
//! Rendering replays the per-step states a trajectory recorded (set qpos/qvel, `mj_forward`); it
//! never re-simulates. The `gymnasium` camera and preset reproduce Gymnasium's `rgb_array` render
//! pixel for pixel (checked by tests/it/render.rs against frames Gymnasium rendered).

mod gl;
pub mod job;
mod scene;
pub mod sheet;
pub mod video;

use std::fmt;
use std::str::FromStr;

pub use gl::GlBackend;
pub use scene::Renderer;

use crate::sim::{EnvId, SimError};

/// Where the camera looks from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Camera {
    /// Gymnasium's rgb_array camera: free, looking at the median geom position of the first
    /// frame from the model's extent, then the env's DEFAULT_CAMERA_CONFIG. It does not move, so
    /// a humanoid that walks away leaves the frame.
    Gymnasium,
    /// Follows the torso (Humanoid); the same as `gymnasium` for Pusher.
    Track,
    /// Framed for labeling, per env, so the task fills the picture: for Pusher a closer view
    /// of the arm, the puck and the goal (Gymnasium's camera shows them small in a mostly
    /// black frame); for Humanoid the `track` view; for a registered model the whole model
    /// from above and in front (MuJoCo's centre and extent of it).
    Task,
}

/// A fixed free camera: where it looks, from how far, from which direction (degrees).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    pub lookat: [f64; 3],
    pub distance: f64,
    pub azimuth: f64,
    pub elevation: f64,
}

/// Pusher's `task` view: the middle of what the task spans on the table (z -0.325: the shoulder
/// at (0, -0.6), the puck's start range x 0.25 to 0.65 and y -0.35 to -0.05, the goal at
/// (0.45, -0.05)), from 1.8 m instead of Gymnasium's 4, and from a corner (azimuth 135) a little
/// more from above (elevation -55) than Gymnasium's side view (90, -45), where the arm often
/// hides the puck.
pub const PUSHER_TASK_VIEW: View = View {
    lookat: [0.35, -0.3, -0.3],
    distance: 1.8,
    azimuth: 135.0,
    elevation: -55.0,
};

/// Render quality.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Gymnasium's exact settings: 4x MSAA, shadows from a 4096 shadow map, floor reflections.
    Gymnasium,
    /// No shadows, no reflections, no MSAA: several times faster on llvmpipe; same lighting,
    /// colours and geometry.
    Fast,
}

macro_rules! str_enum {
    ($t:ty, $($s:literal => $v:expr),+) => {
        impl FromStr for $t {
            type Err = String;
            fn from_str(s: &str) -> Result<Self, String> {
                match s {
                    $($s => Ok($v),)+
                    other => Err(format!(
                        "unknown {} {other:?}; use one of: {}",
                        stringify!($t).to_lowercase(),
                        [$($s),+].join(", ")
                    )),
                }
            }
        }
        impl fmt::Display for $t {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                $(if *self == $v { return f.write_str($s); })+
                unreachable!()
            }
        }
    };
}
str_enum!(Camera, "gymnasium" => Camera::Gymnasium, "track" => Camera::Track, "task" => Camera::Task);
str_enum!(Preset, "gymnasium" => Preset::Gymnasium, "fast" => Preset::Fast);

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RenderOptions {
    pub width: u32,
    pub height: u32,
    pub camera: Camera,
    pub preset: Preset,
}

impl RenderOptions {
    /// Gymnasium's defaults: 480x480, its camera and settings.
    pub fn gymnasium() -> Self {
        RenderOptions {
            width: 480,
            height: 480,
            camera: Camera::Gymnasium,
            preset: Preset::Gymnasium,
        }
    }

    /// What labelers watch by default: 480x480, fast preset, the `task` camera (Pusher's
    /// close view, Humanoid's torso tracking).
    pub fn for_labeling(_env: EnvId) -> Self {
        RenderOptions {
            width: 480,
            height: 480,
            camera: Camera::Task,
            preset: Preset::Fast,
        }
    }

    pub(crate) fn check(&self) -> Result<(), RenderError> {
        // H.264 in yuv420p needs even sizes; 4096 is well past any browser player's use here.
        let ok = |v: u32| (16..=4096).contains(&v) && v.is_multiple_of(2);
        if ok(self.width) && ok(self.height) {
            Ok(())
        } else {
            Err(RenderError::Size(self.width, self.height))
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("OpenGL: {0}")]
    Gl(String),
    #[error(transparent)]
    Sim(SimError),
    #[error("{env} has no MuJoCo scene to render")]
    NotRenderable { env: EnvId },
    #[error("frame size {0}x{1}: width and height must be even numbers from 16 to 4096")]
    Size(u32, u32),
    #[error("{env}: state has {qpos} qpos and {qvel} qvel entries, the model has {nq} and {nv}")]
    StateSize {
        env: EnvId,
        qpos: usize,
        qvel: usize,
        nq: usize,
        nv: usize,
    },
    #[error("video encoder: {0}")]
    Encoder(String),
    #[error("{path}: {source}")]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
}
