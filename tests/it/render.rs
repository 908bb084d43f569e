//! Rendering against Gymnasium: frames of known states rendered by Gymnasium 1.4.0 itself
//! (MUJOCO_GL=osmesa, `scripts/gym_peer.py frames`) and by pairlab's `gymnasium` camera and
//! preset must agree to a mean absolute difference under 1 (0-255 scale).

use std::path::PathBuf;

use pairlab::render::{Camera, Preset, RenderOptions, Renderer};
use pairlab::sim::{EnvId, PhysicsState};
use serde::Deserialize;

#[derive(Deserialize)]
struct FrameFx {
    step: usize,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    png: String,
}

#[derive(Deserialize)]
struct EnvFx {
    env_id: EnvId,
    frames: Vec<FrameFx>,
}

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/gym/frames")
}

fn read_png(name: &str) -> (u32, u32, Vec<u8>) {
    let img = image::open(dir().join(name)).unwrap();
    assert_eq!(img.color(), image::ColorType::Rgb8, "{name}");
    let img = img.into_rgb8();
    (img.width(), img.height(), img.into_raw())
}

fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| x.abs_diff(*y) as f64)
        .sum::<f64>()
        / a.len() as f64
}

#[test]
fn gymnasium_camera_and_preset_match_gymnasium_frames() {
    let index: Vec<EnvFx> =
        serde_json::from_str(&std::fs::read_to_string(dir().join("frames.json")).unwrap()).unwrap();
    assert_eq!(index.len(), 2);
    for env in index {
        let mut r = Renderer::new(env.env_id, RenderOptions::gymnasium()).unwrap();
        let mut rgb = Vec::new();
        assert_eq!(
            env.frames[0].step, 0,
            "the camera is placed at the first frame"
        );
        for f in &env.frames {
            let (w, h, want) = read_png(&f.png);
            assert_eq!((w, h), (480, 480));
            let state = PhysicsState {
                qpos: f.qpos.clone(),
                qvel: f.qvel.clone(),
            };
            r.render(&state, &mut rgb).unwrap();
            let d = mean_abs_diff(&rgb, &want);
            let exact =
                rgb.iter().zip(&want).filter(|(a, b)| a == b).count() as f64 / rgb.len() as f64;
            eprintln!(
                "{} step {}: mean |diff| {d:.4}, identical bytes {:.2}%",
                env.env_id,
                f.step,
                100.0 * exact
            );
            assert!(d < 1.0, "{} step {}: mean abs diff {d}", env.env_id, f.step);
        }
    }
}

#[test]
fn the_fast_preset_shows_the_same_scene() {
    let index: Vec<EnvFx> =
        serde_json::from_str(&std::fs::read_to_string(dir().join("frames.json")).unwrap()).unwrap();
    for env in index {
        let opts = RenderOptions {
            preset: Preset::Fast,
            ..RenderOptions::gymnasium()
        };
        let mut fast = Renderer::new(env.env_id, opts).unwrap();
        let mut rgb = Vec::new();
        for f in &env.frames {
            let state = PhysicsState {
                qpos: f.qpos.clone(),
                qvel: f.qvel.clone(),
            };
            fast.render(&state, &mut rgb).unwrap();
            let (_, _, want) = read_png(&f.png);
            let d = mean_abs_diff(&rgb, &want);
            eprintln!(
                "{} step {} fast vs gymnasium: mean |diff| {d:.2}",
                env.env_id, f.step
            );
            // Same camera, same geometry and colours; only shadows, reflections and
            // anti-aliasing differ.
            assert!(d < 12.0, "{} step {}: {d}", env.env_id, f.step);
        }
    }
}

#[test]
fn the_track_camera_keeps_a_walking_humanoid_in_frame() {
    // Move the humanoid 6 m along x: the gymnasium camera loses it, the track camera does not.
    let index: Vec<EnvFx> =
        serde_json::from_str(&std::fs::read_to_string(dir().join("frames.json")).unwrap()).unwrap();
    let h = index
        .iter()
        .find(|e| e.env_id == EnvId::HumanoidV5)
        .unwrap();
    let start = PhysicsState {
        qpos: h.frames[0].qpos.clone(),
        qvel: h.frames[0].qvel.clone(),
    };
    let mut away = start.clone();
    away.qpos[0] += 6.0;
    let centre_change = |camera: Camera| {
        let opts = RenderOptions {
            camera,
            ..RenderOptions::gymnasium()
        };
        let mut r = Renderer::new(EnvId::HumanoidV5, opts).unwrap();
        let (mut a, mut b) = (Vec::new(), Vec::new());
        r.render(&start, &mut a).unwrap();
        r.render(&away, &mut b).unwrap();
        // The middle third of the picture, where the body is at the start.
        let w = 480 * 3;
        let centre = |img: &[u8]| -> Vec<u8> {
            img.chunks(w)
                .skip(160)
                .take(160)
                .flat_map(|row| row[160 * 3..320 * 3].to_vec())
                .collect()
        };
        mean_abs_diff(&centre(&a), &centre(&b))
    };
    let (track, fixed) = (
        centre_change(Camera::Track),
        centre_change(Camera::Gymnasium),
    );
    eprintln!("centre change after walking 6 m: track {track:.2}, gymnasium {fixed:.2}");
    assert!(track < fixed / 2.0, "track {track} vs gymnasium {fixed}");
}

