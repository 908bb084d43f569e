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

/// Where a model to register comes from.
pub enum ModelSource<'a> {
    /// An MJCF file: meshes, textures and includes it references are read from under its own
    /// directory (relative paths, regular files: [`super::mjcf::Files::Under`]) and compiled
    /// into the stored model.
    File(&'a Path),
    /// A self-contained MJCF document (an upload): it may reference no file at all.
    Xml(&'a str),
}

/// How [`add`] compiles a model.
pub enum Compiler<'a> {
    /// In a child process of this binary (`EXE models compile-child`) under the memory and time
    /// limits of [`super::mjcf::Limits`]: a model that needs more is refused and this process
    /// goes on. What the server and `pairlab models add` use.
    Child(&'a Path),
    /// In this process (unit tests: their binary has no `models compile-child`).
    #[cfg(test)]
    InProcess,
}

/// The range of an env step's length (`timestep * frame_skip`): a video plays at one frame per
/// step, so 1 to 1,000 frames a second.
pub const DT_RANGE: (f64, f64) = (1e-3, 1.0);

/// A model checked and about to be compiled: [`prepare`], then the child process of
/// [`Prepared::command`], then [`Prepared::finish`]. Its temporary directory goes with it
/// unless it is finished.
pub struct Prepared {
    name: ModelName,
    meta: ModelMeta,
    /// The MJCF file of a command-line model (compiled where it lies, for its relative paths).
    file: Option<PathBuf>,
    tmp: PathBuf,
    dest: PathBuf,
    limits: super::mjcf::Limits,
    data: PathBuf,
}

impl Drop for Prepared {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.tmp);
    }
}

/// Checks a model to register as `name` in data dir `data` (its name, options, file
/// references and estimated sizes: each refusal names its problem) and stages its source in a
/// temporary directory of the data dir.
pub fn prepare(
    data: &Path,
    name: &str,
    source: ModelSource<'_>,
    mut meta: ModelMeta,
    limits: &super::mjcf::Limits,
) -> Result<Prepared, SimError> {
    use super::mjcf::{self, Files};
    use sha2::Digest;
    if name.parse::<EnvId>().is_ok_and(|e| e.model().is_none()) || is_gymnasium(name) {
        return Err(SimError::ModelExists(format!(
            "{name} is a built-in name; choose another"
        )));
    }
    let parsed = ModelName::parse(name).map_err(|_| {
        SimError::BadModelOptions(format!(
            "model name {name:?}: use 1 to 64 of [A-Za-z0-9._-], starting with a letter or digit"
        ))
    })?;
    if meta.frame_skip == 0 || meta.frame_skip > 1000 {
        return Err(SimError::BadModelOptions(format!(
            "frame skip {} must be 1 to 1000",
            meta.frame_skip
        )));
    }
    if meta.max_steps == 0 || meta.max_steps > 100_000 {
        return Err(SimError::BadModelOptions(format!(
            "max steps {} must be 1 to 100000",
            meta.max_steps
        )));
    }
    if !(meta.reset_noise.is_finite() && (0.0..=1.0).contains(&meta.reset_noise)) {
        return Err(SimError::BadModelOptions(format!(
            "reset noise {} must be 0 to 1",
            meta.reset_noise
        )));
    }
    let dir = models_dir(data);
    let dest = dir.join(name);
    if dest.exists()
        || REGISTRY
            .read()
            .expect("registry lock")
            .contains_key(&parsed)
    {
        return Err(SimError::ModelExists(format!(
            "a model named {name} is already registered in {}",
            data.display()
        )));
    }
    let (text, file) = match source {
        ModelSource::File(p) => {
            let text = mjcf::read_limited(p, limits.document_bytes)?;
            let p = p.canonicalize().map_err(|e| io(p, e))?;
            let root = p.parent().unwrap_or(Path::new("/"));
            mjcf::check(&text, &p.display().to_string(), Files::Under(root), limits)?;
            (text, Some(p))
        }
        ModelSource::Xml(x) => {
            mjcf::check(x, "the uploaded MJCF", Files::None, limits)?;
            (x.to_string(), None)
        }
    };
    meta.source_sha256 = hex::encode(sha2::Sha256::digest(text.as_bytes()));
    // Staged under a temporary name, then renamed: nothing half written is ever registered.
    static STAGED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = STAGED.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = dir.join(format!(".tmp-{name}-{}-{n}", std::process::id()));
    std::fs::create_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
    let prepared = Prepared {
        name: parsed,
        meta,
        file,
        tmp,
        dest,
        limits: limits.clone(),
        data: data.to_path_buf(),
    };
    let xml = prepared.tmp.join("source.xml");
    std::fs::write(&xml, text.as_bytes()).map_err(|e| io(&xml, e))?;
    Ok(prepared)
}

