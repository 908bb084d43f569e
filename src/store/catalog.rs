//! Policies, rollout batches, trajectories, pairs and synthetic labels: what there is to label.

use crate::store::Pool;
use serde::Serialize;

use super::labels::LeftIs;
use super::{StoreError, now_ms};

/// One trajectory to record (its arrays are already in the object store).
#[derive(Clone, Debug)]
pub struct NewTrajectory {
    pub object: String,
    pub seed: u64,
    pub policy_seed: Option<u64>,
    pub temperature: Option<f32>,
    pub steps: usize,
    /// Absent for a trajectory without rewards (a registered model's).
    pub episode_return: Option<f64>,
    /// What the synthetic label compares (the return unless the batch says otherwise); absent
    /// without rewards, and then the pair has no synthetic label.
    pub label_score: Option<f64>,
    pub terminated: bool,
    pub truncated: bool,
    pub video: Option<(String, String)>,
}

/// Two trajectories (indices into [`NewBatch::trajectories`]) from one start state.
#[derive(Clone, Debug)]
pub struct NewPair {
    pub a: usize,
    pub b: usize,
    pub seed: u64,
    pub gold: bool,
    /// Also add a copy with `a` and `b` swapped, for self-consistency checks.
    pub repeat: bool,
    /// A segment pair's shown steps `[start, end)` (a repeat shows the same).
    pub segment: Option<[usize; 2]>,
}

