//! pairlab trajectories out as a Minari dataset (the HDF5 backend, laid out as Minari 0.5.4
//! writes it; shared/reference/minari-format.md), so `minari.load_dataset(id)` reads labeled
//! data where the import read expert data, and `pairlab import minari` reads it back.
//!
//! `<root>/<dataset_id>/data/` gets `main_data.hdf5` (one group `episode_{i}` per trajectory:
//! `observations` (T+1) float64, `actions` float32, `rewards`, `terminations`, `truncations`,
//! and `infos/qpos`, `infos/qvel` (T+1 rows) plus each reward term (row 0 NaN, the reset info),
//! the attributes Minari's default callback writes, and pairlab's object id) and `metadata.json`.
//! The dataset is written into a temporary folder under `root` and renamed into place once
//! whole: a failed export leaves no dataset behind, and an existing one is never overwritten.

use std::path::{Path, PathBuf};

use hdf5::types::VarLenUnicode;
use hdf5_metno as hdf5;

use crate::data::trajectory::{Actions, Trajectory};
use crate::sim::{ActionSpace, EnvId, EnvSpec, HumanoidObs};

#[derive(Debug, thiserror::Error)]
pub enum MinariWriteError {
    #[error(
        "dataset id {0:?}: Minari ids are `name-vN` or `namespace/.../name-vN` (letters, digits, `_`, `-`)"
    )]
    Id(String),
    #[error("{0}: a dataset with this id exists already (Minari ids are versioned: bump -vN)")]
    Exists(PathBuf),
    #[error("{id} cannot be exported to Minari: {reason}")]
    Env { id: EnvId, reason: String },
    #[error("trajectory {index} ({what}) does not fit the dataset: {problem}")]
    Trajectory {
        index: usize,
        what: String,
        problem: String,
    },
    #[error("no trajectory to export: a Minari dataset needs at least one episode")]
    Empty,
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: writing {object} (HDF5): {source}")]
    Hdf5 {
        path: PathBuf,
        object: String,
        source: hdf5::Error,
    },
}

/// What an export wrote.
#[derive(Clone, Debug, serde::Serialize)]
pub struct MinariExport {
    pub dataset_id: String,
    /// The dataset's folder (`<root>/<dataset_id>`); `MINARI_DATASETS_PATH=<root>` finds it.
    pub path: PathBuf,
    pub episodes: usize,
    pub steps: usize,
}

/// Descriptive fields of `metadata.json`.
#[derive(Clone, Debug)]
pub struct Description {
    pub author: String,
    pub algorithm_name: String,
    pub description: String,
}

/// Writes one episode at a time; [`MinariWriter::finish`] writes the metadata and moves the
/// dataset into place.
pub struct MinariWriter {
    root: PathBuf,
    dataset_id: String,
    about: Description,
    spec: EnvSpec,
    /// `<tmp>/data`, renamed to `<root>/<dataset_id>/data` at the end.
    tmp: tempfile::TempDir,
    file: hdf5::File,
    h5_path: PathBuf,
    episodes: usize,
    steps: usize,
}

/// Gymnasium's registration of each env pairlab implements (its `EnvSpec.to_json()`).
fn env_spec_json(id: EnvId) -> Result<String, MinariWriteError> {
    let (entry, threshold) = match id {
        EnvId::PusherV5 => ("gymnasium.envs.mujoco.pusher_v5:PusherEnv", "0.0"),
        EnvId::HumanoidV5 => ("gymnasium.envs.mujoco.humanoid_v5:HumanoidEnv", "null"),
        EnvId::CartPoleV1 => {
            return Err(MinariWriteError::Env {
                id,
                reason: "discrete-action datasets are not supported (as in the import)".into(),
            });
        }
        EnvId::Model(_) => {
            return Err(MinariWriteError::Env {
                id,
                reason: "a registered model has no Gymnasium env to name in a Minari dataset \
                         (export it as Parquet or JSON lines)"
                    .into(),
            });
        }
    };
    let steps = EnvSpec::new(id)
        .build()
        .map_err(|e| MinariWriteError::Env {
            id,
            reason: e.to_string(),
        })?
        .max_episode_steps();
    Ok(format!(
        r#"{{"id": "{id}", "entry_point": "{entry}", "reward_threshold": {threshold}, "nondeterministic": false, "max_episode_steps": {steps}, "order_enforce": true, "disable_env_checker": false, "kwargs": {{}}, "additional_wrappers": [], "vector_entry_point": null}}"#
    ))
}

