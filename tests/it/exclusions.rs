//! Labels kept out of training: a labeler's and a single label excluded (API and CLI) are left
//! out of every export (JSON lines, Parquet, the trajectories, `pairlab export`) and of a DPO
//! job, each of which reports what it left out; including again restores them; bad input is
//! refused by name and writes nothing; disabling a labeler keeps or excludes their labels, as
//! the admin chooses.

use crate::common::*;
use serde_json::{Value, json};

/// `who` answers `n` pairs ("left").
async fn label(who: &Labeler, n: usize) {
    let mut done = 0;
    while done < n {
        let q = who.queue().await;
        assert!(!q.is_empty(), "no pair left after {done}");
        let (s, v) = who.answer(q[0]["id"].as_str().unwrap(), "left").await;
        assert_eq!(s, 200, "{v}");
        done += 1;
    }
}

/// The export's records and its `x-pairlab-excluded-*` headers.
async fn export_with(base: &str, query: &str) -> (Vec<Value>, [String; 3]) {
    let r = client()
        .get(format!("{base}/api/v1/export?{query}"))
        .bearer_auth(ADMIN)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let h = |n: &str| {
        r.headers()
            .get(n)
            .map(|v| v.to_str().unwrap().to_string())
            .unwrap_or_else(|| "(absent)".into())
    };
    let headers = [
        h("x-pairlab-excluded-labels"),
        h("x-pairlab-excluded-by-labeler"),
        h("x-pairlab-excluded-ids"),
    ];
    let text = r.text().await.unwrap();
    let recs = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    (recs, headers)
}

fn labelers_of(recs: &[Value]) -> Vec<String> {
    let mut v: Vec<String> = recs
        .iter()
        .map(|r| r["labeler"].as_str().unwrap().to_string())
        .collect();
    v.sort();
    v
}

fn label_id(r: &Value) -> i64 {
    r["provenance"]["label_id"].as_i64().unwrap()
}

fn cli(data: &std::path::Path, args: &[&str]) -> String {
    let mut all = args.to_vec();
    all.extend(["--data", data.to_str().unwrap()]);
    ok(pairlab(&all))
}

async fn history(base: &str) -> Vec<Value> {
    let (s, v) = api_get(base, "/api/v1/exclusions?history=true").await;
    assert_eq!(s, 200, "{v}");
    v.as_array().unwrap().clone()
}