#[derive(Clone, Debug)]
pub struct NewBatch {
    /// The project it joins (its env must be the project's, where the project has one).
    pub project_id: i64,
    pub env_id: String,
    pub policy: String,
    pub policy_config: Option<String>,
    pub temperature: Option<f32>,
    pub source: String,
    /// Labels wanted per pair (redundancy).
    pub wanted: u32,
    pub trajectories: Vec<NewTrajectory>,
    pub pairs: Vec<NewPair>,
    /// The source file's pairs left out by the ingest's filter (`PairFilter`; not stored).
    pub not_added: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct AddedBatch {
    pub batch: i64,
    pub trajectories: Vec<i64>,
    pub pairs: Vec<i64>,
    pub repeats: Vec<i64>,
}

/// Records a batch, its trajectories, pairs (plus repeats) and their synthetic labels (the
/// higher return wins) in one transaction: all of it or none.
pub async fn add_batch(pool: &Pool, b: &NewBatch) -> Result<AddedBatch, StoreError> {
    let now = now_ms();
    let mut tx = crate::store::begin_write(pool).await?;
    let project: Option<(String, Option<String>)> =
        sqlx::query_as("SELECT name, env_id FROM projects WHERE id = $1")
            .bind(b.project_id)
            .fetch_optional(&mut *tx)
            .await?;
    match project {
        None => {
            return Err(StoreError::Invalid(format!("no project {}", b.project_id)));
        }
        Some((name, Some(env))) if env != b.env_id => {
            return Err(StoreError::Invalid(format!(
                "project {name:?} is for {env}; these pairs are of {}",
                b.env_id
            )));
        }
        Some(_) => {}
    }
    let policy_id: i64 = sqlx::query_scalar(
        "INSERT INTO policies (name, env_id, config_json, created_at) VALUES ($1, $2, $3, $4) \
         RETURNING id",
    )
    .bind(&b.policy)
    .bind(&b.env_id)
    .bind(&b.policy_config)
    .bind(now)
    .fetch_one(&mut *tx)
    .await?;
    let batch: i64 = sqlx::query_scalar(
        "INSERT INTO batches (env_id, policy_id, policy, temperature, source, created_at, \
         project_id) VALUES ($1, $2, $3, $4, $5, $6, $7) RETURNING id",
    )
    .bind(&b.env_id)
    .bind(policy_id)
    .bind(&b.policy)
    .bind(b.temperature)
    .bind(&b.source)
    .bind(now)
    .bind(b.project_id)
    .fetch_one(&mut *tx)
    .await?;
    let mut traj_ids = Vec::with_capacity(b.trajectories.len());
    for t in &b.trajectories {
        let (video, poster) = t.video.clone().unzip();
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO trajectories (batch_id, env_id, object, seed, policy_seed, temperature, \
             steps, episode_return, terminated, truncated, video, poster, created_at, \
             has_reward) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14) RETURNING id",
        )
        .bind(batch)
        .bind(&b.env_id)
        .bind(&t.object)
        .bind(t.seed as i64)
        .bind(t.policy_seed.map(|s| s as i64))
        .bind(t.temperature)
        .bind(t.steps as i64)
        .bind(t.episode_return.unwrap_or(0.0))
        .bind(super::flag(t.terminated))
        .bind(super::flag(t.truncated))
        .bind(video)
        .bind(poster)
        .bind(now)
        .bind(super::flag(t.episode_return.is_some()))
        .fetch_one(&mut *tx)
        .await?;
        traj_ids.push(id);
    }
    let mut pairs = Vec::new();
    let mut repeats = Vec::new();
    for p in &b.pairs {
        let (ta, tb) = (&b.trajectories[p.a], &b.trajectories[p.b]);
        let ready = ta.video.is_some() && tb.video.is_some();
        let insert = |a: usize, b2: usize, repeat_of: Option<i64>| {
            sqlx::query_scalar::<_, i64>(
                "INSERT INTO pairs (batch_id, traj_a, traj_b, seed, temperature, wanted, gold, \
                 repeat_of, ready, created_at, segment_start, segment_end) \
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12) RETURNING id",
            )
            .bind(batch)
            .bind(traj_ids[a])
            .bind(traj_ids[b2])
            .bind(p.seed as i64)
            .bind(b.temperature)
            .bind(b.wanted as i64)
            .bind(super::flag(p.gold))
            .bind(repeat_of)
            .bind(super::flag(ready))
            .bind(now)
            .bind(p.segment.map(|w| w[0] as i64))
            .bind(p.segment.map(|w| w[1] as i64))
        };
        let id = insert(p.a, p.b, None).fetch_one(&mut *tx).await?;
        let (Some(ra), Some(rb), Some(sa), Some(sb)) = (
            ta.episode_return,
            tb.episode_return,
            ta.label_score,
            tb.label_score,
        ) else {
            // No reward, no synthetic label (the pair is for humans only).
            pairs.push(id);
            if p.repeat {
                repeats.push(insert(p.b, p.a, Some(id)).fetch_one(&mut *tx).await?);
            }
            continue;
        };
        let chosen = if sa > sb {
            Some(traj_ids[p.a])
        } else if sb > sa {
            Some(traj_ids[p.b])
        } else {
            None
        };
        sqlx::query(
            "INSERT INTO synthetic_labels (pair_id, chosen_traj, return_a, return_b, created_at) \
             VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(id)
        .bind(chosen)
        .bind(ra)
        .bind(rb)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        pairs.push(id);
        if p.repeat {
            let rid = insert(p.b, p.a, Some(id)).fetch_one(&mut *tx).await?;
            sqlx::query(
                "INSERT INTO synthetic_labels (pair_id, chosen_traj, return_a, return_b, \
                 created_at) VALUES ($1, $2, $3, $4, $5)",
            )
            .bind(rid)
            .bind(chosen)
            .bind(rb)
            .bind(ra)
            .bind(now)
            .execute(&mut *tx)
            .await?;
            repeats.push(rid);
        }
    }
    tx.commit().await?;
    // PostgreSQL plans the lease from its statistics, which autovacuum refreshes only a
    // minute or so later: until then a batch of thousands of pairs looks empty, and each
    // lease sorts the whole queue (measured: 75 ms a lease before, 0.3 ms after, 60,000
    // pairs; docs/perf.md). ANALYZE samples, so it costs little.
    if super::Backend::of(pool) == super::Backend::Postgres {
        sqlx::raw_sql("ANALYZE batches, trajectories, pairs, synthetic_labels")
            .execute(pool)
            .await?;
    }
    Ok(AddedBatch {
        batch,
        trajectories: traj_ids,
        pairs,
        repeats,
    })
}

/// A trajectory's metadata.
#[derive(Clone, Debug, Serialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct TrajectoryRow {
    pub id: i64,
    pub batch_id: i64,
    pub env_id: String,
    pub object: String,
    pub seed: i64,
    pub policy_seed: Option<i64>,
    pub temperature: Option<f64>,
    pub steps: i64,
    /// Absent for a trajectory without rewards (a registered model's).
    pub episode_return: Option<f64>,
    #[sqlx(try_from = "crate::store::Flag")]
    pub terminated: bool,
    #[sqlx(try_from = "crate::store::Flag")]
    pub truncated: bool,
    /// The video's object id, once rendered.
    pub video: Option<String>,
    pub created_at: i64,
}

