//! What an MJCF document may ask of the machine that compiles it, checked before MuJoCo sees
//! it: which files it may read and how large the compiled model may grow.
//!
//! MuJoCo resolves file references through its virtual file system first and then the
//! process's file system, so a virtual file system alone does not keep an uploaded model from
//! reading the server's files (`<include file="/etc/…">`, `<compiler assetdir="/"/>`, a mesh
//! at `../../…`). The check here is what does: an upload ([`Files::None`]) may reference no
//! file at all, and the refusal names the element and attribute, never whether the path
//! exists, so it tells nothing about the server's files. A model registered from the command
//! line ([`Files::Under`]) may reference files only under its own directory: relative paths
//! without `..`, regular files (not a FIFO that blocks a reader forever), no symbolic link
//! out.
//!
//! The sizes MuJoCo would build are estimated from the document itself (`replicate` counts
//! multiply what they hold, `composite`/`flexcomp` grids, height fields, textures, keyframes,
//! the arena) against [`Limits`], so a 200-byte `replicate` of a million bodies is refused
//! at once, naming the limit. The compile itself then runs in a child process under memory
//! and time limits (`super::models`), and the compiled model's sizes are checked again there.

use std::path::{Component, Path, PathBuf};

use super::SimError;

/// The sizes of a model: the ones that cost memory or time to build, and the ones a document
/// can make huge in a few bytes.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Sizes {
    pub bodies: f64,
    pub geoms: f64,
    /// Height-field cells (`nrow * ncol`), over all height fields.
    pub hfield_cells: f64,
    /// Flex vertices (`flexcomp` grids), over all flexes.
    pub flex_vertices: f64,
    /// Mesh vertices, over all meshes.
    pub mesh_vertices: f64,
    /// Texture pixels (`width * height`, six faces for a cube or skybox), over all textures.
    pub texture_pixels: f64,
    /// Keyframes (`<size nkey>`, `<key>`).
    pub keys: f64,
    /// Bytes of the simulation arena (`<size memory>`; what each simulation allocates).
    pub arena_bytes: f64,
}

impl Sizes {
    /// The first size over its `limit`: (what, size, limit).
    pub fn over(&self, limit: &Sizes) -> Option<(&'static str, f64, f64)> {
        [
            ("bodies", self.bodies, limit.bodies),
            ("geoms", self.geoms, limit.geoms),
            ("height-field cells", self.hfield_cells, limit.hfield_cells),
            ("flex vertices", self.flex_vertices, limit.flex_vertices),
            ("mesh vertices", self.mesh_vertices, limit.mesh_vertices),
            ("texture pixels", self.texture_pixels, limit.texture_pixels),
            ("keyframes", self.keys, limit.keys),
            ("arena bytes", self.arena_bytes, limit.arena_bytes),
        ]
        .into_iter()
        .find(|(_, got, limit)| got > limit)
    }
}

/// The bounds of a model that pairlab compiles (defaults, or `PAIRLAB_MODEL_*`: [`Limits::from_env`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Limits {
    /// Bytes of the MJCF document (and of each file it includes).
    pub document_bytes: u64,
    /// The largest model, estimated from the document and then compiled.
    pub sizes: Sizes,
    /// Address space of the compiling process (RLIMIT_AS).
    pub compile_memory: u64,
    /// Seconds the compile may take (CPU time and wall time).
    pub compile_seconds: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            document_bytes: 16 << 20,
            sizes: Sizes {
                bodies: 10_000.0,
                geoms: 50_000.0,
                hfield_cells: (2048 * 2048) as f64,
                flex_vertices: 100_000.0,
                mesh_vertices: 2_000_000.0,
                texture_pixels: (4096 * 4096) as f64,
                keys: 10_000.0,
                arena_bytes: (1u64 << 30) as f64,
            },
            compile_memory: 2 << 30,
            compile_seconds: 60,
        }
    }
}

