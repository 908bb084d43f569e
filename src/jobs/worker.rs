//! The worker pool: `n` loops that claim queued jobs and run each in a supervised child
//! process (or, with `--jobs-in-process`, on a blocking thread), in the server (`pairlab serve
//! --workers N`) or as separate processes (`pairlab worker`) against the same database. Every few seconds a sweep marks running jobs whose worker is gone as failed.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use serde_json::json;

use super::limits::Machine;
use super::{Ctx, JobEnd, JobSpec, run};
use crate::data::objects::Objects;
use crate::store::jobs::{self as db, JobState};
use crate::store::{Store, now_ms};

/// This machine's name, for worker ids (`host:pid:start:n`).
pub fn host() -> String {
    std::fs::read_to_string("/etc/hostname")
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty() && !s.contains(':'))
        .unwrap_or_else(|| "localhost".into())
}

/// Heartbeats older than this (from a worker on another host) mean the worker is gone.
const STALE_MS: i64 = 60_000;

/// Marks the jobs of workers that are gone as failed (logged), once.
pub async fn sweep(store: &Store) {
    match db::fail_orphans(&store.write, &host(), STALE_MS).await {
        Ok(ids) => {
            for id in ids {
                tracing::warn!(
                    job = id,
                    "job interrupted (its worker stopped); marked failed"
                );
                let _ = db::log(
                    &store.write,
                    id,
                    "interrupted: its worker stopped; marked failed",
                )
                .await;
            }
        }
        Err(e) => tracing::warn!("orphan sweep: {e}"),
    }
}

/// Ready pairs below which the server renders more (a `render_pairs` job of [`RENDER_BATCH`]).
pub const RENDER_LOW_WATER: i64 = 10;
pub const RENDER_BATCH: i64 = 20;

/// Where a claimed job runs.
#[derive(Clone, Debug)]
pub enum Runner {
    /// On a blocking thread of this process (an abort or OOM kill in the job takes the
    /// process with it).
    InProcess,
    /// In a child process, `exe worker --data DATA --database DATABASE --job ID`, supervised:
    /// a job that aborts, panics or is killed (the OOM killer, a signal) fails with the reason
    /// and this process goes on serving.
    Child {
        exe: std::path::PathBuf,
        data: std::path::PathBuf,
        database: String,
    },
}

impl Runner {
    /// Child processes of this very binary.
    pub fn child(data: &std::path::Path, database: &str) -> std::io::Result<Runner> {
        Ok(Runner::Child {
            exe: std::env::current_exe()?,
            data: data.to_path_buf(),
            database: database.to_string(),
        })
    }
}

/// Runs `n` worker loops until the process ends (and, with at least one, keeps rendering
/// ahead of the labelers).
pub fn spawn(store: Store, objects: Objects, n: usize, runner: Runner) {
    let start = now_ms();
    let pid = std::process::id();
    {
        let store = store.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(5));
            loop {
                tick.tick().await;
                sweep(&store).await;
                if n > 0 {
                    match db::render_ahead(&store.write, RENDER_LOW_WATER, RENDER_BATCH).await {
                        Ok(Some(id)) => tracing::info!(job = id, "rendering ahead of the labelers"),
                        Ok(None) => {}
                        Err(e) => tracing::warn!("render-ahead: {e}"),
                    }
                }
            }
        });
    }
    for k in 0..n {
        let worker = format!("{}:{pid}:{start}:{k}", host());
        tokio::spawn(worker_loop(
            store.clone(),
            objects.clone(),
            worker,
            runner.clone(),
        ));
    }
}

async fn worker_loop(store: Store, objects: Objects, worker: String, runner: Runner) {
    loop {
        let job = match db::claim(&store.write, &worker).await {
            Ok(Some(j)) => j,
            Ok(None) => {
                tokio::time::sleep(Duration::from_millis(500)).await;
                continue;
            }
            Err(e) => {
                tracing::warn!("claiming a job: {e}");
                tokio::time::sleep(Duration::from_secs(2)).await;
                continue;
            }
        };
        match &runner {
            Runner::InProcess => execute(&store, &objects, job, None).await,
            Runner::Child {
                exe,
                data,
                database,
            } => supervise(&store, job.id, exe, data, database).await,
        }
    }
}

/// Runs claimed job `id` in a child process and waits for it; if the child ends without
/// finishing the job, the job fails with how the child ended.
async fn supervise(
    store: &Store,
    id: i64,
    exe: &std::path::Path,
    data: &std::path::Path,
    database: &str,
) {
    let child = tokio::process::Command::new(exe)
        .arg("worker")
        .arg("--data")
        .arg(data)
        .arg("--database")
        .arg(database)
        .arg("--job")
        .arg(id.to_string())
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .kill_on_drop(true)
        .spawn();
    let ended = match child {
        Ok(mut c) => {
            tracing::info!(job = id, pid = c.id(), "job process started");
            match c.wait().await {
                Ok(s) if s.success() => None,
                Ok(s) => Some(describe_exit(s)),
                Err(e) => Some(format!("waiting for the job's process: {e}")),
            }
        }
        Err(e) => Some(format!(
            "the job's process could not start ({}): {e}",
            exe.display()
        )),
    };
    let Some(reason) = ended else { return };
    // The child may have recorded its end before it died; only a job still running fails.
    match db::get(&store.read, id).await {
        Ok(Some(j)) if j.state == JobState::Running => {
            tracing::warn!(job = id, "{reason}");
            let _ = db::log(&store.write, id, &format!("failed: {reason}")).await;
            let metrics = j.metrics.clone().unwrap_or_else(|| json!({}));
            if let Err(e) =
                db::finish(&store.write, id, JobState::Failed, Some(&reason), &metrics).await
            {
                tracing::error!(job = id, "recording the end of the job: {e}");
            }
        }
        Ok(_) => {}
        Err(e) => tracing::error!(job = id, "reading the job after its process ended: {e}"),
    }
}

