//! Jobs, their logs, artifacts and evaluations.
//!
//! The evaluation record and the paired statistics of the results table come from
//! [`crate::data::evaluation`], a leaf module below the store: the store never imports `learn`
//! (which runs the evaluations), `jobs` or `web`.

use serde::Serialize;
use serde_json::Value;
use sqlx::{Row, SqlitePool};

use super::{StoreError, now_ms};
use crate::data::evaluation::{EvalSummary, Paired, paired_returns};

#[derive(Clone, Debug, Serialize)]
pub struct JobRow {
    pub id: i64,
    pub kind: String,
    pub params: Value,
    pub state: String,
    pub progress: f64,
    pub stage: Option<String>,
    pub eta_s: Option<f64>,
    pub metrics: Option<Value>,
    pub error: Option<String>,
    pub cancel_requested: bool,
    pub worker: Option<String>,
    pub created_at: i64,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
}

const JOB_COLS: &str = "id, kind, params_json, state, progress, stage, eta_s, metrics_json, error, \
    cancel_requested, worker, created_at, started_at, finished_at";

fn job_row(r: &sqlx::sqlite::SqliteRow) -> JobRow {
    let json = |s: Option<String>| s.and_then(|s| serde_json::from_str(&s).ok());
    JobRow {
        id: r.get(0),
        kind: r.get(1),
        params: json(r.get(2)).unwrap_or(Value::Null),
        state: r.get(3),
        progress: r.get(4),
        stage: r.get(5),
        eta_s: r.get(6),
        metrics: json(r.get(7)),
        error: r.get(8),
        cancel_requested: r.get(9),
        worker: r.get(10),
        created_at: r.get(11),
        started_at: r.get(12),
        finished_at: r.get(13),
    }
}

pub async fn create(pool: &SqlitePool, kind: &str, params: &Value) -> Result<i64, StoreError> {
    Ok(sqlx::query_scalar(
        "INSERT INTO jobs (kind, params_json, state, created_at) VALUES (?1, ?2, 'queued', ?3) \
         RETURNING id",
    )
    .bind(kind)
    .bind(params.to_string())
    .bind(now_ms())
    .fetch_one(pool)
    .await?)
}

pub async fn get(pool: &SqlitePool, id: i64) -> Result<Option<JobRow>, StoreError> {
    let q = format!("SELECT {JOB_COLS} FROM jobs WHERE id = ?1");
    Ok(sqlx::query(&q)
        .bind(id)
        .fetch_optional(pool)
        .await?
        .map(|r| job_row(&r)))
}

pub async fn list(pool: &SqlitePool, limit: i64) -> Result<Vec<JobRow>, StoreError> {
    let q = format!("SELECT {JOB_COLS} FROM jobs ORDER BY id DESC LIMIT ?1");
    Ok(sqlx::query(&q)
        .bind(limit)
        .fetch_all(pool)
        .await?
        .iter()
        .map(job_row)
        .collect())
}

/// Claims the oldest queued job for `worker`, atomically (one statement: two workers never
/// get the same job).
pub async fn claim(pool: &SqlitePool, worker: &str) -> Result<Option<JobRow>, StoreError> {
    let now = now_ms();
    let id: Option<i64> = sqlx::query_scalar(
        "UPDATE jobs SET state = 'running', worker = ?1, started_at = ?2, heartbeat_at = ?2 \
         WHERE id = (SELECT id FROM jobs WHERE state = 'queued' ORDER BY id LIMIT 1) \
         AND state = 'queued' RETURNING id",
    )
    .bind(worker)
    .bind(now)
    .fetch_optional(pool)
    .await?;
    match id {
        Some(id) => get(pool, id).await,
        None => Ok(None),
    }
}

/// Progress of a running job; answers whether a cancel was requested.
pub async fn heartbeat(
    pool: &SqlitePool,
    id: i64,
    progress: f64,
    stage: &str,
    eta_s: Option<f64>,
    metrics: &Value,
) -> Result<bool, StoreError> {
    let cancel: Option<bool> = sqlx::query_scalar(
        "UPDATE jobs SET progress = ?2, stage = ?3, eta_s = ?4, metrics_json = ?5, \
         heartbeat_at = ?6 WHERE id = ?1 AND state = 'running' RETURNING cancel_requested",
    )
    .bind(id)
    .bind(progress)
    .bind(stage)
    .bind(eta_s)
    .bind(metrics.to_string())
    .bind(now_ms())
    .fetch_optional(pool)
    .await?;
    // A job no longer running (marked failed by a recovery sweep) stops too.
    Ok(cancel.unwrap_or(true))
}

