//! Jobs, their logs, artifacts and evaluations.
//!
//! The evaluation record and the paired statistics of the results table come from
//! [`crate::data::evaluation`], a leaf module below the store: the store never imports `learn`
//! (which runs the evaluations), `jobs` or `web`.

use serde::Serialize;
use serde_json::Value;
use sqlx::SqlitePool;

use super::{StoreError, now_ms};
use crate::data::evaluation::{EvalSummary, Paired, paired_returns};

/// Where a job is (`jobs.state`, TEXT with these spellings, in the JSON too).
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize, sqlx::Type, utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
#[sqlx(rename_all = "lowercase")]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    /// A state a job ends in (what [`finish`] records).
    pub fn is_final(self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed | JobState::Cancelled
        )
    }
}

impl std::fmt::Display for JobState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
pub struct JobRow {
    pub id: i64,
    pub kind: String,
    #[schema(value_type = Object)]
    pub params: Value,
    pub state: JobState,
    pub progress: f64,
    pub stage: Option<String>,
    pub eta_s: Option<f64>,
    #[schema(value_type = Option<Object>)]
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

/// A `jobs` row as stored: [`JobRow`] with its JSON columns still text.
#[derive(sqlx::FromRow)]
struct JobRecord {
    id: i64,
    kind: String,
    params_json: String,
    state: JobState,
    progress: f64,
    stage: Option<String>,
    eta_s: Option<f64>,
    metrics_json: Option<String>,
    error: Option<String>,
    cancel_requested: bool,
    worker: Option<String>,
    created_at: i64,
    started_at: Option<i64>,
    finished_at: Option<i64>,
}

impl From<JobRecord> for JobRow {
    /// JSON that does not parse reads as null (params) or none (metrics).
    fn from(r: JobRecord) -> JobRow {
        let json = |s: &str| serde_json::from_str::<Value>(s).ok();
        JobRow {
            id: r.id,
            kind: r.kind,
            params: json(&r.params_json).unwrap_or(Value::Null),
            state: r.state,
            progress: r.progress,
            stage: r.stage,
            eta_s: r.eta_s,
            metrics: r.metrics_json.as_deref().and_then(json),
            error: r.error,
            cancel_requested: r.cancel_requested,
            worker: r.worker,
            created_at: r.created_at,
            started_at: r.started_at,
            finished_at: r.finished_at,
        }
    }
}

pub async fn create(pool: &SqlitePool, kind: &str, params: &Value) -> Result<i64, StoreError> {
    let mut c = pool.acquire().await?;
    create_in(&mut c, kind, params).await
}

/// [`create`] inside a caller's transaction (a loop queues a job with its round's move).
pub async fn create_in(
    conn: &mut sqlx::SqliteConnection,
    kind: &str,
    params: &Value,
) -> Result<i64, StoreError> {
    Ok(sqlx::query_scalar(
        "INSERT INTO jobs (kind, params_json, state, created_at) VALUES (?1, ?2, 'queued', ?3) \
         RETURNING id",
    )
    .bind(kind)
    .bind(params.to_string())
    .bind(now_ms())
    .fetch_one(conn)
    .await?)
}

pub async fn get(pool: &SqlitePool, id: i64) -> Result<Option<JobRow>, StoreError> {
    let q = format!("SELECT {JOB_COLS} FROM jobs WHERE id = ?1");
    Ok(sqlx::query_as::<_, JobRecord>(&q)
        .bind(id)
        .fetch_optional(pool)
        .await?
        .map(JobRow::from))
}

pub async fn list(pool: &SqlitePool, limit: i64) -> Result<Vec<JobRow>, StoreError> {
    let q = format!("SELECT {JOB_COLS} FROM jobs ORDER BY id DESC LIMIT ?1");
    Ok(sqlx::query_as::<_, JobRecord>(&q)
        .bind(limit)
        .fetch_all(pool)
        .await?
        .into_iter()
        .map(JobRow::from)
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

/// What a job's supervisor watches while its process runs: the state, whether a cancel was
/// asked, and the last heartbeat (ms since the epoch; the claim counts as the first).
#[derive(Clone, Copy, Debug, sqlx::FromRow)]
pub struct Liveness {
    pub state: JobState,
    pub cancel_requested: bool,
    pub heartbeat_at: Option<i64>,
}

pub async fn liveness(pool: &SqlitePool, id: i64) -> Result<Option<Liveness>, StoreError> {
    Ok(
        sqlx::query_as("SELECT state, cancel_requested, heartbeat_at FROM jobs WHERE id = ?1")
            .bind(id)
            .fetch_optional(pool)
            .await?,
    )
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

#[derive(Clone, Debug, Serialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct LogLine {
    pub id: i64,
    pub at: i64,
    pub line: String,
}

pub async fn logs(pool: &SqlitePool, id: i64, after: i64) -> Result<Vec<LogLine>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT id, at, line FROM job_logs WHERE job_id = ?1 AND id > ?2 ORDER BY id LIMIT 1000",
    )
    .bind(id)
    .bind(after)
    .fetch_all(pool)
    .await?)
}

