//! The admin page and the job API: launch jobs, follow them, cancel them, read the results
//! table, download what they made. The page is a client of the API (admin bearer token, kept
//! in the tab's sessionStorage): no cookie, so no CSRF surface.

use askama::Template;
use axum::Json;
use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{Html, IntoResponse, Response};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::{ApiAdmin, ApiReader};
use super::error::{ApiError, Errors, JsonBody};
use super::openapi::{Binary, JobRequest};
use super::query::{Limit, Params};
use crate::jobs::{JobSpec, defaults};
use crate::store::jobs as db;
use crate::store::stats;

/// The page and the job API, each route served and described by one `routes!`.
pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(page))
        .routes(routes!(admin_js))
        .routes(routes!(list_jobs, create_job))
        .routes(routes!(job_defaults))
        .routes(routes!(get_job))
        .routes(routes!(cancel_job))
        .routes(routes!(list_artifacts))
        .routes(routes!(artifact_file))
        .routes(routes!(results))
        .routes(routes!(results_table))
}

#[derive(Template)]
#[template(path = "admin.html")]
struct AdminPage;

/// The admin page (it asks for an admin token and calls the API with it).
#[utoipa::path(
    get,
    path = "/admin",
    operation_id = "admin_page",
    tag = "pages",
    responses(
        (status = 200, description = "the admin page", content_type = "text/html", body = String),
        Errors
    )
)]
async fn page() -> Response {
    match AdminPage.render() {
        Ok(h) => Html(h).into_response(),
        Err(e) => ApiError::internal(e).into_response(),
    }
}

/// The admin page's script.
#[utoipa::path(
    get,
    path = "/static/admin.js",
    tag = "pages",
    responses((status = 200, description = "JavaScript", content_type = "text/javascript", body = String))
)]
async fn admin_js() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/javascript; charset=utf-8")],
        include_str!("../../static/admin.js"),
    )
}

#[utoipa::path(
    get,
    path = "/api/v1/jobs/defaults",
    tag = "jobs",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "every job kind with its parameters' defaults: `{kind: {param: default}}`", body = Object),
        Errors
    )
)]
async fn job_defaults(_: ApiReader) -> Json<Value> {
    Json(defaults())
}

/// Queues a job: `{"kind": ..., "params": {...}}`; unknown kinds and parameters, values out
/// of range and missing files are refused before anything is queued.
#[utoipa::path(
    post,
    path = "/api/v1/jobs",
    tag = "jobs",
    security(("bearer" = [])),
    request_body = JobRequest,
    responses(
        (status = 201, description = "the queued job, every default filled in", body = db::JobRow),
        Errors
    )
)]
async fn create_job(
    State(state): State<AppState>,
    _: ApiAdmin,
    JsonBody(body): JsonBody<Value>,
) -> Result<(StatusCode, Json<db::JobRow>), ApiError> {
    let spec = JobSpec::parse(body).map_err(|e| {
        ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "bad_job",
            format!("not a job: {e}"),
        )
    })?;
    spec.check(&crate::jobs::limits::Machine::read(state.objects.root()))
        .map_err(|e| ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "bad_job", e.to_string()))?;
    let id = spec.queue(&state.store.write).await?;
    let job = db::get(&state.store.read, id)
        .await?
        .ok_or_else(|| ApiError::internal_message(format!("job {id} vanished once queued")))?;
    Ok((StatusCode::CREATED, Json(job)))
}

#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ListQuery {
    /// The newest this many jobs (1 to 1000).
    #[serde(default)]
    #[param(value_type = i64, default = 100, minimum = 1, maximum = 1000)]
    limit: Limit,
}

#[utoipa::path(
    get,
    path = "/api/v1/jobs",
    tag = "jobs",
    security(("bearer" = [])),
    params(ListQuery),
    responses(
        (status = 200, description = "the newest jobs", body = Vec<db::JobRow>),
        Errors
    )
)]
async fn list_jobs(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<ListQuery>,
) -> Result<Json<Vec<db::JobRow>>, ApiError> {
    Ok(Json(db::list(&state.store.read, q.limit.get()).await?))
}

#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct LogQuery {
    /// Only log lines after this id (the page polls with the last one it has).
    #[serde(default)]
    logs_after: i64,
}

/// A job and its log lines.
#[derive(Serialize, ToSchema)]
struct JobDetail {
    job: db::JobRow,
    logs: Vec<db::LogLine>,
}

