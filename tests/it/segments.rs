//! Segment labeling with the real binary and server: `pairs add --segment` cuts one window of
//! steps per pair, renders only those steps, the labeler is shown clips of them (and told
//! which steps), the synthetic label compares their rewards, every export view says which
//! steps were shown (the array views hold only those), a DPO job trains on the labels, and a
//! `generate_pairs` job cuts segments too. Bad segment requests are refused by name.

use serde_json::{Value, json};

use crate::common::*;
use crate::jobs::{launch, small_base};

const STEPS: usize = 20;

/// The rewards of the rollout file's line `i`.
fn rewards(lines: &[Value], i: usize) -> Vec<f64> {
    lines[i]["rewards"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r.as_f64().unwrap())
        .collect()
}

#[tokio::test(flavor = "multi_thread")]
async fn a_segment_project_is_labeled_on_clips_of_the_shown_steps_exported_and_trained() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let rollouts = template_rollouts();
    let add = |extra: &[&str]| {
        let mut args = vec![
            "pairs",
            "add",
            "--data",
            data.to_str().unwrap(),
            "--trajectories",
            rollouts.to_str().unwrap(),
            "--repeat-fraction",
            "0",
        ];
        args.extend_from_slice(extra);
        pairlab(&args)
    };
    // Refused, by name, with nothing recorded.
    for (extra, says) in [
        (&["--segment", "0"][..], "at least 1 step"),
        (&["--segment", "5", "--score", "task"][..], "whole episodes"),
        (&["--segment-start", "3"][..], "--segment"),
    ] {
        let o = add(extra);
        assert!(!o.status.success(), "{extra:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(says), "{extra:?}: {err}");
    }
    ok(add(&["--segment", &STEPS.to_string(), "--seed", "3"]));

    let server = start(&data, &[]);
    let b = &server.base;
    let (_, pairs) = api_get(b, "/api/v1/pairs").await;
    let pairs = pairs["items"].as_array().unwrap().clone();
    assert_eq!(pairs.len(), PAIRS);
    let lines: Vec<Value> = std::fs::read_to_string(&rollouts)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let mut starts = std::collections::BTreeSet::new();
    for (k, p) in pairs.iter().enumerate() {
        let (s, e) = (
            p["segment_start"].as_u64().unwrap() as usize,
            p["segment_end"].as_u64().unwrap() as usize,
        );
        assert_eq!(e - s, STEPS, "{p}");
        assert!(e <= 100, "Pusher episodes have 100 steps: {p}");
        starts.insert(s);
        // The synthetic label compares the rewards of the shown steps.
        let (ra, rb) = (
            rewards(&lines, 2 * k)[s..e].iter().sum::<f64>(),
            rewards(&lines, 2 * k + 1)[s..e].iter().sum::<f64>(),
        );
        let want = if ra > rb { &p["traj_a"] } else { &p["traj_b"] };
        assert_eq!(&p["synthetic_chosen"], want, "pair {k}: {ra} vs {rb}");
    }
    assert!(starts.len() > 1, "windows are drawn per pair: {starts:?}");

    // The labeler sees clips of the window's states and is told which steps they are.
    let lab = Labeler::join(b, &new_labeler(b, "ann").await).await;
    let mut answered = 0;
    loop {
        let held = lab.queue().await;
        let Some(a) = held.first() else { break };
        let seg = a["segment"].as_array().expect("the shown steps").clone();
        let (s, e) = (seg[0].as_u64().unwrap(), seg[1].as_u64().unwrap());
        assert!(
            pairs
                .iter()
                .any(|p| p["segment_start"] == s && p["segment_end"] == e),
            "{a}"
        );
        for side in ["left", "right"] {
            let bytes = lab
                .client
                .get(format!("{b}{}", a[side]["video"].as_str().unwrap()))
                .header("cookie", &lab.cookie)
                .send()
                .await
                .unwrap()
                .bytes()
                .await
                .unwrap();
            let f = dir.path().join(format!("clip-{answered}-{side}.mp4"));
            std::fs::write(&f, &bytes).unwrap();
            assert_eq!(video_frames(&f), STEPS + 1, "states s..=e of a full window");
        }
        let (st, v) = lab.answer(a["id"].as_str().unwrap(), "left").await;
        assert_eq!(st, 200, "{v}");
        answered += 1;
    }
    assert_eq!(answered, PAIRS);

    // Every view says which steps were shown; the array views hold only those.
    let window_of = |pair_id: &Value| {
        let id: i64 = pair_id.as_str().unwrap().parse().unwrap();
        let p = pairs.iter().find(|p| p["id"] == id).unwrap();
        json!([p["segment_start"], p["segment_end"]])
    };
    let own = export(b, "format=pairlab&source=both").await;
    assert_eq!(own.len(), 2 * PAIRS, "human and synthetic records");
    for r in &own {
        assert_eq!(r["segment"], window_of(&r["pair_id"]), "{}", r["pair_id"]);
        // The whole trajectories travel (a GRU needs the steps before the window).
        assert_eq!(
            r["chosen"]["trajectory"]["actions"]
                .as_array()
                .unwrap()
                .len(),
            100
        );
    }
    for r in export(b, "format=chosen-rejected&source=human").await {
        assert_eq!(r["segment"], window_of(&r["pair_id"]));
        for side in ["chosen", "rejected"] {
            assert_eq!(r[side]["actions"].as_array().unwrap().len(), STEPS);
            assert_eq!(r[side]["observations"].as_array().unwrap().len(), STEPS + 1);
            assert_eq!(r[side]["rewards"].as_array().unwrap().len(), STEPS);
        }
    }
    for r in export(b, "format=soft&source=human").await {
        assert_eq!(r["segment"], window_of(&r["pair_id"]));
        assert_eq!(r["fragment1"]["acts"].as_array().unwrap().len(), STEPS);
    }

    // DPO on the human labels of the clips.
    let base = small_base(dir.path());
    let id = launch(
        b,
        "train_dpo",
        json!({"base": base, "labels": "human", "epochs": 2, "lr": 1e-3, "eval_episodes": 2, "final_eval_episodes": 2}),
    )
    .await;
    let v = wait_job(b, id, 180).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    let loss: Vec<f64> = v["job"]["metrics"]["series"]["train_loss"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x[1].as_f64().unwrap())
        .collect();
    assert!(
        loss[2] < loss[0],
        "DPO learns from the clips' labels: {loss:?}"
    );
    // What the job trained on names the shown steps.
    let prefs = std::fs::read_to_string(data.join(format!("jobs/{id}/preferences.jsonl"))).unwrap();
    let records: Vec<Value> = prefs
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(records.len(), PAIRS);
    for r in &records {
        assert_eq!(r["segment"], window_of(&r["pair_id"]));
    }

    // A generate-pairs job cuts segments as asked, and refuses what it cannot cut.
    for (params, says) in [
        (json!({"segment": 0}), "segment 0"),
        (json!({"segment_start": 4}), "segment_start needs segment"),
        (json!({"segment": 101}), "1 to 100 steps"),
    ] {
        let (s, v) = api_post(
            b,
            "/api/v1/jobs",
            json!({"kind": "generate_pairs", "params": params}),
        )
        .await;
        assert_eq!(s, 422, "{params}: {v}");
        assert!(
            v["error"]["message"].as_str().unwrap().contains(says),
            "{params}: {v}"
        );
    }
    let id = launch(
        b,
        "generate_pairs",
        json!({"pairs": 2, "segment": 10, "segment_start": 95, "repeat_fraction": 0.0}),
    )
    .await;
    let v = wait_job(b, id, 120).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    let (_, all) = api_get(b, "/api/v1/pairs").await;
    let new: Vec<&Value> = all["items"].as_array().unwrap()[PAIRS..].iter().collect();
    assert_eq!(new.len(), 2);
    for p in new {
        // A start past where the window fits is moved back: [90, 100).
        assert_eq!(
            (&p["segment_start"], &p["segment_end"]),
            (&json!(90), &json!(100))
        );
        assert_eq!(p["ready"], true);
    }

    // Pairs rendered later (by a render_pairs job) get clips of their window too.
    let id = launch(
        b,
        "generate_pairs",
        json!({"pairs": 1, "segment": 7, "render": false, "seed": 9, "repeat_fraction": 0.0}),
    )
    .await;
    assert_eq!(wait_job(b, id, 120).await["job"]["state"], "succeeded");
    let id = launch(b, "render_pairs", json!({})).await;
    assert_eq!(wait_job(b, id, 120).await["job"]["state"], "succeeded");
    let (_, all) = api_get(b, "/api/v1/pairs").await;
    let p = all["items"].as_array().unwrap().last().unwrap().clone();
    assert_eq!(p["ready"], true, "{p}");
    let (s, e) = (
        p["segment_start"].as_u64().unwrap(),
        p["segment_end"].as_u64().unwrap(),
    );
    assert_eq!(e - s, 7);
    for t in [&p["traj_a"], &p["traj_b"]] {
        let (_, t) = api_get(b, &format!("/api/v1/trajectories/{t}")).await;
        let video = t["video"].as_str().unwrap();
        let file = data.join(format!("objects/{}/{video}.mp4", &video[..2]));
        assert_eq!(video_frames(&file), 8, "{}", file.display());
    }
}

