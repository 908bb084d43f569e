//! `scripts/simulate_labelers.py` (the simulated-human rows of docs/results.md) against the real
//! server: it must recognise every video the server sends, padding and all, and every label the
//! server stores must be the one the simulated labeler pressed.

use std::process::Command;

use serde_json::Value;

use crate::common::*;

#[test]
fn the_simulated_labelers_label_every_pair_through_the_real_server() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let server = start(&data, &[]);
    let summary = dir.path().join("summary.json");
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/simulate_labelers.py");
    let o = Command::new("python3")
        .arg(&script)
        .args(["--base", &server.base, "--token", ADMIN, "--labelers", "2"])
        .arg("--summary")
        .arg(&summary)
        .output()
        .expect("python3 runs");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    // The template project wants 2 labels on each of its pairs.
    let answered: u64 = s["labels_answered"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(answered, 2 * PAIRS as u64, "{s}");
    let check = &s["oracle_check"];
    assert_eq!(check["labels"], check["stored_as_simulated"], "{s}");
    assert_eq!(check["problems"].as_array().unwrap().len(), 0, "{s}");
}

#[tokio::test(flavor = "multi_thread")]
async fn on_clips_the_simulated_labelers_judge_the_shown_steps() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let rollouts = template_rollouts();
    ok(pairlab(&[
        "pairs",
        "add",
        "--data",
        data.to_str().unwrap(),
        "--trajectories",
        rollouts.to_str().unwrap(),
        "--segment",
        "20",
        "--seed",
        "3",
        "--repeat-fraction",
        "0",
    ]));
    let server = start(&data, &[]);
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/simulate_labelers.py");
    // The teacher that sees the true rewards (`legacy`), no lapses and a beta that makes every
    // clear difference decide: each label is the clip's.
    let o = Command::new("python3")
        .arg(&script)
        .args(["--base", &server.base, "--token", ADMIN, "--labelers", "1"])
        .args([
            "--teacher",
            "legacy",
            "--lapse",
            "0",
            "--agreement",
            "0.99999",
        ])
        .output()
        .expect("python3 runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (_, pairs) = api_get(&server.base, "/api/v1/pairs").await;
    let pairs = pairs["items"].as_array().unwrap().clone();
    let (_, labels) = api_get(&server.base, "/api/v1/labels").await;
    let labels = labels["items"].as_array().unwrap().clone();
    assert_eq!(labels.len(), PAIRS);
    // Somewhere the whole episodes rank the pair otherwise than the clips, or this checks nothing.
    let mut differ = 0;
    for l in &labels {
        let p = pairs.iter().find(|p| p["id"] == l["pair_id"]).unwrap();
        assert_eq!(l["chosen_traj"], p["synthetic_chosen"], "{l} on {p}");
        let by_episode = if p["return_a"].as_f64() > p["return_b"].as_f64() {
            &p["traj_a"]
        } else {
            &p["traj_b"]
        };
        differ += usize::from(by_episode != &p["synthetic_chosen"]);
    }
    assert!(differ > 0, "every pair's clip agrees with its episode");
}

fn script() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/simulate_labelers.py")
}

/// The teacher's math (Bradley–Terry, mistakes, equal and skip thresholds, myopic weights, the
/// calibration, the visible returns, the fixed draw count), as the script's own unit tests.
#[test]
fn the_teachers_math_passes_its_self_test() {
    let o = Command::new("python3")
        .arg(script())
        .arg("--self-test")
        .output()
        .expect("python3 runs");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let s: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(s["self_test"]["failures"], 0, "{err}");
    assert_eq!(s["self_test"]["errors"], 0, "{err}");
    assert!(s["self_test"]["run"].as_u64().unwrap() >= 10, "{s}");
}

