//! The worker pool: `n` loops that claim queued jobs and run each in a supervised child
//! process (or, with `--jobs-in-process`, on a blocking thread), in the server (`pairlab serve
//! --workers N`) or as separate processes (`pairlab worker`) against the same database.
//!
//! A claim holds its job by a lease ([`db::lease`]) that the job's heartbeats extend; a worker
//! that stops beating (killed, its host gone) loses the job when the lease expires, by the
//! database's clock alone (no pid or host checks), and the next claim takes it again with the
//! next attempt, up to the job's `max_attempts`; a kind that saves a resume state
//! (`train_dpo`, each epoch) continues from it. Every write of a job is fenced by its attempt
//! ([`db::Fence`]), so the worker that lost it changes nothing. Every few seconds a sweep ends
//! expired jobs that will not be claimed again ([`db::expire`]).
//! A supervisor ends a child that hangs: a stale heartbeat ([`HEARTBEAT_STALE`]) gets it killed
//! and the job failed; a cancel it does not follow escalates to SIGTERM, then SIGKILL
//! ([`CANCEL_GRACE`]).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use serde_json::json;

use super::limits::Machine;
use super::{Ctx, JobEnd, JobSpec, run};
use crate::data::objects::Objects;
use crate::store::jobs::{self as db, JobState};
use crate::store::{Store, now_ms};

/// This machine's name, for worker ids (`host:pid:start:n`): only a name for people; nothing
/// checks it.
pub fn host() -> String {
    std::fs::read_to_string("/etc/hostname")
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty() && !s.contains(':'))
        .unwrap_or_else(|| "localhost".into())
}

/// Ends the expired jobs that will not be claimed again (logged), once.
pub async fn sweep(store: &Store) {
    match db::expire(&store.write).await {
        Ok(ids) => {
            for id in ids {
                tracing::warn!(
                    job = id,
                    "job ended: its worker's lease expired and it will not be claimed again"
                );
            }
        }
        Err(e) => tracing::warn!("expired-job sweep: {e}"),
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
    /// In a child process, `exe worker --data DATA [--objects URL] --job ID --attempt N`
    /// with the database URL in `PAIRLAB_DATABASE`, supervised:
    /// a job that aborts, panics or is killed (the OOM killer, a signal) fails with the reason
    /// and this process goes on serving.
    Child {
        exe: std::path::PathBuf,
        data: std::path::PathBuf,
        database: String,
        /// `--objects` (absent: the data dir).
        objects: Option<String>,
    },
}

impl Runner {
    /// Child processes of this very binary.
    pub fn child(
        data: &std::path::Path,
        database: &str,
        objects: Option<String>,
    ) -> std::io::Result<Runner> {
        Ok(Runner::Child {
            exe: std::env::current_exe()?,
            data: data.to_path_buf(),
            database: database.to_string(),
            objects,
        })
    }
}

/// Parses `--kinds`: job kinds separated by commas, each by its name (`render_pairs`) or its
/// short name (the name without `train_` or `_pairs`: `render`, `generate`, `dpo`, `bc`, ...).
pub fn parse_kinds(s: &str) -> Result<Vec<&'static str>, String> {
    let short = |k: &str| {
        k.strip_prefix("train_")
            .or_else(|| k.strip_suffix("_pairs"))
            .unwrap_or(k)
            .to_string()
    };
    let mut out: Vec<&'static str> = Vec::new();
    for item in s.split(',').map(str::trim) {
        let kind = super::kinds::KINDS
            .iter()
            .find(|k| **k == item || short(k) == item)
            .ok_or_else(|| {
                format!(
                    "--kinds: no job kind {item:?} (the kinds: {})",
                    super::kinds::KINDS.join(", ")
                )
            })?;
        if !out.contains(kind) {
            out.push(kind);
        }
    }
    Ok(out)
}

