//! The real binary on a real PostgreSQL 15 (`--database postgres://…`, `tests/it/pg.rs`): pairs
//! added, a server labeling them, answers that survive a restart of the server, the export,
//! and a job claimed and run by a worker in a folder of its own (as on another host).

use std::process::Command;

use serde_json::json;

use crate::common::*;
use crate::pg;

fn pairlab_cmd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_pairlab"))
}

#[tokio::test(flavor = "multi_thread")]
async fn a_project_on_postgres_is_labeled_exported_and_worked_on_from_another_folder() {
    let Some(pg) = pg::server() else { return };
    let database = pg.database("project").await;
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("server");

    add_pairs(&data, Some(&database), &template_rollouts(), 3, "0");
    assert!(
        !data.join("pairlab.sqlite").exists(),
        "no SQLite file beside a PostgreSQL project"
    );

    let server = start(&data, &["--workers", "0", "--database", &database]);
    let base = &server.base;
    let ann = Labeler::join(base, &new_labeler(base, "ann").await).await;
    let q = ann.queue().await;
    assert_eq!(q.len(), 2, "{q:?}");
    let r = ann
        .client
        .get(format!("{base}{}", q[0]["left"]["video"].as_str().unwrap()))
        .header("cookie", &ann.cookie)
        .header("range", "bytes=0-99")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 206);
    let first = q[0]["id"].as_str().unwrap();
    let (s, v) = ann.answer(first, "left").await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["replayed"], false);
    let (s, v) = ann.answer(first, "left").await;
    assert_eq!((s, &v["replayed"]), (200, &json!(true)), "{v}");
    let (s, v) = ann.answer(first, "right").await;
    assert_eq!(s, 409, "{v}");
    let (s, v) = ann.answer(q[1]["id"].as_str().unwrap(), "right").await;
    assert_eq!(s, 200, "{v}");
    // Three labels wanted per pair: bob gets pairs too.
    let bob = Labeler::join(base, &new_labeler(base, "bob").await).await;
    let bq = bob.queue().await;
    assert_eq!(bq.len(), 2, "{bq:?}");
    for a in &bq {
        let (s, v) = bob.answer(a["id"].as_str().unwrap(), "equal").await;
        assert_eq!(s, 200, "{v}");
    }
    assert_eq!(export(base, "format=pairlab").await.len(), 4);
    let (s, stats) = api_get(base, "/api/v1/stats").await;
    assert_eq!(s, 200, "{stats}");

    // A restart loses nothing.
    drop(server);
    let server = start(&data, &["--workers", "0", "--database", &database]);
    let base = &server.base;
    let exported = export(base, "format=pairlab").await;
    assert_eq!(exported.len(), 4, "{exported:?}");

    // A worker in a folder of its own, on the same database and objects, runs a job.
    let policy = untrained_pusher(dir.path());
    let id = crate::jobs::launch(
        base,
        "score_queue",
        json!({"strategy": "uncertainty", "project": "default",
               "policy": policy.to_str().unwrap()}),
    )
    .await;
    let elsewhere = dir.path().join("worker-host");
    let worker_log = dir.path().join("worker.log");
    let mut worker = pairlab_cmd()
        .args(["worker", "--data"])
        .arg(&elsewhere)
        .args(["--database", &database])
        .args(["--objects", &format!("file://{}", data.display())])
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(&worker_log).unwrap())
        .spawn()
        .unwrap();
    let v = wait_job(base, id, 180).await;
    // Once idle, the worker waits on LISTEN for the next job (and still claims it).
    let again = crate::jobs::launch(
        base,
        "score_queue",
        json!({"strategy": "gap", "project": "default"}),
    )
    .await;
    let w = wait_job(base, again, 180).await;
    let _ = worker.kill();
    let _ = worker.wait();
    assert_eq!(w["job"]["state"], "succeeded", "{w}");
    let log = std::fs::read_to_string(&worker_log).unwrap();
    assert!(
        log.contains("idle workers wake on LISTEN pairlab_jobs"),
        "{log}"
    );
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    // Each pair has 3 slots; ann and bob hold or answered 8 of the 12.
    assert_eq!(v["job"]["metrics"]["summary"]["pairs"], PAIRS, "{v}");
    let log = v["logs"].as_array().unwrap();
    assert!(
        log.iter()
            .any(|l| l["line"] == format!("scored {PAIRS} pairs of project default by uncertainty")),
        "{v}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn migrate_moves_a_labeled_sqlite_project_to_postgres_without_losing_a_label() {
    let Some(pg) = pg::server() else { return };
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    // A labeled one-machine project: two labelers' answers and an undo.
    let (invite, before) = {
        let server = start(&data, &["--workers", "0"]);
        let base = &server.base;
        let invite = new_labeler(base, "ann").await;
        let ann = Labeler::join(base, &invite).await;
        let q = ann.queue().await;
        for (a, c) in q.iter().zip(["left", "right"]) {
            let (s, v) = ann.answer(a["id"].as_str().unwrap(), c).await;
            assert_eq!(s, 200, "{v}");
        }
        let (s, v) = ann.post("/label/undo", json!({})).await;
        assert_eq!(s, 200, "{v}");
        let bob = Labeler::join(base, &new_labeler(base, "bob").await).await;
        for a in bob.queue().await {
            let (s, v) = bob.answer(a["id"].as_str().unwrap(), "left").await;
            assert_eq!(s, 200, "{v}");
        }
        (invite, export(base, "format=pairlab").await)
    };
    assert_eq!(before.len(), 3, "{before:?}");

    let to = pg.database("moved").await;
    let o = pairlab_cmd()
        .args(["migrate", "--data"])
        .arg(&data)
        .args(["--to", &to])
        .output()
        .unwrap();
    let report: serde_json::Value = serde_json::from_str(ok(o).trim()).unwrap();
    let rows = |t: &str| {
        report["tables"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["table"] == t)
            .unwrap_or_else(|| panic!("no {t}: {report}"))["rows"]
            .as_u64()
            .unwrap()
    };
    assert_eq!(rows("pairs"), PAIRS as u64);
    assert_eq!(rows("labels"), 4, "three live labels and the undone one");
    assert_eq!(rows("labelers"), 2);
    // The same source again: refused, the destination is not fresh.
    let o = pairlab_cmd()
        .args(["migrate", "--data"])
        .arg(&data)
        .args(["--to", &to])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("not fresh") && e.contains("rows"), "{e}");

    // The project on PostgreSQL: the same labels, and it goes on where it was: ann's invite
    // link still opens a session, she holds the pairs she held, and new ids follow the copied
    // ones.
    let server = start(&data, &["--workers", "0", "--database", &to]);
    let base = &server.base;
    assert_eq!(export(base, "format=pairlab").await, before);
    let ann = Labeler::join(base, &invite).await;
    let q = ann.queue().await;
    assert!(!q.is_empty(), "ann's leases were copied");
    let (s, v) = ann.answer(q[0]["id"].as_str().unwrap(), "left").await;
    assert_eq!(s, 200, "{v}");
    let after = export(base, "format=pairlab").await;
    assert_eq!(after.len(), 4);
    assert_eq!(&after[..3], &before[..]);
    new_labeler(base, "cy").await;
}
