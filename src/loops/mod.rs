//! The loop: a project's policy improved round after round with no one launching anything.
//! A loop (`pairlab loop start`, `POST /api/v1/loops`) is rows ([`crate::store::loops`]); the
//! [`supervisor`] reads them every tick and takes the next step of each running loop's round:
//!
//! 1. **pairs**: `generate_pairs` from the round's parent (the loop's current policy), of the
//!    kind a person can judge (`visible`: the env's branch window and its tail), rendered;
//! 2. **scoring**: `score_queue` orders the project's queue by the loop's strategy, scored with
//!    the parent;
//! 3. **labeling**: waits for `labels_per_round` new usable human labels (live, not excluded,
//!    not "can't tell"), topping the queue up (more pairs, scored) whenever fewer label slots
//!    are open than half a round needs, so labelers never run dry;
//! 4. **training**: `train_dpo` from the parent (its own reference: the trust-region anchor) on
//!    every usable label of the project up to the round's mark (the highest label id when it
//!    started: the next round counts from there, so no label is skipped or counted twice), then
//!    the paired evaluation against the parent on held-out seeds; promoted (the loop's current
//!    policy) only when the paired 95% interval's lower end is above `min_gain`, otherwise kept.
//!
//! A job that fails (or was orphaned by a restart) is queued again twice; a third failure pauses
//! the loop with the reason. Every step is one transaction that checks the stage it leaves.

pub mod supervisor;

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::learn::dpo::DpoConfig;
use crate::learn::select::Strategy;
use crate::store::loops::{self as db, LoopRow, RoundRow, Stage};
use crate::store::{Store, StoreError, exclusions, projects, stats};

/// A loop's settings (the body of `POST /api/v1/loops`; the flags of `pairlab loop start`).
#[derive(Clone, Debug, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct LoopConfig {
    /// The project whose labels train it and whose queue it fills.
    pub project: String,
    /// The policy checkpoint on the server it starts from (the base).
    pub policy: String,
    /// New usable human labels that start a round's training.
    pub labels_per_round: usize,
    /// Rounds to run; the loop finishes after the last.
    pub rounds: usize,
    /// The queue's order: uncertainty (scored with the current policy), gap or random.
    #[schema(value_type = String)]
    pub strategy: Strategy,
    /// Pairs generated per round (and per top-up); absent: enough for a round's labels.
    pub pairs_per_round: Option<usize>,
    /// The action noise's temperature for the pairs.
    pub temperature: f32,
    /// Held-out episodes of the paired evaluation against the parent (seeds `eval_seed..`).
    pub eval_episodes: usize,
    pub eval_seed: u64,
    /// Promote only when the paired interval's lower end is above this (in return units).
    pub min_gain: f64,
    /// DPO's settings (`train_dpo`'s, every field optional).
    #[schema(value_type = Object)]
    pub dpo: DpoConfig,
}

impl Default for LoopConfig {
    fn default() -> Self {
        LoopConfig {
            project: projects::DEFAULT.to_string(),
            policy: String::new(),
            labels_per_round: 100,
            rounds: 5,
            strategy: Strategy::Uncertainty,
            pairs_per_round: None,
            temperature: 1.25,
            eval_episodes: 100,
            eval_seed: 2_000_000,
            min_gain: 0.0,
            dpo: DpoConfig::default(),
        }
    }
}

/// Where the pairs' start states come from: seeds from here on (by the project's pair count),
/// apart from the DPO job's epoch evaluation (1,000,000..) and the held-out default
/// (2,000,000..).
pub const PAIR_SEEDS: u64 = 3_000_000;

/// Why a loop could not be started or changed.
#[derive(Debug, thiserror::Error)]
pub enum LoopError {
    #[error("{0}")]
    Refused(String),
    #[error("no loop {0}")]
    NotFound(i64),
    #[error(transparent)]
    Store(#[from] StoreError),
}

fn refused(m: impl Into<String>) -> LoopError {
    LoopError::Refused(m.into())
}

impl LoopConfig {
    /// Pairs per round (and per top-up): the round's labels over the project's labels per
    /// pair, and a fifth more (gold pairs and repeats are among them).
    pub fn pairs(&self, labels_per_pair: i64) -> usize {
        self.pairs_per_round.unwrap_or_else(|| {
            let per = labels_per_pair.max(1) as usize;
            (self.labels_per_round.div_ceil(per) * 6).div_ceil(5)
        })
    }