/// Exit status of `models compile-child` for a refusal (a size over a limit) and for MuJoCo's
/// compile error; its stderr holds the message.
pub const CHILD_REFUSED: i32 = 3;
pub const CHILD_COMPILE_ERROR: i32 = 4;
/// The file of the staging directory where `models compile-child` writes its message.
pub const CHILD_ERROR_FILE: &str = "error.txt";

impl Prepared {
    /// The child process that compiles it: `exe models compile-child`, with its address
    /// space and CPU time limited (RLIMIT_AS, RLIMIT_CPU) and no core dump.
    pub fn command(&self, exe: &Path) -> std::process::Command {
        use std::os::unix::process::CommandExt;
        let mut c = std::process::Command::new(exe);
        c.arg("models")
            .arg("compile-child")
            .arg("--dir")
            .arg(&self.tmp);
        if let Some(f) = &self.file {
            c.arg("--file").arg(f);
        }
        c.stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped());
        let memory = self.limits.compile_memory;
        let cpu = self.limits.compile_seconds;
        // SAFETY: only setrlimit (async-signal-safe) runs between fork and exec.
        unsafe {
            c.pre_exec(move || {
                let set = |what, soft: u64, hard: u64| {
                    let r = libc::rlimit {
                        rlim_cur: soft as libc::rlim_t,
                        rlim_max: hard as libc::rlim_t,
                    };
                    if libc::setrlimit(what, &r) == 0 {
                        Ok(())
                    } else {
                        Err(std::io::Error::last_os_error())
                    }
                };
                set(libc::RLIMIT_AS, memory, memory)?;
                set(libc::RLIMIT_CPU, cpu, cpu + 5)?;
                set(libc::RLIMIT_CORE, 0, 0)
            });
        }
        c
    }

    /// Wall-clock seconds the child may take before it is killed (its CPU limit, plus time
    /// waiting for a core).
    pub fn wall_limit(&self) -> std::time::Duration {
        std::time::Duration::from_secs(self.limits.compile_seconds * 2 + 5)
    }

    /// Reads what the child made, checks the compiled model's options (actuators, timestep,
    /// frame rate), stores it and registers it in this process. `ended`: how the child
    /// ended (`None`: it ran past [`Prepared::wall_limit`] and was killed).
    pub fn finish(
        self,
        ended: Option<(std::process::ExitStatus, Vec<u8>)>,
    ) -> Result<ModelInfo, SimError> {
        let (limit_mib, secs) = (
            self.limits.compile_memory >> 20,
            self.limits.compile_seconds,
        );
        let Some((status, stderr)) = ended else {
            return Err(SimError::ModelRefused(format!(
                "compiling the model took longer than the limit of {secs} s of CPU time and was stopped"
            )));
        };
        let written = std::fs::read(self.tmp.join(CHILD_ERROR_FILE)).ok();
        let said = String::from_utf8_lossy(written.as_deref().unwrap_or(&stderr));
        let said = said.trim();
        let tail: String = {
            let chars: Vec<char> = said.chars().collect();
            chars[chars.len().saturating_sub(2000)..].iter().collect()
        };
        if !status.success() {
            use std::os::unix::process::ExitStatusExt;
            return Err(match (status.code(), status.signal()) {
                (Some(CHILD_REFUSED), _) => SimError::ModelRefused(tail),
                (Some(CHILD_COMPILE_ERROR), _) if tail.contains("allocate memory") => {
                    SimError::ModelRefused(format!(
                        "compiling the model needs more than the limit of {limit_mib} MiB of memory (MuJoCo: {tail})"
                    ))
                }
                (Some(CHILD_COMPILE_ERROR), _) => SimError::ModelFile {
                    path: self
                        .file
                        .as_ref()
                        .map_or("the uploaded MJCF".into(), |f| f.display().to_string()),
                    reason: tail,
                },
                (_, Some(libc::SIGXCPU | libc::SIGKILL)) => SimError::ModelRefused(format!(
                    "compiling the model took longer than the limit of {secs} s of CPU time and was stopped"
                )),
                _ => SimError::ModelRefused(format!(
                    "compiling the model failed ({status}): it needs more than the limit of {limit_mib} MiB of memory, or MuJoCo stopped: {tail}"
                )),
            });
        }
        let mjb = self.tmp.join("model.mjb");
        let model = MjModel::from_mjb(&mjb).map_err(|e| SimError::ModelFile {
            path: mjb.display().to_string(),
            reason: e.to_string(),
        })?;
        check_compiled(&model, &self.meta, self.name)?;
        let write = || -> Result<(), SimError> {
            let json = self.tmp.join("model.json");
            let body = serde_json::to_vec_pretty(&self.meta).expect("meta serializes");
            std::fs::write(&json, body).map_err(|e| io(&json, e))?;
            for f in ["model.mjb", "source.xml", "model.json"] {
                let p = self.tmp.join(f);
                std::fs::File::open(&p)
                    .and_then(|f| f.sync_all())
                    .map_err(|e| io(&p, e))?;
            }
            if self.dest.exists() {
                return Err(SimError::ModelExists(format!(
                    "a model named {} is already registered in {}",
                    self.name.as_str(),
                    self.data.display()
                )));
            }
            std::fs::rename(&self.tmp, &self.dest).map_err(|e| io(&self.dest, e))?;
            Ok(())
        };
        write()?;
        insert(self.name, model, self.meta.clone());
        info(self.name)
    }
}

