//! Loops: a project's policy improved round after round (`crate::loops`): started, listed,
//! shown with their rounds, paused, resumed and stopped.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use serde_json::Value;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::loops::{self, Control, LoopConfig, LoopError, LoopView};
use crate::store::loops as db;
use crate::web::AppState;
use crate::web::auth::{ApiAdmin, ApiReader};
use crate::web::error::{ApiError, Errors, JsonBody};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list_loops, start_loop))
        .routes(routes!(get_loop, update_loop))
        .routes(routes!(control_loop))
}

impl From<LoopError> for ApiError {
    fn from(e: LoopError) -> Self {
        match e {
            LoopError::Refused(m) => ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "bad_loop", m),
            LoopError::NotFound(id) => ApiError::not_found(format!("no loop {id}")),
            LoopError::Store(e) => e.into(),
        }
    }
}

/// Every loop, newest first, with its settings and rounds.
#[utoipa::path(
    get,
    path = "/api/v1/loops",
    tag = "jobs",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "the loops", body = Vec<LoopView>),
        Errors
    )
)]
async fn list_loops(
    State(state): State<AppState>,
    _: ApiReader,
) -> Result<Json<Vec<LoopView>>, ApiError> {
    let mut out = Vec::new();
    for l in db::list(&state.store.read, None).await? {
        out.push(loops::view(&state.store, l).await?);
    }
    Ok(Json(out))
}

/// Starts a loop on a project from a policy: `{"project", "policy", "labels_per_round",
/// "rounds", "strategy", ...}` (every field but `policy` has a default). Refused (422
/// `bad_loop`, the message names the problem): a setting out of range or unknown, a policy
/// that is not a Gaussian checkpoint of an env with a reward, a project of another env or with
/// a live loop.
#[utoipa::path(
    post,
    path = "/api/v1/loops",
    tag = "jobs",
    security(("bearer" = [])),
    request_body = LoopConfig,
    responses(
        (status = 201, description = "the loop, its first round started", body = LoopView),
        Errors
    )
)]
async fn start_loop(
    State(state): State<AppState>,
    _: ApiAdmin,
    JsonBody(body): JsonBody<Value>,
) -> Result<(StatusCode, Json<LoopView>), ApiError> {
    let l = loops::start(&state.store, body).await?;
    Ok((
        StatusCode::CREATED,
        Json(loops::view(&state.store, l).await?),
    ))
}

/// One loop with its settings and rounds (the lineage, each round's jobs, labels, paired
/// evaluation and decision).
#[utoipa::path(
    get,
    path = "/api/v1/loops/{id}",
    tag = "jobs",
    security(("bearer" = [])),
    params(("id" = i64, Path, description = "the loop's id")),
    responses(
        (status = 200, description = "the loop", body = LoopView),
        Errors
    )
)]
async fn get_loop(
    State(state): State<AppState>,
    _: ApiReader,
    Path(id): Path<i64>,
) -> Result<Json<LoopView>, ApiError> {
    let l = db::get(&state.store.read, id)
        .await?
        .ok_or(LoopError::NotFound(id))?;
    Ok(Json(loops::view(&state.store, l).await?))
}

/// Changes a live loop's settings: any of the start's fields but `project` and `policy`
/// (e.g. `{"min_gain": 1.0, "rounds": 8}`), checked as at start, applied from its next step.
#[utoipa::path(
    patch,
    path = "/api/v1/loops/{id}",
    tag = "jobs",
    security(("bearer" = [])),
    params(("id" = i64, Path, description = "the loop's id")),
    request_body = Object,
    responses(
        (status = 200, description = "the loop after", body = LoopView),
        Errors
    )
)]
async fn update_loop(
    State(state): State<AppState>,
    _: ApiAdmin,
    Path(id): Path<i64>,
    JsonBody(body): JsonBody<Value>,
) -> Result<Json<LoopView>, ApiError> {
    let l = loops::update(&state.store, id, body).await?;
    Ok(Json(loops::view(&state.store, l).await?))
}

/// Pauses a running loop (its job in flight finishes, nothing new starts), resumes a paused
/// one (a job of its round that failed or was cancelled is queued again) or stops either (its
/// job in flight is cancelled). Refused (422 `bad_loop`) from a state
/// it does not apply to.
#[utoipa::path(
    post,
    path = "/api/v1/loops/{id}/{action}",
    tag = "jobs",
    security(("bearer" = [])),
    params(
        ("id" = i64, Path, description = "the loop's id"),
        ("action" = String, Path, description = "pause, resume or stop")
    ),
    responses(
        (status = 200, description = "the loop after", body = LoopView),
        Errors
    )
)]
async fn control_loop(
    State(state): State<AppState>,
    _: ApiAdmin,
    Path((id, action)): Path<(i64, String)>,
) -> Result<Json<LoopView>, ApiError> {
    let c: Control = serde_json::from_value(Value::String(action.clone())).map_err(|_| {
        ApiError::not_found(format!(
            "no loop action {action:?} (there are: pause, resume, stop)"
        ))
    })?;
    let l = loops::control(&state.store, state.objects.root(), id, c).await?;
    Ok(Json(loops::view(&state.store, l).await?))
}