    /// What can be checked without the database: the counts in range, DPO's settings, the
    /// policy a Gaussian checkpoint of an env with a reward.
    pub fn validate(&self) -> Result<crate::sim::EnvId, LoopError> {
        if self.policy.trim().is_empty() {
            return Err(refused(
                "policy is required (the checkpoint the loop starts from)",
            ));
        }
        let range = |what: &str, v: usize, lo: usize, hi: usize| {
            if (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(refused(format!("{what} must be in {lo}..={hi}, got {v}")))
            }
        };
        range("labels_per_round", self.labels_per_round, 2, 100_000)?;
        range("rounds", self.rounds, 1, 1_000)?;
        range("eval_episodes", self.eval_episodes, 2, 10_000)?;
        if let Some(p) = self.pairs_per_round {
            range("pairs_per_round", p, 1, crate::jobs::limits::MAX_PAIRS)?;
        }
        if !(self.temperature.is_finite() && self.temperature >= 0.0) {
            return Err(refused(format!(
                "temperature must be a finite number >= 0, got {}",
                self.temperature
            )));
        }
        if !self.min_gain.is_finite() {
            return Err(refused("min_gain must be a finite number"));
        }
        self.dpo.validate().map_err(|e| refused(e.to_string()))?;
        let config = crate::policy::read_config(Path::new(&self.policy))
            .map_err(|e| refused(format!("policy {:?}: {e}", self.policy)))?;
        if config.is_categorical() {
            return Err(refused(format!(
                "policy {:?} is a categorical policy for {}; DPO fine-tunes Gaussian policies only",
                self.policy, config.env_id
            )));
        }
        if let Some(m) = config.env_id.model() {
            return Err(refused(format!(
                "{} is a registered model without a reward: a loop promotes a round by its paired return, and people judging each round head to head is not built yet",
                m.as_str()
            )));
        }
        Ok(config.env_id)
    }
}

/// Starts a loop: checks the settings and the project (its env the policy's), writes the loop
/// and its first round. The server's supervisor takes it from there.
pub async fn start(store: &Store, body: Value) -> Result<LoopRow, LoopError> {
    let mut config: LoopConfig =
        serde_json::from_value(body).map_err(|e| refused(format!("not a loop: {e}")))?;
    let env = config.validate()?;
    let project = projects::named(&store.read, &config.project)
        .await
        .map_err(|e| match e {
            StoreError::Invalid(m) => refused(m),
            e => LoopError::Store(e),
        })?;
    if let Some(p) = &project.env_id
        && p != env.as_str()
    {
        return Err(refused(format!(
            "project {} holds {p} pairs, the policy is for {}",
            project.name,
            env.as_str()
        )));
    }
    // The policy as the jobs will see it (absolute), so the loop's lineage names one file.
    config.policy = std::fs::canonicalize(&config.policy)
        .map(|p| p.display().to_string())
        .unwrap_or(config.policy);
    let json = serde_json::to_value(&config).map_err(|e| refused(e.to_string()))?;
    let id = db::create(&store.write, project.id, &config.policy, &json)
        .await
        .map_err(|e| match e {
            StoreError::Invalid(m) => refused(m),
            e => LoopError::Store(e),
        })?;
    db::get(&store.read, id)
        .await?
        .ok_or(LoopError::NotFound(id))
}

/// Pause, resume or stop.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Control {
    Pause,
    Resume,
    Stop,
}

/// Pauses (the job in flight finishes; nothing new starts), resumes (a job of the round that
/// failed or was cancelled is queued again; `data` is the data dir its check reads) or stops a
/// loop (the job in flight is cancelled). Refused from a state it does not apply to, naming it.
pub async fn control(
    store: &Store,
    data: &Path,
    id: i64,
    c: Control,
) -> Result<LoopRow, LoopError> {
    use db::LoopState::*;
    let l = db::get(&store.read, id)
        .await?
        .ok_or(LoopError::NotFound(id))?;
    let (from, to): (&[db::LoopState], _) = match c {
        Control::Pause => (&[Running], Paused),
        Control::Resume => (&[Paused], Running),
        Control::Stop => (&[Running, Paused], Stopped),
    };
    // The failed or cancelled job is queued again while the loop is still paused, so the
    // supervisor never sees the resumed loop with it (and pauses it again).
    if c == Control::Resume
        && l.state == Paused
        && let Err(m) = supervisor::requeue(store, data, id).await
    {
        db::set_state(&store.write, id, &[Paused], Paused, Some(&m)).await?;
        return Err(refused(format!("loop {id} stays paused: {m}")));
    }
    if !db::set_state(&store.write, id, from, to, None).await? {
        return Err(refused(format!(
            "loop {id} is {}: it cannot be {}",
            l.state.as_str(),
            match c {
                Control::Pause => "paused",
                Control::Resume => "resumed",
                Control::Stop => "stopped",
            }
        )));
    }
    if c == Control::Stop
        && let Some(r) = db::last_round(&store.read, id).await?
    {
        for j in [r.stage_job(), r.refill_job].into_iter().flatten() {
            crate::store::jobs::cancel(&store.write, j).await?;
        }
    }
    db::get(&store.read, id)
        .await?
        .ok_or(LoopError::NotFound(id))
}