/// A serialised gymnasium `Box` space, as `minari.serialization.serialize_space` writes it
/// (Python's `json.dumps`, with `Infinity` for unbounded sides and float32 bounds widened to
/// float64 as numpy's `tolist` does).
fn box_space(dtype: &str, low: &[f64], high: &[f64]) -> String {
    let list = |v: &[f64]| {
        v.iter()
            .map(|x| match *x {
                x if x == f64::INFINITY => "Infinity".to_string(),
                x if x == f64::NEG_INFINITY => "-Infinity".to_string(),
                x if x.fract() == 0.0 => format!("{x:.1}"),
                x => format!("{x}"),
            })
            .collect::<Vec<_>>()
            .join(", ")
    };
    format!(
        r#"{{"type": "Box", "dtype": "{dtype}", "shape": [{}], "low": [{}], "high": [{}]}}"#,
        low.len(),
        list(low),
        list(high)
    )
}

/// Minari's dataset ids: `(namespace/)*name-vN`.
fn check_id(id: &str) -> Result<(), MinariWriteError> {
    let bad = || MinariWriteError::Id(id.to_string());
    let parts: Vec<&str> = id.split('/').collect();
    let part_ok = |p: &str| {
        !p.is_empty()
            && p != "."
            && p != ".."
            && p.chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.')
    };
    if !parts.iter().all(|p| part_ok(p)) {
        return Err(bad());
    }
    let last = parts.last().ok_or_else(bad)?;
    let (name, version) = last.rsplit_once("-v").ok_or_else(bad)?;
    if name.is_empty() || version.is_empty() || !version.chars().all(|c| c.is_ascii_digit()) {
        return Err(bad());
    }
    Ok(())
}

