//! Jobs, their logs, artifacts and evaluations.
//!
//! The evaluation record and the paired statistics of the results table come from
//! [`crate::data::evaluation`], a leaf module below the store: the store never imports `learn`
//! (which runs the evaluations), `jobs` or `web`.

use crate::store::Pool;
use serde::Serialize;
use serde_json::Value;

use super::{StoreError, now_ms};
use crate::data::evaluation::{EvalSummary, Paired, paired_returns};

/// Where a job is (`jobs.state`, TEXT with these spellings, in the JSON too).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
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
    /// Claims so far (1 while its first worker runs it).
    pub attempt: i64,
    /// Claims it may have in all: a job whose lease expired on its last one fails.
    pub max_attempts: i64,
    /// While running: when its worker's lease ends unless a heartbeat extends it (ms since the
    /// epoch, the database's clock).
    pub lease_until: Option<i64>,
    /// The object its last attempt saved to resume from (kinds that keep one: `train_dpo`).
    pub resume_object: Option<String>,
}

const JOB_COLS: &str = "id, kind, params_json, state, progress, stage, eta_s, metrics_json, error, \
    cancel_requested, worker, created_at, started_at, finished_at, attempt, max_attempts, \
    lease_until, resume_object";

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
    #[sqlx(try_from = "crate::store::Flag")]
    cancel_requested: bool,
    worker: Option<String>,
    created_at: i64,
    started_at: Option<i64>,
    finished_at: Option<i64>,
    attempt: i64,
    max_attempts: i64,
    lease_until: Option<i64>,
    resume_object: Option<String>,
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
            attempt: r.attempt,
            max_attempts: r.max_attempts,
            lease_until: r.lease_until,
            resume_object: r.resume_object,
        }
    }
}

impl JobRow {
    /// The fence of the attempt that holds this job now (a running job's).
    pub fn fence(&self) -> Fence {
        Fence {
            id: self.id,
            worker: self.worker.clone().unwrap_or_default(),
            attempt: self.attempt,
        }
    }
}

/// Who holds a running job: its worker and the attempt it claimed. Every write a job's worker
/// makes (heartbeat, log, artifact, evaluation, resume state, end) names it and changes nothing
/// unless it still holds the job: a worker whose lease expired, and whose job another worker
/// then claimed, cannot overwrite the new attempt's work.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Fence {
    pub id: i64,
    pub worker: String,
    pub attempt: i64,
}

/// The fence, as a condition on `jobs` with the fence's three values at `${a}`, `${a+1}`,
/// `${a+2}`.
fn held(a: usize) -> String {
    format!(
        "id = ${a} AND worker = ${} AND attempt = ${} AND state = 'running'",
        a + 1,
        a + 2
    )
}

/// How long a claim or a heartbeat holds a job: `PAIRLAB_JOB_LEASE_SECS` (seconds, in the
/// environment of the worker), else [`LEASE`]. A job's process beats every 2 s.
pub fn lease() -> std::time::Duration {
    std::env::var("PAIRLAB_JOB_LEASE_SECS")
        .ok()
        .and_then(|v| v.trim().parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s >= 1.0)
        .map(std::time::Duration::from_secs_f64)
        .unwrap_or(LEASE)
}

/// The default lease: fifteen missed heartbeats.
pub const LEASE: std::time::Duration = std::time::Duration::from_secs(30);

pub async fn create(pool: &Pool, kind: &str, params: &Value) -> Result<i64, StoreError> {
    let mut c = pool.acquire().await?;
    create_in(&mut c, kind, params).await
}

/// [`create`] inside a caller's transaction (a loop queues a job with its round's move).
pub async fn create_in(
    conn: &mut crate::store::Conn,
    kind: &str,
    params: &Value,
) -> Result<i64, StoreError> {
    let id = sqlx::query_scalar(
        "INSERT INTO jobs (kind, params_json, state, created_at) VALUES ($1, $2, 'queued', $3) \
         RETURNING id",
    )
    .bind(kind)
    .bind(params.to_string())
    .bind(now_ms())
    .fetch_one(&mut *conn)
    .await?;
    // Idle workers on PostgreSQL listen on this channel; the notification goes out when (and
    // only if) the insert commits.
    if super::Backend::of_conn(conn) == super::Backend::Postgres {
        sqlx::query("SELECT pg_notify($1, '')")
            .bind(NEW_JOBS)
            .execute(&mut *conn)
            .await?;
    }
    Ok(id)
}