const TRAJ_COLS: &str = "id, batch_id, env_id, object, seed, policy_seed, temperature, steps, \
    CASE WHEN has_reward = 1 THEN episode_return END AS episode_return, terminated, truncated, \
    video, created_at";

pub async fn trajectory(pool: &Pool, id: i64) -> Result<Option<TrajectoryRow>, StoreError> {
    let q = format!("SELECT {TRAJ_COLS} FROM trajectories WHERE id = $1");
    Ok(sqlx::query_as(&q).bind(id).fetch_optional(pool).await?)
}

/// Trajectories with id > `after`, in id order (keyset pagination).
pub async fn trajectories(
    pool: &Pool,
    after: i64,
    limit: i64,
) -> Result<Vec<TrajectoryRow>, StoreError> {
    let q = format!("SELECT {TRAJ_COLS} FROM trajectories WHERE id > $1 ORDER BY id LIMIT $2");
    Ok(sqlx::query_as(&q)
        .bind(after)
        .bind(limit)
        .fetch_all(pool)
        .await?)
}

#[derive(Clone, Debug, Serialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct PairRow {
    pub id: i64,
    pub batch_id: i64,
    pub traj_a: i64,
    pub traj_b: i64,
    pub seed: i64,
    pub temperature: Option<f64>,
    pub wanted: i64,
    pub taken: i64,
    #[sqlx(try_from = "crate::store::Flag")]
    pub gold: bool,
    pub repeat_of: Option<i64>,
    #[sqlx(try_from = "crate::store::Flag")]
    pub ready: bool,
    pub labels: i64,
    pub return_a: Option<f64>,
    pub return_b: Option<f64>,
    pub synthetic_chosen: Option<i64>,
    pub created_at: i64,
    /// A segment pair's shown steps `[segment_start, segment_end)`; absent: whole episodes.
    pub segment_start: Option<i64>,
    pub segment_end: Option<i64>,
    /// Its place in the labeling queue: higher is leased first (`pairlab pairs score`; 0 until
    /// scored).
    pub priority: f64,
    /// The project of its batch.
    pub project_id: i64,
    /// The share of its usable live labels ("can't tell" left out) that agree with their
    /// majority (left, right or equal, on the stored trajectories); absent without labels.
    pub agreement: Option<f64>,
}

/// Which pairs a listing holds.
#[derive(Clone, Debug, Default)]
pub struct PairFilter {
    pub project: Option<i64>,
    /// With at least one live label (true) or none (false).
    pub labeled: Option<bool>,
    pub gold: Option<bool>,
}

const PAIR_SELECT: &str = "SELECT p.id, p.batch_id, p.traj_a, p.traj_b, p.seed, p.temperature, \
    p.wanted, p.taken, p.gold, p.repeat_of, p.ready, \
    (SELECT COUNT(*) FROM labels l WHERE l.pair_id = p.id AND l.undone_at IS NULL) AS labels, \
    s.return_a, s.return_b, s.chosen_traj AS synthetic_chosen, p.created_at, \
    p.segment_start, p.segment_end, p.priority, \
    (SELECT project_id FROM batches b WHERE b.id = p.batch_id) AS project_id, \
    (SELECT CAST(MAX(c) AS DOUBLE PRECISION) / CAST(SUM(c) AS DOUBLE PRECISION) \
      FROM (SELECT COUNT(*) AS c FROM labels l \
      WHERE l.pair_id = p.id AND l.undone_at IS NULL AND l.choice <> 'cant_tell' \
      GROUP BY COALESCE(l.chosen_traj, 0)) AS votes) AS agreement \
    FROM pairs p LEFT JOIN synthetic_labels s ON s.pair_id = p.id";

pub async fn pair(pool: &Pool, id: i64) -> Result<Option<PairRow>, StoreError> {
    let q = format!("{PAIR_SELECT} WHERE p.id = $1");
    Ok(sqlx::query_as(&q).bind(id).fetch_optional(pool).await?)
}

