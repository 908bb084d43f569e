//! The event stream (`GET /api/v1/events`) from the real server: a label moves its project's
//! count, a job is reported queued and ended, a loop's state changes; a reader token may
//! listen, no token may not; the stream ends when the server stops, and the server stops.

use std::time::{Duration, Instant};

use futures_util::StreamExt;
use serde_json::{Value, json};

use crate::common::*;

/// The stream's events as (name, data), read in the background.
struct Stream {
    rx: tokio::sync::mpsc::UnboundedReceiver<(String, Value)>,
    ended: tokio::sync::oneshot::Receiver<()>,
}

async fn listen(base: &str, token: &str) -> Stream {
    let r = client()
        .get(format!("{base}/api/v1/events"))
        .bearer_auth(token)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "text/event-stream");
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    let (end_tx, ended) = tokio::sync::oneshot::channel();
    tokio::spawn(async move {
        let mut body = r.bytes_stream();
        let mut buf = String::new();
        while let Some(Ok(chunk)) = body.next().await {
            buf.push_str(&String::from_utf8_lossy(&chunk));
            while let Some(end) = buf.find("\n\n") {
                let block: String = buf.drain(..end + 2).collect();
                let (mut name, mut data) = (String::new(), String::new());
                for line in block.lines() {
                    if let Some(n) = line.strip_prefix("event: ") {
                        name = n.to_string();
                    } else if let Some(d) = line.strip_prefix("data: ") {
                        data.push_str(d);
                    }
                }
                if !name.is_empty() {
                    let v = serde_json::from_str(&data).unwrap_or(Value::String(data));
                    let _ = tx.send((name, v));
                }
            }
        }
        let _ = end_tx.send(());
    });
    Stream { rx, ended }
}

impl Stream {
    /// The first event for which `want` holds, within `secs`.
    async fn until(&mut self, secs: u64, want: impl Fn(&str, &Value) -> bool) -> Value {
        let t0 = Instant::now();
        loop {
            let left = Duration::from_secs(secs).saturating_sub(t0.elapsed());
            match tokio::time::timeout(left, self.rx.recv()).await {
                Ok(Some((name, v))) if want(&name, &v) => return v,
                Ok(Some(_)) => {}
                Ok(None) | Err(_) => panic!("no such event in {secs} s"),
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn the_event_stream_reports_labels_jobs_and_loops_and_ends_with_the_server() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let mut server = start(&data, &[]);
    let base = server.base.clone();

    // No token: refused; a reader token listens.
    let r = client()
        .get(format!("{base}/api/v1/events"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    let reader = ok(pairlab(&[
        "token",
        "add",
        "--data",
        data.to_str().unwrap(),
        "--name",
        "watcher",
        "--role",
        "reader",
    ]));
    let mut s = listen(&base, reader.trim()).await;

    // An answer moves the project's label count.
    let l = Labeler::join(&base, &new_labeler(&base, "ann").await).await;
    let q = l.queue().await;
    let (st, v) = l.answer(q[0]["id"].as_str().unwrap(), "left").await;
    assert_eq!(st, 200, "{v}");
    let e = s.until(20, |n, v| n == "labels" && v["labels"] == 1).await;
    assert_eq!(e, json!({"type": "labels", "project_id": 1, "labels": 1}));

    // A job: queued, then ended.
    let policy =
        std::fs::canonicalize(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/pusher-bc")).unwrap();
    let (st, job) = api_post(
        &base,
        "/api/v1/jobs",
        json!({"kind": "evaluate", "params": {"checkpoint": policy, "episodes": 2}}),
    )
    .await;
    assert_eq!(st, 201, "{job}");
    let id = job["id"].as_i64().unwrap();
    let e = s
        .until(60, |n, v| {
            n == "job" && v["id"] == id && v["state"] == "succeeded"
        })
        .await;
    assert_eq!(e["kind"], "evaluate");
    assert_eq!(e["progress"], 1.0);

    // A loop started and paused.
    let (st, lp) = api_post(
        &base,
        "/api/v1/loops",
        json!({"policy": policy, "labels_per_round": 4, "rounds": 1}),
    )
    .await;
    assert_eq!(st, 201, "{lp}");
    let loop_id = lp["id"].as_i64().unwrap();
    s.until(20, |n, v| {
        n == "loop" && v["id"] == loop_id && v["state"] == "running"
    })
    .await;
    s.until(20, |n, v| {
        n == "round" && v["loop_id"] == loop_id && v["round"] == 1
    })
    .await;
    let (st, v) = api_post(&base, &format!("/api/v1/loops/{loop_id}/pause"), json!({})).await;
    assert_eq!(st, 200, "{v}");
    s.until(20, |n, v| {
        n == "loop" && v["id"] == loop_id && v["state"] == "paused"
    })
    .await;

    // SIGTERM: the stream ends and the server exits (an open stream does not hold it).
    let t0 = Instant::now();
    let killed = std::process::Command::new("kill")
        .args(["-TERM", &server.child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    tokio::time::timeout(Duration::from_secs(20), &mut s.ended)
        .await
        .expect("the stream ended")
        .unwrap();
    loop {
        if server.child.try_wait().unwrap().is_some() {
            break;
        }
        assert!(t0.elapsed().as_secs() < 30, "the server did not exit");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}