#[utoipa::path(
    get,
    path = "/api/v1/jobs/{id}",
    tag = "jobs",
    security(("bearer" = [])),
    params(("id" = i64, Path, description = "job id"), LogQuery),
    responses(
        (status = 200, description = "the job and its newer log lines (at most 1000)", body = JobDetail),
        Errors
    )
)]
async fn get_job(
    State(state): State<AppState>,
    _: ApiReader,
    Path(id): Path<i64>,
    Params(q): Params<LogQuery>,
) -> Result<Json<JobDetail>, ApiError> {
    let job = db::get(&state.store.read, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no job {id}")))?;
    let logs = db::logs(&state.store.read, id, q.logs_after).await?;
    Ok(Json(JobDetail { job, logs }))
}

/// The job's state after the cancel request: `cancelled` at once if it was queued.
#[derive(Serialize, ToSchema)]
struct CancelReply {
    id: i64,
    state: db::JobState,
}

#[utoipa::path(
    post,
    path = "/api/v1/jobs/{id}/cancel",
    tag = "jobs",
    security(("bearer" = [])),
    params(("id" = i64, Path, description = "job id")),
    responses(
        (status = 200, description = "cancel requested", body = CancelReply),
        Errors
    )
)]
async fn cancel_job(
    State(state): State<AppState>,
    _: ApiAdmin,
    Path(id): Path<i64>,
) -> Result<Json<CancelReply>, ApiError> {
    let s = db::cancel(&state.store.write, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no job {id}")))?;
    Ok(Json(CancelReply { id, state: s }))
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

/// The results table and what the labels look like.
#[derive(Serialize, ToSchema)]
struct Results {
    evaluations: Vec<db::ResultRow>,
    /// The human labels' agreement with the synthetic ones.
    #[schema(value_type = Object)]
    human_vs_synthetic: crate::project::quality::Share,
    counts: stats::Counts,
    /// Per-labeler quality.
    #[schema(value_type = Vec<Object>)]
    labelers: Vec<crate::project::quality::LabelerQuality>,
}

/// The results table (the paper's Table 1): every evaluation with its 95% CI and its change
/// against its base; plus the human-vs-synthetic agreement and label counts.
#[utoipa::path(
    get,
    path = "/api/v1/results",
    tag = "jobs",
    security(("bearer" = [])),
    params(ResultsQuery),
    responses(
        (status = 200, description = "the results table", body = Results),
        Errors
    )
)]
async fn results(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<ResultsQuery>,
) -> Result<Json<Results>, ApiError> {
    let project = super::api::project_id(&state, q.project.as_deref()).await?;
    let rows = db::results(&state.store.read, q.project.as_deref()).await?;
    let counts = stats::counts(&state.store.read, project).await?;
    let filter = stats::LabelFilter {
        project,
        ..Default::default()
    };
    let labels = stats::human_labels(&state.store.read, &filter).await?;
    let q = tokio::task::spawn_blocking(move || crate::project::quality::quality(&labels))
        .await
        .map_err(ApiError::internal)?;
    Ok(Json(Results {
        evaluations: rows,
        human_vs_synthetic: q.overall.synthetic_agreement,
        counts,
        labelers: q.labelers,
    }))
}

/// Which results: every evaluation, or one project's.
#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ResultsQuery {
    /// A project's name: only the evaluations of jobs run with `project` set to it (and its
    /// labels' quality).
    project: Option<String>,
}

#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct TableQuery {
    /// `csv` or `markdown` (also `md`).
    #[serde(default = "default_table_format")]
    #[param(default = "markdown")]
    format: String,
    /// A project's name: only the evaluations of its jobs.
    project: Option<String>,
}

fn default_table_format() -> String {
    "markdown".into()
}

/// The results table as the paper's Table 1, by env: mean return ± 95% CI, change against the
/// base, the paired difference on the same seeds (marked "within noise" where its CI includes
/// zero); as CSV or Markdown, to download.
#[utoipa::path(
    get,
    path = "/api/v1/results/table",
    tag = "jobs",
    security(("bearer" = [])),
    params(TableQuery),
    responses(
        (status = 200, description = "the table", content(
            (String = "text/markdown"),
            (String = "text/csv")
        )),
        Errors
    )
)]
async fn results_table(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<TableQuery>,
) -> Result<Response, ApiError> {
    let format: crate::project::table::TableFormat =
        q.format.parse().map_err(ApiError::bad_request)?;
    super::api::project_id(&state, q.project.as_deref()).await?;
    let rows = db::results(&state.store.read, q.project.as_deref()).await?;
    Ok((
        [
            (header::CONTENT_TYPE, format.content_type().to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{}\"", format.file_name()),
            ),
        ],
        format.write(&rows),
    )
        .into_response())
}
