//! Uploads and the limits a job request meets on the real server: datasets and checkpoints
//! checked on upload, resource-exhausting requests refused, a job's process killed while the
//! server goes on.

use crate::common::*;
use crate::jobs::{launch, small_base, wait_running};
use serde_json::json;

#[tokio::test(flavor = "multi_thread")]
async fn datasets_and_checkpoints_upload_checked_and_become_artifacts() {
    use base64::Engine;
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let b = &server.base;
    let base = small_base(dir.path());
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(base.join("config.json")).unwrap()).unwrap();
    let weights = std::fs::read(base.join("model.safetensors")).unwrap();
    let b64 = base64::engine::general_purpose::STANDARD.encode(&weights);
    let (s, v) = api_post(
        b,
        "/api/v1/uploads/checkpoint?name=my-bc",
        json!({"config": config, "weights": b64}),
    )
    .await;
    assert_eq!(s, 201, "{v}");
    let path = v["path"].as_str().unwrap().to_string();
    assert_eq!(v["env_id"], "Pusher-v5");
    // It is a checkpoint like any other: an evaluate job runs on it.
    let id = launch(b, "evaluate", json!({"checkpoint": path, "episodes": 2})).await;
    assert_eq!(wait_job(b, id, 60).await["job"]["state"], "succeeded");

    // Refused, naming the problem, and nothing kept.
    let bad = base64::engine::general_purpose::STANDARD.encode(&weights[..weights.len() / 2]);
    let (s, v) = api_post(
        b,
        "/api/v1/uploads/checkpoint?name=half",
        json!({"config": config, "weights": bad}),
    )
    .await;
    assert_eq!(
        (s, v["error"]["code"].as_str().unwrap()),
        (422, "bad_upload"),
        "{v}"
    );
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("not a loadable checkpoint"),
        "{v}"
    );
    // A checkpoint whose last weight is NaN: refused, naming the tensor.
    let mut nan = weights.clone();
    let n = nan.len();
    nan[n - 4..].copy_from_slice(&f32::NAN.to_le_bytes());
    let (s, v) = api_post(
        b,
        "/api/v1/uploads/checkpoint?name=nan",
        json!({"config": config, "weights": base64::engine::general_purpose::STANDARD.encode(&nan)}),
    )
    .await;
    assert_eq!(s, 422, "{v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("is NaN, not a finite number"),
        "{v}"
    );
    let (s, _) = api_post(
        b,
        "/api/v1/uploads/checkpoint?name=../../x",
        json!({"config": config, "weights": b64}),
    )
    .await;
    assert_eq!(s, 400);
    let c = client();
    let up = |name: &str, body: Vec<u8>| {
        c.post(format!("{b}/api/v1/uploads/trajectories?name={name}"))
            .bearer_auth(ADMIN)
            .body(body)
            .send()
    };
    let (s, v) = json(
        up("demos.jsonl", std::fs::read(template_rollouts()).unwrap())
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(s, 201, "{v}");
    assert_eq!(v["trajectories"], 2 * PAIRS);
    let (s, v) = json(
        up("broken.jsonl", b"{\"env_id\": \"Pusher-v5\"}\n".to_vec())
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(s, 422, "{v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("not a pairlab trajectory file"),
        "{v}"
    );
    // An action too large for f32 (it would be stored as infinity): refused, naming where.
    let text = std::fs::read_to_string(template_rollouts()).unwrap();
    let at = text.find("\"actions\":[[").unwrap() + "\"actions\":[[".len();
    let comma = at + text[at..].find(',').unwrap();
    let inf = format!("{}1e39{}", &text[..at], &text[comma..]);
    let (s, v) = json(up("inf.jsonl", inf.into_bytes()).await.unwrap()).await;
    assert_eq!(s, 422, "{v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("actions[0][0] is inf, not a finite number"),
        "{v}"
    );
    let (_, arts) = api_get(b, "/api/v1/artifacts").await;
    let kinds: Vec<&str> = arts
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["kind"].as_str().unwrap())
        .collect();
    assert_eq!(
        kinds,
        ["trajectories", "checkpoint"],
        "only the two good uploads"
    );
    let leftovers = std::fs::read_dir(server.data.join("uploads"))
        .unwrap()
        .count();
    assert_eq!(leftovers, 2, "no temporary files left behind");
}

#[tokio::test(flavor = "multi_thread")]
async fn no_job_request_can_take_the_server_down() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let server = start(&data, &[]);
    let b = &server.base;
    let base = small_base(dir.path());

    // The requests: each refused at queue time, naming the parameter and its range
    // (or what it would need against what the machine has).
    for (kind, params, says) in [
        (
            "evaluate",
            json!({"checkpoint": base, "episodes": 10_000_000_000_000u64}),
            "episodes must be 2 to 1000000, got 10000000000000",
        ),
        (
            "train_ppo",
            json!({"n_envs": 100_000_000_000u64, "steps": 1}),
            "n_envs must be 1 to 4096",
        ),
        (
            "generate_pairs",
            json!({"policy": "random", "pairs": 1_000_000}),
            "GB in memory",
        ),
        (
            "train_dpo",
            json!({"base": base, "epochs": 0}),
            "epochs must be 1 to",
        ),
        (
            "active_learning",
            json!({"base": base, "final_eval_episodes": 5_000_000}),
            "final_eval_episodes must be 2 to 1000000",
        ),
    ] {
        let (s, v) = api_post(b, "/api/v1/jobs", json!({"kind": kind, "params": params})).await;
        assert_eq!(s, 422, "{kind} {params}: {v}");
        assert_eq!(v["error"]["code"], "bad_job", "{v}");
        assert!(
            v["error"]["message"].as_str().unwrap().contains(says),
            "{kind}: {v}"
        );
    }

    // A job runs in its own process: killed there (as the OOM killer would), the job fails
    // with the reason and the server goes on serving labelers and jobs.
    let id = launch(
        b,
        "train_ppo",
        json!({"env": "Pusher-v5", "steps": 5_000_000}),
    )
    .await;
    wait_running(b, id).await;
    let pids = job_processes(&data, id);
    assert_eq!(pids.len(), 1, "one process for job {id}: {pids:?}");
    assert_ne!(pids[0] as u32, server.child.id(), "not the server itself");
    assert!(
        std::process::Command::new("kill")
            .args(["-9", &pids[0].to_string()])
            .status()
            .unwrap()
            .success()
    );
    let v = wait_job(b, id, 60).await;
    assert_eq!(v["job"]["state"], "failed", "{v}");
    assert!(
        v["job"]["error"].as_str().unwrap().contains("SIGKILL"),
        "{v}"
    );
    let ann = Labeler::join(b, &new_labeler(b, "ann").await).await;
    let q = ann.queue().await;
    assert_eq!(
        ann.answer(q[0]["id"].as_str().unwrap(), "left").await.0,
        200
    );
    let id = launch(b, "evaluate", json!({"checkpoint": base, "episodes": 2})).await;
    assert_eq!(wait_job(b, id, 60).await["job"]["state"], "succeeded");
}
