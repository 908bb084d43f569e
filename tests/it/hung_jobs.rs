//! Jobs that hang are ended (the real `pairlab serve`, its real job processes): a job process
//! that is stopped (SIGSTOP) stops beating and is killed, the job failed naming its stale
//! heartbeat, and the next job runs; a cancel that the job's process does not follow escalates
//! to SIGTERM then SIGKILL and the job is recorded cancelled; an input that is not a regular
//! file (a FIFO) is refused by name when the job is queued and again when it starts.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use crate::common::*;
use crate::jobs::{launch, wait_running};
use serde_json::json;

/// [`start`], with `env` in the server's environment (the supervisor's limits).
fn start_with(data: &Path, env: &[(&str, &str)]) -> Server {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_pairlab"));
    cmd.envs(env.iter().copied());
    start_command(cmd, data, &[])
}

/// The single process of job `id` of the server on `data`.
fn the_job_process(data: &Path, id: i64) -> i32 {
    let pids = job_processes(data, id);
    assert_eq!(pids.len(), 1, "one process for job {id}: {pids:?}");
    pids[0]
}

fn kill(sig: &str, pid: i32) {
    assert!(
        Command::new("kill")
            .args([sig, &pid.to_string()])
            .status()
            .unwrap()
            .success(),
        "kill {sig} {pid}"
    );
}

/// Whether `pid` is stopped (state `T` in /proc/PID/stat) within a second.
fn stopped(pid: i32) -> bool {
    (0..20).any(|_| {
        let t = std::fs::read_to_string(format!("/proc/{pid}/stat"))
            .ok()
            .and_then(|s| {
                s.rsplit(')')
                    .next()
                    .map(|r| r.trim_start().starts_with('T'))
            })
            .unwrap_or(false);
        if !t {
            std::thread::sleep(Duration::from_millis(50));
        }
        t
    })
}

/// A long PPO job, running in its own process with progress made.
async fn long_job(b: &str) -> i64 {
    let id = launch(
        b,
        "train_ppo",
        json!({"env": "Pusher-v5", "steps": 5_000_000}),
    )
    .await;
    wait_running(b, id).await;
    id
}

fn error_of(v: &serde_json::Value) -> String {
    v["job"]["error"].as_str().unwrap_or_default().to_string()
}

