//! Bring your own robot, with the real binary and server: a MuJoCo model that is not one of
//! Gymnasium's (tests/fixtures/models/arm, with a mesh file) is registered in a data dir, rolled
//! out (no reward), cloned into a base policy, paired, rendered, labeled, exported and trained
//! on by a DPO job; Gymnasium's own models are there without registering; bad models and bad
//! names are refused by name, with nothing left behind.

use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use crate::common::*;
use crate::jobs::launch;

/// Steps per episode of the arm (short: the tests render every state).
pub const ARM_STEPS: usize = 50;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/models/arm")
}

fn lines(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn fails(args: &[&str], says: &str) {
    let o = pairlab(args);
    assert!(!o.status.success(), "{args:?} should fail");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains(says), "{args:?}: {err}");
}

/// A data dir with the arm registered (from a copy of the fixture that is deleted afterwards:
/// the stored model must not need the files it was made from), a BC base policy for it, and
/// PAIRS rendered pairs of the base's rollouts, in `project` (made here; None: the default).
pub struct Arm {
    pub data: PathBuf,
    pub base: PathBuf,
}

/// See [`Arm`].
pub fn arm_project(dir: &Path, project: Option<&str>) -> Arm {
    let data = dir.join("data");
    let d = data.to_str().unwrap();
    let src = dir.join("arm-src");
    std::fs::create_dir_all(src.join("meshes")).unwrap();
    std::fs::copy(fixture().join("arm.xml"), src.join("arm.xml")).unwrap();
    std::fs::copy(
        fixture().join("meshes/paddle.obj"),
        src.join("meshes/paddle.obj"),
    )
    .unwrap();
    let said = ok(pairlab(&[
        "models",
        "add",
        "--data",
        d,
        "arm",
        src.join("arm.xml").to_str().unwrap(),
        "--max-steps",
        &ARM_STEPS.to_string(),
        "--frame-skip",
        "4",
    ]));
    assert!(
        said.contains("model arm: nq 2, nv 2, 2 actuators"),
        "{said}"
    );
    std::fs::remove_dir_all(&src).unwrap();
    let demos = dir.join("demos.jsonl");
    ok(pairlab(&[
        "rollout",
        "--data",
        d,
        "--env",
        "arm",
        "--policy",
        "random",
        "--episodes",
        "6",
        "--out",
        demos.to_str().unwrap(),
    ]));
    let base = dir.join("arm-base");
    ok(pairlab(&[
        "train",
        "bc",
        "--data",
        demos.to_str().unwrap(),
        "--out",
        base.to_str().unwrap(),
        "--epochs",
        "2",
        "--hidden",
        "16,16",
    ]));
    let pairs = dir.join("arm-pairs.jsonl");
    ok(pairlab(&[
        "rollout",
        "--data",
        d,
        "--env",
        "arm",
        "--policy",
        base.to_str().unwrap(),
        "--group",
        "2",
        "--whole-episode",
        "--episodes",
        &(2 * PAIRS).to_string(),
        "--out",
        pairs.to_str().unwrap(),
    ]));
    let mut add = vec![
        "pairs",
        "add",
        "--data",
        d,
        "--trajectories",
        pairs.to_str().unwrap(),
        "--repeat-fraction",
        "0",
    ];
    if let Some(p) = project {
        ok(pairlab(&[
            "project",
            "add",
            "--data",
            d,
            p,
            "--env",
            "arm",
            "--question",
            "Which arm reaches the green ball?",
        ]));
        add.extend(["--project", p]);
    }
    ok(pairlab(&add));
    Arm { data, base }
}