/// Changes a live loop's settings (`patch`: any of [`LoopConfig`]'s fields but `project` and
/// `policy`), checked as at start; they apply from the loop's next step (a larger
/// `labels_per_round` to the round waiting for labels, `min_gain` to the next decision).
pub async fn update(store: &Store, id: i64, patch: Value) -> Result<LoopRow, LoopError> {
    let l = db::get(&store.read, id)
        .await?
        .ok_or(LoopError::NotFound(id))?;
    let Value::Object(patch) = patch else {
        return Err(refused("the change must be a JSON object of settings"));
    };
    let mut config: Value = serde_json::from_str(&l.config_json)
        .map_err(|e| refused(format!("the loop's settings no longer parse: {e}")))?;
    for (k, v) in patch {
        if k == "project" || k == "policy" {
            return Err(refused(format!(
                "a loop's {k} is fixed: stop it and start another"
            )));
        }
        config[k] = v;
    }
    let parsed: LoopConfig =
        serde_json::from_value(config).map_err(|e| refused(format!("not a loop: {e}")))?;
    parsed.validate()?;
    let json = serde_json::to_value(&parsed).map_err(|e| refused(e.to_string()))?;
    if !db::set_config(&store.write, id, &json).await? {
        return Err(refused(format!(
            "loop {id} is {}: only a running or paused loop's settings change",
            l.state.as_str()
        )));
    }
    db::get(&store.read, id)
        .await?
        .ok_or(LoopError::NotFound(id))
}

/// Usable human labels of a project with ids above `after` (and up to `upto`): how many, and
/// the highest label id among all its live labels there (the next mark).
pub async fn new_labels(
    pool: &crate::store::Pool,
    project: i64,
    after: i64,
    upto: Option<i64>,
) -> Result<(usize, i64), StoreError> {
    let f = stats::LabelFilter {
        project: Some(project),
        upto,
        ..Default::default()
    };
    let labels = stats::human_labels_page(pool, &f, Some((after, i64::MAX))).await?;
    let live = exclusions::live(pool).await?;
    let usable = labels
        .iter()
        .filter(|l| {
            l.choice != crate::store::labels::Choice::CantTell && !live.excludes(&l.labeler, l.id)
        })
        .count();
    let mark = labels.iter().map(|l| l.id).max().unwrap_or(after);
    Ok((usable, mark))
}

/// A round as the API shows it: the row, its paired evaluation, and while labeling, how many
/// of the labels it waits for have come.
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
pub struct RoundView {
    #[serde(flatten)]
    pub round: RoundRow,
    /// Against the parent, on the held-out seeds.
    #[schema(value_type = Option<Object>)]
    pub paired: Option<Value>,
    /// Against the loop's base, on the same seeds.
    #[schema(value_type = Option<Object>)]
    pub paired_base: Option<Value>,
    pub new_labels: Option<usize>,
}

/// A loop with its settings and its rounds (the lineage: each promoted round's checkpoint is
/// the next round's parent).
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
pub struct LoopView {
    #[serde(flatten)]
    pub row: LoopRow,
    #[schema(value_type = Object)]
    pub config: Value,
    pub rounds: Vec<RoundView>,
}

pub async fn view(store: &Store, l: LoopRow) -> Result<LoopView, StoreError> {
    let rows = db::rounds(&store.read, l.id).await?;
    // The loop row again, read after its rounds: a round's end and the loop's new current
    // policy commit together, so a view that shows a round ended also shows what it promoted
    // (read before the rounds, the row could predate a promotion the rounds already show).
    let l = db::get(&store.read, l.id).await?.unwrap_or(l);
    let mut rounds = Vec::with_capacity(rows.len());
    for r in rows {
        let new_labels = if r.stage == Stage::Labeling {
            Some(
                new_labels(&store.read, l.project_id, r.labels_after, None)
                    .await?
                    .0,
            )
        } else {
            None
        };
        rounds.push(RoundView {
            paired: r.paired(),
            paired_base: r.paired_base(),
            new_labels,
            round: r,
        });
    }
    Ok(LoopView {
        config: serde_json::from_str(&l.config_json).unwrap_or(Value::Null),
        row: l,
        rounds,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairs_per_round_cover_a_rounds_labels_with_a_fifth_more() {
        let c = LoopConfig {
            labels_per_round: 100,
            ..Default::default()
        };
        assert_eq!(c.pairs(1), 120);
        assert_eq!(c.pairs(3), 41);
        let c = LoopConfig {
            pairs_per_round: Some(7),
            ..c
        };
        assert_eq!(c.pairs(1), 7);
    }

    #[test]
    fn settings_out_of_range_are_refused_by_name() {
        let base = LoopConfig {
            policy: "assets/pusher-bc".into(),
            ..Default::default()
        };
        for (c, want) in [
            (
                LoopConfig {
                    labels_per_round: 1,
                    ..base.clone()
                },
                "labels_per_round",
            ),
            (
                LoopConfig {
                    rounds: 0,
                    ..base.clone()
                },
                "rounds",
            ),
            (
                LoopConfig {
                    eval_episodes: 1,
                    ..base.clone()
                },
                "eval_episodes",
            ),
            (
                LoopConfig {
                    min_gain: f64::NAN,
                    ..base.clone()
                },
                "min_gain",
            ),
            (
                LoopConfig {
                    policy: String::new(),
                    ..base.clone()
                },
                "policy is required",
            ),
        ] {
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(want), "{e}");
        }
    }
}
