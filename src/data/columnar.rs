//! Trajectories as Parquet (docs/formats.md): the data dir's native trajectory objects and
//! `.parquet` trajectory files. One row per episode; each per-step array is a list column at its
//! Gymnasium dtype (observations float64, or float32 where Gymnasium's space is; Box actions
//! float32, Discrete int64; physics states float64), the reward terms are a struct of named list
//! columns, and the format's name, version and env are in the schema's metadata. Floats are
//! stored byte-stream-split and zstd-compressed, so they come back bit for bit.
//!
//! Why Parquet: it is columnar, typed, compressed and self-describing, and it is what the users'
//! tools read as is (`pandas.read_parquet`, `pyarrow`, `datasets.load_dataset("parquet")`), so the
//! store's own files and the exports are one format. A file holds the episodes of one env.

use std::collections::BTreeMap;
use std::io::Write;
use std::sync::Arc;

use arrow_array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array,
    ListArray, RecordBatch, StringArray, StructArray, UInt64Array,
};
use arrow_buffer::{NullBuffer, OffsetBuffer};
use arrow_schema::{DataType, Field, FieldRef, Fields, Schema, SchemaRef};
use parquet::arrow::{ArrowSchemaConverter, ArrowWriter};
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::file::properties::{EnabledStatistics, WriterProperties};

use super::trajectory::{Actions, Columns, Trajectory};
use crate::sim::{EnvId, HumanoidObs};

/// The `pairlab.format` metadata value of a trajectory file.
pub const FORMAT: &str = "pairlab-trajectories";
/// The format version this build writes and the newest it reads.
pub const VERSION: u32 = 1;
/// What a Parquet file starts (and ends) with.
pub const MAGIC: &[u8; 4] = b"PAR1";

/// What every row of a file shares: the env and the widths and names that make its schema.
#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    pub env_id: EnvId,
    pub obs_layout: Option<HumanoidObs>,
    pub obs: usize,
    pub obs_f32: bool,
    pub nq: usize,
    pub nv: usize,
    /// Box action width; `None` for a discrete action.
    pub action: Option<usize>,
    pub terms: Vec<String>,
}

fn item(dt: DataType) -> FieldRef {
    Arc::new(Field::new("item", dt, false))
}

fn fixed(dt: DataType, width: usize) -> DataType {
    DataType::FixedSizeList(item(dt), width as i32)
}

fn list(dt: DataType) -> DataType {
    DataType::List(item(dt))
}

impl Layout {
    /// The layout of a (validated) trajectory.
    pub fn of(t: &Trajectory) -> Layout {
        // A native env's sizes, or a registered model's trajectory's own: neither can fail.
        let dims = t
            .dims()
            .expect("a trajectory's sizes are its env's or its own");
        Layout {
            env_id: t.env_id,
            obs_layout: t.obs_layout,
            obs: dims.obs,
            obs_f32: dims.obs_f32,
            nq: dims.nq,
            nv: dims.nv,
            action: dims.action,
            terms: t.reward_terms.keys().cloned().collect(),
        }
    }

    fn obs_type(&self) -> DataType {
        if self.obs_f32 {
            DataType::Float32
        } else {
            DataType::Float64
        }
    }

