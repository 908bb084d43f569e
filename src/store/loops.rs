//! The loop's rows (`loops`, `loop_rounds`, migration 0012): what [`crate::loops`] decides is
//! written here, each step one transaction that checks the stage it leaves, so a step taken
//! twice (two supervisors, a retry after a crash) changes nothing the second time.

use crate::store::Pool;
use serde::Serialize;
use serde_json::Value;

use super::{StoreError, now_ms};

/// A loop's state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum LoopState {
    Running,
    Paused,
    Stopped,
    Finished,
}

impl LoopState {
    pub fn as_str(self) -> &'static str {
        match self {
            LoopState::Running => "running",
            LoopState::Paused => "paused",
            LoopState::Stopped => "stopped",
            LoopState::Finished => "finished",
        }
    }
}

/// Where a round is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    /// Its pairs are being rolled out and rendered (`pairs_job`).
    Pairs,
    /// The queue is being ordered by the strategy (`score_job`).
    Scoring,
    /// Waiting for `labels_per_round` new usable labels.
    Labeling,
    /// DPO from the parent and the paired evaluation (`train_job`).
    Training,
    Done,
}

impl Stage {
    pub fn as_str(self) -> &'static str {
        match self {
            Stage::Pairs => "pairs",
            Stage::Scoring => "scoring",
            Stage::Labeling => "labeling",
            Stage::Training => "training",
            Stage::Done => "done",
        }
    }

    /// The column naming this stage's job.
    fn job_column(self) -> Option<&'static str> {
        match self {
            Stage::Pairs => Some("pairs_job"),
            Stage::Scoring => Some("score_job"),
            Stage::Training => Some("train_job"),
            Stage::Labeling | Stage::Done => None,
        }
    }
}

/// A round's end.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    /// Its policy became the loop's current one.
    Promoted,
    /// Its policy was not better than its parent's by the rule; the parent stays current.
    Kept,
}

/// A loop, as stored.
#[derive(Clone, Debug, Serialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct LoopRow {
    pub id: i64,
    pub project_id: i64,
    pub project: String,
    pub state: LoopState,
    pub base: String,
    pub current: String,
    #[sqlx(rename = "config_json")]
    #[serde(skip)]
    pub config_json: String,
    pub reason: Option<String>,
    pub created_at: i64,
    pub updated_at: i64,
}

/// A round, as stored.
#[derive(Clone, Debug, Serialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct RoundRow {
    pub id: i64,
    pub loop_id: i64,
    pub round: i64,
    pub parent: String,
    pub stage: Stage,
    pub labels_after: i64,
    pub labels_upto: Option<i64>,
    pub labels_used: Option<i64>,
    pub pairs_job: Option<i64>,
    pub score_job: Option<i64>,
    pub train_job: Option<i64>,
    pub refill_job: Option<i64>,
    pub retries: i64,
    pub checkpoint: Option<String>,
    pub outcome: Option<Outcome>,
    #[serde(skip)]
    pub paired_json: Option<String>,
    #[serde(skip)]
    pub paired_base_json: Option<String>,
    pub reason: Option<String>,
    pub created_at: i64,
    pub ended_at: Option<i64>,
}

impl RoundRow {
    /// The paired evaluation against the parent, where the round has one.
    pub fn paired(&self) -> Option<Value> {
        self.paired_json
            .as_deref()
            .and_then(|s| serde_json::from_str(s).ok())
    }

    /// The paired evaluation against the loop's base (round 1's parent is the base: the same).
    pub fn paired_base(&self) -> Option<Value> {
        self.paired_base_json
            .as_deref()
            .and_then(|s| serde_json::from_str(s).ok())
    }

    /// The job of the round's current stage.
    pub fn stage_job(&self) -> Option<i64> {
        match self.stage {
            Stage::Pairs => self.pairs_job,
            Stage::Scoring => self.score_job,
            Stage::Training => self.train_job,
            Stage::Labeling | Stage::Done => None,
        }
    }
}

const LOOP_COLS: &str = "l.id, l.project_id, p.name AS project, l.state, l.base, l.current, \
    l.config_json, l.reason, l.created_at, l.updated_at";
const ROUND_COLS: &str = "id, loop_id, round, parent, stage, labels_after, labels_upto, \
    labels_used, pairs_job, score_job, train_job, refill_job, retries, checkpoint, outcome, \
    paired_json, paired_base_json, reason, created_at, ended_at";

