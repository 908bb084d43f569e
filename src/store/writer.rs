//! The single database writer for labeling traffic: requests queue on a channel; the writer
//! takes everything waiting (up to `max_batch`), runs it in one transaction, commits (one WAL
//! fsync) and only then answers each request. A refused request writes nothing
//! ([`super::labels`] checks before it writes); if the commit itself fails, every request of
//! the batch gets the error and nothing of it is kept.

use std::time::Duration;

use crate::store::Conn;
use rand::SeedableRng;
use rand_chacha::ChaCha20Rng;
use tokio::sync::{mpsc, oneshot};

use super::labels::{self, AssignmentView, LabelError, Receipt, Submission};
use super::now_ms;

#[derive(Clone, Debug)]
pub struct WriterConfig {
    /// How long a leased pair stays with a labeler before it returns to the queue.
    pub lease: Duration,
    /// How long after answering a labeler may still undo.
    pub undo_window: Duration,
    /// Seed of the side draw (a ChaCha20 CSPRNG); `None`: from the OS. Recorded in the log.
    pub seed: Option<u64>,
    pub max_batch: usize,
    /// How far repeats are kept from their originals.
    pub repeat_gap: super::labels::RepeatGap,
}

impl Default for WriterConfig {
    fn default() -> Self {
        WriterConfig {
            lease: Duration::from_secs(300),
            undo_window: Duration::from_secs(30),
            seed: None,
            max_batch: 512,
            repeat_gap: Default::default(),
        }
    }
}

type Reply<T> = oneshot::Sender<Result<T, LabelError>>;

enum Cmd {
    Lease {
        labeler: i64,
        want: usize,
        reply: Reply<Vec<AssignmentView>>,
    },
    Submit {
        labeler: i64,
        sub: Submission,
        refill: usize,
        reply: Reply<(Receipt, Vec<AssignmentView>)>,
    },
    Undo {
        labeler: i64,
        reply: Reply<AssignmentView>,
    },
}

enum Done {
    Lease(
        Reply<Vec<AssignmentView>>,
        Result<Vec<AssignmentView>, LabelError>,
    ),
    Submit(
        Reply<(Receipt, Vec<AssignmentView>)>,
        Result<(Receipt, Vec<AssignmentView>), LabelError>,
    ),
    Undo(Reply<AssignmentView>, Result<AssignmentView, LabelError>),
}

impl Done {
    fn fail(self, e: &LabelError) -> Done {
        match self {
            Done::Lease(r, _) => Done::Lease(r, Err(e.clone_msg())),
            Done::Submit(r, _) => Done::Submit(r, Err(e.clone_msg())),
            Done::Undo(r, _) => Done::Undo(r, Err(e.clone_msg())),
        }
    }
    fn send(self) {
        // A requester that went away (client disconnected) just misses its answer; what was
        // committed stays committed and a retry replays it.
        match self {
            Done::Lease(r, v) => drop(r.send(v)),
            Done::Submit(r, v) => drop(r.send(v)),
            Done::Undo(r, v) => drop(r.send(v)),
        }
    }
}

impl LabelError {
    fn clone_msg(&self) -> LabelError {
        match self {
            LabelError::Busy(m) => LabelError::Busy(m.clone()),
            e => LabelError::Internal(e.to_string()),
        }
    }
}

/// Handle to the writer task.
#[derive(Clone)]
pub struct Writer {
    tx: mpsc::Sender<Cmd>,
}

impl Writer {
    pub fn start(conn: Conn, config: WriterConfig) -> Writer {
        let (tx, rx) = mpsc::channel(4096);
        // A fixed seed (tests) makes the side draws reproducible; otherwise the generator is
        // seeded with 256 bits from the OS and the seed is never seen.
        let rng = match config.seed {
            Some(seed) => {
                tracing::warn!(
                    seed,
                    "side draws use a fixed seed: reproducible, predictable"
                );
                ChaCha20Rng::seed_from_u64(seed)
            }
            None => ChaCha20Rng::from_os_rng(),
        };
        // Its own thread and runtime: each of a batch's queries is a round trip to SQLite's
        // worker thread, and on the shared runtime every wake-up would queue behind the HTTP
        // tasks (measured: p99 of an answer 106 ms shared, see docs/perf.md).
        let spawned = std::thread::Builder::new()
            .name("pairlab-writer".into())
            .spawn(move || {
                match tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                {
                    Ok(rt) => rt.block_on(run(conn, rx, config, rng)),
                    Err(e) => tracing::error!("the database writer cannot start: {e}"),
                }
            });
        if let Err(e) = spawned {
            tracing::error!("the database writer cannot start: {e}");
        }
        Writer { tx }
    }

    async fn call<T>(&self, make: impl FnOnce(Reply<T>) -> Cmd) -> Result<T, LabelError> {
        let (reply, rx) = oneshot::channel();
        self.tx
            .send(make(reply))
            .await
            .map_err(|_| LabelError::Internal("the database writer has stopped".into()))?;
        rx.await
            .map_err(|_| LabelError::Internal("the database writer has stopped".into()))?
    }

    pub async fn lease(
        &self,
        labeler: i64,
        want: usize,
    ) -> Result<Vec<AssignmentView>, LabelError> {
        self.call(|reply| Cmd::Lease {
            labeler,
            want,
            reply,
        })
        .await
    }

