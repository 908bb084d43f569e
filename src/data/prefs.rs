//! Preference datasets (JSON lines; docs/formats.md): one record per labeled pair, with the
//! chosen and rejected trajectories given by reference (file + line) or inline. The server's
//! export (`format=pairlab`) and DPO jobs write this format; `pairlab train dpo` reads it.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::trajectory::{JsonlWriter, Trajectory, TrajectoryError, read_file};

/// Where a trajectory of a pair is.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum TrajectoryRef {
    /// Line `index` (0-based) of a pairlab trajectory file; a relative `file` is relative to the
    /// preference file's folder.
    File { file: PathBuf, index: usize },
    /// The trajectory itself.
    Inline { trajectory: Box<Trajectory> },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LabelSource {
    Human,
    Synthetic,
}

/// One labeled pair.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Preference {
    pub pair_id: String,
    pub source: LabelSource,
    /// Who labeled it (absent for synthetic labels).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub labeler: Option<String>,
    /// The labeler judged the two about equal: a soft label of 0.5 (chosen/rejected are then
    /// just the two trajectories).
    #[serde(default)]
    pub tie: bool,
    pub chosen: TrajectoryRef,
    pub rejected: TrajectoryRef,
    /// Which trajectory the labeler saw on the left (`chosen` or `rejected`), if shown.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shown_left: Option<String>,
    /// Where the record came from in a server's database (its export sets these).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub provenance: Option<Provenance>,
}

/// A server-exported label's origin: which label row, when, and how it was given.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// The label's id (human) or the pair's id (synthetic) in the server's database.
    pub label_id: i64,
    /// Unix milliseconds.
    pub labeled_at: i64,
    /// Human labels: the key pressed and milliseconds from both videos ready to the press.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decision_ms: Option<i64>,
}

/// A pair with its trajectories loaded.
#[derive(Clone, Debug)]
pub struct LoadedPair {
    pub pair_id: String,
    pub tie: bool,
    pub chosen: Trajectory,
    pub rejected: Trajectory,
}

#[derive(Debug, thiserror::Error)]
pub enum PrefsError {
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    #[error("{path}, line {line}: not a preference record: {source}")]
    Parse {
        path: PathBuf,
        line: usize,
        source: serde_json::Error,
    },
    #[error("{path}, pair {pair}: {problem}")]
    Pair {
        path: PathBuf,
        pair: String,
        problem: String,
    },
    #[error("{path}: {problem}")]
    File { path: PathBuf, problem: String },
}

/// Reads a preference file and the trajectories it refers to, checking each pair (same env,
/// same start state).
pub fn load_pairs(path: &Path) -> Result<Vec<LoadedPair>, PrefsError> {
    let text = std::fs::read_to_string(path).map_err(|source| TrajectoryError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let base = path.parent().unwrap_or(Path::new("."));
    let mut files: HashMap<PathBuf, Vec<Trajectory>> = HashMap::new();
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let p: Preference = serde_json::from_str(line).map_err(|source| PrefsError::Parse {
            path: path.to_path_buf(),
            line: i + 1,
            source,
        })?;
        let pair_err = |problem: String| PrefsError::Pair {
            path: path.to_path_buf(),
            pair: p.pair_id.clone(),
            problem,
        };
        let mut resolve = |r: &TrajectoryRef| -> Result<Trajectory, PrefsError> {
            match r {
                TrajectoryRef::Inline { trajectory } => {
                    trajectory
                        .validate()
                        .map_err(|e| pair_err(format!("inline trajectory: {e}")))?;
                    Ok((**trajectory).clone())
                }
                TrajectoryRef::File { file, index } => {
                    let full = if file.is_absolute() {
                        file.clone()
                    } else {
                        base.join(file)
                    };
                    if !files.contains_key(&full) {
                        let t = read_file(&full)?;
                        files.insert(full.clone(), t);
                    }
                    let trajs = &files[&full];
                    trajs.get(*index).cloned().ok_or_else(|| {
                        pair_err(format!(
                            "{} has {} trajectories, no index {index}",
                            full.display(),
                            trajs.len()
                        ))
                    })
                }
            }
        };
        let chosen = resolve(&p.chosen)?;
        let rejected = resolve(&p.rejected)?;
        if chosen.spec() != rejected.spec() {
            return Err(pair_err(format!(
                "the trajectories are of different envs ({} and {})",
                chosen.env_id, rejected.env_id
            )));
        }
        if chosen.qpos0 != rejected.qpos0 || chosen.qvel0 != rejected.qvel0 {
            return Err(pair_err(
                "the two trajectories do not start from the same state".into(),
            ));
        }
        out.push(LoadedPair {
            pair_id: p.pair_id,
            tie: p.tie,
            chosen,
            rejected,
        });
    }
    if out.is_empty() {
        return Err(PrefsError::File {
            path: path.to_path_buf(),
            problem: "holds no preference pairs".into(),
        });
    }
    Ok(out)
}