#[test]
fn bad_render_requests_are_refused() {
    assert!(Renderer::new(EnvId::CartPoleV1, RenderOptions::gymnasium()).is_err());
    let odd = RenderOptions {
        width: 481,
        ..RenderOptions::gymnasium()
    };
    let e = Renderer::new(EnvId::PusherV5, odd).err().unwrap();
    assert!(e.to_string().contains("481x480"), "{e}");
    let mut r = Renderer::new(EnvId::PusherV5, RenderOptions::gymnasium()).unwrap();
    let bad = PhysicsState {
        qpos: vec![0.0; 3],
        qvel: vec![0.0; 11],
    };
    let e = r.render(&bad, &mut Vec::new()).unwrap_err();
    assert!(e.to_string().contains("3 qpos"), "{e}");
}

#[test]
fn the_task_camera_shows_pushers_puck_and_goal_larger_and_always_in_frame() {
    let index: Vec<EnvFx> =
        serde_json::from_str(&std::fs::read_to_string(dir().join("frames.json")).unwrap()).unwrap();
    let p = index.iter().find(|e| e.env_id == EnvId::PusherV5).unwrap();
    let start = PhysicsState {
        qpos: p.frames[0].qpos.clone(),
        qvel: p.frames[0].qvel.clone(),
    };
    // qpos 7, 8: the puck's y and x offsets (reset draws y in [-0.3, 0], x in [-0.2, 0.2]);
    // 9, 10: the goal's.
    let with = |k: usize, v: f64| {
        let mut s = start.clone();
        s.qpos[k] = v;
        s
    };
    let changed = |a: &[u8], b: &[u8]| -> usize {
        a.chunks(3)
            .zip(b.chunks(3))
            .filter(|(x, y)| x.iter().zip(*y).any(|(u, v)| u.abs_diff(*v) > 40))
            .count()
    };
    // Pixels that show the puck (or the goal) at `at`: the picture with it there against the
    // picture with it 20 m away.
    let visible = |camera: Camera, at: &PhysicsState, away: &PhysicsState| -> usize {
        let opts = RenderOptions {
            camera,
            preset: Preset::Fast,
            ..RenderOptions::gymnasium()
        };
        let mut r = Renderer::new(EnvId::PusherV5, opts).unwrap();
        let (mut a, mut b, mut c) = (Vec::new(), Vec::new(), Vec::new());
        // The gymnasium camera is placed from the first frame: the start.
        r.render(&start, &mut c).unwrap();
        r.render(at, &mut a).unwrap();
        r.render(away, &mut b).unwrap();
        changed(&a, &b)
    };
    let mut puck = start.clone();
    puck.qpos[8] += 20.0;
    let goal_away = with(10, 20.0);
    let (task, gym) = (
        visible(Camera::Task, &start, &puck),
        visible(Camera::Gymnasium, &start, &puck),
    );
    let (task_goal, gym_goal) = (
        visible(Camera::Task, &start, &goal_away),
        visible(Camera::Gymnasium, &start, &goal_away),
    );
    // At this start the arm hides the puck from Gymnasium's camera altogether.
    eprintln!(
        "pixels at the start: puck task {task}, gymnasium {gym}; goal task {task_goal}, gymnasium {gym_goal}"
    );
    assert!(task > 400, "the puck at the start: {task} pixels");
    assert!(
        task_goal > 3 * gym_goal,
        "goal: task {task_goal} vs gymnasium {gym_goal}"
    );
    // PAIRLAB_RENDER_SHOTS=DIR: DIR/pusher-cameras.png, the start in the task view (fast preset,
    // as labelers see it) beside Gymnasium's own (docs/quickstart.md shows it).
    if let Some(dir) = std::env::var_os("PAIRLAB_RENDER_SHOTS") {
        let mut both = image::RgbImage::new(2 * 480 + 8, 480);
        for (k, opts) in [
            RenderOptions::for_labeling(EnvId::PusherV5),
            RenderOptions::gymnasium(),
        ]
        .into_iter()
        .enumerate()
        {
            let mut r = Renderer::new(EnvId::PusherV5, opts).unwrap();
            let mut rgb = Vec::new();
            r.render(&start, &mut rgb).unwrap();
            let img = image::RgbImage::from_raw(480, 480, rgb).unwrap();
            image::imageops::replace(&mut both, &img, k as i64 * (480 + 8), 0);
        }
        let path = std::path::Path::new(&dir).join("pusher-cameras.png");
        pairlab::render::video::write_image(&path, &both).unwrap();
    }
    // Every corner of the puck's start range is in the task view.
    for (y, x) in [(-0.3, -0.2), (-0.3, 0.2), (0.0, -0.2), (0.0, 0.2)] {
        let mut at = with(7, y);
        at.qpos[8] = x;
        let mut away = at.clone();
        away.qpos[8] += 20.0;
        let n = visible(Camera::Task, &at, &away);
        eprintln!("puck at offsets ({x}, {y}): {n} pixels");
        assert!(n > 400, "puck at offsets ({x}, {y}): {n} pixels");
    }
}
