//! The trajectory record (see docs/formats.md) and its files: Parquet (`.parquet`, the store's
//! native format, see `columnar`) and JSON lines (`.jsonl`, for import and export).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::sim::{Dims, EnvId, EnvSpec, HumanoidObs, SimError};

/// One episode, with everything needed to replay it (seed, initial state, actions), to learn
/// from it (observations, rewards) and to render it (per-step physics state).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    pub env_id: EnvId,
    /// Humanoid's observation layout; absent for the other envs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obs_layout: Option<HumanoidObs>,
    /// The seed given to `reset`: with Gymnasium's own RNG, `env.reset(seed=seed)` there gives
    /// `qpos0`, `qvel0` here.
    pub seed: u64,
    /// What chose the actions (`random`, `zero`, or a checkpoint path).
    pub policy: String,
    /// Seed of the policy's own sampling, where it samples.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy_seed: Option<u64>,
    /// A checkpoint policy's sampling temperature (0 when it acted with its mean).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temperature: Option<f32>,
    /// Physics state right after reset.
    pub qpos0: Vec<f64>,
    pub qvel0: Vec<f64>,
    /// T+1 rows: the reset observation, then one per step (as Minari stores them).
    pub observations: Vec<Vec<f64>>,
    /// T rows, exactly as given to `step`.
    pub actions: Actions,
    /// T rewards; empty where the env gives none (a registered model's rollout, or a user's
    /// trajectories without a reward): its return is then absent, not zero.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rewards: Vec<f64>,
    /// T values per reward term, under Gymnasium's info names.
    pub reward_terms: BTreeMap<String, Vec<f64>>,
    /// The last step terminated the episode (the env's own end condition).
    pub terminated: bool,
    /// The last step hit the time limit.
    pub truncated: bool,
    /// T+1 rows of physics state: after reset, then after each step (for rendering).
    pub qpos: Vec<Vec<f64>>,
    pub qvel: Vec<Vec<f64>>,
    /// Steps `[start, end)` whose actions were sampled, in a branch pair (`rollout --branch`):
    /// the policy acted with its mean everywhere else. Absent: every step as the rollout says.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_window: Option<[usize; 2]>,
    /// What the injected noise cost by itself under the env's control cost,
    /// `sum_t w |a_t - mean_t|^2` over the sampled steps (a checkpoint policy that sampled).
    /// `label synthetic --score task` adds it back to the return.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_cost: Option<f64>,
}

/// Actions of a trajectory: float32 vectors (Box spaces) or integers (Discrete).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Actions {
    Discrete(Vec<u32>),
    Box(Vec<Vec<f32>>),
}

