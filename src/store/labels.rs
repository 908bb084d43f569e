//! Assignments and labels: leasing pairs to labelers, recording answers, undo.
//!
//! These functions run inside the writer's transaction ([`super::writer`]); each one checks
//! everything before it changes anything, so a refused request writes nothing even though it
//! shares a transaction with others.

use crate::store::Conn;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::StoreError;

/// What a labeler pressed, by side of the screen (stored as TEXT, the serde spelling).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Choice {
    Left,
    Right,
    /// About equal: a tie (a soft label of 0.5).
    Equal,
    /// Can't tell: stored, left out of training sets.
    CantTell,
}

impl Choice {
    pub fn as_str(self) -> &'static str {
        match self {
            Choice::Left => "left",
            Choice::Right => "right",
            Choice::Equal => "equal",
            Choice::CantTell => "cant_tell",
        }
    }

    pub fn parse(s: &str) -> Option<Choice> {
        Some(match s {
            "left" => Choice::Left,
            "right" => Choice::Right,
            "equal" => Choice::Equal,
            "cant_tell" => Choice::CantTell,
            _ => return None,
        })
    }
}

/// Which stored trajectory of a pair (`a` or `b`) was on the left.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum LeftIs {
    A,
    B,
}

impl LeftIs {
    pub fn as_str(self) -> &'static str {
        match self {
            LeftIs::A => "a",
            LeftIs::B => "b",
        }
    }
    pub fn parse(s: &str) -> Option<LeftIs> {
        match s {
            "a" => Some(LeftIs::A),
            "b" => Some(LeftIs::B),
            _ => None,
        }
    }
}

/// Where an assignment is (`assignments.state`, TEXT with these spellings).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AssignmentState {
    /// Leased to its labeler until `lease_until`.
    Open,
    /// Has a live label.
    Answered,
    /// The lease ran out before an answer; its slot went back to the pair.
    Expired,
}

/// A labeler's answer to one assignment, as parsed from the request.
#[derive(Clone, Debug)]
pub struct Submission {
    pub assignment: String,
    pub choice: Choice,
    /// The key that was pressed (as the browser names it).
    pub key: String,
    /// Milliseconds from both videos being ready to the key press.
    pub decision_ms: i64,
}

/// An assignment as the labeling page sees it: nothing in it tells the pair, the trajectories
/// or their order.
#[derive(Clone, Debug, Serialize, PartialEq, sqlx::FromRow)]
pub struct AssignmentView {
    pub id: String,
    pub lease_until: i64,
    /// A segment pair's shown steps `[segment_start, segment_end)` (the same on both sides).
    pub segment_start: Option<i64>,
    pub segment_end: Option<i64>,
}

/// The shown steps of assignment `public_id` (copied from its pair when leased).
async fn segment_of(
    conn: &mut Conn,
    public_id: &str,
) -> Result<(Option<i64>, Option<i64>), LabelError> {
    Ok(
        sqlx::query_as("SELECT segment_start, segment_end FROM assignments WHERE public_id = $1")
            .bind(public_id)
            .fetch_one(&mut *conn)
            .await?,
    )
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Receipt {
    pub assignment: String,
    pub choice: Choice,
    /// The same answer had already been recorded (a retried request): nothing new was written.
    pub replayed: bool,
}

/// Why a labeling request was refused; nothing was written.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LabelError {
    #[error("no assignment {0}")]
    NoSuchAssignment(String),
    #[error("assignment {0} belongs to another labeler")]
    Foreign(String),
    #[error("the lease on assignment {0} has expired; fetch a new pair")]
    Expired(String),
    #[error("assignment {assignment} was already answered '{previous}'; undo it first to change")]
    AlreadyAnswered {
        assignment: String,
        previous: String,
    },
    #[error("nothing to undo: no answer in the last {window_s} s")]
    NothingToUndo { window_s: u64 },
    #[error("internal error: {0}")]
    Internal(String),
    /// The database stayed locked by another process's writes (its `busy_timeout` ran out):
    /// contention, answered 503 with `Retry-After`, not a failure of the server.
    #[error("the database is busy with other writes ({0}); nothing was changed, try again")]
    Busy(String),
}

