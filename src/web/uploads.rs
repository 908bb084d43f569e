//! Uploads of datasets and checkpoints (admin): checked like the files jobs make (a trajectory
//! file parses and validates line by line; a checkpoint loads as a policy) before they are moved
//! into `<data>/uploads/` and recorded as artifacts. Nothing half written: the checks run on a
//! temporary copy in the data dir, which is renamed into place only when they pass.

use axum::Json;
use axum::extract::{DefaultBodyLimit, State};
use axum::http::StatusCode;
use base64::Engine;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use tower_http::limit::RequestBodyLimitLayer;
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::api::Params;
use super::auth::ApiAdmin;
use super::error::{ApiError, ErrorBody, JsonBody};
use crate::store::jobs as db;

/// Uploads may be large (a demonstration set); everything else keeps the small limit.
pub const MAX_UPLOAD: usize = 512 << 20;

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

/// A pairlab trajectory file (JSON lines or Parquet), as the raw body.
#[utoipa::path(
    post,
    path = "/api/v1/uploads/trajectories",
    tag = "uploads",
    security(("bearer" = [])),
    params(Name),
    request_body(content = inline(super::openapi::Binary), content_type = "application/octet-stream", description = "a pairlab trajectory file, JSON lines or Parquet (read by its content, whatever the Content-Type; docs/formats.md)"),
    responses(
        (status = 201, description = "stored and recorded as an artifact", body = Uploaded),
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
    )
)]
async fn trajectories(
    State(state): State<AppState>,
    _: ApiAdmin,
    Params(q): Params<Name>,
    body: axum::body::Bytes,
) -> Result<(StatusCode, Json<Uploaded>), ApiError> {
    let name = checked_name(&q.name)?;
    let root = state.objects.root().join("uploads");
    let (path, n, env) = tokio::task::spawn_blocking(move || -> Result<_, ApiError> {
        std::fs::create_dir_all(&root).map_err(ApiError::internal)?;
        let mut tmp = tempfile::NamedTempFile::new_in(&root).map_err(ApiError::internal)?;
        std::io::Write::write_all(&mut tmp, &body).map_err(ApiError::internal)?;
        tmp.as_file().sync_data().map_err(ApiError::internal)?;
        let trajs = crate::data::trajectory::read_file(tmp.path())
            .map_err(|e| bad(format!("not a pairlab trajectory file: {e}")))?;
        if trajs.is_empty() {
            return Err(bad("the file holds no trajectories".into()));
        }
        let dest = root.join(format!("{}-{name}", crate::store::now_ms()));
        tmp.persist(&dest)
            .map_err(|e| ApiError::internal(e.error))?;
        Ok((dest, trajs.len(), trajs[0].env_id.to_string()))
    })
    .await
    .map_err(ApiError::internal)??;
    let what = format!("uploaded {} ({n} trajectories)", q.name);
    let id = db::add_artifact(
        &state.store.write,
        None,
        "trajectories",
        &path.display().to_string(),
        Some(&env),
        &what,
    )
    .await?;
    Ok((
        StatusCode::CREATED,
        Json(Uploaded {
            artifact: id,
            path: path.display().to_string(),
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

/// A policy checkpoint: `{"config": {...}, "weights": "<base64 of model.safetensors>"}`.
#[utoipa::path(
    post,
    path = "/api/v1/uploads/checkpoint",
    tag = "uploads",
    security(("bearer" = [])),
    params(Name),
    request_body = CheckpointBody,
    responses(
        (status = 201, description = "loaded as a policy, stored and recorded as an artifact", body = Uploaded),
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
    )
)]
async fn checkpoint(
    State(state): State<AppState>,
    _: ApiAdmin,
    Params(q): Params<Name>,
    JsonBody(body): JsonBody<CheckpointBody>,
) -> Result<(StatusCode, Json<Uploaded>), ApiError> {
    let name = checked_name(&q.name)?;
    let weights = base64::engine::general_purpose::STANDARD
        .decode(body.weights.as_bytes())
        .map_err(|e| bad(format!("weights are not base64: {e}")))?;
    let root = state.objects.root().join("uploads");
    let (path, env) = tokio::task::spawn_blocking(move || -> Result<_, ApiError> {
        std::fs::create_dir_all(&root).map_err(ApiError::internal)?;
        let tmp = tempfile::tempdir_in(&root).map_err(ApiError::internal)?;
        std::fs::write(tmp.path().join("config.json"), body.config.to_string())
            .map_err(ApiError::internal)?;
        std::fs::write(tmp.path().join("model.safetensors"), &weights)
            .map_err(ApiError::internal)?;
        let policy = crate::policy::AnyPolicy::load(tmp.path())
            .map_err(|e| bad(format!("not a loadable checkpoint: {e}")))?;
        let env = policy.spec().id.to_string();
        let dest = root.join(format!("{}-{name}", crate::store::now_ms()));
        let kept = tmp.keep();
        std::fs::rename(&kept, &dest).map_err(ApiError::internal)?;
        Ok((dest, env))
    })
    .await
    .map_err(ApiError::internal)??;
    let id = db::add_artifact(
        &state.store.write,
        None,
        "checkpoint",
        &path.display().to_string(),
        Some(&env),
        &format!("uploaded {}", q.name),
    )
    .await?;
    Ok((
        StatusCode::CREATED,
        Json(Uploaded {
            artifact: id,
            path: path.display().to_string(),
            trajectories: None,
            env_id: Some(env),
        }),
    ))
}
