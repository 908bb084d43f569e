//! The real `pairlab rollout` binary: its files, their independence from the thread count, its
//! errors, and a replay of what it wrote through Gymnasium itself (the peer venv that
//! scripts/setup.sh installs).

use crate::common::{ok, pairlab};
use std::path::{Path, PathBuf};
use std::process::Command;

use pairlab::data::trajectory::{Actions, read_jsonl};

fn rollout(
    dir: &Path,
    env: &str,
    policy: &str,
    episodes: usize,
    seed: u64,
    threads: usize,
) -> PathBuf {
    let out = dir.join(format!("{env}-{policy}-{threads}.jsonl"));
    let o = pairlab(&[
        "rollout",
        "--env",
        env,
        "--policy",
        policy,
        "--episodes",
        &episodes.to_string(),
        "--seed",
        &seed.to_string(),
        "--threads",
        &threads.to_string(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains(&format!("{episodes} episodes")), "{stdout}");
    out
}

#[test]
fn rollout_files_hold_complete_trajectories_and_do_not_depend_on_threads() {
    let dir = tempfile::tempdir().unwrap();
    for (env, episodes) in [("Pusher-v5", 5), ("Humanoid-v5", 6), ("CartPole-v1", 7)] {
        let one = rollout(dir.path(), env, "random", episodes, 40, 1);
        let two = rollout(dir.path(), env, "random", episodes, 40, 2);
        assert_eq!(
            std::fs::read(&one).unwrap(),
            std::fs::read(&two).unwrap(),
            "{env}"
        );
        let trajs = read_jsonl(&one).unwrap();
        assert_eq!(trajs.len(), episodes);
        for (i, t) in trajs.iter().enumerate() {
            assert_eq!(t.env_id.as_str(), env);
            assert_eq!(t.seed, 40 + i as u64);
            assert!(t.terminated || t.truncated);
            assert_eq!(t.observations.len(), t.len() + 1);
            assert_eq!(t.qpos[0], t.qpos0);
            assert_eq!(t.qvel[0], t.qvel0);
            match (&t.actions, env) {
                (Actions::Discrete(a), "CartPole-v1") => assert!(a.iter().all(|x| *x < 2)),
                (Actions::Box(a), _) => assert!(
                    a.iter()
                        .all(|r| r.len() == if env == "Pusher-v5" { 7 } else { 17 })
                ),
                _ => panic!("{env}: wrong action kind"),
            }
        }
        // The raw file has the documented field names.
        let line = std::fs::read_to_string(&one).unwrap();
        let v: serde_json::Value = serde_json::from_str(line.lines().next().unwrap()).unwrap();
        for field in [
            "env_id",
            "seed",
            "qpos0",
            "qvel0",
            "observations",
            "actions",
            "rewards",
            "reward_terms",
            "terminated",
            "truncated",
            "qpos",
            "qvel",
        ] {
            assert!(v.get(field).is_some(), "{env}: no field {field}");
        }
    }
}

#[test]
fn humanoid_v4_layout_has_376_entries() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("h.jsonl");
    let o = pairlab(&[
        "rollout",
        "--env",
        "Humanoid-v5",
        "--obs-layout",
        "v4-376",
        "--episodes",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t = &read_jsonl(&out).unwrap()[0];
    assert!(t.observations.iter().all(|o| o.len() == 376));
}

#[test]
fn bad_requests_fail_with_a_clear_message_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.jsonl");
    let out_s = out.to_str().unwrap();
    let cases: [(&[&str], &str); 5] = [
        (
            // Not a native env nor a model known here (Gymnasium's, or --data's).
            &["rollout", "--env", "Pusher-v6", "--out", out_s],
            "no env or model named \"Pusher-v6\"",
        ),
        (
            &[
                "rollout",
                "--env",
                "Pusher-v5",
                "--episodes",
                "0",
                "--out",
                out_s,
            ],
            "--episodes must be at least 1",
        ),
        (
            &[
                "rollout",
                "--env",
                "Pusher-v5",
                "--policy",
                "nets/bc.safetensors",
                "--out",
                out_s,
            ],
            "nets/bc.safetensors/config.json",
        ),
        (
            &[
                "rollout",
                "--env",
                "Pusher-v5",
                "--obs-layout",
                "v4-376",
                "--out",
                out_s,
            ],
            "--obs-layout applies to Humanoid-v5 only",
        ),
        (
            &[
                "rollout",
                "--env",
                "Pusher-v5",
                "--out",
                "/nonexistent-dir/x.jsonl",
            ],
            "/nonexistent-dir",
        ),
    ];
    for (args, message) in cases {
        let o = pairlab(args);
        assert!(!o.status.success(), "{args:?} should fail");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(message), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        0,
        "nothing written"
    );
}

/// What pairlab writes, Gymnasium reproduces: same seed => same initial state, same float32
/// actions => same observations, rewards, reward terms and physics state, every step.
#[test]
fn gymnasium_replays_pairlab_rollouts_exactly() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let py = root.join(".deps/venv/bin/python");
    assert!(py.exists(), "{} is missing: run `make setup`", py.display());
    let dir = tempfile::tempdir().unwrap();
    for (env, n) in [("Pusher-v5", 3), ("Humanoid-v5", 3), ("CartPole-v1", 3)] {
        let file = rollout(dir.path(), env, "random", n, 7, 2);
        // Converted to Parquet, read there by pyarrow, replayed by Gymnasium; and converted
        // back, the same JSON bytes as the rollout wrote.
        let pq = dir.path().join(format!("{env}.parquet"));
        ok(pairlab(&[
            "convert",
            file.to_str().unwrap(),
            pq.to_str().unwrap(),
        ]));
        let back = dir.path().join(format!("{env}-back.jsonl"));
        ok(pairlab(&[
            "convert",
            pq.to_str().unwrap(),
            back.to_str().unwrap(),
        ]));
        assert_eq!(
            std::fs::read(&back).unwrap(),
            std::fs::read(&file).unwrap(),
            "{env}"
        );
        let o = Command::new(&py)
            .arg(root.join("scripts/gym_peer.py"))
            .args(["replay", pq.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let report: Vec<serde_json::Value> = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(report.len(), n);
        for r in report {
            assert_eq!(r["steps"], r["gym_steps"], "{r}");
            assert_eq!(r["terminated_same"], true, "{r}");
            assert_eq!(r["truncated_same"], true, "{r}");
            for (k, v) in r.as_object().unwrap() {
                if let Some(d) = v
                    .as_f64()
                    .filter(|_| !["seed", "steps", "gym_steps"].contains(&k.as_str()))
                {
                    assert!(d <= 1e-9, "{env}: {k} differs by {d}: {r}");
                }
            }
        }
    }
}

#[test]
fn a_killed_rollout_leaves_no_file_behind_at_its_path() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("big.jsonl");
    let mut child = Command::new(env!("CARGO_BIN_EXE_pairlab"))
        .args([
            "rollout",
            "--env",
            "Humanoid-v5",
            "--policy",
            "zero",
            "--episodes",
            "100000",
        ])
        .args(["--out", out.to_str().unwrap()])
        .spawn()
        .unwrap();
    // Wait until it has started writing its temporary file, then kill it hard.
    let started = std::time::Instant::now();
    while std::fs::read_dir(dir.path()).unwrap().count() == 0 {
        assert!(started.elapsed().as_secs() < 30, "rollout never started");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::thread::sleep(std::time::Duration::from_millis(300));
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!out.exists(), "a half-written file at the output path");
}

#[test]
fn the_binary_finds_libmujoco_without_ld_library_path() {
    // cargo puts native library folders on LD_LIBRARY_PATH for tests; a user's shell does not.
    let o = Command::new(env!("CARGO_BIN_EXE_pairlab"))
        .arg("envs")
        .env_remove("LD_LIBRARY_PATH")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("Humanoid-v5 obs 348"), "{stdout}");
}
