//! The event stream (`GET /api/v1/events`, server-sent events): a job changing (state,
//! progress, stage), a project's label count moving, a loop's round changing stage or ending,
//! a loop changing state. One watcher per server looks every second, only while someone
//! listens, with a few cheap reads ([`crate::store::events`]), and broadcasts what changed;
//! every open admin page listens instead of reloading everything every second.

use std::collections::BTreeMap;
use std::time::Duration;

use serde::Serialize;
use tokio::sync::{broadcast, watch};

use crate::store::events as db;
use crate::store::jobs::JobState;
use crate::store::loops::{LoopState, Outcome, Stage};
use crate::store::{Store, StoreError, now_ms};

/// One event: its `type` names it (also the SSE event name).
#[derive(Clone, Debug, PartialEq, Serialize, utoipa::ToSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Event {
    /// A job was queued, moved or ended.
    Job {
        id: i64,
        kind: String,
        state: JobState,
        progress: f64,
        stage: Option<String>,
    },
    /// A project's live label count changed (an answer, an undo).
    Labels { project_id: i64, labels: i64 },
    /// A loop's round began, changed stage or ended (`outcome`).
    Round {
        loop_id: i64,
        round: i64,
        stage: Stage,
        outcome: Option<Outcome>,
    },
    /// A loop was started, paused, resumed, stopped or finished.
    Loop { id: i64, state: LoopState },
}

impl Event {
    pub fn name(&self) -> &'static str {
        match self {
            Event::Job { .. } => "job",
            Event::Labels { .. } => "labels",
            Event::Round { .. } => "round",
            Event::Loop { .. } => "loop",
        }
    }
}

/// The server's broadcast of events and the signal that ends every stream at shutdown.
#[derive(Clone)]
pub struct Events {
    tx: broadcast::Sender<Event>,
    stop: watch::Receiver<bool>,
    stop_tx: std::sync::Arc<watch::Sender<bool>>,
}

impl Default for Events {
    fn default() -> Self {
        let (tx, _) = broadcast::channel(1024);
        let (stop_tx, stop) = watch::channel(false);
        Events {
            tx,
            stop,
            stop_tx: std::sync::Arc::new(stop_tx),
        }
    }
}

impl Events {
    pub fn subscribe(&self) -> (broadcast::Receiver<Event>, watch::Receiver<bool>) {
        (self.tx.subscribe(), self.stop.clone())
    }

    /// Ends every stream (the server is shutting down: open streams would hold it).
    pub fn close(&self) {
        let _ = self.stop_tx.send(true);
    }

    /// Looks every `every` while someone listens and broadcasts what changed; runs until
    /// [`Events::close`].
    pub fn spawn_watcher(&self, store: Store, every: Duration) {
        let events = self.clone();
        tokio::spawn(async move {
            let mut last: Option<Snapshot> = None;
            let mut stop = events.stop.clone();
            let mut t = tokio::time::interval(every);
            t.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tokio::select! {
                    _ = t.tick() => {}
                    _ = stop.changed() => break,
                }
                if events.tx.receiver_count() == 0 {
                    // Nobody listens: nothing is read, and a new listener starts afresh.
                    last = None;
                    continue;
                }
                match Snapshot::read(&store, last.as_ref()).await {
                    Ok(now) => {
                        for e in now.changes_since(last.as_ref()) {
                            let _ = events.tx.send(e);
                        }
                        last = Some(now);
                    }
                    Err(e) => tracing::warn!("events: {e}"),
                }
            }
        });
    }
}

/// What one look saw.
#[derive(Default)]
struct Snapshot {
    jobs: BTreeMap<i64, db::JobNow>,
    label_mark: i64,
    labels: BTreeMap<i64, i64>,
    rounds: BTreeMap<i64, db::RoundNow>,
    loops: BTreeMap<i64, LoopState>,
}

/// Jobs that ended this long ago are still reported (a look may come just after the end).
const ENDED_MS: i64 = 10_000;

impl Snapshot {
    async fn read(store: &Store, last: Option<&Snapshot>) -> Result<Snapshot, StoreError> {
        let pool = &store.read;
        let jobs = db::jobs(pool, now_ms() - ENDED_MS)
            .await?
            .into_iter()
            .map(|j| (j.id, j))
            .collect();
        let label_mark = db::label_mark(pool).await?;
        // The per-project counts are read again only when a label came (an undo alone shows at
        // the next answer).
        let labels = match last {
            Some(l) if l.label_mark == label_mark => l.labels.clone(),
            _ => db::labels_per_project(pool).await?.into_iter().collect(),
        };
        let rounds = db::rounds(pool)
            .await?
            .into_iter()
            .map(|r| (r.id, r))
            .collect();
        let loops = db::loops(pool).await?.into_iter().collect();
        Ok(Snapshot {
            jobs,
            label_mark,
            labels,
            rounds,
            loops,
        })
    }

    /// Everything that differs from `last` (everything, for a first look).
    fn changes_since(&self, last: Option<&Snapshot>) -> Vec<Event> {
        let empty = Snapshot::default();
        let last = last.unwrap_or(&empty);
        let mut out = Vec::new();
        for (id, j) in &self.jobs {
            if last.jobs.get(id) != Some(j) {
                out.push(Event::Job {
                    id: *id,
                    kind: j.kind.clone(),
                    state: j.state,
                    progress: j.progress,
                    stage: j.stage.clone(),
                });
            }
        }
        for (p, n) in &self.labels {
            if last.labels.get(p) != Some(n) {
                out.push(Event::Labels {
                    project_id: *p,
                    labels: *n,
                });
            }
        }
        for (id, r) in &self.rounds {
            if last.rounds.get(id) != Some(r) {
                out.push(Event::Round {
                    loop_id: r.loop_id,
                    round: r.round,
                    stage: r.stage,
                    outcome: r.outcome,
                });
            }
        }
        for (id, s) in &self.loops {
            if last.loops.get(id) != Some(s) {
                out.push(Event::Loop { id: *id, state: *s });
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(id: i64, state: JobState, progress: f64) -> db::JobNow {
        db::JobNow {
            id,
            kind: "train_dpo".into(),
            state,
            progress,
            stage: None,
        }
    }

    #[test]
    fn only_what_changed_is_reported() {
        let mut a = Snapshot::default();
        a.jobs.insert(1, job(1, JobState::Running, 0.5));
        a.jobs.insert(2, job(2, JobState::Queued, 0.0));
        a.labels.insert(1, 10);
        a.loops.insert(1, LoopState::Running);
        // A first look reports everything.
        assert_eq!(a.changes_since(None).len(), 4);
        let mut b = Snapshot::default();
        b.jobs.insert(1, job(1, JobState::Running, 0.6));
        b.jobs.insert(2, job(2, JobState::Queued, 0.0));
        b.labels.insert(1, 10);
        b.labels.insert(2, 1);
        b.loops.insert(1, LoopState::Paused);
        let c = b.changes_since(Some(&a));
        assert_eq!(
            c,
            vec![
                Event::Job {
                    id: 1,
                    kind: "train_dpo".into(),
                    state: JobState::Running,
                    progress: 0.6,
                    stage: None
                },
                Event::Labels {
                    project_id: 2,
                    labels: 1
                },
                Event::Loop {
                    id: 1,
                    state: LoopState::Paused
                },
            ]
        );
        assert!(b.changes_since(Some(&b)).is_empty());
    }
}