/// The PostgreSQL channel a new job is announced on (`LISTEN pairlab_jobs`).
pub const NEW_JOBS: &str = "pairlab_jobs";

/// Wakes `wake`'s waiters whenever a job is queued, for as long as the process runs:
/// PostgreSQL's `LISTEN` on [`NEW_JOBS`] (reconnecting when the connection drops). Returns
/// false, doing nothing, on SQLite, or when the listener cannot connect (workers then poll).
pub async fn listen_for_jobs(pool: &Pool, wake: std::sync::Arc<tokio::sync::Notify>) -> bool {
    if super::Backend::of(pool) != super::Backend::Postgres {
        return false;
    }
    let url = pool.connect_options().database_url.to_string();
    let mut listener = match sqlx::postgres::PgListener::connect(&url).await {
        Ok(l) => l,
        Err(e) => {
            tracing::warn!("LISTEN {NEW_JOBS}: {e}; idle workers poll instead");
            return false;
        }
    };
    if let Err(e) = listener.listen(NEW_JOBS).await {
        tracing::warn!("LISTEN {NEW_JOBS}: {e}; idle workers poll instead");
        return false;
    }
    tokio::spawn(async move {
        loop {
            match listener.recv().await {
                Ok(_) => wake.notify_waiters(),
                Err(e) => {
                    tracing::warn!("LISTEN {NEW_JOBS}: {e}");
                    tokio::time::sleep(std::time::Duration::from_secs(2)).await;
                }
            }
        }
    });
    true
}

pub async fn get(pool: &Pool, id: i64) -> Result<Option<JobRow>, StoreError> {
    let q = format!("SELECT {JOB_COLS} FROM jobs WHERE id = $1");
    Ok(sqlx::query_as::<_, JobRecord>(&q)
        .bind(id)
        .fetch_optional(pool)
        .await?
        .map(JobRow::from))
}

pub async fn list(pool: &Pool, limit: i64) -> Result<Vec<JobRow>, StoreError> {
    let q = format!("SELECT {JOB_COLS} FROM jobs ORDER BY id DESC LIMIT $1");
    Ok(sqlx::query_as::<_, JobRecord>(&q)
        .bind(limit)
        .fetch_all(pool)
        .await?
        .into_iter()
        .map(JobRow::from)
        .collect())
}

/// Claims for `worker`, holding it for `lease`, the oldest job that is queued or whose lease
/// expired (its worker stopped beating: killed, its host gone, cut off from the database), in
/// one `BEGIN IMMEDIATE` transaction: two workers never hold the same job. The claim takes the
/// job's next attempt, which fences every later write ([`Fence`]); a job claimed again keeps
/// its resume object, and its log says which attempt this is and why. First, expired jobs that
/// cannot be claimed again end ([`expire_in`]).
pub async fn claim(
    pool: &Pool,
    worker: &str,
    lease: std::time::Duration,
) -> Result<Option<JobRow>, StoreError> {
    claim_of(pool, worker, lease, None).await
}

