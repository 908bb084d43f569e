//! Minari datasets (the HDF5 backend, as Minari 0.5 writes it) into pairlab trajectories.
//!
//! A dataset directory holds `data/metadata.json` and `data/main_data.hdf5` with one group
//! `episode_{i}` per episode (see docs/formats.md and shared/reference/minari-format.md). Every
//! fact of the file is checked against the env it names before anything is written: the env id
//! and its kwargs, the spaces' shapes and dtypes, each episode's array shapes, finite values, and
//! an episode end only on the last step.
//!
//! pairlab's trajectories carry the physics state of every step (for rendering and replay),
//! which Minari stores only when the collector recorded it. So the states come from
//! `infos/qpos` and `infos/qvel` when the episode has them, and otherwise from a replay in
//! pairlab's own env: `reset(seed)` with the episode's `seed` attribute, then its actions. pairlab's
//! envs are bit-exact with Gymnasium's, so the replay must give back the stored observations and
//! rewards exactly; where it does not, the episode is refused rather than imported with states
//! that do not belong to it.

pub mod write;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use hdf5::types::{FloatSize, TypeDescriptor};
use hdf5_metno as hdf5;

use super::trajectory::{Actions, Trajectory, TrajectoryError, TrajectoryWriter};
use crate::sim::{Action, Env, EnvId, EnvSpec, SimError};