impl Actions {
    pub fn len(&self) -> usize {
        match self {
            Actions::Box(a) => a.len(),
            Actions::Discrete(a) => a.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl Trajectory {
    /// Number of steps.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Whether every step has a reward (native envs' trajectories do; a registered model's
    /// rollouts do not).
    pub fn has_rewards(&self) -> bool {
        self.rewards.len() == self.len()
    }

    /// The sum of the rewards; `None` for a trajectory without rewards.
    pub fn episode_return(&self) -> Option<f64> {
        self.has_rewards().then(|| self.rewards.iter().sum())
    }

    /// The sizes this trajectory's arrays have: a native env's are fixed by the env, a
    /// registered model's by the model (qpos, qvel, actions) and the data (observations: any
    /// width, the same on every row).
    pub fn dims(&self) -> Result<Dims, TrajectoryError> {
        match self.env_id {
            EnvId::Model(_) => Ok(Dims {
                obs: self.observations.first().map_or(0, Vec::len),
                obs_f32: false,
                action: match &self.actions {
                    Actions::Box(a) => Some(a.first().map_or(0, Vec::len)),
                    Actions::Discrete(_) => None,
                },
                nq: self.qpos0.len(),
                nv: self.qvel0.len(),
            }),
            _ => Ok(self.spec().dims()?),
        }
    }

    /// The env spec this trajectory was recorded with.
    pub fn spec(&self) -> EnvSpec {
        EnvSpec {
            id: self.env_id,
            humanoid_obs: self.obs_layout.unwrap_or_default(),
        }
    }

    /// Checks that the arrays fit together (T+1 observations and states, T actions and rewards)
    /// and fit the env (row widths, action kind).
    pub fn validate(&self) -> Result<(), TrajectoryError> {
        self.check(Columns::All)
    }

    /// Drops what training does not read (see [`Columns::Training`]).
    pub fn keep_training_columns(&mut self) {
        self.qpos = Vec::new();
        self.qvel = Vec::new();
        self.reward_terms.clear();
    }

    /// [`Trajectory::validate`] for a trajectory loaded with `columns`.
    pub fn check(&self, columns: Columns) -> Result<(), TrajectoryError> {
        let t = self.actions.len();
        let rows = |what: &'static str, got: usize, want: usize| {
            if got == want {
                Ok(())
            } else {
                Err(TrajectoryError::Shape { what, got, want })
            }
        };
        rows("observations", self.observations.len(), t + 1)?;
        if !(self.rewards.is_empty() && self.env_id.model().is_some()) {
            // Rewards may be absent only where the env has none to give.
            rows("rewards", self.rewards.len(), t)?;
        }
        if columns == Columns::All {
            rows("qpos", self.qpos.len(), t + 1)?;
            rows("qvel", self.qvel.len(), t + 1)?;
        } else if !(self.qpos.is_empty() && self.qvel.is_empty()) {
            return Err(TrajectoryError::Shape {
                what: "qpos (loaded for training, without states)",
                got: self.qpos.len(),
                want: 0,
            });
        }
        let dims = self.dims()?;
        if let Some(m) = self.env_id.model() {
            // A registered model's state sizes are the model's, where it is registered here.
            if let Ok(d) = self.spec().dims()
                && (d.nq, d.nv, d.action) != (dims.nq, dims.nv, dims.action)
            {
                return Err(TrajectoryError::ModelSizes {
                    model: m.as_str().to_string(),
                    got: format!(
                        "qpos {} / qvel {} / action {:?}",
                        dims.nq, dims.nv, dims.action
                    ),
                    want: format!("qpos {} / qvel {} / action {:?}", d.nq, d.nv, d.action),
                });
            }
        }
        let widths =
            |what: &'static str, rows: &mut dyn Iterator<Item = usize>, want: usize| match rows
                .enumerate()
                .find(|(_, w)| *w != want)
            {
                None => Ok(()),
                Some((row, got)) => Err(TrajectoryError::Width {
                    what,
                    row,
                    got,
                    want,
                    env: self.env_id,
                }),
            };
        widths(
            "observations",
            &mut self.observations.iter().map(Vec::len),
            dims.obs,
        )?;
        widths(
            "qpos",
            &mut std::iter::once(&self.qpos0).chain(&self.qpos).map(Vec::len),
            dims.nq,
        )?;
        widths(
            "qvel",
            &mut std::iter::once(&self.qvel0).chain(&self.qvel).map(Vec::len),
            dims.nv,
        )?;
        match (&self.actions, dims.action) {
            (Actions::Box(a), Some(n)) => widths("actions", &mut a.iter().map(Vec::len), n)?,
            (Actions::Discrete(_), None) => {}
            (Actions::Discrete(_), Some(_)) | (Actions::Box(_), None) => {
                return Err(TrajectoryError::ActionKind { env: self.env_id });
            }
        }
        for (name, values) in &self.reward_terms {
            if values.len() != t {
                return Err(TrajectoryError::Term {
                    name: name.clone(),
                    got: values.len(),
                    want: t,
                });
            }
        }
        if let Some([start, end]) = self.noise_window
            && !(start <= end && end <= t)
        {
            return Err(TrajectoryError::NoiseWindow {
                start,
                end,
                steps: t,
            });
        }
        if let Some(c) = self.noise_cost
            && !(c.is_finite() && c >= 0.0)
        {
            return Err(TrajectoryError::NoiseCost(c));
        }
        if let Some(t) = self.temperature
            && !(t.is_finite() && t >= 0.0)
        {
            return Err(TrajectoryError::Temperature(t));
        }
        // Every number finite: a NaN or an infinity would poison training and statistics.
        // Observations are read as f32 by every network (and rewards summed over any window of
        // steps), so they must be finite as f32 too: 1e39 is a finite f64 but an f32 infinity.
        finite_f32("observations", self.observations.iter().map(Vec::as_slice))?;
        finite("qpos0", [self.qpos0.as_slice()])?;
        finite("qvel0", [self.qvel0.as_slice()])?;
        finite("qpos", self.qpos.iter().map(Vec::as_slice))?;
        finite("qvel", self.qvel.iter().map(Vec::as_slice))?;
        if let Actions::Box(a) = &self.actions {
            finite("actions", a.iter().map(Vec::as_slice))?;
        }
        for (row, v) in self.rewards.iter().enumerate() {
            if !v.is_finite() {
                return Err(TrajectoryError::NotFinite {
                    what: "rewards".into(),
                    row,
                    col: 0,
                    value: *v,
                });
            }
        }
        for (name, values) in &self.reward_terms {
            if let Some((row, v)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(TrajectoryError::NotFinite {
                    what: format!("reward_terms.{name}"),
                    row,
                    col: 0,
                    value: *v,
                });
            }
        }
        // The return (what synthetic labels, the catalog and the results compare), then every
        // reward within f32's range, which keeps the sum over any window of steps (a segment's)
        // finite as well.
        let sum = |what: String, values: &[f64]| {
            let s: f64 = values.iter().sum();
            if s.is_finite() {
                Ok(())
            } else {
                Err(TrajectoryError::NotFiniteSum { what, sum: s })
            }
        };
        sum("rewards".into(), &self.rewards)?;
        for (name, values) in &self.reward_terms {
            sum(format!("reward_terms.{name}"), values)?;
        }
        finite_f32("rewards", self.rewards.chunks(1))?;
        for (name, values) in &self.reward_terms {
            finite_f32(&format!("reward_terms.{name}"), values.chunks(1))?;
        }
        Ok(())
    }

    /// The check at every entry of trajectories into pairlab (an upload, `pairs add`, a job's
    /// data, a Minari import): [`Trajectory::validate`], and an env this process knows: a
    /// native env, one of Gymnasium's models or a model registered in a data dir in use
    /// ([`crate::sim::models::use_data_dir`]). Reading a file (`validate` alone) accepts any
    /// model name, so that what needs only the arrays can read a model's trajectories
    /// anywhere; what enters a project must name a model it can render and roll out.
    pub fn admit(&self) -> Result<(), TrajectoryError> {
        if self.env_id.model().is_some() {
            self.spec().dims()?;
        }
        self.validate()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("trajectory of model {model} has {got}, the registered model has {want}")]
    ModelSizes {
        model: String,
        got: String,
        want: String,
    },
    #[error("cannot read or write {path}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {problem}")]
    Format { path: PathBuf, problem: String },
    #[error("{path}: not a readable Parquet file")]
    Parquet {
        path: PathBuf,
        source: parquet::errors::ParquetError,
    },
    #[error("{path}, row {row}: bad trajectory: {problem}")]
    InvalidRow {
        path: PathBuf,
        row: usize,
        problem: Box<TrajectoryError>,
    },
    #[error("{path}, line {line}: not a trajectory")]
    Parse {
        path: PathBuf,
        line: usize,
        source: serde_json::Error,
    },
    /// `problem` is in the message itself (not a `source`), so every display of it, a job's
    /// error or an API answer included, says what is wrong.
    #[error("{path}, line {line}: bad trajectory: {problem}")]
    Invalid {
        path: PathBuf,
        line: usize,
        problem: Box<TrajectoryError>,
    },
    #[error("{what} has {got} rows, expected {want}")]
    Shape {
        what: &'static str,
        got: usize,
        want: usize,
    },
    #[error("{what} row {row} has {got} entries, {env} has {want}")]
    Width {
        what: &'static str,
        row: usize,
        got: usize,
        want: usize,
        env: EnvId,
    },
    #[error(
        "the actions are not of {env}'s kind (float vectors for Box spaces, integers for Discrete)"
    )]
    ActionKind { env: EnvId },
    #[error("reward term {name} has {got} values, expected {want}")]
    Term {
        name: String,
        got: usize,
        want: usize,
    },
    #[error("noise_window [{start}, {end}) does not lie within the {steps} steps")]
    NoiseWindow {
        start: usize,
        end: usize,
        steps: usize,
    },
    #[error("noise_cost must be a finite number >= 0, got {0}")]
    NoiseCost(f64),
    #[error("{what}[{row}][{col}] is {value}, not a finite number")]
    NotFinite {
        what: String,
        row: usize,
        col: usize,
        value: f64,
    },
    #[error(
        "{what}[{row}][{col}] is {value:e}, beyond float32's range (±3.4e38): training reads it as f32"
    )]
    BeyondF32 {
        what: String,
        row: usize,
        col: usize,
        value: f64,
    },
    #[error("{what} sum to {sum}: a return must be a finite number")]
    NotFiniteSum { what: String, sum: f64 },
    #[error("temperature must be a finite number >= 0, got {0}")]
    Temperature(f32),
}

