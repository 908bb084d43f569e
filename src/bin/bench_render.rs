//! Rendering and encoding speed, with Gymnasium's own `MUJOCO_GL=osmesa` rgb_array render loop
//! measured in the same run (`scripts/gym_peer.py render-bench`). 480x480 frames.
//!
//! - render: frames/s of `Renderer::render` alone (one thread; llvmpipe rasterises on its own
//!   threads);
//! - encode: frames/s of the ffmpeg H.264 encoder fed frames already in memory;
//! - render+encode: one video made the way `pairlab render` makes it (render here, encode in
//!   ffmpeg at the same time);
//! - pair: wall time to make one labeling pair's two videos with `render_all` on all cores
//!   (Pusher 101 frames each, Humanoid 1001).
//!
//! Targets: gymnasium preset render+encode >= Gymnasium's render alone; fast preset Pusher pair
//! < 2 s. Run: `make bench-render` (or `cargo run --release --bin bench_render [-- --no-python]`).

use std::process::Command;
use std::time::Instant;

use pairlab::data::trajectory::{Actions, Trajectory};
use pairlab::render::job::{RenderChoice, render_all};
use pairlab::render::video::{Fps, VideoEncoder};
use pairlab::render::{Camera, Preset, RenderOptions, Renderer};
use pairlab::sim::rng::NpRandom;
use pairlab::sim::{Action, ActionSpace, EnvId, EnvSpec, PhysicsState};

/// A trajectory of `steps` random-action steps that keeps going past a fall (so Humanoid has
/// the 1000 steps of a full-length episode to render).
fn trajectory(id: EnvId, steps: usize, seed: u64) -> Trajectory {
    let mut env = EnvSpec::new(id).build().unwrap();
    let ActionSpace::Box { low, high } = env.action_space() else {
        unreachable!()
    };
    let mut rng = NpRandom::from_seed(seed);
    let obs0 = env.reset(seed);
    let s0 = env.state();
    let (mut qpos, mut qvel, mut actions) = (vec![s0.qpos.clone()], vec![s0.qvel.clone()], vec![]);
    let mut rewards = vec![];
    for _ in 0..steps {
        let a: Vec<f32> = low
            .iter()
            .zip(&high)
            .map(|(&l, &h)| rng.uniform(l as f64 * 0.3, h as f64 * 0.3) as f32)
            .collect();
        let s = env.step(Action::Box(&a)).unwrap();
        rewards.push(s.reward);
        actions.push(a);
        let st = env.state();
        qpos.push(st.qpos);
        qvel.push(st.qvel);
    }
    Trajectory {
        env_id: id,
        obs_layout: None,
        seed,
        policy: "bench".into(),
        policy_seed: None,
        temperature: None,
        qpos0: s0.qpos,
        qvel0: s0.qvel,
        observations: vec![obs0; steps + 1],
        actions: Actions::Box(actions),
        rewards,
        reward_terms: Default::default(),
        terminated: false,
        truncated: true,
        qpos,
        qvel,
        noise_window: None,
        noise_cost: None,
    }
}

fn render_fps(t: &Trajectory, opts: RenderOptions, frames: &mut Vec<Vec<u8>>) -> f64 {
    let mut r = Renderer::new(t.env_id, opts).unwrap();
    let mut rgb = Vec::new();
    let first = PhysicsState {
        qpos: t.qpos[0].clone(),
        qvel: t.qvel[0].clone(),
    };
    r.render(&first, &mut rgb).unwrap(); // context warm-up outside the timing
    r.start_sequence();
    frames.clear();
    let t0 = Instant::now();
    for (q, v) in t.qpos.iter().zip(&t.qvel) {
        r.render(
            &PhysicsState {
                qpos: q.clone(),
                qvel: v.clone(),
            },
            &mut rgb,
        )
        .unwrap();
        frames.push(rgb.clone());
    }
    frames.len() as f64 / t0.elapsed().as_secs_f64()
}

fn encode_fps(frames: &[Vec<u8>], fps: Fps, dir: &std::path::Path) -> f64 {
    let path = dir.join("encode.mp4");
    let t0 = Instant::now();
    let mut enc = VideoEncoder::start(&path, 480, 480, fps).unwrap();
    for f in frames {
        enc.push(f).unwrap();
    }
    let n = enc.finish().unwrap();
    n as f64 / t0.elapsed().as_secs_f64()
}

