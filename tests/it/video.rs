//! `pairlab render` end to end: real rollouts, real OSMesa rendering, real ffmpeg encoding,
//! checked by decoding the files (ffprobe, ffmpeg) and by playing them in headless Chromium.

use crate::common::{ok, pairlab};
use std::path::{Path, PathBuf};
use std::process::Command;

fn rollout(dir: &Path, env: &str, episodes: usize, seed: u64) -> PathBuf {
    let out = dir.join(format!("{}.jsonl", env.to_lowercase()));
    ok(pairlab(&[
        "rollout",
        "--env",
        env,
        "--episodes",
        &episodes.to_string(),
        "--seed",
        &seed.to_string(),
        "--out",
        out.to_str().unwrap(),
    ]));
    out
}

fn probe(video: &Path) -> serde_json::Value {
    let o = Command::new("ffprobe")
        .args(["-v", "error", "-count_frames", "-show_entries"])
        .arg("stream=codec_name,profile,width,height,r_frame_rate,nb_read_frames,pix_fmt:format=format_name")
        .args(["-of", "json"])
        .arg(video)
        .output()
        .expect("ffprobe (make setup installs ffmpeg)");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

/// Decodes every frame to RGB.
fn decode(video: &Path, w: usize, h: usize) -> Vec<Vec<u8>> {
    let o = Command::new("ffmpeg")
        .args(["-v", "error", "-i"])
        .arg(video)
        .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "pipe:1"])
        .output()
        .unwrap();
    assert!(o.status.success());
    o.stdout.chunks(w * h * 3).map(|c| c.to_vec()).collect()
}

fn mean_abs(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| x.abs_diff(*y) as f64)
        .sum::<f64>()
        / a.len() as f64
}