    pub fn schema(&self) -> SchemaRef {
        let f64s = |w| list(fixed(DataType::Float64, w));
        let mut fields = vec![
            Field::new("env_id", DataType::Utf8, false),
            Field::new("obs_layout", DataType::Utf8, true),
            Field::new("seed", DataType::UInt64, false),
            Field::new("policy", DataType::Utf8, false),
            Field::new("policy_seed", DataType::UInt64, true),
            Field::new("temperature", DataType::Float32, true),
            Field::new("qpos0", fixed(DataType::Float64, self.nq), false),
            Field::new("qvel0", fixed(DataType::Float64, self.nv), false),
            Field::new(
                "observations",
                list(fixed(self.obs_type(), self.obs)),
                false,
            ),
            Field::new(
                "actions",
                match self.action {
                    Some(w) => list(fixed(DataType::Float32, w)),
                    None => list(DataType::Int64),
                },
                false,
            ),
            Field::new("rewards", list(DataType::Float64), false),
        ];
        if !self.terms.is_empty() {
            fields.push(Field::new("reward_terms", self.terms_type(), false));
        }
        fields.extend([
            Field::new("terminated", DataType::Boolean, false),
            Field::new("truncated", DataType::Boolean, false),
            Field::new("qpos", f64s(self.nq), false),
            Field::new("qvel", f64s(self.nv), false),
            Field::new("noise_window", fixed(DataType::UInt64, 2), true),
            Field::new("noise_cost", DataType::Float64, true),
        ]);
        let mut meta = std::collections::HashMap::from([
            ("pairlab.format".to_string(), FORMAT.to_string()),
            ("pairlab.version".to_string(), VERSION.to_string()),
            ("env_id".to_string(), self.env_id.to_string()),
        ]);
        if let Some(l) = self.obs_layout {
            meta.insert("obs_layout".into(), name_of(&l));
        }
        Arc::new(Schema::new_with_metadata(fields, meta))
    }

    fn terms_type(&self) -> DataType {
        DataType::Struct(self.term_fields())
    }

    fn term_fields(&self) -> Fields {
        self.terms
            .iter()
            .map(|n| Field::new(n, list(DataType::Float64), false))
            .collect()
    }

    /// Why `t` cannot be a row of a file of this layout, if it cannot.
    pub fn mismatch(&self, t: &Trajectory) -> Option<String> {
        let other = Layout::of(t);
        if other == *self {
            return None;
        }
        Some(
            if other.env_id != self.env_id || other.obs_layout != self.obs_layout {
                format!(
                    "a Parquet trajectory file holds one env: this one is {}{}, the trajectory is {}{} (write one file per env, or use .jsonl)",
                    self.env_id,
                    self.obs_layout
                        .map(|l| format!(" ({})", name_of(&l)))
                        .unwrap_or_default(),
                    other.env_id,
                    other
                        .obs_layout
                        .map(|l| format!(" ({})", name_of(&l)))
                        .unwrap_or_default(),
                )
            } else {
                format!(
                    "the trajectory's reward terms {:?} differ from the file's {:?}",
                    other.terms, self.terms
                )
            },
        )
    }
}

fn name_of(l: &HumanoidObs) -> String {
    serde_json::to_value(l)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default()
}

/// A list column of per-episode rows of `width` values (`flat` holds them all, in order).
fn rows_column(flat: ArrayRef, width: usize, rows_per_episode: &[usize]) -> ArrayRef {
    let dt = flat.data_type().clone();
    let inner = FixedSizeListArray::new(item(dt), width as i32, flat, None);
    let dt = inner.data_type().clone();
    Arc::new(ListArray::new(
        item(dt),
        OffsetBuffer::from_lengths(rows_per_episode.iter().copied()),
        Arc::new(inner),
        None,
    ))
}

fn values_column(flat: ArrayRef, per_episode: &[usize]) -> ArrayRef {
    let dt = flat.data_type().clone();
    Arc::new(ListArray::new(
        item(dt),
        OffsetBuffer::from_lengths(per_episode.iter().copied()),
        flat,
        None,
    ))
}

fn flat64<'a>(rows: impl Iterator<Item = &'a Vec<f64>>) -> Vec<f64> {
    let mut out = Vec::new();
    for r in rows {
        out.extend_from_slice(r);
    }
    out
}

