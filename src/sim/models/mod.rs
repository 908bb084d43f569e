//! Registered models: MuJoCo models pairlab renders, labels and trains DPO on without a native
//! env for them (bring your own robot).
//!
//! A trajectory's `env_id` names a built-in env ([`EnvId::ALL`]) or a model: one of Gymnasium
//! 1.4.0's own MuJoCo models (`Ant-v5`, `Hopper-v5`, ..., embedded at build time, always there) or
//! one registered in a data dir with `pairlab models add`. A registered model lives in
//! `DATA/models/NAME/`: `model.mjb` (the compiled model, meshes and textures inside, so nothing
//! it referenced needs to stay where it was), `source.xml` (the MJCF as given, for reference) and
//! `model.json` ([`ModelMeta`]). The directory is written under a temporary name and renamed
//! into place, so a killed `models add` leaves no half-registered model.
//!
//! Models are compiled once per process and kept in one registry, as the built-in envs' models
//! are. [`use_data_dir`] adds a data dir to the places a name is looked up in (every command
//! that opens a data dir calls it, through `web::config::Project::resolve`); a model is loaded
//! from it the first time its name is used, and a damaged one is an error naming its file.
//! Registering one (checks, the compile in a child process) is in [`register`].

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, LazyLock, RwLock};

use mujoco_rs::prelude::*;
use serde::{Deserialize, Serialize};

use super::{EnvId, SimError};

/// The name of a model: `[A-Za-z0-9._-]`, 1 to 64 characters, starting with a letter or digit.
/// Interned (names are few and live as long as the process), so [`EnvId`] stays `Copy`.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ModelName(&'static str);

impl ModelName {
    pub fn parse(s: &str) -> Result<Self, SimError> {
        let ok = !s.is_empty()
            && s.len() <= 64
            && s.chars().next().is_some_and(|c| c.is_ascii_alphanumeric())
            && s.chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
        if !ok {
            return Err(SimError::UnknownEnv(s.to_string()));
        }
        static NAMES: LazyLock<RwLock<std::collections::HashSet<&'static str>>> =
            LazyLock::new(Default::default);
        if let Some(n) = NAMES.read().expect("names lock").get(s) {
            return Ok(ModelName(n));
        }
        let mut names = NAMES.write().expect("names lock");
        if let Some(n) = names.get(s) {
            return Ok(ModelName(n));
        }
        let n: &'static str = Box::leak(s.to_string().into_boxed_str());
        names.insert(n);
        Ok(ModelName(n))
    }

    pub fn as_str(self) -> &'static str {
        self.0
    }
}

impl std::fmt::Debug for ModelName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?}", self.0)
    }
}

/// How a registered model is simulated where pairlab rolls it out itself (`rollout --data DIR
/// --env NAME`): there is no reward and no end condition, only the time limit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelMeta {
    /// MuJoCo steps per env step.
    pub frame_skip: usize,
    /// Env steps per episode.
    pub max_steps: usize,
    /// Reset noise: `qpos0 + U(-s, s)`, `U(-s, s)` velocities (Gymnasium's `reset_noise_scale`).
    pub reset_noise: f64,
    /// sha256 of the MJCF file as given.
    #[serde(default)]
    pub source_sha256: String,
}

impl Default for ModelMeta {
    fn default() -> Self {
        ModelMeta {
            frame_skip: 5,
            max_steps: 200,
            reset_noise: 0.01,
            source_sha256: String::new(),
        }
    }
}

/// What a model is, as `pairlab models list` and `GET /api/v1/models` show it.
#[derive(Clone, Debug, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ModelInfo {
    pub name: String,
    /// `gymnasium` (one of Gymnasium 1.4.0's models, built in) or `registered` (a data dir's).
    pub source: &'static str,
    pub nq: usize,
    pub nv: usize,
    /// Actuators: the action has this many components.
    pub nu: usize,
    /// Observation size of pairlab's own rollouts of it (qpos then qvel).
    pub obs: usize,
    pub frame_skip: usize,
    pub max_steps: usize,
    /// Seconds per env step (`timestep * frame_skip`).
    pub dt: f64,
}

struct Entry {
    model: Arc<MjModel>,
    meta: ModelMeta,
    source: &'static str,
}