/// [`claim`] of a job of one of `kinds` only (`None`: any kind): a worker that runs only some
/// kinds (`pairlab worker --kinds render`) leaves the others to the rest.
pub async fn claim_of(
    pool: &Pool,
    worker: &str,
    lease: std::time::Duration,
    kinds: Option<&[&str]>,
) -> Result<Option<JobRow>, StoreError> {
    let backend = super::Backend::of(pool);
    let db_now = backend.now_sql();
    let (in_kinds, skip_locked) = (backend.json_strings(3), backend.skip_locked());
    let kinds = kinds.map(|k| serde_json::to_string(k).unwrap_or_default());
    super::retry_busy("claiming a job", || async {
        let mut tx = pool.begin_with(backend.begin_queue()).await?;
        expire_in(&mut tx).await?;
        let got: Option<(i64, i64, i64)> = sqlx::query_as(&format!(
            "UPDATE jobs SET state = 'running', worker = $1, attempt = attempt + 1, \
             lease_until = {db_now} + $2, heartbeat_at = {db_now}, \
             started_at = COALESCE(started_at, {db_now}) \
             WHERE id = (SELECT id FROM jobs WHERE (state = 'queued' \
               OR (state = 'running' AND COALESCE(lease_until, 0) < {db_now})) \
               AND ($3 IS NULL OR kind IN {in_kinds}) \
               ORDER BY id LIMIT 1{skip_locked}) \
             RETURNING id, attempt, max_attempts"
        ))
        .bind(worker)
        .bind(lease.as_millis() as i64)
        .bind(kinds.as_deref())
        .fetch_optional(&mut *tx)
        .await?;
        if let Some((id, attempt, max)) = &got
            && *attempt > 1
        {
            sqlx::query("INSERT INTO job_logs (job_id, at, line) VALUES ($1, $2, $3)")
                .bind(id)
                .bind(now_ms())
                .bind(format!(
                    "attempt {attempt} of {max}, by {worker}: the lease of attempt {} expired (its worker stopped beating)",
                    attempt - 1
                ))
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        match got {
            Some((id, ..)) => get(pool, id).await,
            None => Ok(None),
        }
    })
    .await
}

/// Ends, inside a caller's transaction, the running jobs whose lease expired and that will not
/// be claimed again: a cancelled one as cancelled, one on its last attempt as failed, each with
/// a log line. Returns their ids.
pub async fn expire_in(conn: &mut crate::store::Conn) -> Result<Vec<i64>, StoreError> {
    let db_now = super::Backend::of_conn(conn).now_sql();
    let ended: Vec<(i64, String)> = sqlx::query_as(&format!(
        "UPDATE jobs SET finished_at = {db_now}, \
         state = CASE WHEN cancel_requested = 1 THEN 'cancelled' ELSE 'failed' END, \
         error = CASE WHEN cancel_requested = 1 \
           THEN 'cancelled (its worker stopped before it could stop the job)' \
           ELSE 'interrupted: the worker of each of its ' || attempt || ' attempts stopped beating before the job finished (the lease expired)' END \
         WHERE state = 'running' AND COALESCE(lease_until, 0) < {db_now} \
           AND (cancel_requested = 1 OR attempt >= max_attempts) \
         RETURNING id, error"
    ))
    .fetch_all(&mut *conn)
    .await?;
    for (id, error) in &ended {
        sqlx::query("INSERT INTO job_logs (job_id, at, line) VALUES ($1, $2, $3)")
            .bind(id)
            .bind(now_ms())
            .bind(error)
            .execute(&mut *conn)
            .await?;
    }
    Ok(ended.into_iter().map(|(id, _)| id).collect())
}

/// [`expire_in`] in its own transaction (the worker pool's sweep).
pub async fn expire(pool: &Pool) -> Result<Vec<i64>, StoreError> {
    super::retry_busy("ending expired jobs", || async {
        let mut tx = crate::store::begin_write(pool).await?;
        let ids = expire_in(&mut tx).await?;
        tx.commit().await?;
        Ok(ids)
    })
    .await
}

/// Whether a fenced write found its job still held.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Hold {
    /// Still held; whether a cancel was requested.
    Held { cancel: bool },
    /// Lost: the job ended, or another attempt holds it. Nothing was written; the job's
    /// process stops without another write.
    Lost,
}

impl Hold {
    /// The job should stop (cancelled, or no longer ours).
    pub fn stop(self) -> bool {
        !matches!(self, Hold::Held { cancel: false })
    }
}

/// Progress of a running job, which extends its lease by `lease`.
pub async fn heartbeat(
    pool: &Pool,
    fence: &Fence,
    lease: std::time::Duration,
    progress: f64,
    stage: &str,
    eta_s: Option<f64>,
    metrics: &Value,
) -> Result<Hold, StoreError> {
    let db_now = super::Backend::of(pool).now_sql();
    let cancel: Option<super::Flag> = sqlx::query_scalar(&format!(
        "UPDATE jobs SET progress = $4, stage = $5, eta_s = $6, metrics_json = $7, \
         heartbeat_at = {db_now}, lease_until = {db_now} + $8 WHERE {} \
         RETURNING cancel_requested",
        held(1)
    ))
    .bind(fence.id)
    .bind(&fence.worker)
    .bind(fence.attempt)
    .bind(progress)
    .bind(stage)
    .bind(eta_s)
    .bind(metrics.to_string())
    .bind(lease.as_millis() as i64)
    .fetch_optional(pool)
    .await?;
    Ok(cancel.map_or(Hold::Lost, |c| Hold::Held { cancel: c.0 }))
}