impl From<sqlx::Error> for LabelError {
    fn from(e: sqlx::Error) -> Self {
        if super::is_busy(&e) {
            return LabelError::Busy(e.to_string());
        }
        LabelError::Internal(e.to_string())
    }
}

impl From<StoreError> for LabelError {
    fn from(e: StoreError) -> Self {
        LabelError::Internal(e.to_string())
    }
}

/// Marks leases that ran out as expired (a trigger gives their slots back to the pairs).
pub async fn expire_leases(conn: &mut Conn, now: i64) -> Result<u64, sqlx::Error> {
    Ok(sqlx::query(
        "UPDATE assignments SET state = 'expired' WHERE state = 'open' AND lease_until < $1",
    )
    .bind(now)
    .execute(&mut *conn)
    .await?
    .rows_affected())
}

/// How far a repeat is kept from its original, per labeler: a pair is not handed out while
/// another pair of its group (an original and its repeats) is among the labeler's last
/// `pairs` assignments and was leased less than `ms` ago (so a repeat comes at least `pairs`
/// pairs or `ms` after its original, whichever is first).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RepeatGap {
    pub pairs: i64,
    pub ms: i64,
}

impl Default for RepeatGap {
    /// 20 pairs or 10 minutes.
    fn default() -> Self {
        RepeatGap {
            pairs: 20,
            ms: 600_000,
        }
    }
}

/// Tops the labeler's open assignments up to `want` (a current pair and the next ones, so the
/// page can preload) and returns them, oldest first. A labeler never gets a pair they already
/// hold or answered. Open pairs are taken by priority (highest first: what the current policy
/// would learn most from, set by `pairlab pairs score`; 0 until scored, see [`super::queue`]),
/// then by batch (oldest first) and, within a batch, in a random order fixed when the pair was
/// stored (`queue_key`), skipping pairs whose original or repeat the labeler saw recently
/// ([`RepeatGap`]).
pub async fn lease(
    conn: &mut Conn,
    rng: &mut impl Rng,
    labeler: i64,
    want: usize,
    now: i64,
    lease_ms: i64,
    gap: RepeatGap,
) -> Result<Vec<AssignmentView>, LabelError> {
    let mut held: Vec<AssignmentView> = sqlx::query_as(
        "SELECT public_id AS id, lease_until, segment_start, segment_end FROM assignments \
         WHERE labeler_id = $1 AND state = 'open' AND lease_until >= $2 \
         ORDER BY leased_at, assignments.id",
    )
    .bind(labeler)
    .bind(now)
    .fetch_all(&mut *conn)
    .await?;
    while held.len() < want {
        // The id comes from the OS-seeded thread generator, apart from the side draw, so
        // knowing ids says nothing about sides.
        let mut id = [0u8; 16];
        rand::RngCore::fill_bytes(&mut rand::rng(), &mut id);
        let left = if rng.random::<bool>() {
            LeftIs::A
        } else {
            LeftIs::B
        };
        let id = hex::encode(id);
        // Claim the first open pair this labeler has not touched and whose repeat group
        // (COALESCE(repeat_of, id)) is not among the labeler's recent pairs (the last
        // `gap.pairs` assignments that are also younger than `gap.ms`), in one statement; the
        // recent groups are an uncorrelated subquery, evaluated once, as is the labeler's
        // project's batches. The pair's segment is copied in and returned by the same statement.
        let claimed: Option<(Option<i64>, Option<i64>)> = sqlx::query_as(
            "INSERT INTO assignments (public_id, pair_id, labeler_id, left_is, state, leased_at, \
             lease_until, created_at, segment_start, segment_end) \
             SELECT $1, p.id, $2, $3, 'open', $4, $5, $4, p.segment_start, p.segment_end \
             FROM pairs p \
             WHERE p.ready = 1 AND p.taken < p.wanted \
             AND p.batch_id IN (SELECT b.id FROM batches b WHERE b.project_id = \
                                (SELECT project_id FROM labelers WHERE id = $2)) \
             AND NOT EXISTS (SELECT 1 FROM assignments a WHERE a.pair_id = p.id \
                             AND a.labeler_id = $2 AND a.state <> 'expired') \
             AND COALESCE(p.repeat_of, p.id) NOT IN \
                 (SELECT COALESCE(q.repeat_of, q.id) FROM \
                  (SELECT pair_id, leased_at FROM assignments WHERE labeler_id = $2 \
                   ORDER BY id DESC LIMIT $6) r JOIN pairs q ON q.id = r.pair_id \
                  WHERE r.leased_at > $7) \
             ORDER BY p.priority DESC, p.batch_id, p.queue_key LIMIT 1 \
             RETURNING segment_start, segment_end",
        )
        .bind(&id)
        .bind(labeler)
        .bind(left)
        .bind(now)
        .bind(now + lease_ms)
        .bind(gap.pairs)
        .bind(now - gap.ms)
        .fetch_optional(&mut *conn)
        .await?;
        let Some((segment_start, segment_end)) = claimed else {
            break;
        };
        held.push(AssignmentView {
            id,
            lease_until: now + lease_ms,
            segment_start,
            segment_end,
        });
    }
    Ok(held)
}

