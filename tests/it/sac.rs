//! `pairlab train sac` end to end on Pusher-v5 with small networks: a run stopped (at its end, or
//! by `kill -9` after a periodic resume state) and resumed ends with the same bits as a run that
//! never stopped; what cannot be resumed is refused; the exported actor loads in `eval`.

use crate::common::ok;
use std::path::Path;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

const SMALL: &[&str] = &[
    "train",
    "sac",
    "--env",
    "Pusher-v5",
    "--learning-starts",
    "500",
    // Smaller than the run: the ring buffer wraps before the end.
    "--buffer-size",
    "2000",
    "--hidden",
    "64,64",
    "--batch",
    "64",
    "--checkpoint-every",
    "1000",
    "--log-every",
    "500",
    "--eval-episodes",
    "0",
];

fn sac(out: &Path, steps: usize, extra: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_pairlab"));
    c.args(SMALL)
        .args([
            "--out",
            out.to_str().unwrap(),
            "--steps",
            &steps.to_string(),
        ])
        .args(extra);
    c
}

fn refused(o: Output, words: &str) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "should have failed");
    assert!(err.contains(words), "expected {words:?} in: {err}");
}

fn bytes(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The metrics without their timings.
fn untimed(dir: &Path) -> Vec<serde_json::Value> {
    let v: Vec<serde_json::Value> =
        serde_json::from_slice(&bytes(&dir.join("metrics.json"))).unwrap();
    v.into_iter()
        .map(|mut r| {
            r["steps_per_second"] = 0.into();
            r
        })
        .collect()
}

fn same_run(a: &Path, b: &Path) {
    for f in [
        "model.safetensors",
        "config.json",
        "resume/nets.safetensors",
        "resume/buffer.bin",
    ] {
        assert!(bytes(&a.join(f)) == bytes(&b.join(f)), "{f} differs");
    }
    assert_eq!(untimed(a), untimed(b));
}

#[test]
fn a_resumed_run_is_bit_identical_to_an_uninterrupted_one() {
    let dir = tempfile::tempdir().unwrap();
    let (whole, parts, killed) = (
        dir.path().join("whole"),
        dir.path().join("parts"),
        dir.path().join("killed"),
    );
    let total = 3000;
    let summary: serde_json::Value =
        serde_json::from_str(&ok(sac(&whole, total, &[]).output().unwrap())).unwrap();
    assert_eq!(summary["steps"], total);

    // Stopped at its end mid-episode (episodes are 100 steps), then resumed with more steps,
    // on one thread where the rest ran on two: the thread count changes nothing.
    ok(sac(&parts, 1750, &["--threads", "1"]).output().unwrap());
    let s: serde_json::Value =
        serde_json::from_slice(&bytes(&parts.join("resume/state.json"))).unwrap();
    assert_eq!(s["steps"], 1750);
    let out = ok(sac(&parts, total, &["--resume"]).output().unwrap());
    let summary: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(summary["resumed_from"], 1750);
    same_run(&whole, &parts);

    // Killed with SIGKILL once a periodic resume state exists, then resumed.
    let mut child = sac(&killed, total, &[])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !killed.join("resume/state.json").exists() {
        assert!(t0.elapsed() < Duration::from_secs(60), "no resume state");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let s: serde_json::Value =
        serde_json::from_slice(&bytes(&killed.join("resume/state.json"))).unwrap();
    let at = s["steps"].as_u64().unwrap();
    assert!(at.is_multiple_of(1000), "a periodic state, at {at}");
    ok(sac(&killed, total, &["--resume"]).output().unwrap());
    same_run(&whole, &killed);

    // What cannot be resumed is refused, and nothing is overwritten by a fresh start.
    let empty = dir.path().join("empty");
    refused(
        sac(&empty, total, &["--resume"]).output().unwrap(),
        "no resume state",
    );
    refused(sac(&whole, total, &[]).output().unwrap(), "--resume");
    refused(
        sac(&whole, 4000, &["--resume", "--gamma", "0.98"])
            .output()
            .unwrap(),
        "gamma: was 0.99, now 0.98",
    );
    refused(
        sac(&whole, 2000, &["--resume"]).output().unwrap(),
        "past --steps 2000",
    );
    same_run(&whole, &parts);

    // The exported actor is an ordinary policy checkpoint.
    let o = Command::new(env!("CARGO_BIN_EXE_pairlab"))
        .args(["eval", "--checkpoint", whole.to_str().unwrap()])
        .args(["--episodes", "2", "--json"])
        .output()
        .unwrap();
    let e: serde_json::Value = serde_json::from_str(&ok(o)).unwrap();
    assert_eq!(e["episodes"], 2);
    assert!(e["mean_return"].as_f64().unwrap().is_finite());
}

/// The last record of `dir`'s metrics.
fn last_record(dir: &Path) -> serde_json::Value {
    untimed(dir).pop().expect("a record")
}

#[test]
fn a_carried_state_without_its_buffer_refills_it_with_the_policy_and_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let (run, carried) = (dir.path().join("run"), dir.path().join("carried"));
    // Stopped mid-episode (episodes are 100 steps).
    ok(sac(&run, 1550, &[]).output().unwrap());
    let state: serde_json::Value =
        serde_json::from_slice(&bytes(&run.join("resume/state.json"))).unwrap();
    // Updates from step 501 on: 1050 by step 1550.
    assert_eq!(last_record(&run)["updates"], 1050);

    // What scripts/humanoid_carry.sh keeps: the state and the networks, not buffer.bin.
    std::fs::create_dir_all(carried.join("resume")).unwrap();
    for f in ["state.json", "nets.safetensors"] {
        std::fs::copy(run.join("resume").join(f), carried.join("resume").join(f)).unwrap();
    }
    refused(
        sac(&carried, 2500, &["--resume", "--refill", "10"])
            .output()
            .unwrap(),
        "below the batch 64",
    );
    let out = ok(sac(&carried, 2500, &["--resume", "--refill", "300"])
        .output()
        .unwrap());
    let summary: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(summary["resumed_from"], 1550);
    assert_eq!(summary["steps"], 2500);
    // Steps 1551..=1850 refill the buffer without a gradient step; 1851..=2500 train.
    assert_eq!(last_record(&carried)["updates"], 1050 + 650);
    let after: serde_json::Value =
        serde_json::from_slice(&bytes(&carried.join("resume/state.json"))).unwrap();
    assert_eq!(after["buffer_len"], 950);
    assert_eq!(after["refill_until"], 1850);
    // The episode in progress is not replayed (another machine may round otherwise): a new
    // one starts at 1550, and nine end by 2500 (at 1650, ..., 2450) after the first run's
    // fifteen.
    assert_eq!(after["episodes"], 24, "{after}");
    assert_eq!(after["episode"]["len"], 50, "{after}");
    // The history before the carry is kept as it was.
    let before: Vec<serde_json::Value> = untimed(&run)[..3].to_vec();
    assert_eq!(state["history"].as_array().unwrap().len(), 3);
    assert_eq!(untimed(&carried)[..3], before[..]);

    // The state it writes is whole again: it resumes bit for bit.
    let copy = dir.path().join("copy");
    std::fs::create_dir_all(copy.join("resume")).unwrap();
    for f in ["state.json", "nets.safetensors", "buffer.bin"] {
        std::fs::copy(carried.join("resume").join(f), copy.join("resume").join(f)).unwrap();
    }
    ok(sac(&carried, 3000, &["--resume"]).output().unwrap());
    ok(sac(&copy, 3000, &["--resume"]).output().unwrap());
    for f in ["resume/nets.safetensors", "resume/buffer.bin"] {
        assert!(
            bytes(&carried.join(f)) == bytes(&copy.join(f)),
            "{f} differs"
        );
    }
}

fn carry(run: &Path, to: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pairlab"))
        .args(["train", "sac-carry", "--run"])
        .arg(run)
        .arg("--out")
        .arg(to)
        .output()
        .unwrap()
}

/// `train sac-carry`'s files, as scripts/humanoid_expert.sh puts them in a new run's resume/.
fn place(carried: &Path, run: &Path) {
    std::fs::create_dir_all(run.join("resume")).unwrap();
    for e in std::fs::read_dir(carried).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), run.join("resume").join(e.file_name())).unwrap();
    }
}

