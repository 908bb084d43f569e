//! Uploads of datasets and checkpoints (admin): checked like the files jobs make (a trajectory
//! file parses and every trajectory passes the entry check, [`Trajectory::admit`]; a checkpoint
//! loads as a policy) before they are moved into `<data>/uploads/` and recorded as artifacts.
//!
//! Memory stays bounded whatever is sent: a body is streamed to a temporary file in
//! `<data>/uploads/` (never held whole), a trajectory file is checked from disk one trajectory
//! at a time, and the upload bytes in flight across the server are capped
//! ([`UPLOAD_BYTES_IN_FLIGHT`]). Nothing half written: the temporary file is removed when the
//! check fails or the request ends early (a disconnect, the request timeout), and it is renamed
//! into place and recorded in one step that a cancelled request does not interrupt.
//!
//! [`Trajectory::admit`]: crate::data::trajectory::Trajectory::admit

use std::path::{Path, PathBuf};
use std::sync::{Arc, LazyLock, Mutex};
use std::time::Duration;

use axum::Json;
use axum::body::Body;
use axum::extract::{DefaultBodyLimit, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use base64::Engine;
use futures_util::StreamExt;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use tokio::io::AsyncWriteExt;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tower_http::limit::RequestBodyLimitLayer;
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::ApiAdmin;
use super::error::{ApiError, ErrorBody, Errors};
use super::query::Params;
use crate::store::jobs as db;

/// Uploads may be large (a demonstration set); everything else keeps the small limit.
pub const MAX_UPLOAD: usize = 512 << 20;

/// Upload bytes the server takes in at once, over every upload in progress: an upload reserves
/// its `Content-Length` (the largest upload, [`MAX_UPLOAD`], where it sends none) and a
/// checkpoint twice that (its base64 text and the decoded weights are held together while it
/// is checked). A trajectory upload holds one trajectory at a time in memory, so this bounds
/// what uploads make the server hold (and write to its disk) at once.
pub const UPLOAD_BYTES_IN_FLIGHT: usize = 1 << 30;

/// How long an upload waits for room under [`UPLOAD_BYTES_IN_FLIGHT`] (in the order uploads
/// came) before it is answered 503 with `Retry-After`.
pub const UPLOAD_WAIT: Duration = Duration::from_secs(10);

/// Seconds a refused upload is told to wait (`Retry-After`).
const RETRY_AFTER_SECS: u64 = 5;

static IN_FLIGHT: LazyLock<Arc<Semaphore>> =
    LazyLock::new(|| Arc::new(Semaphore::new(UPLOAD_BYTES_IN_FLIGHT)));

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(trajectories))
        .routes(routes!(checkpoint))
        .layer(DefaultBodyLimit::max(MAX_UPLOAD))
        .layer(RequestBodyLimitLayer::new(MAX_UPLOAD))
}

#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct Name {
    /// What to call the upload: 1 to 100 of A-Z a-z 0-9 - _ . (not starting with '.').
    name: String,
}

/// The artifact an upload became.
#[derive(Serialize, ToSchema)]
struct Uploaded {
    artifact: i64,
    /// Where it lies on the server (what job parameters name).
    path: String,
    /// Trajectory files: how many trajectories it holds.
    #[serde(skip_serializing_if = "Option::is_none")]
    trajectories: Option<usize>,
    /// Checkpoints: the env it is for.
    #[serde(skip_serializing_if = "Option::is_none")]
    env_id: Option<String>,
}

fn checked_name(n: &str) -> Result<String, ApiError> {
    let ok = !n.is_empty()
        && n.len() <= 100
        && n.chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
        && !n.starts_with('.');
    if ok {
        Ok(n.to_string())
    } else {
        Err(ApiError::bad_request(format!(
            "name must be 1 to 100 of A-Z a-z 0-9 - _ . (not starting with '.'), got {n:?}"
        )))
    }
}

fn bad(message: String) -> ApiError {
    ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "bad_upload", message)
}

