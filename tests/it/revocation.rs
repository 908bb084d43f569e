//! Revocation always lands: a labeler disabled while their own session and other labelers keep
//! the database busy — from the command line (a second process beside the server) and through
//! the API — is disabled every time, and from the moment the command returns none of their
//! requests succeeds (the real `pairlab serve`, the real binary, the real SQLite file).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crate::common::*;
use serde_json::json;

/// Rounds of disable-under-load (the 50).
const ROUNDS: usize = 50;

/// A labeler's session, for requests in a tight loop (no schema check per answer: the load is
/// the point here, not the answers' shape).
#[derive(Clone)]
struct Session {
    client: reqwest::Client,
    base: String,
    cookie: String,
    csrf: String,
}

impl Session {
    async fn join(base: &str, invite: &str) -> Session {
        let l = Labeler::join(base, invite).await;
        Session {
            client: l.client,
            base: l.base,
            cookie: l.cookie,
            csrf: l.csrf,
        }
    }

    /// POSTs `body` to `path`; the status and the JSON answer (None: the request itself failed).
    async fn post(&self, path: &str, body: serde_json::Value) -> Option<(u16, serde_json::Value)> {
        let r = self
            .client
            .post(format!("{}{path}", self.base))
            .header("cookie", &self.cookie)
            .header("x-csrf-token", &self.csrf)
            .json(&body)
            .send()
            .await
            .ok()?;
        Some(json(r).await)
    }
}

/// A labeler who answers and takes the answer back, over and over: two label writes (each an
/// fsynced commit) and a lease per turn. Returns every status it got.
async fn answer_and_undo(s: Session, stop: Arc<AtomicBool>) -> Vec<u16> {
    let mut statuses = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        let Some((st, q)) = s.post("/label/queue", json!({})).await else {
            continue;
        };
        statuses.push(st);
        let Some(id) = q["assignments"][0]["id"].as_str().map(str::to_string) else {
            tokio::time::sleep(Duration::from_millis(5)).await;
            continue;
        };
        let answer = json!({"assignment": id, "choice": "left", "key": "1", "decision_ms": 900});
        if let Some((st, _)) = s.post("/label/answer", answer).await {
            statuses.push(st);
        }
        if let Some((st, _)) = s.post("/label/undo", json!({})).await {
            statuses.push(st);
        }
    }
    statuses
}

/// Someone following their invite link over and over: a session written (and old ones pushed
/// out) per request, on the server's other write connection.
async fn keep_joining(base: String, invite: String, stop: Arc<AtomicBool>) -> Vec<u16> {
    let c = client();
    let mut statuses = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        if let Ok(r) = c.get(format!("{base}{invite}")).send().await {
            statuses.push(r.status().as_u16());
        }
    }
    statuses
}