#[test]
fn a_run_carried_with_its_buffer_as_actions_goes_on_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    let (full, run, carried, there) = (p("full"), p("run"), p("carried"), p("there"));
    ok(sac(&full, 3000, &[]).output().unwrap());
    // Stopped mid-episode (episodes are 100 steps) after the 2,000-slot ring buffer wrapped, also
    // mid-episode: its oldest 50 transitions (steps 551..600) lost their episode's start.
    ok(sac(&run, 2550, &[]).output().unwrap());
    let out = ok(carry(&run, &carried));
    let s: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(s["steps"], 2550, "{s}");
    assert_eq!(s["head"], 50, "{s}");
    // Steps 601..=2500 in 19 episodes, and the one in progress.
    assert_eq!(s["episodes"], 20, "{s}");
    assert_eq!(s["transitions"], 2000, "{s}");
    assert!(!carried.join("buffer.bin").exists());
    // Pusher's 7 actions, f32, for the 1,950 replayable transitions.
    assert_eq!(bytes(&carried.join("replay.bin")).len(), 1950 * 7 * 4);
    let size = |f: &Path| std::fs::metadata(f).unwrap().len();
    let buffer = size(&run.join("resume/buffer.bin"));
    let kept: u64 = ["replay.bin", "replay.json", "head.bin"]
        .iter()
        .map(|f| size(&carried.join(f)))
        .sum();
    // Pusher's 23 observations per side; Humanoid's 376 make the ratio some 20x larger.
    assert!(kept < buffer / 4, "{kept} bytes against {buffer}");

    // Resumed elsewhere from nothing but the carried files: the very run that never stopped.
    place(&carried, &there);
    let out = ok(sac(&there, 3000, &["--resume"]).output().unwrap());
    let summary: serde_json::Value = serde_json::from_str(&out).unwrap();
    let rebuilt = serde_json::json!({"transitions": 2000, "episodes": 20, "identical": 20});
    assert_eq!(summary["rebuilt"], rebuilt, "{summary}");
    let written: serde_json::Value =
        serde_json::from_slice(&bytes(&there.join("rebuilt.json"))).unwrap();
    assert_eq!(written, rebuilt);
    same_run(&full, &there);

    // A state without its buffer has nothing to carry; a damaged carry is refused by name.
    refused(carry(&there.join("nowhere"), &p("x")), "no resume state");
    let bare = p("bare");
    std::fs::create_dir_all(bare.join("resume")).unwrap();
    for f in ["state.json", "nets.safetensors"] {
        std::fs::copy(carried.join(f), bare.join("resume").join(f)).unwrap();
    }
    refused(carry(&bare, &p("x")), "there is no buffer.bin");
    let damaged = p("damaged");
    place(&carried, &damaged);
    let actions = bytes(&carried.join("replay.bin"));
    std::fs::write(
        damaged.join("resume/replay.bin"),
        &actions[..actions.len() - 4],
    )
    .unwrap();
    refused(
        sac(&damaged, 3000, &["--resume"]).output().unwrap(),
        "replay.bin has",
    );

    // A machine that replays an episode otherwise (here: a hash that no replay gives) keeps
    // the env's transitions, says how many matched, and goes on from a new episode.
    let other = p("other");
    place(&carried, &other);
    let mut c: serde_json::Value =
        serde_json::from_slice(&bytes(&carried.join("replay.json"))).unwrap();
    let h = c["hashes"][5].as_u64().unwrap();
    c["hashes"][5] = (h ^ 1).into();
    std::fs::write(other.join("resume/replay.json"), c.to_string()).unwrap();
    let out = ok(sac(&other, 3000, &["--resume"]).output().unwrap());
    let summary: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(summary["rebuilt"]["identical"], 19, "{summary}");
    assert_eq!(summary["rebuilt"]["transitions"], 2000, "{summary}");
    let after: serde_json::Value =
        serde_json::from_slice(&bytes(&other.join("resume/state.json"))).unwrap();
    // No refill: gradient steps go on at once (2550 - 500 + 450 by step 3000).
    assert_eq!(last_record(&other)["updates"], 2500);
    // A new episode at 2550 ends at 2650, ..., 2950: 25 before, 4 more.
    assert_eq!(after["episodes"], 29, "{after}");
}