/// An upload's refusal: an [`ApiError`], or no room under [`UPLOAD_BYTES_IN_FLIGHT`] (503
/// `uploads_busy` with `Retry-After`).
enum UploadError {
    Api(ApiError),
    Busy,
}

impl From<ApiError> for UploadError {
    fn from(e: ApiError) -> Self {
        UploadError::Api(e)
    }
}

impl IntoResponse for UploadError {
    fn into_response(self) -> Response {
        match self {
            UploadError::Api(e) => e.into_response(),
            UploadError::Busy => {
                let mut r = ApiError::new(
                    StatusCode::SERVICE_UNAVAILABLE,
                    "uploads_busy",
                    format!(
                        "uploads in progress fill the server's {} MiB of upload room; retry in {RETRY_AFTER_SECS} s",
                        UPLOAD_BYTES_IN_FLIGHT >> 20
                    ),
                )
                .into_response();
                r.headers_mut()
                    .insert(header::RETRY_AFTER, RETRY_AFTER_SECS.into());
                r
            }
        }
    }
}

/// Room for an upload under [`UPLOAD_BYTES_IN_FLIGHT`]: `factor` times its declared length,
/// waiting up to [`UPLOAD_WAIT`]; held until the returned permit is dropped.
async fn reserve(headers: &HeaderMap, factor: usize) -> Result<OwnedSemaphorePermit, UploadError> {
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<usize>().ok());
    // One longer than MAX_UPLOAD was answered 413 by the body-limit layer.
    let bytes =
        (declared.unwrap_or(MAX_UPLOAD).clamp(1, MAX_UPLOAD) * factor).min(UPLOAD_BYTES_IN_FLIGHT);
    let wait = IN_FLIGHT
        .clone()
        .acquire_many_owned(u32::try_from(bytes).expect("UPLOAD_BYTES_IN_FLIGHT fits u32"));
    match tokio::time::timeout(UPLOAD_WAIT, wait).await {
        Ok(Ok(permit)) => Ok(permit),
        _ => Err(UploadError::Busy),
    }
}

/// Temporary files of uploads start so; those a killed server left behind are removed the first
/// time a process takes an upload into that data dir.
const TMP_PREFIX: &str = ".upload-";

/// `<data>/uploads/`, created, with any earlier process's temporary upload files removed.
fn uploads_dir(data: &Path) -> Result<PathBuf, ApiError> {
    static SWEPT: LazyLock<Mutex<Vec<PathBuf>>> = LazyLock::new(Default::default);
    let root = data.join("uploads");
    std::fs::create_dir_all(&root).map_err(ApiError::internal)?;
    let mut swept = SWEPT.lock().expect("swept lock");
    if !swept.contains(&root) {
        for e in std::fs::read_dir(&root)
            .map_err(ApiError::internal)?
            .flatten()
        {
            if e.file_name().to_string_lossy().starts_with(TMP_PREFIX) {
                let p = e.path();
                let _ = if p.is_dir() {
                    std::fs::remove_dir_all(&p)
                } else {
                    std::fs::remove_file(&p)
                };
            }
        }
        swept.push(root.clone());
    }
    Ok(root)
}

/// Streams `body` into a new temporary file in `dir`, at most [`MAX_UPLOAD`] bytes; the file is
/// removed when the returned handle is dropped (a refusal, or the request ending early).
async fn receive(dir: &Path, body: Body) -> Result<tempfile::NamedTempFile, ApiError> {
    let tmp = tempfile::Builder::new()
        .prefix(TMP_PREFIX)
        .tempfile_in(dir)
        .map_err(ApiError::internal)?;
    let mut file =
        tokio::fs::File::from_std(tmp.as_file().try_clone().map_err(ApiError::internal)?);
    let too_large = || {
        ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "body_too_large",
            format!("an upload is at most {} MiB", MAX_UPLOAD >> 20),
        )
    };
    let mut stream = body.into_data_stream();
    let mut received = 0usize;
    while let Some(chunk) = stream.next().await {
        let chunk = chunk.map_err(|e| {
            let over_limit =
                std::iter::successors(Some(&e as &(dyn std::error::Error + 'static)), |e| {
                    e.source()
                })
                .any(|e| e.is::<http_body_util::LengthLimitError>());
            if over_limit {
                too_large()
            } else {
                ApiError::bad_request(format!("the upload did not arrive whole: {e}"))
            }
        })?;
        received += chunk.len();
        if received > MAX_UPLOAD {
            return Err(too_large());
        }
        file.write_all(&chunk).await.map_err(ApiError::internal)?;
    }
    file.flush().await.map_err(ApiError::internal)?;
    file.sync_data().await.map_err(ApiError::internal)?;
    Ok(tmp)
}