/// The first non-finite value of `rows`, as an error naming where it is.
fn finite<'a, T: Copy + Into<f64> + 'a>(
    what: &str,
    rows: impl IntoIterator<Item = &'a [T]>,
) -> Result<(), TrajectoryError> {
    for (row, r) in rows.into_iter().enumerate() {
        if let Some((col, v)) = r
            .iter()
            .enumerate()
            .find(|(_, v)| !(**v).into().is_finite())
        {
            return Err(TrajectoryError::NotFinite {
                what: what.to_string(),
                row,
                col,
                value: (*v).into(),
            });
        }
    }
    Ok(())
}

/// The first value of `rows` that is not finite as f32 (NaN, infinite, or beyond ±3.4e38).
fn finite_f32<'a>(
    what: &str,
    rows: impl IntoIterator<Item = &'a [f64]>,
) -> Result<(), TrajectoryError> {
    for (row, r) in rows.into_iter().enumerate() {
        if let Some((col, &value)) = r
            .iter()
            .enumerate()
            .find(|(_, v)| !(**v as f32).is_finite())
        {
            let (what, value) = (what.to_string(), value);
            return Err(if value.is_finite() {
                TrajectoryError::BeyondF32 {
                    what,
                    row,
                    col,
                    value,
                }
            } else {
                TrajectoryError::NotFinite {
                    what,
                    row,
                    col,
                    value,
                }
            });
        }
    }
    Ok(())
}

/// Reads a JSON-lines file of trajectories, checking each.
pub fn read_jsonl(path: &Path) -> Result<Vec<Trajectory>, TrajectoryError> {
    let io = |source| TrajectoryError::Io {
        path: path.to_path_buf(),
        source,
    };
    let reader = BufReader::new(File::open(path).map_err(io)?);
    let mut out = Vec::new();
    for (i, line) in reader.lines().enumerate() {
        let line = line.map_err(io)?;
        if line.trim().is_empty() {
            continue;
        }
        out.push(parse_line(path, i + 1, &line)?);
    }
    Ok(out)
}

/// The two trajectory file formats.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FileFormat {
    Jsonl,
    Parquet,
}

impl FileFormat {
    /// The format a file to be written gets from its name: `.parquet`, or `.jsonl` (`.ndjson`,
    /// `.json` too).
    pub fn for_path(path: &Path) -> Result<FileFormat, TrajectoryError> {
        match path.extension().and_then(|e| e.to_str()) {
            Some("parquet") => Ok(FileFormat::Parquet),
            Some("jsonl" | "ndjson" | "json") => Ok(FileFormat::Jsonl),
            other => Err(TrajectoryError::Format {
                path: path.to_path_buf(),
                problem: format!(
                    "cannot tell the trajectory format from the extension {}: name the file .parquet or .jsonl",
                    other
                        .map(|e| format!(".{e}"))
                        .unwrap_or_else(|| "(none)".into())
                ),
            }),
        }
    }

    /// The format of an existing file, from its first bytes (Parquet's magic), whatever its name.
    pub fn sniff(path: &Path) -> Result<FileFormat, TrajectoryError> {
        let io = |source| TrajectoryError::Io {
            path: path.to_path_buf(),
            source,
        };
        let mut head = [0u8; 4];
        let mut f = File::open(path).map_err(io)?;
        let mut n = 0;
        while n < 4 {
            match f.read(&mut head[n..]).map_err(io)? {
                0 => break,
                k => n += k,
            }
        }
        Ok(if n == 4 && &head == super::columnar::MAGIC {
            FileFormat::Parquet
        } else {
            FileFormat::Jsonl
        })
    }
}

/// Which of a trajectory's arrays a reader fills in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Columns {
    /// Everything.
    All,
    /// What training reads: all but the per-step physics states `qpos`/`qvel` (left empty;
    /// the start state `qpos0`/`qvel0` is kept) and the reward terms (left out; the rewards
    /// stay). In a Parquet file those columns are not decoded at all.
    Training,
}

/// The columns [`Columns::Training`] leaves out.
const NOT_FOR_TRAINING: [&str; 3] = ["qpos", "qvel", "reward_terms"];

/// Parquet files up to this size are read into memory whole before decoding.
const WHOLE_READ_BYTES: u64 = 32 << 20;

/// Reads a trajectory file of either format, checking each trajectory.
pub fn read_file(path: &Path) -> Result<Vec<Trajectory>, TrajectoryError> {
    TrajectoryReader::open(path)?.collect()
}

