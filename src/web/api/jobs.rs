//! Jobs: launched (checked before anything is queued), listed, followed with their logs, cancelled; every kind's defaults.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::jobs::{JobSpec, defaults};
use crate::store::jobs as db;
use crate::web::AppState;
use crate::web::auth::{ApiAdmin, ApiReader};
use crate::web::error::{ApiError, Errors, JsonBody};
use crate::web::openapi::JobRequest;
use crate::web::query::{Limit, Params};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list_jobs, create_job))
        .routes(routes!(job_defaults))
        .routes(routes!(get_job))
        .routes(routes!(cancel_job))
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