#[test]
fn models_are_registered_listed_and_bad_ones_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let d = data.to_str().unwrap();
    let arm = fixture().join("arm.xml");
    let arm = arm.to_str().unwrap();
    // Gymnasium's models are there without registering anything.
    let listed = ok(pairlab(&["models", "list", "--data", d, "--json"]));
    let names: Vec<String> = listed
        .lines()
        .map(|l| {
            serde_json::from_str::<Value>(l).unwrap()["name"]
                .as_str()
                .unwrap()
                .to_string()
        })
        .collect();
    for n in [
        "Ant-v5",
        "Hopper-v5",
        "Walker2d-v5",
        "Reacher-v5",
        "Swimmer-v5",
    ] {
        assert!(names.iter().any(|x| x == n), "{n} in {names:?}");
    }
    // A Gymnasium model rolls out without --data and without rewards.
    let out = dir.path().join("hopper.jsonl");
    ok(pairlab(&[
        "rollout",
        "--env",
        "Hopper-v5",
        "--episodes",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]));
    let t = &lines(&out)[0];
    assert_eq!(t["env_id"], "Hopper-v5");
    assert!(t.get("rewards").is_none(), "no reward: {}", t["rewards"]);
    assert_eq!(
        t["actions"].as_array().unwrap().len(),
        1000,
        "the time limit only"
    );
    assert_eq!(t["observations"][0].as_array().unwrap().len(), 12);

    // Refused, by name.
    let bad = dir.path().join("bad.xml");
    std::fs::write(&bad, "<mujoco><worldbody><geom type='sphere'/></worldbody>").unwrap();
    let no_act = dir.path().join("still.xml");
    std::fs::write(
        &no_act,
        "<mujoco><worldbody><geom size='.1'/></worldbody></mujoco>",
    )
    .unwrap();
    let missing_mesh = dir.path().join("arm.xml");
    std::fs::copy(fixture().join("arm.xml"), &missing_mesh).unwrap();
    for (args, says) in [
        (vec!["Pusher-v5", arm], "built-in name"),
        (vec!["Hopper-v5", arm], "built-in name"),
        (vec!["a/b", arm], "model name"),
        (vec!["x", bad.to_str().unwrap()], "bad.xml"),
        (vec!["x", no_act.to_str().unwrap()], "no actuators"),
        (vec!["x", missing_mesh.to_str().unwrap()], "paddle.obj"),
        (vec!["x", "/nonexistent/m.xml"], "/nonexistent/m.xml"),
        (vec!["x", arm, "--frame-skip", "0"], "frame skip"),
    ] {
        let mut a = vec!["models", "add", "--data", d];
        a.extend(args.iter().copied());
        fails(&a, says);
    }
    let models = data.join("models");
    assert!(
        !models.exists() || std::fs::read_dir(&models).unwrap().next().is_none(),
        "nothing left behind"
    );
    ok(pairlab(&["models", "add", "--data", d, "arm", arm]));
    fails(
        &["models", "add", "--data", d, "arm", arm],
        "already registered",
    );
    let listed = ok(pairlab(&["models", "list", "--data", d]));
    assert!(
        listed
            .lines()
            .any(|l| l.starts_with("arm ") && l.contains("registered")),
        "{listed}"
    );
    // Unknown or unregistered names, and the things a model without a reward cannot do.
    fails(
        &[
            "rollout",
            "--env",
            "arm",
            "--episodes",
            "1",
            "--out",
            "/tmp/x.jsonl",
        ],
        "no env or model named \"arm\"",
    );
    fails(
        &["project", "add", "--data", d, "p", "--env", "nope"],
        "no env or model named \"nope\"",
    );
    fails(
        &[
            "train",
            "sac",
            "--env",
            "Hopper-v5",
            "--out",
            "/tmp/never",
            "--steps",
            "10",
        ],
        "Hopper-v5",
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn a_users_own_model_is_rendered_labeled_exported_and_trained_with_dpo() {
    let dir = tempfile::tempdir().unwrap();
    let arm = arm_project(dir.path(), Some("arm-reach"));
    let pairs_file = lines(&dir.path().join("arm-pairs.jsonl"));
    for t in &pairs_file {
        assert_eq!(t["env_id"], "arm");
        assert!(t.get("rewards").is_none(), "a model has no reward");
        assert_eq!(t["actions"].as_array().unwrap().len(), ARM_STEPS);
    }
    // The base cannot be evaluated: there is no reward.
    fails(
        &[
            "eval",
            "--checkpoint",
            arm.base.to_str().unwrap(),
            "--episodes",
            "2",
        ],
        "registered model",
    );

    let server = start(&arm.data, &[]);
    let b = &server.base;
    let (s, models) = api_get(b, "/api/v1/models").await;
    assert_eq!(s, 200, "{models}");
    let a = models
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["name"] == "arm")
        .expect("the data dir's model is listed");
    assert_eq!(
        (&a["nq"], &a["nu"], &a["max_steps"]),
        (&json!(2), &json!(2), &json!(ARM_STEPS))
    );
    let (_, pairs) = api_get(b, "/api/v1/pairs?project=arm-reach").await;
    let pairs = pairs["items"].as_array().unwrap().clone();
    assert_eq!(pairs.len(), PAIRS);
    for p in &pairs {
        assert_eq!(p["ready"], true, "rendered: {p}");
        assert!(
            p["synthetic_chosen"].is_null(),
            "no reward, no synthetic label: {p}"
        );
    }

    // A labeler of the project watches the arm's clips (every state, not a black frame).
    let (s, v) = api_post(
        b,
        "/api/v1/labelers",
        json!({"name": "ann", "project": "arm-reach"}),
    )
    .await;
    assert_eq!(s, 201, "{v}");
    let lab = Labeler::join(b, v["invite_path"].as_str().unwrap()).await;
    let mut answered = 0;
    loop {
        let held = lab.queue().await;
        let Some(a) = held.first() else { break };
        for side in ["left", "right"] {
            let get = |path: String| {
                let lab = &lab;
                async move {
                    lab.client
                        .get(format!("{b}{path}"))
                        .header("cookie", &lab.cookie)
                        .send()
                        .await
                        .unwrap()
                        .bytes()
                        .await
                        .unwrap()
                }
            };
            let video = get(a[side]["video"].as_str().unwrap().to_string()).await;
            let f = dir.path().join(format!("arm-{answered}-{side}.mp4"));
            std::fs::write(&f, &video).unwrap();
            assert_eq!(video_frames(&f), ARM_STEPS + 1);
            let poster = get(a[side]["poster"].as_str().unwrap().to_string()).await;
            let img = image::load_from_memory(&poster).unwrap().to_rgb8();
            let lit = img.pixels().filter(|p| p.0.iter().any(|&c| c > 40)).count();
            assert!(
                lit * 2 > img.pixels().len(),
                "the model fills the frame: {lit} of {} pixels lit",
                img.pixels().len()
            );
        }
        let (st, v) = lab
            .answer(
                a["id"].as_str().unwrap(),
                if answered % 2 == 0 { "left" } else { "right" },
            )
            .await;
        assert_eq!(st, 200, "{v}");
        answered += 1;
    }
    assert_eq!(answered, PAIRS);

    // The export: the model's trajectories, returns absent.
    let own = export(b, "format=pairlab&project=arm-reach").await;
    assert_eq!(own.len(), PAIRS);
    for r in &own {
        assert_eq!(r["chosen"]["trajectory"]["env_id"], "arm", "{r}");
        assert!(
            r["chosen"]["trajectory"].get("rewards").is_none(),
            "no rewards: {r}"
        );
    }
    for r in export(b, "format=chosen-rejected&project=arm-reach").await {
        assert_eq!(r["chosen"]["actions"].as_array().unwrap().len(), ARM_STEPS);
        assert!(r["chosen"]["rewards"].is_null(), "{r}");
    }
    let (_, t) = api_get(b, &format!("/api/v1/trajectories/{}", pairs[0]["traj_a"])).await;
    assert!(t["episode_return"].is_null(), "absent, not zero: {t}");

    // Synthetic labels need a reward: refused by name.
    let (s, v) = api_post(
        b,
        "/api/v1/jobs",
        json!({"kind": "train_dpo", "params": {"base": arm.base, "labels": "synthetic", "project": "arm-reach"}}),
    )
    .await;
    if s == 201 {
        let v = wait_job(b, v["id"].as_i64().unwrap(), 120).await;
        assert_eq!(v["job"]["state"], "failed", "{v}");
        assert!(
            v["job"]["error"].as_str().unwrap().contains("synthetic"),
            "{v}"
        );
    } else {
        assert!(
            v["error"]["message"]
                .as_str()
                .unwrap()
                .contains("synthetic"),
            "{v}"
        );
    }

    // DPO on the human labels: trained, kept, not evaluated (no reward), and said so.
    let id = launch(
        b,
        "train_dpo",
        json!({"base": arm.base, "labels": "human", "project": "arm-reach", "epochs": 3, "lr": 1e-3}),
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
    assert!(loss[3] < loss[0], "DPO learns from the labels: {loss:?}");
    let log = v["logs"].to_string();
    assert!(log.contains("without a reward"), "{log}");
    let tuned = data_checkpoint(&arm.data, id);
    let cfg: Value =
        serde_json::from_str(&std::fs::read_to_string(tuned.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["env_id"], "arm");
    // The fine-tuned policy rolls the model out again.
    let again = dir.path().join("again.jsonl");
    ok(pairlab(&[
        "rollout",
        "--data",
        arm.data.to_str().unwrap(),
        "--env",
        "arm",
        "--policy",
        tuned.to_str().unwrap(),
        "--episodes",
        "1",
        "--out",
        again.to_str().unwrap(),
    ]));

    // Registered over the API too (a self-contained MJCF), usable at once.
    let up = |name: &str, body: &str| {
        let (b, name, body) = (b.clone(), name.to_string(), body.to_string());
        async move {
            let r = client()
                .post(format!("{b}/api/v1/models?name={name}&max_steps=10"))
                .bearer_auth(ADMIN)
                .header("content-type", "application/xml")
                .body(body)
                .send()
                .await
                .unwrap();
            json(r).await
        }
    };
    let pendulum = r#"<mujoco><worldbody><body><joint type="hinge" axis="0 1 0"/><geom type="capsule" fromto="0 0 0 0 0 -1" size=".05"/></body></worldbody><actuator><motor joint="0" ctrlrange="-1 1" ctrllimited="true"/></actuator></mujoco>"#;
    let pendulum = pendulum
        .replace("joint=\"0\"", "joint=\"j\"")
        .replace("<joint type", "<joint name=\"j\" type");
    let (s, v) = up("pendulum", &pendulum).await;
    assert_eq!(s, 201, "{v}");
    assert_eq!((&v["nq"], &v["max_steps"]), (&json!(1), &json!(10)));
    let (s, v) = up("pendulum", &pendulum).await;
    assert_eq!(s, 409, "{v}");
    let (s, v) = up("broken", "<mujoco><worldbody>").await;
    assert_eq!(s, 422, "{v}");
    assert!(
        v["error"]["message"].as_str().unwrap().contains("MJCF"),
        "{v}"
    );
    let (s, v) = api_post(
        b,
        "/api/v1/projects",
        json!({"name": "swing", "env": "pendulum"}),
    )
    .await;
    assert_eq!(s, 201, "{v}");
    let (s, v) = api_post(
        b,
        "/api/v1/projects",
        json!({"name": "nope", "env": "nope"}),
    )
    .await;
    assert_eq!(s, 400, "{v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("no env or model"),
        "{v}"
    );
}

/// The checkpoint a job made (its `checkpoint` artifact).
fn data_checkpoint(data: &Path, job: i64) -> PathBuf {
    let p = data.join(format!("jobs/{job}/checkpoint"));
    assert!(p.join("config.json").is_file(), "{}", p.display());
    p
}
