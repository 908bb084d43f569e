//! What jobs made: listed, and each file downloaded.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::header;
use axum::response::Response;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::store::jobs as db;
use crate::web::AppState;
use crate::web::auth::ApiReader;
use crate::web::error::{ApiError, Errors};
use crate::web::openapi::Binary;

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list_artifacts))
        .routes(routes!(artifact_file))
}

#[utoipa::path(
    get,
    path = "/api/v1/artifacts",
    tag = "jobs",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "every artifact", body = Vec<db::Artifact>),
        Errors
    )
)]
async fn list_artifacts(
    State(state): State<AppState>,
    _: ApiReader,
) -> Result<Json<Vec<db::Artifact>>, ApiError> {
    Ok(Json(db::artifacts(&state.store.read).await?))
}

/// One file of an artifact (a checkpoint's config.json or weights, a trajectory or preference
/// file). Only names the artifact itself lists can be fetched.
/// One file of an artifact, streamed from disk (never read whole into memory), with Range
/// requests answered (206) so large downloads can resume.
#[utoipa::path(
    get,
    path = "/api/v1/artifacts/{id}/files/{name}",
    tag = "jobs",
    security(("bearer" = [])),
    params(("id" = i64, Path, description = "artifact id"), ("name" = String, Path, description = "a file the artifact lists")),
    responses(
        (status = 200, description = "the file", content_type = "application/octet-stream", body = inline(Binary)),
        (status = 206, description = "the requested range of the file", content_type = "application/octet-stream", body = inline(Binary)),
        Errors
    )
)]
async fn artifact_file(
    State(state): State<AppState>,
    _: ApiReader,
    Path((id, name)): Path<(i64, String)>,
    req: axum::extract::Request,
) -> Result<Response, ApiError> {
    let a = db::artifact(&state.store.read, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no artifact {id}")))?;
    let root = std::path::PathBuf::from(&a.path);
    let path = if root.is_dir() {
        let listed = std::fs::read_dir(&root)
            .map_err(ApiError::internal)?
            .filter_map(|e| e.ok())
            .any(|e| e.file_name().to_str() == Some(name.as_str()));
        if !listed || name.contains('/') || name.starts_with('.') {
            return Err(ApiError::not_found(format!(
                "artifact {id} has no file {name:?}"
            )));
        }
        root.join(&name)
    } else if root.file_name().and_then(|n| n.to_str()) == Some(name.as_str()) {
        root
    } else {
        return Err(ApiError::not_found(format!(
            "artifact {id} has no file {name:?}"
        )));
    };
    use tower::ServiceExt;
    let mut r = tower_http::services::ServeFile::new(&path)
        .oneshot(req)
        .await
        .map_err(ApiError::internal)?
        .map(axum::body::Body::new);
    let h = r.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        header::HeaderValue::from_static("application/octet-stream"),
    );
    if let Ok(v) = header::HeaderValue::from_str(&format!("attachment; filename=\"{name}\"")) {
        h.insert(header::CONTENT_DISPOSITION, v);
    }
    Ok(r)
}
