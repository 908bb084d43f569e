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
    // No lapses and a tau that makes every clear difference decide: each label is the clip's.
    let o = Command::new("python3")
        .arg(&script)
        .args(["--base", &server.base, "--token", ADMIN, "--labelers", "1"])
        .args(["--lapse", "0", "--agreement", "0.99999"])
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