/// The final state of a job run by this worker (`state`: one that [`JobState::is_final`]).
pub async fn finish(
    pool: &SqlitePool,
    id: i64,
    state: JobState,
    error: Option<&str>,
    metrics: &Value,
) -> Result<(), StoreError> {
    debug_assert!(state.is_final(), "finish({id}, {state})");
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
pub async fn cancel(pool: &SqlitePool, id: i64) -> Result<Option<JobState>, StoreError> {
    let now = now_ms();
    let mut tx = pool.begin_with("BEGIN IMMEDIATE").await?;
    let state: Option<JobState> = sqlx::query_scalar("SELECT state FROM jobs WHERE id = ?1")
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?;
    match state {
        Some(JobState::Queued) => {
            sqlx::query(
                "UPDATE jobs SET state = 'cancelled', finished_at = ?2, error = 'cancelled before it started' WHERE id = ?1",
            )
            .bind(id)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        Some(JobState::Running) => {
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
    #[derive(sqlx::FromRow)]
    struct Running {
        id: i64,
        worker: Option<String>,
        heartbeat_at: Option<i64>,
    }
    let rows: Vec<Running> =
        sqlx::query_as("SELECT id, worker, heartbeat_at FROM jobs WHERE state = 'running'")
            .fetch_all(pool)
            .await?;
    let mut failed = Vec::new();
    for Running {
        id,
        worker,
        heartbeat_at: beat,
    } in rows
    {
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

#[derive(Clone, Debug, Serialize, sqlx::FromRow, utoipa::ToSchema)]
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

pub async fn artifacts(pool: &SqlitePool) -> Result<Vec<Artifact>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT id, job_id, kind, path, env_id, description, created_at FROM artifacts \
         ORDER BY id DESC",
    )
    .fetch_all(pool)
    .await?)
}

pub async fn artifact(pool: &SqlitePool, id: i64) -> Result<Option<Artifact>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT id, job_id, kind, path, env_id, description, created_at FROM artifacts \
         WHERE id = ?1",
    )
    .bind(id)
    .fetch_optional(pool)
    .await?)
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
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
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

/// An evaluation joined with its base's, as [`results`] reads it.
#[derive(sqlx::FromRow)]
struct ResultRecord {
    id: i64,
    job_id: Option<i64>,
    name: String,
    checkpoint: String,
    env_id: String,
    episodes: i64,
    seed: i64,
    deterministic: bool,
    mean_return: f64,
    std_return: f64,
    ci95: f64,
    mean_length: f64,
    base_checkpoint: Option<String>,
    base_mean_return: Option<f64>,
    base_ci95: Option<f64>,
    created_at: i64,
    /// JSON arrays of every episode's return (this evaluation's, its base's).
    returns: Option<String>,
    base_returns: Option<String>,
}

/// Every evaluation (or those of the jobs whose `project` parameter is `project`).
pub async fn results(
    pool: &SqlitePool,
    project: Option<&str>,
) -> Result<Vec<ResultRow>, StoreError> {
    let rows: Vec<ResultRecord> = sqlx::query_as(
        "SELECT e.id, e.job_id, e.name, e.checkpoint, e.env_id, e.episodes, e.seed, \
         e.deterministic, e.mean_return, e.std_return, e.ci95, e.mean_length, \
         e.base_checkpoint, b.mean_return AS base_mean_return, b.ci95 AS base_ci95, \
         e.created_at, e.returns, b.returns AS base_returns \
         FROM evaluations e LEFT JOIN evaluations b ON b.id = (SELECT id FROM evaluations x \
           WHERE x.checkpoint = e.base_checkpoint AND x.episodes = e.episodes \
           AND x.seed = e.seed AND x.deterministic = e.deterministic ORDER BY x.id DESC LIMIT 1) \
         WHERE ?1 IS NULL OR e.job_id IN \
           (SELECT id FROM jobs WHERE json_extract(params_json, '$.project') = ?1) \
         ORDER BY e.id",
    )
    .bind(project)
    .fetch_all(pool)
    .await?;
    Ok(rows
        .into_iter()
        .map(|r| {
            let returns = |s: &Option<String>| {
                s.as_deref()
                    .and_then(|s| serde_json::from_str::<Vec<f64>>(s).ok())
            };
            let paired = match (
                returns(&r.returns),
                returns(&r.base_returns),
                r.base_mean_return,
            ) {
                (Some(a), Some(b), Some(bm)) => paired_returns(&a, &b, bm).ok(),
                _ => None,
            };
            ResultRow {
                id: r.id,
                job_id: r.job_id,
                name: r.name,
                checkpoint: r.checkpoint,
                env_id: r.env_id,
                episodes: r.episodes,
                seed: r.seed,
                deterministic: r.deterministic,
                mean_return: r.mean_return,
                std_return: r.std_return,
                ci95: r.ci95,
                mean_length: r.mean_length,
                base_checkpoint: r.base_checkpoint,
                base_mean_return: r.base_mean_return,
                base_ci95: r.base_ci95,
                change: r.base_mean_return.map(|b| r.mean_return - b),
                paired,
                created_at: r.created_at,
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
    #[derive(sqlx::FromRow)]
    struct Backlog {
        ready: i64,
        waiting: i64,
        busy: i64,
    }
    let Backlog {
        ready,
        waiting,
        busy,
    } = sqlx::query_as(
        "SELECT (SELECT COUNT(*) FROM pairs WHERE ready = 1 AND taken < wanted) AS ready, \
         (SELECT COUNT(*) FROM pairs WHERE ready = 0 AND wanted > 0) AS waiting, \
         (SELECT COUNT(*) FROM jobs WHERE kind = 'render_pairs' \
          AND state IN ('queued', 'running')) AS busy",
    )
    .fetch_one(&mut *tx)
    .await?;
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

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;
    use crate::store::memory_pool;

    #[tokio::test]
    async fn a_job_goes_from_queued_through_running_to_its_end() {
        let pool = memory_pool().await;
        let id = create(&pool, "train_dpo", &json!({"beta": 0.1}))
            .await
            .unwrap();
        let job = get(&pool, id).await.unwrap().unwrap();
        assert_eq!(job.state, JobState::Queued);
        assert_eq!(job.params, json!({"beta": 0.1}));
        assert_eq!(job.metrics, None);
        let claimed = claim(&pool, "here:1:0:0").await.unwrap().unwrap();
        assert_eq!((claimed.id, claimed.state), (id, JobState::Running));
        assert_eq!(claimed.worker.as_deref(), Some("here:1:0:0"));
        assert!(claim(&pool, "here:1:0:1").await.unwrap().is_none());
        let m = json!({"summary": {"loss": 0.5}});
        assert!(
            !heartbeat(&pool, id, 0.5, "train", Some(3.0), &m)
                .await
                .unwrap()
        );
        // A cancel asks a running job to stop; the heartbeat answers it.
        assert_eq!(cancel(&pool, id).await.unwrap(), Some(JobState::Running));
        assert!(heartbeat(&pool, id, 0.6, "train", None, &m).await.unwrap());
        finish(&pool, id, JobState::Cancelled, Some("cancelled"), &m)
            .await
            .unwrap();
        let done = get(&pool, id).await.unwrap().unwrap();
        assert_eq!(done.state, JobState::Cancelled);
        assert_eq!(done.progress, 0.6, "only success sets progress to 1");
        assert_eq!(done.metrics, Some(m.clone()));
        assert!(done.finished_at.is_some() && done.cancel_requested);
        // A job no longer running ignores a second end and stops at its next heartbeat.
        finish(&pool, id, JobState::Succeeded, None, &m)
            .await
            .unwrap();
        assert_eq!(
            get(&pool, id).await.unwrap().unwrap().state,
            JobState::Cancelled
        );
        assert!(heartbeat(&pool, id, 0.7, "train", None, &m).await.unwrap());
        assert_eq!(
            serde_json::to_value(&done).unwrap()["state"],
            json!("cancelled")
        );
    }

    #[tokio::test]
    async fn a_queued_job_cancels_at_once_and_success_fills_progress() {
        let pool = memory_pool().await;
        let a = create(&pool, "render_pairs", &json!({})).await.unwrap();
        let b = create(&pool, "render_pairs", &json!({})).await.unwrap();
        assert_eq!(cancel(&pool, a).await.unwrap(), Some(JobState::Cancelled));
        assert_eq!(
            get(&pool, a).await.unwrap().unwrap().error.as_deref(),
            Some("cancelled before it started")
        );
        assert_eq!(cancel(&pool, 99).await.unwrap(), None);
        // The cancelled job is not claimed; the next one is.
        let j = claim(&pool, "w").await.unwrap().unwrap();
        assert_eq!(j.id, b);
        finish(&pool, b, JobState::Succeeded, None, &json!({}))
            .await
            .unwrap();
        let j = get(&pool, b).await.unwrap().unwrap();
        assert_eq!((j.state, j.progress), (JobState::Succeeded, 1.0));
        let listed: Vec<(i64, JobState)> = list(&pool, 10)
            .await
            .unwrap()
            .iter()
            .map(|j| (j.id, j.state))
            .collect();
        assert_eq!(
            listed,
            vec![(b, JobState::Succeeded), (a, JobState::Cancelled)]
        );
    }

    #[tokio::test]
    async fn orphans_of_gone_workers_fail_and_live_ones_stay() {
        let pool = memory_pool().await;
        let elsewhere = create(&pool, "k", &json!({})).await.unwrap();
        claim(&pool, "elsewhere:1:0:0").await.unwrap();
        let dead = create(&pool, "k", &json!({})).await.unwrap();
        claim(&pool, "here:999999999:0:0").await.unwrap();
        // A fresh heartbeat from another host is alive; a pid gone from this host is not.
        assert_eq!(
            fail_orphans(&pool, "here", 60_000).await.unwrap(),
            vec![dead]
        );
        let j = get(&pool, dead).await.unwrap().unwrap();
        assert_eq!(j.state, JobState::Failed);
        assert!(j.error.unwrap().contains("here:999999999:0:0"));
        assert_eq!(
            get(&pool, elsewhere).await.unwrap().unwrap().state,
            JobState::Running
        );
        // No heartbeat within the limit: gone too.
        assert_eq!(
            fail_orphans(&pool, "here", -1).await.unwrap(),
            vec![elsewhere]
        );
    }

    fn summary(checkpoint: &str, returns: Vec<f64>) -> EvalSummary {
        let n = returns.len() as f64;
        let mean = returns.iter().sum::<f64>() / n;
        EvalSummary {
            env_id: "Pusher-v5".into(),
            checkpoint: checkpoint.into(),
            episodes: returns.len(),
            seed: 3,
            deterministic: true,
            temperature: 1.0,
            mean_return: mean,
            std_return: 1.0,
            ci95: 2.0,
            min_return: 0.0,
            max_return: 0.0,
            mean_length: 100.0,
            time_limit_share: 1.0,
            returns,
        }
    }

    #[tokio::test]
    async fn results_compare_an_evaluation_with_its_base_seed_by_seed() {
        let pool = memory_pool().await;
        let base = summary("base", vec![-10.0, -12.0, -11.0]);
        let tuned = summary("tuned", vec![-9.0, -11.5, -10.0]);
        add_evaluation(&pool, None, "base", None, &base)
            .await
            .unwrap();
        add_evaluation(&pool, None, "tuned", Some("base"), &tuned)
            .await
            .unwrap();
        // Another seed: no base on the same seeds, so no comparison.
        let other = EvalSummary {
            seed: 4,
            ..tuned.clone()
        };
        add_evaluation(&pool, None, "other", Some("base"), &other)
            .await
            .unwrap();
        let rows = results(&pool, None).await.unwrap();
        assert_eq!(rows.len(), 3);
        assert!(rows[0].base_mean_return.is_none() && rows[0].paired.is_none());
        let r = &rows[1];
        assert_eq!(r.base_checkpoint.as_deref(), Some("base"));
        assert_eq!(r.base_mean_return, Some(-11.0));
        assert_eq!(r.base_ci95, Some(2.0));
        assert!((r.change.unwrap() - (tuned.mean_return + 11.0)).abs() < 1e-12);
        let expected = paired_returns(&tuned.returns, &base.returns, -11.0).unwrap();
        assert_eq!(r.paired.as_ref(), Some(&expected));
        assert!(rows[2].base_mean_return.is_none() && rows[2].paired.is_none());
    }

    #[tokio::test]
    async fn render_ahead_queues_one_render_job_while_pairs_wait() {
        let pool = memory_pool().await;
        // Nothing waits for videos: nothing to render.
        assert_eq!(render_ahead(&pool, 10, 20).await.unwrap(), None);
        let b = crate::store::catalog::NewBatch {
            project_id: 1,
            env_id: "Pusher-v5".into(),
            policy: "p".into(),
            policy_config: None,
            temperature: None,
            source: "test".into(),
            wanted: 1,
            trajectories: (0..2)
                .map(|i| crate::store::catalog::NewTrajectory {
                    object: format!("o{i}"),
                    seed: 0,
                    policy_seed: None,
                    temperature: None,
                    steps: 1,
                    episode_return: Some(i as f64),
                    label_score: Some(i as f64),
                    terminated: false,
                    truncated: false,
                    video: None,
                })
                .collect(),
            pairs: vec![crate::store::catalog::NewPair {
                a: 0,
                b: 1,
                seed: 0,
                gold: false,
                repeat: false,
                segment: None,
            }],
            not_added: 0,
        };
        crate::store::catalog::add_batch(&pool, &b).await.unwrap();
        let id = render_ahead(&pool, 10, 20).await.unwrap().unwrap();
        let j = get(&pool, id).await.unwrap().unwrap();
        assert_eq!(
            (j.kind.as_str(), j.state),
            ("render_pairs", JobState::Queued)
        );
        assert_eq!(j.params, json!({"pairs": 20}));
        // One is queued: no second.
        assert_eq!(render_ahead(&pool, 10, 20).await.unwrap(), None);
    }
}