/// The rows of `ts` (all of `layout`) as one record batch.
pub fn batch(layout: &Layout, ts: &[&Trajectory]) -> Result<RecordBatch, String> {
    if let Some(m) = ts.iter().find_map(|t| layout.mismatch(t)) {
        return Err(m);
    }
    let steps: Vec<usize> = ts.iter().map(|t| t.len()).collect();
    let states: Vec<usize> = steps.iter().map(|s| s + 1).collect();
    let strings = |f: &dyn Fn(&Trajectory) -> Option<String>| -> ArrayRef {
        Arc::new(StringArray::from(
            ts.iter().map(|t| f(t)).collect::<Vec<Option<String>>>(),
        ))
    };
    let fixed64 = |f: &dyn Fn(&Trajectory) -> &Vec<f64>, w: usize| -> ArrayRef {
        let flat = Float64Array::from(flat64(ts.iter().map(|t| f(t))));
        Arc::new(FixedSizeListArray::new(
            item(DataType::Float64),
            w as i32,
            Arc::new(flat),
            None,
        ))
    };
    let mut obs64 = Vec::new();
    let mut obs32 = Vec::new();
    for t in ts {
        for row in &t.observations {
            if layout.obs_f32 {
                for &v in row {
                    let f = v as f32;
                    if f as f64 != v {
                        return Err(format!(
                            "{} observations are float32, and {v} is not one",
                            layout.env_id
                        ));
                    }
                    obs32.push(f);
                }
            } else {
                obs64.extend_from_slice(row);
            }
        }
    }
    let obs: ArrayRef = if layout.obs_f32 {
        Arc::new(Float32Array::from(obs32))
    } else {
        Arc::new(Float64Array::from(obs64))
    };
    let actions = match layout.action {
        Some(w) => {
            let mut flat = Vec::new();
            for t in ts {
                if let Actions::Box(a) = &t.actions {
                    for r in a {
                        flat.extend_from_slice(r);
                    }
                }
            }
            rows_column(Arc::new(Float32Array::from(flat)), w, &steps)
        }
        None => {
            let mut flat = Vec::new();
            for t in ts {
                if let Actions::Discrete(a) = &t.actions {
                    flat.extend(a.iter().map(|&x| x as i64));
                }
            }
            values_column(Arc::new(Int64Array::from(flat)), &steps)
        }
    };
    let f64_list = |f: &dyn Fn(&Trajectory) -> &Vec<f64>| -> ArrayRef {
        let mut flat = Vec::new();
        for t in ts {
            flat.extend_from_slice(f(t));
        }
        values_column(Arc::new(Float64Array::from(flat)), &steps)
    };
    let mut columns: Vec<ArrayRef> = vec![
        strings(&|t| Some(t.env_id.to_string())),
        strings(&|t| t.obs_layout.map(|l| name_of(&l))),
        Arc::new(UInt64Array::from_iter_values(ts.iter().map(|t| t.seed))),
        strings(&|t| Some(t.policy.clone())),
        Arc::new(UInt64Array::from(
            ts.iter().map(|t| t.policy_seed).collect::<Vec<_>>(),
        )),
        Arc::new(Float32Array::from(
            ts.iter().map(|t| t.temperature).collect::<Vec<_>>(),
        )),
        fixed64(&|t| &t.qpos0, layout.nq),
        fixed64(&|t| &t.qvel0, layout.nv),
        rows_column(obs, layout.obs, &states),
        actions,
        // One per step, or none (a trajectory without rewards: an empty list).
        values_column(
            Arc::new(Float64Array::from(flat64(ts.iter().map(|t| &t.rewards)))),
            &ts.iter().map(|t| t.rewards.len()).collect::<Vec<_>>(),
        ),
    ];
    if !layout.terms.is_empty() {
        let parts: Vec<ArrayRef> = layout
            .terms
            .iter()
            .map(|name| f64_list(&|t| &t.reward_terms[name]))
            .collect();
        columns.push(Arc::new(StructArray::new(
            layout.term_fields(),
            parts,
            None,
        )));
    }
    let window: Vec<u64> = ts
        .iter()
        .flat_map(|t| {
            let [a, b] = t.noise_window.unwrap_or([0, 0]);
            [a as u64, b as u64]
        })
        .collect();
    let window_valid = NullBuffer::from(
        ts.iter()
            .map(|t| t.noise_window.is_some())
            .collect::<Vec<_>>(),
    );
    columns.extend([
        Arc::new(BooleanArray::from(
            ts.iter().map(|t| t.terminated).collect::<Vec<_>>(),
        )) as ArrayRef,
        Arc::new(BooleanArray::from(
            ts.iter().map(|t| t.truncated).collect::<Vec<_>>(),
        )),
        rows_column(
            Arc::new(Float64Array::from(flat64(ts.iter().flat_map(|t| &t.qpos)))),
            layout.nq,
            &states,
        ),
        rows_column(
            Arc::new(Float64Array::from(flat64(ts.iter().flat_map(|t| &t.qvel)))),
            layout.nv,
            &states,
        ),
        Arc::new(FixedSizeListArray::new(
            item(DataType::UInt64),
            2,
            Arc::new(UInt64Array::from(window)),
            Some(window_valid),
        )),
        Arc::new(Float64Array::from(
            ts.iter().map(|t| t.noise_cost).collect::<Vec<_>>(),
        )),
    ]);
    RecordBatch::try_new(layout.schema(), columns).map_err(|e| e.to_string())
}

