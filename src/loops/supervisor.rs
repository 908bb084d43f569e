//! The loops' supervisor: a task of the server that, every tick, takes the next step of each
//! running loop's latest round (see [`super`] for the steps). It only reads rows and queues
//! jobs; the job workers do the work, off the async runtime. Started by
//! [`crate::app::Application::run_until_stopped`]; one per database (the server's).

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde_json::Value;

use super::{LoopConfig, PAIR_SEEDS, new_labels};
use crate::data::evaluation::Paired;
use crate::jobs::kinds::{GeneratePairs, ScoreQueue, TrainDpo};
use crate::jobs::limits::Machine;
use crate::jobs::{JobSpec, ctx::FinalEval};
use crate::project::dataset::Sources;
use crate::rollout::PolicyChoice;
use crate::store::jobs::{self as jobs_db, JobRow, JobState};
use crate::store::loops::{self as db, LoopRow, LoopState, Outcome, RoundEnd, RoundRow, Stage};
use crate::store::{Store, StoreError, projects};

/// Times a stage's job is queued again after failing before the loop pauses.
pub const RETRIES: i64 = 2;

/// How often the supervisor looks (`PAIRLAB_LOOP_TICK_MS`, default 2,000 ms).
pub fn tick_every() -> Duration {
    let ms = std::env::var("PAIRLAB_LOOP_TICK_MS")
        .ok()
        .and_then(|s| s.parse::<u64>().ok())
        .filter(|&ms| ms > 0)
        .unwrap_or(2_000);
    Duration::from_millis(ms)
}

/// Runs the supervisor until the process ends.
pub fn spawn(store: Store, data: PathBuf) {
    let every = tick_every();
    tokio::spawn(async move {
        let mut t = tokio::time::interval(every);
        t.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            t.tick().await;
            if let Err(e) = tick(&store, &data).await {
                tracing::warn!("loops: {e}");
            }
        }
    });
}

/// One pass over the running loops.
pub async fn tick(store: &Store, data: &Path) -> Result<(), StoreError> {
    for l in db::list(&store.read, Some(LoopState::Running)).await? {
        if let Err(e) = advance(store, data, &l).await {
            match e {
                Step::Pause(reason) => {
                    tracing::warn!("loop {} paused: {reason}", l.id);
                    db::set_state(
                        &store.write,
                        l.id,
                        &[LoopState::Running],
                        LoopState::Paused,
                        Some(&reason),
                    )
                    .await?;
                }
                Step::Store(e) => tracing::warn!("loop {}: {e}", l.id),
            }
        }
    }
    Ok(())
}

/// Why a step was not taken: the loop must pause (the reason is shown), or the database
/// failed (tried again next tick).
enum Step {
    Pause(String),
    Store(StoreError),
}

impl From<StoreError> for Step {
    fn from(e: StoreError) -> Step {
        Step::Store(e)
    }
}

/// The state a stage's job is in.
enum JobNow {
    Waiting,
    Succeeded(JobRow),
    Failed(JobRow),
}

async fn job_now(store: &Store, id: i64) -> Result<JobNow, Step> {
    let j = jobs_db::get(&store.read, id)
        .await?
        .ok_or_else(|| Step::Pause(format!("job {id} is gone")))?;
    Ok(match j.state {
        JobState::Queued | JobState::Running => JobNow::Waiting,
        JobState::Succeeded => JobNow::Succeeded(j),
        JobState::Failed | JobState::Cancelled => JobNow::Failed(j),
    })
}

/// Checks a spec as the jobs API does and returns its stored form.
fn checked(spec: &JobSpec, data: &Path) -> Result<(&'static str, Value), Step> {
    spec.check(&Machine::read(data))
        .map_err(|e| Step::Pause(format!("the {} job was refused: {e}", spec.kind())))?;
    let stored = serde_json::to_value(spec)
        .map_err(|e| Step::Pause(format!("the {} job's parameters: {e}", spec.kind())))?;
    Ok((spec.kind(), stored["params"].clone()))
}

/// Pairs one `generate_pairs` job of a loop makes at most: a round's pairs come in jobs this
/// size, so labelers start on the first ones while the rest render (a whole round's 380
/// Pusher pairs take 300-400 s to render here; docs/results.md).
pub const PAIRS_PER_JOB: usize = 40;