/// Pairs with id > `after` that `f` keeps, in id order (keyset pagination).
pub async fn pairs(
    pool: &Pool,
    f: &PairFilter,
    after: i64,
    limit: i64,
) -> Result<Vec<PairRow>, StoreError> {
    let q = format!(
        "{PAIR_SELECT} WHERE p.id > $1 \
         AND ($3 IS NULL OR p.batch_id IN (SELECT id FROM batches WHERE project_id = $3)) \
         AND ($4 IS NULL OR $4 = EXISTS (SELECT 1 FROM labels l WHERE l.pair_id = p.id \
                                         AND l.undone_at IS NULL)) \
         AND ($5 IS NULL OR p.gold = $5) \
         ORDER BY p.id LIMIT $2"
    );
    Ok(sqlx::query_as(&q)
        .bind(after)
        .bind(limit)
        .bind(f.project)
        .bind(f.labeled)
        .bind(f.gold.map(super::flag))
        .fetch_all(pool)
        .await?)
}

/// A rendered trajectory's (video, poster) objects.
pub async fn trajectory_media(
    pool: &Pool,
    id: i64,
) -> Result<Option<(String, String)>, StoreError> {
    let row: Option<(Option<String>, Option<String>)> =
        sqlx::query_as("SELECT video, poster FROM trajectories WHERE id = $1")
            .bind(id)
            .fetch_optional(pool)
            .await?;
    Ok(row.and_then(|(v, p)| v.zip(p)))
}

/// Both sides' media of an assignment, as [`assignment_media`] reads them.
#[derive(sqlx::FromRow)]
struct AssignmentMedia {
    left_is: LeftIs,
    video_a: Option<String>,
    poster_a: Option<String>,
    video_b: Option<String>,
    poster_b: Option<String>,
}

/// The media of one side of an assignment, if `labeler` holds it: (video, poster) objects.
pub async fn assignment_media(
    pool: &Pool,
    public_id: &str,
    labeler: i64,
    left: bool,
) -> Result<Option<(String, String)>, StoreError> {
    let row: Option<AssignmentMedia> = sqlx::query_as(
        "SELECT a.left_is, ta.video AS video_a, ta.poster AS poster_a, tb.video AS video_b, \
         tb.poster AS poster_b FROM assignments a \
         JOIN pairs p ON p.id = a.pair_id JOIN trajectories ta ON ta.id = p.traj_a \
         JOIN trajectories tb ON tb.id = p.traj_b \
         WHERE a.public_id = $1 AND a.labeler_id = $2",
    )
    .bind(public_id)
    .bind(labeler)
    .fetch_optional(pool)
    .await?;
    let Some(m) = row else { return Ok(None) };
    let a_side = matches!((m.left_is, left), (LeftIs::A, true) | (LeftIs::B, false));
    Ok(if a_side {
        m.video_a.zip(m.poster_a)
    } else {
        m.video_b.zip(m.poster_b)
    })
}

/// A pair that wants human labels but has no videos yet, with its two trajectories.
#[derive(Clone, Debug, PartialEq, sqlx::FromRow)]
pub struct Unrendered {
    pub pair: i64,
    pub traj_a: i64,
    /// Trajectory a's object (its JSON in the data dir).
    pub object_a: String,
    pub traj_b: i64,
    pub object_b: String,
    /// A segment pair's shown steps.
    pub segment_start: Option<i64>,
    pub segment_end: Option<i64>,
}

/// Claims for `by` (a render job's `job:attempt`), for at most `lease`, the `n` oldest pairs
/// that want human labels, have no videos yet and that no other render claim holds: a claim
/// holds while its job's attempt holds its own lease (and at most its `lease`), so one whose
/// job's worker stopped ends with that job's lease. Render jobs on many workers thus split a
/// backlog between them, and what a stopped one had claimed goes to the next.
pub async fn claim_render(
    pool: &Pool,
    by: &str,
    n: usize,
    lease: std::time::Duration,
) -> Result<Vec<Unrendered>, StoreError> {
    let backend = super::Backend::of(pool);
    let (db_now, skip_locked) = (backend.now_sql(), backend.skip_locked());
    super::retry_busy("claiming pairs to render", || async {
        let mut tx = pool.begin_with(backend.begin_queue()).await?;
        let ids: Vec<i64> = sqlx::query_scalar(&format!(
            "UPDATE pairs SET render_by = $1, render_until = {db_now} + $2 WHERE id IN \
             (SELECT id FROM pairs WHERE ready = 0 AND wanted > 0 \
              AND (COALESCE(render_until, 0) < {db_now} OR NOT EXISTS (SELECT 1 FROM jobs j \
                WHERE j.id || ':' || j.attempt = pairs.render_by AND j.state = 'running' \
                AND j.lease_until >= {db_now})) \
              ORDER BY id LIMIT $3{skip_locked}) RETURNING id"
        ))
        .bind(by)
        .bind(lease.as_millis() as i64)
        .bind(n as i64)
        .fetch_all(&mut *tx)
        .await?;
        let mut got = Vec::with_capacity(ids.len());
        for id in ids {
            got.push(
                sqlx::query_as(
                    "SELECT p.id AS pair, ta.id AS traj_a, ta.object AS object_a, \
                     tb.id AS traj_b, tb.object AS object_b, p.segment_start, p.segment_end \
                     FROM pairs p JOIN trajectories ta ON ta.id = p.traj_a \
                     JOIN trajectories tb ON tb.id = p.traj_b WHERE p.id = $1",
                )
                .bind(id)
                .fetch_one(&mut *tx)
                .await?,
            );
        }
        tx.commit().await?;
        got.sort_by_key(|u: &Unrendered| u.pair);
        Ok(got)
    })
    .await
}