/// A FIFO at `p` (mkfifo(1)): opening it for reading blocks until a writer comes.
fn fifo(p: &Path) {
    assert!(
        Command::new("mkfifo").arg(p).status().unwrap().success(),
        "mkfifo {p:?}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn a_stopped_job_process_is_killed_for_its_stale_heartbeat_and_the_next_job_runs() {
    let dir = tempfile::tempdir().unwrap();
    // 6 s: three missed beats, and room for a loaded machine to start the next job's process.
    let server = start_with(&project(dir.path()), &[("PAIRLAB_JOB_STALE_SECS", "6")]);
    let b = &server.base;
    let hung = long_job(b).await;
    let pid = the_job_process(&server.data, hung);
    kill("-STOP", pid);
    assert!(stopped(pid), "job {hung}'s process {pid} is not stopped");
    let t0 = Instant::now();
    // Queued behind it (one worker): it runs only once the stopped job is ended.
    let next = launch(
        b,
        "train_bc",
        json!({"data": template_rollouts(), "epochs": 1}),
    )
    .await;

    let v = wait_job(b, hung, 30).await;
    assert_eq!(v["job"]["state"], "failed", "{v}");
    let e = error_of(&v);
    assert!(
        e.contains("heartbeat was stale") && e.contains("limit is 6.0 s") && e.contains("SIGKILL"),
        "{e}"
    );
    // Stale past 6 s of silence, not much later (the last beat was at most 2 s before the stop).
    let took = t0.elapsed();
    assert!(took < Duration::from_secs(15), "ended after {took:?}");
    assert!(
        job_processes(&server.data, hung).is_empty(),
        "the stopped process is still there"
    );

    let v = wait_job(b, next, 120).await;
    assert_eq!(v["job"]["state"], "succeeded", "the next job: {v}");
    let (_, logs) = api_get(b, &format!("/api/v1/jobs/{hung}")).await;
    assert!(
        logs.to_string().contains("heartbeat was stale"),
        "the job's log says why: {logs}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn a_cancel_the_job_process_cannot_follow_escalates_to_sigkill() {
    let dir = tempfile::tempdir().unwrap();
    // The heartbeat limit stays at its default (far longer than this test waits): only the
    // cancel's escalation can end the stopped process here.
    let server = start_with(
        &project(dir.path()),
        &[("PAIRLAB_JOB_CANCEL_GRACE_SECS", "1")],
    );
    let b = &server.base;
    let id = long_job(b).await;
    let pid = the_job_process(&server.data, id);
    // Stopped, it can read neither the cancel flag nor SIGTERM (held until it continues);
    // SIGKILL is delivered all the same.
    kill("-STOP", pid);
    let t0 = Instant::now();
    let (s, v) = api_post(b, &format!("/api/v1/jobs/{id}/cancel"), json!({})).await;
    assert_eq!(s, 200, "{v}");
    let v = wait_job(b, id, 20).await;
    assert_eq!(v["job"]["state"], "cancelled", "{v}");
    let took = t0.elapsed();
    assert!(
        took < Duration::from_secs(10),
        "cancelled after {took:?} (two graces of 1 s and the supervisor's look every 0.5 s)"
    );
    assert!(
        job_processes(&server.data, id).is_empty(),
        "the stopped process is still there"
    );
    assert!(
        v.to_string().contains("SIGTERM"),
        "the log tells the escalation: {v}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn job_inputs_that_are_not_regular_files_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_with(&project(dir.path()), &[]);
    let b = &server.base;
    // A client that gives up: a server blocked opening a FIFO would never answer.
    let c = reqwest::Client::builder()
        .timeout(Duration::from_secs(20))
        .build()
        .unwrap();
    let queue = |kind: &str, params: serde_json::Value| {
        let req = c
            .post(format!("{b}/api/v1/jobs"))
            .bearer_auth(ADMIN)
            .json(&json!({"kind": kind, "params": params}));
        async move {
            let r = req.send().await.expect("the server answers, never blocked");
            json(r).await
        }
    };

    let pipe = dir.path().join("demos.jsonl");
    fifo(&pipe);
    let (s, v) = queue("train_bc", json!({"data": pipe, "epochs": 1})).await;
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (422, Some("bad_job")),
        "{v}"
    );
    let m = v["error"]["message"].as_str().unwrap();
    assert!(
        m.contains("demos.jsonl") && m.contains("FIFO") && m.contains("not a regular file"),
        "{m}"
    );
    // A directory where a file is read.
    let (s, v) = queue("train_bc", json!({"data": dir.path(), "epochs": 1})).await;
    assert_eq!(s, 422, "{v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("a directory, not a regular file"),
        "{v}"
    );
    // A checkpoint whose config is a FIFO (the checks themselves would read it).
    let ck = dir.path().join("ck");
    std::fs::create_dir(&ck).unwrap();
    std::fs::write(ck.join("model.safetensors"), b"weights").unwrap();
    fifo(&ck.join("config.json"));
    for (kind, key) in [("train_dpo", "base"), ("evaluate", "checkpoint")] {
        let (s, v) = queue(kind, json!({key: ck})).await;
        assert_eq!(s, 422, "{kind}: {v}");
        let m = v["error"]["message"].as_str().unwrap();
        assert!(
            m.contains("config.json") && m.contains("FIFO"),
            "{kind}: {m}"
        );
    }

    // At start too: a file queued as a regular one and made a FIFO before the job starts
    // (queued behind a long job) fails at once, by name, instead of blocking its process.
    let long = long_job(b).await;
    let demos = dir.path().join("later.jsonl");
    std::fs::copy(template_rollouts(), &demos).unwrap();
    let (s, v) = queue("train_bc", json!({"data": demos, "epochs": 1})).await;
    assert_eq!(s, 201, "{v}");
    let later = v["id"].as_i64().unwrap();
    std::fs::remove_file(&demos).unwrap();
    fifo(&demos);
    let (s, _) = api_post(b, &format!("/api/v1/jobs/{long}/cancel"), json!({})).await;
    assert_eq!(s, 200);
    let v = wait_job(b, later, 60).await;
    assert_eq!(v["job"]["state"], "failed", "{v}");
    let e = error_of(&v);
    assert!(
        e.starts_with("cannot start") && e.contains("later.jsonl") && e.contains("FIFO"),
        "{e}"
    );
    // The server and its worker go on.
    let v = wait_job(
        b,
        launch(
            b,
            "train_bc",
            json!({"data": template_rollouts(), "epochs": 1}),
        )
        .await,
        120,
    )
    .await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
}
