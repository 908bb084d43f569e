//! Projects: their env, question, instructions and labels wanted per pair.

use axum::Json;
use axum::extract::State;
use serde::Deserialize;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::web::AppState;
use crate::web::auth::{ApiAdmin, ApiReader};
use crate::web::error::{ApiError, Errors, JsonBody};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list_projects, create_project))
        .routes(routes!(update_project))
}

#[utoipa::path(
    get,
    path = "/api/v1/projects",
    tag = "api",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "every project with its counts", body = Vec<crate::store::projects::ProjectSummary>),
        Errors
    )
)]
async fn list_projects(
    State(state): State<AppState>,
    _: ApiReader,
) -> Result<Json<Vec<crate::store::projects::ProjectSummary>>, ApiError> {
    Ok(Json(crate::store::projects::list(&state.store.read).await?))
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct NewProjectBody {
    /// Unique, 1 to 100 printable characters.
    name: String,
    /// The env of every batch of the project (`Pusher-v5`, `Humanoid-v5`, ...).
    env: String,
    /// What the labeling page asks (default: "Which robot does the task better? Watch both.").
    #[serde(default)]
    question: Option<String>,
    /// Longer instructions (plain text; blank lines split paragraphs), shown on a labeler's
    /// first visit and on the `i` key.
    #[serde(default)]
    instructions: String,
    /// Human labels wanted per pair of its batches (0 to 100; default 1).
    #[serde(default)]
    labels_per_pair: Option<u32>,
}

/// Refused (the error names which): a taken name, an unknown env, a question too long.
#[utoipa::path(
    post,
    path = "/api/v1/projects",
    tag = "api",
    security(("bearer" = [])),
    request_body = NewProjectBody,
    responses(
        (status = 201, description = "the project", body = crate::store::projects::Project),
        Errors
    )
)]
async fn create_project(
    State(state): State<AppState>,
    _: ApiAdmin,
    JsonBody(body): JsonBody<NewProjectBody>,
) -> Result<
    (
        axum::http::StatusCode,
        Json<crate::store::projects::Project>,
    ),
    ApiError,
> {
    let env: crate::sim::EnvId = body
        .env
        .parse()
        .map_err(|e: crate::sim::SimError| ApiError::bad_request(e.to_string()))?;
    // A native env, or a model known here (Gymnasium's, or the data dir's).
    tokio::task::spawn_blocking(move || crate::sim::EnvSpec::new(env).dims())
        .await
        .map_err(ApiError::internal)?
        .map_err(|e| ApiError::bad_request(e.to_string()))?;
    let p = crate::store::projects::create(
        &state.store.write,
        &crate::store::projects::NewProject {
            name: body.name,
            env_id: Some(env.to_string()),
            question: body.question,
            instructions: body.instructions,
            labels_per_pair: body.labels_per_pair,
        },
    )
    .await?;
    Ok((axum::http::StatusCode::CREATED, Json(p)))
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct EditProjectBody {
    /// What the labeling page asks (1 to 500 characters).
    #[serde(default)]
    question: Option<String>,
    /// Longer instructions (plain text, up to 20,000 characters).
    #[serde(default)]
    instructions: Option<String>,
    /// Human labels wanted per pair of the batches added from now on (0 to 100).
    #[serde(default)]
    labels_per_pair: Option<u32>,
    /// Not editable (the project's batches hold its env): given, the edit is refused.
    #[serde(default)]
    env: Option<String>,
}

/// Refused (the error names which): an unknown project, an env change, a question too long.
#[utoipa::path(
    patch,
    path = "/api/v1/projects/{name}",
    tag = "api",
    security(("bearer" = [])),
    params(("name" = String, Path, description = "the project's name")),
    request_body = EditProjectBody,
    responses(
        (status = 200, description = "the project as it is now", body = crate::store::projects::Project),
        Errors
    )
)]
async fn update_project(
    State(state): State<AppState>,
    _: ApiAdmin,
    axum::extract::Path(name): axum::extract::Path<String>,
    JsonBody(body): JsonBody<EditProjectBody>,
) -> Result<Json<crate::store::projects::Project>, ApiError> {
    if body.env.is_some() {
        return Err(ApiError::bad_request(
            "a project's env cannot change (its batches hold that env); make a new project",
        ));
    }
    let p = crate::store::projects::update(
        &state.store.write,
        &name,
        &crate::store::projects::ProjectEdit {
            question: body.question,
            instructions: body.instructions,
            labels_per_pair: body.labels_per_pair,
        },
    )
    .await?;
    Ok(Json(p))
}