/// What a synthetic label compares.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Score {
    /// The environment return (the paper's synthetic labels).
    #[default]
    Return,
    /// The return with the injected noise's own control cost added back
    /// (`return + noise_cost`): the noise's size, the same in expectation for both trajectories
    /// of a pair, then no longer decides the label; what the actions did does.
    Task,
}

crate::serde_names!(Score, "score");

impl Score {
    /// A trajectory's score (`Task` on a trajectory without `noise_cost`: its return).
    pub fn of(self, t: &Trajectory) -> f64 {
        match self {
            Score::Return => t.episode_return(),
            Score::Task => t.episode_return() + t.noise_cost.unwrap_or(0.0),
        }
    }
}

/// `pairlab label synthetic`: pairs lines (0, 1), (2, 3), ... of a trajectory file (as written
/// by `pairlab rollout --group 2`) and prefers the higher score (the return, or the return
/// without the noise's own control cost); equal scores are ties.
/// Returns the number of pairs written.
pub fn label_synthetic(trajectories: &Path, out: &Path, score: Score) -> Result<usize, PrefsError> {
    let trajs = read_file(trajectories)?;
    let file_err = |problem: String| PrefsError::File {
        path: trajectories.to_path_buf(),
        problem,
    };
    if trajs.len() < 2 || trajs.len() % 2 != 0 {
        return Err(file_err(format!(
            "holds {} trajectories; pairs need an even number of at least 2 (lines 2k, 2k+1)",
            trajs.len()
        )));
    }
    // References are written relative to the output's folder when both sit in the same one.
    let file_ref = match (trajectories.parent(), out.parent()) {
        (Some(a), Some(b)) if a == b => PathBuf::from(trajectories.file_name().unwrap_or_default()),
        _ => std::fs::canonicalize(trajectories).map_err(|e| file_err(e.to_string()))?,
    };
    let mut w = JsonlWriter::create(out)?;
    for (k, pair) in trajs.chunks(2).enumerate() {
        let (a, b) = (&pair[0], &pair[1]);
        if a.qpos0 != b.qpos0 || a.qvel0 != b.qvel0 || a.spec() != b.spec() {
            return Err(file_err(format!(
                "lines {} and {} do not start from the same state; roll out with --group 2",
                2 * k + 1,
                2 * k + 2
            )));
        }
        let (ra, rb) = (score.of(a), score.of(b));
        let (chosen, rejected) = if rb > ra {
            (2 * k + 1, 2 * k)
        } else {
            (2 * k, 2 * k + 1)
        };
        let p = Preference {
            pair_id: format!(
                "{}-{k}",
                trajectories
                    .file_stem()
                    .unwrap_or_default()
                    .to_string_lossy()
            ),
            source: LabelSource::Synthetic,
            labeler: None,
            tie: ra == rb,
            chosen: TrajectoryRef::File {
                file: file_ref.clone(),
                index: chosen,
            },
            rejected: TrajectoryRef::File {
                file: file_ref.clone(),
                index: rejected,
            },
            shown_left: None,
            provenance: None,
        };
        w.write_value(&p)?;
    }
    w.finish()?;
    Ok(trajs.len() / 2)
}
