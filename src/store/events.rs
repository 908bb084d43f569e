//! What the event stream (`web::events`) compares from one look to the next: cheap reads of
//! the jobs that are live or just ended, the highest label id and the labels per project, the
//! loops' and rounds' states.

use crate::store::Pool;

use super::StoreError;
use super::jobs::JobState;
use super::loops::{LoopState, Outcome, Stage};

/// A job as the stream reports it.
#[derive(Clone, Debug, PartialEq, sqlx::FromRow)]
pub struct JobNow {
    pub id: i64,
    pub kind: String,
    pub state: JobState,
    pub progress: f64,
    pub stage: Option<String>,
}

/// The jobs queued or running, and those that ended at or after `since` (Unix ms).
pub async fn jobs(pool: &Pool, since: i64) -> Result<Vec<JobNow>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT id, kind, state, progress, stage FROM jobs \
         WHERE state IN ('queued', 'running') OR finished_at >= $1 ORDER BY id",
    )
    .bind(since)
    .fetch_all(pool)
    .await?)
}

/// The highest label id (0 with none): it moves with every answer.
pub async fn label_mark(pool: &Pool) -> Result<i64, StoreError> {
    Ok(
        sqlx::query_scalar("SELECT COALESCE(MAX(id), 0) FROM labels")
            .fetch_one(pool)
            .await?,
    )
}

/// Live (not undone) labels per project id.
pub async fn labels_per_project(pool: &Pool) -> Result<Vec<(i64, i64)>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT b.project_id, COUNT(*) FROM labels l JOIN pairs p ON p.id = l.pair_id \
         JOIN batches b ON b.id = p.batch_id WHERE l.undone_at IS NULL \
         GROUP BY b.project_id ORDER BY b.project_id",
    )
    .fetch_all(pool)
    .await?)
}

/// A round as the stream reports it.
#[derive(Clone, Debug, PartialEq, sqlx::FromRow)]
pub struct RoundNow {
    pub id: i64,
    pub loop_id: i64,
    pub round: i64,
    pub stage: Stage,
    pub outcome: Option<Outcome>,
}

pub async fn rounds(pool: &Pool) -> Result<Vec<RoundNow>, StoreError> {
    Ok(
        sqlx::query_as("SELECT id, loop_id, round, stage, outcome FROM loop_rounds ORDER BY id")
            .fetch_all(pool)
            .await?,
    )
}

pub async fn loops(pool: &Pool) -> Result<Vec<(i64, LoopState)>, StoreError> {
    Ok(sqlx::query_as("SELECT id, state FROM loops ORDER BY id")
        .fetch_all(pool)
        .await?)
}
