//! The preference dataset's three export views (docs/formats.md): pairlab's own preference
//! records (what `pairlab train dpo` reads), TRL-style chosen/rejected records, and soft labels
//! as `imitation`'s preference comparisons use (probability that fragment 1 is preferred).

use serde_json::{Value, json};

use crate::data::prefs::{LabelSource, Preference, Provenance, TrajectoryRef};
use crate::data::trajectory::{Actions, Trajectory};

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExportFormat {
    Pairlab,
    Trl,
    Soft,
}

crate::serde_names!(ExportFormat, "export format");

/// The verdict on a pair's two trajectories (`first`, `second` in storage order).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    First,
    Second,
    Tie,
}

/// One label to export, with its trajectories named by object id.
#[derive(Clone, Debug)]
pub struct ExportItem {
    pub pair_id: i64,
    pub source: LabelSource,
    pub labeler: Option<String>,
    pub first: String,
    pub second: String,
    pub outcome: Outcome,
    /// Human labels: whether `first` was the one shown on the left.
    pub first_on_left: Option<bool>,
    pub provenance: Provenance,
}

fn source_str(s: LabelSource) -> &'static str {
    match s {
        LabelSource::Human => "human",
        LabelSource::Synthetic => "synthetic",
    }
}

fn actions_json(a: &Actions) -> Value {
    match a {
        Actions::Box(v) => json!(v),
        Actions::Discrete(v) => json!(v),
    }
}

/// Serializes `item` in `format`; `None` when the format cannot say it (TRL has no ties).
pub fn record(
    format: ExportFormat,
    item: &ExportItem,
    first: &Trajectory,
    second: &Trajectory,
) -> Result<Option<String>, serde_json::Error> {
    let (chosen, rejected, chosen_is_first) = match item.outcome {
        Outcome::First | Outcome::Tie => (first, second, true),
        Outcome::Second => (second, first, false),
    };
    let chosen_on_left = item.first_on_left.map(|f| f == chosen_is_first);
    let v = match format {
        ExportFormat::Pairlab => serde_json::to_value(Preference {
            pair_id: item.pair_id.to_string(),
            source: item.source,
            labeler: item.labeler.clone(),
            tie: item.outcome == Outcome::Tie,
            chosen: TrajectoryRef::Inline {
                trajectory: Box::new(chosen.clone()),
            },
            rejected: TrajectoryRef::Inline {
                trajectory: Box::new(rejected.clone()),
            },
            shown_left: chosen_on_left.map(|c| if c { "chosen" } else { "rejected" }.to_string()),
            provenance: Some(item.provenance.clone()),
        })?,
        ExportFormat::Trl => {
            if item.outcome == Outcome::Tie {
                return Ok(None);
            }
            let side = |t: &Trajectory| {
                json!({"observations": t.observations, "actions": actions_json(&t.actions),
                       "rewards": t.rewards, "terminated": t.terminated, "truncated": t.truncated})
            };
            json!({
                "pair_id": item.pair_id.to_string(),
                "source": source_str(item.source),
                "labeler": item.labeler,
                "prompt": {"env_id": first.env_id, "seed": first.seed, "qpos0": first.qpos0,
                           "qvel0": first.qvel0, "observation": first.observations.first()},
                "chosen": side(chosen),
                "rejected": side(rejected),
                "shown_left": chosen_on_left.map(|c| if c { "chosen" } else { "rejected" }),
                "provenance": item.provenance,
            })
        }
        ExportFormat::Soft => {
            let frag = |t: &Trajectory| {
                json!({"obs": t.observations, "acts": actions_json(&t.actions), "rews": t.rewards,
                       "terminal": t.terminated})
            };
            let p = match item.outcome {
                Outcome::First => 1.0,
                Outcome::Second => 0.0,
                Outcome::Tie => 0.5,
            };
            json!({
                "pair_id": item.pair_id.to_string(),
                "source": source_str(item.source),
                "labeler": item.labeler,
                "fragment1": frag(first),
                "fragment2": frag(second),
                "preference": p,
                "shown_left": item.first_on_left.map(|f| if f { "fragment1" } else { "fragment2" }),
                "provenance": item.provenance,
            })
        }
    };
    serde_json::to_string(&v).map(Some)
}
