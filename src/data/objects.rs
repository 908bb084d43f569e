//! The content-addressed objects (trajectories, videos, posters): `objects/<first 2 hex>/<sha256>.<ext>`,
//! in the data dir (the default, `--objects file://DIR` for another folder) or in an
//! S3-compatible bucket (`--objects s3://bucket/prefix`, through the `object_store` crate).
//!
//! On local disk a file is written to `tmp/`, synced, then renamed into place, so a path that
//! exists is always whole; the same content is stored once. In a bucket a write is one PUT (a
//! whole object or none) made only if the object is absent; a read is checked against its id
//! (the SHA-256 of its bytes) before it is used, and kept in the data dir's `cache/objects/`,
//! so the code that reads files (DPO's preference loader, the media server's Range answers)
//! reads a whole, verified local copy. Objects never change, so the cache is never stale.
//!
//! Checkpoints, job folders, runs and uploads stay in the data dir (not yet in the store).

use std::future::Future;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use object_store::{ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload};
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
    #[error("object store {url}, {key}: {source}")]
    Remote {
        url: String,
        key: String,
        source: Box<object_store::Error>,
    },
    #[error(
        "object store {url}, {key}: the object's bytes hash to {got}, not its name: refusing a corrupt object"
    )]
    Corrupt {
        url: String,
        key: String,
        got: String,
    },
    #[error("{0}")]
    BadUrl(String),
}

/// Kinds of object files (the extension).
pub const KINDS: [&str; 5] = ["json", "mp4", "parquet", "png", "safetensors"];

/// Where the objects are, parsed from `--objects` (`PAIRLAB_OBJECTS`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ObjectsUrl {
    /// `file://DIR` (or a plain path): `DIR/objects/…`. Absent: the data dir itself.
    Dir(PathBuf),
    /// `s3://bucket/prefix`: endpoint, region and credentials from the `AWS_*` variables
    /// (`AWS_ENDPOINT_URL`, `AWS_REGION`, `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, …).
    S3 { bucket: String, prefix: String },
}

impl std::str::FromStr for ObjectsUrl {
    type Err = ObjectError;
    fn from_str(s: &str) -> Result<ObjectsUrl, ObjectError> {
        let bad = |why: &str| {
            ObjectError::BadUrl(format!(
                "--objects {s:?}: {why} (expected file://DIR or s3://bucket/prefix)"
            ))
        };
        if let Some(rest) = s.strip_prefix("s3://") {
            let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
            let valid_bucket = (3..=63).contains(&bucket.len())
                && bucket.bytes().all(|b| {
                    b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'.'
                });
            if !valid_bucket {
                return Err(bad("not an S3 bucket name (3 to 63 of a-z, 0-9, '-', '.')"));
            }
            let prefix = prefix.trim_matches('/');
            if prefix.split('/').any(|p| p == "." || p == "..")
                || prefix.contains("//")
                || prefix.bytes().any(|b| b.is_ascii_control())
            {
                return Err(bad("the prefix has an empty, '.' or '..' part"));
            }
            return Ok(ObjectsUrl::S3 {
                bucket: bucket.to_string(),
                prefix: prefix.to_string(),
            });
        }
        if let Some(dir) = s.strip_prefix("file://") {
            if dir.is_empty() {
                return Err(bad("no folder"));
            }
            return Ok(ObjectsUrl::Dir(PathBuf::from(dir)));
        }
        if s.contains("://") {
            return Err(bad("unknown scheme"));
        }
        if s.is_empty() {
            return Err(bad("empty"));
        }
        Ok(ObjectsUrl::Dir(PathBuf::from(s)))
    }
}

impl std::fmt::Display for ObjectsUrl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ObjectsUrl::Dir(d) => write!(f, "file://{}", d.display()),
            ObjectsUrl::S3 { bucket, prefix } if prefix.is_empty() => write!(f, "s3://{bucket}"),
            ObjectsUrl::S3 { bucket, prefix } => write!(f, "s3://{bucket}/{prefix}"),
        }
    }
}

#[derive(Clone, Debug)]
enum Backend {
    Dir(PathBuf),
    S3(Arc<Bucket>),
}

struct Bucket {
    store: Arc<dyn ObjectStore>,
    /// `prefix/` or empty.
    prefix: String,
    url: String,
}

impl std::fmt::Debug for Bucket {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.url)
    }
}

/// The runtime every bucket request runs on, whoever asks (a job's thread, an async handler):
/// made once and never dropped, so no caller's runtime is blocked on or torn down under it.
fn runtime() -> &'static tokio::runtime::Runtime {
    static RT: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    RT.get_or_init(|| {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("pairlab-objects")
            .enable_all()
            .build()
            .expect("the object store's runtime")
    })
}