/// What a job's supervisor watches while its process runs: the state, whether a cancel was
/// asked, and the last heartbeat (ms since the epoch; the claim counts as the first).
#[derive(Clone, Debug, sqlx::FromRow)]
pub struct Liveness {
    pub state: JobState,
    #[sqlx(try_from = "crate::store::Flag")]
    pub cancel_requested: bool,
    pub heartbeat_at: Option<i64>,
    pub worker: Option<String>,
    pub attempt: i64,
}

impl Liveness {
    /// The fence of the attempt holding job `id` now.
    pub fn fence(&self, id: i64) -> Fence {
        Fence {
            id,
            worker: self.worker.clone().unwrap_or_default(),
            attempt: self.attempt,
        }
    }
}

pub async fn liveness(pool: &Pool, id: i64) -> Result<Option<Liveness>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT state, cancel_requested, heartbeat_at, worker, attempt FROM jobs WHERE id = $1",
    )
    .bind(id)
    .fetch_optional(pool)
    .await?)
}

/// A running job's worker is alive: extends its lease by `lease`.
pub async fn beat(
    pool: &Pool,
    fence: &Fence,
    lease: std::time::Duration,
) -> Result<Hold, StoreError> {
    let db_now = super::Backend::of(pool).now_sql();
    let cancel: Option<super::Flag> = sqlx::query_scalar(&format!(
        "UPDATE jobs SET heartbeat_at = {db_now}, lease_until = {db_now} + $4 WHERE {} \
         RETURNING cancel_requested",
        held(1)
    ))
    .bind(fence.id)
    .bind(&fence.worker)
    .bind(fence.attempt)
    .bind(lease.as_millis() as i64)
    .fetch_optional(pool)
    .await?;
    Ok(cancel.map_or(Hold::Lost, |c| Hold::Held { cancel: c.0 }))
}

/// A log line of the attempt `fence` (none once it lost the job). Returns whether it was kept.
pub async fn log_held(pool: &Pool, fence: &Fence, line: &str) -> Result<bool, StoreError> {
    let n = sqlx::query(&format!(
        "INSERT INTO job_logs (job_id, at, line) SELECT $1, $4, $5 \
         WHERE EXISTS (SELECT 1 FROM jobs WHERE {})",
        held(1)
    ))
    .bind(fence.id)
    .bind(&fence.worker)
    .bind(fence.attempt)
    .bind(now_ms())
    .bind(line)
    .execute(pool)
    .await?
    .rows_affected();
    Ok(n > 0)
}

/// Records `object` as what the attempt `fence` resumes from if it stops (its last saved
/// state), with the job's `metrics` as they were then. Returns whether it still held the job.
pub async fn set_resume(
    pool: &Pool,
    fence: &Fence,
    object: &str,
    metrics: &Value,
) -> Result<bool, StoreError> {
    let n = sqlx::query(&format!(
        "UPDATE jobs SET resume_object = $4, metrics_json = $5 WHERE {}",
        held(1)
    ))
    .bind(fence.id)
    .bind(&fence.worker)
    .bind(fence.attempt)
    .bind(object)
    .bind(metrics.to_string())
    .execute(pool)
    .await?
    .rows_affected();
    Ok(n > 0)
}

pub async fn log(pool: &Pool, id: i64, line: &str) -> Result<(), StoreError> {
    sqlx::query("INSERT INTO job_logs (job_id, at, line) VALUES ($1, $2, $3)")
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

pub async fn logs(pool: &Pool, id: i64, after: i64) -> Result<Vec<LogLine>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT id, at, line FROM job_logs WHERE job_id = $1 AND id > $2 ORDER BY id LIMIT 1000",
    )
    .bind(id)
    .bind(after)
    .fetch_all(pool)
    .await?)
}

/// The final state of a job run by the attempt `fence` (`state`: one that
/// [`JobState::is_final`]). Returns whether it still held the job (else nothing was written).
pub async fn finish(
    pool: &Pool,
    fence: &Fence,
    state: JobState,
    error: Option<&str>,
    metrics: &Value,
) -> Result<bool, StoreError> {
    let db_now = super::Backend::of(pool).now_sql();
    debug_assert!(state.is_final(), "finish({}, {state})", fence.id);
    let n = sqlx::query(&format!(
        "UPDATE jobs SET state = $4, error = $5, metrics_json = $6, finished_at = {db_now}, \
         lease_until = NULL, progress = CASE WHEN $4 = 'succeeded' THEN 1.0 ELSE progress END \
         WHERE {}",
        held(1)
    ))
    .bind(fence.id)
    .bind(&fence.worker)
    .bind(fence.attempt)
    .bind(state)
    .bind(error)
    .bind(metrics.to_string())
    .execute(pool)
    .await?
    .rows_affected();
    Ok(n > 0)
}

