//! The data dir's content-addressed files: `objects/<first 2 hex>/<sha256>.<ext>`. A file is
//! written to `tmp/`, synced, then renamed into place, so a path that exists is always whole;
//! the same content is stored once.

use std::io::Write;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use crate::data::trajectory::Trajectory;

#[derive(Debug, thiserror::Error)]
pub enum ObjectError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("not an object id: {0:?}")]
    BadId(String),
    #[error("not an object kind: {0:?}")]
    BadKind(String),
    #[error(transparent)]
    Trajectory(#[from] crate::data::trajectory::TrajectoryError),
    #[error("cannot store the trajectory as Parquet: {0}")]
    Encode(String),
}

/// Kinds of object files (the extension).
pub const KINDS: [&str; 4] = ["json", "mp4", "parquet", "png"];

#[derive(Clone, Debug)]
pub struct Objects {
    root: PathBuf,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ObjectError + '_ {
    move |source| ObjectError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl Objects {
    /// Uses (and creates) `root/objects` and `root/tmp`.
    pub fn open(root: &Path) -> Result<Objects, ObjectError> {
        for d in ["objects", "tmp"] {
            let p = root.join(d);
            std::fs::create_dir_all(&p).map_err(io(&p))?;
        }
        Ok(Objects {
            root: root.to_path_buf(),
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The path of object `id` of `kind`; refuses anything but a 64-hex id and a known kind, so
    /// no request can name a file outside the store.
    pub fn path(&self, id: &str, kind: &str) -> Result<PathBuf, ObjectError> {
        if id.len() != 64
            || !id
                .bytes()
                .all(|b| b.is_ascii_hexdigit() && !b.is_ascii_uppercase())
        {
            return Err(ObjectError::BadId(id.to_string()));
        }
        if !KINDS.contains(&kind) {
            return Err(ObjectError::BadKind(kind.to_string()));
        }
        Ok(self
            .root
            .join("objects")
            .join(&id[..2])
            .join(format!("{id}.{kind}")))
    }

    /// Stores `bytes`; returns their id (SHA-256, hex).
    pub fn put(&self, bytes: &[u8], kind: &str) -> Result<String, ObjectError> {
        let id = hex::encode(Sha256::digest(bytes));
        let dest = self.path(&id, kind)?;
        if dest.exists() {
            return Ok(id);
        }
        let tmp_dir = self.root.join("tmp");
        let mut tmp = tempfile::NamedTempFile::new_in(&tmp_dir).map_err(io(&tmp_dir))?;
        tmp.write_all(bytes).map_err(io(tmp.path()))?;
        tmp.as_file().sync_data().map_err(io(&dest))?;
        self.place(tmp, &dest)?;
        Ok(id)
    }

    /// Stores the file at `src` (e.g. a rendered video), by content; `src` is left in place.
    pub fn put_file(&self, src: &Path, kind: &str) -> Result<String, ObjectError> {
        let bytes = std::fs::read(src).map_err(io(src))?;
        self.put(&bytes, kind)
    }

    fn place(&self, tmp: tempfile::NamedTempFile, dest: &Path) -> Result<(), ObjectError> {
        let dir = dest.parent().expect("object paths have a parent");
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        tmp.persist(dest).map_err(|e| ObjectError::Io {
            path: dest.to_path_buf(),
            source: e.error,
        })?;
        // The rename is durable once the directory is synced.
        std::fs::File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(io(dir))
    }

    pub fn read(&self, id: &str, kind: &str) -> Result<Vec<u8>, ObjectError> {
        let p = self.path(id, kind)?;
        std::fs::read(&p).map_err(io(&p))
    }

    /// Stores a trajectory in the store's format (a one-row Parquet file); returns its id.
    pub fn put_trajectory(&self, t: &Trajectory) -> Result<String, ObjectError> {
        let bytes = crate::data::columnar::encode(t).map_err(ObjectError::Encode)?;
        self.put(&bytes, "parquet")
    }

    /// Where trajectory `id` is: its Parquet object, or the JSON object of a data dir written
    /// before the store was Parquet (`pairlab migrate` converts those).
    pub fn trajectory_path(&self, id: &str) -> Result<PathBuf, ObjectError> {
        let p = self.path(id, "parquet")?;
        if p.exists() {
            return Ok(p);
        }
        let json = self.path(id, "json")?;
        Ok(if json.exists() { json } else { p })
    }

    /// Trajectory `id`, read and checked.
    pub fn read_trajectory(&self, id: &str) -> Result<Trajectory, ObjectError> {
        let p = self.trajectory_path(id)?;
        let bytes = std::fs::read(&p).map_err(io(&p))?;
        Ok(crate::data::trajectory::decode_object(&bytes, &p)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stores_by_content_and_refuses_paths_outside() {
        let dir = tempfile::tempdir().unwrap();
        let o = Objects::open(dir.path()).unwrap();
        let a = o.put(b"hello", "json").unwrap();
        assert_eq!(a, o.put(b"hello", "json").unwrap());
        assert_eq!(o.read(&a, "json").unwrap(), b"hello");
        assert!(matches!(
            o.path("../../etc/passwd", "json"),
            Err(ObjectError::BadId(_))
        ));
        assert!(matches!(
            o.path(&a.to_uppercase(), "json"),
            Err(ObjectError::BadId(_))
        ));
        assert!(matches!(o.path(&a, "sh"), Err(ObjectError::BadKind(_))));
        assert!(
            std::fs::read_dir(dir.path().join("tmp"))
                .unwrap()
                .next()
                .is_none()
        );
    }
}