#[derive(Debug, thiserror::Error)]
pub enum MinariError {
    #[error("{path}: cannot read it")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    Metadata { path: PathBuf, reason: String },
    #[error("{path}: {problem}")]
    Dataset { path: PathBuf, problem: String },
    #[error("{path}: cannot read {object} (HDF5)")]
    Hdf5 {
        path: PathBuf,
        object: String,
        source: hdf5::Error,
    },
    #[error("{path}, episode_{episode}: {problem}")]
    Episode {
        path: PathBuf,
        episode: usize,
        problem: String,
    },
    #[error("{path}, episode_{episode}: replay in pairlab's env failed")]
    Replay {
        path: PathBuf,
        episode: usize,
        source: SimError,
    },
    #[error("writing the trajectories")]
    Write(#[from] TrajectoryError),
}

/// The fields of `data/metadata.json` the import uses (the rest are descriptive).
#[derive(Debug, serde::Deserialize)]
struct Metadata {
    total_episodes: usize,
    total_steps: usize,
    #[serde(default)]
    data_format: Option<String>,
    dataset_id: String,
    /// JSON strings, as Minari writes them.
    env_spec: Option<String>,
    observation_space: String,
    action_space: String,
}

/// The part of a serialised gymnasium `EnvSpec` that decides which env the data came from.
#[derive(Debug, serde::Deserialize)]
struct GymEnvSpec {
    id: String,
    #[serde(default)]
    max_episode_steps: Option<usize>,
    #[serde(default)]
    kwargs: serde_json::Map<String, serde_json::Value>,
    #[serde(default)]
    additional_wrappers: Vec<serde_json::Value>,
}

/// A serialised gymnasium `Box` space.
#[derive(Debug, serde::Deserialize)]
struct BoxSpace {
    #[serde(rename = "type")]
    kind: String,
    dtype: String,
    shape: Vec<usize>,
}

/// What an import read: its trajectories and where they came from.
#[derive(Debug)]
pub struct MinariImport {
    pub dataset_id: String,
    pub env: EnvSpec,
    pub trajectories: Vec<Trajectory>,
    /// Episodes whose states were recovered by a replay (the rest had `infos/qpos`, `qvel`).
    pub replayed: usize,
}

/// What an import to a file wrote.
#[derive(Clone, Debug, serde::Serialize)]
pub struct MinariSummary {
    pub dataset_id: String,
    pub env: EnvSpec,
    pub episodes: usize,
    pub steps: usize,
    /// Episodes whose states were recovered by a replay (the rest had `infos/qpos`, `qvel`).
    pub replayed: usize,
}

/// Reads and checks a whole Minari dataset directory (the folder holding `data/`).
pub fn read_dataset(dir: &Path) -> Result<MinariImport, MinariError> {
    let mut trajectories = Vec::new();
    let s = visit(dir, &mut |t, _, _| {
        trajectories.push(t);
        Ok(())
    })?;
    Ok(MinariImport {
        dataset_id: s.dataset_id,
        env: s.env,
        trajectories,
        replayed: s.replayed,
    })
}

/// Imports a dataset into a pairlab trajectory file (Parquet or JSON lines, by `out`'s name), one episode at a time (a large dataset
/// is never held in memory whole), written atomically: on any error the target is left as it
/// was. `progress` sees (episodes done, episodes in all).
pub fn import_to_file(
    dir: &Path,
    out: &Path,
    mut progress: impl FnMut(usize, usize),
) -> Result<MinariSummary, MinariError> {
    let mut w: Option<TrajectoryWriter> = None;
    let summary = visit(dir, &mut |t, done, total| {
        // Created only once the metadata passed its checks.
        let writer = match &mut w {
            Some(w) => w,
            None => w.insert(TrajectoryWriter::create(out)?),
        };
        writer.write(&t)?;
        progress(done, total);
        Ok(())
    })?;
    match w {
        Some(w) => w.finish()?,
        // No episode at all: still an (empty) file, written the same way.
        None => TrajectoryWriter::create(out)?.finish()?,
    }
    Ok(summary)
}

/// Reads and checks the dataset, handing each episode's trajectory to `each` with the count of
/// episodes done and in all; the totals are checked after the last.
fn visit(
    dir: &Path,
    each: &mut dyn FnMut(Trajectory, usize, usize) -> Result<(), MinariError>,
) -> Result<MinariSummary, MinariError> {
    let data = dir.join("data");
    let meta_path = data.join("metadata.json");
    let h5_path = data.join("main_data.hdf5");
    let meta_text = std::fs::read_to_string(&meta_path).map_err(|source| MinariError::Io {
        path: meta_path.clone(),
        source,
    })?;
    let bad_meta = |reason: String| MinariError::Metadata {
        path: meta_path.clone(),
        reason,
    };
    let meta: Metadata = serde_json::from_str(&meta_text)
        .map_err(|e| bad_meta(format!("not Minari metadata: {e}")))?;
    if let Some(f) = meta.data_format.as_deref()
        && f != "hdf5"
    {
        return Err(bad_meta(format!(
            "data_format is {f:?}; only Minari's \"hdf5\" backend can be imported"
        )));
    }
    let spec_text = meta
        .env_spec
        .as_deref()
        .ok_or_else(|| bad_meta("no env_spec: the env the data came from is unknown".into()))?;
    let gym: GymEnvSpec = serde_json::from_str(&python_json(spec_text))
        .map_err(|e| bad_meta(format!("env_spec: {e}")))?;
    let id: EnvId = gym
        .id
        .parse()
        .map_err(|e: SimError| bad_meta(format!("env_spec: {e}")))?;
    if id == EnvId::CartPoleV1 {
        return Err(bad_meta(
            "CartPole-v1: discrete-action datasets are not supported by the import".into(),
        ));
    }
    if let Some(m) = id.model() {
        return Err(bad_meta(format!(
            "env_spec: {m:?} is not an env pairlab implements (Pusher-v5, Humanoid-v5): its \
             observations cannot be checked against it"
        )));
    }
    // pairlab's envs are Gymnasium's with default arguments; other kwargs change the dynamics,
    // rewards or observations.
    if !gym.kwargs.is_empty() {
        return Err(bad_meta(format!(
            "env_spec kwargs {} differ from Gymnasium's defaults, which pairlab's {id} implements",
            serde_json::Value::Object(gym.kwargs.clone())
        )));
    }
    if !gym.additional_wrappers.is_empty() {
        return Err(bad_meta(format!(
            "env_spec has additional wrappers, which pairlab's {id} does not apply"
        )));
    }
    let spec = EnvSpec::new(id);
    let env = spec.build().map_err(|e| bad_meta(e.to_string()))?;
    if let Some(m) = gym.max_episode_steps
        && m != env.max_episode_steps()
    {
        return Err(bad_meta(format!(
            "env_spec max_episode_steps is {m}; {id}'s time limit is {}",
            env.max_episode_steps()
        )));
    }
    let dims = spec.dims().map_err(|e| bad_meta(e.to_string()))?;
    let act_dim = dims.action.expect("Box envs only, checked above");
    check_space(
        &meta.observation_space,
        "observation_space",
        "float64",
        dims.obs,
        id,
    )
    .map_err(bad_meta)?;
    check_space(&meta.action_space, "action_space", "float32", act_dim, id).map_err(bad_meta)?;

    let file = hdf5::File::open(&h5_path).map_err(|source| MinariError::Hdf5 {
        path: h5_path.clone(),
        object: "the file".into(),
        source,
    })?;
    let h5 = |object: &str| {
        let (path, object) = (h5_path.clone(), object.to_string());
        move |source| MinariError::Hdf5 {
            path,
            object,
            source,
        }
    };
    let names = file.member_names().map_err(h5("the file's groups"))?;
    let mut ids = Vec::with_capacity(names.len());
    for name in &names {
        match name
            .strip_prefix("episode_")
            .and_then(|n| n.parse::<usize>().ok())
        {
            Some(i) => ids.push(i),
            None => {
                return Err(MinariError::Dataset {
                    path: h5_path.clone(),
                    problem: format!("unexpected top-level object {name:?} (not episode_N)"),
                });
            }
        }
    }
    // Minari's groups list lexicographically (episode_10 before episode_2).
    ids.sort_unstable();
    if ids.len() != meta.total_episodes || ids.iter().enumerate().any(|(k, &i)| k != i) {
        return Err(MinariError::Dataset {
            path: h5_path.clone(),
            problem: format!(
                "holds {} episode groups, metadata.json says total_episodes {} (episode_0 .. episode_{})",
                ids.len(),
                meta.total_episodes,
                meta.total_episodes.saturating_sub(1)
            ),
        });
    }

    let mut reader = EpisodeReader {
        path: &h5_path,
        file: &file,
        spec,
        env,
        act_dim,
        policy: format!("minari:{}", meta.dataset_id),
        replayed: 0,
    };
    let (episodes, mut steps) = (ids.len(), 0);
    for i in ids {
        let t = reader.episode(i)?;
        steps += t.len();
        each(t, i + 1, episodes)?;
    }
    if steps != meta.total_steps {
        return Err(MinariError::Dataset {
            path: h5_path.clone(),
            problem: format!(
                "episodes hold {steps} steps, metadata.json says total_steps {}",
                meta.total_steps
            ),
        });
    }
    Ok(MinariSummary {
        dataset_id: meta.dataset_id,
        env: spec,
        episodes,
        steps,
        replayed: reader.replayed,
    })
}

fn check_space(text: &str, what: &str, dtype: &str, dim: usize, id: EnvId) -> Result<(), String> {
    let s: BoxSpace =
        serde_json::from_str(&python_json(text)).map_err(|e| format!("{what}: {e}"))?;
    if s.kind != "Box" || s.dtype != dtype || s.shape != [dim] {
        return Err(format!(
            "{what} is {} {} {:?}; {id} has Box {dtype} [{dim}]",
            s.kind, s.dtype, s.shape
        ));
    }
    Ok(())
}

struct EpisodeReader<'a> {
    path: &'a Path,
    file: &'a hdf5::File,
    spec: EnvSpec,
    env: Box<dyn Env>,
    act_dim: usize,
    policy: String,
    replayed: usize,
}

