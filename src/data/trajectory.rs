//! The trajectory record (see docs/formats.md) and its JSON-lines files.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::sim::{EnvId, EnvSpec, HumanoidObs};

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
    /// T rewards.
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
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    pub fn episode_return(&self) -> f64 {
        self.rewards.iter().sum()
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
        let t = self.rewards.len();
        let rows = |what: &'static str, got: usize, want: usize| {
            if got == want {
                Ok(())
            } else {
                Err(TrajectoryError::Shape { what, got, want })
            }
        };
        rows("observations", self.observations.len(), t + 1)?;
        rows("actions", self.actions.len(), t)?;
        rows("qpos", self.qpos.len(), t + 1)?;
        rows("qvel", self.qvel.len(), t + 1)?;
        let dims = self.spec().dims();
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
        // Every number finite: a NaN or an infinity would poison training and statistics.
        finite("observations", self.observations.iter().map(Vec::as_slice))?;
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
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    #[error("cannot read or write {path}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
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
        let t: Trajectory =
            serde_json::from_str(&line).map_err(|source| TrajectoryError::Parse {
                path: path.to_path_buf(),
                line: i + 1,
                source,
            })?;
        t.validate().map_err(|e| TrajectoryError::Invalid {
            path: path.to_path_buf(),
            line: i + 1,
            problem: Box::new(e),
        })?;
        out.push(t);
    }
    Ok(out)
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
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned());
        let tmp = path.with_file_name(format!(
            ".{}.{}.partial",
            name.unwrap_or_else(|| "trajectories".into()),
            std::process::id()
        ));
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
            observations: vec![vec![0.0; 4], vec![0.1; 4]],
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

    #[test]
    fn write_then_read_round_trips_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.jsonl");
        let mut t = tiny();
        t.observations[1] = vec![0.1 + 0.2, -1e-300, 1.0 / 3.0, f64::MAX];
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
        assert_eq!(source.to_string(), "observations has 2 rows, expected 3");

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
        let e = read_jsonl(&path).unwrap_err();
        let TrajectoryError::Parse { source, .. } = &e else {
            panic!("{e}")
        };
        assert!(source.to_string().contains("Pusher-v9"), "{source}");
    }
}
