//! The REST API under /api/v1 (JSON, bearer tokens; docs/api.md and /api/v1/openapi.json):
//! one file per resource, and here what they share (typed query parameters, pages of
//! listings, the label filter).

mod artifacts;
mod events;
mod exclusions;
mod export;
mod jobs;
mod labelers;
mod labels;
mod loops;
mod pairs;
mod projects;
mod results;
mod stats;
mod tokens;
mod trajectories;

use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::error::ApiError;
use super::query::Limit;
use crate::store::stats::LabelFilter;

/// The routes, one router per resource, each route served and described by one `routes!`
/// (docs: [`super::openapi`]).
pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(super::openapi::openapi))
        .merge(trajectories::router())
        .merge(pairs::router())
        .merge(labels::router())
        .merge(labelers::router())
        .merge(projects::router())
        .merge(tokens::router())
        .merge(stats::router())
        .merge(export::router())
        .merge(exclusions::router())
        .merge(jobs::router())
        .merge(loops::router())
        .merge(events::router())
        .merge(artifacts::router())
        .merge(results::router())
}

/// A page of a listing: the items after id `after`, at most `limit` of them.
#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub(super) struct Page {
    #[serde(default)]
    pub(super) after: i64,
    #[serde(default)]
    #[param(value_type = i64, default = 100, minimum = 1, maximum = 1000)]
    pub(super) limit: Limit,
}

/// A page of items and the `after` to pass for the next (null at the end).
#[derive(Serialize, ToSchema)]
pub(super) struct Listing<T> {
    pub(super) items: Vec<T>,
    pub(super) next_after: Option<i64>,
}

pub(super) fn listing<T>(items: Vec<T>, limit: Limit, id: impl Fn(&T) -> i64) -> Listing<T> {
    let next_after = (items.len() as i64 == limit.get())
        .then(|| items.last().map(&id))
        .flatten();
    Listing { items, next_after }
}

/// The id of the project named `name` (an unknown name is refused, naming the projects).
pub(super) async fn project_id(
    state: &AppState,
    name: Option<&str>,
) -> Result<Option<i64>, ApiError> {
    Ok(match name {
        Some(n) => Some(
            crate::store::projects::named(&state.store.read, n)
                .await?
                .id,
        ),
        None => None,
    })
}

/// Which human labels: by labeler name, created in `[since, until)` (ms since the epoch), of
/// one project's pairs.
#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub(super) struct FilterQuery {
    pub(super) labeler: Option<String>,
    pub(super) since: Option<i64>,
    pub(super) until: Option<i64>,
    /// A project's name: only its labels.
    pub(super) project: Option<String>,
}

impl FilterQuery {
    pub(super) async fn filter(&self, state: &AppState) -> Result<LabelFilter, ApiError> {
        Ok(LabelFilter {
            labeler: self.labeler.clone(),
            since: self.since,
            until: self.until,
            project: project_id(state, self.project.as_deref()).await?,
            pair: None,
            upto: None,
        })
    }
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub(super) struct NameBody {
    pub(super) name: String,
}
