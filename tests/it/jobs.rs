//! The loop closed on the server: jobs launched through the API generate pairs, train DPO on
//! the stored preferences, evaluate it against its base and show it in the results table;
//! cancel works; a server killed mid-job leaves the job failed (never "running") and loses no
//! label or artifact.

use crate::common::*;
use serde_json::json;

pub async fn launch(base: &str, kind: &str, params: serde_json::Value) -> i64 {
    let (s, v) = api_post(
        base,
        "/api/v1/jobs",
        json!({"kind": kind, "params": params}),
    )
    .await;
    assert_eq!(s, 201, "{v}");
    v["id"].as_i64().unwrap()
}

pub async fn wait_running(base: &str, id: i64) {
    for _ in 0..200 {
        let (_, v) = api_get(base, &format!("/api/v1/jobs/{id}")).await;
        if v["job"]["state"] == "running" && v["job"]["progress"].as_f64().unwrap() > 0.0 {
            return;
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    panic!("job {id} never got going");
}

/// A small BC base policy (16-16 MLP, one epoch on the template's trajectories), by the CLI.
pub fn small_base(dir: &std::path::Path) -> std::path::PathBuf {
    let base = dir.join("base");
    ok(pairlab(&[
        "train",
        "bc",
        "--data",
        template_rollouts().to_str().unwrap(),
        "--out",
        base.to_str().unwrap(),
        "--epochs",
        "1",
        "--hidden",
        "16,16",
    ]));
    base
}

#[tokio::test(flavor = "multi_thread")]
async fn dpo_from_stored_preferences_is_trained_evaluated_and_tabled() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let b = &server.base;
    let base = small_base(dir.path());

    // Refused before queueing: unknown kind, unknown parameter, a missing file, a reader.
    let (s, v) = api_post(b, "/api/v1/jobs", json!({"kind": "dance", "params": {}})).await;
    assert_eq!(s, 422);
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("unknown variant `dance`"),
        "{v}"
    );
    let (s, v) = api_post(
        b,
        "/api/v1/jobs",
        json!({"kind": "train_dpo", "params": {"base": base, "betta": 1}}),
    )
    .await;
    assert_eq!(s, 422);
    assert!(
        v["error"]["message"].as_str().unwrap().contains("betta"),
        "{v}"
    );
    let (s, v) = api_post(
        b,
        "/api/v1/jobs",
        json!({"kind": "train_dpo", "params": {"base": "/nope"}}),
    )
    .await;
    assert_eq!(s, 422);
    assert!(
        v["error"]["message"].as_str().unwrap().contains("/nope"),
        "{v}"
    );
    // Settings that could only fail later are refused now, with the reason.
    for (kind, params, says) in [
        (
            "generate_pairs",
            json!({"policy": base, "branch": 0}),
            "branch 0",
        ),
        (
            "generate_pairs",
            json!({"policy": "random", "branch": 1}),
            "checkpoint policy",
        ),
        (
            "generate_pairs",
            json!({"policy": base, "branch_before_end": 10}),
            "needs branch",
        ),
        ("train_dpo", json!({"base": base, "lambda": -1.0}), "lambda"),
        ("train_dpo", json!({"base": base, "loss": "hinge"}), "hinge"),
        (
            "dpo_search",
            json!({"base": base, "max_grad_norm": 0.0}),
            "max_grad_norm",
        ),
        ("dpo_search", json!({"base": base, "batch": 0}), "batch"),
    ] {
        let (s, v) = api_post(b, "/api/v1/jobs", json!({"kind": kind, "params": params})).await;
        assert_eq!(s, 422, "{kind} {params}: {v}");
        assert!(
            v["error"]["message"].as_str().unwrap().contains(says),
            "{kind}: {v}"
        );
    }
    let (_, t) = api_post(b, "/api/v1/tokens", json!({"name": "r", "role": "reader"})).await;
    let r = client()
        .post(format!("{b}/api/v1/jobs"))
        .bearer_auth(t["token"].as_str().unwrap())
        .json(&json!({"kind": "evaluate", "params": {"checkpoint": base}}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 403);

    // Human labels are asked for but there are none: the job fails and says why.
    let id = launch(b, "train_dpo", json!({"base": base, "epochs": 1})).await;
    let v = wait_job(b, id, 60).await;
    assert_eq!(v["job"]["state"], "failed", "{v}");
    assert!(
        v["job"]["error"]
            .as_str()
            .unwrap()
            .contains("only 0 usable preference records")
    );

    // More pairs from the base, rendered, through a job.
    let id = launch(
        b,
        "generate_pairs",
        json!({"policy": base, "pairs": 2, "temperature": 1.25, "seed": 5, "repeat_fraction": 0.0}),
    )
    .await;
    let v = wait_job(b, id, 120).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    let (_, pairs) = api_get(b, "/api/v1/pairs").await;
    assert_eq!(pairs["items"].as_array().unwrap().len(), PAIRS + 2);
    assert!(
        pairs["items"]
            .as_array()
            .unwrap()
            .iter()
            .all(|p| p["ready"] == true)
    );
    check_contact_sheet(b, id, 2).await;
    // Pusher never ends before its time limit: a job that asks only for pairs where a
    // trajectory did fails, says why, and adds nothing.
    let id = launch(
        b,
        "generate_pairs",
        json!({"policy": base, "pairs": 2, "seed": 6, "branch": 5, "branch_before_end": 20,
            "only_terminated": true, "render": false}),
    )
    .await;
    let v = wait_job(b, id, 120).await;
    assert_eq!(v["job"]["state"], "failed", "{v}");
    assert!(
        v["job"]["error"]
            .as_str()
            .unwrap()
            .contains("terminated before the time limit"),
        "{v}"
    );
    let (_, pairs) = api_get(b, "/api/v1/pairs").await;
    assert_eq!(pairs["items"].as_array().unwrap().len(), PAIRS + 2);

    // DPO on the synthetic labels.
    let id = launch(
        b,
        "train_dpo",
        json!({"base": base, "labels": "synthetic", "epochs": 2, "eval_episodes": 2, "final_eval_episodes": 3, "lr": 1e-4}),
    )
    .await;
    let v = wait_job(b, id, 180).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    assert_eq!(v["job"]["progress"], 1.0);
    assert_eq!(
        v["job"]["metrics"]["series"]["train_loss"]
            .as_array()
            .unwrap()
            .len(),
        3,
        "epoch 0 (the base, measured before any step), 1 and 2"
    );
    assert!(
        v["logs"]
            .as_array()
            .unwrap()
            .iter()
            .any(|l| l["line"].as_str().unwrap().starts_with("epoch 2"))
    );

    let (_, res) = api_get(b, "/api/v1/results").await;
    let evals = res["evaluations"].as_array().unwrap();
    let tuned = evals
        .iter()
        .find(|e| e["job_id"] == id && e["base_checkpoint"].is_string())
        .unwrap();
    assert_eq!(tuned["episodes"], 3);
    assert!(
        tuned["change"].is_f64(),
        "the change against the base is shown: {tuned}"
    );
    let base_row = evals
        .iter()
        .find(|e| e["job_id"] == id && e["base_checkpoint"].is_null())
        .unwrap();
    let change = tuned["mean_return"].as_f64().unwrap() - base_row["mean_return"].as_f64().unwrap();
    assert!((tuned["change"].as_f64().unwrap() - change).abs() < 1e-9);
    // The same seeds for both: the paired difference is shown, and its mean is the change.
    assert_eq!(tuned["paired"]["episodes"], 3, "{tuned}");
    assert!((tuned["paired"]["mean_diff"].as_f64().unwrap() - change).abs() < 1e-9);
    assert!(tuned["paired"]["ci95"].as_f64().unwrap() >= 0.0);

    // The checkpoint is an artifact of the job; it downloads and evaluates.
    let (_, arts) = api_get(b, "/api/v1/artifacts").await;
    let ckpt = arts
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["job_id"] == id && a["kind"] == "checkpoint")
        .unwrap()
        .clone();
    let r = client()
        .get(format!(
            "{b}/api/v1/artifacts/{}/files/config.json",
            ckpt["id"]
        ))
        .bearer_auth(ADMIN)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let config: serde_json::Value = r.json().await.unwrap();
    assert_eq!(config["env_id"], "Pusher-v5", "{config}");
    // Streamed, with ranges (a large download can resume).
    let r = client()
        .get(format!(
            "{b}/api/v1/artifacts/{}/files/model.safetensors",
            ckpt["id"]
        ))
        .bearer_auth(ADMIN)
        .header("range", "bytes=0-7")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 206);
    assert_eq!(r.headers()["content-type"], "application/octet-stream");
    assert_eq!(r.bytes().await.unwrap().len(), 8);
    let r = client()
        .get(format!(
            "{b}/api/v1/artifacts/{}/files/..%2F..%2Fpairlab.sqlite",
            ckpt["id"]
        ))
        .bearer_auth(ADMIN)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 404);
    ok(pairlab(&[
        "eval",
        "--checkpoint",
        ckpt["path"].as_str().unwrap(),
        "--episodes",
        "2",
    ]));

    // The paper's coarse-to-fine search: 2 random trials, then the 8 grid neighbours of the best.
    let id = launch(
        b,
        "dpo_search",
        json!({"base": base, "labels": "synthetic", "trials": 2, "epochs": 1, "eval_episodes": 2, "final_eval_episodes": 2}),
    )
    .await;
    let v = wait_job(b, id, 240).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    assert_eq!(
        v["job"]["metrics"]["series"]["trial_score"]
            .as_array()
            .unwrap()
            .len(),
        10
    );
    let best = &v["job"]["metrics"]["summary"]["best"];
    assert!(
        best["lr"].as_f64().unwrap() > 0.0 && best["beta"].as_f64().unwrap() > 0.0,
        "{best}"
    );
    let (_, res) = api_get(b, "/api/v1/results").await;
    assert!(
        res["evaluations"]
            .as_array()
            .unwrap()
            .iter()
            .any(|e| e["job_id"] == id && e["change"].is_f64())
    );
    // The same table as Markdown and CSV: the search's final evaluation with its base.
    let table = |format: &'static str| async move {
        let r = client()
            .get(format!("{b}/api/v1/results/table?format={format}"))
            .bearer_auth(ADMIN)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        r.text().await.unwrap()
    };
    let md = table("markdown").await;
    let rows: Vec<&str> = md
        .lines()
        .filter(|l| l.starts_with("| Pusher-v5 |"))
        .collect();
    assert_eq!(
        rows.len(),
        res["evaluations"].as_array().unwrap().len(),
        "{md}"
    );
    assert!(
        rows.iter()
            .any(|l| l.contains(" ± ") && l.contains("%, n=")),
        "a row with its paired difference: {md}"
    );
    let csv = table("csv").await;
    assert_eq!(csv.lines().count(), rows.len() + 1, "{csv}");

    // The active-learning sweep: sizes x strategies (random, largest gap, the base's uncertainty).
    let id = launch(
        b,
        "active_learning",
        json!({"base": base, "sizes": [2, 4, 1000], "epochs": 1, "eval_episodes": 2, "final_eval_episodes": 2}),
    )
    .await;
    let v = wait_job(b, id, 240).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    let curve = &v["job"]["metrics"]["curves"]["paired difference vs base"];
    assert_eq!(curve["x"], "labelled pairs", "{curve}");
    for s in ["random", "gap", "uncertainty"] {
        let points = curve["series"][s].as_array().unwrap();
        assert_eq!(
            points
                .iter()
                .map(|p| p[0].as_f64().unwrap())
                .collect::<Vec<_>>(),
            [2.0, 4.0],
            "{s}"
        );
        // [labels, paired difference, its 95% CI]: the CI of two paired episodes is finite.
        assert!(
            points.iter().all(|p| p[2].as_f64().unwrap() >= 0.0),
            "{s}: {points:?}"
        );
    }
    assert!(v["logs"].as_array().unwrap().iter().any(|l| {
        l["line"]
            .as_str()
            .unwrap()
            .contains("sizes above it are skipped")
    }));
    let (_, res) = api_get(b, "/api/v1/results").await;
    let rows = res["evaluations"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["job_id"] == id && e["change"].is_f64())
        .count();
    assert_eq!(rows, 6);

    // The iterative loop on the stored pairs: 2 random seed pairs, then 2 rounds of 1 pair
    // chosen by each strategy under the current policy, retrained from the base each round.
    let id = launch(
        b,
        "active_learning",
        json!({"base": base, "mode": "iterative", "seed_pairs": 2, "rounds": 2, "batch": 1, "strategies": ["random", "uncertainty"], "epochs": 1, "eval_episodes": 2, "final_eval_episodes": 2}),
    )
    .await;
    let v = wait_job(b, id, 240).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    let rounds = v["job"]["metrics"]["summary"]["rounds"].as_array().unwrap();
    assert_eq!(
        rounds
            .iter()
            .map(|r| (
                r["strategy"].as_str().unwrap(),
                r["pairs"].as_u64().unwrap()
            ))
            .collect::<Vec<_>>(),
        [
            ("random", 2),
            ("random", 3),
            ("random", 4),
            ("uncertainty", 2),
            ("uncertainty", 3),
            ("uncertainty", 4)
        ],
        "{rounds:?}"
    );
    assert!(rounds.iter().all(|r| r["paired"]["ci95"].is_f64()));
    // Round 0 is the same for every strategy (the same seed pairs, the same DPO seed).
    assert_eq!(rounds[0]["mean_return"], rounds[3]["mean_return"]);

    // On-policy rounds: fresh candidate pairs from the current policy each round.
    let id = launch(
        b,
        "active_learning",
        json!({"base": base, "mode": "iterative", "on_policy": true, "pool": 3, "seed_pairs": 2, "rounds": 1, "batch": 2, "strategies": ["uncertainty"], "epochs": 1, "eval_episodes": 2, "final_eval_episodes": 2}),
    )
    .await;
    let v = wait_job(b, id, 240).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    let pts = v["job"]["metrics"]["curves"]["paired difference vs base"]["series"]["uncertainty"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p[0].as_f64().unwrap())
        .collect::<Vec<_>>();
    assert_eq!(pts, [2.0, 4.0]);

    // Iterative settings that cannot run are refused at queue time, naming the parameter.
    for (params, says) in [
        (
            json!({"base": base, "mode": "iterative", "rounds": 0}),
            "rounds",
        ),
        (
            json!({"base": base, "mode": "iterative", "on_policy": true, "pool": 3, "batch": 5}),
            "pool",
        ),
        (json!({"base": base, "strategies": ["largest"]}), "largest"),
        (json!({"base": base, "strategies": []}), "strategies"),
        (json!({"base": base, "dpo_batch": 0}), "dpo_batch"),
        (
            json!({"base": base, "max_grad_norm": -1.0}),
            "max_grad_norm",
        ),
    ] {
        let (s, v) = api_post(
            b,
            "/api/v1/jobs",
            json!({"kind": "active_learning", "params": params}),
        )
        .await;
        assert_eq!(s, 422, "{params}: {v}");
        assert!(
            v["error"]["message"].as_str().unwrap().contains(says),
            "{params}: {v}"
        );
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn cancel_stops_a_job_and_a_killed_servers_job_is_claimed_again() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    // Short leases, so the next server claims the killed one's job within seconds.
    let leased = || {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_pairlab"));
        c.env("PAIRLAB_JOB_LEASE_SECS", "3");
        c
    };
    let mut server = start_command(leased(), &data, &[]);
    let b = server.base.clone();
    // One label and one artifact that must survive.
    let ann = Labeler::join(&b, &new_labeler(&b, "ann").await).await;
    let q = ann.queue().await;
    assert_eq!(
        ann.answer(q[0]["id"].as_str().unwrap(), "left").await.0,
        200
    );
    let id = launch(
        &b,
        "train_bc",
        json!({"data": template_rollouts(), "epochs": 1}),
    )
    .await;
    assert_eq!(wait_job(&b, id, 120).await["job"]["state"], "succeeded");

    // Cancel a running PPO job.
    let ppo = launch(
        &b,
        "train_ppo",
        json!({"env": "Pusher-v5", "steps": 5_000_000}),
    )
    .await;
    wait_running(&b, ppo).await;
    let (s, v) = api_post(&b, &format!("/api/v1/jobs/{ppo}/cancel"), json!({})).await;
    assert_eq!(s, 200, "{v}");
    let v = wait_job(&b, ppo, 60).await;
    assert_eq!(v["job"]["state"], "cancelled", "{v}");
    // A queued job cancels at once (the worker is busy with another long one).
    let long = launch(
        &b,
        "train_ppo",
        json!({"env": "Pusher-v5", "steps": 5_000_000}),
    )
    .await;
    let queued = launch(&b, "evaluate", json!({"checkpoint": dir.path()})).await;
    let (_, v) = api_post(&b, &format!("/api/v1/jobs/{queued}/cancel"), json!({})).await;
    assert_eq!(v["state"], "cancelled");
    wait_running(&b, long).await;

    // kill -9 mid-job, then restart on the same data.
    server.child.kill().unwrap();
    server.child.wait().unwrap();
    drop(server);
    let server = start_command(leased(), &data, &[]);
    let b = server.base.clone();
    // Its lease expires and the new server's worker claims it again (PPO keeps no resume
    // state: attempt 2 starts over); the log says which attempt and why.
    let t0 = std::time::Instant::now();
    let v = loop {
        let (_, v) = api_get(&b, &format!("/api/v1/jobs/{long}")).await;
        if v["job"]["attempt"] == 2 {
            break v;
        }
        assert_eq!(v["job"]["state"], "running", "{v}");
        assert!(t0.elapsed().as_secs() < 60, "not claimed again: {v}");
        tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    };
    assert_eq!(v["job"]["state"], "running", "{v}");
    assert!(
        v["logs"].as_array().unwrap().iter().any(|l| l["line"]
            .as_str()
            .unwrap()
            .starts_with("attempt 2 of 3, by ")),
        "{v}"
    );
    let (s, v) = api_post(&b, &format!("/api/v1/jobs/{long}/cancel"), json!({})).await;
    assert_eq!(s, 200, "{v}");
    let v = wait_job(&b, long, 60).await;
    assert_eq!(v["job"]["state"], "cancelled", "{v}");
    let (_, labels) = api_get(&b, "/api/v1/labels").await;
    assert_eq!(labels["items"].as_array().unwrap().len(), 1);
    let (_, arts) = api_get(&b, "/api/v1/artifacts").await;
    let a = arts
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["job_id"] == id)
        .unwrap()
        .clone();
    assert!(
        std::path::Path::new(a["path"].as_str().unwrap())
            .join("model.safetensors")
            .exists()
    );
}