    /// Records an answer and, in the same transaction, tops the labeler's queue back up to
    /// `refill` (so the page needs one round trip per answer); returns the receipt and what
    /// the labeler now holds.
    pub async fn submit(
        &self,
        labeler: i64,
        sub: Submission,
        refill: usize,
    ) -> Result<(Receipt, Vec<AssignmentView>), LabelError> {
        self.call(|reply| Cmd::Submit {
            labeler,
            sub,
            refill,
            reply,
        })
        .await
    }

    pub async fn undo(&self, labeler: i64) -> Result<AssignmentView, LabelError> {
        self.call(|reply| Cmd::Undo { labeler, reply }).await
    }
}

async fn run(
    mut conn: Conn,
    mut rx: mpsc::Receiver<Cmd>,
    config: WriterConfig,
    mut rng: ChaCha20Rng,
) {
    let lease_ms = config.lease.as_millis() as i64;
    let gap = config.repeat_gap;
    let undo_ms = config.undo_window.as_millis() as i64;
    let mut last_sweep = 0i64;
    let mut batch = Vec::with_capacity(config.max_batch);
    while rx.recv_many(&mut batch, config.max_batch).await > 0 {
        let now = now_ms();
        let started = std::time::Instant::now();
        let requests = batch.len();
        let mut done = Vec::with_capacity(batch.len());
        let begun = sqlx::raw_sql(super::Backend::of_conn(&conn).begin_write())
            .execute(&mut conn)
            .await;
        if let Err(e) = begun {
            // Another process holding the write lock past the busy timeout is contention.
            let e = if super::is_busy(&e) {
                LabelError::Busy(format!("begin: {e}"))
            } else {
                LabelError::Internal(format!("begin: {e}"))
            };
            for cmd in batch.drain(..) {
                placeholder(cmd).fail(&e).send();
            }
            continue;
        }
        let mut failed: Option<LabelError> = None;
        if now - last_sweep >= 1000 {
            match labels::expire_leases(&mut conn, now).await {
                Ok(_) => last_sweep = now,
                Err(e) => failed = Some(e.into()),
            }
        }
        for cmd in batch.drain(..) {
            if failed.is_some() {
                done.push(placeholder(cmd));
                continue;
            }
            let d = match cmd {
                Cmd::Lease {
                    labeler,
                    want,
                    reply,
                } => Done::Lease(
                    reply,
                    labels::lease(&mut conn, &mut rng, labeler, want, now, lease_ms, gap).await,
                ),
                Cmd::Submit {
                    labeler,
                    sub,
                    refill,
                    reply,
                } => {
                    let r = match labels::submit(&mut conn, labeler, &sub, now).await {
                        Ok(receipt) => {
                            labels::lease(&mut conn, &mut rng, labeler, refill, now, lease_ms, gap)
                                .await
                                .map(|held| (receipt, held))
                        }
                        Err(e) => Err(e),
                    };
                    Done::Submit(reply, r)
                }
                Cmd::Undo { labeler, reply } => Done::Undo(
                    reply,
                    labels::undo(&mut conn, labeler, now, undo_ms, lease_ms).await,
                ),
            };
            // A database error (not a refusal) poisons the batch: roll it all back.
            let internal = match &d {
                Done::Lease(_, Err(e @ (LabelError::Internal(_) | LabelError::Busy(_))))
                | Done::Submit(_, Err(e @ (LabelError::Internal(_) | LabelError::Busy(_))))
                | Done::Undo(_, Err(e @ (LabelError::Internal(_) | LabelError::Busy(_)))) => {
                    Some(e.clone_msg())
                }
                _ => None,
            };
            if internal.is_some() {
                failed = internal;
            }
            done.push(d);
        }
        let end = match &failed {
            None => sqlx::query("COMMIT").execute(&mut conn).await.err(),
            Some(_) => sqlx::query("ROLLBACK").execute(&mut conn).await.err(),
        };
        if let Some(e) = end {
            tracing::error!("writer commit/rollback failed: {e}");
            let _ = sqlx::query("ROLLBACK").execute(&mut conn).await;
            failed = Some(if super::is_busy(&e) {
                LabelError::Busy(format!("commit: {e}"))
            } else {
                LabelError::Internal(format!("commit: {e}"))
            });
        }
        tracing::debug!(
            requests = requests,
            ms = started.elapsed().as_secs_f64() * 1e3,
            "write batch committed"
        );
        match failed {
            None => done.into_iter().for_each(Done::send),
            Some(e) => {
                tracing::error!("write batch rolled back: {e}");
                done.into_iter().for_each(|d| d.fail(&e).send())
            }
        }
    }
}

/// A command's reply slot with no result yet (for batches that fail as a whole).
fn placeholder(cmd: Cmd) -> Done {
    let e = || LabelError::Internal("not run".into());
    match cmd {
        Cmd::Lease { reply, .. } => Done::Lease(reply, Err(e())),
        Cmd::Submit { reply, .. } => Done::Submit(reply, Err(e())),
        Cmd::Undo { reply, .. } => Done::Undo(reply, Err(e())),
    }
}
