//! The preference dataset's export views (docs/formats.md): pairlab's own preference records
//! (what `pairlab train dpo` reads), chosen/rejected records of float arrays, soft labels as
//! `imitation`'s preference comparisons use (probability that fragment 1 is preferred), and
//! Parquet: one row per label naming its trajectories by id, beside a trajectories file that
//! holds each trajectory once (what pandas, pyarrow and `datasets` read as they are).

use serde_json::{Value, json};

use crate::data::prefs::{LabelSource, Preference, Provenance, TrajectoryRef};
use crate::data::trajectory::{Actions, Trajectory};

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExportFormat {
    Pairlab,
    /// Chosen/rejected records of float arrays (the layout of TRL's preference datasets, but
    /// of trajectories: TRL's trainers themselves take text).
    #[serde(rename = "chosen-rejected", alias = "trl")]
    ChosenRejected,
    Soft,
    Parquet,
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
    /// A segment pair's shown steps `[start, end)` (`data::segment`).
    pub segment: Option<[usize; 2]>,
}

fn source_str(s: LabelSource) -> &'static str {
    match s {
        LabelSource::Human => "human",
        LabelSource::Synthetic => "synthetic",
    }
}

fn actions_json(a: &Actions, steps: std::ops::Range<usize>) -> Value {
    match a {
        Actions::Box(v) => json!(v[steps]),
        Actions::Discrete(v) => json!(v[steps]),
    }
}

/// The part of `t` a record of the array formats holds: the shown steps of a segment pair
/// (their T' actions and rewards, the T'+1 observations from the first shown state), else all.
/// A clip that stops before its episode's end is `truncated` and not `terminated`.
struct Shown<'a> {
    t: &'a Trajectory,
    steps: std::ops::Range<usize>,
}