/// An assignment with its pair, as [`submit`] reads it.
#[derive(sqlx::FromRow)]
struct Answering {
    id: i64,
    pair_id: i64,
    labeler_id: i64,
    left_is: LeftIs,
    state: AssignmentState,
    lease_until: i64,
    traj_a: i64,
    traj_b: i64,
}

/// Records an answer. Retrying the same answer is a no-op that reports `replayed`.
pub async fn submit(
    conn: &mut Conn,
    labeler: i64,
    sub: &Submission,
    now: i64,
) -> Result<Receipt, LabelError> {
    let a: Answering = sqlx::query_as(
        "SELECT a.id, a.pair_id, a.labeler_id, a.left_is, a.state, a.lease_until, p.traj_a, \
         p.traj_b FROM assignments a JOIN pairs p ON p.id = a.pair_id WHERE a.public_id = $1",
    )
    .bind(&sub.assignment)
    .fetch_optional(&mut *conn)
    .await?
    .ok_or_else(|| LabelError::NoSuchAssignment(sub.assignment.clone()))?;
    if a.labeler_id != labeler {
        return Err(LabelError::Foreign(sub.assignment.clone()));
    }
    if a.state == AssignmentState::Answered {
        let previous: Choice = sqlx::query_scalar(
            "SELECT choice FROM labels WHERE assignment_id = $1 AND undone_at IS NULL",
        )
        .bind(a.id)
        .fetch_one(&mut *conn)
        .await?;
        return if previous == sub.choice {
            Ok(Receipt {
                assignment: sub.assignment.clone(),
                choice: sub.choice,
                replayed: true,
            })
        } else {
            Err(LabelError::AlreadyAnswered {
                assignment: sub.assignment.clone(),
                previous: previous.as_str().to_string(),
            })
        };
    }
    if a.state == AssignmentState::Expired || a.lease_until < now {
        return Err(LabelError::Expired(sub.assignment.clone()));
    }
    let (left_traj, right_traj) = match a.left_is {
        LeftIs::A => (a.traj_a, a.traj_b),
        LeftIs::B => (a.traj_b, a.traj_a),
    };
    let chosen = match sub.choice {
        Choice::Left => Some(left_traj),
        Choice::Right => Some(right_traj),
        Choice::Equal | Choice::CantTell => None,
    };
    sqlx::query(
        "INSERT INTO labels (assignment_id, pair_id, labeler_id, choice, left_is, chosen_traj, \
         key, decision_ms, created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)",
    )
    .bind(a.id)
    .bind(a.pair_id)
    .bind(labeler)
    .bind(sub.choice)
    .bind(a.left_is)
    .bind(chosen)
    .bind(&sub.key)
    .bind(sub.decision_ms)
    .bind(now)
    .execute(&mut *conn)
    .await?;
    Ok(Receipt {
        assignment: sub.assignment.clone(),
        choice: sub.choice,
        replayed: false,
    })
}