/// `n` of the round's pairs: visible pairs from the parent, rendered, seeds after the
/// project's pairs.
async fn pairs_spec(
    store: &Store,
    l: &LoopRow,
    c: &LoopConfig,
    parent: &str,
    n: usize,
) -> Result<JobSpec, Step> {
    let project = projects::by_id(&store.read, l.project_id)
        .await?
        .ok_or_else(|| Step::Pause(format!("project {} is gone", l.project_id)))?;
    let env = crate::policy::read_config(Path::new(parent))
        .map_err(|e| Step::Pause(format!("the policy {parent:?}: {e}")))?
        .env_id;
    let stored = projects_pairs(store, l.project_id).await?;
    Ok(JobSpec::GeneratePairs(GeneratePairs {
        policy: PolicyChoice::Checkpoint(parent.into()),
        env,
        pairs: n,
        temperature: c.temperature,
        seed: PAIR_SEEDS + stored as u64,
        render: true,
        project: Some(project.name),
        visible: true,
        ..Default::default()
    }))
}

/// The labels each pair of the loop's project wants.
async fn labels_per_pair(store: &Store, l: &LoopRow) -> Result<i64, Step> {
    Ok(projects::by_id(&store.read, l.project_id)
        .await?
        .ok_or_else(|| Step::Pause(format!("project {} is gone", l.project_id)))?
        .labels_per_pair)
}

async fn projects_pairs(store: &Store, project: i64) -> Result<i64, StoreError> {
    db::project_pairs(&store.read, project).await
}

fn score_spec(l: &LoopRow, c: &LoopConfig, parent: &str) -> JobSpec {
    JobSpec::ScoreQueue(ScoreQueue {
        project: l.project.clone(),
        strategy: c.strategy,
        policy: Some(parent.to_string()),
        seed: l.id as u64,
    })
}

fn train_spec(l: &LoopRow, c: &LoopConfig, parent: &str, upto: i64) -> JobSpec {
    JobSpec::TrainDpo(TrainDpo {
        base: parent.to_string(),
        dpo: c.dpo.clone(),
        labels: Sources::Human,
        project: Some(l.project.clone()),
        labels_upto: Some(upto),
        also_against: Some(l.base.clone()),
        final_eval: FinalEval {
            episodes: c.eval_episodes,
            seed: c.eval_seed,
        },
        ..Default::default()
    })
}

/// Queues the failed job's spec again as the stage's job, or pauses the loop after
/// [`RETRIES`] retries; a cancelled job pauses it at once (someone meant it to stop; resuming
/// runs it again, [`requeue`]).
async fn retry(store: &Store, data: &Path, r: &RoundRow, failed: &JobRow) -> Result<(), Step> {
    let why = failed.error.as_deref().unwrap_or(failed.state.as_str());
    if failed.state == JobState::Cancelled {
        return Err(Step::Pause(format!(
            "round {}: its {} job {} was cancelled; resume the loop to run it again",
            r.round, failed.kind, failed.id
        )));
    }
    if r.retries >= RETRIES {
        return Err(Step::Pause(format!(
            "round {}: its {} job {} failed {} times; the last: {why}",
            r.round,
            failed.kind,
            failed.id,
            r.retries + 1
        )));
    }
    let spec = JobSpec::from_row(failed)
        .map_err(|e| Step::Pause(format!("job {} no longer parses: {e}", failed.id)))?;
    let (kind, params) = checked(&spec, data)?;
    if let Some(j) = db::queue_stage_job(
        &store.write,
        r.id,
        r.stage,
        r.stage,
        kind,
        &params,
        Some(failed.id),
    )
    .await?
    {
        tracing::info!(
            "round {} of loop {}: {} job {} failed ({why}); queued again as job {j}",
            r.round,
            r.loop_id,
            failed.kind,
            failed.id
        );
    }
    Ok(())
}

/// Resuming a loop whose round's job failed or was cancelled: the job is queued again, its
/// retries counted from zero.
pub async fn requeue(store: &Store, data: &Path, loop_id: i64) -> Result<Option<i64>, String> {
    let r = db::last_round(&store.read, loop_id)
        .await
        .map_err(|e| e.to_string())?;
    let Some(r) = r else { return Ok(None) };
    let Some(j) = r.stage_job() else {
        return Ok(None);
    };
    let job = jobs_db::get(&store.read, j)
        .await
        .map_err(|e| e.to_string())?
        .ok_or_else(|| format!("job {j} is gone"))?;
    if !matches!(job.state, JobState::Failed | JobState::Cancelled) {
        return Ok(None);
    }
    let spec = JobSpec::from_row(&job).map_err(|e| format!("job {j} no longer parses: {e}"))?;
    let (kind, params) = checked(&spec, data).map_err(|e| match e {
        Step::Pause(m) => m,
        Step::Store(e) => e.to_string(),
    })?;
    let queued = db::queue_stage_job(&store.write, r.id, r.stage, r.stage, kind, &params, Some(j))
        .await
        .map_err(|e| e.to_string())?;
    db::reset_retries(&store.write, r.id)
        .await
        .map_err(|e| e.to_string())?;
    Ok(queued)
}