impl MinariWriter {
    /// Starts dataset `dataset_id` of `spec`'s env under `root` (created if missing).
    pub fn create(
        root: &Path,
        dataset_id: &str,
        spec: EnvSpec,
        about: Description,
    ) -> Result<Self, MinariWriteError> {
        check_id(dataset_id)?;
        env_spec_json(spec.id)?;
        if spec.id == EnvId::HumanoidV5 && spec.humanoid_obs != HumanoidObs::V5 {
            return Err(MinariWriteError::Env {
                id: spec.id,
                reason: "observations in Humanoid-v4's 376-entry layout: Humanoid-v5's spec (348) would not describe them".into(),
            });
        }
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| MinariWriteError::Io { path, source }
        };
        let target = root.join(dataset_id);
        if target.join("data").exists() {
            return Err(MinariWriteError::Exists(target));
        }
        std::fs::create_dir_all(root).map_err(io(root))?;
        let tmp = tempfile::Builder::new()
            .prefix(".pairlab-minari-")
            .tempdir_in(root)
            .map_err(io(root))?;
        let data = tmp.path().join("data");
        std::fs::create_dir(&data).map_err(io(&data))?;
        let h5_path = data.join("main_data.hdf5");
        let file = hdf5::File::create(&h5_path).map_err(|source| MinariWriteError::Hdf5 {
            path: h5_path.clone(),
            object: "the file".into(),
            source,
        })?;
        Ok(MinariWriter {
            root: root.to_path_buf(),
            dataset_id: dataset_id.to_string(),
            about,
            spec,
            tmp,
            file,
            h5_path,
            episodes: 0,
            steps: 0,
        })
    }

    /// Appends `t` as the next episode; `id` is its pairlab object id (attribute `pairlab_id`),
    /// which joins it to the preference export.
    pub fn write(&mut self, t: &Trajectory, id: &str) -> Result<(), MinariWriteError> {
        let index = self.episodes;
        let unfit = |problem: String| MinariWriteError::Trajectory {
            index,
            what: id.to_string(),
            problem,
        };
        let want = EnvSpec {
            id: t.env_id,
            humanoid_obs: t.obs_layout.unwrap_or_default(),
        };
        if want != self.spec {
            return Err(unfit(format!(
                "it is {} ({:?} observations), the dataset is {} ({:?})",
                t.env_id, want.humanoid_obs, self.spec.id, self.spec.humanoid_obs
            )));
        }
        let Actions::Box(actions) = &t.actions else {
            return Err(unfit("discrete actions".into()));
        };
        t.validate().map_err(|e| unfit(e.to_string()))?;
        let steps = actions.len();
        let h5 = |object: String| {
            let path = self.h5_path.clone();
            move |source| MinariWriteError::Hdf5 {
                path,
                object,
                source,
            }
        };
        let name = format!("episode_{index}");
        let g = self.file.create_group(&name).map_err(h5(name.clone()))?;
        let matrix = |rows: &[Vec<f64>]| -> (Vec<f64>, [usize; 2]) {
            let w = rows.first().map_or(0, Vec::len);
            (rows.concat(), [rows.len(), w])
        };
        let put_f64 = |g: &hdf5::Group, key: &str, rows: &[Vec<f64>]| {
            let (flat, shape) = matrix(rows);
            let view = ndarray::ArrayView2::from_shape(shape, &flat).expect("rows of one width");
            g.new_dataset_builder()
                .with_data(view)
                .create(key)
                .map(|_| ())
                .map_err(h5(format!("{name}/{key}")))
        };
        let put_1d = |g: &hdf5::Group, key: &str, v: &[f64]| {
            g.new_dataset_builder()
                .with_data(v)
                .create(key)
                .map(|_| ())
                .map_err(h5(format!("{name}/{key}")))
        };
        put_f64(&g, "observations", &t.observations)?;
        let flat: Vec<f32> = actions.concat();
        let view = ndarray::ArrayView2::from_shape([steps, self.act_dim()], &flat)
            .map_err(|e| unfit(format!("actions: {e}")))?;
        g.new_dataset_builder()
            .with_data(view)
            .create("actions")
            .map_err(h5(format!("{name}/actions")))?;
        put_1d(&g, "rewards", &t.rewards)?;
        let flags =
            |last: bool| -> Vec<bool> { (0..steps).map(|k| last && k + 1 == steps).collect() };
        for (key, last) in [("terminations", t.terminated), ("truncations", t.truncated)] {
            g.new_dataset_builder()
                .with_data(flags(last).as_slice())
                .create(key)
                .map_err(h5(format!("{name}/{key}")))?;
        }
        let infos = g
            .create_group("infos")
            .map_err(h5(format!("{name}/infos")))?;
        put_f64(&infos, "qpos", &t.qpos)?;
        put_f64(&infos, "qvel", &t.qvel)?;
        for (term, v) in &t.reward_terms {
            // Row 0 is the reset info, which has no reward terms.
            let column: Vec<f64> = std::iter::once(f64::NAN).chain(v.iter().copied()).collect();
            put_1d(&infos, term, &column)?;
        }

        // The attributes of Minari's default EpisodeMetadataCallback, plus the seed and ids.
        let r = &t.rewards;
        let sum: f64 = r.iter().sum();
        let mean = sum / steps as f64;
        let std = (r.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / steps as f64).sqrt();
        let max = r.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let min = r.iter().copied().fold(f64::INFINITY, f64::min);
        let int_attr = |key: &str, v: i64| {
            g.new_attr::<i64>()
                .create(key)
                .and_then(|a| a.write_scalar(&v))
                .map_err(h5(format!("{name}@{key}")))
        };
        int_attr("id", index as i64)?;
        int_attr(
            "seed",
            i64::try_from(t.seed).map_err(|_| unfit(format!("seed {} exceeds int64", t.seed)))?,
        )?;
        int_attr("total_steps", steps as i64)?;
        for (key, v) in [
            ("rewards_sum", sum),
            ("rewards_mean", mean),
            ("rewards_std", std),
            ("rewards_max", max),
            ("rewards_min", min),
        ] {
            g.new_attr::<f64>()
                .create(key)
                .and_then(|a| a.write_scalar(&v))
                .map_err(h5(format!("{name}@{key}")))?;
        }
        for (key, v) in [("pairlab_id", id), ("pairlab_policy", t.policy.as_str())] {
            let s: VarLenUnicode = v.parse().map_err(|e| unfit(format!("{key} {v:?}: {e}")))?;
            g.new_attr::<VarLenUnicode>()
                .create(key)
                .and_then(|a| a.write_scalar(&s))
                .map_err(h5(format!("{name}@{key}")))?;
        }
        self.episodes += 1;
        self.steps += steps;
        Ok(())
    }

    fn act_dim(&self) -> usize {
        self.spec.dims().map_or(1, |d| d.action.unwrap_or(1))
    }

    /// Writes `metadata.json` and moves the dataset to `<root>/<dataset_id>`.
    pub fn finish(self) -> Result<MinariExport, MinariWriteError> {
        if self.episodes == 0 {
            return Err(MinariWriteError::Empty);
        }
        let MinariWriter {
            root,
            dataset_id,
            about,
            spec,
            tmp,
            file,
            h5_path,
            episodes,
            steps,
        } = self;
        let h5 = |source| MinariWriteError::Hdf5 {
            path: h5_path.clone(),
            object: "the file".into(),
            source,
        };
        file.flush().map_err(h5)?;
        file.close().map_err(h5)?;
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| MinariWriteError::Io { path, source }
        };
        let env = spec.build().map_err(|e| MinariWriteError::Env {
            id: spec.id,
            reason: e.to_string(),
        })?;
        let dims = spec.dims().map_err(|e| MinariWriteError::Env {
            id: spec.id,
            reason: e.to_string(),
        })?;
        let inf = vec![f64::INFINITY; dims.obs];
        let neg: Vec<f64> = inf.iter().map(|x| -x).collect();
        let (low, high) = match env.action_space() {
            ActionSpace::Box { low, high } => (
                low.into_iter().map(f64::from).collect::<Vec<_>>(),
                high.into_iter().map(f64::from).collect::<Vec<_>>(),
            ),
            ActionSpace::Discrete(_) => unreachable!("refused in create"),
        };
        let data = tmp.path().join("data");
        let size = std::fs::metadata(&h5_path).map_err(io(&h5_path))?.len();
        let metadata = serde_json::json!({
            "total_episodes": episodes,
            "total_steps": steps,
            "data_format": "hdf5",
            "jpeg_encoding": true,
            "observation_space": box_space("float64", &neg, &inf),
            "action_space": box_space("float32", &low, &high),
            "env_spec": env_spec_json(spec.id)?,
            "dataset_size": (size as f64 / 1e6 * 10.0).round() / 10.0,
            "dataset_id": dataset_id,
            "author": [about.author],
            "algorithm_name": about.algorithm_name,
            "description": about.description,
            "minari_version": "0.5.4",
            "requirements": [],
        });
        let meta_path = data.join("metadata.json");
        let text = serde_json::to_string(&metadata).expect("plain JSON");
        write_synced(&meta_path, text.as_bytes()).map_err(io(&meta_path))?;

        // Namespaces get the (empty) metadata file Minari keeps at each level.
        let target = root.join(&dataset_id);
        let mut ns = root.clone();
        for part in dataset_id
            .split('/')
            .collect::<Vec<_>>()
            .iter()
            .rev()
            .skip(1)
            .rev()
        {
            ns.push(part);
            std::fs::create_dir_all(&ns).map_err(io(&ns))?;
            let m = ns.join("namespace_metadata.json");
            if !m.exists() {
                write_synced(&m, b"{}").map_err(io(&m))?;
            }
        }
        std::fs::create_dir_all(&target).map_err(io(&target))?;
        let dest = target.join("data");
        if dest.exists() {
            return Err(MinariWriteError::Exists(target));
        }
        std::fs::rename(&data, &dest).map_err(io(&dest))?;
        Ok(MinariExport {
            dataset_id,
            path: target,
            episodes,
            steps,
        })
    }
}