/// Moves the checked upload to `dest` (`place`) and records it as an artifact, as one step: it
/// runs as a task of its own, so a request dropped meanwhile (a disconnect, the request
/// timeout) leaves neither a file without its artifact nor an artifact without its file.
async fn keep(
    state: &AppState,
    place: impl FnOnce(&Path) -> std::io::Result<()> + Send + 'static,
    dest: PathBuf,
    kind: &'static str,
    env: String,
    what: String,
) -> Result<i64, ApiError> {
    let pool = state.store.write.clone();
    tokio::spawn(async move {
        place(&dest).map_err(ApiError::internal)?;
        let path = dest.display().to_string();
        match db::add_artifact(&pool, None, kind, &path, Some(&env), &what).await {
            // Not made by a job: nothing fences it, so it is always written.
            Ok(Some(id)) => Ok(id),
            Ok(None) => Err(ApiError::internal_message(
                "the upload's artifact row was not written",
            )),
            Err(e) => {
                let _ = if dest.is_dir() {
                    std::fs::remove_dir_all(&dest)
                } else {
                    std::fs::remove_file(&dest)
                };
                Err(e.into())
            }
        }
    })
    .await
    .map_err(ApiError::internal)?
}

/// A pairlab trajectory file (JSON lines or Parquet), as the raw body.
#[utoipa::path(
    post,
    path = "/api/v1/uploads/trajectories",
    tag = "uploads",
    security(("bearer" = [])),
    params(Name),
    request_body(content = inline(super::openapi::Binary), content_type = "application/octet-stream", description = "a pairlab trajectory file, JSON lines or Parquet (read by its content, whatever the Content-Type; docs/formats.md), at most 512 MiB"),
    responses(
        (status = 201, description = "stored and recorded as an artifact", body = Uploaded),
        (status = 503, description = "uploads in progress fill the server's upload room: retry after `Retry-After` seconds", body = ErrorBody),
        Errors
    )
)]
async fn trajectories(
    State(state): State<AppState>,
    _: ApiAdmin,
    Params(q): Params<Name>,
    headers: HeaderMap,
    body: Body,
) -> Result<(StatusCode, Json<Uploaded>), UploadError> {
    let name = checked_name(&q.name)?;
    let _room = reserve(&headers, 1).await?;
    let root = uploads_dir(state.objects.root())?;
    let tmp = receive(&root, body).await?;
    let path = tmp.path().to_path_buf();
    let shown = name.clone();
    let (n, env) = tokio::task::spawn_blocking(move || -> Result<_, ApiError> {
        use crate::data::trajectory::TrajectoryReader;
        // Errors name the upload, not its temporary file.
        let refuse = |e: &dyn std::fmt::Display| {
            bad(format!("not a pairlab trajectory file: {e}")
                .replace(&path.display().to_string(), &shown))
        };
        let (mut n, mut env) = (0usize, None);
        for t in TrajectoryReader::open(&path).map_err(|e| refuse(&e))? {
            let t = t.map_err(|e| refuse(&e))?;
            t.admit()
                .map_err(|e| refuse(&format!("{shown}, trajectory {n}: {e}")))?;
            env.get_or_insert_with(|| t.env_id.to_string());
            n += 1;
        }
        let env = env.ok_or_else(|| bad("the file holds no trajectories".into()))?;
        Ok((n, env))
    })
    .await
    .map_err(ApiError::internal)??;
    let dest = root.join(format!("{}-{name}", crate::store::now_ms()));
    let what = format!("uploaded {} ({n} trajectories)", q.name);
    let place = move |dest: &Path| tmp.persist(dest).map(drop).map_err(|e| e.error);
    let id = keep(&state, place, dest.clone(), "trajectories", env, what).await?;
    Ok((
        StatusCode::CREATED,
        Json(Uploaded {
            artifact: id,
            path: dest.display().to_string(),
            trajectories: Some(n),
            env_id: None,
        }),
    ))
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct CheckpointBody {
    /// The checkpoint's config.json, as JSON (docs/formats.md).
    #[schema(value_type = Object)]
    config: Value,
    /// model.safetensors, base64.
    weights: String,
}

/// Whether the request says it is JSON (`application/json` or `application/*+json`).
fn is_json(headers: &HeaderMap) -> bool {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(';').next())
        .is_some_and(|m| {
            let m = m.trim().to_ascii_lowercase();
            m == "application/json" || (m.starts_with("application/") && m.ends_with("+json"))
        })
}