/// Takes the next step of the loop's latest round, if one is due.
async fn advance(store: &Store, data: &Path, l: &LoopRow) -> Result<(), Step> {
    let c: LoopConfig = serde_json::from_str(&l.config_json)
        .map_err(|e| Step::Pause(format!("the loop's settings no longer parse: {e}")))?;
    let Some(r) = db::last_round(&store.read, l.id).await? else {
        return Err(Step::Pause("the loop has no round".into()));
    };
    match r.stage {
        Stage::Pairs => match r.pairs_job {
            None => {
                let total = c.pairs(labels_per_pair(store, l).await?);
                let spec = pairs_spec(store, l, &c, &r.parent, total.min(PAIRS_PER_JOB)).await?;
                let (kind, params) = checked(&spec, data)?;
                db::queue_stage_job(
                    &store.write,
                    r.id,
                    Stage::Pairs,
                    Stage::Pairs,
                    kind,
                    &params,
                    None,
                )
                .await?;
            }
            Some(j) => match job_now(store, j).await? {
                JobNow::Waiting => {}
                JobNow::Failed(job) => retry(store, data, &r, &job).await?,
                JobNow::Succeeded(_) => {
                    let (kind, params) = checked(&score_spec(l, &c, &r.parent), data)?;
                    db::queue_stage_job(
                        &store.write,
                        r.id,
                        Stage::Pairs,
                        Stage::Scoring,
                        kind,
                        &params,
                        None,
                    )
                    .await?;
                }
            },
        },
        Stage::Scoring => {
            let j = r
                .score_job
                .ok_or_else(|| Step::Pause("scoring without its job".into()))?;
            match job_now(store, j).await? {
                JobNow::Waiting => {}
                JobNow::Failed(job) => retry(store, data, &r, &job).await?,
                JobNow::Succeeded(_) => {
                    db::set_stage(&store.write, r.id, Stage::Scoring, Stage::Labeling).await?;
                }
            }
        }
        Stage::Labeling => {
            let (usable, mark) =
                new_labels(&store.read, l.project_id, r.labels_after, None).await?;
            if usable >= c.labels_per_round {
                let (kind, params) = checked(&train_spec(l, &c, &r.parent, mark), data)?;
                // Every usable label up to the mark, this round's and the earlier rounds'.
                let (used, _) = new_labels(&store.read, l.project_id, 0, Some(mark)).await?;
                db::queue_training(
                    &store.write,
                    r.id,
                    Stage::Labeling,
                    mark,
                    used as i64,
                    kind,
                    &params,
                    None,
                )
                .await?;
            } else {
                refill(store, data, l, &c, &r, usable).await?;
            }
        }
        Stage::Training => {
            let j = r
                .train_job
                .ok_or_else(|| Step::Pause("training without its job".into()))?;
            match job_now(store, j).await? {
                JobNow::Waiting => {}
                JobNow::Failed(job) => retry(store, data, &r, &job).await?,
                JobNow::Succeeded(job) => decide(store, l, &c, &r, &job).await?,
            }
        }
        Stage::Done => {
            // The last round ended but the loop was not marked (an older write): finish it.
            db::set_state(
                &store.write,
                l.id,
                &[LoopState::Running],
                LoopState::Finished,
                None,
            )
            .await?;
        }
    }
    Ok(())
}