fn write_synced(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let mut f = std::fs::File::create(path)?;
    f.write_all(bytes)?;
    f.sync_all()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dataset_ids_are_minaris() {
        for ok in ["pusher-v0", "pairlab/pusher/labeled-v12", "a_b/c-d-v1"] {
            check_id(ok).unwrap();
        }
        for bad in [
            "pusher",
            "pusher-v",
            "pusher-vx",
            "/pusher-v0",
            "a//b-v0",
            "../x-v0",
            "a b-v0",
        ] {
            assert!(check_id(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn spaces_are_written_as_python_writes_them() {
        assert_eq!(
            box_space(
                "float32",
                &[-2.0, f64::from(-0.4f32)],
                &[2.0, f64::INFINITY]
            ),
            r#"{"type": "Box", "dtype": "float32", "shape": [2], "low": [-2.0, -0.4000000059604645], "high": [2.0, Infinity]}"#
        );
    }

    /// The metadata pairlab writes for Pusher and Humanoid says what Minari's own collector
    /// wrote for the fixtures (tests/fixtures/minari, made by Minari 0.5.4).
    #[test]
    fn env_spec_and_spaces_match_the_fixtures() {
        for (fixture, id) in [
            ("pusher-test-v0", EnvId::PusherV5),
            ("humanoid-test-v0", EnvId::HumanoidV5),
        ] {
            let path = Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("tests/fixtures/minari")
                .join(fixture)
                .join("data/metadata.json");
            let m: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
            assert_eq!(m["env_spec"].as_str().unwrap(), env_spec_json(id).unwrap());
            let env = EnvSpec::new(id).build().unwrap();
            let ActionSpace::Box { low, high } = env.action_space() else {
                panic!()
            };
            let wide = |v: Vec<f32>| v.into_iter().map(f64::from).collect::<Vec<_>>();
            assert_eq!(
                m["action_space"].as_str().unwrap(),
                box_space("float32", &wide(low), &wide(high))
            );
            let n = EnvSpec::new(id).dims().unwrap().obs;
            assert_eq!(
                m["observation_space"].as_str().unwrap(),
                box_space(
                    "float64",
                    &vec![f64::NEG_INFINITY; n],
                    &vec![f64::INFINITY; n]
                )
            );
        }
    }
}