/// A running job's worker is alive.
pub async fn beat(pool: &SqlitePool, id: i64) -> Result<(), StoreError> {
    sqlx::query("UPDATE jobs SET heartbeat_at = ?1 WHERE id = ?2 AND state = 'running'")
        .bind(now_ms())
        .bind(id)
        .execute(pool)
        .await?;
    Ok(())
}

pub async fn log(pool: &SqlitePool, id: i64, line: &str) -> Result<(), StoreError> {
    sqlx::query("INSERT INTO job_logs (job_id, at, line) VALUES (?1, ?2, ?3)")
        .bind(id)
        .bind(now_ms())
        .bind(line)
        .execute(pool)
        .await?;
    Ok(())
}

#[derive(Clone, Debug, Serialize)]
pub struct LogLine {
    pub id: i64,
    pub at: i64,
    pub line: String,
}

pub async fn logs(pool: &SqlitePool, id: i64, after: i64) -> Result<Vec<LogLine>, StoreError> {
    Ok(sqlx::query(
        "SELECT id, at, line FROM job_logs WHERE job_id = ?1 AND id > ?2 ORDER BY id LIMIT 1000",
    )
    .bind(id)
    .bind(after)
    .fetch_all(pool)
    .await?
    .iter()
    .map(|r| LogLine {
        id: r.get(0),
        at: r.get(1),
        line: r.get(2),
    })
    .collect())
}

/// The final state of a job run by this worker.
pub async fn finish(
    pool: &SqlitePool,
    id: i64,
    state: &str,
    error: Option<&str>,
    metrics: &Value,
) -> Result<(), StoreError> {
    sqlx::query(
        "UPDATE jobs SET state = ?2, error = ?3, metrics_json = ?4, finished_at = ?5, \
         progress = CASE WHEN ?2 = 'succeeded' THEN 1.0 ELSE progress END \
         WHERE id = ?1 AND state = 'running'",
    )
    .bind(id)
    .bind(state)
    .bind(error)
    .bind(metrics.to_string())
    .bind(now_ms())
    .execute(pool)
    .await?;
    Ok(())
}

