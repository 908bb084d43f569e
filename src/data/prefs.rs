//! Preference datasets (JSON lines; docs/formats.md): one record per labeled pair, with the
//! chosen and rejected trajectories given by reference (file + line) or inline. The server's
//! export (`format=pairlab`) and DPO jobs write this format; `pairlab train dpo` reads it.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::trajectory::{
    Columns, JsonlWriter, Trajectory, TrajectoryError, read_file, read_file_columns,
};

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
    /// A segment pair: the steps `[start, end)` the labeler was shown of both trajectories
    /// (`data::segment`); absent: the whole episodes. DPO counts only these steps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segment: Option<[usize; 2]>,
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

/// A pair with its trajectories loaded, for training: without their per-step physics states
/// and reward terms (see [`Columns::Training`]).
#[derive(Clone, Debug)]
pub struct LoadedPair {
    pub pair_id: String,
    pub tie: bool,
    pub chosen: Trajectory,
    pub rejected: Trajectory,
    /// The steps shown, in a segment pair (checked against both trajectories).
    pub segment: Option<[usize; 2]>,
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
/// same start state). The trajectories come without their per-step physics states and reward
/// terms (training does not use them, and not decoding them is much of what loading saves). Each trajectory
/// file is read once, the files on all cores at once, and a trajectory is copied only where
/// several records name it.
pub fn load_pairs(path: &Path) -> Result<Vec<LoadedPair>, PrefsError> {
    let text = std::fs::read_to_string(path).map_err(|source| TrajectoryError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let base = path.parent().unwrap_or(Path::new("."));
    let mut records = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let p: Preference = serde_json::from_str(line).map_err(|source| PrefsError::Parse {
            path: path.to_path_buf(),
            line: i + 1,
            source,
        })?;
        records.push(p);
    }
    // The files named, in order of first use, and how often each (file, index) is named.
    let full = |file: &PathBuf| {
        if file.is_absolute() {
            file.clone()
        } else {
            base.join(file)
        }
    };
    let mut file_ix: HashMap<PathBuf, usize> = HashMap::new();
    let mut files: Vec<PathBuf> = Vec::new();
    let mut uses: HashMap<(usize, usize), usize> = HashMap::new();
    for p in &records {
        for r in [&p.chosen, &p.rejected] {
            if let TrajectoryRef::File { file, index } = r {
                let f = full(file);
                let k = *file_ix.entry(f.clone()).or_insert_with(|| {
                    files.push(f);
                    files.len() - 1
                });
                *uses.entry((k, *index)).or_default() += 1;
            }
        }
    }
    let mut loaded: Vec<Vec<Option<Trajectory>>> = read_files(&files)?
        .into_iter()
        .map(|ts| ts.into_iter().map(Some).collect())
        .collect();
    let mut out = Vec::with_capacity(records.len());
    for p in records {
        let pair_err = |problem: String| PrefsError::Pair {
            path: path.to_path_buf(),
            pair: p.pair_id.clone(),
            problem,
        };
        let mut resolve = |r: TrajectoryRef| -> Result<Trajectory, PrefsError> {
            match r {
                TrajectoryRef::Inline { mut trajectory } => {
                    trajectory
                        .validate()
                        .map_err(|e| pair_err(format!("inline trajectory: {e}")))?;
                    trajectory.keep_training_columns();
                    Ok(*trajectory)
                }
                TrajectoryRef::File { file, index } => {
                    let k = file_ix[&full(&file)];
                    let trajs = &mut loaded[k];
                    let n = trajs.len();
                    let slot = trajs.get_mut(index).ok_or_else(|| {
                        pair_err(format!(
                            "{} has {n} trajectories, no index {index}",
                            files[k].display()
                        ))
                    })?;
                    let left = uses.get_mut(&(k, index)).expect("counted above");
                    *left -= 1;
                    let t = if *left == 0 {
                        slot.take()
                    } else {
                        slot.clone()
                    };
                    Ok(t.expect("taken only at its last use"))
                }
            }
        };
        let chosen = resolve(p.chosen)?;
        let rejected = resolve(p.rejected)?;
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
        if let Some(w) = p.segment {
            crate::data::segment::check_window(w, chosen.len(), rejected.len())
                .map_err(pair_err)?;
        }
        out.push(LoadedPair {
            pair_id: p.pair_id,
            tie: p.tie,
            segment: p.segment,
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

/// The trajectories of each file, read on as many threads as there are cores (a DPO job's
/// preference file names one store object per trajectory: thousands of small files). The first
/// file, in `files` order, that cannot be read is the error.
fn read_files(files: &[PathBuf]) -> Result<Vec<Vec<Trajectory>>, PrefsError> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(files.len());
    if threads <= 1 {
        return files
            .iter()
            .map(|f| read_file_columns(f, Columns::Training).map_err(PrefsError::from))
            .collect();
    }
    let next = AtomicUsize::new(0);
    let mut got: Vec<(usize, Result<Vec<Trajectory>, TrajectoryError>)> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    let mut mine = Vec::new();
                    loop {
                        let k = next.fetch_add(1, Ordering::Relaxed);
                        let Some(f) = files.get(k) else { break };
                        let r = read_file_columns(f, Columns::Training);
                        let failed = r.is_err();
                        mine.push((k, r));
                        if failed {
                            // Stop handing out files; the others finish theirs.
                            next.fetch_add(files.len(), Ordering::Relaxed);
                            break;
                        }
                    }
                    mine
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|w| w.join().expect("a file reader panicked"))
            .collect()
    });
    got.sort_by_key(|(k, _)| *k);
    let mut out = Vec::with_capacity(files.len());
    for (_, r) in got {
        out.push(r?);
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
    /// A trajectory's score (`Task` on a trajectory without `noise_cost`: its return); absent
    /// for a trajectory without rewards (a registered model's).
    pub fn of(self, t: &Trajectory) -> Option<f64> {
        let r = t.episode_return()?;
        Some(match self {
            Score::Return => r,
            Score::Task => r + t.noise_cost.unwrap_or(0.0),
        })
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
        let (Some(ra), Some(rb)) = (score.of(a), score.of(b)) else {
            return Err(file_err(format!(
                "lines {} and {} have no rewards ({} is a registered model): synthetic labels \
                 need a reward; label the pairs with people",
                2 * k + 1,
                2 * k + 2,
                a.env_id
            )));
        };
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
            segment: None,
        };
        w.write_value(&p)?;
    }
    w.finish()?;
    Ok(trajs.len() / 2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::trajectory::ParquetWriter;
    use crate::rollout::{PolicyChoice, RolloutConfig, rollout};
    use crate::sim::{EnvId, EnvSpec};

    /// Two pairs of random Pusher episodes, each pair from one start state.
    fn episodes() -> Vec<Trajectory> {
        let config = RolloutConfig {
            spec: EnvSpec::new(EnvId::PusherV5),
            policy: PolicyChoice::Random,
            episodes: 4,
            seed: 3,
            threads: Some(1),
            temperature: 1.0,
            deterministic: false,
            group: 2,
            branch: None,
            branch_before_end: None,
        };
        let mut ts = Vec::new();
        rollout(&config, |t| {
            ts.push(t.clone());
            Ok(())
        })
        .unwrap();
        ts
    }

    fn at(file: &str, index: usize) -> TrajectoryRef {
        TrajectoryRef::File {
            file: file.into(),
            index,
        }
    }

    fn record(id: &str, chosen: TrajectoryRef, rejected: TrajectoryRef) -> String {
        let p = Preference {
            pair_id: id.into(),
            source: LabelSource::Synthetic,
            labeler: None,
            tie: false,
            chosen,
            rejected,
            shown_left: None,
            provenance: None,
            segment: None,
        };
        serde_json::to_string(&p).unwrap() + "\n"
    }

    fn for_training(t: &Trajectory) -> Trajectory {
        let mut t = t.clone();
        t.keep_training_columns();
        t
    }

    #[test]
    fn loads_training_columns_alike_from_parquet_jsonl_and_inline_and_names_repeats_twice() {
        let ts = episodes();
        let dir = tempfile::tempdir().unwrap();
        let mut w = ParquetWriter::create(&dir.path().join("a.parquet")).unwrap();
        for t in &ts {
            w.write(t).unwrap();
        }
        w.finish().unwrap();
        let mut w = JsonlWriter::create(&dir.path().join("b.jsonl")).unwrap();
        for t in &ts {
            w.write(t).unwrap();
        }
        w.finish().unwrap();
        let inline = |t: &Trajectory| TrajectoryRef::Inline {
            trajectory: Box::new(t.clone()),
        };
        let text = [
            record("p0", at("a.parquet", 0), at("a.parquet", 1)),
            record("p1", at("b.jsonl", 3), at("b.jsonl", 2)),
            // The same two trajectories again, the other way round.
            record("p2", at("a.parquet", 1), at("a.parquet", 0)),
            record("p3", inline(&ts[2]), inline(&ts[3])),
        ]
        .concat();
        let prefs = dir.path().join("prefs.jsonl");
        std::fs::write(&prefs, text).unwrap();
        let pairs = load_pairs(&prefs).unwrap();
        let want = [(0, 1), (3, 2), (1, 0), (2, 3)];
        assert_eq!(pairs.len(), want.len());
        for (p, (c, r)) in pairs.iter().zip(want) {
            assert_eq!(p.chosen, for_training(&ts[c]), "{}", p.pair_id);
            assert_eq!(p.rejected, for_training(&ts[r]), "{}", p.pair_id);
            assert!(p.chosen.qpos.is_empty() && p.chosen.reward_terms.is_empty());
            assert_eq!(p.chosen.observations.len(), ts[c].len() + 1);
            assert_eq!(p.chosen.episode_return(), ts[c].episode_return());
        }
        assert!(!ts[0].qpos.is_empty() && !ts[0].reward_terms.is_empty());
    }

    #[test]
    fn a_bad_reference_names_the_pair_and_the_file() {
        let ts = episodes();
        let dir = tempfile::tempdir().unwrap();
        let mut w = ParquetWriter::create(&dir.path().join("a.parquet")).unwrap();
        for t in &ts {
            w.write(t).unwrap();
        }
        w.finish().unwrap();
        let prefs = dir.path().join("prefs.jsonl");
        let load = |text: String| {
            std::fs::write(&prefs, text).unwrap();
            load_pairs(&prefs).unwrap_err().to_string()
        };
        let e = load(record("p0", at("a.parquet", 0), at("a.parquet", 9)));
        assert!(
            e.contains("pair p0") && e.contains("has 4 trajectories, no index 9"),
            "{e}"
        );
        let e = load(record("p1", at("a.parquet", 0), at("a.parquet", 2)));
        assert!(
            e.contains("pair p1") && e.contains("do not start from the same state"),
            "{e}"
        );
        let e = load(
            record("p0", at("a.parquet", 0), at("a.parquet", 1))
                + &record("p1", at("gone.parquet", 0), at("a.parquet", 1)),
        );
        assert!(e.contains("gone.parquet"), "{e}");
        let e = load("{not json\n".into());
        assert!(e.contains("line 1"), "{e}");
    }
}
