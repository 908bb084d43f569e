//! Several projects on one server, with the real binary: `project add` with instructions and an
//! example clip, pairs added to a project of their env only, labelers who are given only their
//! project's pairs, export / stats / labels filtered by project, the API's project list and
//! create, a DPO job on one project's labels, and a job over labels of two envs refused by name.

use serde_json::{Value, json};

use crate::common::*;
use crate::jobs::{launch, small_base};

#[tokio::test(flavor = "multi_thread")]
async fn each_project_has_its_env_labelers_labels_and_jobs() {
    let dir = tempfile::tempdir().unwrap();
    // The template project: PAIRS Pusher pairs in `default`.
    let data = project(dir.path());
    let d = data.to_str().unwrap();
    let rollouts = template_rollouts();
    let r = rollouts.to_str().unwrap();
    let instructions = dir.path().join("reach.txt");
    std::fs::write(
        &instructions,
        "Push the white puck onto the red goal.\n\nA clumsy arm that gets the puck there is better than a tidy one that does not.",
    )
    .unwrap();
    ok(pairlab(&[
        "project",
        "add",
        "--data",
        d,
        "reach",
        "--env",
        "Pusher-v5",
        "--question",
        "Which arm gets the puck closer to the goal?",
        "--instructions",
        instructions.to_str().unwrap(),
        "--labels-per-pair",
        "3",
    ]));
    ok(pairlab(&[
        "project",
        "example",
        "--data",
        d,
        "reach",
        "--kind",
        "good",
        "--trajectories",
        r,
        "--index",
        "1",
        "--caption",
        "ends near the goal",
    ]));
    ok(pairlab(&[
        "project",
        "add",
        "--data",
        d,
        "walk",
        "--env",
        "Humanoid-v5",
    ]));
    // Refused by name: a taken name, pairs of another env, an unknown project.
    for (args, says) in [
        (
            vec!["project", "add", "--data", d, "reach", "--env", "Pusher-v5"],
            "already exists",
        ),
        (
            vec![
                "pairs",
                "add",
                "--data",
                d,
                "--trajectories",
                r,
                "--project",
                "walk",
            ],
            "the project is for Humanoid-v5",
        ),
        (
            vec!["labeler", "add", "--data", d, "cy", "--project", "nope"],
            "no project named \"nope\" (there are: default, reach, walk)",
        ),
    ] {
        let o = pairlab(&args);
        assert!(!o.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(says), "{args:?}: {err}");
    }
    ok(pairlab(&[
        "pairs",
        "add",
        "--data",
        d,
        "--trajectories",
        r,
        "--project",
        "reach",
        "--repeat-fraction",
        "0",
    ]));

    let server = start(&data, &[]);
    let b = &server.base;
    let (_, list) = api_get(b, "/api/v1/projects").await;
    let by_name = |n: &str| {
        list.as_array()
            .unwrap()
            .iter()
            .find(|p| p["name"] == n)
            .unwrap()
            .clone()
    };
    assert_eq!(by_name("default")["pairs"], PAIRS);
    assert_eq!(by_name("reach")["pairs"], PAIRS);
    assert_eq!(by_name("reach")["examples"], 1);
    assert_eq!(by_name("walk")["env_id"], "Humanoid-v5");
    assert_eq!(by_name("reach")["labels_per_pair"], 3);
    // The API makes projects too, and refuses what the CLI refuses.
    let (s, v) = api_post(
        b,
        "/api/v1/projects",
        json!({"name": "lift", "env": "Pusher-v5", "instructions": "Lift it."}),
    )
    .await;
    assert_eq!(s, 201, "{v}");
    assert_eq!(
        v["question"],
        "Which robot does the task better? Watch both."
    );
    for (body, says) in [
        (
            json!({"name": "lift", "env": "Pusher-v5"}),
            "already exists",
        ),
        (json!({"name": "x", "env": "Walker-v9"}), "Walker-v9"),
    ] {
        let (s, v) = api_post(b, "/api/v1/projects", body.clone()).await;
        assert_eq!(s, 400, "{body}: {v}");
        assert!(
            v["error"]["message"].as_str().unwrap().contains(says),
            "{v}"
        );
    }

    // Each labeler is given only their project's pairs.
    let (_, pairs) = api_get(b, "/api/v1/pairs").await;
    let batch_of = |id: &Value| {
        pairs["items"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| &p["id"] == id)
            .unwrap()["batch_id"]
            .clone()
    };
    // The batch added to `reach` without --labels-per-pair wants the project's 3.
    for p in pairs["items"].as_array().unwrap() {
        assert_eq!(p["wanted"], if p["batch_id"] == 2 { 3 } else { 2 }, "{p}");
        assert_eq!(
            p["project_id"],
            if p["batch_id"] == 2 { 2 } else { 1 },
            "{p}"
        );
    }
    let (s, v) = api_post(
        b,
        "/api/v1/labelers",
        json!({"name": "ann", "project": "reach"}),
    )
    .await;
    assert_eq!(s, 201, "{v}");
    let ann = Labeler::join(b, v["invite_path"].as_str().unwrap()).await;
    let bob = Labeler::join(b, &new_labeler(b, "bob").await).await;
    let (s, v) = api_post(
        b,
        "/api/v1/labelers",
        json!({"name": "cy", "project": "nope"}),
    )
    .await;
    assert_eq!(s, 400, "{v}");
    for (who, n) in [(&ann, 3), (&bob, 2)] {
        for _ in 0..n {
            let a = who.queue().await;
            let (s, v) = who.answer(a[0]["id"].as_str().unwrap(), "left").await;
            assert_eq!(s, 200, "{v}");
        }
    }
    let (_, labels) = api_get(b, "/api/v1/labels").await;
    for l in labels["items"].as_array().unwrap() {
        let batch = batch_of(&l["pair_id"]);
        let want = if l["labeler"] == "ann" { 2 } else { 1 };
        assert_eq!(batch, want, "{l}");
    }
    // The labeling page asks the project's question.
    let page = ann
        .client
        .get(format!("{b}/label"))
        .header("cookie", &ann.cookie)
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(page.contains("Which arm gets the puck closer to the goal?"));
    assert!(page.contains("A clumsy arm that gets the puck there"));
    let example = page
        .split("src=\"/examples/")
        .nth(1)
        .and_then(|s| s.split('"').next())
        .expect("the example clip");
    let r = ann
        .client
        .get(format!("{b}/examples/{example}"))
        .header("cookie", &ann.cookie)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(r.headers()["content-type"], "video/mp4");
    // Another project's labeler cannot fetch it.
    let r = bob
        .client
        .get(format!("{b}/examples/{example}"))
        .header("cookie", &bob.cookie)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 404);

    // Export, labels and stats by project.
    assert_eq!(export(b, "format=pairlab&project=reach").await.len(), 3);
    assert_eq!(export(b, "format=pairlab&project=default").await.len(), 2);
    assert_eq!(export(b, "format=pairlab").await.len(), 5);
    let (_, l) = api_get(b, "/api/v1/labels?project=reach").await;
    assert_eq!(l["items"].as_array().unwrap().len(), 3);
    let (_, st) = api_get(b, "/api/v1/stats?project=default").await;
    assert_eq!(st["quality"]["overall"]["labels"], 2, "{st}");
    // The counts too: the project's pairs, trajectories, labels and labelers.
    let c = &st["counts"];
    assert_eq!(
        (
            &c["pairs"],
            &c["trajectories"],
            &c["labels"],
            &c["labelers"]
        ),
        (&json!(PAIRS), &json!(2 * PAIRS), &json!(2), &json!(1)),
        "{st}"
    );
    let (_, st) = api_get(b, "/api/v1/stats").await;
    assert_eq!(st["counts"]["pairs"], 2 * PAIRS, "{st}");
    assert_eq!(st["counts"]["labels"], 5, "{st}");
    let (_, res) = api_get(b, "/api/v1/results?project=reach").await;
    assert_eq!(res["counts"]["labels"], 3, "{res}");
    let (s, v) = api_get(b, "/api/v1/export?project=nope").await;
    assert_eq!(s, 400, "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains("nope"));

    // DPO on one project's labels.
    let base = small_base(dir.path());
    let id = launch(
        b,
        "train_dpo",
        json!({"base": base, "project": "reach", "epochs": 1, "eval_episodes": 2, "final_eval_episodes": 2}),
    )
    .await;
    let v = wait_job(b, id, 180).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    assert!(
        v["logs"].as_array().unwrap().iter().any(|l| l["line"]
            .as_str()
            .unwrap()
            .contains("3 preference records of project \"reach\"")),
        "{v}"
    );
    // The results by project: the reach job's evaluations (the tuned policy and its base).
    let (_, res) = api_get(b, "/api/v1/results?project=reach").await;
    let evals = res["evaluations"].as_array().unwrap();
    assert_eq!(evals.len(), 2, "{res}");
    assert!(evals.iter().all(|e| e["job_id"] == id), "{res}");
    let (_, res) = api_get(b, "/api/v1/results?project=walk").await;
    assert_eq!(res["evaluations"], json!([]));
    let (s, _) = api_get(b, "/api/v1/results/table?project=nope").await;
    assert_eq!(s, 400);
    // A Humanoid batch in `walk` (synthetic labels only): labels of all projects now span two
    // envs, which a job refuses, naming them; one project's are fine.
    let hum = dir.path().join("hum.jsonl");
    ok(pairlab(&[
        "rollout",
        "--env",
        "Humanoid-v5",
        "--episodes",
        "2",
        "--group",
        "2",
        "--out",
        hum.to_str().unwrap(),
    ]));
    ok(pairlab(&[
        "pairs",
        "add",
        "--data",
        d,
        "--trajectories",
        hum.to_str().unwrap(),
        "--project",
        "walk",
        "--labels-per-pair",
        "0",
        "--no-render",
    ]));
    let id = launch(
        b,
        "train_dpo",
        json!({"base": base, "labels": "synthetic", "epochs": 1}),
    )
    .await;
    let v = wait_job(b, id, 120).await;
    assert_eq!(v["job"]["state"], "failed", "{v}");
    let err = v["job"]["error"].as_str().unwrap();
    assert!(
        err.contains("several envs (Humanoid-v5, Pusher-v5)") && err.contains("project"),
        "{err}"
    );
    let id = launch(b, "generate_pairs", json!({"pairs": 1, "project": "walk"})).await;
    let v = wait_job(b, id, 60).await;
    assert_eq!(v["job"]["state"], "failed", "{v}");
    assert!(
        v["job"]["error"]
            .as_str()
            .unwrap()
            .contains("project \"walk\" is for Humanoid-v5, not Pusher-v5"),
        "{v}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn a_project_is_edited_by_the_cli_and_the_api_and_the_label_page_asks_the_new_question() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let d = data.to_str().unwrap();
    ok(pairlab(&[
        "project",
        "add",
        "--data",
        d,
        "reach",
        "--env",
        "Pusher-v5",
    ]));
    let text = dir.path().join("i.txt");
    std::fs::write(&text, "Closer to the goal is better.").unwrap();
    let said = ok(pairlab(&[
        "project",
        "edit",
        "--data",
        d,
        "reach",
        "--question",
        "Which arm gets the puck closer?",
        "--instructions",
        text.to_str().unwrap(),
    ]));
    assert!(said.contains("Which arm gets the puck closer?"), "{said}");
    let o = pairlab(&["project", "edit", "--data", d, "nope", "--question", "x"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("no project named \"nope\""));

    let server = start(&data, &[]);
    let b = &server.base;
    let (s, p) = api_patch(b, "/api/v1/projects/reach", json!({"labels_per_pair": 2})).await;
    assert_eq!(s, 200, "{p}");
    // Only what was given changed.
    assert_eq!(
        (&p["question"], &p["instructions"], &p["labels_per_pair"]),
        (
            &json!("Which arm gets the puck closer?"),
            &json!("Closer to the goal is better."),
            &json!(2)
        ),
        "{p}"
    );
    for (body, status, says) in [
        (json!({"env": "Humanoid-v5"}), 400, "env cannot change"),
        (json!({"question": ""}), 400, "1 to 500"),
        (
            json!({"labels_per_pair": 101}),
            400,
            "0 (synthetic labels only) to 100",
        ),
        (json!({"colour": "red"}), 422, "colour"),
    ] {
        let (s, v) = api_patch(b, "/api/v1/projects/reach", body.clone()).await;
        assert_eq!(s, status, "{body}: {v}");
        assert!(
            v["error"]["message"].as_str().unwrap().contains(says),
            "{body}: {v}"
        );
    }
    let (s, v) = api_patch(b, "/api/v1/projects/nope", json!({"question": "x"})).await;
    assert!(s == 400 || s == 404, "{v}");
    // The project's labeler is asked the new question.
    let (s, v) = api_post(
        b,
        "/api/v1/labelers",
        json!({"name": "ann", "project": "reach"}),
    )
    .await;
    assert_eq!(s, 201, "{v}");
    let lab = Labeler::join(b, v["invite_path"].as_str().unwrap()).await;
    let (_, p) = api_patch(
        b,
        "/api/v1/projects/reach",
        json!({"question": "Which arm is gentler?"}),
    )
    .await;
    assert_eq!(p["question"], "Which arm is gentler?");
    let page = lab
        .client
        .get(format!("{b}/label"))
        .header("cookie", &lab.cookie)
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(page.contains("Which arm is gentler?"), "{page}");
}

#[tokio::test(flavor = "multi_thread")]
async fn only_the_pairs_where_a_trajectory_fell_join_by_the_cli_and_by_a_generate_pairs_job() {
    let dir = tempfile::tempdir().unwrap();
    let net = untrained_humanoid(dir.path());
    let net = net.to_str().unwrap();
    let file = dir.path().join("pairs.jsonl");
    let file = file.to_str().unwrap();
    // Branch pairs at the base's failures, as `generate_pairs` below asks for them.
    ok(pairlab(&[
        "rollout",
        "--env",
        "Humanoid-v5",
        "--policy",
        net,
        "--episodes",
        "8",
        "--group",
        "2",
        "--temperature",
        "1.0",
        "--branch",
        "3",
        "--branch-before-end",
        "10",
        "--seed",
        "70",
        "--out",
        file,
    ]));
    let data = dir.path().join("data");
    let d = data.to_str().unwrap();
    ok(pairlab(&[
        "project",
        "add",
        "--data",
        d,
        "stand",
        "--env",
        "Humanoid-v5",
    ]));
    let add = |extra: &[&str]| {
        let mut a = vec![
            "pairs",
            "add",
            "--data",
            d,
            "--no-render",
            "--repeat-fraction",
            "0",
        ];
        a.extend_from_slice(extra);
        pairlab(&a)
    };
    // Pusher never ends before its time limit: refused by name, and nothing joins.
    let rollouts = template_rollouts();
    let o = add(&[
        "--trajectories",
        rollouts.to_str().unwrap(),
        "--only-terminated",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("terminated before the time limit")
            && err.contains("--only-terminated"),
        "{err}"
    );
    let o = add(&[
        "--trajectories",
        file,
        "--project",
        "stand",
        "--max-pairs",
        "0",
    ]);
    assert!(!o.status.success());
    // The untrained policy falls in every pair; the most asked for join, the first in the file.
    let out = ok(add(&[
        "--trajectories",
        file,
        "--project",
        "stand",
        "--only-terminated",
        "--max-pairs",
        "3",
    ]));
    assert!(
        out.contains(": 3 pairs") && out.contains("1 of the file's pairs not added"),
        "{out}"
    );
    let server = start(&data, &[]);
    let b = &server.base;
    let (_, pairs) = api_get(b, "/api/v1/pairs").await;
    let pairs = pairs["items"].as_array().unwrap().clone();
    let mut seeds: Vec<i64> = pairs.iter().map(|p| p["seed"].as_i64().unwrap()).collect();
    seeds.sort_unstable();
    assert_eq!(seeds, vec![70, 71, 72], "{pairs:?}");
    let stored = pairlab::data::trajectory::read_file(std::path::Path::new(file)).unwrap();
    assert_eq!(stored.len(), 8);

    // The job's pairs are the CLI's, windows placed before each fall, the same filter.
    let (s, v) = api_post(
        b,
        "/api/v1/jobs",
        json!({"kind": "generate_pairs", "params": {"policy": net, "env": "Humanoid-v5",
            "branch_before_end": 10}}),
    )
    .await;
    assert_eq!(s, 422, "{v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("needs branch"),
        "{v}"
    );
    let id = launch(
        b,
        "generate_pairs",
        json!({"policy": net, "env": "Humanoid-v5", "project": "stand", "pairs": 4,
            "temperature": 1.0, "seed": 70, "branch": 3, "branch_before_end": 10,
            "only_terminated": true, "render": false, "labels_per_pair": 0,
            "repeat_fraction": 0.0}),
    )
    .await;
    let v = wait_job(b, id, 300).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    let summary = &v["job"]["metrics"]["summary"];
    assert_eq!(
        (summary["pairs"].as_i64(), summary["not_added"].as_i64()),
        (Some(4), Some(0)),
        "{v}"
    );
    let (_, arts) = api_get(b, "/api/v1/artifacts").await;
    let art = arts
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["job_id"] == id && a["kind"] == "trajectories")
        .unwrap_or_else(|| panic!("{arts}"))
        .clone();
    let made =
        pairlab::data::trajectory::read_file(std::path::Path::new(art["path"].as_str().unwrap()))
            .unwrap();
    let windows = |t: &[pairlab::data::trajectory::Trajectory]| {
        t.iter().map(|t| t.noise_window).collect::<Vec<_>>()
    };
    assert_eq!(windows(&made), windows(&stored));
    assert!(made.iter().all(|t| t.terminated));
}