/// The labeler being disabled asks for work in a loop until `stop`, then once more; each
/// request with when it was sent.
async fn hammer(s: Session, stop: Arc<AtomicBool>) -> Vec<(Instant, u16)> {
    let mut out = Vec::new();
    loop {
        let last = stop.load(Ordering::Relaxed);
        let sent = Instant::now();
        let st = s
            .post("/label/queue", json!({}))
            .await
            .map_or(0, |(st, _)| st);
        out.push((sent, st));
        if last {
            return out;
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_labeler_disabled_under_load_is_out_every_time() {
    let t0 = Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let server = start(&data, &[]);
    let b = server.base.clone();

    // The load: two labelers answering and undoing (every pair wants two labels, so both get
    // work), one following an invite link; all through the rounds.
    let stop = Arc::new(AtomicBool::new(false));
    let mut writers = Vec::new();
    for name in ["ann", "bob"] {
        let s = Session::join(&b, &new_labeler(&b, name).await).await;
        writers.push(tokio::spawn(answer_and_undo(s, stop.clone())));
    }
    let joiner = tokio::spawn(keep_joining(
        b.clone(),
        new_labeler(&b, "cyd").await,
        stop.clone(),
    ));

    let mut problems = Vec::new();
    let mut cli_rounds = 0;
    for round in 0..ROUNDS {
        let name = format!("target-{round}");
        let target = Session::join(&b, &new_labeler(&b, &name).await).await;
        // In, and working, before the disable.
        let first = target
            .post("/label/queue", json!({}))
            .await
            .map(|(st, _)| st);
        if first != Some(200) {
            problems.push(format!(
                "round {round}: {name}'s first request got {first:?}"
            ));
        }
        let stop_target = Arc::new(AtomicBool::new(false));
        let requests = tokio::spawn(hammer(target, stop_target.clone()));
        tokio::time::sleep(Duration::from_millis(50)).await;

        // Even rounds from the command line (another process, as `pairlab labeler disable`
        // beside a running server), odd rounds through the API.
        let how = if round % 2 == 0 { "cli" } else { "api" };
        let failed = if how == "cli" {
            cli_rounds += 1;
            let args = [
                "labeler",
                "disable",
                "--data",
                data.to_str().unwrap(),
                &name,
            ]
            .map(String::from);
            let o = tokio::task::spawn_blocking(move || {
                let args: Vec<&str> = args.iter().map(String::as_str).collect();
                pairlab(&args)
            })
            .await
            .unwrap();
            (!o.status.success())
                .then(|| format!("{} {}", o.status, String::from_utf8_lossy(&o.stderr).trim()))
        } else {
            let (s, v) = api_post(&b, "/api/v1/labelers/disable", json!({"name": name})).await;
            (s != 200).then(|| format!("{s} {v}"))
        };
        let returned = Instant::now();
        tokio::time::sleep(Duration::from_millis(40)).await;
        stop_target.store(true, Ordering::Relaxed);
        let requests = requests.await.unwrap();

        if let Some(f) = failed {
            problems.push(format!(
                "round {round}: `labeler disable` ({how}) failed: {f}"
            ));
        }
        let after: Vec<u16> = requests
            .iter()
            .filter(|(at, _)| *at > returned)
            .map(|(_, st)| *st)
            .collect();
        assert!(!after.is_empty(), "the last request is sent after the stop");
        let let_in = after.iter().filter(|&&st| st != 401).count();
        if let_in > 0 {
            problems.push(format!(
                "round {round} ({how}): {let_in} of {name}'s {} requests after the command returned were not refused (401): {:?}",
                after.len(),
                after.iter().filter(|&&st| st != 401).take(5).collect::<Vec<_>>()
            ));
        }
        let server_errors: Vec<u16> = requests
            .iter()
            .map(|&(_, st)| st)
            .filter(|&st| st >= 500 || st == 0)
            .collect();
        if !server_errors.is_empty() {
            problems.push(format!(
                "round {round} ({how}): {name} got server errors or no answer: {server_errors:?}"
            ));
        }
    }
    stop.store(true, Ordering::Relaxed);
    let mut load = Vec::new();
    for w in writers {
        load.extend(w.await.unwrap());
    }
    let joins = joiner.await.unwrap();
    let label_writes = load.iter().filter(|&&st| st == 200).count();
    let errors: Vec<&u16> = load.iter().chain(&joins).filter(|&&st| st >= 500).collect();
    if !errors.is_empty() {
        problems.push(format!(
            "the other labelers got {} server errors (contention is never a 500): {:?}",
            errors.len(),
            errors.iter().take(10).collect::<Vec<_>>()
        ));
    }

    // The database says the same: every target is disabled.
    let (_, labelers) = api_get(&b, "/api/v1/labelers").await;
    let enabled: Vec<&str> = labelers
        .as_array()
        .unwrap()
        .iter()
        .filter(|l| l["name"].as_str().unwrap().starts_with("target-") && l["disabled"] != true)
        .map(|l| l["name"].as_str().unwrap())
        .collect();
    if !enabled.is_empty() {
        problems.push(format!("still enabled after their disable: {enabled:?}"));
    }
    assert!(
        problems.is_empty(),
        "{} problem(s) in {ROUNDS} rounds ({cli_rounds} from the CLI):\n{}",
        problems.len(),
        problems.join("\n")
    );
    // The load was real: labels written and sessions opened all along.
    assert!(
        label_writes > 10 * ROUNDS && joins.len() > ROUNDS,
        "too little load: {label_writes} label requests, {} joins",
        joins.len()
    );
    eprintln!(
        "{ROUNDS} disables under load ({label_writes} label requests, {} joins) in {:.1} s",
        joins.len(),
        t0.elapsed().as_secs_f64()
    );
}