/// Records rendered videos (trajectory, video object, poster object) and makes every pair
/// whose two trajectories now have videos ready, in one transaction. Returns the pairs made
/// ready.
pub async fn set_videos(pool: &Pool, videos: &[(i64, String, String)]) -> Result<u64, StoreError> {
    let mut tx = crate::store::begin_write(pool).await?;
    for (t, v, p) in videos {
        sqlx::query("UPDATE trajectories SET video = $2, poster = $3 WHERE id = $1")
            .bind(t)
            .bind(v)
            .bind(p)
            .execute(&mut *tx)
            .await?;
    }
    let n = sqlx::query(
        "UPDATE pairs SET ready = 1 WHERE ready = 0 AND \
         (SELECT video FROM trajectories WHERE id = traj_a) IS NOT NULL AND \
         (SELECT video FROM trajectories WHERE id = traj_b) IS NOT NULL",
    )
    .execute(&mut *tx)
    .await?
    .rows_affected();
    tx.commit().await?;
    Ok(n)
}

/// Ready pairs of a project that still want labels (all its labelers together).
pub async fn open_pairs(pool: &Pool, project: i64) -> Result<i64, StoreError> {
    Ok(sqlx::query_scalar(
        "SELECT COUNT(*) FROM pairs WHERE ready = 1 AND taken < wanted \
         AND batch_id IN (SELECT id FROM batches WHERE project_id = $1)",
    )
    .bind(project)
    .fetch_one(pool)
    .await?)
}

/// A labeler's answered pairs (live labels) and the pairs they hold now.
#[derive(Clone, Copy, Debug, PartialEq, Eq, sqlx::FromRow)]
pub struct DoneAndHeld {
    pub done: i64,
    pub held: i64,
}

/// [`DoneAndHeld`] of `labeler`: cheap (index-only).
pub async fn done_and_held(pool: &Pool, labeler: i64) -> Result<DoneAndHeld, StoreError> {
    Ok(sqlx::query_as(
        "SELECT (SELECT COUNT(*) FROM labels WHERE labeler_id = $1 AND undone_at IS NULL) AS done, \
         (SELECT COUNT(*) FROM assignments WHERE labeler_id = $1 AND state = 'open') AS held",
    )
    .bind(labeler)
    .fetch_one(pool)
    .await?)
}

/// Open pairs (still wanting labels) that a labeler holds or answered, and what counting them
/// read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, sqlx::FromRow)]
pub struct TouchedOpen {
    /// Open pairs the labeler holds or answered: those are not "to go" for them.
    pub open: i64,
    /// How many assignments the count read (the labeler's whole history).
    pub scanned: i64,
}

/// [`TouchedOpen`] of `labeler`. Reads the labeler's whole history, so callers may cache it
/// for a moment.
pub async fn touched_open(pool: &Pool, labeler: i64) -> Result<TouchedOpen, StoreError> {
    Ok(sqlx::query_as(
        "SELECT CAST(COALESCE(SUM(CASE WHEN p.ready = 1 AND p.taken < p.wanted THEN 1 ELSE 0 END), \
         0) AS BIGINT) AS open, COUNT(*) AS scanned \
         FROM assignments a JOIN pairs p ON p.id = a.pair_id \
         WHERE a.labeler_id = $1 AND a.state <> 'expired'",
    )
    .bind(labeler)
    .fetch_one(pool)
    .await?)
}