/// Writer settings: zstd, and floats byte-stream-split (their bytes regrouped by significance,
/// which is what lets physics data compress), no dictionaries for them.
pub fn properties(schema: &Schema) -> WriterProperties {
    let mut b = WriterProperties::builder()
        .set_compression(Compression::ZSTD(
            ZstdLevel::try_new(3).expect("level 3 is valid"),
        ))
        .set_statistics_enabled(EnabledStatistics::Chunk)
        .set_max_row_group_row_count(Some(1 << 20));
    if let Ok(descr) = ArrowSchemaConverter::new().convert(schema) {
        for c in descr.columns() {
            use parquet::basic::Type;
            if matches!(c.physical_type(), Type::DOUBLE | Type::FLOAT) {
                b = b
                    .set_column_encoding(c.path().clone(), Encoding::BYTE_STREAM_SPLIT)
                    .set_column_dictionary_enabled(c.path().clone(), false);
            }
        }
    }
    b.build()
}

/// A new Parquet writer of `layout`'s schema over `out`.
pub fn writer<W: Write + Send>(layout: &Layout, out: W) -> Result<ArrowWriter<W>, String> {
    let schema = layout.schema();
    let props = properties(&schema);
    ArrowWriter::try_new(out, schema, Some(props)).map_err(|e| e.to_string())
}

/// One trajectory as a whole Parquet file (a store object). Objects are many small files, each
/// read whole and often (DPO jobs, exports, rendering): LZ4 rather than zstd, whose per-column
/// decoder set-up cost 2.5x the whole decode of a 100-step Pusher object (measured by
/// `columnar::tests::decode_cost`: 211 against 520 µs, 41 against 35 KB, JSON 317 µs, 92 KB).
pub fn encode(t: &Trajectory) -> Result<Vec<u8>, String> {
    let layout = Layout::of(t);
    let schema = layout.schema();
    let props = properties(&schema)
        .into_builder()
        .set_compression(Compression::LZ4_RAW)
        .build();
    let mut w = ArrowWriter::try_new(Vec::new(), schema, Some(props)).map_err(|e| e.to_string())?;
    w.write(&batch(&layout, &[t])?).map_err(|e| e.to_string())?;
    w.into_inner().map_err(|e| e.to_string())
}

/// The metadata a reader checks before any row: the format, its version, the env.
pub fn check_schema(schema: &Schema) -> Result<(), String> {
    let meta = schema.metadata();
    match meta.get("pairlab.format").map(String::as_str) {
        Some(FORMAT) => {}
        Some(other) => {
            return Err(format!(
                "a Parquet file of {other:?}, not of pairlab trajectories ({FORMAT:?})"
            ));
        }
        None => {
            return Err(format!(
                "a Parquet file without pairlab's metadata (pairlab.format = {FORMAT:?})"
            ));
        }
    }
    let version: u32 = meta
        .get("pairlab.version")
        .and_then(|v| v.parse().ok())
        .ok_or("no readable pairlab.version in the metadata")?;
    if version > VERSION {
        return Err(format!(
            "written in trajectory format version {version}; this pairlab reads up to {VERSION} (upgrade pairlab)"
        ));
    }
    Ok(())
}