/// Makes the rest of the round's pairs while labelers work on the first ones, and tops the
/// queue up after that: when fewer label slots are open than the labels the round still needs
/// (and at least half a round), more pairs from the parent; each job's pairs then scored; one
/// job at a time. A top-up that fails is left (the next one is tried when due).
async fn refill(
    store: &Store,
    data: &Path,
    l: &LoopRow,
    c: &LoopConfig,
    r: &RoundRow,
    usable: usize,
) -> Result<(), Step> {
    let last = match r.refill_job {
        Some(j) => Some(
            jobs_db::get(&store.read, j)
                .await?
                .ok_or_else(|| Step::Pause(format!("job {j} is gone")))?,
        ),
        None => None,
    };
    if let Some(j) = &last {
        if !j.state.is_final() {
            return Ok(());
        }
        if j.kind == "generate_pairs" && j.state == JobState::Succeeded {
            let (kind, params) = checked(&score_spec(l, c, &r.parent), data)?;
            db::queue_refill(&store.write, r.id, Some(j.id), kind, &params).await?;
            return Ok(());
        }
    }
    // The round's pairs not all made yet (they come in jobs of PAIRS_PER_JOB), or the queue
    // running low: the next job.
    let total = c.pairs(labels_per_pair(store, l).await?);
    let made = db::pairs_since(&store.read, l.project_id, r.created_at).await? as usize;
    let needed = c.labels_per_round.saturating_sub(usable);
    let low = needed.max(c.labels_per_round / 2) as i64;
    let n = if made < total {
        (total - made).min(PAIRS_PER_JOB)
    } else if db::open_slots(&store.read, l.project_id).await? < low {
        PAIRS_PER_JOB
    } else {
        return Ok(());
    };
    let spec = pairs_spec(store, l, c, &r.parent, n).await?;
    let (kind, params) = checked(&spec, data)?;
    if let Some(j) = db::queue_refill(&store.write, r.id, r.refill_job, kind, &params).await? {
        tracing::info!(
            "round {} of loop {}: the queue is running low; job {j} adds pairs",
            r.round,
            l.id
        );
    }
    Ok(())
}

/// A training round's end: promoted when the paired interval against the parent is above
/// `min_gain`, kept otherwise; the next round opened or the loop finished.
async fn decide(
    store: &Store,
    l: &LoopRow,
    c: &LoopConfig,
    r: &RoundRow,
    job: &JobRow,
) -> Result<(), Step> {
    let checkpoint = db::job_artifact(&store.read, job.id, "checkpoint")
        .await?
        .ok_or_else(|| Step::Pause(format!("DPO job {} left no checkpoint", job.id)))?;
    let paired_json = job
        .metrics
        .as_ref()
        .and_then(|m| m.get("summary"))
        .and_then(|s| s.get("paired"))
        .cloned();
    // Against the loop's base on the same seeds: round 1's parent is the base, later rounds'
    // DPO jobs pair their result with it too (`also_against`).
    let summary = job.metrics.as_ref().and_then(|m| m.get("summary"));
    let paired_base = if r.parent == l.base {
        paired_json.clone()
    } else {
        summary.and_then(|s| s.get("paired_also")).cloned()
    };
    let paired: Option<Paired> = paired_json
        .clone()
        .and_then(|p| serde_json::from_value(p).ok());
    // DPO keeps epoch 0 (the parent's own weights) when no epoch beat it on the selection
    // seeds: nothing to promote, and the page says so.
    let kept_parent = summary
        .and_then(|s| s.get("best_epoch"))
        .and_then(Value::as_u64)
        == Some(0);
    let (outcome, reason) = match &paired {
        _ if kept_parent => (
            Outcome::Kept,
            format!(
                "DPO job {} kept epoch 0, the parent's own weights: no epoch was better on its selection seeds ({}..); the parent stays current",
                job.id, c.dpo.eval_seed
            ),
        ),
        Some(p) => {
            let lower = p.mean_diff - p.ci95;
            let what = format!(
                "paired against its parent over {} held-out episodes (seeds {}..): {:+.3} ± {:.3} ({:+.2}%), lower end {:+.3}",
                p.episodes, c.eval_seed, p.mean_diff, p.ci95, p.change_pct, lower
            );
            if lower > c.min_gain {
                (
                    Outcome::Promoted,
                    format!("{what} > {}: promoted", c.min_gain),
                )
            } else {
                (
                    Outcome::Kept,
                    format!(
                        "{what} is not above {}: the parent stays current",
                        c.min_gain
                    ),
                )
            }
        }
        None => (
            Outcome::Kept,
            format!(
                "DPO job {} has no paired evaluation against its parent: the parent stays current",
                job.id
            ),
        ),
    };
    let next = (r.round < c.rounds as i64).then_some(r.round + 1);
    let ended = db::end_round(
        &store.write,
        r,
        &RoundEnd {
            outcome,
            checkpoint: &checkpoint,
            paired: paired_json.as_ref(),
            paired_base: paired_base.as_ref(),
            reason: &reason,
            next,
        },
    )
    .await?;
    if ended {
        tracing::info!("loop {} round {}: {reason}", l.id, r.round);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_tick_defaults_to_two_seconds() {
        // Read with no variable set in this process's tests.
        if std::env::var("PAIRLAB_LOOP_TICK_MS").is_err() {
            assert_eq!(super::tick_every(), std::time::Duration::from_millis(2_000));
        }
    }
}