/// Pusher's visible return of a whole episode, computed here from the API's arrays on its own:
/// each step's -(|object - goal| + 0.5 |fingertip - object|) from the state after it.
fn pusher_visible(traj: &Value) -> f64 {
    let obs = traj["observations"].as_array().unwrap();
    let dist = |o: &[f64], a: usize, b: usize| {
        (0..3)
            .map(|k| (o[a + k] - o[b + k]).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    obs[1..]
        .iter()
        .map(|row| {
            let o: Vec<f64> = row
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            -(dist(&o, 17, 20) + 0.5 * dist(&o, 14, 17))
        })
        .sum()
}

/// B-Pref's `equal` teacher end to end: deterministic (beta = inf, no lapses), it answers
/// `equal` (the page's 3 key) where the clips' visible returns differ by less than its
/// threshold and otherwise picks the clip a viewer sees doing better, whatever the control
/// cost (which the true return, and so the synthetic label, counts).
#[tokio::test(flavor = "multi_thread")]
async fn the_equal_teacher_judges_what_a_viewer_sees_through_the_real_server() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let server = start(&data, &[]);
    let (_, pairs) = api_get(&server.base, "/api/v1/pairs").await;
    let pairs = pairs["items"].as_array().unwrap().clone();
    let mut visible = std::collections::HashMap::new();
    for p in &pairs {
        for side in ["traj_a", "traj_b"] {
            let id = p[side].as_i64().unwrap();
            let (_, t) = api_get(
                &server.base,
                &format!("/api/v1/trajectories/{id}?arrays=true"),
            )
            .await;
            visible.insert(id, pusher_visible(&t["trajectory"]));
        }
    }
    let gap = |p: &Value| {
        (visible[&p["traj_a"].as_i64().unwrap()] - visible[&p["traj_b"].as_i64().unwrap()]).abs()
    };
    // A threshold between the second and third smallest gaps: two pairs equal, two judged.
    let mut gaps: Vec<f64> = pairs.iter().map(gap).collect();
    gaps.sort_by(f64::total_cmp);
    let threshold = 0.5 * (gaps[1] + gaps[2]);
    let margin = visible.values().map(|v| v.abs()).sum::<f64>() / visible.len() as f64;
    let summary = dir.path().join("summary.json");
    let o = Command::new("python3")
        .arg(script())
        .args(["--base", &server.base, "--token", ADMIN, "--labelers", "2"])
        .args([
            "--teacher",
            "equal",
            "--equal",
            &(threshold / margin).to_string(),
        ])
        .arg("--summary")
        .arg(&summary)
        .output()
        .expect("python3 runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    let t = &s["teacher"];
    assert_eq!(t["preset"], "equal", "{s}");
    assert_eq!(t["view"], "visible", "{s}");
    assert_eq!(t["beta_infinite"], true, "{s}");
    assert!(
        (t["thres_equal"].as_f64().unwrap() - threshold).abs() < 1e-9 * margin,
        "{s}"
    );
    assert_eq!(
        s["oracle_check"]["labels"], s["oracle_check"]["stored_as_simulated"],
        "{s}"
    );
    let (_, labels) = api_get(&server.base, "/api/v1/labels").await;
    let labels = labels["items"].as_array().unwrap().clone();
    assert_eq!(labels.len(), 2 * PAIRS);
    let mut equal = 0;
    for l in &labels {
        let p = pairs.iter().find(|p| p["id"] == l["pair_id"]).unwrap();
        if gap(p) < threshold {
            assert_eq!(l["choice"], "equal", "{l} on {p}");
            assert!(l["chosen_traj"].is_null(), "{l}");
            equal += 1;
        } else {
            let (a, b) = (p["traj_a"].as_i64().unwrap(), p["traj_b"].as_i64().unwrap());
            let seen = if visible[&a] > visible[&b] { a } else { b };
            assert_eq!(l["chosen_traj"].as_i64(), Some(seen), "{l} on {p}");
        }
    }
    assert_eq!(equal, 4, "two pairs, two labels each");
    assert_eq!(s["total"]["equal"], 4, "{s}");
    // The view is not the reward: a random policy's control cost (which no video shows) is
    // most of its return, and the visible return leaves it out.
    for p in &pairs {
        for (t, r) in [("traj_a", "return_a"), ("traj_b", "return_b")] {
            let (seen, ret) = (visible[&p[t].as_i64().unwrap()], p[r].as_f64().unwrap());
            assert!(
                ret < seen - 10.0,
                "{t} of {p}: return {ret}, visible {seen}"
            );
        }
    }
}