/// Runs `f` on [`runtime`] and waits for it from a plain thread (never panics for being called
/// inside another runtime; async callers go through [`Objects::fetch`]).
fn block<F>(f: F) -> F::Output
where
    F: Future + Send + 'static,
    F::Output: Send + 'static,
{
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    runtime().spawn(async move {
        let _ = tx.send(f.await);
    });
    rx.recv().expect("the object store's runtime stopped")
}

#[derive(Clone, Debug)]
pub struct Objects {
    /// The data dir: `tmp/`, the bucket's `cache/`, jobs, runs, uploads.
    root: PathBuf,
    backend: Backend,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ObjectError + '_ {
    move |source| ObjectError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Checks an object's name: a 64-hex id (lowercase) and a known kind, so no request can name
/// anything outside the store.
fn check(id: &str, kind: &str) -> Result<(), ObjectError> {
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
    Ok(())
}

fn rel(id: &str, kind: &str) -> String {
    format!("objects/{}/{id}.{kind}", &id[..2])
}

impl Objects {
    /// Uses (and creates) `root/objects` and `root/tmp`.
    pub fn open(root: &Path) -> Result<Objects, ObjectError> {
        Objects::open_url(root, None)
    }

    /// The objects at `url` (absent: the data dir `root` itself), with `root` as the local
    /// working folder. A bucket is reached once here (a listing of one key), so a wrong
    /// endpoint, bucket or credential fails at start-up with the store's own answer.
    pub fn open_url(root: &Path, url: Option<&ObjectsUrl>) -> Result<Objects, ObjectError> {
        let tmp = root.join("tmp");
        std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        let backend = match url {
            None => Backend::Dir(root.to_path_buf()),
            Some(ObjectsUrl::Dir(d)) => Backend::Dir(d.clone()),
            Some(u @ ObjectsUrl::S3 { bucket, prefix }) => Backend::S3(Arc::new(Bucket::open(
                bucket,
                prefix,
                u.to_string(),
                &S3Settings::from_env(),
            )?)),
        };
        if let Backend::Dir(d) = &backend {
            for p in [d.join("objects"), d.join("tmp")] {
                std::fs::create_dir_all(&p).map_err(io(&p))?;
            }
        }
        Ok(Objects {
            root: root.to_path_buf(),
            backend,
        })
    }

