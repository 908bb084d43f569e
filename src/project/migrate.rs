//! `pairlab migrate`: brings a data dir written before the store was Parquet up to date. Each
//! JSON trajectory object is converted (bit for bit, see `data::columnar`) and stored as a
//! Parquet object, the catalog's rows are pointed at it in one transaction per chunk, and only
//! then is the JSON object removed: a run stopped anywhere leaves every row naming an object
//! that exists, and running it again finishes the job.

use serde::Serialize;

use crate::data::objects::{ObjectError, Objects};
use crate::store::{Store, StoreError, catalog};

#[derive(Debug, thiserror::Error)]
pub enum MigrateError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("trajectory object {id}")]
    Object {
        id: String,
        #[source]
        source: ObjectError,
    },
    #[error("the conversion worker stopped: {0}")]
    Worker(String),
}

/// What a migration did.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Migrated {
    /// JSON objects converted to Parquet.
    pub converted: usize,
    /// Objects already Parquet.
    pub already: usize,
    /// Catalog rows repointed.
    pub rows: u64,
    pub json_bytes: u64,
    pub parquet_bytes: u64,
}

/// Objects converted per catalog transaction.
const CHUNK: usize = 64;

/// Converts every JSON trajectory object the catalog names; `progress` sees (done, all).
pub async fn trajectories_to_parquet(
    store: &Store,
    objects: &Objects,
    progress: impl Fn(usize, usize),
) -> Result<Migrated, MigrateError> {
    let ids = catalog::trajectory_objects(&store.read).await?;
    let mut m = Migrated::default();
    if objects.is_remote() {
        // A bucket only ever receives Parquet trajectories.
        m.already = ids.len();
        return Ok(m);
    }
    let todo: Vec<String> = ids
        .into_iter()
        .filter(|id| {
            let parquet = objects.path(id, "parquet").is_ok_and(|p| p.exists());
            if parquet {
                m.already += 1;
            }
            !parquet
        })
        .collect();
    let all = todo.len();
    for chunk in todo.chunks(CHUNK) {
        let o = objects.clone();
        let chunk = chunk.to_vec();
        // Parsing and encoding are CPU work: off the async runtime.
        let done = tokio::task::spawn_blocking(move || {
            chunk
                .into_iter()
                .map(|id| {
                    let err = |source| MigrateError::Object {
                        id: id.clone(),
                        source,
                    };
                    let json = o.path(&id, "json").map_err(err)?;
                    let size = std::fs::metadata(&json).map(|m| m.len()).unwrap_or(0);
                    let t = o.read_trajectory(&id).map_err(err)?;
                    let new = o.put_trajectory(&t).map_err(err)?;
                    let new_size = o
                        .path(&new, "parquet")
                        .ok()
                        .and_then(|p| std::fs::metadata(p).ok())
                        .map_or(0, |m| m.len());
                    Ok((id, new, size, new_size))
                })
                .collect::<Result<Vec<_>, MigrateError>>()
        })
        .await
        .map_err(|e| MigrateError::Worker(e.to_string()))??;
        let pairs: Vec<(String, String)> = done
            .iter()
            .map(|(a, b, _, _)| (a.clone(), b.clone()))
            .collect();
        m.rows += catalog::replace_objects(&store.write, &pairs).await?;
        for (old, _, size, new_size) in &done {
            m.converted += 1;
            m.json_bytes += size;
            m.parquet_bytes += new_size;
            if let Ok(p) = objects.path(old, "json") {
                let _ = std::fs::remove_file(p);
            }
        }
        progress(m.converted, all);
    }
    Ok(m)
}

/// How many of the catalog's trajectory objects are still JSON (the server warns when any are).
pub async fn json_objects_left(store: &Store, objects: &Objects) -> Result<usize, StoreError> {
    if objects.is_remote() {
        // A bucket only ever receives Parquet trajectories (and asking it per object at every
        // start would be one request per trajectory).
        return Ok(0);
    }
    let ids = catalog::trajectory_objects(&store.read).await?;
    Ok(ids
        .iter()
        .filter(|id| !objects.path(id, "parquet").is_ok_and(|p| p.exists()))
        .count())
}
