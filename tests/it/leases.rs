//! Jobs held by leases (#30 item 3), with the real binary: a worker killed with SIGKILL in the
//! middle of a DPO job loses the job when its lease expires, and another worker process
//! claims it again and resumes from the last epoch's saved state, which its log reports. Each
//! test runs on SQLite and again on PostgreSQL (`tests/it/pg.rs`).

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::common::*;
use crate::jobs::{launch, small_base};
use crate::pg;

/// A `pairlab worker` process, killed when dropped (a failed test leaves none behind).
struct Worker(Child);

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A `pairlab worker` process on `data` with one slot and a 3 s lease (and `extra` flags).
fn worker(data: &std::path::Path, extra: &[&str]) -> Worker {
    Worker(
        Command::new(env!("CARGO_BIN_EXE_pairlab"))
            .args(["worker", "--slots", "1", "--data"])
            .arg(data)
            .args(extra)
            .env("PAIRLAB_JOB_LEASE_SECS", "3")
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap(),
    )
}

fn lines(v: &Value) -> Vec<String> {
    v["logs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["line"].as_str().unwrap().to_string())
        .collect()
}

#[tokio::test(flavor = "multi_thread")]
async fn a_dpo_job_whose_worker_is_killed_resumes_on_another_from_its_last_epoch() {
    killed_and_resumed(None).await;
}

#[tokio::test(flavor = "multi_thread")]
async fn a_dpo_job_whose_worker_is_killed_resumes_on_another_from_its_last_epoch_on_postgres() {
    let Some(pg) = pg::server() else { return };
    killed_and_resumed(Some(&pg.database("leases").await)).await;
}

async fn killed_and_resumed(database: Option<&str>) {
    let dir = tempfile::tempdir().unwrap();
    let data = project_on(dir.path(), database);
    let db = database_flags(database);
    let base = small_base(dir.path());
    let server = start(&data, &[&["--workers", "0"], &db[..]].concat());
    let b = server.base.clone();
    let id = launch(
        &b,
        "train_dpo",
        json!({"base": base, "labels": "synthetic", "epochs": 40, "eval_episodes": 16,
            "final_eval_episodes": 2, "lr": 1e-4}),
    )
    .await;

    // Worker A takes it; it is killed (with its job's process, as when its host dies) once a
    // few epochs are done.
    let a = worker(&data, &db);
    let t0 = Instant::now();
    let v = loop {
        let (_, v) = api_get(&b, &format!("/api/v1/jobs/{id}")).await;
        if lines(&v).iter().any(|l| l.starts_with("epoch 3:")) {
            break v;
        }
        assert!(
            ["queued", "running"].contains(&v["job"]["state"].as_str().unwrap()),
            "{v}"
        );
        assert!(t0.elapsed() < Duration::from_secs(240), "{v}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(v["job"]["attempt"], 1, "{v}");
    let first_worker = v["job"]["worker"].as_str().unwrap().to_string();
    let children = job_processes(&data, id);
    assert_eq!(children.len(), 1, "one process runs the job");
    drop(a);
    for pid in children {
        // SAFETY: kill(2) with plain integers.
        unsafe { libc::kill(pid, libc::SIGKILL) };
    }

    // No pid check ends it: it stays running, held by nobody, until the lease expires and
    // worker B claims it with attempt 2.
    let (_, v) = api_get(&b, &format!("/api/v1/jobs/{id}")).await;
    assert_eq!(v["job"]["state"], "running", "{v}");
    // Worker B runs only DPO and rendering; an unknown kind is refused by name.
    let o = Command::new(env!("CARGO_BIN_EXE_pairlab"))
        .args(["worker", "--kinds", "render,paint", "--data"])
        .arg(&data)
        .args(&db)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("no job kind \"paint\""), "{e}");
    let bw = worker(&data, &[&["--kinds", "dpo,render"], &db[..]].concat());
    let v = wait_job(&b, id, 300).await;
    drop(bw);
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    assert_eq!(v["job"]["attempt"], 2, "{v}");
    assert_ne!(v["job"]["worker"].as_str().unwrap(), first_worker);
    let log = lines(&v);
    let claimed = log
        .iter()
        .position(|l| {
            l.starts_with("attempt 2 of 3, by ") && l.contains("lease of attempt 1 expired")
        })
        .unwrap_or_else(|| panic!("{log:#?}"));
    let resumed = log
        .iter()
        .find_map(|l| {
            l.strip_prefix("attempt 2 of 3: resuming after epoch ")
                .and_then(|r| r.split_once(" of 40"))
                .and_then(|(k, _)| k.parse::<usize>().ok())
        })
        .unwrap_or_else(|| panic!("no resume line: {log:#?}"));
    assert!(resumed >= 3, "resumed after epoch {resumed}");
    // Attempt 2 ran only the epochs after the saved one, each once.
    let after: Vec<usize> = log[claimed..]
        .iter()
        .filter_map(|l| l.strip_prefix("epoch ")?.split_once(':')?.0.parse().ok())
        .collect();
    assert_eq!(after, ((resumed + 1)..=40).collect::<Vec<_>>(), "{log:#?}");
    // The curve has each epoch once, 0 to 40, across both attempts.
    let xs: Vec<f64> = v["job"]["metrics"]["series"]["train_loss"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p[0].as_f64().unwrap())
        .collect();
    assert_eq!(xs, (0..=40).map(f64::from).collect::<Vec<_>>());
    // Each artifact once: the preferences both attempts wrote, and the checkpoint.
    let (_, arts) = api_get(&b, "/api/v1/artifacts").await;
    let mut mine: Vec<(String, String)> = arts
        .as_array()
        .unwrap()
        .iter()
        .filter(|a| a["job_id"] == id)
        .map(|a| {
            (
                a["kind"].as_str().unwrap().to_string(),
                a["path"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    mine.sort();
    let kinds: Vec<&str> = mine.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(kinds, ["checkpoint", "preferences"], "{arts}");
    assert!(
        std::path::Path::new(&mine[0].1)
            .join("model.safetensors")
            .exists()
    );
}

/// Sends `sig` to each of `pids`.
fn signal(pids: &[i32], sig: libc::c_int) {
    for &pid in pids {
        // SAFETY: kill(2) with plain integers.
        unsafe { libc::kill(pid, sig) };
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn a_worker_cut_off_past_its_lease_comes_back_fenced_out_and_writes_nothing() {
    fenced_out(None).await;
}

#[tokio::test(flavor = "multi_thread")]
async fn a_worker_cut_off_past_its_lease_comes_back_fenced_out_on_postgres() {
    let Some(pg) = pg::server() else { return };
    fenced_out(Some(&pg.database("fenced").await)).await;
}

async fn fenced_out(database: Option<&str>) {
    let dir = tempfile::tempdir().unwrap();
    let data = project_on(dir.path(), database);
    let db = database_flags(database);
    let base = small_base(dir.path());
    let server = start(&data, &[&["--workers", "0"], &db[..]].concat());
    let b = server.base.clone();
    let id = launch(
        &b,
        "train_dpo",
        json!({"base": base, "labels": "synthetic", "epochs": 40, "eval_episodes": 16,
            "final_eval_episodes": 2, "lr": 1e-4}),
    )
    .await;
    let a = worker(&data, &db);
    let t0 = Instant::now();
    loop {
        let (_, v) = api_get(&b, &format!("/api/v1/jobs/{id}")).await;
        if lines(&v).iter().any(|l| l.starts_with("epoch 2:")) {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(240), "{v}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // Worker A and its job's process stop (a host cut off), past the lease: B claims the job.
    let child = job_processes(&data, id);
    assert_eq!(child.len(), 1);
    let frozen = [vec![a.0.id() as i32], child.clone()].concat();
    signal(&frozen, libc::SIGSTOP);
    let bw = worker(&data, &db);
    let t0 = Instant::now();
    loop {
        let (_, v) = api_get(&b, &format!("/api/v1/jobs/{id}")).await;
        if v["job"]["attempt"] == 2 {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "{v}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // A comes back: its next write finds another attempt holding the job, and its job process
    // stops without writing (no log line, no state, no end).
    signal(&frozen, libc::SIGCONT);
    let v = wait_job(&b, id, 300).await;
    drop(bw);
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    assert_eq!(v["job"]["attempt"], 2, "{v}");
    let log = lines(&v);
    let claimed = log
        .iter()
        .position(|l| l.starts_with("attempt 2 of 3, by "))
        .unwrap_or_else(|| panic!("{log:#?}"));
    let epochs: Vec<usize> = log[claimed..]
        .iter()
        .filter_map(|l| l.strip_prefix("epoch ")?.split_once(':')?.0.parse().ok())
        .collect();
    let first = epochs[0];
    assert_eq!(
        epochs,
        (first..=40).collect::<Vec<_>>(),
        "only attempt 2 wrote after its claim: {log:#?}"
    );
    let xs: Vec<f64> = v["job"]["metrics"]["series"]["train_loss"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p[0].as_f64().unwrap())
        .collect();
    assert_eq!(xs, (0..=40).map(f64::from).collect::<Vec<_>>());
    // A's job process ended by itself, and A goes on as a worker.
    let t0 = Instant::now();
    while child.iter().any(|p| {
        std::path::Path::new(&format!("/proc/{p}/cmdline")).exists()
            && std::fs::read(format!("/proc/{p}/stat"))
                .is_ok_and(|s| !String::from_utf8_lossy(&s).contains(") Z "))
    }) {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "A's job process still runs"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    drop(a);
}