/// Job `job` listed its batch's contact sheet as an `image` artifact: a PNG, served by the API,
/// with one cell per pair (`pairs` of them, in a row), a's blue bar left, b's orange bar right,
/// and real pictures under them (not a blank frame).
async fn check_contact_sheet(b: &str, job: i64, pairs: u32) {
    use pairlab::render::sheet::{A_BAR, B_BAR, BAR, CELL_GAP, GAP, THUMB_WIDTH};
    let (_, arts) = api_get(b, "/api/v1/artifacts").await;
    let sheet = arts
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["job_id"] == job && a["kind"] == "image")
        .unwrap_or_else(|| panic!("job {job} lists no contact sheet: {arts}"));
    assert!(
        sheet["description"]
            .as_str()
            .unwrap()
            .starts_with("contact sheet of"),
        "{sheet}"
    );
    let r = client()
        .get(format!(
            "{b}/api/v1/artifacts/{}/files/contact-sheet.png",
            sheet["id"]
        ))
        .bearer_auth(ADMIN)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let img =
        image::load_from_memory_with_format(&r.bytes().await.unwrap(), image::ImageFormat::Png)
            .unwrap()
            .into_rgb8();
    let cell = 2 * THUMB_WIDTH + GAP;
    assert_eq!(img.width(), pairs * cell + (pairs + 1) * CELL_GAP);
    for k in 0..pairs {
        let x = CELL_GAP + k * (cell + CELL_GAP);
        assert_eq!(
            img.get_pixel(x + 5, CELL_GAP + 1).0,
            A_BAR.0,
            "pair {k}: a's bar"
        );
        assert_eq!(
            img.get_pixel(x + THUMB_WIDTH + GAP + 5, CELL_GAP + 1).0,
            B_BAR.0,
            "pair {k}: b's bar"
        );
        let mut colours = std::collections::HashSet::new();
        for y in CELL_GAP + BAR..img.height() - CELL_GAP {
            for dx in 0..THUMB_WIDTH {
                colours.insert(img.get_pixel(x + dx, y).0);
            }
        }
        assert!(
            colours.len() > 50,
            "pair {k}: a blank thumbnail ({} colours)",
            colours.len()
        );
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn the_server_renders_ahead_of_the_labelers_and_never_renders_synthetic_only_pairs() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let b = &server.base;
    let id = launch(
        b,
        "generate_pairs",
        json!({"policy": "random", "pairs": 2, "render": false, "repeat_fraction": 0.0, "seed": 9}),
    )
    .await;
    assert_eq!(wait_job(b, id, 60).await["job"]["state"], "succeeded");
    let id = launch(b, "generate_pairs", json!({"policy": "random", "pairs": 2, "render": false, "labels_per_pair": 0, "repeat_fraction": 0.0, "seed": 10})).await;
    assert_eq!(wait_job(b, id, 60).await["job"]["state"], "succeeded");
    // Fewer than 10 pairs are ready: the sweep queues a render job for the two human pairs.
    let mut render = None;
    for _ in 0..100 {
        let (_, jobs) = api_get(b, "/api/v1/jobs").await;
        if let Some(j) = jobs
            .as_array()
            .unwrap()
            .iter()
            .find(|j| j["kind"] == "render_pairs")
        {
            render = Some(j["id"].as_i64().unwrap());
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    }
    let render = render.expect("a render_pairs job was queued");
    assert_eq!(wait_job(b, render, 120).await["job"]["state"], "succeeded");
    check_contact_sheet(b, render, 2).await;
    let (_, pairs) = api_get(b, "/api/v1/pairs").await;
    let items = pairs["items"].as_array().unwrap();
    assert_eq!(items.len(), PAIRS + 4);
    let ready: Vec<bool> = items
        .iter()
        .map(|p| p["ready"].as_bool().unwrap())
        .collect();
    assert_eq!(
        &ready[PAIRS..],
        &[true, true, false, false],
        "synthetic-only pairs stay unrendered"
    );
    // And they still have synthetic labels.
    assert_eq!(export(b, "source=synthetic").await.len(), PAIRS + 4);
}

/// A `train_sac` job trains a named run; the next job with that name resumes it where the
/// first one stopped, and a second job cannot train the same run at once.
#[tokio::test(flavor = "multi_thread")]
async fn a_sac_run_goes_on_across_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let server = start(&data, &[]);
    let b = &server.base;
    let params = |steps: usize| {
        json!({"env": "Pusher-v5", "run": "pusher-a", "total_steps": steps, "buffer_size": 2000,
               "learning_starts": 200, "batch": 32, "hidden": [32, 32], "checkpoint_every": 300,
               "log_every": 100, "eval_episodes": 2})
    };
    let first = launch(b, "train_sac", params(600)).await;
    let v = wait_job(b, first, 300).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    assert_eq!(v["job"]["metrics"]["summary"]["steps"], 600, "{v}");
    assert_eq!(v["job"]["metrics"]["summary"]["resumed_from"], 0, "{v}");
    assert!(data.join("runs/pusher-a/resume").is_dir());
    let second = launch(b, "train_sac", params(900)).await;
    let v = wait_job(b, second, 300).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    assert_eq!(v["job"]["metrics"]["summary"]["resumed_from"], 600, "{v}");
    assert_eq!(v["job"]["metrics"]["summary"]["steps"], 900, "{v}");
    let logs = v["logs"].to_string();
    assert!(logs.contains("resuming run pusher-a"), "{logs}");
    // While something holds the run's lock, a job for it fails and says why.
    let lock = std::fs::File::create(data.join("runs/pusher-a.lock")).unwrap();
    use std::os::fd::AsRawFd;
    // SAFETY: a valid open descriptor.
    assert_eq!(
        unsafe { libc::flock(lock.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) },
        0
    );
    let third = launch(b, "train_sac", params(1200)).await;
    let v = wait_job(b, third, 120).await;
    assert_eq!(v["job"]["state"], "failed", "{v}");
    assert!(
        v["job"]["error"]
            .as_str()
            .unwrap_or_default()
            .contains("another job is training this run now"),
        "{v}"
    );
    drop(lock);
    // A bad run name or a discrete env is refused before queueing.
    let (s, e) = api_post(
        b,
        "/api/v1/jobs",
        json!({"kind": "train_sac", "params": {"run": "../x"}}),
    )
    .await;
    assert_eq!(s, 422, "{e}");
    assert!(e.to_string().contains("run must be"), "{e}");
    let (s, e) = api_post(
        b,
        "/api/v1/jobs",
        json!({"kind": "train_sac", "params": {"run": "c", "env": "CartPole-v1"}}),
    )
    .await;
    assert_eq!(s, 422, "{e}");
}