/// Gymnasium 1.4.0's MuJoCo models that have no native env here: the v5 env id, the file, its
/// frame skip and episode length (the envs' own defaults).
const GYMNASIUM: &[(&str, &str, usize, usize)] = &[
    (
        "Ant-v5",
        include_str!(concat!(env!("PAIRLAB_ASSETS"), "/ant.xml")),
        5,
        1000,
    ),
    (
        "HalfCheetah-v5",
        include_str!(concat!(env!("PAIRLAB_ASSETS"), "/half_cheetah.xml")),
        5,
        1000,
    ),
    (
        "Hopper-v5",
        include_str!(concat!(env!("PAIRLAB_ASSETS"), "/hopper.xml")),
        4,
        1000,
    ),
    (
        "HumanoidStandup-v5",
        include_str!(concat!(env!("PAIRLAB_ASSETS"), "/humanoidstandup.xml")),
        5,
        1000,
    ),
    (
        "InvertedDoublePendulum-v5",
        include_str!(concat!(
            env!("PAIRLAB_ASSETS"),
            "/inverted_double_pendulum.xml"
        )),
        5,
        1000,
    ),
    (
        "InvertedPendulum-v5",
        include_str!(concat!(env!("PAIRLAB_ASSETS"), "/inverted_pendulum.xml")),
        2,
        1000,
    ),
    (
        "Reacher-v5",
        include_str!(concat!(env!("PAIRLAB_ASSETS"), "/reacher.xml")),
        2,
        50,
    ),
    (
        "Swimmer-v5",
        include_str!(concat!(env!("PAIRLAB_ASSETS"), "/swimmer.xml")),
        4,
        1000,
    ),
    (
        "Walker2d-v5",
        include_str!(concat!(env!("PAIRLAB_ASSETS"), "/walker2d_v5.xml")),
        4,
        1000,
    ),
];

static REGISTRY: LazyLock<RwLock<BTreeMap<ModelName, Arc<Entry>>>> =
    LazyLock::new(Default::default);
/// The data dirs whose models this process can use.
static DIRS: LazyLock<RwLock<Vec<PathBuf>>> = LazyLock::new(Default::default);

/// Makes the models registered in data dir `data` usable in this process (loaded when used).
pub fn use_data_dir(data: &Path) {
    let mut dirs = DIRS.write().expect("dirs lock");
    if !dirs.iter().any(|d| d == data) {
        dirs.push(data.to_path_buf());
    }
}

fn model_error(name: ModelName, reason: impl Into<String>) -> SimError {
    SimError::Model {
        env: EnvId::Model(name),
        reason: reason.into(),
    }
}

fn entry(name: ModelName) -> Result<Arc<Entry>, SimError> {
    if let Some(e) = REGISTRY.read().expect("registry lock").get(&name) {
        return Ok(e.clone());
    }
    if let Some((_, xml, frame_skip, max_steps)) =
        GYMNASIUM.iter().find(|(n, ..)| *n == name.as_str())
    {
        let model = MjModel::from_xml_string(xml).map_err(|e| model_error(name, e.to_string()))?;
        let e = Arc::new(Entry {
            model: Arc::new(model),
            meta: ModelMeta {
                frame_skip: *frame_skip,
                max_steps: *max_steps,
                ..ModelMeta::default()
            },
            source: "gymnasium",
        });
        REGISTRY
            .write()
            .expect("registry lock")
            .insert(name, e.clone());
        return Ok(e);
    }
    let dirs = DIRS.read().expect("dirs lock").clone();
    for d in dirs {
        if models_dir(&d)
            .join(name.as_str())
            .join("model.json")
            .is_file()
        {
            load(&d, name)?;
            if let Some(e) = REGISTRY.read().expect("registry lock").get(&name) {
                return Ok(e.clone());
            }
        }
    }
    Err(SimError::UnknownModel {
        name: name.as_str().to_string(),
        known: known_names().join(", "),
    })
}

fn known_names() -> Vec<String> {
    let mut names: Vec<String> = EnvId::ALL.iter().map(|e| e.to_string()).collect();
    names.extend(GYMNASIUM.iter().map(|(n, ..)| n.to_string()));
    for (n, e) in REGISTRY.read().expect("registry lock").iter() {
        if e.source == "registered" {
            names.push(n.as_str().to_string());
        }
    }
    names
}

/// Whether `name` is one of Gymnasium's built-in models.
pub fn is_gymnasium(name: &str) -> bool {
    GYMNASIUM.iter().any(|(n, ..)| *n == name)
}

/// The compiled model (for physics and rendering).
pub(crate) fn model(name: ModelName) -> Result<Arc<MjModel>, SimError> {
    Ok(entry(name)?.model.clone())
}

pub(crate) fn meta(name: ModelName) -> Result<ModelMeta, SimError> {
    Ok(entry(name)?.meta.clone())
}