/// A policy checkpoint: `{"config": {...}, "weights": "<base64 of model.safetensors>"}`, at
/// most 512 MiB of JSON.
#[utoipa::path(
    post,
    path = "/api/v1/uploads/checkpoint",
    tag = "uploads",
    security(("bearer" = [])),
    params(Name),
    request_body = CheckpointBody,
    responses(
        (status = 201, description = "loaded as a policy, stored and recorded as an artifact", body = Uploaded),
        (status = 503, description = "uploads in progress fill the server's upload room: retry after `Retry-After` seconds", body = ErrorBody),
        Errors
    )
)]
async fn checkpoint(
    State(state): State<AppState>,
    _: ApiAdmin,
    Params(q): Params<Name>,
    headers: HeaderMap,
    body: Body,
) -> Result<(StatusCode, Json<Uploaded>), UploadError> {
    let name = checked_name(&q.name)?;
    if !is_json(&headers) {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "not_json",
            "Expected request with `Content-Type: application/json`",
        )
        .into());
    }
    let _room = reserve(&headers, 2).await?;
    let root = uploads_dir(state.objects.root())?;
    let received = receive(&root, body).await?;
    let (dir, env) = tokio::task::spawn_blocking(move || -> Result<_, ApiError> {
        let file = std::fs::File::open(received.path()).map_err(ApiError::internal)?;
        let body: CheckpointBody =
            serde_json::from_reader(std::io::BufReader::new(file)).map_err(|e| {
                ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "bad_body",
                    format!("the body is not a checkpoint's JSON: {e}"),
                )
            })?;
        drop(received);
        let CheckpointBody { config, weights } = body;
        let decoded = base64::engine::general_purpose::STANDARD
            .decode(weights.as_bytes())
            .map_err(|e| bad(format!("weights are not base64: {e}")))?;
        drop(weights);
        let tmp = tempfile::Builder::new()
            .prefix(TMP_PREFIX)
            .tempdir_in(&root)
            .map_err(ApiError::internal)?;
        std::fs::write(tmp.path().join("config.json"), config.to_string())
            .map_err(ApiError::internal)?;
        std::fs::write(tmp.path().join("model.safetensors"), &decoded)
            .map_err(ApiError::internal)?;
        drop(decoded);
        let policy = crate::policy::AnyPolicy::load(tmp.path())
            .map_err(|e| bad(format!("not a loadable checkpoint: {e}")))?;
        Ok((tmp, policy.spec().id.to_string()))
    })
    .await
    .map_err(ApiError::internal)??;
    let dest = state
        .objects
        .root()
        .join("uploads")
        .join(format!("{}-{name}", crate::store::now_ms()));
    let place = move |dest: &Path| std::fs::rename(dir.keep(), dest);
    let what = format!("uploaded {}", q.name);
    let id = keep(&state, place, dest.clone(), "checkpoint", env.clone(), what).await?;
    Ok((
        StatusCode::CREATED,
        Json(Uploaded {
            artifact: id,
            path: dest.display().to_string(),
            trajectories: None,
            env_id: Some(env),
        }),
    ))
}
