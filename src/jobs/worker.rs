//! The worker pool: `n` loops that claim queued jobs and run them on blocking threads, in the
//! server (`pairlab serve --workers N`) or as separate processes (`pairlab worker`) against the
//! same database. Every few seconds a sweep marks running jobs whose worker is gone as failed.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use serde_json::json;

use super::{Ctx, JobEnd, JobSpec, run};
use crate::data::objects::Objects;
use crate::store::{Store, jobs as db, now_ms};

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

/// Runs `n` worker loops until the process ends (and, with at least one, keeps rendering
/// ahead of the labelers).
pub fn spawn(store: Store, objects: Objects, n: usize) {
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
        tokio::spawn(worker_loop(store.clone(), objects.clone(), worker));
    }
}

async fn worker_loop(store: Store, objects: Objects, worker: String) {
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
        let id = job.id;
        tracing::info!(job = id, kind = job.kind, "job started");
        let spec: Result<JobSpec, _> =
            serde_json::from_value(json!({"kind": job.kind, "params": job.params}));
        let spec = match spec {
            Ok(s) => s,
            Err(e) => {
                let _ = db::finish(
                    &store.write,
                    id,
                    "failed",
                    Some(&format!("bad job: {e}")),
                    &json!({}),
                )
                .await;
                continue;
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
                    if let Ok(Some(j)) = db::get(&store.read, id).await
                        && (j.cancel_requested || j.state != "running")
                    {
                        cancel.store(true, Ordering::Relaxed);
                    }
                    let _ = db::beat(&store.write, id).await;
                }
            }
        };
        let metrics = ctx.metrics();
        let (state, error) = match result {
            Ok(Ok(())) => ("succeeded", None),
            Ok(Err(JobEnd::Cancelled)) => ("cancelled", Some("cancelled".to_string())),
            Ok(Err(JobEnd::Failed(e))) => ("failed", Some(e)),
            Err(e) => ("failed", Some(format!("the job panicked: {e}"))),
        };
        if let Some(e) = &error {
            let _ = db::log(&store.write, id, &format!("{state}: {e}")).await;
        }
        if let Err(e) = db::finish(&store.write, id, state, error.as_deref(), &metrics).await {
            tracing::error!(job = id, "recording the end of the job: {e}");
        }
        tracing::info!(job = id, state, "job ended");
    }
}