#[tokio::test(flavor = "multi_thread")]
async fn excluded_labels_stay_out_of_exports_and_dpo_until_included_again() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    // Short leases: bob's preloaded pairs go back to the queue for cy.
    let server = start(&data, &["--lease-secs", "1"]);
    let b = &server.base;
    let ann = Labeler::join(b, &new_labeler(b, "ann").await).await;
    let bob = Labeler::join(b, &new_labeler(b, "bob").await).await;
    let cy = Labeler::join(b, &new_labeler(b, "cy").await).await;
    label(&ann, 4).await;
    label(&bob, 2).await;
    tokio::time::sleep(std::time::Duration::from_millis(2500)).await;
    label(&cy, 2).await;

    let (all, h) = export_with(b, "format=pairlab").await;
    assert_eq!(all.len(), 8);
    assert_eq!(h, ["0".to_string(), String::new(), String::new()]);
    let anns: Vec<i64> = all
        .iter()
        .filter(|r| r["labeler"] == "ann")
        .map(label_id)
        .collect();
    let bobs: Vec<i64> = all
        .iter()
        .filter(|r| r["labeler"] == "bob")
        .map(label_id)
        .collect();

    // bob through the API, one of ann's labels through the CLI.
    let (s, e) = api_post(
        b,
        "/api/v1/exclusions",
        json!({"labeler": "bob", "reason": "clicks without watching"}),
    )
    .await;
    assert_eq!(s, 201, "{e}");
    assert_eq!(
        (&e["kind"], &e["labeler"], &e["reason"], &e["excluded_by"]),
        (
            &json!("labeler"),
            &json!("bob"),
            &json!("clicks without watching"),
            &json!("from config")
        ),
        "{e}"
    );
    let one = anns[1].to_string();
    let out = cli(
        &data,
        &["labels", "exclude", "--label", &one, "--reason", "misclick"],
    );
    let e: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(
        (&e["kind"], &e["labeler"]),
        (&json!("label"), &json!("ann"))
    );
    assert!(
        e["excluded_by"].as_str().unwrap().starts_with("cli:"),
        "{e}"
    );

    let mut ids = vec![anns[1]];
    ids.extend(&bobs);
    ids.sort();
    let ids_header = ids.iter().map(i64::to_string).collect::<Vec<_>>().join(",");
    let (kept, h) = export_with(b, "format=pairlab").await;
    assert_eq!(kept.len(), 5);
    assert_eq!(labelers_of(&kept), ["ann", "ann", "ann", "cy", "cy"]);
    assert!(kept.iter().all(|r| label_id(r) != anns[1]));
    assert_eq!(
        h,
        ["3".to_string(), "ann=1&bob=2".into(), ids_header.clone()]
    );
    // Every format and the trajectories say the same; asked for, the excluded come back.
    for q in ["format=trl", "format=parquet"] {
        let (_, h2) = export_with_raw(b, "/api/v1/export", q).await;
        assert_eq!(h2, h, "{q}");
    }
    let (_, h2) = export_with_raw(b, "/api/v1/export/trajectories", "").await;
    assert_eq!(h2, h);
    let (with, h2) = export_with(b, "format=pairlab&include_excluded=true").await;
    assert_eq!((with.len(), h2[0].as_str()), (8, "0"));
    // A labeler filter reports only what it would have kept.
    let (_, h2) = export_with(b, "format=pairlab&labeler=ann").await;
    assert_eq!(h2[..2], ["1".to_string(), "ann=1".into()]);

    // The CLI export leaves them out and says so.
    let f = dir.path().join("prefs.jsonl");
    let out = cli(
        &data,
        &[
            "export",
            "--format",
            "pairlab",
            "--out",
            f.to_str().unwrap(),
        ],
    );
    let summary: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(summary["preferences"], 5, "{summary}");
    assert_eq!(summary["excluded"]["labels"], 3, "{summary}");
    assert_eq!(summary["excluded"]["label_ids"], json!(ids), "{summary}");
    assert_eq!(std::fs::read_to_string(&f).unwrap().lines().count(), 5);

    // A DPO job trains on the rest and records what it left out.
    let base = crate::jobs::small_base(dir.path());
    let id = crate::jobs::launch(
        b,
        "train_dpo",
        json!({"base": base, "epochs": 1, "eval_episodes": 2, "final_eval_episodes": 2}),
    )
    .await;
    let v = wait_job(b, id, 180).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    let ex = &v["job"]["metrics"]["summary"]["excluded"];
    assert_eq!(ex["labels"], 3, "{v}");
    assert_eq!(ex["by_labeler"], json!({"ann": 1, "bob": 2}), "{v}");
    assert_eq!(ex["label_ids"], json!(ids), "{v}");
    let logs: Vec<&str> = v["logs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["line"].as_str().unwrap())
        .collect();
    assert!(
        logs.iter().any(|l| l.starts_with("5 preference records")),
        "{logs:?}"
    );
    assert!(
        logs.iter()
            .any(|l| l.starts_with("3 excluded labels left out (ann: 1, bob: 2)")),
        "{logs:?}"
    );

    // Bad input is refused by name and writes nothing.
    let before = history(b).await.len();
    let (_, p) = api_post(
        b,
        "/api/v1/projects",
        json!({"name": "other", "env": "Pusher-v5"}),
    )
    .await;
    assert!(p.is_object(), "{p}");
    for (body, status, code) in [
        (json!({"labeler": "nobody"}), 404, "no_such_labeler"),
        (json!({"label": 987654}), 404, "no_such_label"),
        (
            json!({"labeler": "ann", "label": anns[0]}),
            400,
            "bad_request",
        ),
        (json!({}), 400, "bad_request"),
        (json!({"labeler": "bob"}), 409, "already_excluded"),
        (
            json!({"label": anns[0], "project": "other"}),
            409,
            "other_project",
        ),
        (
            json!({"label": anns[0], "project": "nope"}),
            400,
            "bad_request",
        ),
        (
            json!({"label": anns[0], "colour": "red"}),
            422,
            "invalid_body",
        ),
    ] {
        let (s, v) = api_post(b, "/api/v1/exclusions", body.clone()).await;
        assert_eq!(s, status, "{body}: {v}");
        if status != 422 {
            assert_eq!(v["error"]["code"], code, "{body}: {v}");
        }
    }
    let (s, v) = api_post(b, "/api/v1/exclusions/include", json!({"labeler": "cy"})).await;
    assert_eq!(
        (s, &v["error"]["code"]),
        (409, &json!("not_excluded")),
        "{v}"
    );
    let o = pairlab(&[
        "labels",
        "exclude",
        "--data",
        data.to_str().unwrap(),
        "--labeler",
        "nobody",
    ]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("no labeler named \"nobody\""),
        "{o:?}"
    );
    // A reader lists but does not change.
    let (_, t) = api_post(b, "/api/v1/tokens", json!({"name": "r", "role": "reader"})).await;
    let reader = t["token"].as_str().unwrap();
    let r = client()
        .post(format!("{b}/api/v1/exclusions"))
        .bearer_auth(reader)
        .json(&json!({"labeler": "cy"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 403);
    let r = client()
        .get(format!("{b}/api/v1/exclusions"))
        .bearer_auth(reader)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(history(b).await.len(), before, "refusals wrote nothing");

    // Included again (API and CLI): everything is back; the history keeps both.
    let (s, v) = api_post(
        b,
        "/api/v1/exclusions/include",
        json!({"labeler": "bob", "reason": "retrained"}),
    )
    .await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["included_by"], "from config", "{v}");
    cli(&data, &["labels", "include", "--label", &one]);
    let (back, h) = export_with(b, "format=pairlab").await;
    assert_eq!((back.len(), h[0].as_str()), (8, "0"));
    let hist = history(b).await;
    assert_eq!(hist.len(), 2);
    assert!(hist.iter().all(|e| e["included_at"].is_i64()), "{hist:?}");
    let (_, live) = api_get(b, "/api/v1/exclusions").await;
    assert_eq!(live, json!([]));
    let listed = cli(&data, &["labels", "excluded", "--history"]);
    assert_eq!(listed.lines().count(), 2, "{listed}");

    // Disabling: the admin's choice, shown in the answer and the labeler list.
    let (s, v) = api_post(
        b,
        "/api/v1/labelers/disable",
        json!({"name": "cy", "labels": "exclude"}),
    )
    .await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(
        (&v["labels"], &v["labels_excluded"]),
        (&json!("exclude"), &json!(true))
    );
    let (s, v) = api_post(b, "/api/v1/labelers/disable", json!({"name": "ann"})).await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(
        (&v["labels"], &v["labels_excluded"]),
        (&json!("keep"), &json!(false)),
        "the default keeps them"
    );
    let (s, v) = api_post(
        b,
        "/api/v1/labelers/disable",
        json!({"name": "bob", "labels": "maybe"}),
    )
    .await;
    assert_eq!(s, 422, "{v}");
    let (_, people) = api_get(b, "/api/v1/labelers").await;
    let shown: Vec<(String, bool, bool)> = people
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| ["ann", "bob", "cy"].contains(&p["name"].as_str().unwrap()))
        .map(|p| {
            (
                p["name"].as_str().unwrap().to_string(),
                p["disabled"].as_bool().unwrap(),
                p["labels_excluded"].as_bool().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        shown,
        [
            ("ann".to_string(), true, false),
            ("bob".to_string(), false, false),
            ("cy".to_string(), true, true)
        ]
    );
    let out = cli(&data, &["labeler", "disable", "bob", "--labels", "exclude"]);
    assert!(out.contains("excluded from training"), "{out}");
    let (kept, h) = export_with(b, "format=pairlab").await;
    assert_eq!(labelers_of(&kept), ["ann", "ann", "ann", "ann"]);
    assert_eq!(h[..2], ["4".to_string(), "bob=2&cy=2".into()]);
    let hist = history(b).await;
    let last = hist.last().unwrap();
    assert_eq!(
        (&last["labeler"], &last["reason"]),
        (&json!("bob"), &json!("disabled"))
    );
}

/// The `x-pairlab-excluded-*` headers of any export route (the body is not read as lines).
async fn export_with_raw(base: &str, path: &str, query: &str) -> (u16, [String; 3]) {
    let r = client()
        .get(format!("{base}{path}?{query}"))
        .bearer_auth(ADMIN)
        .send()
        .await
        .unwrap();
    let h = |n: &str| {
        r.headers()
            .get(n)
            .map(|v| v.to_str().unwrap().to_string())
            .unwrap_or_else(|| "(absent)".into())
    };
    let headers = [
        h("x-pairlab-excluded-labels"),
        h("x-pairlab-excluded-by-labeler"),
        h("x-pairlab-excluded-ids"),
    ];
    let status = r.status().as_u16();
    assert_eq!(status, 200, "{path}?{query}");
    let _ = r.bytes().await.unwrap();
    (status, headers)
}