/// [`read_file`] of only `columns`.
pub fn read_file_columns(
    path: &Path,
    columns: Columns,
) -> Result<Vec<Trajectory>, TrajectoryError> {
    TrajectoryReader::open_columns(path, columns)?.collect()
}

/// The trajectories of a file, one at a time (a Parquet file is decoded a few rows at a time, so
/// a large file is never held whole).
pub enum TrajectoryReader {
    Jsonl {
        path: PathBuf,
        lines: std::iter::Enumerate<std::io::Lines<BufReader<File>>>,
        columns: Columns,
    },
    Parquet {
        path: PathBuf,
        batches: parquet::arrow::arrow_reader::ParquetRecordBatchReader,
        pending: std::collections::VecDeque<Trajectory>,
        row: usize,
        columns: Columns,
    },
}

impl TrajectoryReader {
    pub fn open(path: &Path) -> Result<TrajectoryReader, TrajectoryError> {
        Self::open_columns(path, Columns::All)
    }

    /// A reader of only `columns` (a Parquet file's other columns are not decoded).
    pub fn open_columns(
        path: &Path,
        columns: Columns,
    ) -> Result<TrajectoryReader, TrajectoryError> {
        let io = |source| TrajectoryError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(io)?;
        Ok(match FileFormat::sniff(path)? {
            FileFormat::Jsonl => TrajectoryReader::Jsonl {
                path: path.to_path_buf(),
                lines: BufReader::new(file).lines().enumerate(),
                columns,
            },
            FileFormat::Parquet => {
                let pq = |source| TrajectoryError::Parquet {
                    path: path.to_path_buf(),
                    source,
                };
                use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder as Builder;
                let check = |schema: &arrow_schema::Schema| {
                    super::columnar::check_schema(schema).map_err(|problem| {
                        TrajectoryError::Format {
                            path: path.to_path_buf(),
                            problem,
                        }
                    })
                };
                // A small file (a store object, a short run) is read whole, in one system
                // call, rather than a read per column chunk; a large one is streamed.
                let len = file.metadata().map_err(io)?.len();
                fn finish<T: parquet::file::reader::ChunkReader + 'static>(
                    builder: Builder<T>,
                    columns: Columns,
                ) -> parquet::errors::Result<parquet::arrow::arrow_reader::ParquetRecordBatchReader>
                {
                    let builder = builder.with_batch_size(8);
                    if columns == Columns::All {
                        return builder.build();
                    }
                    let keep: Vec<usize> = builder
                        .schema()
                        .fields()
                        .iter()
                        .enumerate()
                        .filter(|(_, f)| !NOT_FOR_TRAINING.contains(&f.name().as_str()))
                        .map(|(i, _)| i)
                        .collect();
                    let mask =
                        parquet::arrow::ProjectionMask::roots(builder.parquet_schema(), keep);
                    builder.with_projection(mask).build()
                }
                let batches = if len <= WHOLE_READ_BYTES {
                    let mut bytes = Vec::with_capacity(len as usize);
                    (&file).read_to_end(&mut bytes).map_err(io)?;
                    let builder = Builder::try_new(bytes::Bytes::from(bytes)).map_err(pq)?;
                    check(builder.schema())?;
                    finish(builder, columns)
                } else {
                    let builder = Builder::try_new(file).map_err(pq)?;
                    check(builder.schema())?;
                    finish(builder, columns)
                };
                TrajectoryReader::Parquet {
                    path: path.to_path_buf(),
                    batches: batches.map_err(pq)?,
                    pending: Default::default(),
                    row: 0,
                    columns,
                }
            }
        })
    }
}

impl Iterator for TrajectoryReader {
    type Item = Result<Trajectory, TrajectoryError>;

    fn next(&mut self) -> Option<Self::Item> {
        match self {
            TrajectoryReader::Jsonl {
                path,
                lines,
                columns,
            } => loop {
                let (i, line) = lines.next()?;
                let line = match line {
                    Ok(l) => l,
                    Err(source) => {
                        return Some(Err(TrajectoryError::Io {
                            path: path.clone(),
                            source,
                        }));
                    }
                };
                if line.trim().is_empty() {
                    continue;
                }
                return Some(parse_line(path, i + 1, &line).map(|mut t| {
                    if *columns == Columns::Training {
                        t.keep_training_columns();
                    }
                    t
                }));
            },
            TrajectoryReader::Parquet {
                path,
                batches,
                pending,
                row,
                columns,
            } => {
                while pending.is_empty() {
                    let b = match batches.next()? {
                        Ok(b) => b,
                        Err(e) => {
                            return Some(Err(TrajectoryError::Parquet {
                                path: path.clone(),
                                source: e.into(),
                            }));
                        }
                    };
                    match super::columnar::rows_of_batch(&b, *columns) {
                        Ok(ts) => pending.extend(ts),
                        Err(problem) => {
                            return Some(Err(TrajectoryError::Format {
                                path: path.clone(),
                                problem: format!("row {} on: {problem}", *row),
                            }));
                        }
                    }
                }
                let t = pending.pop_front()?;
                let r = *row;
                *row += 1;
                Some(
                    t.check(*columns)
                        .map(|()| t)
                        .map_err(|e| TrajectoryError::InvalidRow {
                            path: path.clone(),
                            row: r,
                            problem: Box::new(e),
                        }),
                )
            }
        }
    }
}

fn parse_line(path: &Path, line: usize, text: &str) -> Result<Trajectory, TrajectoryError> {
    let t: Trajectory = serde_json::from_str(text).map_err(|source| TrajectoryError::Parse {
        path: path.to_path_buf(),
        line,
        source,
    })?;
    t.validate().map_err(|e| TrajectoryError::Invalid {
        path: path.to_path_buf(),
        line,
        problem: Box::new(e),
    })?;
    Ok(t)
}

