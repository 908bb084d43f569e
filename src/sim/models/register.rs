//! Registering a model: the checks of [`prepare`] (name, options, the document's file
//! references and sizes: `sim::mjcf`), the compile in a child process under memory and time
//! limits ([`Prepared::command`], `pairlab models compile-child` running [`compile_child`]),
//! and [`Prepared::finish`], which checks the compiled model and moves it into place.

use std::path::{Path, PathBuf};

use mujoco_rs::prelude::*;

use super::{
    EnvId, ModelInfo, ModelMeta, ModelName, REGISTRY, SimError, info, insert, io, is_gymnasium,
    models_dir,
};

/// Where a model to register comes from.
pub enum ModelSource<'a> {
    /// An MJCF file: meshes, textures and includes it references are read from under its own
    /// directory (relative paths, regular files: [`crate::sim::mjcf::Files::Under`]) and compiled
    /// into the stored model.
    File(&'a Path),
    /// A self-contained MJCF document (an upload): it may reference no file at all.
    Xml(&'a str),
}

/// How [`add`] compiles a model.
pub enum Compiler<'a> {
    /// In a child process of this binary (`EXE models compile-child`) under the memory and time
    /// limits of [`crate::sim::mjcf::Limits`]: a model that needs more is refused and this process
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
    limits: crate::sim::mjcf::Limits,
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
    limits: &crate::sim::mjcf::Limits,
) -> Result<Prepared, SimError> {
    use crate::sim::mjcf::{self, Files};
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
pub(super) fn check_compiled(
    model: &MjModel,
    meta: &ModelMeta,
    name: ModelName,
) -> Result<(), SimError> {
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
    limits: &crate::sim::mjcf::Limits,
) -> Result<(), SimError> {
    let model = match file {
        Some(f) => MjModel::from_xml(f).map_err(|e| SimError::ModelFile {
            path: f.display().to_string(),
            reason: e.to_string(),
        })?,
        None => {
            let src = dir.join("source.xml");
            let text = crate::sim::mjcf::read_limited(&src, limits.document_bytes)?;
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
fn check_sizes(model: &MjModel, limits: &crate::sim::mjcf::Limits) -> Result<(), SimError> {
    let m = model.ffi();
    let sizes = crate::sim::mjcf::Sizes {
        // The world body is not counted.
        bodies: m.nbody as f64 - 1.0,
        geoms: m.ngeom as f64,
        hfield_cells: m.nhfielddata as f64,
        flex_vertices: m.nflexvert as f64,
        mesh_vertices: m.nmeshvert as f64,
        texture_pixels: m.ntexdata as f64 / 3.0,
        keys: m.nkey as f64,
        arena_bytes: m.narena as f64,
    };
    match sizes.over(&limits.sizes) {
        Some((what, got, limit)) => Err(SimError::ModelRefused(format!(
            "the compiled model has {} {what}; the limit is {}",
            crate::sim::mjcf::fmt_count(got),
            crate::sim::mjcf::fmt_count(limit)
        ))),
        None => Ok(()),
    }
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
    let limits = crate::sim::mjcf::Limits::from_env()?;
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