fn together_fps(t: &Trajectory, opts: RenderOptions, dir: &std::path::Path) -> f64 {
    let mut r = Renderer::new(t.env_id, opts).unwrap();
    let mut rgb = Vec::new();
    let first = PhysicsState {
        qpos: t.qpos[0].clone(),
        qvel: t.qvel[0].clone(),
    };
    r.render(&first, &mut rgb).unwrap();
    let t0 = Instant::now();
    let n = pairlab::render::job::render_trajectory(
        &mut r,
        t,
        None,
        &dir.join("together.mp4"),
        &dir.join("together.png"),
    )
    .unwrap();
    n as f64 / t0.elapsed().as_secs_f64()
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let with_python = !args.iter().any(|a| a == "--no-python");
    // The gymnasium-preset Humanoid pair (2 x 1001 frames at ~11 fps) takes minutes.
    let skip_slow = args.iter().any(|a| a == "--skip-slow-pair");
    let dir = tempfile::tempdir().unwrap();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!("bench_render: 480x480, {cores} cores");

    let gym: Option<serde_json::Value> = with_python.then(|| {
        let root = env!("CARGO_MANIFEST_DIR");
        let o = Command::new(format!("{root}/.deps/venv/bin/python"))
            .args([
                &format!("{root}/scripts/gym_peer.py"),
                "render-bench",
                "--frames",
                "60",
            ])
            .output()
            .expect("python peer (make setup)");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice(&o.stdout).unwrap()
    });

    println!(
        "\n{:12} {:10} {:>10} {:>10} {:>14} {:>12} {:>14} {:>10}",
        "env",
        "preset",
        "render/s",
        "encode/s",
        "render+enc/s",
        "gym render/s",
        "r+e / gym",
        "pair (s)"
    );
    for (id, len) in [(EnvId::PusherV5, 100), (EnvId::HumanoidV5, 1000)] {
        let short = trajectory(id, if id == EnvId::PusherV5 { 100 } else { 200 }, 1);
        let pair = [trajectory(id, len, 2), trajectory(id, len, 3)];
        let fps = Fps::for_dt(EnvSpec::new(id).build().unwrap().dt());
        let g = gym.as_ref().and_then(|g| g[id.as_str()].as_f64());
        for preset in [Preset::Gymnasium, Preset::Fast] {
            let camera = if id == EnvId::HumanoidV5 && preset == Preset::Fast {
                Camera::Track
            } else {
                Camera::Gymnasium
            };
            let opts = RenderOptions {
                preset,
                camera,
                ..RenderOptions::gymnasium()
            };
            let mut frames = Vec::new();
            let r = render_fps(&short, opts, &mut frames);
            let e = encode_fps(&frames, fps, dir.path());
            let both = together_fps(&short, opts, dir.path());
            if skip_slow && id == EnvId::HumanoidV5 && preset == Preset::Gymnasium {
                println!(
                    "{:12} {:10} {:>10.1} {:>10.1} {:>14.1} {:>12} {:>14} {:>10}",
                    id.as_str(),
                    preset.to_string(),
                    r,
                    e,
                    both,
                    g.map_or("-".into(), |g| format!("{g:.1}")),
                    g.map_or("-".into(), |g| format!("{:.2}", both / g)),
                    "skipped"
                );
                continue;
            }
            let t0 = Instant::now();
            let choice = RenderChoice {
                camera: Some(camera),
                preset: Some(preset),
                width: None,
                height: None,
            };
            let vids = render_all(
                &pair,
                None,
                &dir.path().join("pair"),
                "p",
                choice,
                cores,
                &|_| {},
            )
            .unwrap();
            let pair_s = t0.elapsed().as_secs_f64();
            assert!(vids.iter().all(|v| v.frames == len + 1));
            println!(
                "{:12} {:10} {:>10.1} {:>10.1} {:>14.1} {:>12} {:>14} {:>10.2}",
                id.as_str(),
                preset.to_string(),
                r,
                e,
                both,
                g.map_or("-".into(), |g| format!("{g:.1}")),
                g.map_or("-".into(), |g| format!("{:.2}", both / g)),
                pair_s
            );
        }
    }
    println!(
        "\nrender+enc/s: one video, rendering here while ffmpeg encodes; gym render/s: Gymnasium's\n\
         env.render() alone (MUJOCO_GL=osmesa, its defaults). Targets: gymnasium preset r+e / gym >= 1;\n\
         fast preset Pusher pair < 2 s. Pair: two videos on {cores} threads, {} + {} frames.",
        101, 101
    );
}