/// Cancels a queued job at once; asks a running one to stop. Returns the state after.
pub async fn cancel(pool: &Pool, id: i64) -> Result<Option<JobState>, StoreError> {
    let now = now_ms();
    let mut tx = crate::store::begin_write(pool).await?;
    let state: Option<JobState> = sqlx::query_scalar("SELECT state FROM jobs WHERE id = $1")
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?;
    match state {
        Some(JobState::Queued) => {
            sqlx::query(
                "UPDATE jobs SET state = 'cancelled', finished_at = $2, error = 'cancelled before it started' WHERE id = $1",
            )
            .bind(id)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        Some(JobState::Running) => {
            sqlx::query("UPDATE jobs SET cancel_requested = 1 WHERE id = $1")
                .bind(id)
                .execute(&mut *tx)
                .await?;
        }
        _ => {}
    }
    tx.commit().await?;
    Ok(get(pool, id).await?.map(|j| j.state))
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

/// The condition, at `${a}`..`${a+2}`, that a write by `job` (`None`: not by a job) is
/// kept: no fence, or the fence still holds its job.
fn held_or_none(a: usize) -> String {
    format!(
        "${a} IS NULL OR EXISTS (SELECT 1 FROM jobs WHERE {})",
        held(a)
    )
}

/// Binds an optional fence's three values.
fn bind_fence<'q, O>(
    q: sqlx::query::QueryAs<'q, crate::store::Db, O, sqlx::any::AnyArguments<'q>>,
    job: Option<&'q Fence>,
) -> sqlx::query::QueryAs<'q, crate::store::Db, O, sqlx::any::AnyArguments<'q>> {
    q.bind(job.map(|f| f.id))
        .bind(job.map(|f| f.worker.as_str()))
        .bind(job.map(|f| f.attempt))
}

/// An artifact, of the attempt `job` when a job makes it. `None`: that attempt no longer
/// holds its job, and nothing was written. A job's artifact of the same kind and path as one
/// an earlier attempt of it listed is that one (its id; the description is the new one), so
/// an attempt that goes over a step again lists nothing twice.
pub async fn add_artifact(
    pool: &Pool,
    job: Option<&Fence>,
    kind: &str,
    path: &str,
    env_id: Option<&str>,
    description: &str,
) -> Result<Option<i64>, StoreError> {
    if let Some(f) = job {
        let q = format!(
            "UPDATE artifacts SET description = $6, env_id = $7 \
             WHERE job_id = $1 AND kind = $4 AND path = $5 \
             AND EXISTS (SELECT 1 FROM jobs WHERE {}) RETURNING id",
            held(1)
        );
        let again: Option<i64> = sqlx::query_scalar(&q)
            .bind(f.id)
            .bind(&f.worker)
            .bind(f.attempt)
            .bind(kind)
            .bind(path)
            .bind(description)
            .bind(env_id)
            .fetch_optional(pool)
            .await?;
        if again.is_some() {
            return Ok(again);
        }
    }
    let q = format!(
        "INSERT INTO artifacts (job_id, kind, path, env_id, description, created_at) \
         SELECT $1, $2, $3, $4, $5, $6 WHERE {} RETURNING id",
        held_or_none(7)
    );
    let q = sqlx::query_as::<_, (i64,)>(&q)
        .bind(job.map(|f| f.id))
        .bind(kind)
        .bind(path)
        .bind(env_id)
        .bind(description)
        .bind(now_ms());
    Ok(bind_fence(q, job).fetch_optional(pool).await?.map(|r| r.0))
}

pub async fn artifacts(pool: &Pool) -> Result<Vec<Artifact>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT id, job_id, kind, path, env_id, description, created_at FROM artifacts \
         ORDER BY id DESC",
    )
    .fetch_all(pool)
    .await?)
}

pub async fn artifact(pool: &Pool, id: i64) -> Result<Option<Artifact>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT id, job_id, kind, path, env_id, description, created_at FROM artifacts \
         WHERE id = $1",
    )
    .bind(id)
    .fetch_optional(pool)
    .await?)
}

