//! The results table: every evaluation, and the paper's Table 1 as Markdown or CSV.

use axum::Json;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::project_id;
use crate::store::jobs as db;
use crate::store::stats;
use crate::web::AppState;
use crate::web::auth::ApiReader;
use crate::web::error::{ApiError, Errors};
use crate::web::query::Params;

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(results))
        .routes(routes!(results_table))
}

/// The results table and what the labels look like.
#[derive(Serialize, ToSchema)]
struct Results {
    evaluations: Vec<db::ResultRow>,
    /// The human labels' agreement with the synthetic ones.
    #[schema(value_type = Object)]
    human_vs_synthetic: crate::project::quality::Share,
    counts: stats::Counts,
    /// Per-labeler quality.
    #[schema(value_type = Vec<Object>)]
    labelers: Vec<crate::project::quality::LabelerQuality>,
}

/// The results table (the paper's Table 1): every evaluation with its 95% CI and its change
/// against its base; plus the human-vs-synthetic agreement and label counts.
#[utoipa::path(
    get,
    path = "/api/v1/results",
    tag = "jobs",
    security(("bearer" = [])),
    params(ResultsQuery),
    responses(
        (status = 200, description = "the results table", body = Results),
        Errors
    )
)]
async fn results(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<ResultsQuery>,
) -> Result<Json<Results>, ApiError> {
    let project = project_id(&state, q.project.as_deref()).await?;
    let rows = db::results(&state.store.read, q.project.as_deref()).await?;
    let counts = stats::counts(&state.store.read, project).await?;
    let filter = stats::LabelFilter {
        project,
        ..Default::default()
    };
    let labels = stats::human_labels(&state.store.read, &filter).await?;
    let q = tokio::task::spawn_blocking(move || crate::project::quality::quality(&labels))
        .await
        .map_err(ApiError::internal)?;
    Ok(Json(Results {
        evaluations: rows,
        human_vs_synthetic: q.overall.synthetic_agreement,
        counts,
        labelers: q.labelers,
    }))
}

/// Which results: every evaluation, or one project's.
#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ResultsQuery {
    /// A project's name: only the evaluations of jobs run with `project` set to it (and its
    /// labels' quality).
    project: Option<String>,
}

#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct TableQuery {
    /// `csv` or `markdown` (also `md`).
    #[serde(default = "default_table_format")]
    #[param(default = "markdown")]
    format: String,
    /// A project's name: only the evaluations of its jobs.
    project: Option<String>,
}

fn default_table_format() -> String {
    "markdown".into()
}

/// The results table as the paper's Table 1, by env: mean return ± 95% CI, change against the
/// base, the paired difference on the same seeds (marked "within noise" where its CI includes
/// zero); as CSV or Markdown, to download.
#[utoipa::path(
    get,
    path = "/api/v1/results/table",
    tag = "jobs",
    security(("bearer" = [])),
    params(TableQuery),
    responses(
        (status = 200, description = "the table", content(
            (String = "text/markdown"),
            (String = "text/csv")
        )),
        Errors
    )
)]
async fn results_table(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<TableQuery>,
) -> Result<Response, ApiError> {
    let format: crate::project::table::TableFormat =
        q.format.parse().map_err(ApiError::bad_request)?;
    project_id(&state, q.project.as_deref()).await?;
    let rows = db::results(&state.store.read, q.project.as_deref()).await?;
    Ok((
        [
            (header::CONTENT_TYPE, format.content_type().to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{}\"", format.file_name()),
            ),
        ],
        format.write(&rows),
    )
        .into_response())
}
