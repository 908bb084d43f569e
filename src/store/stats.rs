//! Reading labels back: for the export, the label listing and the quality statistics.

use crate::store::Pool;
use serde::Serialize;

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
    /// Labels of this project's pairs.
    pub project: Option<i64>,
    /// Labels of this pair.
    pub pair: Option<i64>,
    /// Labels with ids at most this (a loop round's mark: what it trained on).
    pub upto: Option<i64>,
}

/// One live human label with what it refers to.
#[derive(Clone, Debug, Serialize, sqlx::FromRow)]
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
    #[sqlx(try_from = "crate::store::Flag")]
    pub gold: bool,
    pub repeat_of: Option<i64>,
    /// The synthetic label's winner (None: equal returns, or no rewards to compare).
    pub synthetic_chosen: Option<i64>,
    /// Absent where the pair has no synthetic label (a registered model's: no rewards).
    pub return_a: Option<f64>,
    pub return_b: Option<f64>,
    /// A segment pair's shown steps `[segment_start, segment_end)`.
    pub segment_start: Option<i64>,
    pub segment_end: Option<i64>,
}

/// `[start, end)` from a row's two nullable columns.
fn segment_of(start: Option<i64>, end: Option<i64>) -> Option<[usize; 2]> {
    Some([start? as usize, end? as usize])
}

impl HumanLabel {
    pub fn segment(&self) -> Option<[usize; 2]> {
        segment_of(self.segment_start, self.segment_end)
    }
}

pub async fn human_labels(pool: &Pool, f: &LabelFilter) -> Result<Vec<HumanLabel>, StoreError> {
    human_labels_page(pool, f, None).await
}

/// [`human_labels`], one page: ids above `after`, at most `limit` of them (`page` =
/// `(after, limit)`; `None`: all).
pub async fn human_labels_page(
    pool: &Pool,
    f: &LabelFilter,
    page: Option<(i64, i64)>,
) -> Result<Vec<HumanLabel>, StoreError> {
    let mut q = super::Sql::new(
        "SELECT l.id, l.pair_id, lb.name AS labeler, l.choice, l.left_is, l.chosen_traj, l.key, \
         l.decision_ms, l.created_at, p.traj_a, p.traj_b, ta.object AS object_a, \
         tb.object AS object_b, p.gold, p.repeat_of, s.chosen_traj AS synthetic_chosen, \
         s.return_a, s.return_b, p.segment_start, p.segment_end \
         FROM labels l JOIN labelers lb ON lb.id = l.labeler_id JOIN pairs p ON p.id = l.pair_id \
         JOIN trajectories ta ON ta.id = p.traj_a JOIN trajectories tb ON tb.id = p.traj_b \
         LEFT JOIN synthetic_labels s ON s.pair_id = p.id WHERE l.undone_at IS NULL",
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
    if let Some(p) = f.project {
        q.push(" AND p.batch_id IN (SELECT id FROM batches WHERE project_id = ")
            .push_bind(p)
            .push(")");
    }
    if let Some(p) = f.pair {
        q.push(" AND l.pair_id = ").push_bind(p);
    }
    if let Some(id) = f.upto {
        q.push(" AND l.id <= ").push_bind(id);
    }
    if let Some((after, _)) = page {
        q.push(" AND l.id > ").push_bind(after);
    }
    q.push(" ORDER BY l.id");
    if let Some((_, limit)) = page {
        q.push(" LIMIT ").push_bind(limit);
    }
    Ok(q.fetch_all(pool).await?)
}

/// One synthetic label with what it refers to.
#[derive(Clone, Debug, Serialize, sqlx::FromRow)]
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
    pub segment_start: Option<i64>,
    pub segment_end: Option<i64>,
}

impl SyntheticLabel {
    pub fn segment(&self) -> Option<[usize; 2]> {
        segment_of(self.segment_start, self.segment_end)
    }
}

/// Synthetic labels of original pairs (repeats would only duplicate them).
pub async fn synthetic_labels(
    pool: &Pool,
    f: &LabelFilter,
) -> Result<Vec<SyntheticLabel>, StoreError> {
    let mut q = super::Sql::new(
        "SELECT s.pair_id, p.traj_a, p.traj_b, ta.object AS object_a, tb.object AS object_b, \
         s.chosen_traj, s.return_a, s.return_b, s.created_at, p.segment_start, p.segment_end \
         FROM synthetic_labels s JOIN pairs p ON p.id = s.pair_id \
         JOIN trajectories ta ON ta.id = p.traj_a JOIN trajectories tb ON tb.id = p.traj_b \
         WHERE p.repeat_of IS NULL",
    );
    if let Some(t) = f.since {
        q.push(" AND s.created_at >= ").push_bind(t);
    }
    if let Some(t) = f.until {
        q.push(" AND s.created_at < ").push_bind(t);
    }
    if let Some(p) = f.project {
        q.push(" AND p.batch_id IN (SELECT id FROM batches WHERE project_id = ")
            .push_bind(p)
            .push(")");
    }
    if let Some(p) = f.pair {
        q.push(" AND s.pair_id = ").push_bind(p);
    }
    q.push(" ORDER BY s.pair_id");
    Ok(q.fetch_all(pool).await?)
}

/// Table sizes for the stats page.
#[derive(Clone, Debug, Serialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct Counts {
    pub trajectories: i64,
    pub pairs: i64,
    pub pairs_ready: i64,
    pub labels: i64,
    pub labels_undone: i64,
    pub labelers: i64,
    pub open_assignments: i64,
}