/// Starts a loop on a project with its first round (from `base`, counting every usable label
/// already there). Refused when the project has a live (running or paused) loop.
pub async fn create(
    pool: &Pool,
    project_id: i64,
    base: &str,
    config: &Value,
) -> Result<i64, StoreError> {
    let now = now_ms();
    let mut tx = crate::store::begin_write(pool).await?;
    let live: Option<i64> = sqlx::query_scalar(
        "SELECT id FROM loops WHERE project_id = $1 AND state IN ('running', 'paused')",
    )
    .bind(project_id)
    .fetch_optional(&mut *tx)
    .await?;
    if let Some(id) = live {
        return Err(StoreError::Invalid(format!(
            "the project already has a live loop ({id}): stop it first"
        )));
    }
    let id: i64 = sqlx::query_scalar(
        "INSERT INTO loops (project_id, state, base, current, config_json, created_at, updated_at) \
         VALUES ($1, 'running', $2, $2, $3, $4, $4) RETURNING id",
    )
    .bind(project_id)
    .bind(base)
    .bind(config.to_string())
    .bind(now)
    .fetch_one(&mut *tx)
    .await?;
    sqlx::query(
        "INSERT INTO loop_rounds (loop_id, round, parent, stage, labels_after, created_at) \
         VALUES ($1, 1, $2, 'pairs', 0, $3)",
    )
    .bind(id)
    .bind(base)
    .bind(now)
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    Ok(id)
}

pub async fn get(pool: &Pool, id: i64) -> Result<Option<LoopRow>, StoreError> {
    let q = format!(
        "SELECT {LOOP_COLS} FROM loops l JOIN projects p ON p.id = l.project_id WHERE l.id = $1"
    );
    Ok(sqlx::query_as(&q).bind(id).fetch_optional(pool).await?)
}

/// Every loop, newest first; or only those in `state`.
pub async fn list(pool: &Pool, state: Option<LoopState>) -> Result<Vec<LoopRow>, StoreError> {
    let q = format!(
        "SELECT {LOOP_COLS} FROM loops l JOIN projects p ON p.id = l.project_id \
         WHERE $1 IS NULL OR l.state = $1 ORDER BY l.id DESC"
    );
    Ok(sqlx::query_as(&q)
        .bind(state.map(LoopState::as_str))
        .fetch_all(pool)
        .await?)
}

/// A loop's rounds, first first.
pub async fn rounds(pool: &Pool, loop_id: i64) -> Result<Vec<RoundRow>, StoreError> {
    let q = format!("SELECT {ROUND_COLS} FROM loop_rounds WHERE loop_id = $1 ORDER BY round");
    Ok(sqlx::query_as(&q).bind(loop_id).fetch_all(pool).await?)
}

/// The loop's latest round.
pub async fn last_round(pool: &Pool, loop_id: i64) -> Result<Option<RoundRow>, StoreError> {
    let q = format!(
        "SELECT {ROUND_COLS} FROM loop_rounds WHERE loop_id = $1 ORDER BY round DESC LIMIT 1"
    );
    Ok(sqlx::query_as(&q)
        .bind(loop_id)
        .fetch_optional(pool)
        .await?)
}

/// Moves a loop from one of `from` to `to` (with the reason, cleared when none); false when it
/// was in none of them.
pub async fn set_state(
    pool: &Pool,
    id: i64,
    from: &[LoopState],
    to: LoopState,
    reason: Option<&str>,
) -> Result<bool, StoreError> {
    let from: Vec<&str> = from.iter().map(|s| s.as_str()).collect();
    let r = sqlx::query(&format!(
        "UPDATE loops SET state = $2, reason = $3, updated_at = $4 \
         WHERE id = $1 AND state IN {}",
        super::Backend::of(pool).json_strings(5)
    ))
    .bind(id)
    .bind(to.as_str())
    .bind(reason)
    .bind(now_ms())
    .bind(serde_json::to_string(&from).unwrap_or_default())
    .execute(pool)
    .await?;
    Ok(r.rows_affected() == 1)
}

/// A live loop's new settings; false when it is not live.
pub async fn set_config(pool: &Pool, id: i64, config: &Value) -> Result<bool, StoreError> {
    let r = sqlx::query(
        "UPDATE loops SET config_json = $2, updated_at = $3 WHERE id = $1 \
         AND state IN ('running', 'paused')",
    )
    .bind(id)
    .bind(config.to_string())
    .bind(now_ms())
    .execute(pool)
    .await?;
    Ok(r.rows_affected() == 1)
}