/// How a job's process ended, for the job's error.
fn describe_exit(s: std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (s.code(), s.signal()) {
        (_, Some(9)) => {
            "the job's process was killed (SIGKILL: out of memory, or killed by hand)".into()
        }
        (_, Some(6)) => {
            "the job's process aborted (SIGABRT: a failed allocation or an abort)".into()
        }
        (_, Some(11)) => "the job's process crashed (SIGSEGV)".into(),
        (_, Some(sig)) => format!("the job's process ended by signal {sig}"),
        (Some(code), None) => format!("the job's process exited with status {code}"),
        (None, None) => "the job's process ended".into(),
    }
}

/// `pairlab worker --job ID`: runs job `id`, claimed by the worker that started this
/// process, here. Ends (without touching the job) if that parent process goes away: the
/// parent's sweep, or the next server's, then marks the job failed.
pub async fn run_one(store: Store, objects: Objects, id: i64) -> Result<(), String> {
    let job = db::get(&store.read, id)
        .await
        .map_err(|e| format!("reading job {id}: {e}"))?
        .ok_or_else(|| format!("no job {id}"))?;
    if job.state != JobState::Running {
        return Err(format!(
            "job {id} is {}, not running: a job process runs a job its worker claimed",
            job.state
        ));
    }
    execute(
        &store,
        &objects,
        job,
        Some(std::os::unix::process::parent_id()),
    )
    .await;
    Ok(())
}

/// Runs a claimed job to its end with heartbeats, records how it ended. `parent`: the pid of
/// the supervising process; the process exits if it is gone.
async fn execute(store: &Store, objects: &Objects, job: db::JobRow, parent: Option<u32>) {
    let id = job.id;
    tracing::info!(job = id, kind = job.kind, "job started");
    let spec: Result<JobSpec, _> =
        serde_json::from_value(json!({"kind": job.kind, "params": job.params}));
    let spec = match spec.map_err(|e| format!("bad job: {e}")).and_then(|s| {
        // The machine may have less free now than when the job was queued.
        s.check(&Machine::read(objects.root()))
            .map(|()| s)
            .map_err(|e| format!("cannot start: {e}"))
    }) {
        Ok(s) => s,
        Err(e) => {
            let _ = db::log(&store.write, id, &format!("failed: {e}")).await;
            let _ = db::finish(&store.write, id, JobState::Failed, Some(&e), &json!({})).await;
            return;
        }
    };
    let cancel = Arc::new(AtomicBool::new(false));
    let ctx = Arc::new(Ctx::new(
        id,
        store.clone(),
        objects.clone(),
        tokio::runtime::Handle::current(),
        cancel.clone(),
    ));
    let task = {
        let ctx = ctx.clone();
        tokio::task::spawn_blocking(move || run(&ctx, &spec))
    };
    tokio::pin!(task);
    // Heartbeats while the job runs (also when it is between progress reports), and the
    // cancel flag read back.
    let mut tick = tokio::time::interval(Duration::from_secs(2));
    let result = loop {
        tokio::select! {
            r = &mut task => break r,
            _ = tick.tick() => {
                if parent.is_some_and(|p| p != std::os::unix::process::parent_id()) {
                    tracing::warn!(job = id, "the supervising process is gone; stopping");
                    std::process::exit(1);
                }
                if let Ok(Some(j)) = db::get(&store.read, id).await
                    && (j.cancel_requested || j.state != JobState::Running)
                {
                    cancel.store(true, Ordering::Relaxed);
                }
                let _ = db::beat(&store.write, id).await;
            }
        }
    };
    let metrics = ctx.metrics();
    let (state, error) = match result {
        Ok(Ok(())) => (JobState::Succeeded, None),
        Ok(Err(JobEnd::Cancelled)) => (JobState::Cancelled, Some("cancelled".to_string())),
        Ok(Err(JobEnd::Failed(e))) => (JobState::Failed, Some(e)),
        Err(e) => (JobState::Failed, Some(format!("the job panicked: {e}"))),
    };
    if let Some(e) = &error {
        let _ = db::log(&store.write, id, &format!("{state}: {e}")).await;
    }
    if let Err(e) = db::finish(&store.write, id, state, error.as_deref(), &metrics).await {
        tracing::error!(job = id, "recording the end of the job: {e}");
    }
    tracing::info!(job = id, state = state.as_str(), "job ended");
}