/// A labeler's last live label, as [`undo`] reads it.
#[derive(sqlx::FromRow)]
struct LastLabel {
    id: i64,
    assignment_id: i64,
    created_at: i64,
    public_id: String,
}

/// Takes back the labeler's last answer if it is younger than `window_ms`: the label is kept
/// but marked undone, and its assignment is open again (with a fresh lease) for the same
/// labeler. Returns that assignment.
pub async fn undo(
    conn: &mut Conn,
    labeler: i64,
    now: i64,
    window_ms: i64,
    lease_ms: i64,
) -> Result<AssignmentView, LabelError> {
    let last: Option<LastLabel> = sqlx::query_as(
        "SELECT l.id, l.assignment_id, l.created_at, a.public_id FROM labels l \
         JOIN assignments a ON a.id = l.assignment_id \
         WHERE l.labeler_id = $1 AND l.undone_at IS NULL ORDER BY l.id DESC LIMIT 1",
    )
    .bind(labeler)
    .fetch_optional(&mut *conn)
    .await?;
    let nothing = LabelError::NothingToUndo {
        window_s: (window_ms / 1000) as u64,
    };
    let Some(last) = last else {
        return Err(nothing);
    };
    if last.created_at < now - window_ms {
        return Err(nothing);
    }
    sqlx::query("UPDATE labels SET undone_at = $1 WHERE id = $2")
        .bind(now)
        .bind(last.id)
        .execute(&mut *conn)
        .await?;
    // Back to the front of the labeler's queue.
    sqlx::query(
        "UPDATE assignments SET state = 'open', leased_at = 0, lease_until = $1 WHERE id = $2",
    )
    .bind(now + lease_ms)
    .bind(last.assignment_id)
    .execute(&mut *conn)
    .await?;
    let (segment_start, segment_end) = segment_of(&mut *conn, &last.public_id).await?;
    Ok(AssignmentView {
        id: last.public_id,
        lease_until: now + lease_ms,
        segment_start,
        segment_end,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use crate::store::Pool;
    use rand::SeedableRng;
    use rand_chacha::ChaCha20Rng;
    use sqlx::pool::PoolConnection;

    use super::*;
    use crate::store::catalog::{self, NewBatch, NewPair, NewTrajectory};
    use crate::store::{auth, memory_pool};

    const LEASE: i64 = 60_000;
    const T0: i64 = 1_000_000;

    /// Labelers `ann` and `bob`, and `pairs` ready pairs (each wanting `wanted` labels, with
    /// a repeat each if `repeats`) over trajectories of returns 0, 1, 2, ...
    pub(crate) struct Fixture {
        pub pool: Pool,
        pub ann: i64,
        pub bob: i64,
        pub added: catalog::AddedBatch,
        pub rng: ChaCha20Rng,
    }

    pub(crate) async fn fixture(pairs: usize, wanted: u32, repeats: bool) -> Fixture {
        let pool = memory_pool().await;
        let ann = auth::create_labeler(&pool, "ann", auth::INVITE_TTL_MS, 1)
            .await
            .unwrap()
            .labeler
            .id;
        let bob = auth::create_labeler(&pool, "bob", auth::INVITE_TTL_MS, 1)
            .await
            .unwrap()
            .labeler
            .id;
        let trajectories = (0..2 * pairs)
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
                video: Some((format!("v{i}"), format!("p{i}"))),
            })
            .collect();
        let batch = NewBatch {
            project_id: 1,
            env_id: "Pusher-v5".into(),
            policy: "test".into(),
            policy_config: None,
            temperature: None,
            source: "unit test".into(),
            wanted,
            trajectories,
            pairs: (0..pairs)
                .map(|i| NewPair {
                    a: 2 * i,
                    b: 2 * i + 1,
                    seed: i as u64,
                    gold: false,
                    repeat: repeats,
                    segment: None,
                })
                .collect(),
            not_added: 0,
        };
        let added = catalog::add_batch(&pool, &batch).await.unwrap();
        Fixture {
            pool,
            ann,
            bob,
            added,
            rng: ChaCha20Rng::seed_from_u64(7),
        }
    }

    impl Fixture {
        async fn conn(&self) -> PoolConnection<crate::store::Db> {
            self.pool.acquire().await.unwrap()
        }
    }

    pub(crate) fn answer(assignment: &str, choice: Choice) -> Submission {
        Submission {
            assignment: assignment.to_string(),
            choice,
            key: "1".into(),
            decision_ms: 1234,
        }
    }

    async fn scalar(c: &mut Conn, sql: &str) -> i64 {
        sqlx::query_scalar(sql).fetch_one(&mut *c).await.unwrap()
    }

    #[tokio::test]
    async fn a_lease_tops_up_to_want_and_holds_what_it_leased() {
        let mut f = fixture(3, 1, false).await;
        let mut c = f.conn().await;
        let gap = RepeatGap::default();
        let held = lease(&mut c, &mut f.rng, f.ann, 2, T0, LEASE, gap)
            .await
            .unwrap();
        assert_eq!(held.len(), 2);
        assert!(held.iter().all(|a| a.lease_until == T0 + LEASE));
        assert_ne!(held[0].id, held[1].id);
        // Asking again hands back the same two, oldest first, and claims nothing new.
        let again = lease(&mut c, &mut f.rng, f.ann, 2, T0 + 1, LEASE, gap)
            .await
            .unwrap();
        assert_eq!(again, held);
        assert_eq!(
            scalar(&mut c, "SELECT CAST(SUM(taken) AS BIGINT) FROM pairs").await,
            2
        );
        // One label wanted per pair: bob gets the one pair left, no more.
        let bobs = lease(&mut c, &mut f.rng, f.bob, 2, T0, LEASE, gap)
            .await
            .unwrap();
        assert_eq!(bobs.len(), 1);
        assert_eq!(
            scalar(&mut c, "SELECT COUNT(*) FROM pairs WHERE taken < wanted").await,
            0
        );
    }

    #[tokio::test]
    async fn a_labeler_never_gets_a_pair_twice() {
        // Two labels wanted: both labelers may get the pair, each once.
        let mut f = fixture(1, 2, false).await;
        let mut c = f.conn().await;
        let gap = RepeatGap::default();
        let first = lease(&mut c, &mut f.rng, f.ann, 1, T0, LEASE, gap)
            .await
            .unwrap();
        submit(&mut c, f.ann, &answer(&first[0].id, Choice::Left), T0 + 10)
            .await
            .unwrap();
        let after = lease(&mut c, &mut f.rng, f.ann, 1, T0 + 20, LEASE, gap)
            .await
            .unwrap();
        assert!(after.is_empty(), "ann answered the only pair: {after:?}");
        let bobs = lease(&mut c, &mut f.rng, f.bob, 1, T0 + 20, LEASE, gap)
            .await
            .unwrap();
        assert_eq!(bobs.len(), 1);
    }

    #[tokio::test]
    async fn an_answer_records_the_chosen_trajectory_by_side() {
        let mut f = fixture(1, 1, false).await;
        let mut c = f.conn().await;
        let held = lease(
            &mut c,
            &mut f.rng,
            f.ann,
            1,
            T0,
            LEASE,
            RepeatGap::default(),
        )
        .await
        .unwrap();
        let receipt = submit(&mut c, f.ann, &answer(&held[0].id, Choice::Right), T0 + 5)
            .await
            .unwrap();
        assert_eq!(
            receipt,
            Receipt {
                assignment: held[0].id.clone(),
                choice: Choice::Right,
                replayed: false
            }
        );
        let left: LeftIs = sqlx::query_scalar("SELECT left_is FROM assignments")
            .fetch_one(&mut *c)
            .await
            .unwrap();
        let (ta, tb) = (f.added.trajectories[0], f.added.trajectories[1]);
        let right = if left == LeftIs::A { tb } else { ta };
        let (choice, chosen, side, state): (Choice, Option<i64>, LeftIs, AssignmentState) =
            sqlx::query_as(
                "SELECT l.choice, l.chosen_traj, l.left_is, a.state FROM labels l \
                 JOIN assignments a ON a.id = l.assignment_id",
            )
            .fetch_one(&mut *c)
            .await
            .unwrap();
        assert_eq!(
            (choice, chosen, side, state),
            (Choice::Right, Some(right), left, AssignmentState::Answered)
        );
        // A tie names no trajectory.
        let mut g = fixture(1, 1, false).await;
        let mut d = g.conn().await;
        let held = lease(
            &mut d,
            &mut g.rng,
            g.ann,
            1,
            T0,
            LEASE,
            RepeatGap::default(),
        )
        .await
        .unwrap();
        submit(&mut d, g.ann, &answer(&held[0].id, Choice::Equal), T0 + 5)
            .await
            .unwrap();
        assert_eq!(
            scalar(
                &mut d,
                "SELECT COUNT(*) FROM labels WHERE chosen_traj IS NULL"
            )
            .await,
            1
        );
    }

    #[tokio::test]
    async fn a_repeated_answer_replays_and_a_different_one_is_refused() {
        let mut f = fixture(1, 1, false).await;
        let mut c = f.conn().await;
        let held = lease(
            &mut c,
            &mut f.rng,
            f.ann,
            1,
            T0,
            LEASE,
            RepeatGap::default(),
        )
        .await
        .unwrap();
        let id = held[0].id.clone();
        submit(&mut c, f.ann, &answer(&id, Choice::Left), T0 + 5)
            .await
            .unwrap();
        let again = submit(&mut c, f.ann, &answer(&id, Choice::Left), T0 + 6)
            .await
            .unwrap();
        assert!(again.replayed);
        assert_eq!(scalar(&mut c, "SELECT COUNT(*) FROM labels").await, 1);
        let other = submit(&mut c, f.ann, &answer(&id, Choice::Right), T0 + 7).await;
        assert_eq!(
            other,
            Err(LabelError::AlreadyAnswered {
                assignment: id,
                previous: "left".into()
            })
        );
        assert_eq!(scalar(&mut c, "SELECT COUNT(*) FROM labels").await, 1);
    }

    #[tokio::test]
    async fn only_the_holder_may_answer_a_known_assignment() {
        let mut f = fixture(1, 1, false).await;
        let mut c = f.conn().await;
        let held = lease(
            &mut c,
            &mut f.rng,
            f.ann,
            1,
            T0,
            LEASE,
            RepeatGap::default(),
        )
        .await
        .unwrap();
        let id = held[0].id.clone();
        assert_eq!(
            submit(&mut c, f.bob, &answer(&id, Choice::Left), T0 + 5).await,
            Err(LabelError::Foreign(id.clone()))
        );
        assert_eq!(
            submit(&mut c, f.ann, &answer("nope", Choice::Left), T0 + 5).await,
            Err(LabelError::NoSuchAssignment("nope".into()))
        );
        assert_eq!(scalar(&mut c, "SELECT COUNT(*) FROM labels").await, 0);
    }

    #[tokio::test]
    async fn an_expired_lease_refuses_the_answer_and_frees_the_pair() {
        let mut f = fixture(1, 1, false).await;
        let mut c = f.conn().await;
        let gap = RepeatGap::default();
        let held = lease(&mut c, &mut f.rng, f.ann, 1, T0, LEASE, gap)
            .await
            .unwrap();
        let id = held[0].id.clone();
        let late = T0 + LEASE + 1;
        // Past its lease but not yet swept: still refused.
        assert_eq!(
            submit(&mut c, f.ann, &answer(&id, Choice::Left), late).await,
            Err(LabelError::Expired(id.clone()))
        );
        // The sweep takes only leases that ended before its time.
        assert_eq!(expire_leases(&mut c, T0 + LEASE).await.unwrap(), 0);
        assert_eq!(expire_leases(&mut c, late).await.unwrap(), 1);
        assert_eq!(
            submit(&mut c, f.ann, &answer(&id, Choice::Left), T0 + 10).await,
            Err(LabelError::Expired(id.clone())),
            "a swept lease stays expired"
        );
        assert_eq!(scalar(&mut c, "SELECT taken FROM pairs").await, 0);
        // The slot went back: bob gets the pair.
        let bobs = lease(&mut c, &mut f.rng, f.bob, 1, late, LEASE, gap)
            .await
            .unwrap();
        assert_eq!(bobs.len(), 1);
        assert_eq!(scalar(&mut c, "SELECT COUNT(*) FROM labels").await, 0);
    }

    #[tokio::test]
    async fn undo_reopens_the_last_answer_within_its_window() {
        let mut f = fixture(1, 1, false).await;
        let mut c = f.conn().await;
        let window = 30_000;
        assert_eq!(
            undo(&mut c, f.ann, T0, window, LEASE).await,
            Err(LabelError::NothingToUndo { window_s: 30 })
        );
        let held = lease(
            &mut c,
            &mut f.rng,
            f.ann,
            1,
            T0,
            LEASE,
            RepeatGap::default(),
        )
        .await
        .unwrap();
        let id = held[0].id.clone();
        submit(&mut c, f.ann, &answer(&id, Choice::Left), T0 + 5)
            .await
            .unwrap();
        let reopened = undo(&mut c, f.ann, T0 + 100, window, LEASE).await.unwrap();
        assert_eq!(
            reopened,
            AssignmentView {
                id: id.clone(),
                lease_until: T0 + 100 + LEASE,
                segment_start: None,
                segment_end: None,
            }
        );
        assert_eq!(
            scalar(
                &mut c,
                "SELECT COUNT(*) FROM labels WHERE undone_at IS NULL"
            )
            .await,
            0
        );
        // Open again: a different answer now goes in.
        let r = submit(&mut c, f.ann, &answer(&id, Choice::Right), T0 + 200)
            .await
            .unwrap();
        assert!(!r.replayed);
        // Too late to undo that one.
        assert_eq!(
            undo(&mut c, f.ann, T0 + 200 + window + 1, window, LEASE).await,
            Err(LabelError::NothingToUndo { window_s: 30 })
        );
        assert_eq!(
            scalar(
                &mut c,
                "SELECT COUNT(*) FROM labels WHERE undone_at IS NULL"
            )
            .await,
            1
        );
    }

    #[tokio::test]
    async fn a_repeat_waits_for_the_gap_after_its_original() {
        // One pair and its repeat: with the default gap the labeler gets only one of them.
        let mut f = fixture(1, 1, true).await;
        let mut c = f.conn().await;
        assert_eq!(f.added.repeats.len(), 1);
        let held = lease(
            &mut c,
            &mut f.rng,
            f.ann,
            2,
            T0,
            LEASE,
            RepeatGap::default(),
        )
        .await
        .unwrap();
        assert_eq!(held.len(), 1);
        // Once the original is older than the gap's time, the repeat comes.
        let gap = RepeatGap { pairs: 20, ms: 10 };
        let later = lease(&mut c, &mut f.rng, f.ann, 2, T0 + 11, LEASE, gap)
            .await
            .unwrap();
        assert_eq!(later.len(), 2);
    }

    #[test]
    fn spellings_match_the_schema() {
        for (c, s) in [
            (Choice::Left, "\"left\""),
            (Choice::CantTell, "\"cant_tell\""),
        ] {
            assert_eq!(serde_json::to_string(&c).unwrap(), s);
            assert_eq!(format!("\"{}\"", c.as_str()), s);
        }
        assert_eq!(
            serde_json::to_string(&AssignmentState::Expired).unwrap(),
            "\"expired\""
        );
    }
}

crate::sql_text!(Choice { Left => "left", Right => "right", Equal => "equal", CantTell => "cant_tell" });

crate::sql_text!(LeftIs { A => "a", B => "b" });

crate::sql_text!(AssignmentState { Open => "open", Answered => "answered", Expired => "expired" });