/// Queues a job (`kind`, `params`: a checked spec's stored form) as the job of `to`, moving the
/// round there from `from`, in one transaction; `retry` is the failed job it replaces (counted
/// as a retry of the stage). None (and nothing queued) when the round is no longer at `from`
/// or its job for `to` is no longer `retry`'s (someone else took the step).
pub async fn queue_stage_job(
    pool: &Pool,
    round_id: i64,
    from: Stage,
    to: Stage,
    kind: &str,
    params: &Value,
    retry: Option<i64>,
) -> Result<Option<i64>, StoreError> {
    let column = to
        .job_column()
        .ok_or_else(|| StoreError::Invalid(format!("stage {} has no job", to.as_str())))?;
    let mut tx = crate::store::begin_write(pool).await?;
    let job = super::jobs::create_in(&mut tx, kind, params).await?;
    let q = format!(
        "UPDATE loop_rounds SET {column} = $2, stage = $3, \
         retries = CASE WHEN $5 IS NULL THEN 0 ELSE retries + 1 END \
         WHERE id = $1 AND stage = $4 AND {column} IS NOT DISTINCT FROM $5"
    );
    let r = sqlx::query(&q)
        .bind(round_id)
        .bind(job)
        .bind(to.as_str())
        .bind(from.as_str())
        .bind(retry)
        .execute(&mut *tx)
        .await?;
    if r.rows_affected() != 1 {
        return Ok(None);
    }
    tx.commit().await?;
    Ok(Some(job))
}

/// The training job, with the label mark it trains up to and how many usable labels that is.
#[allow(clippy::too_many_arguments)]
pub async fn queue_training(
    pool: &Pool,
    round_id: i64,
    from: Stage,
    upto: i64,
    used: i64,
    kind: &str,
    params: &Value,
    retry: Option<i64>,
) -> Result<Option<i64>, StoreError> {
    let mut tx = crate::store::begin_write(pool).await?;
    let r = sqlx::query(
        "UPDATE loop_rounds SET labels_upto = $2, labels_used = $3 WHERE id = $1 AND stage = $4",
    )
    .bind(round_id)
    .bind(upto)
    .bind(used)
    .bind(from.as_str())
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    if r.rows_affected() != 1 {
        return Ok(None);
    }
    queue_stage_job(pool, round_id, from, Stage::Training, kind, params, retry).await
}

/// Counts the round's retries from zero again (a loop resumed by hand).
pub async fn reset_retries(pool: &Pool, round_id: i64) -> Result<(), StoreError> {
    sqlx::query("UPDATE loop_rounds SET retries = 0 WHERE id = $1")
        .bind(round_id)
        .execute(pool)
        .await?;
    Ok(())
}

/// Moves the round from `from` to `to` with no job (scoring done: labeling).
pub async fn set_stage(
    pool: &Pool,
    round_id: i64,
    from: Stage,
    to: Stage,
) -> Result<bool, StoreError> {
    let r = sqlx::query("UPDATE loop_rounds SET stage = $3 WHERE id = $1 AND stage = $2")
        .bind(round_id)
        .bind(from.as_str())
        .bind(to.as_str())
        .execute(pool)
        .await?;
    Ok(r.rows_affected() == 1)
}

/// Queues a job that tops the queue up during labeling, unless the round's latest one is
/// `expect` no longer (another supervisor queued one).
pub async fn queue_refill(
    pool: &Pool,
    round_id: i64,
    expect: Option<i64>,
    kind: &str,
    params: &Value,
) -> Result<Option<i64>, StoreError> {
    let mut tx = crate::store::begin_write(pool).await?;
    let job = super::jobs::create_in(&mut tx, kind, params).await?;
    let r = sqlx::query(
        "UPDATE loop_rounds SET refill_job = $2 WHERE id = $1 AND stage = 'labeling' \
         AND refill_job IS NOT DISTINCT FROM $3",
    )
    .bind(round_id)
    .bind(job)
    .bind(expect)
    .execute(&mut *tx)
    .await?;
    if r.rows_affected() != 1 {
        return Ok(None);
    }
    tx.commit().await?;
    Ok(Some(job))
}

/// How a round ended.
pub struct RoundEnd<'a> {
    pub outcome: Outcome,
    pub checkpoint: &'a str,
    pub paired: Option<&'a Value>,
    pub paired_base: Option<&'a Value>,
    pub reason: &'a str,
    /// The next round: its number; none when this was the last (the loop finishes).
    pub next: Option<i64>,
}