    /// The data dir (local working files: `tmp/`, jobs, runs, caches, uploads).
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The `--objects` value another process needs to open the same objects (a job's child
    /// process); `None` for the data dir itself.
    pub fn url(&self) -> Option<String> {
        match &self.backend {
            Backend::Dir(d) if d == &self.root => None,
            Backend::Dir(d) => Some(ObjectsUrl::Dir(d.clone()).to_string()),
            Backend::S3(b) => Some(b.url.clone()),
        }
    }

    /// Whether the objects live in a bucket (shared by every host), not on this disk.
    pub fn is_remote(&self) -> bool {
        matches!(self.backend, Backend::S3(_))
    }

    /// The local path of object `id` of `kind`: the file itself on disk, or where the bucket's
    /// copy is cached (which [`Objects::local`] fills). Refuses anything but a 64-hex id and a
    /// known kind, so no request can name a file outside the store.
    pub fn path(&self, id: &str, kind: &str) -> Result<PathBuf, ObjectError> {
        check(id, kind)?;
        Ok(match &self.backend {
            Backend::Dir(d) => d.join(rel(id, kind)),
            Backend::S3(_) => self.root.join("cache").join(rel(id, kind)),
        })
    }

    /// The local file of object `id`: on disk, its path; in a bucket, a verified copy fetched
    /// into the cache the first time.
    pub fn local(&self, id: &str, kind: &str) -> Result<PathBuf, ObjectError> {
        let p = self.path(id, kind)?;
        let Backend::S3(_) = &self.backend else {
            return Ok(p);
        };
        if p.exists() {
            return Ok(p);
        }
        let bytes = self.read(id, kind)?;
        let dir = p.parent().expect("object paths have a parent");
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let tmp_dir = self.root.join("tmp");
        let mut tmp = tempfile::NamedTempFile::new_in(&tmp_dir).map_err(io(&tmp_dir))?;
        tmp.write_all(&bytes).map_err(io(tmp.path()))?;
        // A cache entry need not survive a power cut (the bucket has it), only be whole.
        tmp.persist(&p).map_err(|e| ObjectError::Io {
            path: p.clone(),
            source: e.error,
        })?;
        Ok(p)
    }

    /// [`Objects::local`] for async callers: a cached or on-disk path at once, a fetch on a
    /// blocking thread otherwise.
    pub async fn fetch(&self, id: &str, kind: &str) -> Result<PathBuf, ObjectError> {
        let p = self.path(id, kind)?;
        if !self.is_remote() || p.exists() {
            return Ok(p);
        }
        let (o, id, kind) = (self.clone(), id.to_string(), kind.to_string());
        tokio::task::spawn_blocking(move || o.local(&id, &kind))
            .await
            .map_err(|e| ObjectError::Io {
                path: p,
                source: std::io::Error::other(e),
            })?
    }

    /// Whether object `id` of `kind` is stored.
    pub fn exists(&self, id: &str, kind: &str) -> Result<bool, ObjectError> {
        let p = self.path(id, kind)?;
        match &self.backend {
            Backend::Dir(_) => Ok(p.exists()),
            Backend::S3(_) if p.exists() => Ok(true),
            Backend::S3(b) => {
                let (b, key) = (b.clone(), rel(id, kind));
                block(async move {
                    let loc = b.location(&key);
                    match b.store.head(&loc).await {
                        Ok(_) => Ok(true),
                        Err(object_store::Error::NotFound { .. }) => Ok(false),
                        Err(e) => Err(b.error(&key, e)),
                    }
                })
            }
        }
    }

    /// Stores `bytes`; returns their id (SHA-256, hex).
    pub fn put(&self, bytes: &[u8], kind: &str) -> Result<String, ObjectError> {
        let id = hex::encode(Sha256::digest(bytes));
        let dest = self.path(&id, kind)?;
        match &self.backend {
            Backend::Dir(d) => {
                if dest.exists() {
                    return Ok(id);
                }
                let tmp_dir = d.join("tmp");
                let mut tmp = tempfile::NamedTempFile::new_in(&tmp_dir).map_err(io(&tmp_dir))?;
                tmp.write_all(bytes).map_err(io(tmp.path()))?;
                tmp.as_file().sync_data().map_err(io(&dest))?;
                place(tmp, &dest)?;
            }
            Backend::S3(b) => {
                let (b, key) = (b.clone(), rel(&id, kind));
                let payload = PutPayload::from(bytes::Bytes::copy_from_slice(bytes));
                block(async move { b.put_absent(&key, payload).await })?;
            }
        }
        Ok(id)
    }

    /// Stores the file at `src` (e.g. a rendered video), by content; `src` is left in place.
    pub fn put_file(&self, src: &Path, kind: &str) -> Result<String, ObjectError> {
        let bytes = std::fs::read(src).map_err(io(src))?;
        self.put(&bytes, kind)
    }

    /// Object `id`'s bytes (from a bucket: checked against the id).
    pub fn read(&self, id: &str, kind: &str) -> Result<Vec<u8>, ObjectError> {
        let p = self.path(id, kind)?;
        match &self.backend {
            Backend::Dir(_) => std::fs::read(&p).map_err(io(&p)),
            Backend::S3(_) if p.exists() => std::fs::read(&p).map_err(io(&p)),
            Backend::S3(b) => {
                let (b, key, id) = (b.clone(), rel(id, kind), id.to_string());
                block(async move {
                    let loc = b.location(&key);
                    let got = b.store.get(&loc).await.map_err(|e| b.error(&key, e))?;
                    let bytes = got.bytes().await.map_err(|e| b.error(&key, e))?;
                    let hash = hex::encode(Sha256::digest(&bytes));
                    if hash != id {
                        return Err(ObjectError::Corrupt {
                            url: b.url.clone(),
                            key,
                            got: hash,
                        });
                    }
                    Ok(bytes.to_vec())
                })
            }
        }
    }

    /// Stores a trajectory in the store's format (a one-row Parquet file); returns its id.
    pub fn put_trajectory(&self, t: &Trajectory) -> Result<String, ObjectError> {
        let bytes = crate::data::columnar::encode(t).map_err(ObjectError::Encode)?;
        self.put(&bytes, "parquet")
    }

    /// The local file of trajectory `id`: its Parquet object, or the JSON object of a data dir
    /// written before the store was Parquet (`pairlab migrate` converts those; a bucket only
    /// ever holds Parquet trajectories).
    pub fn trajectory_path(&self, id: &str) -> Result<PathBuf, ObjectError> {
        if self.is_remote() {
            return self.local(id, "parquet");
        }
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

/// How a bucket is reached; each setting left out is taken from the `AWS_*` variables by
/// `object_store` (and a region, which a custom endpoint rarely needs, defaults to us-east-1).
#[derive(Clone, Debug, Default)]
pub struct S3Settings {
    /// `AWS_ENDPOINT_URL`: an S3-compatible server (`http://` allows plain HTTP).
    pub endpoint: Option<String>,
    pub region: Option<String>,
    pub access_key_id: Option<String>,
    pub secret_access_key: Option<String>,
}

impl S3Settings {
    pub fn from_env() -> S3Settings {
        let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
        S3Settings {
            endpoint: var("AWS_ENDPOINT_URL").or_else(|| var("AWS_ENDPOINT")),
            region: var("AWS_REGION").or_else(|| var("AWS_DEFAULT_REGION")),
            access_key_id: var("AWS_ACCESS_KEY_ID"),
            secret_access_key: var("AWS_SECRET_ACCESS_KEY"),
        }
    }
}

impl Objects {
    /// The objects in `bucket` under `prefix`, reached with `settings` (not the environment),
    /// `root` the local working folder.
    pub fn open_s3(
        root: &Path,
        bucket: &str,
        prefix: &str,
        settings: &S3Settings,
    ) -> Result<Objects, ObjectError> {
        let url = ObjectsUrl::S3 {
            bucket: bucket.to_string(),
            prefix: prefix.trim_matches('/').to_string(),
        };
        let ObjectsUrl::S3 { bucket, prefix } = &url else {
            unreachable!()
        };
        let tmp = root.join("tmp");
        std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        Ok(Objects {
            root: root.to_path_buf(),
            backend: Backend::S3(Arc::new(Bucket::open(
                bucket,
                prefix,
                url.to_string(),
                settings,
            )?)),
        })
    }
}

impl Bucket {
    /// Builds the client and reaches the bucket once (a listing of at most one key under the
    /// prefix), so a wrong endpoint, bucket or credential fails here with the store's answer.
    fn open(
        bucket: &str,
        prefix: &str,
        url: String,
        settings: &S3Settings,
    ) -> Result<Bucket, ObjectError> {
        let mut b = object_store::aws::AmazonS3Builder::from_env().with_bucket_name(bucket);
        if let Some(e) = &settings.endpoint {
            b = b.with_endpoint(e);
            if e.starts_with("http://") {
                b = b.with_allow_http(true);
            }
        }
        b = b.with_region(settings.region.as_deref().unwrap_or("us-east-1"));
        if let Some(k) = &settings.access_key_id {
            b = b.with_access_key_id(k);
        }
        if let Some(k) = &settings.secret_access_key {
            b = b.with_secret_access_key(k);
        }
        let store = b.build().map_err(|e| ObjectError::Remote {
            url: url.clone(),
            key: String::new(),
            source: Box::new(e),
        })?;
        let store: Arc<dyn ObjectStore> = Arc::new(store);
        let prefix = if prefix.is_empty() {
            String::new()
        } else {
            format!("{prefix}/")
        };
        let (probe, p, u) = (
            store.clone(),
            object_store::path::Path::from(prefix.trim_end_matches('/')),
            url.clone(),
        );
        block(async move {
            use futures_util::StreamExt;
            match probe.list(Some(&p)).next().await {
                Some(Err(e)) => Err(ObjectError::Remote {
                    url: u,
                    key: p.to_string(),
                    source: Box::new(e),
                }),
                _ => Ok(()),
            }
        })?;
        Ok(Bucket { store, prefix, url })
    }

    fn location(&self, key: &str) -> object_store::path::Path {
        object_store::path::Path::from(format!("{}{key}", self.prefix))
    }

    fn error(&self, key: &str, e: object_store::Error) -> ObjectError {
        ObjectError::Remote {
            url: self.url.clone(),
            key: format!("{}{key}", self.prefix),
            source: Box::new(e),
        }
    }

    /// One PUT of the whole object, made only if it is absent (content addressing: an object
    /// already there has these bytes). A store without conditional writes gets a plain PUT
    /// after a HEAD found nothing: the same bytes either way.
    async fn put_absent(&self, key: &str, payload: PutPayload) -> Result<(), ObjectError> {
        let loc = self.location(key);
        match self.store.head(&loc).await {
            Ok(_) => return Ok(()),
            Err(object_store::Error::NotFound { .. }) => {}
            Err(e) => return Err(self.error(key, e)),
        }
        let opts = PutOptions {
            mode: PutMode::Create,
            ..Default::default()
        };
        match self.store.put_opts(&loc, payload.clone(), opts).await {
            Ok(_) => Ok(()),
            Err(object_store::Error::AlreadyExists { .. })
            | Err(object_store::Error::Precondition { .. }) => Ok(()),
            Err(object_store::Error::NotImplemented { .. }) => self
                .store
                .put(&loc, payload)
                .await
                .map(|_| ())
                .map_err(|e| self.error(key, e)),
            Err(e) => Err(self.error(key, e)),
        }
    }
}

fn place(tmp: tempfile::NamedTempFile, dest: &Path) -> Result<(), ObjectError> {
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