/// What a compiled model must be to be rolled out and filmed: actuators, a finite positive
/// timestep, an env step of [`DT_RANGE`].
fn check_compiled(model: &MjModel, meta: &ModelMeta, name: ModelName) -> Result<(), SimError> {
    let m = model.ffi();
    if m.nu == 0 {
        return Err(SimError::BadModelOptions(format!(
            "model {name} has no actuators: a policy needs at least one to act",
            name = name.as_str()
        )));
    }
    let ts = m.opt.timestep;
    let dt = ts * meta.frame_skip as f64;
    if !(ts.is_finite() && ts > 0.0) {
        return Err(SimError::BadModelOptions(format!(
            "timestep {ts} must be a finite number above 0"
        )));
    }
    if !(DT_RANGE.0..=DT_RANGE.1).contains(&dt) {
        return Err(SimError::BadModelOptions(format!(
            "an env step is timestep {ts} x frame skip {} = {dt} s; it must be {} to {} s (a video \
             plays one frame per step: 1 to 1000 frames a second); change <option timestep> or \
             the frame skip",
            meta.frame_skip, DT_RANGE.0, DT_RANGE.1
        )));
    }
    Ok(())
}

/// `pairlab models compile-child --dir DIR [--file F]`: compiles `F` (a command-line model,
/// where it lies) or `DIR/source.xml` (an upload, in a virtual file system holding only it),
/// checks the compiled sizes against `limits` and writes `DIR/model.mjb`. Run under the
/// limits [`Prepared::command`] sets.
pub fn compile_child(
    dir: &Path,
    file: Option<&Path>,
    limits: &super::mjcf::Limits,
) -> Result<(), SimError> {
    let model = match file {
        Some(f) => MjModel::from_xml(f).map_err(|e| SimError::ModelFile {
            path: f.display().to_string(),
            reason: e.to_string(),
        })?,
        None => {
            let src = dir.join("source.xml");
            let text = super::mjcf::read_limited(&src, limits.document_bytes)?;
            MjModel::from_xml_string(&text).map_err(|e| SimError::ModelFile {
                path: "the uploaded MJCF".into(),
                reason: e.to_string(),
            })?
        }
    };
    check_sizes(&model, limits)?;
    let ts = model.ffi().opt.timestep;
    if !(ts.is_finite() && ts > 0.0) {
        return Err(SimError::ModelRefused(format!(
            "timestep {ts} must be a finite number above 0"
        )));
    }
    // A simulation's data (its arena) is allocated once here, under the child's limits.
    MjData::try_new(&model).map_err(|_| {
        SimError::ModelRefused(format!(
            "allocating the model's simulation data ({} bytes of arena) failed: it needs more \
             than the compile's memory limit of {} MiB",
            model.ffi().narena,
            limits.compile_memory >> 20
        ))
    })?;
    let mjb = dir.join("model.mjb");
    model.save_to_file(&mjb).map_err(|e| SimError::ModelFile {
        path: mjb.display().to_string(),
        reason: e.to_string(),
    })
}

