//! The labeling queue's order: each pair's `priority` (higher is leased first, 0 until
//! scored; migration 0010) and the record of each scoring. The lease (labels.rs) reads the
//! priority; `project::queue` computes it.

use crate::store::Pool;
use serde::Serialize;

use super::{StoreError, now_ms, retry_busy};

/// A pair of a project that still wants labels, with what scoring it needs.
#[derive(Clone, Debug, sqlx::FromRow)]
pub struct Waiting {
    pub id: i64,
    /// The trajectories' objects (a, b as stored).
    pub object_a: String,
    pub object_b: String,
    pub return_a: Option<f64>,
    pub return_b: Option<f64>,
    pub segment_start: Option<i64>,
    pub segment_end: Option<i64>,
}

/// The pairs of `project` that still want labels (ready or still rendering), by id.
pub async fn waiting(pool: &Pool, project: i64) -> Result<Vec<Waiting>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT p.id, ta.object AS object_a, tb.object AS object_b, \
         CASE WHEN ta.has_reward = 1 THEN ta.episode_return END AS return_a, \
         CASE WHEN tb.has_reward = 1 THEN tb.episode_return END AS return_b, \
         p.segment_start, p.segment_end \
         FROM pairs p JOIN trajectories ta ON ta.id = p.traj_a \
         JOIN trajectories tb ON tb.id = p.traj_b \
         WHERE p.taken < p.wanted \
         AND p.batch_id IN (SELECT id FROM batches WHERE project_id = $1) \
         ORDER BY p.id",
    )
    .bind(project)
    .fetch_all(pool)
    .await?)
}

/// One scoring of a project's queue.
#[derive(Clone, Debug, PartialEq, Serialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct Scoring {
    pub id: i64,
    pub project_id: i64,
    /// The policy checkpoint that scored (empty for `gap` and `random`, which need none).
    pub policy: String,
    pub strategy: String,
    /// Pairs given a priority.
    pub pairs: i64,
    pub created_at: i64,
}

/// Sets the priorities of `project`'s pairs (pair id, priority; pairs of other projects are
/// left alone) and records the scoring, in one transaction.
pub async fn set_priorities(
    pool: &Pool,
    project: i64,
    policy: &str,
    strategy: &str,
    priorities: &[(i64, f64)],
) -> Result<Scoring, StoreError> {
    retry_busy("scoring the queue", || async {
        let mut tx = crate::store::begin_write(pool).await?;
        let mut n = 0i64;
        for (id, priority) in priorities {
            n += sqlx::query(
                "UPDATE pairs SET priority = $2 WHERE id = $1 \
                 AND batch_id IN (SELECT id FROM batches WHERE project_id = $3)",
            )
            .bind(id)
            .bind(priority)
            .bind(project)
            .execute(&mut *tx)
            .await?
            .rows_affected() as i64;
        }
        let s: Scoring = sqlx::query_as(
            "INSERT INTO queue_scorings (project_id, policy, strategy, pairs, created_at) \
             VALUES ($1, $2, $3, $4, $5) RETURNING *",
        )
        .bind(project)
        .bind(policy)
        .bind(strategy)
        .bind(n)
        .bind(now_ms())
        .fetch_one(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(s)
    })
    .await
}

/// The latest scoring of `project`'s queue, if it was ever scored.
pub async fn latest(pool: &Pool, project: i64) -> Result<Option<Scoring>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT * FROM queue_scorings WHERE project_id = $1 ORDER BY id DESC LIMIT 1",
    )
    .bind(project)
    .fetch_optional(pool)
    .await?)
}