/// The table sizes, of the whole server or (`project`) of one project's batches and labelers.
pub async fn counts(pool: &Pool, project: Option<i64>) -> Result<Counts, StoreError> {
    // `$1 IS NULL OR ...`: every row, or those of the project's batches.
    const BATCH: &str =
        "($1 IS NULL OR batch_id IN (SELECT id FROM batches WHERE project_id = $1))";
    const PAIR: &str = "($1 IS NULL OR pair_id IN (SELECT p.id FROM pairs p JOIN batches b \
        ON b.id = p.batch_id WHERE b.project_id = $1))";
    Ok(sqlx::query_as(&format!(
        "SELECT (SELECT COUNT(*) FROM trajectories WHERE {BATCH}) AS trajectories, \
         (SELECT COUNT(*) FROM pairs WHERE {BATCH}) AS pairs, \
         (SELECT COUNT(*) FROM pairs WHERE ready = 1 AND {BATCH}) AS pairs_ready, \
         (SELECT COUNT(*) FROM labels WHERE undone_at IS NULL AND {PAIR}) AS labels, \
         (SELECT COUNT(*) FROM labels WHERE undone_at IS NOT NULL AND {PAIR}) AS labels_undone, \
         (SELECT COUNT(*) FROM labelers WHERE $1 IS NULL OR project_id = $1) AS labelers, \
         (SELECT COUNT(*) FROM assignments WHERE state = 'open' AND {PAIR}) AS open_assignments"
    ))
    .bind(project)
    .fetch_one(pool)
    .await?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::labels::tests::{answer, fixture};
    use crate::store::labels::{self, RepeatGap};

    const T0: i64 = 1_000_000;
    const LEASE: i64 = 60_000;

    #[tokio::test]
    async fn live_human_labels_read_back_with_what_they_refer_to() {
        // Two pairs, two labels wanted each: ann answers both, bob answers one and undoes it.
        let mut f = fixture(2, 2, false).await;
        {
            let mut c = f.pool.acquire().await.unwrap();
            let gap = RepeatGap::default();
            let held = labels::lease(&mut c, &mut f.rng, f.ann, 2, T0, LEASE, gap)
                .await
                .unwrap();
            labels::submit(&mut c, f.ann, &answer(&held[0].id, Choice::Left), T0 + 1)
                .await
                .unwrap();
            labels::submit(
                &mut c,
                f.ann,
                &answer(&held[1].id, Choice::CantTell),
                T0 + 2,
            )
            .await
            .unwrap();
            let bobs = labels::lease(&mut c, &mut f.rng, f.bob, 1, T0, LEASE, gap)
                .await
                .unwrap();
            labels::submit(&mut c, f.bob, &answer(&bobs[0].id, Choice::Right), T0 + 3)
                .await
                .unwrap();
            labels::undo(&mut c, f.bob, T0 + 4, 30_000, LEASE)
                .await
                .unwrap();
        }
        let all = human_labels(&f.pool, &LabelFilter::default())
            .await
            .unwrap();
        assert_eq!(all.len(), 2, "bob's undone label is left out");
        assert!(all.iter().all(|l| l.labeler == "ann"));
        assert_eq!(
            all.iter().map(|l| l.choice).collect::<Vec<_>>(),
            vec![Choice::Left, Choice::CantTell]
        );
        let t = &f.added.trajectories;
        for l in &all {
            let i = f.added.pairs.iter().position(|&p| p == l.pair_id).unwrap();
            assert_eq!((l.traj_a, l.traj_b), (t[2 * i], t[2 * i + 1]));
            assert_eq!(l.object_a, format!("obj{}", 2 * i));
            assert_eq!(l.object_b, format!("obj{}", 2 * i + 1));
            // b has the higher return.
            assert_eq!(l.synthetic_chosen, Some(l.traj_b));
            assert_eq!(
                (l.return_a, l.return_b),
                (Some((2 * i) as f64), Some((2 * i + 1) as f64))
            );
            assert_eq!((l.key.as_str(), l.decision_ms), ("1", 1234));
            assert!(!l.gold && l.repeat_of.is_none());
        }
        let left = &all[0];
        let expected = match left.left_is {
            LeftIs::A => left.traj_a,
            LeftIs::B => left.traj_b,
        };
        assert_eq!(left.chosen_traj, Some(expected));
        assert_eq!(all[1].chosen_traj, None);

        let bob = LabelFilter {
            labeler: Some("bob".into()),
            ..Default::default()
        };
        assert!(human_labels(&f.pool, &bob).await.unwrap().is_empty());
        let later = LabelFilter {
            since: Some(T0 + 2),
            ..Default::default()
        };
        assert_eq!(human_labels(&f.pool, &later).await.unwrap().len(), 1);
        let page = human_labels_page(&f.pool, &LabelFilter::default(), Some((all[0].id, 5)))
            .await
            .unwrap();
        assert_eq!(
            page.iter().map(|l| l.id).collect::<Vec<_>>(),
            vec![all[1].id]
        );

        let c = counts(&f.pool, None).await.unwrap();
        assert_eq!(
            (
                c.trajectories,
                c.pairs,
                c.pairs_ready,
                c.labels,
                c.labels_undone,
                c.labelers,
                c.open_assignments
            ),
            (4, 2, 2, 2, 1, 2, 1),
            "bob's undone assignment is open again"
        );
        let synthetic = synthetic_labels(&f.pool, &LabelFilter::default())
            .await
            .unwrap();
        assert_eq!(synthetic.len(), 2);
        assert!(
            synthetic
                .iter()
                .all(|s| s.chosen_traj == Some(s.traj_b) && s.object_b.starts_with("obj"))
        );
    }
}