fn info_of(name: ModelName, e: &Entry) -> ModelInfo {
    let m = e.model.ffi();
    ModelInfo {
        name: name.as_str().to_string(),
        source: e.source,
        nq: m.nq as usize,
        nv: m.nv as usize,
        nu: m.nu as usize,
        obs: (m.nq + m.nv) as usize,
        frame_skip: e.meta.frame_skip,
        max_steps: e.meta.max_steps,
        dt: m.opt.timestep * e.meta.frame_skip as f64,
    }
}

/// What `name` is (an unknown name is an error naming the known ones).
pub fn info(name: ModelName) -> Result<ModelInfo, SimError> {
    let e = entry(name)?;
    Ok(info_of(name, &e))
}

/// Every model: Gymnasium's, then those of the data dirs in use (and any [`add`]ed here).
pub fn list() -> Result<Vec<ModelInfo>, SimError> {
    let dirs = DIRS.read().expect("dirs lock").clone();
    for d in dirs {
        open_dir(&d)?;
    }
    let mut out = Vec::new();
    for (n, ..) in GYMNASIUM {
        out.push(info(ModelName::parse(n)?)?);
    }
    let reg = REGISTRY.read().expect("registry lock");
    out.extend(
        reg.iter()
            .filter(|(_, e)| e.source == "registered")
            .map(|(n, e)| info_of(*n, e)),
    );
    Ok(out)
}

fn models_dir(data: &Path) -> PathBuf {
    data.join("models")
}

