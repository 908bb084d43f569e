//! The loop, end to end against the real server: two short rounds on Pusher with labelers
//! answering through the labeling page's own calls, a restart of the server mid-round, an
//! excluded labeler whose labels neither count nor train, a promoted round whose policy the
//! next round's pairs come from, and a round that is not promoted.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::common::*;

fn serve(data: &Path) -> Server {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_pairlab"));
    cmd.env("PAIRLAB_LOOP_TICK_MS", "200");
    start_command(cmd, data, &[])
}

fn pusher_bc() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/pusher-bc")
}

async fn the_loop(base: &str, id: i64) -> Value {
    let (s, v) = api_get(base, &format!("/api/v1/loops/{id}")).await;
    assert_eq!(s, 200, "{v}");
    v
}

/// Polls the loop until `done` holds of it (or fails after `secs`, showing it).
async fn wait_loop(base: &str, id: i64, secs: u64, done: impl Fn(&Value) -> bool) -> Value {
    let t0 = Instant::now();
    loop {
        let v = the_loop(base, id).await;
        if done(&v) {
            return v;
        }
        assert!(
            t0.elapsed().as_secs() < secs,
            "the loop did not get there in {secs} s: {v:#}"
        );
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
}

fn round(v: &Value, n: usize) -> &Value {
    &v["rounds"][n - 1]
}

/// Answers up to `n` of the pairs the labeler is given (waiting for pairs while `more` says
/// so); returns how many it answered.
async fn label(l: &Labeler, n: usize, more: impl AsyncFn() -> bool) -> usize {
    let mut done = 0;
    while done < n {
        let q = l.queue().await;
        let Some(a) = q.first() else {
            if !more().await {
                break;
            }
            tokio::time::sleep(Duration::from_millis(300)).await;
            continue;
        };
        let choice = if done % 3 == 0 { "right" } else { "left" };
        let (s, v) = l.answer(a["id"].as_str().unwrap(), choice).await;
        assert_eq!(s, 200, "{v}");
        done += 1;
    }
    done
}

async fn labels_of(base: &str, name: &str) -> Vec<i64> {
    let (s, v) = api_get(base, &format!("/api/v1/labels?labeler={name}&limit=1000")).await;
    assert_eq!(s, 200, "{v}");
    v["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["id"].as_i64().unwrap())
        .collect()
}

#[tokio::test(flavor = "multi_thread")]
async fn a_loop_runs_two_rounds_through_a_restart_with_an_excluded_labeler() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    let mut server = serve(&data);
    let base = server.base.clone();

    // Refusals name the problem, and nothing is started.
    for (body, want) in [
        (json!({"labels_per_round": 5}), "policy is required"),
        (
            json!({"policy": pusher_bc(), "labels_per_round": 1}),
            "labels_per_round must be in 2..=100000",
        ),
        (
            json!({"policy": pusher_bc(), "project": "nope"}),
            "no project named \"nope\"",
        ),
        (
            json!({"policy": pusher_bc(), "strategy": "best"}),
            "not a loop",
        ),
        (json!({"policy": "/no/such/ckpt"}), "/no/such/ckpt"),
    ] {
        let (s, v) = api_post(&base, "/api/v1/loops", body).await;
        assert_eq!(s, 422, "{v}");
        assert_eq!(v["error"]["code"], "bad_loop", "{v}");
        assert!(
            v["error"]["message"].as_str().unwrap().contains(want),
            "{v}"
        );
    }
    let (_, v) = api_get(&base, "/api/v1/loops").await;
    assert_eq!(v, json!([]));

    let alice = Labeler::join(&base, &new_labeler(&base, "alice").await).await;
    let mallory = Labeler::join(&base, &new_labeler(&base, "mallory").await).await;
    let (s, v) = api_post(
        &base,
        "/api/v1/exclusions",
        json!({"labeler": "mallory", "reason": "answers at random"}),
    )
    .await;
    assert_eq!(s, 201, "{v}");

    const PER_ROUND: usize = 6;
    let (s, v) = api_post(
        &base,
        "/api/v1/loops",
        json!({
            "policy": pusher_bc(),
            "labels_per_round": PER_ROUND,
            "rounds": 2,
            "strategy": "gap",
            "pairs_per_round": 8,
            "eval_episodes": 4,
            // Round 1 is promoted whatever its gain; round 2's rule is changed below.
            "min_gain": -1e9,
            "dpo": {"epochs": 2, "batch": 4, "eval_episodes": 0, "lr": 1e-4}
        }),
    )
    .await;
    assert_eq!(s, 201, "{v}");
    let id = v["id"].as_i64().unwrap();
    assert_eq!(v["state"], "running");
    let bc = std::fs::canonicalize(pusher_bc())
        .unwrap()
        .display()
        .to_string();
    assert_eq!(v["current"], bc);
    // One live loop per project.
    let (s, v) = api_post(&base, "/api/v1/loops", json!({"policy": pusher_bc()})).await;
    assert_eq!(s, 422, "{v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("live loop")
    );

    // Round 1: the pairs come from the base, then the queue is scored, then labeling.
    let v = wait_loop(&base, id, 240, |v| round(v, 1)["stage"] == "labeling").await;
    let r1 = round(&v, 1);
    let (_, pairs_job) = api_get(
        &base,
        &format!("/api/v1/jobs/{}", r1["pairs_job"].as_i64().unwrap()),
    )
    .await;
    assert_eq!(pairs_job["job"]["params"]["policy"], bc);
    assert_eq!(pairs_job["job"]["params"]["visible"], true);
    assert!(r1["score_job"].is_i64());
    assert_eq!(r1["new_labels"], 0);

    // The excluded labeler's labels do not count.
    let m = label(&mallory, 3, async || false).await;
    assert_eq!(m, 3);
    // Alice labels part of the round, then the server restarts mid-round.
    assert_eq!(label(&alice, 2, async || false).await, 2);
    let v = the_loop(&base, id).await;
    assert_eq!(round(&v, 1)["stage"], "labeling", "{v:#}");
    assert_eq!(round(&v, 1)["new_labels"], 2, "{v:#}");
    drop(server);
    server = serve(&data);
    let base = server.base.clone();
    let alice = Labeler {
        base: base.clone(),
        ..alice
    };
    let v = the_loop(&base, id).await;
    assert_eq!(v["state"], "running");
    assert_eq!(round(&v, 1)["new_labels"], 2, "{v:#}");

    // Alice labels the rest of the round: 8 pairs, 3 taken by mallory, so the loop tops the
    // queue up for the last label.
    let still_labeling = async || {
        let v = the_loop(&base, id).await;
        round(&v, 1)["stage"] == "labeling"
    };
    let n = label(&alice, PER_ROUND - 2, still_labeling).await;
    assert_eq!(n, PER_ROUND - 2);
    let v = wait_loop(&base, id, 300, |v| round(v, 1)["stage"] == "done").await;
    let r1 = round(&v, 1).clone();
    assert!(r1["refill_job"].is_i64(), "the queue was topped up: {r1:#}");
    assert_eq!(r1["outcome"], "promoted", "{r1:#}");
    assert!(
        r1["reason"].as_str().unwrap().contains("promoted"),
        "{r1:#}"
    );
    assert_eq!(r1["paired"]["episodes"], 4, "{r1:#}");
    let ckpt1 = r1["checkpoint"].as_str().unwrap().to_string();
    assert_eq!(v["current"], ckpt1, "the promoted policy is current");
    // Training used exactly alice's labels up to the round's mark; mallory's were left out.
    let alice_labels = labels_of(&base, "alice").await;
    let upto1 = r1["labels_upto"].as_i64().unwrap();
    assert_eq!(
        r1["labels_used"].as_i64().unwrap() as usize,
        alice_labels.iter().filter(|&&l| l <= upto1).count()
    );
    assert_eq!(r1["labels_used"], PER_ROUND as i64);
    let (_, train) = api_get(
        &base,
        &format!("/api/v1/jobs/{}", r1["train_job"].as_i64().unwrap()),
    )
    .await;
    assert_eq!(train["job"]["params"]["base"], bc);
    assert_eq!(train["job"]["params"]["labels_upto"], upto1);
    assert_eq!(
        train["job"]["metrics"]["summary"]["excluded"]["by_labeler"]["mallory"], 3,
        "{train:#}"
    );

    // Round 2 starts from the promoted policy and counts labels after round 1's mark.
    let r2 = round(&v, 2);
    assert_eq!(r2["parent"], ckpt1);
    assert_eq!(r2["labels_after"], upto1);
    // Its policy will not be promoted: the rule changes while it runs.
    let (s, p) = api_patch(
        &base,
        &format!("/api/v1/loops/{id}"),
        json!({"min_gain": 1e9}),
    )
    .await;
    assert_eq!(s, 200, "{p}");
    assert_eq!(p["config"]["min_gain"], 1e9);
    let (s, p) = api_patch(
        &base,
        &format!("/api/v1/loops/{id}"),
        json!({"policy": "/elsewhere"}),
    )
    .await;
    assert_eq!(s, 422, "{p}");
    let v = wait_loop(&base, id, 240, |v| round(v, 2)["stage"] == "labeling").await;
    let (_, pairs_job) = api_get(
        &base,
        &format!(
            "/api/v1/jobs/{}",
            round(&v, 2)["pairs_job"].as_i64().unwrap()
        ),
    )
    .await;
    assert_eq!(pairs_job["job"]["params"]["policy"], ckpt1);
    let still_labeling = async || {
        let v = the_loop(&base, id).await;
        round(&v, 2)["stage"] == "labeling"
    };
    assert_eq!(label(&alice, PER_ROUND, still_labeling).await, PER_ROUND);
    let v = wait_loop(&base, id, 300, |v| v["state"] == "finished").await;
    let r2 = round(&v, 2);
    assert_eq!(r2["outcome"], "kept", "{r2:#}");
    // Round 1 was paired against the base (its parent); round 2 against its parent and, on
    // the same seeds, against the base as well.
    assert_eq!(round(&v, 1)["paired_base"], round(&v, 1)["paired"]);
    assert_eq!(r2["paired_base"]["episodes"], 4, "{r2:#}");
    assert_ne!(r2["paired_base"], r2["paired"], "{r2:#}");
    let (_, train2) = api_get(
        &base,
        &format!("/api/v1/jobs/{}", r2["train_job"].as_i64().unwrap()),
    )
    .await;
    assert_eq!(train2["job"]["params"]["also_against"], bc);
    assert!(
        r2["reason"]
            .as_str()
            .unwrap()
            .contains("the parent stays current"),
        "{r2:#}"
    );
    assert_eq!(
        v["current"], ckpt1,
        "the kept round left the current policy"
    );
    assert_eq!(v["rounds"].as_array().unwrap().len(), 2);
    // Round 2 trained on every usable label so far: round 1's and its own, none twice.
    let alice_labels = labels_of(&base, "alice").await;
    let upto2 = r2["labels_upto"].as_i64().unwrap();
    assert!(upto2 > upto1);
    assert_eq!(
        r2["labels_used"].as_i64().unwrap() as usize,
        alice_labels.iter().filter(|&&l| l <= upto2).count()
    );
    assert_eq!(r2["labels_used"], 2 * PER_ROUND as i64);

    // A finished loop cannot be resumed; the CLI shows its lineage.
    let (s, p) = api_post(&base, &format!("/api/v1/loops/{id}/resume"), json!({})).await;
    assert_eq!(s, 422, "{p}");
    assert!(p["error"]["message"].as_str().unwrap().contains("finished"));
    let out = ok(pairlab(&[
        "loop",
        "show",
        "--data",
        data.to_str().unwrap(),
        &id.to_string(),
    ]));
    assert!(
        out.contains("finished") && out.contains("promoted"),
        "{out}"
    );
    assert!(out.contains("round 2: done"), "{out}");
}

#[tokio::test(flavor = "multi_thread")]
async fn a_loop_pauses_resumes_and_stops_from_the_cli() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    let d = data.to_str().unwrap();
    let policy = pusher_bc();
    let out = ok(pairlab(&[
        "loop",
        "start",
        "--data",
        d,
        "--policy",
        policy.to_str().unwrap(),
        "--labels-per-round",
        "4",
        "--rounds",
        "1",
        "--dpo",
        r#"{"epochs": 1}"#,
    ]));
    assert!(out.contains("loop 1 started on project default"), "{out}");
    let bad = pairlab(&["loop", "resume", "--data", d, "1"]);
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("loop 1 is running: it cannot be resumed"),
        "{bad:?}"
    );
    assert!(ok(pairlab(&["loop", "pause", "--data", d, "1"])).contains("loop 1 is paused"));
    // A paused loop takes no step: the server queues nothing for it.
    let server = serve(&data);
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let (_, jobs) = api_get(&server.base, "/api/v1/jobs").await;
    assert_eq!(jobs, json!([]), "{jobs}");
    assert!(ok(pairlab(&["loop", "resume", "--data", d, "1"])).contains("loop 1 is running"));
    let t0 = Instant::now();
    let job = loop {
        let v = the_loop(&server.base, 1).await;
        if let Some(j) = v["rounds"][0]["pairs_job"].as_i64() {
            break j;
        }
        assert!(t0.elapsed().as_secs() < 30, "{v:#}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    // A cancelled job pauses the loop, saying so; resuming queues it again.
    let (s, v) = api_post(
        &server.base,
        &format!("/api/v1/jobs/{job}/cancel"),
        json!({}),
    )
    .await;
    assert_eq!(s, 200, "{v}");
    let v = wait_loop(&server.base, 1, 60, |v| v["state"] == "paused").await;
    let reason = v["reason"].as_str().unwrap();
    assert!(
        reason.contains(&format!("generate_pairs job {job} was cancelled")),
        "{v:#}"
    );
    let shown = ok(pairlab(&["loop", "show", "--data", d, "1"]));
    assert!(shown.contains("was cancelled"), "{shown}");
    assert!(ok(pairlab(&["loop", "resume", "--data", d, "1"])).contains("loop 1 is running"));
    let v = the_loop(&server.base, 1).await;
    let old = job;
    let job = v["rounds"][0]["pairs_job"].as_i64().unwrap();
    assert_ne!(job, old, "resuming queued the job again: {v:#}");
    assert_eq!(v["reason"], Value::Null);
    // Stopping cancels the job in flight.
    assert!(ok(pairlab(&["loop", "stop", "--data", d, "1"])).contains("loop 1 is stopped"));
    let j = wait_job(&server.base, job, 60).await;
    assert!(
        ["cancelled", "succeeded"].contains(&j["job"]["state"].as_str().unwrap()),
        "{j}"
    );
    let list = ok(pairlab(&["loop", "list", "--data", d]));
    assert!(list.contains("stopped"), "{list}");
}
