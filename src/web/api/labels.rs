//! Human labels, a page at a time.

use axum::Json;
use axum::extract::State;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::{FilterQuery, Listing, listing};
use crate::store::labels::{Choice, LeftIs};
use crate::store::stats::{self};
use crate::web::AppState;
use crate::web::auth::ApiReader;
use crate::web::error::{ApiError, Errors};
use crate::web::query::{Limit, Params};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(list_labels))
}

#[derive(Serialize, ToSchema)]
struct LabelOut {
    id: i64,
    pair_id: i64,
    labeler: String,
    choice: Choice,
    /// Which stored trajectory (`a` or `b` of the pair) was on the left.
    left_is: LeftIs,
    chosen_traj: Option<i64>,
    key: String,
    decision_ms: i64,
    created_at: i64,
}

#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct LabelsQuery {
    labeler: Option<String>,
    since: Option<i64>,
    until: Option<i64>,
    /// A project's name: only its labels.
    project: Option<String>,
    /// Only this pair's labels.
    pair: Option<i64>,
    #[serde(default)]
    after: i64,
    #[serde(default)]
    #[param(value_type = i64, default = 100, minimum = 1, maximum = 1000)]
    limit: Limit,
}

/// Live human labels, a page at a time (`after`, `limit` as every listing).
#[utoipa::path(
    get,
    path = "/api/v1/labels",
    tag = "api",
    security(("bearer" = [])),
    params(LabelsQuery),
    responses(
        (status = 200, description = "live human labels, by id", body = Listing<LabelOut>),
        Errors
    )
)]
async fn list_labels(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<LabelsQuery>,
) -> Result<Json<Listing<LabelOut>>, ApiError> {
    let limit = q.limit;
    let mut filter = FilterQuery {
        labeler: q.labeler,
        since: q.since,
        until: q.until,
        project: q.project,
    }
    .filter(&state)
    .await?;
    filter.pair = q.pair;
    let labels =
        stats::human_labels_page(&state.store.read, &filter, Some((q.after, limit.get()))).await?;
    let items: Vec<LabelOut> = labels
        .into_iter()
        .map(|l| LabelOut {
            id: l.id,
            pair_id: l.pair_id,
            labeler: l.labeler,
            choice: l.choice,
            left_is: l.left_is,
            chosen_traj: l.chosen_traj,
            key: l.key,
            decision_ms: l.decision_ms,
            created_at: l.created_at,
        })
        .collect();
    Ok(Json(listing(items, limit, |l| l.id)))
}