#[tokio::test(flavor = "multi_thread")]
async fn a_cartpole_ppo_job_records_its_categorical_checkpoint_which_dpo_jobs_refuse() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let b = &server.base;
    let id = launch(
        b,
        "train_ppo",
        json!({"env": "CartPole-v1", "steps": 2048, "n_steps": 1024, "epochs": 2, "eval_episodes": 3}),
    )
    .await;
    let v = wait_job(b, id, 120).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    let (_, arts) = api_get(b, "/api/v1/artifacts").await;
    let ckpt = arts
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["job_id"] == id && a["kind"] == "checkpoint")
        .unwrap_or_else(|| panic!("no checkpoint artifact for job {id}: {arts}"))
        .clone();
    assert_eq!(ckpt["env_id"], "CartPole-v1", "{ckpt}");
    let path = ckpt["path"].as_str().unwrap();
    assert!(path.ends_with("/checkpoint"), "{path}");
    // It evaluates (an evaluate job, as the admin page runs one).
    let e = launch(b, "evaluate", json!({"checkpoint": path, "episodes": 3})).await;
    let v = wait_job(b, e, 60).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    // A DPO job on it is refused before it is queued, saying why.
    let (s, v) = api_post(
        b,
        "/api/v1/jobs",
        json!({"kind": "train_dpo", "params": {"base": path}}),
    )
    .await;
    assert_eq!(s, 422, "{v}");
    let msg = v["error"]["message"].as_str().unwrap();
    assert!(
        msg.contains("categorical policy for CartPole-v1")
            && msg.contains("DPO fine-tunes Gaussian policies"),
        "{v}"
    );
}

