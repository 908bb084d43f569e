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