/// One trajectory from a store object's bytes, either format.
pub fn decode_object(bytes: &[u8], what: &Path) -> Result<Trajectory, TrajectoryError> {
    let t = if bytes.starts_with(super::columnar::MAGIC) {
        let builder = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
            bytes::Bytes::copy_from_slice(bytes),
        )
        .map_err(|source| TrajectoryError::Parquet {
            path: what.to_path_buf(),
            source,
        })?;
        let format = |problem| TrajectoryError::Format {
            path: what.to_path_buf(),
            problem,
        };
        super::columnar::check_schema(builder.schema()).map_err(format)?;
        let mut ts = Vec::new();
        for b in builder.build().map_err(|source| TrajectoryError::Parquet {
            path: what.to_path_buf(),
            source,
        })? {
            let b = b.map_err(|e| TrajectoryError::Parquet {
                path: what.to_path_buf(),
                source: e.into(),
            })?;
            ts.extend(super::columnar::rows(&b).map_err(format)?);
        }
        if ts.len() != 1 {
            return Err(format(format!(
                "a trajectory object holds one trajectory, this one {}",
                ts.len()
            )));
        }
        ts.pop().expect("one")
    } else {
        serde_json::from_slice(bytes).map_err(|source| TrajectoryError::Parse {
            path: what.to_path_buf(),
            line: 1,
            source,
        })?
    };
    t.validate().map_err(|e| TrajectoryError::Invalid {
        path: what.to_path_buf(),
        line: 1,
        problem: Box::new(e),
    })?;
    Ok(t)
}

/// A trajectory file being written, in the format its name says (`FileFormat::for_path`); like
/// `JsonlWriter`, nothing is at `path` until `finish`.
pub enum TrajectoryWriter {
    Jsonl(JsonlWriter),
    Parquet(Box<ParquetWriter>),
}

impl TrajectoryWriter {
    pub fn create(path: &Path) -> Result<Self, TrajectoryError> {
        Ok(match FileFormat::for_path(path)? {
            FileFormat::Jsonl => TrajectoryWriter::Jsonl(JsonlWriter::create(path)?),
            FileFormat::Parquet => {
                TrajectoryWriter::Parquet(Box::new(ParquetWriter::create(path)?))
            }
        })
    }

    pub fn write(&mut self, t: &Trajectory) -> Result<(), TrajectoryError> {
        match self {
            TrajectoryWriter::Jsonl(w) => w.write(t),
            TrajectoryWriter::Parquet(w) => w.write(t),
        }
    }

    pub fn finish(self) -> Result<(), TrajectoryError> {
        match self {
            TrajectoryWriter::Jsonl(w) => w.finish(),
            TrajectoryWriter::Parquet(w) => (*w).finish(),
        }
    }
}

/// Writes trajectories (of one env) as Parquet to a temporary file beside `path`, in row groups
/// of about `ROW_GROUP_BYTES`, then renames it into place.
pub struct ParquetWriter {
    tmp: PathBuf,
    path: PathBuf,
    file: Option<File>,
    writer: Option<(super::columnar::Layout, parquet::arrow::ArrowWriter<File>)>,
    held: Vec<Trajectory>,
    held_bytes: usize,
}

/// Buffered rows are encoded once they hold this many bytes of floats; the writer closes a row
/// group at about the same size, so a reader holds no more than that at once.
const ROW_GROUP_BYTES: usize = 32 << 20;

fn partial_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned());
    path.with_file_name(format!(
        ".{}.{}.partial",
        name.unwrap_or_else(|| "trajectories".into()),
        std::process::id()
    ))
}

impl ParquetWriter {
    pub fn create(path: &Path) -> Result<Self, TrajectoryError> {
        let tmp = partial_path(path);
        let file = File::create(&tmp).map_err(|source| TrajectoryError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(ParquetWriter {
            tmp,
            path: path.to_path_buf(),
            file: Some(file),
            writer: None,
            held: Vec::new(),
            held_bytes: 0,
        })
    }

    fn format_err(&self, problem: String) -> TrajectoryError {
        TrajectoryError::Format {
            path: self.path.clone(),
            problem,
        }
    }

    fn pq_err(&self, source: parquet::errors::ParquetError) -> TrajectoryError {
        TrajectoryError::Parquet {
            path: self.tmp.clone(),
            source,
        }
    }

    pub fn write(&mut self, t: &Trajectory) -> Result<(), TrajectoryError> {
        if self.writer.is_none() {
            let layout = super::columnar::Layout::of(t);
            let file = self.file.take().expect("file is open until the first row");
            let w = super::columnar::writer(&layout, file).map_err(|p| self.format_err(p))?;
            self.writer = Some((layout, w));
        }
        let (layout, _) = self.writer.as_ref().expect("set above");
        if let Some(m) = layout.mismatch(t) {
            return Err(self.format_err(m));
        }
        let floats = t.observations.len() * (t.observations.first().map_or(0, Vec::len) + 2)
            + t.qpos.len() * (t.qpos0.len() + t.qvel0.len());
        self.held_bytes += 8 * floats;
        self.held.push(t.clone());
        if self.held_bytes >= ROW_GROUP_BYTES / 4 {
            self.encode_held()?;
        }
        Ok(())
    }

    fn encode_held(&mut self) -> Result<(), TrajectoryError> {
        if self.held.is_empty() {
            return Ok(());
        }
        let held = std::mem::take(&mut self.held);
        self.held_bytes = 0;
        let (layout, w) = self.writer.as_mut().expect("a row was written");
        let refs: Vec<&Trajectory> = held.iter().collect();
        let batch = super::columnar::batch(layout, &refs).map_err(|p| TrajectoryError::Format {
            path: self.path.clone(),
            problem: p,
        })?;
        let r = w.write(&batch).and_then(|()| {
            if w.in_progress_size() >= ROW_GROUP_BYTES {
                w.flush()
            } else {
                Ok(())
            }
        });
        r.map_err(|e| self.pq_err(e))
    }

    /// Encodes what is held, writes the footer, syncs and moves the file into place.
    pub fn finish(mut self) -> Result<(), TrajectoryError> {
        self.encode_held()?;
        let file = match self.writer.take() {
            Some((_, w)) => w.into_inner().map_err(|e| self.pq_err(e))?,
            None => {
                // No trajectory: a valid file of no rows (its env unknown, so CartPole's schema).
                let layout = super::columnar::Layout {
                    env_id: crate::sim::EnvId::CartPoleV1,
                    obs_layout: None,
                    obs: 4,
                    obs_f32: true,
                    nq: 2,
                    nv: 2,
                    action: None,
                    terms: Vec::new(),
                };
                let file = self.file.take().expect("no row was written");
                let w = super::columnar::writer(&layout, file).map_err(|p| self.format_err(p))?;
                w.into_inner().map_err(|e| self.pq_err(e))?
            }
        };
        let io = |p: &Path, source| TrajectoryError::Io {
            path: p.to_path_buf(),
            source,
        };
        file.sync_all().map_err(|e| io(&self.tmp, e))?;
        std::fs::rename(&self.tmp, &self.path).map_err(|e| io(&self.path, e))
    }
}

impl Drop for ParquetWriter {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.tmp);
    }
}