/// The pairs of `rollouts` added to `data` as unrendered clips of `steps` steps, as the
/// server lists them (the server stays up while the result lives).
async fn segment_pairs(
    data: &std::path::Path,
    rollouts: &std::path::Path,
    steps: usize,
) -> (Server, Vec<Value>) {
    ok(pairlab(&[
        "pairs",
        "add",
        "--data",
        data.to_str().unwrap(),
        "--trajectories",
        rollouts.to_str().unwrap(),
        "--segment",
        &steps.to_string(),
        "--no-render",
        "--repeat-fraction",
        "0",
    ]));
    let server = start(data, &[]);
    let (_, pairs) = api_get(&server.base, "/api/v1/pairs").await;
    let pairs = pairs["items"].as_array().unwrap().clone();
    (server, pairs)
}

#[tokio::test(flavor = "multi_thread")]
async fn a_branch_pairs_clip_starts_at_its_branch() {
    let dir = tempfile::tempdir().unwrap();
    let (rollouts, data) = (dir.path().join("b.jsonl"), dir.path().join("data"));
    let base = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/pusher-bc");
    ok(pairlab(&[
        "rollout",
        "--env",
        "Pusher-v5",
        "--policy",
        base.to_str().unwrap(),
        "--group",
        "2",
        "--episodes",
        "8",
        "--temperature",
        "1.25",
        "--seed",
        "5",
        "--out",
        rollouts.to_str().unwrap(),
    ]));
    let lines: Vec<Value> = std::fs::read_to_string(&rollouts)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let (_server, pairs) = segment_pairs(&data, &rollouts, 10).await;
    assert_eq!(pairs.len(), 4);
    for (k, p) in pairs.iter().enumerate() {
        let branch = lines[2 * k]["noise_window"][0].as_u64().unwrap();
        // Moved back only where ten steps would not fit in the 100-step episode.
        let want = branch.min(90);
        assert_eq!(p["segment_start"], json!(want), "pair {k}: {p}");
        assert_eq!(p["segment_end"], json!(want + 10), "pair {k}");
    }
}