fn io(path: &Path, e: std::io::Error) -> SimError {
    SimError::ModelFile {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

/// Registers the models of data dir `data` in this process; returns their names.
pub fn open_dir(data: &Path) -> Result<Vec<ModelName>, SimError> {
    let dir = models_dir(data);
    let mut names = Vec::new();
    let entries = match std::fs::read_dir(&dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(names),
        Err(e) => return Err(io(&dir, e)),
    };
    let mut dirs: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .filter(|p| {
            // `.tmp-*`: a `models add` that did not finish.
            !p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with('.'))
        })
        .collect();
    dirs.sort();
    for d in dirs {
        let file_name = d.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        let name = ModelName::parse(file_name).map_err(|_| SimError::ModelFile {
            path: d.display().to_string(),
            reason: "not a model name ([A-Za-z0-9._-], up to 64 characters)".into(),
        })?;
        if !REGISTRY.read().expect("registry lock").contains_key(&name) {
            load(data, name)?;
        }
        names.push(name);
    }
    Ok(names)
}

/// Loads model `name` of data dir `data` into the registry.
fn load(data: &Path, name: ModelName) -> Result<(), SimError> {
    let d = models_dir(data).join(name.as_str());
    {
        let meta_path = d.join("model.json");
        let meta: ModelMeta =
            serde_json::from_slice(&std::fs::read(&meta_path).map_err(|e| io(&meta_path, e))?)
                .map_err(|e| SimError::ModelFile {
                    path: meta_path.display().to_string(),
                    reason: e.to_string(),
                })?;
        let mjb = d.join("model.mjb");
        let model = MjModel::from_mjb(&mjb).map_err(|e| SimError::ModelFile {
            path: mjb.display().to_string(),
            reason: e.to_string(),
        })?;
        // A model registered before these checks held (a timestep of 0 made 1,000,000 fps
        // clips) is refused by name, not rolled out.
        register::check_compiled(&model, &meta, name).map_err(|e| SimError::ModelFile {
            path: mjb.display().to_string(),
            reason: format!("{e}; register it again with a sane timestep"),
        })?;
        insert(name, model, meta);
    }
    Ok(())
}

fn insert(name: ModelName, model: MjModel, meta: ModelMeta) {
    REGISTRY.write().expect("registry lock").insert(
        name,
        Arc::new(Entry {
            model: Arc::new(model),
            meta,
            source: "registered",
        }),
    );
}

mod register;
pub use register::{
    CHILD_COMPILE_ERROR, CHILD_ERROR_FILE, CHILD_REFUSED, Compiler, DT_RANGE, ModelSource,
    Prepared, add, compile_child, prepare,
};

#[cfg(test)]
mod tests {
    use super::*;

    const ARM: &str = r#"<mujoco model="arm">
  <worldbody>
    <body name="link" pos="0 0 0.1">
      <joint name="hinge" type="hinge" axis="0 0 1"/>
      <geom type="capsule" fromto="0 0 0 0.2 0 0" size="0.02"/>
    </body>
  </worldbody>
  <actuator><motor joint="hinge" ctrlrange="-1 1" ctrllimited="true"/></actuator>
</mujoco>"#;

    /// Run first by the test below: a damaged model it puts in a data dir in use would break
    /// `list` in a test running beside it.
    fn gymnasium_models_are_built_in_and_unknown_names_are_listed() {
        let hopper = info(ModelName::parse("Hopper-v5").unwrap()).unwrap();
        assert_eq!((hopper.nq, hopper.nv, hopper.nu), (6, 6, 3));
        assert_eq!(hopper.source, "gymnasium");
        assert!((hopper.dt - 0.008).abs() < 1e-12, "{}", hopper.dt);
        let gym = list().unwrap();
        let gym: Vec<_> = gym.iter().filter(|m| m.source == "gymnasium").collect();
        assert_eq!(gym.len(), GYMNASIUM.len());
        let e = info(ModelName::parse("nope").unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("nope") && e.contains("Walker2d-v5"), "{e}");
        assert!(ModelName::parse("../x").is_err() && ModelName::parse("").is_err());
    }

    #[test]
    fn a_model_is_stored_whole_and_reopened_and_bad_ones_are_refused() {
        gymnasium_models_are_built_in_and_unknown_names_are_listed();
        let d = tempfile::tempdir().unwrap();
        let i = add(
            d.path(),
            "unit-arm",
            ModelSource::Xml(ARM),
            ModelMeta::default(),
            Compiler::InProcess,
        )
        .unwrap();
        assert_eq!((i.nq, i.nv, i.nu, i.obs), (1, 1, 1, 2));
        for f in ["model.mjb", "source.xml", "model.json"] {
            assert!(d.path().join("models/unit-arm").join(f).is_file(), "{f}");
        }
        // Registered twice: refused, the first left as it was.
        let e = add(
            d.path(),
            "unit-arm",
            ModelSource::Xml(ARM),
            ModelMeta::default(),
            Compiler::InProcess,
        );
        assert!(matches!(e, Err(SimError::ModelExists(_))), "{e:?}");
        assert_eq!(open_dir(d.path()).unwrap().len(), 1);
        // Another process finds it through the data dir (here: a fresh name in this one).
        let other = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(other.path().join("models")).unwrap();
        let copy = |from: &Path, to: &Path| {
            std::fs::create_dir_all(to).unwrap();
            for f in std::fs::read_dir(from).unwrap() {
                let f = f.unwrap();
                std::fs::copy(f.path(), to.join(f.file_name())).unwrap();
            }
        };
        copy(
            &d.path().join("models/unit-arm"),
            &other.path().join("models/unit-arm-copy"),
        );
        let n = ModelName::parse("unit-arm-copy").unwrap();
        assert!(info(n).is_err(), "not found before its data dir is in use");
        use_data_dir(other.path());
        assert_eq!(info(n).unwrap().nq, 1);
        // A damaged model file is named.
        copy(
            &d.path().join("models/unit-arm"),
            &other.path().join("models/unit-arm-bad"),
        );
        std::fs::write(other.path().join("models/unit-arm-bad/model.mjb"), b"junk").unwrap();
        let e = info(ModelName::parse("unit-arm-bad").unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("unit-arm-bad/model.mjb"), "{e}");
        // A model stored before the timestep checks, with a timestep of 0, is refused by name.
        copy(
            &d.path().join("models/unit-arm"),
            &other.path().join("models/unit-arm-ts0"),
        );
        let ts0 = MjModel::from_xml_string(
            &ARM.replace("<worldbody>", r#"<option timestep="0"/><worldbody>"#),
        )
        .unwrap();
        ts0.save_to_file(other.path().join("models/unit-arm-ts0/model.mjb"))
            .unwrap();
        let e = info(ModelName::parse("unit-arm-ts0").unwrap())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("unit-arm-ts0/model.mjb") && e.contains("timestep 0"),
            "{e}"
        );
        // A built-in name, a bad document, no actuators, a bad option: each named.
        for (name, xml, meta, want) in [
            ("Hopper-v5", ARM, ModelMeta::default(), "built-in"),
            ("Pusher-v5", ARM, ModelMeta::default(), "built-in"),
            (
                "x1",
                "<mujoco><worldbody>",
                ModelMeta::default(),
                "uploaded MJCF",
            ),
            ("x2", "<mujoco/>", ModelMeta::default(), "no actuators"),
            (
                "x3",
                ARM,
                ModelMeta {
                    frame_skip: 0,
                    ..ModelMeta::default()
                },
                "frame skip",
            ),
        ] {
            let e = add(
                d.path(),
                name,
                ModelSource::Xml(xml),
                meta,
                Compiler::InProcess,
            )
            .unwrap_err()
            .to_string();
            assert!(e.contains(want), "{name}: {e}");
            assert!(!d.path().join("models").join(name).exists(), "{name}");
        }
        let leftovers: Vec<_> = std::fs::read_dir(d.path().join("models"))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(leftovers, vec![std::ffi::OsString::from("unit-arm")]);
    }
}
