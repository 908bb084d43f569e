//! Exclusions: a labeler's labels or single labels kept out of every export and DPO job
//! (`store::exclusions`; `project::dataset` applies them), listed, made and ended.

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use serde::Deserialize;
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::project_id;
use crate::store::exclusions::{self, Exclusion, Target};
use crate::web::AppState;
use crate::web::auth::{ApiAdminNamed, ApiReader};
use crate::web::error::{ApiError, Errors, JsonBody};
use crate::web::query::Params;

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list_exclusions, exclude))
        .routes(routes!(include))
}

#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ListQuery {
    /// Also the ended exclusions (included again): the whole history.
    #[serde(default)]
    history: bool,
    /// A project's name: only exclusions of its labelers and their labels.
    project: Option<String>,
}

/// The live exclusions (with `history`, also those ended), oldest first.
#[utoipa::path(
    get,
    path = "/api/v1/exclusions",
    tag = "api",
    security(("bearer" = [])),
    params(ListQuery),
    responses(
        (status = 200, description = "the exclusions", body = Vec<Exclusion>),
        Errors
    )
)]
async fn list_exclusions(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<ListQuery>,
) -> Result<Json<Vec<Exclusion>>, ApiError> {
    let project = project_id(&state, q.project.as_deref()).await?;
    Ok(Json(
        exclusions::list(&state.store.read, q.history, project).await?,
    ))
}

/// A labeler (by name) or one label (by id): exactly one of the two.
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct TargetBody {
    /// A labeler's name: all their labels, also those they make later.
    #[serde(default)]
    labeler: Option<String>,
    /// A label's id (`GET /api/v1/labels`).
    #[serde(default)]
    label: Option<i64>,
    /// Why (kept with the exclusion; at most 2000 characters).
    #[serde(default)]
    reason: String,
    /// A project's name: refused (409 `other_project`) unless the target is of it.
    #[serde(default)]
    project: Option<String>,
}

impl TargetBody {
    fn target(&self) -> Result<Target, ApiError> {
        match (&self.labeler, self.label) {
            (Some(n), None) => Ok(Target::Labeler(n.clone())),
            (None, Some(id)) => Ok(Target::Label(id)),
            _ => Err(ApiError::bad_request(
                "name exactly one of labeler (a name) and label (an id)",
            )),
        }
    }
}

/// Excludes a labeler's labels or one label from every export and DPO job, recording the
/// token's name and the reason. Refused: an unknown labeler (404 `no_such_labeler`) or label
/// (404 `no_such_label`), an undone label (409 `label_undone`), a target of another project
/// than `project` (409 `other_project`), one already excluded (409 `already_excluded`).
#[utoipa::path(
    post,
    path = "/api/v1/exclusions",
    tag = "api",
    security(("bearer" = [])),
    request_body = TargetBody,
    responses(
        (status = 201, description = "the exclusion", body = Exclusion),
        Errors
    )
)]
async fn exclude(
    State(state): State<AppState>,
    ApiAdminNamed(by): ApiAdminNamed,
    JsonBody(body): JsonBody<TargetBody>,
) -> Result<(StatusCode, Json<Exclusion>), ApiError> {
    let target = body.target()?;
    let project = checked_project(&state, body.project.as_deref()).await?;
    let e = exclusions::exclude(
        &state.store.write,
        &target,
        project.as_deref(),
        &body.reason,
        &by,
    )
    .await?;
    Ok((StatusCode::CREATED, Json(e)))
}

/// An unknown project name is refused as everywhere else (naming the projects).
async fn checked_project(state: &AppState, name: Option<&str>) -> Result<Option<String>, ApiError> {
    project_id(state, name).await?;
    Ok(name.map(str::to_string))
}

/// Ends the live exclusion of a labeler or a label: its labels go back into exports and jobs;
/// the exclusion stays in the history with who ended it, when and why. Refused: unknown
/// labeler or label (404), nothing excluded (409 `not_excluded`), another project (409).
#[utoipa::path(
    post,
    path = "/api/v1/exclusions/include",
    tag = "api",
    security(("bearer" = [])),
    request_body = TargetBody,
    responses(
        (status = 200, description = "the ended exclusion", body = Exclusion),
        Errors
    )
)]
async fn include(
    State(state): State<AppState>,
    ApiAdminNamed(by): ApiAdminNamed,
    JsonBody(body): JsonBody<TargetBody>,
) -> Result<Json<Exclusion>, ApiError> {
    let target = body.target()?;
    let project = checked_project(&state, body.project.as_deref()).await?;
    let e = exclusions::include(
        &state.store.write,
        &target,
        project.as_deref(),
        &body.reason,
        &by,
    )
    .await?;
    Ok(Json(e))
}