/// Cancels a queued job at once; asks a running one to stop. Returns the state after.
pub async fn cancel(pool: &SqlitePool, id: i64) -> Result<Option<String>, StoreError> {
    let now = now_ms();
    let mut tx = pool.begin_with("BEGIN IMMEDIATE").await?;
    let state: Option<String> = sqlx::query_scalar("SELECT state FROM jobs WHERE id = ?1")
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?;
    match state.as_deref() {
        Some("queued") => {
            sqlx::query(
                "UPDATE jobs SET state = 'cancelled', finished_at = ?2, error = 'cancelled before it started' WHERE id = ?1",
            )
            .bind(id)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        Some("running") => {
            sqlx::query("UPDATE jobs SET cancel_requested = 1 WHERE id = ?1")
                .bind(id)
                .execute(&mut *tx)
                .await?;
        }
        _ => {}
    }
    tx.commit().await?;
    Ok(get(pool, id).await?.map(|j| j.state))
}

/// Running jobs whose worker is gone: on this host, its process no longer exists; elsewhere,
/// no heartbeat for `stale_ms`. They become failed, with the reason; never left "running".
pub async fn fail_orphans(
    pool: &SqlitePool,
    host: &str,
    stale_ms: i64,
) -> Result<Vec<i64>, StoreError> {
    let now = now_ms();
    let rows = sqlx::query("SELECT id, worker, heartbeat_at FROM jobs WHERE state = 'running'")
        .fetch_all(pool)
        .await?;
    let mut failed = Vec::new();
    for r in rows {
        let (id, worker, beat): (i64, Option<String>, Option<i64>) = (r.get(0), r.get(1), r.get(2));
        let gone = match worker.as_deref().and_then(|w| {
            w.split(':')
                .collect::<Vec<_>>()
                .get(..2)
                .map(|v| (v[0].to_string(), v[1].to_string()))
        }) {
            Some((h, pid)) if h == host => !std::path::Path::new(&format!("/proc/{pid}")).exists(),
            _ => now - beat.unwrap_or(0) > stale_ms,
        };
        if gone {
            let n = sqlx::query(
                "UPDATE jobs SET state = 'failed', finished_at = ?2, error = ?3 \
                 WHERE id = ?1 AND state = 'running'",
            )
            .bind(id)
            .bind(now)
            .bind(format!(
                "interrupted: its worker ({}) stopped before the job finished; launch it again",
                worker.unwrap_or_default()
            ))
            .execute(pool)
            .await?
            .rows_affected();
            if n > 0 {
                failed.push(id);
            }
        }
    }
    Ok(failed)
}

#[derive(Clone, Debug, Serialize)]
pub struct Artifact {
    pub id: i64,
    pub job_id: Option<i64>,
    pub kind: String,
    pub path: String,
    pub env_id: Option<String>,
    pub description: String,
    pub created_at: i64,
}

pub async fn add_artifact(
    pool: &SqlitePool,
    job: Option<i64>,
    kind: &str,
    path: &str,
    env_id: Option<&str>,
    description: &str,
) -> Result<i64, StoreError> {
    Ok(sqlx::query_scalar(
        "INSERT INTO artifacts (job_id, kind, path, env_id, description, created_at) \
         VALUES (?1, ?2, ?3, ?4, ?5, ?6) RETURNING id",
    )
    .bind(job)
    .bind(kind)
    .bind(path)
    .bind(env_id)
    .bind(description)
    .bind(now_ms())
    .fetch_one(pool)
    .await?)
}

fn artifact_row(r: &sqlx::sqlite::SqliteRow) -> Artifact {
    Artifact {
        id: r.get(0),
        job_id: r.get(1),
        kind: r.get(2),
        path: r.get(3),
        env_id: r.get(4),
        description: r.get(5),
        created_at: r.get(6),
    }
}

pub async fn artifacts(pool: &SqlitePool) -> Result<Vec<Artifact>, StoreError> {
    Ok(sqlx::query(
        "SELECT id, job_id, kind, path, env_id, description, created_at FROM artifacts \
         ORDER BY id DESC",
    )
    .fetch_all(pool)
    .await?
    .iter()
    .map(artifact_row)
    .collect())
}

pub async fn artifact(pool: &SqlitePool, id: i64) -> Result<Option<Artifact>, StoreError> {
    Ok(sqlx::query(
        "SELECT id, job_id, kind, path, env_id, description, created_at FROM artifacts \
         WHERE id = ?1",
    )
    .bind(id)
    .fetch_optional(pool)
    .await?
    .map(|r| artifact_row(&r)))
}

pub async fn add_evaluation(
    pool: &SqlitePool,
    job: Option<i64>,
    name: &str,
    base: Option<&str>,
    e: &EvalSummary,
) -> Result<i64, StoreError> {
    Ok(sqlx::query_scalar(
        "INSERT INTO evaluations (job_id, checkpoint, name, base_checkpoint, env_id, episodes, \
         seed, deterministic, mean_return, std_return, ci95, mean_length, created_at, returns) \
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14) RETURNING id",
    )
    .bind(job)
    .bind(&e.checkpoint)
    .bind(name)
    .bind(base)
    .bind(&e.env_id)
    .bind(e.episodes as i64)
    .bind(e.seed as i64)
    .bind(e.deterministic)
    .bind(e.mean_return)
    .bind(e.std_return)
    .bind(e.ci95)
    .bind(e.mean_length)
    .bind(now_ms())
    .bind(
        (!e.returns.is_empty())
            .then(|| serde_json::to_string(&e.returns).ok())
            .flatten(),
    )
    .fetch_one(pool)
    .await?)
}

/// One row of the results table: an evaluation and its change against its base's evaluation
/// (same episodes, seed and mode), when there is one.
#[derive(Clone, Debug, Serialize)]
pub struct ResultRow {
    pub id: i64,
    pub job_id: Option<i64>,
    pub name: String,
    pub checkpoint: String,
    pub env_id: String,
    pub episodes: i64,
    pub seed: i64,
    pub deterministic: bool,
    pub mean_return: f64,
    pub std_return: f64,
    pub ci95: f64,
    pub mean_length: f64,
    pub base_checkpoint: Option<String>,
    pub base_mean_return: Option<f64>,
    pub base_ci95: Option<f64>,
    pub change: Option<f64>,
    /// This evaluation minus its base's, seed by seed (where both kept their returns): the
    /// comparison that can see an effect smaller than either CI.
    pub paired: Option<Paired>,
    pub created_at: i64,
}

pub async fn results(pool: &SqlitePool) -> Result<Vec<ResultRow>, StoreError> {
    Ok(sqlx::query(
        "SELECT e.id, e.job_id, e.name, e.checkpoint, e.env_id, e.episodes, e.seed, \
         e.deterministic, e.mean_return, e.std_return, e.ci95, e.mean_length, \
         e.base_checkpoint, b.mean_return, b.ci95, e.created_at, e.returns, b.returns \
         FROM evaluations e LEFT JOIN evaluations b ON b.id = (SELECT id FROM evaluations x \
           WHERE x.checkpoint = e.base_checkpoint AND x.episodes = e.episodes \
           AND x.seed = e.seed AND x.deterministic = e.deterministic ORDER BY x.id DESC LIMIT 1) \
         ORDER BY e.id",
    )
    .fetch_all(pool)
    .await?
    .iter()
    .map(|r| {
        let mean: f64 = r.get(8);
        let base: Option<f64> = r.get(13);
        let returns = |i: usize| {
            r.get::<Option<String>, _>(i)
                .and_then(|s| serde_json::from_str::<Vec<f64>>(&s).ok())
        };
        let paired = match (returns(16), returns(17), base) {
            (Some(a), Some(b), Some(bm)) => paired_returns(&a, &b, bm).ok(),
            _ => None,
        };
        ResultRow {
            id: r.get(0),
            job_id: r.get(1),
            name: r.get(2),
            checkpoint: r.get(3),
            env_id: r.get(4),
            episodes: r.get(5),
            seed: r.get(6),
            deterministic: r.get(7),
            mean_return: mean,
            std_return: r.get(9),
            ci95: r.get(10),
            mean_length: r.get(11),
            base_checkpoint: r.get(12),
            base_mean_return: base,
            base_ci95: r.get(14),
            change: base.map(|b| mean - b),
            paired,
            created_at: r.get(15),
        }
    })
    .collect())
}

/// Queues a `render_pairs` job when fewer than `low` pairs are ready for labelers, some wait
/// for videos, and no render job is queued or running. Returns the job queued.
pub async fn render_ahead(
    pool: &SqlitePool,
    low: i64,
    batch: i64,
) -> Result<Option<i64>, StoreError> {
    let mut tx = pool.begin_with("BEGIN IMMEDIATE").await?;
    let (ready, waiting, busy): (i64, i64, i64) = {
        let r = sqlx::query(
            "SELECT (SELECT COUNT(*) FROM pairs WHERE ready = 1 AND taken < wanted), \
             (SELECT COUNT(*) FROM pairs WHERE ready = 0 AND wanted > 0), \
             (SELECT COUNT(*) FROM jobs WHERE kind = 'render_pairs' AND state IN ('queued', 'running'))",
        )
        .fetch_one(&mut *tx)
        .await?;
        (r.get(0), r.get(1), r.get(2))
    };
    let mut queued = None;
    if ready < low && waiting > 0 && busy == 0 {
        queued = Some(
            sqlx::query_scalar(
                "INSERT INTO jobs (kind, params_json, state, created_at) \
                 VALUES ('render_pairs', ?1, 'queued', ?2) RETURNING id",
            )
            .bind(serde_json::json!({"pairs": batch}).to_string())
            .bind(now_ms())
            .fetch_one(&mut *tx)
            .await?,
        );
    }
    tx.commit().await?;
    Ok(queued)
}