/// A column's values, checked for its type and for missing values where none may be.
fn column<'a, T: 'static>(b: &'a RecordBatch, name: &str, nullable: bool) -> Result<&'a T, String> {
    let c = b
        .column_by_name(name)
        .ok_or_else(|| format!("no column {name:?}"))?;
    if !nullable && c.null_count() > 0 {
        return Err(format!("column {name:?} has missing values"));
    }
    c.as_any().downcast_ref::<T>().ok_or_else(|| {
        format!(
            "column {name:?} is {}, not {}",
            c.data_type(),
            std::any::type_name::<T>()
                .rsplit("::")
                .next()
                .unwrap_or("?")
        )
    })
}

/// Floats of a leaf array (float64, or float32 widened exactly).
fn floats(a: &dyn Array, name: &str) -> Result<Vec<f64>, String> {
    if a.null_count() > 0 {
        return Err(format!("column {name:?} has missing values"));
    }
    if let Some(x) = a.as_any().downcast_ref::<Float64Array>() {
        Ok(x.values().to_vec())
    } else if let Some(x) = a.as_any().downcast_ref::<Float32Array>() {
        Ok(x.values().iter().map(|&v| v as f64).collect())
    } else {
        Err(format!(
            "column {name:?} holds {}, not floats",
            a.data_type()
        ))
    }
}

/// The `len × width` rows of one episode of a list<fixed_size_list<float>> column.
fn rows_of(inner: &ArrayRef, name: &str) -> Result<Vec<Vec<f64>>, String> {
    let fsl = inner
        .as_any()
        .downcast_ref::<FixedSizeListArray>()
        .ok_or_else(|| {
            format!(
                "column {name:?} is {}, not a list of fixed-size rows",
                inner.data_type()
            )
        })?;
    let w = fsl.value_length() as usize;
    if w == 0 {
        return Ok(vec![Vec::new(); fsl.len()]);
    }
    let values = fsl.values();
    if values.null_count() == 0
        && let Some(x) = values.as_any().downcast_ref::<Float64Array>()
    {
        // Straight from the decoded buffer: no flat copy in between.
        return Ok(x.values().chunks(w).map(<[f64]>::to_vec).collect());
    }
    let flat = floats(values.as_ref(), name)?;
    Ok(flat.chunks(w).map(<[f64]>::to_vec).collect())
}

fn list_at(b: &RecordBatch, name: &str, row: usize) -> Result<ArrayRef, String> {
    Ok(column::<ListArray>(b, name, false)?.value(row))
}

fn fixed_at(b: &RecordBatch, name: &str, row: usize) -> Result<Vec<f64>, String> {
    let c = column::<FixedSizeListArray>(b, name, false)?;
    floats(c.value(row).as_ref(), name)
}

/// The trajectories of a record batch (each still to be validated by the caller).
pub fn rows(b: &RecordBatch) -> Result<Vec<Trajectory>, String> {
    rows_of_batch(b, Columns::All)
}

/// [`rows`] of a batch read with `columns` (for [`Columns::Training`], without its `qpos`,
/// `qvel` and `reward_terms` columns; those are then left empty).
pub fn rows_of_batch(b: &RecordBatch, columns: Columns) -> Result<Vec<Trajectory>, String> {
    let states = |name: &str, i: usize| -> Result<Vec<Vec<f64>>, String> {
        match columns {
            Columns::All => rows_of(&list_at(b, name, i)?, name),
            Columns::Training => Ok(Vec::new()),
        }
    };
    let env = column::<StringArray>(b, "env_id", false)?;
    let layout = column::<StringArray>(b, "obs_layout", true)?;
    let seed = column::<UInt64Array>(b, "seed", false)?;
    let policy = column::<StringArray>(b, "policy", false)?;
    let policy_seed = column::<UInt64Array>(b, "policy_seed", true)?;
    let temperature = column::<Float32Array>(b, "temperature", true)?;
    let terminated = column::<BooleanArray>(b, "terminated", false)?;
    let truncated = column::<BooleanArray>(b, "truncated", false)?;
    let window = column::<FixedSizeListArray>(b, "noise_window", true)?;
    let cost = column::<Float64Array>(b, "noise_cost", true)?;
    let terms = match (b.column_by_name("reward_terms"), columns) {
        (None, _) | (_, Columns::Training) => None,
        (Some(_), Columns::All) => Some(column::<StructArray>(b, "reward_terms", false)?),
    };
    let opt = |valid: bool| valid.then_some(());
    let mut out = Vec::with_capacity(b.num_rows());
    for i in 0..b.num_rows() {
        let env_id: EnvId = env
            .value(i)
            .parse()
            .map_err(|e: crate::sim::SimError| format!("row {i}: {e}"))?;
        let obs_layout = match opt(layout.is_valid(i)) {
            None => None,
            Some(()) => Some(
                serde_json::from_value(serde_json::Value::String(layout.value(i).into()))
                    .map_err(|e| format!("row {i}: obs_layout: {e}"))?,
            ),
        };
        let actions_col = list_at(b, "actions", i)?;
        let actions = if let Some(fsl) = actions_col.as_any().downcast_ref::<FixedSizeListArray>() {
            let w = fsl.value_length() as usize;
            let Some(v) = fsl.values().as_any().downcast_ref::<Float32Array>() else {
                return Err(format!(
                    "column \"actions\" holds {}, not float32",
                    fsl.values().data_type()
                ));
            };
            if v.null_count() > 0 {
                return Err("column \"actions\" has missing values".into());
            }
            Actions::Box(if w == 0 {
                vec![Vec::new(); fsl.len()]
            } else {
                v.values().chunks(w).map(<[f32]>::to_vec).collect()
            })
        } else if let Some(v) = actions_col.as_any().downcast_ref::<Int64Array>() {
            if v.null_count() > 0 {
                return Err("column \"actions\" has missing values".into());
            }
            Actions::Discrete(
                v.values()
                    .iter()
                    .map(|&a| {
                        u32::try_from(a).map_err(|_| {
                            format!("row {i}: action {a} is not a Discrete action (0 to 2^32-1)")
                        })
                    })
                    .collect::<Result<_, _>>()?,
            )
        } else {
            return Err(format!(
                "column \"actions\" holds {}, not float32 rows or int64",
                actions_col.data_type()
            ));
        };
        let mut reward_terms = BTreeMap::new();
        if let Some(s) = terms {
            for (f, c) in s.fields().iter().zip(s.columns()) {
                let l = c.as_any().downcast_ref::<ListArray>().ok_or_else(|| {
                    format!(
                        "reward term {:?} is {}, not a list",
                        f.name(),
                        c.data_type()
                    )
                })?;
                reward_terms.insert(f.name().clone(), floats(l.value(i).as_ref(), f.name())?);
            }
        }
        out.push(Trajectory {
            env_id,
            obs_layout,
            seed: seed.value(i),
            policy: policy.value(i).to_string(),
            policy_seed: opt(policy_seed.is_valid(i)).map(|()| policy_seed.value(i)),
            temperature: opt(temperature.is_valid(i)).map(|()| temperature.value(i)),
            qpos0: fixed_at(b, "qpos0", i)?,
            qvel0: fixed_at(b, "qvel0", i)?,
            observations: rows_of(&list_at(b, "observations", i)?, "observations")?,
            actions,
            rewards: floats(list_at(b, "rewards", i)?.as_ref(), "rewards")?,
            reward_terms,
            terminated: terminated.value(i),
            truncated: truncated.value(i),
            qpos: states("qpos", i)?,
            qvel: states("qvel", i)?,
            noise_window: match opt(window.is_valid(i)) {
                None => None,
                Some(()) => {
                    let v = window.value(i);
                    let v = v
                        .as_any()
                        .downcast_ref::<UInt64Array>()
                        .ok_or("column \"noise_window\" is not uint64 pairs")?;
                    Some([v.value(0) as usize, v.value(1) as usize])
                }
            },
            noise_cost: opt(cost.is_valid(i)).map(|()| cost.value(i)),
        });
    }
    Ok(out)
}

/// `layout`'s schema with a first column `id` (a trajectory's object id), for exports whose
/// preference rows name trajectories by id.
pub fn schema_with_ids(layout: &Layout) -> SchemaRef {
    let s = layout.schema();
    let mut fields = vec![Arc::new(Field::new("id", DataType::Utf8, false))];
    fields.extend(s.fields().iter().cloned());
    Arc::new(Schema::new_with_metadata(fields, s.metadata().clone()))
}

/// `batch(layout, ts)` with the `id` column of [`schema_with_ids`] in front.
pub fn batch_with_ids(
    layout: &Layout,
    ts: &[&Trajectory],
    ids: &[&str],
) -> Result<RecordBatch, String> {
    let b = batch(layout, ts)?;
    let mut columns: Vec<ArrayRef> = vec![Arc::new(StringArray::from(ids.to_vec()))];
    columns.extend(b.columns().iter().cloned());
    RecordBatch::try_new(schema_with_ids(layout), columns).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Not a test of behaviour: how long one store object takes to decode, by codec
    /// (`cargo test --lib columnar::tests::decode_cost -- --ignored --nocapture`).
    #[test]
    #[ignore]
    fn decode_cost() {
        use crate::rollout::{PolicyChoice, RolloutConfig, rollout};
        let config = RolloutConfig {
            spec: crate::sim::EnvSpec::new(EnvId::PusherV5),
            policy: PolicyChoice::Random,
            episodes: 1,
            seed: 1,
            threads: Some(1),
            temperature: 1.0,
            deterministic: false,
            group: 1,
            branch: None,
            branch_before_end: None,
        };
        let mut t = None;
        rollout(&config, |x| {
            t = Some(x.clone());
            Ok(())
        })
        .unwrap();
        let t = t.unwrap();
        for (name, c) in [
            ("zstd", Compression::ZSTD(ZstdLevel::try_new(3).unwrap())),
            ("zstd1", Compression::ZSTD(ZstdLevel::try_new(1).unwrap())),
            ("lz4raw", Compression::LZ4_RAW),
            ("snappy", Compression::SNAPPY),
            ("none", Compression::UNCOMPRESSED),
        ] {
            let layout = Layout::of(&t);
            let schema = layout.schema();
            let props = properties(&schema)
                .into_builder()
                .set_compression(c)
                .build();
            let mut w = ArrowWriter::try_new(Vec::new(), schema, Some(props)).unwrap();
            w.write(&batch(&layout, &[&t]).unwrap()).unwrap();
            let bytes = w.into_inner().unwrap();
            let n = 300;
            let t0 = std::time::Instant::now();
            for _ in 0..n {
                let b = bytes::Bytes::from(bytes.clone());
                let r = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(b)
                    .unwrap();
                let t1 = std::time::Instant::now();
                let mut rr = r.build().unwrap();
                let batch = rr.next().unwrap().unwrap();
                let _ = rows(&batch).unwrap();
                let _ = t1;
            }
            let per = t0.elapsed().as_secs_f64() / n as f64;
            // The metadata part alone.
            let t0 = std::time::Instant::now();
            for _ in 0..n {
                let b = bytes::Bytes::from(bytes.clone());
                let _ = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(b)
                    .unwrap();
            }
            let meta = t0.elapsed().as_secs_f64() / n as f64;
            // JSON for comparison.
            let json = serde_json::to_vec(&t).unwrap();
            let t0 = std::time::Instant::now();
            for _ in 0..n {
                let _: Trajectory = serde_json::from_slice(&json).unwrap();
            }
            let js = t0.elapsed().as_secs_f64() / n as f64;
            println!(
                "{name}: {} bytes, decode {:.0} us (metadata {:.0} us); json {} bytes {:.0} us",
                bytes.len(),
                per * 1e6,
                meta * 1e6,
                json.len(),
                js * 1e6
            );
        }
    }
}