/// Ends a training round: records its outcome, makes its checkpoint the loop's current policy
/// when promoted, and opens the next round (from the current policy, counting labels above
/// this round's mark) or finishes the loop; one transaction.
pub async fn end_round(
    pool: &Pool,
    round: &RoundRow,
    end: &RoundEnd<'_>,
) -> Result<bool, StoreError> {
    let now = now_ms();
    let mut tx = crate::store::begin_write(pool).await?;
    let r = sqlx::query(
        "UPDATE loop_rounds SET stage = 'done', outcome = $2, checkpoint = $3, paired_json = $4, \
         reason = $5, ended_at = $6, paired_base_json = $7 WHERE id = $1 AND stage = 'training'",
    )
    .bind(round.id)
    .bind(match end.outcome {
        Outcome::Promoted => "promoted",
        Outcome::Kept => "kept",
    })
    .bind(end.checkpoint)
    .bind(end.paired.map(|p| p.to_string()))
    .bind(end.reason)
    .bind(now)
    .bind(end.paired_base.map(|p| p.to_string()))
    .execute(&mut *tx)
    .await?;
    if r.rows_affected() != 1 {
        return Ok(false);
    }
    if end.outcome == Outcome::Promoted {
        sqlx::query("UPDATE loops SET current = $2, updated_at = $3 WHERE id = $1")
            .bind(round.loop_id)
            .bind(end.checkpoint)
            .bind(now)
            .execute(&mut *tx)
            .await?;
    }
    match end.next {
        Some(n) => {
            sqlx::query(
                "INSERT INTO loop_rounds (loop_id, round, parent, stage, labels_after, created_at) \
                 SELECT id, $2, current, 'pairs', $3, $4 FROM loops WHERE id = $1",
            )
            .bind(round.loop_id)
            .bind(n)
            .bind(round.labels_upto.unwrap_or(round.labels_after))
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        None => {
            sqlx::query(
                "UPDATE loops SET state = 'finished', updated_at = $2 WHERE id = $1 \
                 AND state IN ('running', 'paused')",
            )
            .bind(round.loop_id)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
    }
    tx.commit().await?;
    Ok(true)
}

/// Label slots still open in a project's queue (rendered or not): how many more labels its
/// pairs can take.
pub async fn open_slots(pool: &Pool, project_id: i64) -> Result<i64, StoreError> {
    Ok(sqlx::query_scalar(
        "SELECT CAST(COALESCE(SUM(p.wanted - p.taken), 0) AS BIGINT) FROM pairs p \
         WHERE p.taken < p.wanted AND p.batch_id IN \
         (SELECT id FROM batches WHERE project_id = $1)",
    )
    .bind(project_id)
    .fetch_one(pool)
    .await?)
}

/// The path of the `kind` artifact (e.g. `checkpoint`) a job recorded, its latest.
pub async fn job_artifact(pool: &Pool, job: i64, kind: &str) -> Result<Option<String>, StoreError> {
    Ok(sqlx::query_scalar(
        "SELECT path FROM artifacts WHERE job_id = $1 AND kind = $2 ORDER BY id DESC LIMIT 1",
    )
    .bind(job)
    .bind(kind)
    .fetch_optional(pool)
    .await?)
}

/// How many pairs of a project were stored at or after `since` (Unix ms): a round's.
pub async fn pairs_since(pool: &Pool, project_id: i64, since: i64) -> Result<i64, StoreError> {
    Ok(sqlx::query_scalar(
        "SELECT COUNT(*) FROM pairs WHERE created_at >= $2 AND batch_id IN \
         (SELECT id FROM batches WHERE project_id = $1)",
    )
    .bind(project_id)
    .bind(since)
    .fetch_one(pool)
    .await?)
}

/// How many pairs a project holds (the next pairs' seeds start after them).
pub async fn project_pairs(pool: &Pool, project_id: i64) -> Result<i64, StoreError> {
    Ok(sqlx::query_scalar(
        "SELECT COUNT(*) FROM pairs WHERE batch_id IN (SELECT id FROM batches WHERE project_id = $1)",
    )
    .bind(project_id)
    .fetch_one(pool)
    .await?)
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;
    use crate::store::memory_pool;

    /// A loop on the default project (1) with its first round.
    async fn a_loop(pool: &Pool) -> (i64, RoundRow) {
        let id = create(pool, 1, "/b", &json!({})).await.unwrap();
        (id, last_round(pool, id).await.unwrap().unwrap())
    }

    #[tokio::test]
    async fn a_step_taken_twice_changes_nothing_the_second_time() {
        let pool = memory_pool().await;
        let (id, r) = a_loop(&pool).await;
        assert_eq!((r.round, r.stage, r.labels_after), (1, Stage::Pairs, 0));
        let p = json!({});
        let j = queue_stage_job(&pool, r.id, Stage::Pairs, Stage::Pairs, "k", &p, None)
            .await
            .unwrap();
        assert!(j.is_some());
        // The same step again (a second supervisor, a retry after a crash): nothing queued.
        let again = queue_stage_job(&pool, r.id, Stage::Pairs, Stage::Pairs, "k", &p, None)
            .await
            .unwrap();
        assert_eq!(again, None);
        let jobs: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM jobs")
            .fetch_one(&pool)
            .await
            .unwrap();
        assert_eq!(jobs, 1, "the refused step's job was rolled back");
        // A retry names the job it replaces; a stale one is refused.
        let r = last_round(&pool, id).await.unwrap().unwrap();
        let retry = queue_stage_job(&pool, r.id, Stage::Pairs, Stage::Pairs, "k", &p, j)
            .await
            .unwrap();
        assert!(retry.is_some());
        assert_eq!(last_round(&pool, id).await.unwrap().unwrap().retries, 1);
        let stale = queue_stage_job(&pool, r.id, Stage::Pairs, Stage::Pairs, "k", &p, j)
            .await
            .unwrap();
        assert_eq!(stale, None);
        // One live loop per project.
        let e = create(&pool, 1, "/b", &json!({})).await.unwrap_err();
        assert!(e.to_string().contains("already has a live loop"), "{e}");
    }

    #[tokio::test]
    async fn a_round_ends_once_promoting_and_opening_the_next_from_its_mark() {
        let pool = memory_pool().await;
        let (id, r) = a_loop(&pool).await;
        let p = json!({});
        set_stage(&pool, r.id, Stage::Pairs, Stage::Labeling)
            .await
            .unwrap();
        queue_training(&pool, r.id, Stage::Labeling, 42, 40, "train_dpo", &p, None)
            .await
            .unwrap()
            .unwrap();
        let r = last_round(&pool, id).await.unwrap().unwrap();
        assert_eq!(
            (r.stage, r.labels_upto, r.labels_used),
            (Stage::Training, Some(42), Some(40))
        );
        let end = RoundEnd {
            outcome: Outcome::Promoted,
            checkpoint: "/c1",
            paired: Some(&json!({"mean_diff": 1.0})),
            paired_base: None,
            reason: "better",
            next: Some(2),
        };
        assert!(end_round(&pool, &r, &end).await.unwrap());
        assert!(!end_round(&pool, &r, &end).await.unwrap(), "ended once");
        let l = get(&pool, id).await.unwrap().unwrap();
        assert_eq!(l.current, "/c1");
        let r2 = last_round(&pool, id).await.unwrap().unwrap();
        assert_eq!(
            (r2.round, r2.parent.as_str(), r2.labels_after),
            (2, "/c1", 42)
        );
        assert_eq!(rounds(&pool, id).await.unwrap().len(), 2);
        // The last round kept: the loop finishes, its current policy unchanged.
        set_stage(&pool, r2.id, Stage::Pairs, Stage::Labeling)
            .await
            .unwrap();
        queue_training(&pool, r2.id, Stage::Labeling, 50, 48, "train_dpo", &p, None)
            .await
            .unwrap()
            .unwrap();
        let r2 = last_round(&pool, id).await.unwrap().unwrap();
        let end = RoundEnd {
            outcome: Outcome::Kept,
            checkpoint: "/c2",
            next: None,
            ..end
        };
        assert!(end_round(&pool, &r2, &end).await.unwrap());
        let l = get(&pool, id).await.unwrap().unwrap();
        assert_eq!((l.state, l.current.as_str()), (LoopState::Finished, "/c1"));
        assert!(
            !set_config(&pool, id, &json!({})).await.unwrap(),
            "a finished loop's settings do not change"
        );
    }
}

crate::sql_text!(LoopState { Running => "running", Paused => "paused", Stopped => "stopped", Finished => "finished" });

crate::sql_text!(Stage { Pairs => "pairs", Scoring => "scoring", Labeling => "labeling", Training => "training", Done => "done" });

crate::sql_text!(Outcome { Promoted => "promoted", Kept => "kept" });
