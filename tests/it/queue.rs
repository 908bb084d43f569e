//! The labeling queue ordered by what a policy would learn most from (`pairlab pairs score`):
//! the real binary scores, the real server leases the highest priority first.

use serde_json::Value;

use crate::common::*;

/// The project's pairs by id: (id, priority, |return gap|, is a repeat).
async fn pairs(base: &str) -> Vec<(i64, f64, f64, bool)> {
    let (s, v) = api_get(base, "/api/v1/pairs").await;
    assert_eq!(s, 200, "{v}");
    v["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p["id"].as_i64().unwrap(),
                p["priority"].as_f64().unwrap(),
                (p["return_a"].as_f64().unwrap() - p["return_b"].as_f64().unwrap()).abs(),
                !p["repeat_of"].is_null(),
            )
        })
        .collect()
}

/// The pairs `name` is given, in the order given, answering each at once.
async fn labeled_in_order(base: &str, name: &str) -> Vec<i64> {
    let l = Labeler::join(base, &new_labeler(base, name).await).await;
    loop {
        let q = l.queue().await;
        let Some(a) = q.first() else { break };
        let (s, v) = l.answer(a["id"].as_str().unwrap(), "left").await;
        assert_eq!(s, 200, "{v}");
    }
    let (s, v) = api_get(base, &format!("/api/v1/labels?labeler={name}")).await;
    assert_eq!(s, 200, "{v}");
    v["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l: &Value| l["pair_id"].as_i64().unwrap())
        .collect()
}

#[tokio::test(flavor = "multi_thread")]
async fn labelers_are_given_the_pairs_a_scoring_puts_first() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let d = data.to_str().unwrap();
    let server = start(&data, &[]);
    let base = &server.base;

    // Unscored, every pair has priority 0.
    assert!(pairs(base).await.iter().all(|p| p.1 == 0.0));

    let out = ok(pairlab(&[
        "pairs",
        "score",
        "--data",
        d,
        "--strategy",
        "gap",
    ]));
    let all = pairs(base).await;
    assert!(
        out.contains(&format!("scored {} pairs", all.len())),
        "{out}"
    );
    // The ranks n..1, by return gap, largest first.
    let mut by_priority = all.clone();
    by_priority.sort_by(|a, b| b.1.total_cmp(&a.1));
    let ranks: Vec<f64> = by_priority.iter().map(|p| p.1).collect();
    let want: Vec<f64> = (1..=all.len()).rev().map(|r| r as f64).collect();
    assert_eq!(ranks, want);
    for w in by_priority.windows(2) {
        assert!(w[0].2 >= w[1].2, "gap order: {by_priority:?}");
    }

    // A labeler gets the pairs in that order (repeats may be held back by the repeat gap, so
    // only originals are compared).
    let originals = |seq: &[i64]| -> Vec<i64> {
        seq.iter()
            .copied()
            .filter(|id| !all.iter().any(|p| p.0 == *id && p.3))
            .collect()
    };
    let ann = labeled_in_order(base, "ann").await;
    let want_order: Vec<i64> = originals(&by_priority.iter().map(|p| p.0).collect::<Vec<_>>());
    assert_eq!(originals(&ann), want_order);

    // Scoring again (another strategy) replaces the order; the next labeler follows it.
    let out = ok(pairlab(&[
        "pairs",
        "score",
        "--data",
        d,
        "--strategy",
        "random",
        "--seed",
        "7",
    ]));
    assert!(out.contains("by random"), "{out}");
    let now = pairs(base).await;
    let mut by_priority: Vec<_> = now.clone();
    by_priority.sort_by(|a, b| b.1.total_cmp(&a.1));
    let bob = labeled_in_order(base, "bob").await;
    assert_eq!(
        originals(&bob),
        originals(&by_priority.iter().map(|p| p.0).collect::<Vec<_>>())
    );
}

#[test]
fn uncertainty_scores_with_a_policy_of_the_pairs_env_and_refuses_otherwise() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let d = data.to_str().unwrap();
    let bc = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/pusher-bc");
    let out = ok(pairlab(&[
        "pairs",
        "score",
        "--data",
        d,
        "--strategy",
        "uncertainty",
        "--policy",
        bc.to_str().unwrap(),
    ]));
    assert!(out.contains("by uncertainty under"), "{out}");

    let o = pairlab(&["pairs", "score", "--data", d, "--strategy", "uncertainty"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("needs a policy"), "{err}");

    let humanoid = untrained_humanoid(dir.path());
    let o = pairlab(&[
        "pairs",
        "score",
        "--data",
        d,
        "--strategy",
        "uncertainty",
        "--policy",
        humanoid.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("is for Humanoid-v5") && err.contains("is of Pusher-v5"),
        "{err}"
    );

    let o = pairlab(&["pairs", "score", "--data", d, "--strategy", "loudest"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("uncertainty"), "{err}");
}

#[tokio::test(flavor = "multi_thread")]
async fn the_score_queue_job_orders_the_queue_and_refuses_what_cannot_run() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let server = start(&data, &[]);
    let base = &server.base;

    // uncertainty without a policy, an unknown strategy, a policy that does not exist: refused
    // before anything is queued.
    for (params, says) in [
        (
            serde_json::json!({"strategy": "uncertainty"}),
            "needs a policy",
        ),
        (
            serde_json::json!({"strategy": "loudest"}),
            "unknown variant",
        ),
        (
            serde_json::json!({"strategy": "gap", "policy": "/nowhere/ckpt"}),
            "does not exist",
        ),
    ] {
        let (s, v) = api_post(
            base,
            "/api/v1/jobs",
            serde_json::json!({"kind": "score_queue", "params": params}),
        )
        .await;
        assert_eq!(s, 422, "{v}");
        assert!(v.to_string().contains(says), "{says}: {v}");
    }
    let (_, jobs) = api_get(base, "/api/v1/jobs").await;
    assert_eq!(jobs.as_array().unwrap().len(), 0, "nothing queued: {jobs}");

    let id = crate::jobs::launch(
        base,
        "score_queue",
        serde_json::json!({"strategy": "gap", "project": "default"}),
    )
    .await;
    let v = wait_job(base, id, 120).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    let all = pairs(base).await;
    assert_eq!(v["job"]["metrics"]["summary"]["pairs"], all.len(), "{v}");
    let mut by_priority = all.clone();
    by_priority.sort_by(|a, b| b.1.total_cmp(&a.1));
    assert_eq!(by_priority[0].1, all.len() as f64);
    for w in by_priority.windows(2) {
        assert!(w[0].2 >= w[1].2, "gap order: {by_priority:?}");
    }
}