#[test]
fn rendered_videos_have_every_frame_at_real_time_and_play_in_chromium() {
    let dir = tempfile::tempdir().unwrap();
    for (env, fps, seed) in [("Pusher-v5", "20/1", 0u64), ("Humanoid-v5", "200/3", 5)] {
        let file = rollout(dir.path(), env, 2, seed);
        let trajs = pairlab::data::trajectory::read_jsonl(&file).unwrap();
        let out = dir.path().join(format!("videos-{env}"));
        let stdout = ok(pairlab(&[
            "render",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]));
        assert!(stdout.contains("2 videos"), "{stdout}");
        let stem = file.file_stem().unwrap().to_str().unwrap();
        let index: Vec<serde_json::Value> = serde_json::from_str(
            &std::fs::read_to_string(out.join(format!("{stem}-index.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(index.len(), 2);
        for (i, t) in trajs.iter().enumerate() {
            let video = out.join(format!("{stem}-{i:04}.mp4"));
            assert_eq!(index[i]["video"].as_str().unwrap(), video.to_str().unwrap());
            let p = probe(&video);
            let s = &p["streams"][0];
            assert_eq!(s["codec_name"], "h264", "{p}");
            assert_eq!(s["pix_fmt"], "yuv420p");
            assert_eq!(
                (s["width"].as_u64(), s["height"].as_u64()),
                (Some(480), Some(480))
            );
            assert_eq!(s["r_frame_rate"], fps, "{env}: real-time rate");
            let frames: usize = s["nb_read_frames"].as_str().unwrap().parse().unwrap();
            assert_eq!(
                frames,
                t.len() + 1,
                "{env}: one frame per stored state, none dropped"
            );
            assert!(p["format"]["format_name"].as_str().unwrap().contains("mp4"));

            // Fast start: the index (moov) comes before the media data (mdat).
            let bytes = std::fs::read(&video).unwrap();
            let find = |tag: &[u8]| bytes.windows(4).position(|w| w == tag).unwrap();
            assert!(find(b"moov") < find(b"mdat"), "{env}: not fast-start");

            let decoded = decode(&video, 480, 480);
            assert_eq!(decoded.len(), frames);
            for f in &decoded {
                let distinct: std::collections::HashSet<&[u8]> = f.chunks(3).collect();
                assert!(distinct.len() > 20, "{env}: a blank frame");
            }
            let change = mean_abs(&decoded[0], decoded.last().unwrap());
            assert!(
                change > 0.5,
                "{env}: the picture does not change over time ({change})"
            );

            // The poster is the first frame.
            let poster = out.join(format!("{stem}-{i:04}.png"));
            let buf = image::open(&poster).unwrap().into_rgb8().into_raw();
            assert!(
                mean_abs(&buf, &decoded[0]) < 4.0,
                "{env}: poster differs from frame 0"
            );
        }

        // A real browser plays it, reports its length and size, and seeks.
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let o = Command::new("node")
            .arg(root.join("tests/browser/play_video.mjs"))
            .arg(out.join(format!("{stem}-0000.mp4")))
            .output()
            .expect("node (make setup)");
        let played = ok(o);
        let v: serde_json::Value = serde_json::from_str(played.trim()).unwrap();
        let expect = (trajs[0].len() + 1) as f64
            / if env == "Pusher-v5" {
                20.0
            } else {
                200.0 / 3.0
            };
        assert!(
            (v["duration"].as_f64().unwrap() - expect).abs() < 0.05,
            "{env}: {v}"
        );
        assert_eq!(v["width"], 480);
        assert!(v["error"].is_null(), "{env}: {v}");
        assert!(
            v["played_to"].as_f64().unwrap() > 0.1,
            "{env}: did not play: {v}"
        );
        assert!(
            v["presented"].as_u64().unwrap() >= 3,
            "{env}: no frames shown: {v}"
        );
        assert!(
            (v["after_seek"].as_f64().unwrap() - v["seek_target"].as_f64().unwrap()).abs() < 0.1,
            "{env}: {v}"
        );
    }
}

#[test]
fn render_refuses_what_it_cannot_render() {
    let dir = tempfile::tempdir().unwrap();
    let cart = rollout(dir.path(), "CartPole-v1", 1, 0);
    let out = dir.path().join("v");
    let o = pairlab(&[
        "render",
        cart.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("CartPole-v1 has no MuJoCo scene"));
    let o = pairlab(&[
        "render",
        "/nonexistent.jsonl",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent.jsonl"));
    let pusher = rollout(dir.path(), "Pusher-v5", 1, 0);
    let o = pairlab(&[
        "render",
        pusher.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--width",
        "401",
    ]);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("401x480"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = pairlab(&[
        "render",
        pusher.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--preset",
        "ultra",
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown preset \"ultra\""));
    // Nothing half-written was left behind by the failures.
    if out.exists() {
        for e in std::fs::read_dir(&out).unwrap() {
            let name = e.unwrap().file_name().into_string().unwrap();
            assert!(!name.contains("partial"), "{name}");
        }
    }
}

#[test]
fn the_egl_backend_renders_the_same_video_as_osmesa() {
    // On this machine EGL runs on Mesa's software device; on a GPU machine it is the fast path.
    // The backend is chosen per process, so each render is its own `pairlab` process.
    let dir = tempfile::tempdir().unwrap();
    let file = rollout(dir.path(), "Pusher-v5", 1, 9);
    let mut bytes = Vec::new();
    for backend in ["osmesa", "egl"] {
        let out = dir.path().join(backend);
        let o = Command::new(env!("CARGO_BIN_EXE_pairlab"))
            .args([
                "render",
                file.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ])
            .env("PAIRLAB_GL", backend)
            .output()
            .unwrap();
        ok(o);
        bytes.push((
            std::fs::read(out.join("pusher-v5-0000.png")).unwrap(),
            std::fs::read(out.join("pusher-v5-0000.mp4")).unwrap(),
        ));
    }
    assert!(bytes[0].0 == bytes[1].0, "EGL and OSMesa posters differ");
    // x264 is deterministic: identical frames in, identical file out.
    assert!(bytes[0].1 == bytes[1].1, "EGL and OSMesa videos differ");
    let o = Command::new(env!("CARGO_BIN_EXE_pairlab"))
        .args([
            "render",
            file.to_str().unwrap(),
            "--out",
            dir.path().join("x").to_str().unwrap(),
        ])
        .env("PAIRLAB_GL", "glide")
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("PAIRLAB_GL=\"glide\" is not a backend"));
}