impl Limits {
    /// The defaults, with the compiling process's limits taken from `PAIRLAB_MODEL_COMPILE_MIB`
    /// and `PAIRLAB_MODEL_COMPILE_SECONDS` where set (a value that is not a positive whole
    /// number is an error naming the variable).
    pub fn from_env() -> Result<Limits, SimError> {
        let mut l = Limits::default();
        let var = |name: &str| -> Result<Option<u64>, SimError> {
            match std::env::var(name) {
                Err(_) => Ok(None),
                Ok(v) => v
                    .trim()
                    .parse::<u64>()
                    .ok()
                    .filter(|n| *n > 0)
                    .map(Some)
                    .ok_or_else(|| {
                        SimError::BadModelOptions(format!(
                            "{name}={v:?}: not a positive whole number"
                        ))
                    }),
            }
        };
        if let Some(mib) = var("PAIRLAB_MODEL_COMPILE_MIB")? {
            l.compile_memory = mib.saturating_mul(1 << 20);
        }
        if let Some(s) = var("PAIRLAB_MODEL_COMPILE_SECONDS")? {
            l.compile_seconds = s;
        }
        Ok(l)
    }
}

/// Which files a document may reference.
#[derive(Clone, Copy, Debug)]
pub enum Files<'a> {
    /// None: the document is all there is (an upload).
    None,
    /// Regular files under this directory (the model file's own), by relative paths.
    Under(&'a Path),
}

/// Elements that pull in code or files by a name rather than an attribute, refused in
/// uploads: plugins are not loaded for uploaded models.
const PLUGIN_ELEMENTS: &[&str] = &["extension", "plugin", "instance"];
/// How deep `<include>`s may nest (command-line models).
const MAX_INCLUDE_DEPTH: usize = 16;
/// How deep elements may nest (MuJoCo's XML reader stops at 500 too).
pub const MAX_NESTING: usize = 500;

fn refused(msg: String) -> SimError {
    SimError::ModelRefused(msg)
}

/// Checks `xml` (the document, `origin` naming it in errors) against `files` and `limits`.
pub fn check(
    xml: &str,
    origin: &str,
    files: Files<'_>,
    limits: &Limits,
) -> Result<Sizes, SimError> {
    if xml.len() as u64 > limits.document_bytes {
        return Err(refused(format!(
            "{origin} is {} bytes; the limit is {} bytes",
            xml.len(),
            limits.document_bytes
        )));
    }
    let mut walk = Walk {
        files,
        limits,
        est: Sizes::default(),
        dirs: Vec::new(),
    };
    walk.document(xml, origin, 1.0, 0)?;
    walk.finish()?;
    Ok(walk.est)
}

struct Walk<'a> {
    files: Files<'a>,
    limits: &'a Limits,
    /// What the document would build, as far as the text tells.
    est: Sizes,
    /// `<compiler meshdir|texturedir|assetdir>` values seen (checked relative paths).
    dirs: Vec<PathBuf>,
}

/// Where a node is, for messages: `origin line L`.
fn at(doc: &roxmltree::Document<'_>, node: roxmltree::Node<'_, '_>, origin: &str) -> String {
    let p = doc.text_pos_at(node.range().start);
    format!("{origin} line {}", p.row)
}

/// The numbers of a space-separated attribute; `None` when one is not a number.
fn numbers(v: &str) -> Option<Vec<f64>> {
    v.split_whitespace()
        .map(|t| t.parse::<f64>().ok().filter(|x| x.is_finite()))
        .collect()
}

/// Bytes of a MuJoCo memory size: a whole number with an optional K, M, G, T, P or E suffix.
fn memory_bytes(v: &str) -> Option<f64> {
    let v = v.trim();
    let (digits, scale) = match v.char_indices().last() {
        Some((i, c)) if c.is_ascii_alphabetic() => {
            let pow = "KMGTPE".find(c.to_ascii_uppercase())? as i32 + 1;
            (&v[..i], 1024f64.powi(pow))
        }
        _ => (v, 1.0),
    };
    let n: f64 = digits.trim().parse().ok()?;
    (n.is_finite() && n >= 0.0).then_some(n * scale)
}

