//! Labelers: made, disabled and re-invited.

use axum::Json;
use axum::extract::State;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::store::auth::{self};
use crate::store::exclusions::DisabledLabels;
use crate::web::AppState;
use crate::web::auth::{ApiAdmin, ApiAdminNamed, ApiReader};
use crate::web::error::{ApiError, Errors, JsonBody};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list_labelers, create_labeler))
        .routes(routes!(disable_labeler))
        .routes(routes!(new_invite))
}

#[utoipa::path(
    get,
    path = "/api/v1/labelers",
    tag = "api",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "every labeler", body = Vec<auth::Labeler>),
        Errors
    )
)]
async fn list_labelers(
    State(state): State<AppState>,
    _: ApiReader,
) -> Result<Json<Vec<auth::Labeler>>, ApiError> {
    Ok(Json(auth::labelers(&state.store.read).await?))
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct NewLabelerBody {
    name: String,
    /// Hours the invite link works (default 168, a week; at most 8760, a year).
    #[serde(default)]
    invite_hours: Option<u64>,
    /// The project whose pairs they label (default `default`).
    #[serde(default)]
    project: Option<String>,
}

/// An invite's lifetime in ms from `hours` (default a week, 1 to 8760 hours).
fn invite_ttl(hours: Option<u64>) -> Result<i64, ApiError> {
    match hours {
        None => Ok(auth::INVITE_TTL_MS),
        Some(h @ 1..=8760) => Ok(h as i64 * 3_600_000),
        Some(h) => Err(ApiError::bad_request(format!(
            "invite_hours must be 1 to 8760, got {h}"
        ))),
    }
}

/// A new labeler and their invite link (shown once).
#[derive(Serialize, ToSchema)]
struct CreatedLabeler {
    labeler: auth::Labeler,
    /// `/join/<invite>`: the labeler's link to the labeling page.
    invite_path: String,
}

#[utoipa::path(
    post,
    path = "/api/v1/labelers",
    tag = "api",
    security(("bearer" = [])),
    request_body = NewLabelerBody,
    responses(
        (status = 201, description = "the labeler and their invite link", body = CreatedLabeler),
        Errors
    )
)]
async fn create_labeler(
    State(state): State<AppState>,
    _: ApiAdmin,
    JsonBody(body): JsonBody<NewLabelerBody>,
) -> Result<(axum::http::StatusCode, Json<CreatedLabeler>), ApiError> {
    let ttl = invite_ttl(body.invite_hours)?;
    let project = crate::store::projects::named(
        &state.store.read,
        body.project
            .as_deref()
            .unwrap_or(crate::store::projects::DEFAULT),
    )
    .await?;
    let made = auth::create_labeler(&state.store.write, &body.name, ttl, project.id).await?;
    Ok((
        axum::http::StatusCode::CREATED,
        Json(CreatedLabeler {
            labeler: made.labeler,
            invite_path: format!("/join/{}", made.invite),
        }),
    ))
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct DisableBody {
    name: String,
    /// What becomes of the labels they made: `keep` (the default: they stay in exports and
    /// jobs) or `exclude` (a labeler exclusion, reason `disabled`; `/api/v1/exclusions`).
    #[serde(default)]
    #[schema(value_type = String, default = "keep")]
    labels: DisabledLabels,
}

#[derive(Serialize, ToSchema)]
struct Disabled {
    name: String,
    disabled: bool,
    /// The choice made for their labels: `keep` or `exclude`.
    #[schema(value_type = String)]
    labels: DisabledLabels,
    /// Whether their labels are now kept out of training (also true when an earlier exclusion
    /// is live).
    labels_excluded: bool,
}

/// Disables a labeler and ends their sessions: their next request gets 401. `labels` says
/// whether their labels stay in training (`keep`, the default) or are excluded (`exclude`).
#[utoipa::path(
    post,
    path = "/api/v1/labelers/disable",
    tag = "api",
    security(("bearer" = [])),
    request_body = DisableBody,
    responses(
        (status = 200, description = "the labeler is disabled", body = Disabled),
        Errors
    )
)]
async fn disable_labeler(
    State(state): State<AppState>,
    ApiAdminNamed(by): ApiAdminNamed,
    JsonBody(body): JsonBody<DisableBody>,
) -> Result<Json<Disabled>, ApiError> {
    let found =
        auth::disable_labeler_with(&state.store.write, &body.name, body.labels, &by).await?;
    state.access_changed();
    if !found {
        return Err(ApiError::not_found(format!(
            "no labeler named {:?}",
            body.name
        )));
    }
    let labels_excluded = auth::labelers(&state.store.write)
        .await?
        .iter()
        .any(|l| l.name == body.name && l.labels_excluded);
    Ok(Json(Disabled {
        name: body.name,
        disabled: true,
        labels: body.labels,
        labels_excluded,
    }))
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct InviteBody {
    name: String,
    #[serde(default)]
    invite_hours: Option<u64>,
}

#[derive(Serialize, ToSchema)]
struct Invite {
    name: String,
    invite_path: String,
}

/// A new invite link for a labeler (the old one stops working; a disabled labeler is
/// enabled again).
#[utoipa::path(
    post,
    path = "/api/v1/labelers/invite",
    tag = "api",
    security(("bearer" = [])),
    request_body = InviteBody,
    responses(
        (status = 200, description = "the new invite link", body = Invite),
        Errors
    )
)]
async fn new_invite(
    State(state): State<AppState>,
    _: ApiAdmin,
    JsonBody(body): JsonBody<InviteBody>,
) -> Result<Json<Invite>, ApiError> {
    let ttl = invite_ttl(body.invite_hours)?;
    let invite = auth::new_invite(&state.store.write, &body.name, ttl).await?;
    state.access_changed();
    let Some(invite) = invite else {
        return Err(ApiError::not_found(format!(
            "no labeler named {:?}",
            body.name
        )));
    };
    Ok(Json(Invite {
        name: body.name,
        invite_path: format!("/join/{invite}"),
    }))
}