/// Per-step physics states (T+1 rows) and reward terms (T values each) of an episode.
struct States {
    qpos: Vec<Vec<f64>>,
    qvel: Vec<Vec<f64>>,
    reward_terms: BTreeMap<String, Vec<f64>>,
}

/// A dataset read as row-major values with its shape.
struct Array<T> {
    shape: Vec<usize>,
    values: Vec<T>,
}

impl<T: Copy> Array<T> {
    fn rows(&self) -> Vec<Vec<T>> {
        let w = self.shape.get(1).copied().unwrap_or(1).max(1);
        self.values.chunks(w).map(<[T]>::to_vec).collect()
    }
}

impl EpisodeReader<'_> {
    fn err(&self, episode: usize, problem: String) -> MinariError {
        MinariError::Episode {
            path: self.path.to_path_buf(),
            episode,
            problem,
        }
    }

    fn hdf5(&self, object: String) -> impl FnOnce(hdf5::Error) -> MinariError + '_ {
        move |source| MinariError::Hdf5 {
            path: self.path.to_path_buf(),
            object,
            source,
        }
    }

    /// Reads `group/name` as floats of the given width (float32 data widens exactly to f64), with
    /// the expected shape (`None` = any length).
    fn floats(
        &self,
        ep: usize,
        group: &hdf5::Group,
        name: &str,
        shape: &[Option<usize>],
        want: FloatSize,
    ) -> Result<Array<f64>, MinariError> {
        let ds = self.dataset(ep, group, name)?;
        let shape = self.shape(ep, &ds, name, shape)?;
        let object = format!("{}/{name}", group.name());
        let desc = ds
            .dtype()
            .and_then(|t| t.to_descriptor())
            .map_err(self.hdf5(object.clone()))?;
        let values: Vec<f64> = match (desc, want) {
            (TypeDescriptor::Float(FloatSize::U8), FloatSize::U8) => {
                ds.read_raw::<f64>().map_err(self.hdf5(object))?
            }
            (TypeDescriptor::Float(FloatSize::U4), _) => ds
                .read_raw::<f32>()
                .map_err(self.hdf5(object))?
                .into_iter()
                .map(f64::from)
                .collect(),
            (d, w) => {
                let w = if w == FloatSize::U8 {
                    "float64"
                } else {
                    "float32"
                };
                return Err(self.err(ep, format!("{name} has dtype {d}, expected {w}")));
            }
        };
        if let Some((k, v)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            let w = shape.get(1).copied().unwrap_or(1).max(1);
            return Err(self.err(
                ep,
                format!("{name}[{}][{}] is {v}, not a finite number", k / w, k % w),
            ));
        }
        Ok(Array { shape, values })
    }

    fn dataset(
        &self,
        ep: usize,
        group: &hdf5::Group,
        name: &str,
    ) -> Result<hdf5::Dataset, MinariError> {
        if !group.link_exists(name) {
            return Err(self.err(ep, format!("no dataset {name}")));
        }
        group
            .dataset(name)
            .map_err(self.hdf5(format!("{}/{name}", group.name())))
    }

    fn shape(
        &self,
        ep: usize,
        ds: &hdf5::Dataset,
        name: &str,
        want: &[Option<usize>],
    ) -> Result<Vec<usize>, MinariError> {
        let got = ds.shape();
        let fits =
            got.len() == want.len() && got.iter().zip(want).all(|(g, w)| w.is_none_or(|w| *g == w));
        if fits {
            Ok(got)
        } else {
            let want: Vec<String> = want
                .iter()
                .map(|w| w.map_or("T".into(), |w| w.to_string()))
                .collect();
            Err(self.err(
                ep,
                format!(
                    "{name} has shape {got:?}, expected [{}] for {}",
                    want.join(", "),
                    self.spec.id
                ),
            ))
        }
    }

    fn flags(
        &self,
        ep: usize,
        group: &hdf5::Group,
        name: &str,
        t: usize,
    ) -> Result<Vec<bool>, MinariError> {
        let ds = self.dataset(ep, group, name)?;
        self.shape(ep, &ds, name, &[Some(t)])?;
        let object = format!("{}/{name}", group.name());
        let desc = ds
            .dtype()
            .and_then(|t| t.to_descriptor())
            .map_err(self.hdf5(object.clone()))?;
        match desc {
            // h5py stores numpy bools as an int8 enum {FALSE, TRUE}, which reads as bool.
            TypeDescriptor::Boolean | TypeDescriptor::Enum(_) => {
                ds.read_raw::<bool>().map_err(self.hdf5(object))
            }
            TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) => Ok(ds
                .read_raw::<i64>()
                .map_err(self.hdf5(object))?
                .into_iter()
                .map(|v| v != 0)
                .collect()),
            d => Err(self.err(ep, format!("{name} has dtype {d}, expected bool"))),
        }
    }

    fn episode(&mut self, ep: usize) -> Result<Trajectory, MinariError> {
        let name = format!("episode_{ep}");
        let group = self.file.group(&name).map_err(self.hdf5(name.clone()))?;
        let dims = self
            .spec
            .dims()
            .expect("a native env, checked when the file was opened");
        let obs = self.floats(
            ep,
            &group,
            "observations",
            &[None, Some(dims.obs)],
            FloatSize::U8,
        )?;
        let t = obs.shape[0]
            .checked_sub(1)
            .filter(|t| *t > 0)
            .ok_or_else(|| {
                self.err(
                    ep,
                    "observations has no step (need T+1 rows with T >= 1)".into(),
                )
            })?;
        if t > self.env.max_episode_steps() {
            return Err(self.err(
                ep,
                format!(
                    "{t} steps, more than {}'s time limit of {}",
                    self.spec.id,
                    self.env.max_episode_steps()
                ),
            ));
        }
        let actions = self.floats(
            ep,
            &group,
            "actions",
            &[Some(t), Some(self.act_dim)],
            FloatSize::U4,
        )?;
        let rewards = self.floats(ep, &group, "rewards", &[Some(t)], FloatSize::U8)?;
        let terminations = self.flags(ep, &group, "terminations", t)?;
        let truncations = self.flags(ep, &group, "truncations", t)?;
        if let Some(k) = (0..t - 1).find(|&k| terminations[k] || truncations[k]) {
            return Err(self.err(
                ep,
                format!("the episode ends at step {k} of {t} (terminations/truncations before the last step)"),
            ));
        }
        let observations = obs.rows();
        // The actions were float32 in the file: the round trip through f64 is exact.
        let actions: Vec<Vec<f32>> = actions
            .rows()
            .into_iter()
            .map(|r| r.into_iter().map(|v| v as f32).collect())
            .collect();
        let rewards = rewards.values;
        let seed = self.seed(ep, &group)?;

        let infos = if group.link_exists("infos") {
            Some(
                group
                    .group("infos")
                    .map_err(self.hdf5(format!("{name}/infos")))?,
            )
        } else {
            None
        };
        let has = |k: &str| infos.as_ref().is_some_and(|g| g.link_exists(k));
        let states = if has("qpos") && has("qvel") {
            let infos = infos.as_ref().expect("checked by has");
            let qpos = self
                .floats(
                    ep,
                    infos,
                    "qpos",
                    &[Some(t + 1), Some(dims.nq)],
                    FloatSize::U8,
                )?
                .rows();
            let qvel = self
                .floats(
                    ep,
                    infos,
                    "qvel",
                    &[Some(t + 1), Some(dims.nv)],
                    FloatSize::U8,
                )?
                .rows();
            let mut terms = BTreeMap::new();
            for &term in self.env.reward_terms() {
                if !has(term) {
                    continue;
                }
                // Row 0 is the reset info (NaN for reward terms); row k+1 is step k's.
                let ds = self.dataset(ep, infos, term)?;
                self.shape(ep, &ds, term, &[Some(t + 1)])?;
                let v = ds
                    .read_raw::<f64>()
                    .map_err(self.hdf5(format!("{name}/infos/{term}")))?;
                terms.insert(term.to_string(), v[1..].to_vec());
            }
            States {
                qpos,
                qvel,
                reward_terms: terms,
            }
        } else {
            let seed = seed.ok_or_else(|| {
                self.err(
                    ep,
                    "no seed attribute and no infos/qpos, infos/qvel: the physics states cannot be recovered".into(),
                )
            })?;
            self.replayed += 1;
            self.replay(
                ep,
                seed,
                &observations,
                &actions,
                &rewards,
                terminations[t - 1],
            )?
        };
        let States {
            qpos,
            qvel,
            reward_terms,
        } = states;
        let (qpos0, qvel0) = (qpos[0].clone(), qvel[0].clone());
        let traj = Trajectory {
            env_id: self.spec.id,
            obs_layout: (self.spec.id == EnvId::HumanoidV5).then_some(self.spec.humanoid_obs),
            seed: seed.unwrap_or(0),
            policy: self.policy.clone(),
            policy_seed: None,
            temperature: None,
            qpos0,
            qvel0,
            observations,
            actions: Actions::Box(actions),
            rewards,
            reward_terms,
            terminated: terminations[t - 1],
            truncated: truncations[t - 1],
            qpos,
            qvel,
            noise_window: None,
            noise_cost: None,
        };
        traj.admit()
            .map_err(|e| self.err(ep, format!("not a valid trajectory: {e}")))?;
        Ok(traj)
    }

    /// The episode's `seed` attribute (Minari stores the seed given to `reset`), if any.
    fn seed(&self, ep: usize, group: &hdf5::Group) -> Result<Option<u64>, MinariError> {
        if !group
            .attr_names()
            .is_ok_and(|n| n.iter().any(|n| n == "seed"))
        {
            return Ok(None);
        }
        let object = format!("{}@seed", group.name());
        let v = group
            .attr("seed")
            .and_then(|a| a.read_scalar::<i64>())
            .map_err(self.hdf5(object))?;
        u64::try_from(v)
            .map(Some)
            .map_err(|_| self.err(ep, format!("seed attribute {v} is negative")))
    }

    /// Replays the episode from `reset(seed)`, checking it against the stored data.
    fn replay(
        &mut self,
        ep: usize,
        seed: u64,
        observations: &[Vec<f64>],
        actions: &[Vec<f32>],
        rewards: &[f64],
        last_terminated: bool,
    ) -> Result<States, MinariError> {
        let id = self.spec.id;
        let diverged = |step: String, what: &str, got: &[f64], want: &[f64]| {
            let diff = got
                .iter()
                .zip(want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            format!(
                "replaying it in pairlab's {id} from reset(seed={seed}) gives other {what} {step} (largest difference {diff:e}); the data was not recorded by Gymnasium's {id} with MuJoCo 3.17.0 from that seed, and it has no infos/qpos, infos/qvel"
            )
        };
        let obs0 = self.env.reset(seed);
        if !bitwise_eq(&obs0, &observations[0]) {
            return Err(self.err(
                ep,
                diverged("at reset".into(), "observations", &obs0, &observations[0]),
            ));
        }
        let s0 = self.env.state();
        let (mut qpos, mut qvel) = (vec![s0.qpos], vec![s0.qvel]);
        let names = self.env.reward_terms();
        let mut terms: Vec<Vec<f64>> = vec![Vec::with_capacity(actions.len()); names.len()];
        let t = actions.len();
        for (k, a) in actions.iter().enumerate() {
            let step = self
                .env
                .step(Action::Box(a))
                .map_err(|source| MinariError::Replay {
                    path: self.path.to_path_buf(),
                    episode: ep,
                    source,
                })?;
            if !bitwise_eq(&step.obs, &observations[k + 1]) {
                return Err(self.err(
                    ep,
                    diverged(
                        format!("after step {k}"),
                        "observations",
                        &step.obs,
                        &observations[k + 1],
                    ),
                ));
            }
            if step.reward.to_bits() != rewards[k].to_bits() {
                return Err(self.err(
                    ep,
                    diverged(
                        format!("at step {k}"),
                        "rewards",
                        &[step.reward],
                        &[rewards[k]],
                    ),
                ));
            }
            let ends_here = k + 1 == t;
            if step.terminated && !ends_here {
                return Err(self.err(
                    ep,
                    format!(
                        "{id} terminates at step {k}, but the episode goes on to step {}",
                        t - 1
                    ),
                ));
            }
            if ends_here && step.terminated != last_terminated {
                return Err(self.err(
                    ep,
                    format!(
                        "terminations[{k}] is {last_terminated}, but {id} says terminated = {}",
                        step.terminated
                    ),
                ));
            }
            for (column, v) in terms.iter_mut().zip(&step.terms) {
                column.push(*v);
            }
            let s = self.env.state();
            qpos.push(s.qpos);
            qvel.push(s.qvel);
        }
        let terms = names.iter().map(|n| n.to_string()).zip(terms).collect();
        Ok(States {
            qpos,
            qvel,
            reward_terms: terms,
        })
    }
}