impl Walk<'_> {
    fn document(
        &mut self,
        xml: &str,
        origin: &str,
        mult: f64,
        depth: usize,
    ) -> Result<(), SimError> {
        let doc = roxmltree::Document::parse_with_options(
            xml,
            roxmltree::ParsingOptions {
                allow_dtd: false,
                ..Default::default()
            },
        )
        .map_err(|e| refused(format!("{origin} is not a well-formed XML document: {e}")))?;
        self.node(&doc, doc.root_element(), origin, mult, depth, 0)
    }

    fn node(
        &mut self,
        doc: &roxmltree::Document<'_>,
        node: roxmltree::Node<'_, '_>,
        origin: &str,
        mut mult: f64,
        depth: usize,
        level: usize,
    ) -> Result<(), SimError> {
        let tag = node.tag_name().name();
        if level >= MAX_NESTING {
            return Err(refused(format!(
                "<{tag}> ({}): elements nest deeper than {MAX_NESTING}",
                at(doc, node, origin)
            )));
        }
        let lower = tag.to_ascii_lowercase();
        let here = || at(doc, node, origin);
        let attr = |name: &str| {
            node.attributes()
                .find(|a| a.name() == name)
                .map(|a| a.value())
        };
        let counts = |name: &str| -> Result<f64, SimError> {
            match attr(name) {
                None => Ok(1.0),
                Some(v) => numbers(v)
                    .filter(|n| !n.is_empty() && n.iter().all(|x| *x >= 0.0))
                    .map(|n| n.iter().map(|x| x.ceil()).product())
                    .ok_or_else(|| {
                        refused(format!(
                            "<{tag} {name}={v:?}> ({}): not whole numbers",
                            here()
                        ))
                    }),
            }
        };
        if matches!(self.files, Files::None) && PLUGIN_ELEMENTS.contains(&lower.as_str()) {
            return Err(refused(format!(
                "<{tag}> ({}): plugins are not available to uploaded models",
                here()
            )));
        }
        // File references: every attribute named file* (mesh, hfield, texture and its six
        // faces, skin, model, flexcomp, include), and the compiler's directories.
        for a in node.attributes() {
            let name = a.name().to_ascii_lowercase();
            let is_dir = lower == "compiler"
                && matches!(name.as_str(), "meshdir" | "texturedir" | "assetdir");
            if !(name.starts_with("file") || is_dir) {
                continue;
            }
            // A directory with no file to find in it reads nothing: an upload may keep its
            // compiler's directories, as no file attribute can use them.
            if is_dir && matches!(self.files, Files::None) {
                continue;
            }
            let Files::Under(root) = self.files else {
                return Err(refused(format!(
                    "<{tag} {}=…> ({}): an uploaded model must be self-contained, and this \
                     references a file; uploads may reference no files (no <include>, no \
                     file attribute): register a model with files by \
                     `pairlab models add`, which compiles them in",
                    a.name(),
                    here()
                )));
            };
            let rel = relative(a.value()).ok_or_else(|| {
                refused(format!(
                    "<{tag} {}={:?}> ({}): files must be named by a relative path inside the \
                     model's directory {} (no absolute path, no '..')",
                    a.name(),
                    a.value(),
                    here(),
                    root.display()
                ))
            })?;
            if is_dir {
                self.dirs.push(rel);
            } else if lower == "include" {
                if depth >= MAX_INCLUDE_DEPTH {
                    return Err(refused(format!(
                        "<include> ({}): includes nest deeper than {MAX_INCLUDE_DEPTH}",
                        here()
                    )));
                }
                let path = inside(root, &root.join(&rel))?;
                let text = read_limited(&path, self.limits.document_bytes)?;
                let name = path.display().to_string();
                self.document(&text, &name, mult, depth + 1)?;
            } else {
                for dir in std::iter::once(PathBuf::new()).chain(self.dirs.clone()) {
                    let p = root.join(&dir).join(&rel);
                    if p.exists() {
                        inside(root, &p)?;
                    }
                }
            }
        }
        match lower.as_str() {
            "replicate" => mult *= counts("count")?,
            "body" => self.est.bodies += mult,
            "geom" => self.est.geoms += mult,
            "composite" => {
                let n = counts("count")?;
                self.est.bodies += mult * n;
                self.est.geoms += mult * n;
            }
            "flexcomp" => {
                // Its bodies (one per vertex with dof="full") are checked once compiled.
                self.est.flex_vertices += mult * counts("count")?;
            }
            "hfield" => {
                let (r, c) = (counts("nrow")?, counts("ncol")?);
                self.est.hfield_cells += mult * r * c;
            }
            "texture" => {
                let (w, h) = (counts("width")?, counts("height")?);
                let faces = match attr("type") {
                    Some("cube" | "skybox") => 6.0,
                    _ => 1.0,
                };
                self.est.texture_pixels += mult * w * h * faces;
            }
            "mesh" => {
                if let Some(v) = attr("vertex") {
                    self.est.mesh_vertices += mult * (v.split_whitespace().count() / 3) as f64;
                }
            }
            "key" => self.est.keys += mult,
            "size" => {
                if attr("nkey").is_some() {
                    self.est.keys = self.est.keys.max(counts("nkey")?);
                }
                if let Some(v) = attr("memory") {
                    let b = memory_bytes(v).ok_or_else(|| {
                        refused(format!(
                            "<size memory={v:?}> ({}): not a memory size",
                            here()
                        ))
                    })?;
                    self.est.arena_bytes = self.est.arena_bytes.max(b);
                }
            }
            _ => {}
        }
        self.finish()?;
        for child in node.children().filter(|c| c.is_element()) {
            self.node(doc, child, origin, mult, depth, level + 1)?;
        }
        Ok(())
    }

    /// Refuses an estimate over a limit, naming it.
    fn finish(&self) -> Result<(), SimError> {
        match self.est.over(&self.limits.sizes) {
            Some((what, got, limit)) => Err(refused(format!(
                "the model would have {} {what}; the limit is {}",
                fmt_count(got),
                fmt_count(limit)
            ))),
            None => Ok(()),
        }
    }
}

