//! Counts and label quality.

use axum::Json;
use axum::extract::State;
use serde::Serialize;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::FilterQuery;
use crate::project::quality::quality;
use crate::store::now_ms;
use crate::store::stats::{self};
use crate::web::AppState;
use crate::web::auth::ApiReader;
use crate::web::error::{ApiError, Errors};
use crate::web::query::Params;

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(get_stats))
}

/// Label counts and label quality.
#[derive(Serialize, ToSchema)]
pub(super) struct Stats {
    counts: stats::Counts,
    /// Per-labeler and overall label quality (docs/api.md, `/api/v1/stats`).
    #[schema(value_type = Object)]
    quality: crate::project::quality::Quality,
    /// When it was computed (ms since the epoch).
    at: i64,
}

#[utoipa::path(
    get,
    path = "/api/v1/stats",
    tag = "api",
    security(("bearer" = [])),
    params(FilterQuery),
    responses(
        (status = 200, description = "counts and label quality", body = Stats),
        Errors
    )
)]
async fn get_stats(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<FilterQuery>,
) -> Result<Json<Stats>, ApiError> {
    let filter = q.filter(&state).await?;
    let counts = stats::counts(&state.store.read, filter.project).await?;
    let labels = stats::human_labels(&state.store.read, &filter).await?;
    let q = tokio::task::spawn_blocking(move || quality(&labels))
        .await
        .map_err(ApiError::internal)?;
    Ok(Json(Stats {
        counts,
        quality: q,
        at: now_ms(),
    }))
}