/// The compiled model's sizes against `limits` (what the document's estimate could not see:
/// meshes from files, builtin meshes, defaults).
fn check_sizes(model: &MjModel, limits: &super::mjcf::Limits) -> Result<(), SimError> {
    let m = model.ffi();
    for (what, got, limit) in [
        // The world body is not counted.
        ("bodies", m.nbody as f64 - 1.0, limits.bodies),
        ("geoms", m.ngeom as f64, limits.geoms),
        (
            "height-field cells",
            m.nhfielddata as f64,
            limits.hfield_cells,
        ),
        ("flex vertices", m.nflexvert as f64, limits.flex_vertices),
        ("mesh vertices", m.nmeshvert as f64, limits.mesh_vertices),
        (
            "texture pixels",
            m.ntexdata as f64 / 3.0,
            limits.texture_pixels,
        ),
        ("keyframes", m.nkey as f64, limits.keys),
        ("arena bytes", m.narena as f64, limits.arena_bytes),
    ] {
        if got > limit {
            return Err(SimError::ModelRefused(format!(
                "the compiled model has {} {what}; the limit is {}",
                super::mjcf::fmt_count(got),
                super::mjcf::fmt_count(limit)
            )));
        }
    }
    Ok(())
}

/// Registers model `name` in data dir `data`: checks it ([`prepare`]), compiles it with
/// `compiler` (MuJoCo's own error if it does not compile), checks the compiled model, stores
/// it and registers it in this process.
pub fn add(
    data: &Path,
    name: &str,
    source: ModelSource<'_>,
    meta: ModelMeta,
    compiler: Compiler<'_>,
) -> Result<ModelInfo, SimError> {
    let limits = super::mjcf::Limits::from_env()?;
    let p = prepare(data, name, source, meta, &limits)?;
    match compiler {
        Compiler::Child(exe) => {
            let ended =
                run_child(p.command(exe), p.wall_limit()).map_err(|e| SimError::ModelFile {
                    path: exe.display().to_string(),
                    reason: format!("starting the model compiler: {e}"),
                })?;
            p.finish(ended)
        }
        #[cfg(test)]
        Compiler::InProcess => {
            use std::os::unix::process::ExitStatusExt;
            let ended = match compile_child(&p.tmp, p.file.as_deref(), &p.limits) {
                Ok(()) => (std::process::ExitStatus::from_raw(0), Vec::new()),
                Err(e @ SimError::ModelRefused(_)) => (
                    std::process::ExitStatus::from_raw(CHILD_REFUSED << 8),
                    e.to_string().into_bytes(),
                ),
                Err(SimError::ModelFile { reason, .. }) => (
                    std::process::ExitStatus::from_raw(CHILD_COMPILE_ERROR << 8),
                    reason.into_bytes(),
                ),
                Err(e) => return Err(e),
            };
            p.finish(Some(ended))
        }
    }
}

/// Runs `cmd` to its end or until `wall` has passed (then kills it: `None`), with its stderr
/// (the first 64 KiB).
fn run_child(
    mut cmd: std::process::Command,
    wall: std::time::Duration,
) -> std::io::Result<Option<(std::process::ExitStatus, Vec<u8>)>> {
    use std::io::Read;
    let mut child = cmd.spawn()?;
    let mut err = child.stderr.take().expect("stderr is piped");
    let reader = std::thread::spawn(move || {
        let mut buf = Vec::new();
        let _ = (&mut err).take(64 << 10).read_to_end(&mut buf);
        // Drain the rest so the child never blocks on a full pipe.
        let _ = std::io::copy(&mut err, &mut std::io::sink());
        buf
    });
    let deadline = std::time::Instant::now() + wall;
    let status = loop {
        if let Some(s) = child.try_wait()? {
            break Some(s);
        }
        if std::time::Instant::now() >= deadline {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let stderr = reader.join().unwrap_or_default();
    Ok(status.map(|s| (s, stderr)))
}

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