/// A count for a message: whole, or in scientific notation when huge.
pub fn fmt_count(x: f64) -> String {
    if x < 1e15 {
        format!("{}", x as u64)
    } else {
        format!("{x:.3e}")
    }
}

/// `v` as a relative path with no `..`, no root and no prefix; `None` otherwise.
fn relative(v: &str) -> Option<PathBuf> {
    let p = Path::new(v);
    let ok = !v.is_empty()
        && !v.contains('\0')
        && p.components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    ok.then(|| p.to_path_buf())
}

/// `p`, which must be a regular file whose real path lies under `root`'s.
fn inside(root: &Path, p: &Path) -> Result<PathBuf, SimError> {
    let file = |reason: String| SimError::ModelFile {
        path: p.display().to_string(),
        reason,
    };
    let real_root = root
        .canonicalize()
        .map_err(|e| file(format!("the model's directory: {e}")))?;
    let real = p.canonicalize().map_err(|e| file(e.to_string()))?;
    if !real.starts_with(&real_root) {
        return Err(refused(format!(
            "{} leads outside the model's directory {} (to {}): files must lie under it",
            p.display(),
            root.display(),
            real.display()
        )));
    }
    regular(&real)?;
    Ok(real)
}

/// Refuses what is not a regular file (a FIFO or device would block or never end).
pub fn regular(p: &Path) -> Result<(), SimError> {
    let meta = std::fs::metadata(p).map_err(|e| SimError::ModelFile {
        path: p.display().to_string(),
        reason: e.to_string(),
    })?;
    if !meta.is_file() {
        return Err(refused(format!(
            "{} is not a regular file (a directory, FIFO or device): model files must be",
            p.display()
        )));
    }
    Ok(())
}

