//! Trajectories: their metadata, their arrays and their rendered media.

use axum::Json;
use axum::extract::{Path, State};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::{Listing, Page, listing};
use crate::data::objects::Objects;
use crate::data::trajectory::Trajectory;
use crate::store::catalog;
use crate::web::AppState;
use crate::web::auth::ApiReader;
use crate::web::error::{ApiError, Errors};
use crate::web::media::{self, MediaFile};
use crate::web::query::Params;

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list_trajectories))
        .routes(routes!(get_trajectory))
        .routes(routes!(trajectory_media))
}

#[utoipa::path(
    get,
    path = "/api/v1/trajectories",
    tag = "api",
    security(("bearer" = [])),
    params(Page),
    responses(
        (status = 200, description = "trajectories' metadata, by id", body = Listing<catalog::TrajectoryRow>),
        Errors
    )
)]
async fn list_trajectories(
    State(state): State<AppState>,
    _: ApiReader,
    Params(page): Params<Page>,
) -> Result<Json<Listing<catalog::TrajectoryRow>>, ApiError> {
    let limit = page.limit;
    let items = catalog::trajectories(&state.store.read, page.after, limit.get()).await?;
    Ok(Json(listing(items, limit, |t| t.id)))
}

#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct TrajectoryQuery {
    /// Also the stored trajectory itself (observations, actions, rewards, states).
    #[serde(default)]
    arrays: bool,
}

/// A trajectory's metadata, with the trajectory when `arrays=true`.
#[derive(Serialize, ToSchema)]
struct TrajectoryDetail {
    #[serde(flatten)]
    row: catalog::TrajectoryRow,
    /// The trajectory record of docs/formats.md.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    trajectory: Option<Trajectory>,
}

async fn load_trajectory(objects: Objects, object: String) -> Result<Trajectory, ApiError> {
    tokio::task::spawn_blocking(move || -> Result<Trajectory, ApiError> {
        objects
            .read_trajectory(&object)
            .map_err(|e| ApiError::internal_message(format!("object {object}: {e}")))
    })
    .await
    .map_err(ApiError::internal)?
}

#[utoipa::path(
    get,
    path = "/api/v1/trajectories/{id}",
    tag = "api",
    security(("bearer" = [])),
    params(("id" = i64, Path, description = "trajectory id"), TrajectoryQuery),
    responses(
        (status = 200, description = "one trajectory", body = TrajectoryDetail),
        Errors
    )
)]
async fn get_trajectory(
    State(state): State<AppState>,
    _: ApiReader,
    Path(id): Path<i64>,
    Params(q): Params<TrajectoryQuery>,
) -> Result<Json<TrajectoryDetail>, ApiError> {
    let row = catalog::trajectory(&state.store.read, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no trajectory {id}")))?;
    let trajectory = if q.arrays {
        Some(load_trajectory(state.objects.clone(), row.object.clone()).await?)
    } else {
        None
    };
    Ok(Json(TrajectoryDetail { row, trajectory }))
}

/// A trajectory's rendered video or poster, for the admin page's pair browser.
/// Refused (the error names which): no such trajectory, not rendered, no such file.
#[utoipa::path(
    get,
    path = "/api/v1/trajectories/{id}/{file}",
    tag = "api",
    security(("bearer" = [])),
    params(
        ("id" = i64, Path, description = "trajectory id"),
        ("file" = String, Path, description = "`video.mp4` or `poster.png`")
    ),
    responses(
        (status = 200, description = "the file", content(
            (inline(crate::web::openapi::Binary) = "video/mp4"),
            (inline(crate::web::openapi::Binary) = "image/png")
        )),
        (status = 206, description = "the requested range of the file", content(
            (inline(crate::web::openapi::Binary) = "video/mp4"),
            (inline(crate::web::openapi::Binary) = "image/png")
        ), headers(("Content-Range" = String, description = "`bytes <first>-<last>/<length>`"))),
        (status = 416, description = "the range is outside the file", headers(("Content-Range" = String, description = "`bytes */<length>`"))),
        Errors
    )
)]
async fn trajectory_media(
    State(state): State<AppState>,
    _: ApiReader,
    Path((id, file)): Path<(i64, String)>,
    req: axum::extract::Request,
) -> Result<axum::response::Response, ApiError> {
    let (video, poster) = catalog::trajectory_media(&state.store.read, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no rendered trajectory {id}")))?;
    let kind = MediaFile::named(&file)?;
    media::serve(
        &state.objects,
        &kind.of((video, poster)),
        kind,
        None,
        req.headers(),
    )
    .await
}