/// Python's `json.dumps` writes `NaN`, `Infinity` and `-Infinity` (a Box space's unbounded
/// `low`/`high`), which JSON does not have: outside strings they become `null` here, as none of
/// those values is read.
fn python_json(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let (mut in_string, mut escaped) = (false, false);
    let mut rest = text;
    while let Some(c) = rest.chars().next() {
        if in_string {
            match (escaped, c) {
                (false, '\\') => escaped = true,
                (false, '"') => in_string = false,
                _ => escaped = false,
            }
        } else if c == '"' {
            in_string = true;
        } else if let Some(word) = ["-Infinity", "Infinity", "NaN"]
            .into_iter()
            .find(|w| rest.starts_with(w))
        {
            out.push_str("null");
            rest = &rest[word.len()..];
            continue;
        }
        out.push(c);
        rest = &rest[c.len_utf8()..];
    }
    out
}

/// Equal to the bit (NaN never occurs here: the data is checked finite first).
fn bitwise_eq(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

#[cfg(test)]
mod tests {
    use super::python_json;

    #[test]
    fn pythons_non_finite_numbers_become_null_outside_strings_only() {
        let text = r#"{"low": [-Infinity, 1.5, NaN], "high": Infinity, "s": "NaN \" Infinity"}"#;
        let v: serde_json::Value = serde_json::from_str(&python_json(text)).unwrap();
        assert_eq!(
            v,
            serde_json::json!({"low": [null, 1.5, null], "high": null, "s": "NaN \" Infinity"})
        );
    }
}
