//! Reading labels back: for the export, the label listing and the quality statistics.

use serde::Serialize;
use sqlx::{QueryBuilder, Row, Sqlite, SqlitePool};

use super::StoreError;
use super::labels::{Choice, LeftIs};

/// Which labels to read.
#[derive(Clone, Debug, Default)]
pub struct LabelFilter {
    /// A labeler's name.
    pub labeler: Option<String>,
    /// Labels made at or after this time (Unix ms).
    pub since: Option<i64>,
    /// Labels made before this time (Unix ms).
    pub until: Option<i64>,
}

/// One live human label with what it refers to.
#[derive(Clone, Debug, Serialize)]
pub struct HumanLabel {
    pub id: i64,
    pub pair_id: i64,
    pub labeler: String,
    pub choice: Choice,
    pub left_is: LeftIs,
    pub chosen_traj: Option<i64>,
    pub key: String,
    pub decision_ms: i64,
    pub created_at: i64,
    pub traj_a: i64,
    pub traj_b: i64,
    pub object_a: String,
    pub object_b: String,
    pub gold: bool,
    pub repeat_of: Option<i64>,
    /// The synthetic label's winner (None: equal returns).
    pub synthetic_chosen: Option<i64>,
    pub return_a: f64,
    pub return_b: f64,
}

pub async fn human_labels(
    pool: &SqlitePool,
    f: &LabelFilter,
) -> Result<Vec<HumanLabel>, StoreError> {
    human_labels_page(pool, f, None).await
}

/// [`human_labels`], one page: ids above `after`, at most `limit` of them (`page` =
/// `(after, limit)`; `None`: all).
pub async fn human_labels_page(
    pool: &SqlitePool,
    f: &LabelFilter,
    page: Option<(i64, i64)>,
) -> Result<Vec<HumanLabel>, StoreError> {
    let mut q: QueryBuilder<Sqlite> = QueryBuilder::new(
        "SELECT l.id, l.pair_id, lb.name, l.choice, l.left_is, l.chosen_traj, l.key, \
         l.decision_ms, l.created_at, p.traj_a, p.traj_b, ta.object, tb.object, p.gold, \
         p.repeat_of, s.chosen_traj, s.return_a, s.return_b \
         FROM labels l JOIN labelers lb ON lb.id = l.labeler_id JOIN pairs p ON p.id = l.pair_id \
         JOIN trajectories ta ON ta.id = p.traj_a JOIN trajectories tb ON tb.id = p.traj_b \
         JOIN synthetic_labels s ON s.pair_id = p.id WHERE l.undone_at IS NULL",
    );
    if let Some(name) = &f.labeler {
        q.push(" AND lb.name = ").push_bind(name.clone());
    }
    if let Some(t) = f.since {
        q.push(" AND l.created_at >= ").push_bind(t);
    }
    if let Some(t) = f.until {
        q.push(" AND l.created_at < ").push_bind(t);
    }
    if let Some((after, _)) = page {
        q.push(" AND l.id > ").push_bind(after);
    }
    q.push(" ORDER BY l.id");
    if let Some((_, limit)) = page {
        q.push(" LIMIT ").push_bind(limit);
    }
    let rows = q.build().fetch_all(pool).await?;
    rows.iter()
        .map(|r| {
            let choice: String = r.get(3);
            let left: String = r.get(4);
            Ok(HumanLabel {
                id: r.get(0),
                pair_id: r.get(1),
                labeler: r.get(2),
                choice: Choice::parse(&choice)
                    .ok_or_else(|| StoreError::Invalid(format!("stored choice {choice:?}")))?,
                left_is: LeftIs::parse(&left)
                    .ok_or_else(|| StoreError::Invalid(format!("stored side {left:?}")))?,
                chosen_traj: r.get(5),
                key: r.get(6),
                decision_ms: r.get(7),
                created_at: r.get(8),
                traj_a: r.get(9),
                traj_b: r.get(10),
                object_a: r.get(11),
                object_b: r.get(12),
                gold: r.get(13),
                repeat_of: r.get(14),
                synthetic_chosen: r.get(15),
                return_a: r.get(16),
                return_b: r.get(17),
            })
        })
        .collect()
}

/// One synthetic label with what it refers to.
#[derive(Clone, Debug, Serialize)]
pub struct SyntheticLabel {
    pub pair_id: i64,
    pub traj_a: i64,
    pub traj_b: i64,
    pub object_a: String,
    pub object_b: String,
    pub chosen_traj: Option<i64>,
    pub return_a: f64,
    pub return_b: f64,
    pub created_at: i64,
}

/// Synthetic labels of original pairs (repeats would only duplicate them).
pub async fn synthetic_labels(
    pool: &SqlitePool,
    f: &LabelFilter,
) -> Result<Vec<SyntheticLabel>, StoreError> {
    let mut q: QueryBuilder<Sqlite> = QueryBuilder::new(
        "SELECT s.pair_id, p.traj_a, p.traj_b, ta.object, tb.object, s.chosen_traj, s.return_a, \
         s.return_b, s.created_at FROM synthetic_labels s JOIN pairs p ON p.id = s.pair_id \
         JOIN trajectories ta ON ta.id = p.traj_a JOIN trajectories tb ON tb.id = p.traj_b \
         WHERE p.repeat_of IS NULL",
    );
    if let Some(t) = f.since {
        q.push(" AND s.created_at >= ").push_bind(t);
    }
    if let Some(t) = f.until {
        q.push(" AND s.created_at < ").push_bind(t);
    }
    q.push(" ORDER BY s.pair_id");
    Ok(q.build()
        .fetch_all(pool)
        .await?
        .iter()
        .map(|r| SyntheticLabel {
            pair_id: r.get(0),
            traj_a: r.get(1),
            traj_b: r.get(2),
            object_a: r.get(3),
            object_b: r.get(4),
            chosen_traj: r.get(5),
            return_a: r.get(6),
            return_b: r.get(7),
            created_at: r.get(8),
        })
        .collect())
}

/// Table sizes for the stats page.
#[derive(Clone, Debug, Serialize)]
pub struct Counts {
    pub trajectories: i64,
    pub pairs: i64,
    pub pairs_ready: i64,
    pub labels: i64,
    pub labels_undone: i64,
    pub labelers: i64,
    pub open_assignments: i64,
}

pub async fn counts(pool: &SqlitePool) -> Result<Counts, StoreError> {
    let r = sqlx::query(
        "SELECT (SELECT COUNT(*) FROM trajectories), (SELECT COUNT(*) FROM pairs), \
         (SELECT COUNT(*) FROM pairs WHERE ready = 1), \
         (SELECT COUNT(*) FROM labels WHERE undone_at IS NULL), \
         (SELECT COUNT(*) FROM labels WHERE undone_at IS NOT NULL), \
         (SELECT COUNT(*) FROM labelers), \
         (SELECT COUNT(*) FROM assignments WHERE state = 'open')",
    )
    .fetch_one(pool)
    .await?;
    Ok(Counts {
        trajectories: r.get(0),
        pairs: r.get(1),
        pairs_ready: r.get(2),
        labels: r.get(3),
        labels_undone: r.get(4),
        labelers: r.get(5),
        open_assignments: r.get(6),
    })
}