/// The distinct trajectory objects the catalog names, in first-use order.
pub async fn trajectory_objects(pool: &Pool) -> Result<Vec<String>, StoreError> {
    Ok(
        sqlx::query_scalar("SELECT object FROM trajectories GROUP BY object ORDER BY MIN(id)")
            .fetch_all(pool)
            .await?,
    )
}

/// Points every trajectory row naming object `old` to `new` (one transaction for the list).
pub async fn replace_objects(pool: &Pool, pairs: &[(String, String)]) -> Result<u64, StoreError> {
    let mut tx = crate::store::begin_write(pool).await?;
    let mut n = 0;
    for (old, new) in pairs {
        n += sqlx::query("UPDATE trajectories SET object = $2 WHERE object = $1")
            .bind(old)
            .bind(new)
            .execute(&mut *tx)
            .await?
            .rows_affected();
    }
    tx.commit().await?;
    Ok(n)
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;
    use crate::store::{jobs, memory_pool};

    const HOUR: std::time::Duration = std::time::Duration::from_secs(3600);

    /// `pairs` pairs that want a label and have no videos.
    async fn unrendered_batch(pool: &Pool, pairs: usize) -> AddedBatch {
        let batch = NewBatch {
            project_id: 1,
            env_id: "Pusher-v5".into(),
            policy: "test".into(),
            policy_config: None,
            temperature: None,
            source: "unit test".into(),
            wanted: 1,
            trajectories: (0..2 * pairs)
                .map(|i| NewTrajectory {
                    object: format!("obj{i}"),
                    seed: i as u64,
                    policy_seed: None,
                    temperature: None,
                    steps: 10,
                    episode_return: Some(i as f64),
                    label_score: Some(i as f64),
                    terminated: false,
                    truncated: true,
                    video: None,
                })
                .collect(),
            pairs: (0..pairs)
                .map(|i| NewPair {
                    a: 2 * i,
                    b: 2 * i + 1,
                    seed: i as u64,
                    gold: false,
                    repeat: false,
                    segment: None,
                })
                .collect(),
            not_added: 0,
        };
        add_batch(pool, &batch).await.unwrap()
    }

    #[tokio::test]
    async fn render_jobs_split_a_backlog_and_a_stopped_ones_pairs_go_to_the_next() {
        let pool = memory_pool().await;
        unrendered_batch(&pool, 3).await;
        let mut held = Vec::new();
        for w in ["a", "b"] {
            jobs::create(&pool, "render_pairs", &json!({}))
                .await
                .unwrap();
            held.push(jobs::claim(&pool, w, HOUR).await.unwrap().unwrap());
        }
        let by = |j: &jobs::JobRow| format!("{}:{}", j.id, j.attempt);
        let pairs = |v: &[Unrendered]| v.iter().map(|u| u.pair).collect::<Vec<_>>();
        let first = claim_render(&pool, &by(&held[0]), 2, HOUR).await.unwrap();
        assert_eq!(first.len(), 2);
        // The other job gets only what the first does not hold.
        let second = claim_render(&pool, &by(&held[1]), 2, HOUR).await.unwrap();
        assert_eq!(second.len(), 1);
        assert!(!pairs(&first).contains(&second[0].pair));
        assert!(
            claim_render(&pool, &by(&held[1]), 2, HOUR)
                .await
                .unwrap()
                .is_empty()
        );
        // The first job ends without rendering (its worker stopped, say): its claims end with
        // its lease, and the other job takes them.
        jobs::finish(
            &pool,
            &held[0].fence(),
            jobs::JobState::Failed,
            Some("x"),
            &json!({}),
        )
        .await
        .unwrap();
        let again = claim_render(&pool, &by(&held[1]), 5, HOUR).await.unwrap();
        assert_eq!(pairs(&again), pairs(&first));
        // Rendered pairs are ready and never claimed again, even when their claim ends.
        let videos: Vec<(i64, String, String)> = again
            .iter()
            .flat_map(|u| [u.traj_a, u.traj_b])
            .map(|t| (t, format!("v{t}"), format!("p{t}")))
            .collect();
        assert_eq!(set_videos(&pool, &videos).await.unwrap(), 2);
        jobs::finish(
            &pool,
            &held[1].fence(),
            jobs::JobState::Failed,
            Some("x"),
            &json!({}),
        )
        .await
        .unwrap();
        let last = claim_render(&pool, "9:1", 5, HOUR).await.unwrap();
        assert_eq!(pairs(&last), pairs(&second));
    }
}
