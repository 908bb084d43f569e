//! Rendering whole trajectory files into videos, in parallel: what `pairlab render` and the
//! server's render jobs run.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use super::video::{Fps, VideoEncoder, write_png};
use super::{Camera, Preset, RenderError, RenderOptions, Renderer};
use crate::data::trajectory::Trajectory;
use crate::sim::{EnvId, EnvSpec, PhysicsState};

/// One rendered trajectory.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct RenderedVideo {
    /// Line of the trajectory in its file (0-based).
    pub index: usize,
    pub env_id: EnvId,
    pub seed: u64,
    pub video: PathBuf,
    pub poster: PathBuf,
    pub frames: usize,
    pub fps_num: u32,
    pub fps_den: u32,
    pub width: u32,
    pub height: u32,
    pub camera: Camera,
    pub preset: Preset,
}

/// Choices left to the caller; `None` takes the labeling defaults of each env
/// ([`RenderOptions::for_labeling`]).
#[derive(Clone, Copy, Debug, Default)]
pub struct RenderChoice {
    pub camera: Option<Camera>,
    pub preset: Option<Preset>,
    pub width: Option<u32>,
    pub height: Option<u32>,
}

impl RenderChoice {
    pub fn options(&self, env: EnvId) -> RenderOptions {
        let d = RenderOptions::for_labeling(env);
        RenderOptions {
            width: self.width.unwrap_or(d.width),
            height: self.height.unwrap_or(d.height),
            camera: self.camera.unwrap_or(d.camera),
            preset: self.preset.unwrap_or(d.preset),
        }
    }
}

/// Renders one trajectory (all T+1 states; or a segment pair's window of steps `[s, e)`: the
/// states `s..=min(e, T)`) into `video` and its first frame into `poster`.
pub fn render_trajectory(
    renderer: &mut Renderer,
    traj: &Trajectory,
    window: Option<[usize; 2]>,
    video: &Path,
    poster: &Path,
) -> Result<usize, RenderError> {
    let o = renderer.options();
    let fps = Fps::for_dt(
        EnvSpec::new(traj.env_id)
            .build()
            .map_err(RenderError::Sim)?
            .dt(),
    );
    let mut enc = VideoEncoder::start(video, o.width, o.height, fps)?;
    renderer.start_sequence();
    let mut rgb = Vec::new();
    let steps = traj.qpos.len().saturating_sub(1);
    let states = match window {
        Some(w) => {
            let s = crate::data::segment::shown(w, steps);
            s.start..s.end + 1
        }
        None => 0..traj.qpos.len(),
    };
    let (first, n) = (states.start, states.len());
    for (t, (qpos, qvel)) in traj
        .qpos
        .iter()
        .zip(&traj.qvel)
        .enumerate()
        .skip(first)
        .take(n)
    {
        let state = PhysicsState {
            qpos: qpos.clone(),
            qvel: qvel.clone(),
        };
        renderer.render(&state, &mut rgb)?;
        if t == first {
            write_png(poster, o.width, o.height, &rgb)?;
        }
        enc.push(&rgb)?;
    }
    enc.finish()
}

/// Renders every trajectory on `threads` threads (each with its own GL context), naming the
/// files `{prefix}{index:04}.mp4` / `.png` in `out_dir`; `progress` is called after each video.
/// `windows` (one per trajectory) renders only a segment's steps. Returns the videos in
/// trajectory order.
pub fn render_all(
    trajs: &[Trajectory],
    windows: Option<&[[usize; 2]]>,
    out_dir: &Path,
    prefix: &str,
    choice: RenderChoice,
    threads: usize,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Vec<RenderedVideo>, RenderError> {
    std::fs::create_dir_all(out_dir).map_err(|source| RenderError::Io {
        path: out_dir.to_path_buf(),
        source,
    })?;
    // Refuse what cannot be rendered before starting any work.
    if let Some(t) = trajs.iter().find(|t| t.env_id == EnvId::CartPoleV1) {
        return Err(RenderError::NotRenderable { env: t.env_id });
    }
    // A model must be known here (Gymnasium's, or the data dir's), with the trajectories' sizes.
    for t in trajs {
        if t.env_id.model().is_some() {
            let m = crate::sim::model(t.env_id).map_err(RenderError::Sim)?;
            let (nq, nv) = (m.ffi().nq as usize, m.ffi().nv as usize);
            if (t.qpos0.len(), t.qvel0.len()) != (nq, nv) {
                return Err(RenderError::StateSize {
                    env: t.env_id,
                    qpos: t.qpos0.len(),
                    qvel: t.qvel0.len(),
                    nq,
                    nv,
                });
            }
        }
    }
    assert!(
        windows.is_none_or(|w| w.len() == trajs.len()),
        "one window per trajectory"
    );
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<RenderedVideo, RenderError>>>> =
        Mutex::new((0..trajs.len()).map(|_| None).collect());
    let failed = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|s| {
        for _ in 0..threads.clamp(1, trajs.len().max(1)) {
            s.spawn(|| {
                let mut renderers: HashMap<EnvId, Renderer> = HashMap::new();
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= trajs.len() || failed.load(Ordering::Relaxed) {
                        break;
                    }
                    let t = &trajs[i];
                    let opts = choice.options(t.env_id);
                    let r = (|| {
                        let renderer = match renderers.entry(t.env_id) {
                            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
                            std::collections::hash_map::Entry::Vacant(e) => {
                                e.insert(Renderer::new(t.env_id, opts)?)
                            }
                        };
                        let video = out_dir.join(format!("{prefix}{i:04}.mp4"));
                        let poster = out_dir.join(format!("{prefix}{i:04}.png"));
                        let window = windows.map(|w| w[i]);
                        let frames = render_trajectory(renderer, t, window, &video, &poster)?;
                        let fps = Fps::for_dt(
                            EnvSpec::new(t.env_id)
                                .build()
                                .map_err(RenderError::Sim)?
                                .dt(),
                        );
                        Ok(RenderedVideo {
                            index: i,
                            env_id: t.env_id,
                            seed: t.seed,
                            video,
                            poster,
                            frames,
                            fps_num: fps.num,
                            fps_den: fps.den,
                            width: opts.width,
                            height: opts.height,
                            camera: opts.camera,
                            preset: opts.preset,
                        })
                    })();
                    if r.is_err() {
                        failed.store(true, Ordering::Relaxed);
                    }
                    results.lock().expect("results lock")[i] = Some(r);
                    progress(done.fetch_add(1, Ordering::Relaxed) + 1);
                }
            });
        }
    });
    let mut out = Vec::with_capacity(trajs.len());
    for r in results
        .into_inner()
        .expect("results lock")
        .into_iter()
        .flatten()
    {
        out.push(r?);
    }
    Ok(out)
}