/// The pair kind for people: `rollout --visible` samples Pusher's 10-step window and `pairs add
/// --branch-clip` shows it and the steps after it (the env's tail, 20, or the one given); a
/// file without branch pairs is refused by name.
#[tokio::test(flavor = "multi_thread")]
async fn visible_pairs_show_their_window_and_a_tail_from_the_branch() {
    let dir = tempfile::tempdir().unwrap();
    let rollouts = dir.path().join("v.jsonl");
    let base = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/pusher-bc");
    ok(pairlab(&[
        "rollout",
        "--env",
        "Pusher-v5",
        "--policy",
        base.to_str().unwrap(),
        "--group",
        "2",
        "--episodes",
        "8",
        "--temperature",
        "1.25",
        "--seed",
        "5",
        "--visible",
        "--out",
        rollouts.to_str().unwrap(),
    ]));
    let lines: Vec<Value> = std::fs::read_to_string(&rollouts)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    for (tail, extra) in [(20, vec!["--branch-clip"]), (5, vec!["--branch-clip", "5"])] {
        let data = dir.path().join(format!("data-{tail}"));
        let mut args = vec![
            "pairs",
            "add",
            "--data",
            data.to_str().unwrap(),
            "--trajectories",
            rollouts.to_str().unwrap(),
            "--no-render",
            "--repeat-fraction",
            "0",
        ];
        args.extend(extra);
        ok(pairlab(&args));
        let server = start(&data, &[]);
        let (_, pairs) = api_get(&server.base, "/api/v1/pairs").await;
        let pairs = pairs["items"].as_array().unwrap().clone();
        assert_eq!(pairs.len(), 4);
        for (k, p) in pairs.iter().enumerate() {
            let w = &lines[2 * k]["noise_window"];
            let (b, e) = (w[0].as_u64().unwrap(), w[1].as_u64().unwrap());
            assert_eq!(e - b, 10, "Pusher's visible window: {w}");
            assert_eq!(lines[2 * k + 1]["noise_window"], *w);
            let want = b.min(100 - 10 - tail);
            assert_eq!(p["segment_start"], json!(want), "pair {k}: {p}");
            assert_eq!(p["segment_end"], json!(want + 10 + tail), "pair {k}: {p}");
        }
    }
    // Not branch pairs: refused by name, nothing recorded.
    let data = dir.path().join("data-whole");
    let o = pairlab(&[
        "pairs",
        "add",
        "--data",
        data.to_str().unwrap(),
        "--trajectories",
        template_rollouts().to_str().unwrap(),
        "--no-render",
        "--branch-clip",
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("not branch pairs"), "{err}");
}

#[tokio::test(flavor = "multi_thread")]
async fn a_branch_pair_where_a_twin_falls_shows_the_fall_and_the_other_going_on() {
    // A failure pair from the shipped Humanoid base (start 5,000,167, found by a search over
    // starts): one twin falls inside the noise window, so its recorded window is cut short
    // ([641, 659) against [641, 661)), and before a 30-step clip from the branch would end;
    // the other stays up 16 steps longer.
    let dir = tempfile::tempdir().unwrap();
    let (rollouts, data) = (dir.path().join("h.jsonl"), dir.path().join("data"));
    let base = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/humanoid-bc");
    ok(pairlab(&[
        "rollout",
        "--env",
        "Humanoid-v5",
        "--policy",
        base.to_str().unwrap(),
        "--group",
        "2",
        "--episodes",
        "2",
        "--temperature",
        "1.0",
        "--branch",
        "20",
        "--branch-before-end",
        "60",
        "--seed",
        "5000167",
        "--out",
        rollouts.to_str().unwrap(),
    ]));
    let t = pairlab::data::trajectory::read_jsonl(&rollouts).unwrap();
    assert_eq!(
        (t[0].noise_window, t[1].noise_window, t[0].len(), t[1].len()),
        (Some([641, 661]), Some([641, 659]), 675, 659),
        "not the pair this test is about"
    );
    let (_server, pairs) = segment_pairs(&data, &rollouts, 30).await;
    let p = &pairs[0];
    // Both clips start at the branch: the fallen twin's ends with its fall at 659, the other's
    // shows it going on to 671. (A window kept inside the shorter twin, [629, 659), would end
    // both at the fall; one drawn anywhere because the recorded windows differ would mostly
    // show the steps they share.)
    assert_eq!(
        (p["segment_start"].as_u64(), p["segment_end"].as_u64()),
        (Some(641), Some(671)),
        "{p}"
    );
    // The synthetic label compares the shown steps: the twin that stayed up wins.
    assert_eq!(p["synthetic_chosen"], p["traj_a"], "{p}");
}

#[tokio::test(flavor = "multi_thread")]
async fn a_generate_pairs_job_makes_visible_pairs_and_refuses_them_mixed_with_a_window() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let server = start(&data, &[]);
    let b = &server.base;
    let bc = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/pusher-bc");
    let bc = bc.to_str().unwrap();

    for (extra, says) in [
        (json!({"branch": 5}), "visible sets branch"),
        (json!({"segment": 30}), "visible sets segment"),
        (json!({"score": "task"}), "score task needs whole episodes"),
    ] {
        let mut params = json!({"policy": bc, "visible": true, "pairs": 2});
        params
            .as_object_mut()
            .unwrap()
            .extend(extra.as_object().unwrap().clone());
        let (s, v) = api_post(
            b,
            "/api/v1/jobs",
            json!({"kind": "generate_pairs", "params": params}),
        )
        .await;
        assert_eq!(s, 422, "{v}");
        assert!(v.to_string().contains(says), "{says}: {v}");
    }
    let (s, v) = api_post(
        b,
        "/api/v1/jobs",
        json!({"kind": "generate_pairs", "params": {"visible": true, "pairs": 2}}),
    )
    .await;
    assert_eq!(s, 422, "the random policy has no noise to branch: {v}");

    let id = launch(
        b,
        "generate_pairs",
        json!({"policy": bc, "visible": true, "pairs": 3, "render": false, "repeat_fraction": 0.0}),
    )
    .await;
    let v = wait_job(b, id, 300).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    let (_, pairs) = api_get(b, "/api/v1/pairs").await;
    let pairs = pairs["items"].as_array().unwrap();
    assert_eq!(pairs.len(), 3);
    for p in pairs {
        // Pusher-v5's visible window: 10 steps of noise, shown with the 20 after it, from the
        // branch (moved back only where the clip would run past the episode's end).
        let (start, end) = (
            p["segment_start"].as_i64().unwrap(),
            p["segment_end"].as_i64().unwrap(),
        );
        assert_eq!(end - start, 30, "{p}");
        let (_, t) = api_get(
            b,
            &format!("/api/v1/trajectories/{}?arrays=true", p["traj_a"]),
        )
        .await;
        let w = &t["trajectory"]["noise_window"];
        let (w0, w1) = (w[0].as_i64().unwrap(), w[1].as_i64().unwrap());
        assert_eq!(w1 - w0, 10, "{t}");
        assert!(
            start <= w0 && w1 <= end,
            "the clip shows the window: {p} {t}"
        );
        assert!(
            start == w0 || end == 100,
            "from the branch unless at the end: {p}"
        );
    }
}