/// Runs `n` worker loops until the process ends (and, with at least one, keeps rendering
/// ahead of the labelers). `kinds`: the only kinds they claim (`None`: every kind).
pub fn spawn(
    store: Store,
    objects: Objects,
    n: usize,
    runner: Runner,
    kinds: Option<Vec<&'static str>>,
) {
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
    let wake = Arc::new(tokio::sync::Notify::new());
    let listening = Arc::new(AtomicBool::new(false));
    if n > 0 {
        let (store, wake, listening) = (store.clone(), wake.clone(), listening.clone());
        tokio::spawn(async move {
            if db::listen_for_jobs(&store.write, wake).await {
                listening.store(true, Ordering::Relaxed);
                tracing::info!("idle workers wake on LISTEN {}", db::NEW_JOBS);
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
            kinds.clone(),
            Idle {
                wake: wake.clone(),
                listening: listening.clone(),
            },
        ));
    }
}

/// How an idle worker waits for the next claim: 0.5 s, or, where new jobs are announced
/// (PostgreSQL's `LISTEN`), until one is or 5 s have passed (a job whose lease expired is
/// announced by nobody).
struct Idle {
    wake: Arc<tokio::sync::Notify>,
    listening: Arc<AtomicBool>,
}

impl Idle {
    /// Waits, `announced` being the wake-up asked for before the claim that found nothing (so
    /// that a job queued in between is not missed).
    async fn wait(&self, announced: std::pin::Pin<&mut tokio::sync::futures::Notified<'_>>) {
        if self.listening.load(Ordering::Relaxed) {
            let _ = tokio::time::timeout(Duration::from_secs(5), announced).await;
        } else {
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
    }
}

async fn worker_loop(
    store: Store,
    objects: Objects,
    worker: String,
    runner: Runner,
    kinds: Option<Vec<&'static str>>,
    idle: Idle,
) {
    let lease = db::lease();
    loop {
        let announced = idle.wake.notified();
        tokio::pin!(announced);
        announced.as_mut().enable();
        let job = match db::claim_of(&store.write, &worker, lease, kinds.as_deref()).await {
            Ok(Some(j)) => j,
            Ok(None) => {
                idle.wait(announced).await;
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
                objects,
            } => {
                supervise(
                    &store,
                    &job.fence(),
                    exe,
                    data,
                    database,
                    objects.as_deref(),
                )
                .await
            }
        }
    }
}

/// A job's process whose heartbeat (it beats every 2 s while it runs, see [`execute`]) is older
/// than this is hung — stopped (SIGSTOP), or its runtime wedged — and is killed (SIGKILL); the
/// job fails with a message naming the stale heartbeat. `PAIRLAB_JOB_STALE_SECS` (seconds, in
/// the environment of the process that supervises: the server or `pairlab worker`) overrides
/// it.
pub const HEARTBEAT_STALE: Duration = Duration::from_secs(30);

/// After a cancel of a running job, the time its process has to stop by itself (it reads the
/// cancel within 2 s), then again after SIGTERM before SIGKILL: a cancelled job always ends,
/// recorded `cancelled`, within about twice this. `PAIRLAB_JOB_CANCEL_GRACE_SECS` overrides it.
pub const CANCEL_GRACE: Duration = Duration::from_secs(10);

/// How often a supervisor reads its job's row (state, cancel, heartbeat).
const WATCH_EVERY: Duration = Duration::from_millis(500);

/// `var` in seconds (a positive number), else `default`.
fn env_secs(var: &str, default: Duration) -> Duration {
    std::env::var(var)
        .ok()
        .and_then(|v| v.trim().parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s > 0.0)
        .map(Duration::from_secs_f64)
        .unwrap_or(default)
}

/// Sends `sig` to the job's process `pid`. The pid is still ours: the child is reaped only by
/// the `wait` that ends the supervision, so it cannot have been reused.
fn signal(pid: u32, sig: libc::c_int) {
    // SAFETY: kill(2) takes plain integers and touches no memory of ours.
    let r = unsafe { libc::kill(pid as libc::pid_t, sig) };
    if r != 0 {
        tracing::warn!(
            pid,
            sig,
            "signalling a job's process: {}",
            std::io::Error::last_os_error()
        );
    }
}

/// Why a supervisor ended its job's process.
#[derive(Clone, Copy, Debug)]
enum Ended {
    /// Its heartbeat was `age_ms` old.
    Stale { age_ms: i64 },
    /// A cancel (or an end already recorded) that the process did not follow by itself:
    /// SIGTERM, then SIGKILL.
    Stopped,
}

/// Where a cancel's escalation is.
#[derive(Default)]
struct Escalation {
    /// When the supervisor first saw the cancel (or the recorded end).
    asked: Option<std::time::Instant>,
    /// When it sent SIGTERM.
    termed: Option<std::time::Instant>,
    /// Whether what it follows is a cancel (not an end already recorded).
    cancel: bool,
}

/// Runs the claimed job of `fence` in a child process and waits for it, watching the job's row: a stale
/// heartbeat ([`HEARTBEAT_STALE`]) kills the process and fails the job; a cancel the process
/// does not follow within [`CANCEL_GRACE`] gets SIGTERM, then SIGKILL after another grace (a
/// stopped process takes SIGKILL, not SIGTERM), and the job is recorded cancelled. If the child
/// ends without finishing the job, the job fails with how the child ended.
async fn supervise(
    store: &Store,
    fence: &db::Fence,
    exe: &std::path::Path,
    data: &std::path::Path,
    database: &str,
    objects: Option<&str>,
) {
    let stale = env_secs("PAIRLAB_JOB_STALE_SECS", HEARTBEAT_STALE);
    let grace = env_secs("PAIRLAB_JOB_CANCEL_GRACE_SECS", CANCEL_GRACE);
    let id = fence.id;
    let mut cmd = tokio::process::Command::new(exe);
    // The database URL goes in the environment, not the arguments: a PostgreSQL URL may
    // carry a password, and every user of the host can read a process's arguments.
    cmd.arg("worker")
        .arg("--data")
        .arg(data)
        .env("PAIRLAB_DATABASE", database);
    if let Some(o) = objects {
        cmd.arg("--objects").arg(o);
    }
    let child = cmd
        .arg("--job")
        .arg(id.to_string())
        .arg("--attempt")
        .arg(fence.attempt.to_string())
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .kill_on_drop(true)
        .spawn();
    let mut ended_by: Option<Ended> = None;
    let mut escalation = Escalation::default();
    let ended = match child {
        Ok(mut c) => {
            let pid = c.id().unwrap_or(0);
            tracing::info!(job = id, pid, "job process started");
            let mut watch = tokio::time::interval(WATCH_EVERY);
            watch.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            let status = loop {
                tokio::select! {
                    s = c.wait() => break s,
                    _ = watch.tick() => {
                        if pid == 0 || ended_by.is_some() {
                            continue;
                        }
                        match db::liveness(&store.read, id).await {
                            // Another attempt holds the job now: ours was fenced out, and
                            // its process ends itself at its next heartbeat.
                            Ok(Some(l)) if l.attempt != fence.attempt => {}
                            Ok(Some(l)) => {
                                ended_by =
                                    watch_once(store, id, pid, &l, stale, grace, &mut escalation)
                                        .await;
                            }
                            Ok(None) => {}
                            Err(e) => {
                                tracing::warn!(job = id, "reading the job's heartbeat: {e}")
                            }
                        }
                    }
                }
            };
            match status {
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
    let Some(exit) = ended else { return };
    let (state, reason) = match ended_by {
        Some(Ended::Stale { age_ms }) => (
            JobState::Failed,
            format!(
                "the job's heartbeat was stale: none for {:.1} s (the limit is {:.1} s), so its process was stopped or hung; it was killed (SIGKILL)",
                age_ms as f64 / 1000.0,
                stale.as_secs_f64()
            ),
        ),
        // A cancel that took SIGTERM (or then SIGKILL) to end.
        _ if escalation.cancel && escalation.termed.is_some() => {
            (JobState::Cancelled, "cancelled".to_string())
        }
        _ => (JobState::Failed, exit.clone()),
    };
    // The child may have recorded its end before it died; only a job this attempt still
    // holds ends here.
    match db::get(&store.read, id).await {
        Ok(Some(j)) if j.state == JobState::Running && j.fence() == *fence => {
            if reason == exit {
                tracing::warn!(job = id, "{reason}");
            } else {
                tracing::warn!(job = id, "{reason} ({exit})");
            }
            let line = if state == JobState::Cancelled {
                format!(
                    "cancelled: its process did not stop by itself within {:.1} s ({exit})",
                    grace.as_secs_f64()
                )
            } else {
                format!("failed: {reason}")
            };
            let _ = db::log_held(&store.write, fence, &line).await;
            let metrics = j.metrics.clone().unwrap_or_else(|| json!({}));
            if let Err(e) = db::finish(&store.write, fence, state, Some(&reason), &metrics).await {
                tracing::error!(job = id, "recording the end of the job: {e}");
            }
        }
        Ok(_) => {}
        Err(e) => tracing::error!(job = id, "reading the job after its process ended: {e}"),
    }
}

/// One look at the job's row `l` while its process `pid` runs: escalates a cancel (or an end
/// already recorded that the process does not follow), or kills a process whose heartbeat is
/// stale. Returns what it ended the process for, once it sent SIGKILL.
async fn watch_once(
    store: &Store,
    id: i64,
    pid: u32,
    l: &db::Liveness,
    stale: Duration,
    grace: Duration,
    esc: &mut Escalation,
) -> Option<Ended> {
    let stopping = l.cancel_requested || l.state != JobState::Running;
    if stopping {
        let Some(asked) = esc.asked else {
            esc.asked = Some(std::time::Instant::now());
            esc.cancel = l.cancel_requested && l.state == JobState::Running;
            return None;
        };
        match esc.termed {
            None if asked.elapsed() >= grace => {
                tracing::warn!(
                    job = id,
                    pid,
                    "the job's process did not stop within {grace:?}: SIGTERM"
                );
                let _ = db::log_held(
                    &store.write,
                    &l.fence(id),
                    &format!(
                        "its process did not stop within {:.1} s: SIGTERM",
                        grace.as_secs_f64()
                    ),
                )
                .await;
                signal(pid, libc::SIGTERM);
                esc.termed = Some(std::time::Instant::now());
                None
            }
            Some(termed) if termed.elapsed() >= grace => {
                tracing::warn!(
                    job = id,
                    pid,
                    "the job's process did not end within {grace:?} of SIGTERM: SIGKILL"
                );
                signal(pid, libc::SIGKILL);
                Some(Ended::Stopped)
            }
            _ => None,
        }
    } else {
        // The claim set the first heartbeat; the process beats every 2 s from its start.
        let age_ms = now_ms() - l.heartbeat_at.unwrap_or(0);
        if age_ms > stale.as_millis() as i64 {
            tracing::warn!(
                job = id,
                pid,
                age_ms,
                "the job's heartbeat is stale: SIGKILL"
            );
            signal(pid, libc::SIGKILL);
            Some(Ended::Stale { age_ms })
        } else {
            None
        }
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

/// `pairlab worker --job ID --attempt N`: runs attempt `attempt` of job `id`, claimed by the
/// worker that started this process, here. Ends (without touching the job) if that parent
/// process goes away: the job's lease then expires and another claim takes it again.
pub async fn run_one(store: Store, objects: Objects, id: i64, attempt: i64) -> Result<(), String> {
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
    if job.attempt != attempt {
        return Err(format!(
            "job {id} is on attempt {}, not {attempt}: another worker claimed it",
            job.attempt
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
/// the supervising process; the process exits if it is gone. Every write is fenced by the
/// claim's attempt: once another worker holds the job, this one stops and writes nothing.
async fn execute(store: &Store, objects: &Objects, job: db::JobRow, parent: Option<u32>) {
    let id = job.id;
    let fence = job.fence();
    let lease = db::lease();
    tracing::info!(job = id, kind = job.kind, "job started");
    let spec = JobSpec::from_row(&job);
    let spec = match spec.map_err(|e| format!("bad job: {e}")).and_then(|s| {
        // The machine may have less free now than when the job was queued.
        s.check(&Machine::read(objects.root()))
            .map(|()| s)
            .map_err(|e| format!("cannot start: {e}"))
    }) {
        Ok(s) => s,
        Err(e) => {
            let _ = db::log_held(&store.write, &fence, &format!("failed: {e}")).await;
            let _ = db::finish(&store.write, &fence, JobState::Failed, Some(&e), &json!({})).await;
            return;
        }
    };
    let cancel = Arc::new(AtomicBool::new(false));
    let ctx = Arc::new(Ctx::new(
        &job,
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
    let mut lost = false;
    let result = loop {
        tokio::select! {
            r = &mut task => break r,
            _ = tick.tick() => {
                if parent.is_some_and(|p| p != std::os::unix::process::parent_id()) {
                    tracing::warn!(job = id, "the supervising process is gone; stopping");
                    std::process::exit(1);
                }
                match db::beat(&store.write, &fence, lease).await {
                    Ok(db::Hold::Held { cancel: false }) => {}
                    Ok(db::Hold::Held { cancel: true }) => cancel.store(true, Ordering::Relaxed),
                    Ok(db::Hold::Lost) => {
                        if !lost {
                            tracing::warn!(job = id, attempt = fence.attempt, "this attempt lost the job (its lease expired, or it ended); stopping");
                        }
                        lost = true;
                        cancel.store(true, Ordering::Relaxed);
                    }
                    Err(e) => tracing::warn!(job = id, "job heartbeat: {e}"),
                }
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
    if lost {
        tracing::warn!(
            job = id,
            attempt = fence.attempt,
            "stopped: another attempt holds the job"
        );
        return;
    }
    if let Some(e) = &error {
        let _ = db::log_held(&store.write, &fence, &format!("{state}: {e}")).await;
    }
    match db::finish(&store.write, &fence, state, error.as_deref(), &metrics).await {
        Ok(true) => tracing::info!(job = id, state = state.as_str(), "job ended"),
        Ok(false) => tracing::warn!(
            job = id,
            attempt = fence.attempt,
            "the job's end was not recorded: this attempt no longer holds it"
        ),
        Err(e) => tracing::error!(job = id, "recording the end of the job: {e}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_are_read_by_name_or_short_name_and_an_unknown_one_is_named() {
        assert_eq!(
            parse_kinds("render, dpo,train_bc,render_pairs").unwrap(),
            vec!["render_pairs", "train_dpo", "train_bc"]
        );
        assert_eq!(parse_kinds("generate").unwrap(), vec!["generate_pairs"]);
        let e = parse_kinds("render,paint").unwrap_err();
        assert!(e.contains("\"paint\"") && e.contains("render_pairs"), "{e}");
    }
}
