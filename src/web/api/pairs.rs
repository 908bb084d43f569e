//! Pairs: with their label counts and synthetic labels.

use axum::Json;
use axum::extract::{Path, State};
use serde::Deserialize;
use utoipa::IntoParams;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::{Listing, listing, project_id};
use crate::store::catalog;
use crate::web::AppState;
use crate::web::auth::ApiReader;
use crate::web::error::{ApiError, Errors};
use crate::web::query::{Limit, Params};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list_pairs))
        .routes(routes!(get_pair))
}

/// A page of pairs (as every listing), filtered.
#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct PairsQuery {
    #[serde(default)]
    after: i64,
    #[serde(default)]
    #[param(value_type = i64, default = 100, minimum = 1, maximum = 1000)]
    limit: Limit,
    /// A project's name: only its pairs.
    project: Option<String>,
    /// true: pairs with at least one live label; false: pairs without.
    labeled: Option<bool>,
    /// true: gold pairs only; false: the others.
    gold: Option<bool>,
}

#[utoipa::path(
    get,
    path = "/api/v1/pairs",
    tag = "api",
    security(("bearer" = [])),
    params(PairsQuery),
    responses(
        (status = 200, description = "pairs with their label counts and synthetic labels, by id", body = Listing<catalog::PairRow>),
        Errors
    )
)]
async fn list_pairs(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<PairsQuery>,
) -> Result<Json<Listing<catalog::PairRow>>, ApiError> {
    let limit = q.limit;
    let f = catalog::PairFilter {
        project: project_id(&state, q.project.as_deref()).await?,
        labeled: q.labeled,
        gold: q.gold,
    };
    let items = catalog::pairs(&state.store.read, &f, q.after, limit.get()).await?;
    Ok(Json(listing(items, limit, |p| p.id)))
}

#[utoipa::path(
    get,
    path = "/api/v1/pairs/{id}",
    tag = "api",
    security(("bearer" = [])),
    params(("id" = i64, Path, description = "pair id")),
    responses(
        (status = 200, description = "one pair", body = catalog::PairRow),
        Errors
    )
)]
async fn get_pair(
    State(state): State<AppState>,
    _: ApiReader,
    Path(id): Path<i64>,
) -> Result<Json<catalog::PairRow>, ApiError> {
    catalog::pair(&state.store.read, id)
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::not_found(format!("no pair {id}")))
}