/// Writes trajectories as JSON lines to a temporary file beside `path`, then renames it into
/// place: a killed process or a full disk leaves the old file (or none), never half a file.
pub struct JsonlWriter {
    tmp: PathBuf,
    path: PathBuf,
    out: Option<BufWriter<File>>,
    unsynced: usize,
}

/// Bytes written between two `sync_data` calls: the disk catches up while the caller computes,
/// instead of all at once in `finish`.
const SYNC_EVERY: usize = 16 << 20;

impl JsonlWriter {
    pub fn create(path: &Path) -> Result<Self, TrajectoryError> {
        let tmp = partial_path(path);
        // Named after the file the user asked for: the temporary one is an implementation detail.
        let file = File::create(&tmp).map_err(|source| TrajectoryError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(JsonlWriter {
            tmp,
            path: path.to_path_buf(),
            out: Some(BufWriter::with_capacity(1 << 20, file)),
            unsynced: 0,
        })
    }

    pub fn write(&mut self, t: &Trajectory) -> Result<(), TrajectoryError> {
        self.write_value(t)
    }

    /// Writes any serialisable record as one line.
    pub fn write_value<T: Serialize>(&mut self, t: &T) -> Result<(), TrajectoryError> {
        let io = |source| TrajectoryError::Io {
            path: self.tmp.clone(),
            source,
        };
        let out = self.out.as_mut().expect("writer is open until finish");
        let line = serde_json::to_vec(t).map_err(|e| io(e.into()))?;
        out.write_all(&line).map_err(io)?;
        out.write_all(b"\n").map_err(io)?;
        self.unsynced += line.len() + 1;
        if self.unsynced >= SYNC_EVERY {
            out.flush().map_err(io)?;
            out.get_ref().sync_data().map_err(io)?;
            self.unsynced = 0;
        }
        Ok(())
    }

    /// Flushes, syncs and moves the file into place.
    pub fn finish(mut self) -> Result<(), TrajectoryError> {
        let io = |p: &Path, source| TrajectoryError::Io {
            path: p.to_path_buf(),
            source,
        };
        let out = self.out.take().expect("writer is open until finish");
        let file = out
            .into_inner()
            .map_err(|e| io(&self.tmp, e.into_error()))?;
        file.sync_all().map_err(|e| io(&self.tmp, e))?;
        std::fs::rename(&self.tmp, &self.path).map_err(|e| io(&self.path, e))
    }
}

impl Drop for JsonlWriter {
    fn drop(&mut self) {
        // After `finish` the temporary file is gone; otherwise do not leave it behind.
        let _ = std::fs::remove_file(&self.tmp);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Trajectory {
        Trajectory {
            env_id: EnvId::CartPoleV1,
            obs_layout: None,
            seed: 3,
            policy: "zero".into(),
            policy_seed: None,
            temperature: None,
            qpos0: vec![0.0, 0.0],
            qvel0: vec![0.0, 0.0],
            observations: vec![vec![0.0; 4], vec![0.5; 4]],
            actions: Actions::Discrete(vec![1]),
            rewards: vec![1.0],
            reward_terms: BTreeMap::new(),
            terminated: false,
            truncated: false,
            noise_window: None,
            noise_cost: None,
            qpos: vec![vec![0.0; 2]; 2],
            qvel: vec![vec![0.0; 2]; 2],
        }
    }

    /// Issue 31: numbers the code cannot use (beyond f32 where networks read f32, a return that
    /// overflows) and unknown envs are refused, each naming where it is.
    #[test]
    fn values_beyond_f32_returns_that_overflow_and_unknown_envs_are_refused() {
        let refused = |t: &Trajectory| t.validate().unwrap_err().to_string();
        let mut t = tiny();
        t.observations[1][2] = 1e39;
        assert_eq!(
            refused(&t),
            "observations[1][2] is 1e39, beyond float32's range (±3.4e38): training reads it as f32"
        );
        t.observations[1][2] = 1e300;
        assert!(refused(&t).starts_with("observations[1][2] is 1e300, beyond"));
        t.observations[1][2] = f32::MAX as f64;
        t.validate().unwrap();

        let mut t = tiny();
        t.actions = Actions::Discrete(vec![1, 0]);
        t.observations.push(vec![0.0; 4]);
        t.qpos.push(vec![0.0; 2]);
        t.qvel.push(vec![0.0; 2]);
        t.rewards = vec![1.7e308, 1.7e308];
        assert_eq!(
            refused(&t),
            "rewards sum to inf: a return must be a finite number"
        );
        t.rewards = vec![1e300, -1e300];
        assert!(refused(&t).starts_with("rewards[0][0] is 1e300, beyond float32's range"));
        t.rewards = vec![1.0, 1.0];
        t.reward_terms
            .insert("reward_ctrl".into(), vec![-1.7e308, -1.7e308]);
        assert_eq!(
            refused(&t),
            "reward_terms.reward_ctrl sum to -inf: a return must be a finite number"
        );
        t.reward_terms.clear();
        t.temperature = Some(f32::NAN);
        assert!(refused(&t).starts_with("temperature must be"));
        t.temperature = None;
        t.admit().unwrap();

        // An env nobody registered: read from a file it is a model's name (the arrays are
        // usable), at an entry it is refused, naming the known ones.
        let mut t = tiny();
        t.env_id = "No-such-env-v0".parse().unwrap();
        t.actions = Actions::Box(vec![vec![0.0]]);
        t.rewards.clear();
        t.validate().unwrap();
        let e = t.admit().unwrap_err().to_string();
        assert!(
            e.contains("no env or model named \"No-such-env-v0\"") && e.contains("Pusher-v5"),
            "{e}"
        );
        // One of Gymnasium's models is known everywhere.
        let mut r = tiny();
        r.env_id = "Reacher-v5".parse().unwrap();
        assert!(!matches!(
            r.admit(),
            Err(TrajectoryError::Sim(SimError::UnknownModel { .. }))
        ));
    }

    #[test]
    fn write_then_read_round_trips_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.jsonl");
        let mut t = tiny();
        t.observations[1] = vec![0.1 + 0.2, -1e-300, 1.0 / 3.0, f32::MAX as f64];
        t.qpos[1] = vec![f64::MAX, -f64::MAX];
        let mut w = JsonlWriter::create(&path).unwrap();
        w.write(&t).unwrap();
        w.write(&tiny()).unwrap();
        assert!(!path.exists(), "nothing at the target before finish");
        w.finish().unwrap();
        assert_eq!(read_jsonl(&path).unwrap(), vec![t, tiny()]);
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            1,
            "no temporary left"
        );
    }

