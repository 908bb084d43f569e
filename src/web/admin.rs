//! The admin page and the job API: launch jobs, follow them, cancel them, read the results
//! table, download what they made. The page is a client of the API (admin bearer token, kept
//! in the tab's sessionStorage): no cookie, so no CSRF surface.

use askama::Template;
use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::{Value, json};

use super::AppState;
use super::api::Params;
use super::auth::{ApiAdmin, ApiReader};
use super::error::{ApiError, JsonBody};
use crate::jobs::{JobSpec, defaults};
use crate::store::jobs as db;
use crate::store::stats;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/admin", get(page))
        .route("/static/admin.js", get(admin_js))
        .route("/api/v1/jobs", get(list_jobs).post(create_job))
        .route("/api/v1/jobs/defaults", get(job_defaults))
        .route("/api/v1/jobs/{id}", get(get_job))
        .route("/api/v1/jobs/{id}/cancel", post(cancel_job))
        .route("/api/v1/artifacts", get(list_artifacts))
        .route("/api/v1/artifacts/{id}/files/{name}", get(artifact_file))
        .route("/api/v1/results", get(results))
}

#[derive(Template)]
#[template(path = "admin.html")]
struct AdminPage;

async fn page() -> Response {
    match AdminPage.render() {
        Ok(h) => Html(h).into_response(),
        Err(e) => ApiError::internal(e).into_response(),
    }
}

async fn admin_js() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/javascript; charset=utf-8")],
        include_str!("../../static/admin.js"),
    )
}

async fn job_defaults(_: ApiReader) -> Json<Value> {
    Json(defaults())
}

/// Queues a job: `{"kind": ..., "params": {...}}`; unknown kinds and parameters, values out
/// of range and missing files are refused before anything is queued.
async fn create_job(
    State(state): State<AppState>,
    _: ApiAdmin,
    JsonBody(body): JsonBody<Value>,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    let spec = JobSpec::parse(body).map_err(|e| {
        ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "bad_job",
            format!("not a job: {e}"),
        )
    })?;
    spec.check(&crate::jobs::limits::Machine::read(state.objects.root()))
        .map_err(|e| ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "bad_job", e))?;
    let v = serde_json::to_value(&spec).map_err(ApiError::internal)?;
    let id = db::create(&state.store.write, spec.kind(), &v["params"]).await?;
    let job = db::get(&state.store.read, id).await?;
    Ok((StatusCode::CREATED, Json(json!(job))))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ListQuery {
    #[serde(default = "hundred")]
    limit: i64,
}

fn hundred() -> i64 {
    100
}

async fn list_jobs(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<ListQuery>,
) -> Result<Json<Vec<db::JobRow>>, ApiError> {
    if !(1..=1000).contains(&q.limit) {
        return Err(ApiError::bad_request("limit must be 1 to 1000"));
    }
    Ok(Json(db::list(&state.store.read, q.limit).await?))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LogQuery {
    #[serde(default)]
    logs_after: i64,
}

async fn get_job(
    State(state): State<AppState>,
    _: ApiReader,
    Path(id): Path<i64>,
    Params(q): Params<LogQuery>,
) -> Result<Json<Value>, ApiError> {
    let job = db::get(&state.store.read, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no job {id}")))?;
    let logs = db::logs(&state.store.read, id, q.logs_after).await?;
    Ok(Json(json!({"job": job, "logs": logs})))
}

async fn cancel_job(
    State(state): State<AppState>,
    _: ApiAdmin,
    Path(id): Path<i64>,
) -> Result<Json<Value>, ApiError> {
    let s = db::cancel(&state.store.write, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no job {id}")))?;
    Ok(Json(json!({"id": id, "state": s})))
}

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

/// The results table (the paper's Table 1): every evaluation with its 95% CI and its change
/// against its base; plus the human-vs-synthetic agreement and label counts.
async fn results(State(state): State<AppState>, _: ApiReader) -> Result<Json<Value>, ApiError> {
    let rows = db::results(&state.store.read).await?;
    let counts = stats::counts(&state.store.read).await?;
    let labels = stats::human_labels(&state.store.read, &Default::default()).await?;
    let q = tokio::task::spawn_blocking(move || crate::project::quality::quality(&labels))
        .await
        .map_err(ApiError::internal)?;
    Ok(Json(json!({
        "evaluations": rows,
        "human_vs_synthetic": q.overall.synthetic_agreement,
        "counts": counts,
        "labelers": q.labelers,
    })))
}