/// The text of regular file `p`, refused over `limit` bytes (read no further than that).
pub fn read_limited(p: &Path, limit: u64) -> Result<String, SimError> {
    use std::io::Read;
    regular(p)?;
    let io = |e: std::io::Error| SimError::ModelFile {
        path: p.display().to_string(),
        reason: e.to_string(),
    };
    let mut buf = Vec::new();
    std::fs::File::open(p)
        .map_err(io)?
        .take(limit + 1)
        .read_to_end(&mut buf)
        .map_err(io)?;
    if buf.len() as u64 > limit {
        return Err(refused(format!(
            "{} is over {limit} bytes, the limit of a model file",
            p.display()
        )));
    }
    String::from_utf8(buf).map_err(|_| SimError::ModelFile {
        path: p.display().to_string(),
        reason: "not UTF-8 text".into(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn upload(xml: &str) -> Result<Sizes, SimError> {
        check(xml, "the upload", Files::None, &Limits::default())
    }

    const ARM: &str = r#"<mujoco><worldbody><body><joint/><geom size="0.1"/></body></worldbody>
      <actuator><motor joint="j"/></actuator></mujoco>"#;

    #[test]
    fn an_upload_may_reference_no_file_and_the_refusal_does_not_depend_on_the_path() {
        let e = upload(ARM).unwrap();
        assert_eq!((e.bodies, e.geoms), (1.0, 1.0));
        // Directories alone read nothing.
        upload(r#"<mujoco><compiler meshdir="/etc" assetdir="/"/></mujoco>"#).unwrap();
        let mut messages = Vec::new();
        for (xml, want) in [
            (
                r#"<mujoco><include file="/etc/passwd"/></mujoco>"#,
                "<include file",
            ),
            (
                r#"<mujoco><include file="/nope.xml"/></mujoco>"#,
                "<include file",
            ),
            (
                r#"<mujoco><compiler assetdir="/"/><asset><texture name="t" type="2d" file="etc/hostname"/></asset></mujoco>"#,
                "<texture file",
            ),
            (
                r#"<mujoco><asset><mesh name="m" file="../../../etc/hostname"/></asset></mujoco>"#,
                "<mesh file",
            ),
            (
                r#"<mujoco><asset><texture name="t" type="cube" fileup="/etc/hostname"/></asset></mujoco>"#,
                "fileup",
            ),
            (
                r#"<mujoco><asset><hfield name="h" file="/dev/zero"/></asset></mujoco>"#,
                "<hfield file",
            ),
            (
                r#"<mujoco xmlns:x="urn:x"><x:include file="a.xml"/></mujoco>"#,
                "file",
            ),
            (
                r#"<mujoco><extension><plugin plugin="mujoco.sdf"/></extension></mujoco>"#,
                "plugins",
            ),
        ] {
            let m = upload(xml).unwrap_err().to_string();
            assert!(m.contains(want), "{xml}: {m}");
            messages.push(m);
        }
        // The same answer whether the file exists or not: no oracle.
        assert_eq!(messages[0], messages[1]);
        // A DTD (entities that could hide an include from one parser) is refused.
        let m = upload(r#"<!DOCTYPE m [<!ENTITY x "y">]><mujoco/>"#)
            .unwrap_err()
            .to_string();
        assert!(m.contains("well-formed"), "{m}");
    }

    #[test]
    fn sizes_are_estimated_before_compiling_and_the_limit_is_named() {
        for (xml, want) in [
            (
                r#"<mujoco><worldbody><replicate count="1000" offset="1 0 0"><replicate count="1000" offset="0 1 0"><body><geom size="1"/></body></replicate></replicate></worldbody></mujoco>"#,
                "1000000 bodies; the limit is 10000",
            ),
            (
                r#"<mujoco><asset><hfield name="h" nrow="20000" ncol="20000" size="1 1 1 1"/></asset></mujoco>"#,
                "400000000 height-field cells",
            ),
            (
                r#"<mujoco><worldbody><flexcomp name="f" type="grid" count="1000 1000 1" spacing="1 1 1"/></worldbody></mujoco>"#,
                "flex vertices",
            ),
            (
                r#"<mujoco><asset><texture name="t" builtin="checker" width="100000" height="100000"/></asset></mujoco>"#,
                "texture pixels",
            ),
            (r#"<mujoco><size memory="100G"/></mujoco>"#, "arena bytes"),
            (r#"<mujoco><size nkey="100000000"/></mujoco>"#, "keyframes"),
            (
                r#"<mujoco><worldbody><replicate count="1e9"><body/></replicate></worldbody></mujoco>"#,
                "bodies",
            ),
            (
                r#"<mujoco><worldbody><replicate count="0x10"><body/></replicate></worldbody></mujoco>"#,
                "not whole numbers",
            ),
        ] {
            let m = upload(xml).unwrap_err().to_string();
            assert!(m.contains(want), "{xml}: {m}");
        }
        let deep = format!(
            "<mujoco>{}{}</mujoco>",
            "<body>".repeat(600),
            "</body>".repeat(600)
        );
        assert!(
            upload(&deep)
                .unwrap_err()
                .to_string()
                .contains("nest deeper than 500")
        );
        let big = "x".repeat((16 << 20) + 1);
        assert!(upload(&big).unwrap_err().to_string().contains("limit"));
        // Within the limits: counted, not refused.
        let e = upload(
            r#"<mujoco><worldbody><replicate count="10"><body><geom size="1"/><geom size="1"/></body></replicate></worldbody></mujoco>"#,
        )
        .unwrap();
        assert_eq!((e.bodies, e.geoms), (10.0, 20.0));
        assert_eq!(memory_bytes("1M"), Some(1048576.0));
        assert_eq!(memory_bytes("12"), Some(12.0));
        assert_eq!(memory_bytes("1Q"), None);
    }

    #[test]
    fn a_command_line_model_reads_only_regular_files_under_its_directory() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("robot");
        std::fs::create_dir_all(root.join("meshes")).unwrap();
        std::fs::write(
            root.join("part.xml"),
            "<mujocoinclude><worldbody><body/></worldbody></mujocoinclude>",
        )
        .unwrap();
        std::fs::write(root.join("meshes/a.stl"), b"solid").unwrap();
        std::fs::write(d.path().join("outside.xml"), "<mujoco/>").unwrap();
        std::os::unix::fs::symlink(d.path().join("outside.xml"), root.join("link.xml")).unwrap();
        let fifo = root.join("fifo.xml");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let cli = |xml: &str| check(xml, "model.xml", Files::Under(&root), &Limits::default());
        let e = cli(r#"<mujoco><compiler meshdir="meshes"/><include file="part.xml"/><asset><mesh file="a.stl"/></asset></mujoco>"#)
            .unwrap();
        assert_eq!(e.bodies, 1.0, "the included body is counted");
        for (xml, want) in [
            (
                r#"<mujoco><include file="../outside.xml"/></mujoco>"#,
                "relative path",
            ),
            (
                r#"<mujoco><include file="/etc/hostname"/></mujoco>"#,
                "relative path",
            ),
            (
                r#"<mujoco><include file="link.xml"/></mujoco>"#,
                "outside the model's directory",
            ),
            (
                r#"<mujoco><include file="fifo.xml"/></mujoco>"#,
                "not a regular file",
            ),
            (
                r#"<mujoco><include file="meshes"/></mujoco>"#,
                "not a regular file",
            ),
            (
                r#"<mujoco><compiler assetdir="/"/></mujoco>"#,
                "relative path",
            ),
        ] {
            let m = cli(xml).unwrap_err().to_string();
            assert!(m.contains(want), "{xml}: {m}");
        }
        // An include that includes itself stops at the depth limit.
        std::fs::write(
            root.join("loop.xml"),
            r#"<mujocoinclude><include file="loop.xml"/></mujocoinclude>"#,
        )
        .unwrap();
        let m = cli(r#"<mujoco><include file="loop.xml"/></mujoco>"#)
            .unwrap_err()
            .to_string();
        assert!(m.contains("nest deeper"), "{m}");
    }
}