/// An evaluation, of the attempt `job` when a job makes it (`None`: as [`add_artifact`]). A
/// job's evaluation of the same name, checkpoint, seeds and episodes as one an earlier attempt
/// of it recorded is that one (evaluations are deterministic): a results-table row once.
pub async fn add_evaluation(
    pool: &Pool,
    job: Option<&Fence>,
    name: &str,
    base: Option<&str>,
    e: &EvalSummary,
) -> Result<Option<i64>, StoreError> {
    if let Some(f) = job {
        let q = format!(
            "SELECT id FROM evaluations WHERE job_id = $1 AND name = $4 AND checkpoint = $5 \
             AND seed = $6 AND episodes = $7 AND EXISTS (SELECT 1 FROM jobs WHERE {})",
            held(1)
        );
        let again: Option<i64> = sqlx::query_scalar(&q)
            .bind(f.id)
            .bind(&f.worker)
            .bind(f.attempt)
            .bind(name)
            .bind(&e.checkpoint)
            .bind(e.seed as i64)
            .bind(e.episodes as i64)
            .fetch_optional(pool)
            .await?;
        if again.is_some() {
            return Ok(again);
        }
    }
    let q = format!(
        "INSERT INTO evaluations (job_id, checkpoint, name, base_checkpoint, env_id, episodes, \
         seed, deterministic, mean_return, std_return, ci95, mean_length, created_at, returns) \
         SELECT $1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14 WHERE {} RETURNING id",
        held_or_none(15)
    );
    let q = sqlx::query_as::<_, (i64,)>(&q)
        .bind(job.map(|f| f.id))
        .bind(&e.checkpoint)
        .bind(name)
        .bind(base)
        .bind(&e.env_id)
        .bind(e.episodes as i64)
        .bind(e.seed as i64)
        .bind(super::flag(e.deterministic))
        .bind(e.mean_return)
        .bind(e.std_return)
        .bind(e.ci95)
        .bind(e.mean_length)
        .bind(now_ms())
        .bind(
            (!e.returns.is_empty())
                .then(|| serde_json::to_string(&e.returns).ok())
                .flatten(),
        );
    Ok(bind_fence(q, job).fetch_optional(pool).await?.map(|r| r.0))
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
    #[sqlx(try_from = "crate::store::Flag")]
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
pub async fn results(pool: &Pool, project: Option<&str>) -> Result<Vec<ResultRow>, StoreError> {
    let rows: Vec<ResultRecord> = sqlx::query_as(&format!(
        "SELECT e.id, e.job_id, e.name, e.checkpoint, e.env_id, e.episodes, e.seed, \
         e.deterministic, e.mean_return, e.std_return, e.ci95, e.mean_length, \
         e.base_checkpoint, b.mean_return AS base_mean_return, b.ci95 AS base_ci95, \
         e.created_at, e.returns, b.returns AS base_returns \
         FROM evaluations e LEFT JOIN evaluations b ON b.id = (SELECT id FROM evaluations x \
           WHERE x.checkpoint = e.base_checkpoint AND x.episodes = e.episodes \
           AND x.seed = e.seed AND x.deterministic = e.deterministic ORDER BY x.id DESC LIMIT 1) \
         WHERE $1 IS NULL OR e.job_id IN \
           (SELECT id FROM jobs WHERE {} = $1) \
         ORDER BY e.id",
        super::Backend::of(pool).json_field("params_json", "project")
    ))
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
pub async fn render_ahead(pool: &Pool, low: i64, batch: i64) -> Result<Option<i64>, StoreError> {
    let mut tx = crate::store::begin_write(pool).await?;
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
                 VALUES ('render_pairs', $1, 'queued', $2) RETURNING id",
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

    const HOUR: std::time::Duration = std::time::Duration::from_secs(3600);
    const MS: std::time::Duration = std::time::Duration::from_millis(1);

    /// Lets every lease of `MS` expire.
    async fn expire_leases() {
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }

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
        assert_eq!(
            (job.attempt, job.max_attempts, job.lease_until),
            (0, 3, None)
        );
        let claimed = claim(&pool, "here:1:0:0", HOUR).await.unwrap().unwrap();
        assert_eq!((claimed.id, claimed.state), (id, JobState::Running));
        assert_eq!(claimed.worker.as_deref(), Some("here:1:0:0"));
        assert_eq!(claimed.attempt, 1);
        let until = claimed.lease_until.unwrap();
        assert!((until - now_ms() - 3_600_000).abs() < 60_000, "{until}");
        assert!(claim(&pool, "here:1:0:1", HOUR).await.unwrap().is_none());
        let f = claimed.fence();
        let m = json!({"summary": {"loss": 0.5}});
        assert_eq!(
            heartbeat(&pool, &f, HOUR, 0.5, "train", Some(3.0), &m)
                .await
                .unwrap(),
            Hold::Held { cancel: false }
        );
        // A cancel asks a running job to stop; the heartbeat answers it.
        assert_eq!(cancel(&pool, id).await.unwrap(), Some(JobState::Running));
        assert_eq!(
            heartbeat(&pool, &f, HOUR, 0.6, "train", None, &m)
                .await
                .unwrap(),
            Hold::Held { cancel: true }
        );
        assert!(
            finish(&pool, &f, JobState::Cancelled, Some("cancelled"), &m)
                .await
                .unwrap()
        );
        let done = get(&pool, id).await.unwrap().unwrap();
        assert_eq!(done.state, JobState::Cancelled);
        assert_eq!(done.progress, 0.6, "only success sets progress to 1");
        assert_eq!(done.metrics, Some(m.clone()));
        assert!(done.finished_at.is_some() && done.cancel_requested);
        assert_eq!(done.lease_until, None);
        // A job no longer running ignores a second end and stops at its next heartbeat.
        assert!(
            !finish(&pool, &f, JobState::Succeeded, None, &m)
                .await
                .unwrap()
        );
        assert_eq!(
            get(&pool, id).await.unwrap().unwrap().state,
            JobState::Cancelled
        );
        assert_eq!(
            heartbeat(&pool, &f, HOUR, 0.7, "train", None, &m)
                .await
                .unwrap(),
            Hold::Lost
        );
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
        let j = claim(&pool, "w", HOUR).await.unwrap().unwrap();
        assert_eq!(j.id, b);
        finish(&pool, &j.fence(), JobState::Succeeded, None, &json!({}))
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
    async fn an_expired_lease_passes_the_job_on_and_fences_the_old_worker_out() {
        let pool = memory_pool().await;
        let id = create(&pool, "train_dpo", &json!({})).await.unwrap();
        let first = claim(&pool, "a", MS).await.unwrap().unwrap();
        let (old, m) = (first.fence(), json!({}));
        assert!(
            set_resume(&pool, &old, "ab12", &serde_json::json!({}))
                .await
                .unwrap()
        );
        assert!(log_held(&pool, &old, "epoch 1").await.unwrap());
        // A live lease is not claimed; an expired one is, with the next attempt.
        assert!(beat(&pool, &old, HOUR).await.unwrap() == Hold::Held { cancel: false });
        assert!(claim(&pool, "b", MS).await.unwrap().is_none());
        assert_eq!(
            beat(&pool, &old, MS).await.unwrap(),
            Hold::Held { cancel: false }
        );
        expire_leases().await;
        let second = claim(&pool, "b", HOUR).await.unwrap().unwrap();
        assert_eq!((second.id, second.attempt), (id, 2));
        assert_eq!(second.worker.as_deref(), Some("b"));
        assert_eq!(
            second.resume_object.as_deref(),
            Some("ab12"),
            "the resume state stays"
        );
        assert_eq!(second.started_at, first.started_at);
        // Worker a comes back: every write it makes is refused and changes nothing.
        assert_eq!(beat(&pool, &old, HOUR).await.unwrap(), Hold::Lost);
        assert_eq!(
            heartbeat(&pool, &old, HOUR, 0.9, "x", None, &m)
                .await
                .unwrap(),
            Hold::Lost
        );
        assert!(!log_held(&pool, &old, "stale").await.unwrap());
        assert!(
            !set_resume(&pool, &old, "cd34", &serde_json::json!({}))
                .await
                .unwrap()
        );
        assert!(
            !finish(&pool, &old, JobState::Succeeded, None, &m)
                .await
                .unwrap()
        );
        assert_eq!(
            add_artifact(&pool, Some(&old), "checkpoint", "/x", None, "stale")
                .await
                .unwrap(),
            None
        );
        let e = summary("/x", vec![1.0, 2.0]);
        assert_eq!(
            add_evaluation(&pool, Some(&old), "stale", None, &e)
                .await
                .unwrap(),
            None
        );
        assert!(artifacts(&pool).await.unwrap().is_empty());
        // The new attempt's writes are kept.
        let new = second.fence();
        let art = add_artifact(&pool, Some(&new), "checkpoint", "/y", None, "ok")
            .await
            .unwrap();
        assert!(art.is_some());
        // The same artifact listed again (an attempt going over a step again) is the same row.
        assert_eq!(
            add_artifact(&pool, Some(&new), "checkpoint", "/y", None, "ok, again")
                .await
                .unwrap(),
            art
        );
        let ev = add_evaluation(&pool, Some(&new), "ok", None, &e)
            .await
            .unwrap();
        assert!(ev.is_some());
        assert_eq!(
            add_evaluation(&pool, Some(&new), "ok", None, &e)
                .await
                .unwrap(),
            ev,
            "recorded once"
        );
        assert!(
            add_artifact(&pool, None, "checkpoint", "/z", None, "upload")
                .await
                .unwrap()
                .is_some()
        );
        let j = get(&pool, id).await.unwrap().unwrap();
        assert_eq!(
            (j.state, j.progress, j.resume_object.as_deref()),
            (JobState::Running, 0.0, Some("ab12"))
        );
        let lines: Vec<String> = logs(&pool, id, 0)
            .await
            .unwrap()
            .into_iter()
            .map(|l| l.line)
            .collect();
        assert_eq!(lines.len(), 2, "{lines:?}");
        assert_eq!(lines[0], "epoch 1");
        assert!(
            lines[1].starts_with("attempt 2 of 3, by b: the lease of attempt 1 expired"),
            "{lines:?}"
        );
        assert!(
            finish(&pool, &new, JobState::Succeeded, None, &m)
                .await
                .unwrap()
        );
    }

    #[tokio::test]
    async fn a_worker_of_some_kinds_claims_only_those() {
        let pool = memory_pool().await;
        let dpo = create(&pool, "train_dpo", &json!({})).await.unwrap();
        let render = create(&pool, "render_pairs", &json!({})).await.unwrap();
        let r = claim_of(&pool, "r", HOUR, Some(&["render_pairs"][..]))
            .await
            .unwrap()
            .unwrap();
        assert_eq!(r.id, render);
        assert!(
            claim_of(&pool, "r", HOUR, Some(&["render_pairs"][..]))
                .await
                .unwrap()
                .is_none()
        );
        assert_eq!(claim(&pool, "any", HOUR).await.unwrap().unwrap().id, dpo);
    }

    #[tokio::test]
    async fn a_job_expired_on_its_last_attempt_fails_and_a_cancelled_one_ends_cancelled() {
        let pool = memory_pool().await;
        let id = create(&pool, "k", &json!({})).await.unwrap();
        for n in 1..=3 {
            expire_leases().await;
            let j = claim(&pool, &format!("w{n}"), MS).await.unwrap().unwrap();
            assert_eq!((j.id, j.attempt), (id, n));
        }
        expire_leases().await;
        assert!(claim(&pool, "w4", HOUR).await.unwrap().is_none());
        let j = get(&pool, id).await.unwrap().unwrap();
        assert_eq!(j.state, JobState::Failed);
        assert!(
            j.error
                .as_deref()
                .unwrap()
                .starts_with("interrupted: the worker of each of its 3 attempts"),
            "{:?}",
            j.error
        );
        // A cancel asked of a job whose worker is gone ends it when the lease expires.
        let c = create(&pool, "k", &json!({})).await.unwrap();
        claim(&pool, "w", MS).await.unwrap().unwrap();
        cancel(&pool, c).await.unwrap();
        expire_leases().await;
        assert_eq!(expire(&pool).await.unwrap(), vec![c]);
        let j = get(&pool, c).await.unwrap().unwrap();
        assert_eq!(j.state, JobState::Cancelled);
        // A live lease is left alone.
        let live = create(&pool, "k", &json!({})).await.unwrap();
        claim(&pool, "w", HOUR).await.unwrap().unwrap();
        assert!(expire(&pool).await.unwrap().is_empty());
        assert_eq!(
            get(&pool, live).await.unwrap().unwrap().state,
            JobState::Running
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

crate::sql_text!(JobState { Queued => "queued", Running => "running", Succeeded => "succeeded", Failed => "failed", Cancelled => "cancelled" });