impl<'a> Shown<'a> {
    fn new(t: &'a Trajectory, segment: Option<[usize; 2]>) -> Self {
        let len = t.len();
        let steps = segment.map_or(0..len, |w| crate::data::segment::shown(w, len));
        Shown { t, steps }
    }
    fn observations(&self) -> &'a [Vec<f64>] {
        &self.t.observations[self.steps.start..=self.steps.end]
    }
    fn actions(&self) -> Value {
        actions_json(&self.t.actions, self.steps.clone())
    }
    /// The shown steps' rewards; `None` (null) for a trajectory without rewards.
    fn rewards(&self) -> Option<&'a [f64]> {
        self.t
            .has_rewards()
            .then(|| &self.t.rewards[self.steps.clone()])
    }
    fn at_end(&self) -> bool {
        self.steps.end == self.t.len()
    }
    fn terminated(&self) -> bool {
        self.at_end() && self.t.terminated
    }
    fn truncated(&self) -> bool {
        !self.at_end() || self.t.truncated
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
    let mut v = match format {
        // Serialized as it is (not through a `Value`), so float32 actions keep their shortest
        // float32 spelling, as in trajectory files and the trajectory API.
        ExportFormat::Pairlab => {
            return serde_json::to_string(&Preference {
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
                shown_left: chosen_on_left
                    .map(|c| if c { "chosen" } else { "rejected" }.to_string()),
                provenance: Some(item.provenance.clone()),
                segment: item.segment,
            })
            .map(Some);
        }
        // Not a line format: `project::dataset::write_parquet` writes it.
        ExportFormat::Parquet => return Ok(None),
        ExportFormat::ChosenRejected => {
            if item.outcome == Outcome::Tie {
                return Ok(None);
            }
            let side = |t: &Trajectory| {
                let s = Shown::new(t, item.segment);
                json!({"observations": s.observations(), "actions": s.actions(),
                       "rewards": s.rewards(), "terminated": s.terminated(),
                       "truncated": s.truncated()})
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
                let s = Shown::new(t, item.segment);
                json!({"obs": s.observations(), "acts": s.actions(), "rews": s.rewards(),
                       "terminal": s.terminated()})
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
    if let (Some(w), Value::Object(m)) = (item.segment, &mut v) {
        m.insert("segment".into(), json!(w));
    }
    serde_json::to_string(&v).map(Some)
}

/// The `pairlab.format` metadata value of a preference Parquet file.
pub const PREFERENCES_FORMAT: &str = "pairlab-preferences";

/// The schema of the Parquet preference rows.
pub fn preferences_schema() -> arrow_schema::SchemaRef {
    use arrow_schema::{DataType, Field, Schema, TimeUnit};
    let fields = vec![
        Field::new("pair_id", DataType::Int64, false),
        Field::new("source", DataType::Utf8, false),
        Field::new("labeler", DataType::Utf8, true),
        Field::new("tie", DataType::Boolean, false),
        Field::new("chosen", DataType::Utf8, false),
        Field::new("rejected", DataType::Utf8, false),
        Field::new("shown_left", DataType::Utf8, true),
        Field::new("label_id", DataType::Int64, false),
        Field::new(
            "labeled_at",
            DataType::Timestamp(TimeUnit::Millisecond, Some("UTC".into())),
            false,
        ),
        Field::new("key", DataType::Utf8, true),
        Field::new("decision_ms", DataType::Int64, true),
        Field::new("segment_start", DataType::Int64, true),
        Field::new("segment_end", DataType::Int64, true),
    ];
    let meta = std::collections::HashMap::from([
        ("pairlab.format".to_string(), PREFERENCES_FORMAT.to_string()),
        ("pairlab.version".to_string(), "1".to_string()),
    ]);
    std::sync::Arc::new(Schema::new_with_metadata(fields, meta))
}

/// The labels as Parquet preference rows: `chosen` and `rejected` are trajectory object ids
/// (the `id` column of the trajectories file); a tie keeps storage order.
pub fn preferences_batch(items: &[ExportItem]) -> Result<arrow_array::RecordBatch, String> {
    use arrow_array::{ArrayRef, BooleanArray, Int64Array, StringArray, TimestampMillisecondArray};
    use std::sync::Arc;
    let sides: Vec<(&str, &str, Option<&str>)> = items
        .iter()
        .map(|i| {
            let (c, r, chosen_is_first) = match i.outcome {
                Outcome::First | Outcome::Tie => (&i.first, &i.second, true),
                Outcome::Second => (&i.second, &i.first, false),
            };
            let left = i.first_on_left.map(|f| {
                if f == chosen_is_first {
                    "chosen"
                } else {
                    "rejected"
                }
            });
            (c.as_str(), r.as_str(), left)
        })
        .collect();
    let columns: Vec<ArrayRef> = vec![
        Arc::new(Int64Array::from_iter_values(
            items.iter().map(|i| i.pair_id),
        )),
        Arc::new(StringArray::from_iter_values(
            items.iter().map(|i| source_str(i.source)),
        )),
        Arc::new(StringArray::from(
            items
                .iter()
                .map(|i| i.labeler.as_deref())
                .collect::<Vec<_>>(),
        )),
        Arc::new(BooleanArray::from(
            items
                .iter()
                .map(|i| i.outcome == Outcome::Tie)
                .collect::<Vec<_>>(),
        )),
        Arc::new(StringArray::from_iter_values(sides.iter().map(|s| s.0))),
        Arc::new(StringArray::from_iter_values(sides.iter().map(|s| s.1))),
        Arc::new(StringArray::from(
            sides.iter().map(|s| s.2).collect::<Vec<_>>(),
        )),
        Arc::new(Int64Array::from_iter_values(
            items.iter().map(|i| i.provenance.label_id),
        )),
        Arc::new(
            TimestampMillisecondArray::from_iter_values(
                items.iter().map(|i| i.provenance.labeled_at),
            )
            .with_timezone("UTC"),
        ),
        Arc::new(StringArray::from(
            items
                .iter()
                .map(|i| i.provenance.key.as_deref())
                .collect::<Vec<_>>(),
        )),
        Arc::new(Int64Array::from(
            items
                .iter()
                .map(|i| i.provenance.decision_ms)
                .collect::<Vec<_>>(),
        )),
        Arc::new(Int64Array::from(
            items
                .iter()
                .map(|i| i.segment.map(|w| w[0] as i64))
                .collect::<Vec<_>>(),
        )),
        Arc::new(Int64Array::from(
            items
                .iter()
                .map(|i| i.segment.map(|w| w[1] as i64))
                .collect::<Vec<_>>(),
        )),
    ];
    arrow_array::RecordBatch::try_new(preferences_schema(), columns).map_err(|e| e.to_string())
}