/// A greedy evaluation is deterministic: made once per weights, seeds and binary, then reused
/// (logged as such) by every job that asks again, with the same returns; other seeds, other
/// weights or a damaged cache entry are evaluated afresh.
#[tokio::test]
async fn a_greedy_evaluation_is_made_once_and_reused() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let b = &server.base;
    let base = small_base(dir.path()).display().to_string();
    let run = |checkpoint: String, seed: u64| async move {
        let id = launch(
            b,
            "evaluate",
            json!({"checkpoint": checkpoint, "episodes": 4, "seed": seed}),
        )
        .await;
        let v = wait_job(b, id, 120).await;
        assert_eq!(v["job"]["state"], "succeeded", "{v}");
        let reused = v["logs"].to_string().contains("is reused");
        (
            v["job"]["metrics"]["summary"]["mean_return"].clone(),
            reused,
        )
    };
    let (first, reused) = run(base.clone(), 7).await;
    assert!(!reused && first.is_number(), "{first}");
    let (again, reused) = run(base.clone(), 7).await;
    assert!(reused, "the same evaluation is reused");
    assert_eq!(again, first);
    let (_, reused) = run(base.clone(), 8).await;
    assert!(!reused, "other seeds are evaluated");
    // Other weights under the same path: evaluated afresh.
    let copy = dir.path().join("copy");
    std::fs::create_dir_all(&copy).unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(std::path::Path::new(&base).join(f), copy.join(f)).unwrap();
    }
    let copy = copy.display().to_string();
    let (same, reused) = run(copy.clone(), 7).await;
    assert!(
        reused && same == first,
        "the same weights elsewhere are the same evaluation"
    );
    // One weight's lowest byte changed (the file's last byte: the data ends it).
    let weights = std::path::Path::new(&copy).join("model.safetensors");
    let mut bytes = std::fs::read(&weights).unwrap();
    *bytes.last_mut().unwrap() ^= 1;
    std::fs::write(&weights, bytes).unwrap();
    let (_, reused) = run(copy.clone(), 7).await;
    assert!(!reused, "changed weights are evaluated again");
    // A damaged entry is recomputed and replaced.
    let cache = server.data.join("cache/evaluations");
    for e in std::fs::read_dir(&cache).unwrap() {
        std::fs::write(e.unwrap().path(), b"{").unwrap();
    }
    let (fresh, reused) = run(base.clone(), 7).await;
    assert!(!reused && fresh == first, "{fresh}");
    let (_, reused) = run(base, 7).await;
    assert!(reused);
}