    /// Every native env, and a registered model (Gymnasium's Reacher: no rewards).
    fn envs() -> Vec<EnvId> {
        let mut e = EnvId::ALL.to_vec();
        e.push("Reacher-v5".parse().unwrap());
        e
    }

    /// Real episodes of every env, with the optional fields set on some.
    fn real() -> Vec<Trajectory> {
        use crate::rollout::{PolicyChoice, RolloutConfig, rollout};
        let mut out = Vec::new();
        for env in envs() {
            let config = RolloutConfig {
                spec: EnvSpec::new(env),
                policy: PolicyChoice::Random,
                episodes: 3,
                seed: 11,
                threads: Some(1),
                temperature: 1.0,
                deterministic: false,
                group: 1,
                branch: None,
                branch_before_end: None,
            };
            let mut ts = Vec::new();
            rollout(&config, |t| {
                ts.push(t.clone());
                Ok(())
            })
            .unwrap();
            ts[1].noise_window = Some([1, 3]);
            ts[1].noise_cost = Some(0.25);
            ts[1].temperature = Some(1.25);
            ts[2].policy_seed = None;
            out.push(ts);
        }
        out.into_iter().flatten().collect()
    }

    fn by_env(ts: &[Trajectory]) -> Vec<Vec<Trajectory>> {
        envs()
            .iter()
            .map(|e| ts.iter().filter(|t| t.env_id == *e).cloned().collect())
            .collect()
    }

    #[test]
    fn parquet_files_round_trip_bit_for_bit_and_convert_back_to_the_same_json() {
        let dir = tempfile::tempdir().unwrap();
        for ts in by_env(&real()) {
            assert!(ts[0].is_empty() || ts[0].validate().is_ok());
            let pq = dir.path().join(format!("{}.parquet", ts[0].env_id));
            let mut w = TrajectoryWriter::create(&pq).unwrap();
            for t in &ts {
                w.write(t).unwrap();
            }
            w.finish().unwrap();
            assert_eq!(FileFormat::sniff(&pq).unwrap(), FileFormat::Parquet);
            let back = read_file(&pq).unwrap();
            assert_eq!(back, ts, "{}", ts[0].env_id);
            // Every float's bits, not only its value.
            let bits = |t: &Trajectory| serde_json::to_string(t).unwrap();
            assert_eq!(
                back.iter().map(bits).collect::<Vec<_>>(),
                ts.iter().map(bits).collect::<Vec<_>>()
            );
            // JSON -> Parquet -> JSON gives the same bytes.
            let jl = dir.path().join("a.jsonl");
            let mut w = TrajectoryWriter::create(&jl).unwrap();
            for t in &back {
                w.write(t).unwrap();
            }
            w.finish().unwrap();
            let mut direct = JsonlWriter::create(&dir.path().join("b.jsonl")).unwrap();
            for t in &ts {
                direct.write(t).unwrap();
            }
            direct.finish().unwrap();
            assert_eq!(
                std::fs::read(&jl).unwrap(),
                std::fs::read(dir.path().join("b.jsonl")).unwrap()
            );
            // A store object of one trajectory decodes to it, and the same trajectory always
            // makes the same bytes (the store addresses objects by content).
            let obj = crate::data::columnar::encode(&ts[1]).unwrap();
            assert_eq!(obj, crate::data::columnar::encode(&ts[1].clone()).unwrap());
            assert_eq!(decode_object(&obj, Path::new("obj")).unwrap(), ts[1]);
        }
    }

    #[test]
    fn parquet_is_several_times_smaller_than_json() {
        let dir = tempfile::tempdir().unwrap();
        let ts: Vec<Trajectory> = real()
            .into_iter()
            .filter(|t| t.env_id == EnvId::PusherV5)
            .collect();
        let (pq, jl) = (dir.path().join("t.parquet"), dir.path().join("t.jsonl"));
        for p in [&pq, &jl] {
            let mut w = TrajectoryWriter::create(p).unwrap();
            for t in &ts {
                w.write(t).unwrap();
            }
            w.finish().unwrap();
        }
        let size = |p: &Path| std::fs::metadata(p).unwrap().len();
        assert!(size(&pq) * 2 < size(&jl), "{} vs {}", size(&pq), size(&jl));
    }

    #[test]
    fn parquet_refusals_say_what_is_wrong() {
        let dir = tempfile::tempdir().unwrap();
        let ts = real();
        // One env per file.
        let p = dir.path().join("mixed.parquet");
        let mut w = TrajectoryWriter::create(&p).unwrap();
        w.write(&ts[0]).unwrap();
        let e = w
            .write(ts.iter().find(|t| t.env_id != ts[0].env_id).unwrap())
            .unwrap_err();
        assert!(e.to_string().contains("holds one env"), "{e}");
        drop(w);
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            0,
            "nothing left behind"
        );
        // Not a float32 CartPole observation.
        let mut t = tiny();
        t.observations[1][0] = 0.1;
        let e = crate::data::columnar::encode(&t).unwrap_err();
        assert!(e.contains("float32"), "{e}");
        // An unknown extension.
        let e = TrajectoryWriter::create(&dir.path().join("t.csv"))
            .err()
            .unwrap();
        assert!(e.to_string().contains(".csv"), "{e}");
        // A Parquet file that is not of trajectories, and one from a newer pairlab.
        let layout = crate::data::columnar::Layout::of(&tiny());
        let write_with = |meta: &[(&str, &str)], name: &str| {
            let schema = layout.schema();
            let mut m = schema.metadata().clone();
            for (k, v) in meta {
                m.insert(k.to_string(), v.to_string());
            }
            let schema = std::sync::Arc::new(arrow_schema::Schema::new_with_metadata(
                schema.fields().clone(),
                m,
            ));
            let batch = crate::data::columnar::batch(&layout, &[&tiny()]).unwrap();
            let batch = arrow_array::RecordBatch::try_new(schema.clone(), batch.columns().to_vec())
                .unwrap();
            let path = dir.path().join(name);
            let mut w =
                parquet::arrow::ArrowWriter::try_new(File::create(&path).unwrap(), schema, None)
                    .unwrap();
            w.write(&batch).unwrap();
            w.close().unwrap();
            path
        };
        let e = read_file(&write_with(
            &[("pairlab.format", "something-else")],
            "other.parquet",
        ))
        .unwrap_err();
        assert!(e.to_string().contains("not of pairlab trajectories"), "{e}");
        let e = read_file(&write_with(&[("pairlab.version", "9")], "newer.parquet")).unwrap_err();
        assert!(e.to_string().contains("version 9"), "{e}");
        assert_eq!(
            read_file(&write_with(&[], "fine.parquet")).unwrap(),
            vec![tiny()]
        );
        // A truncated file.
        let good = write_with(&[], "cut.parquet");
        let bytes = std::fs::read(&good).unwrap();
        std::fs::write(&good, &bytes[..bytes.len() / 2]).unwrap();
        let e = read_file(&good).unwrap_err();
        assert!(e.to_string().contains("not a readable Parquet file"), "{e}");
        // A row that breaks a trajectory's own rules is named.
        let mut t = tiny();
        t.rewards[0] = f64::NAN;
        let p = dir.path().join("nan.parquet");
        let mut w = ParquetWriter::create(&p).unwrap();
        w.write(&tiny()).unwrap();
        w.write(&t).unwrap();
        w.finish().unwrap();
        let e = read_file(&p).unwrap_err();
        assert!(
            e.to_string()
                .contains("row 1: bad trajectory: rewards[0][0] is NaN"),
            "{e}"
        );
    }

    #[test]
    fn an_unfinished_writer_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.jsonl");
        let mut w = JsonlWriter::create(&path).unwrap();
        w.write(&tiny()).unwrap();
        drop(w);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn malformed_files_name_the_line_and_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.jsonl");
        let good = serde_json::to_string(&tiny()).unwrap();
        std::fs::write(&path, format!("{good}\n{{\"env_id\": \"CartPole-v1\"}}\n")).unwrap();
        let e = read_jsonl(&path).unwrap_err();
        assert!(matches!(e, TrajectoryError::Parse { line: 2, .. }), "{e}");
        assert!(e.to_string().contains("line 2"));

        let mut t = tiny();
        t.rewards.push(1.0);
        std::fs::write(&path, serde_json::to_string(&t).unwrap()).unwrap();
        let e = read_jsonl(&path).unwrap_err();
        let TrajectoryError::Invalid {
            line: 1,
            problem: source,
            ..
        } = &e
        else {
            panic!("{e}")
        };
        assert_eq!(source.to_string(), "rewards has 2 rows, expected 1");

        let mut t = tiny();
        t.observations[1].push(0.0);
        std::fs::write(&path, serde_json::to_string(&t).unwrap()).unwrap();
        let e = read_jsonl(&path).unwrap_err();
        let TrajectoryError::Invalid {
            problem: source, ..
        } = &e
        else {
            panic!("{e}")
        };
        assert_eq!(
            source.to_string(),
            "observations row 1 has 5 entries, CartPole-v1 has 4"
        );

        let mut t = tiny();
        t.actions = Actions::Box(vec![vec![1.0]]);
        std::fs::write(&path, serde_json::to_string(&t).unwrap()).unwrap();
        let e = read_jsonl(&path).unwrap_err();
        assert!(
            matches!(&e, TrajectoryError::Invalid { problem: source, .. } if matches!(**source, TrajectoryError::ActionKind { .. })),
            "{e}"
        );

        let mut t = tiny();
        t.env_id = EnvId::PusherV5;
        let text = serde_json::to_string(&t)
            .unwrap()
            .replace("Pusher-v5", "Pusher-v9");
        std::fs::write(&path, text).unwrap();
        // Another name is a model's: the file reads (DPO needs only its arrays), and what
        // needs the model (rendering, rollouts) names it and the known ones.
        let back = read_jsonl(&path).unwrap();
        assert_eq!(back[0].env_id.as_str(), "Pusher-v9");
        let e = back[0].spec().dims().unwrap_err().to_string();
        assert!(e.contains("Pusher-v9") && e.contains("Pusher-v5"), "{e}");
    }
}
