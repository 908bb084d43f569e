//! The REST API under /api/v1 (JSON, bearer tokens; docs/api.md and /api/v1/openapi.json).

use axum::Json;
use axum::body::{Body, Bytes};
use axum::extract::rejection::QueryRejection;
use axum::extract::{FromRequestParts, Path, Query, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::{ApiAdmin, ApiReader};
use super::error::{ApiError, ErrorBody, JsonBody};
use crate::data::export::ExportFormat;
use crate::data::objects::Objects;
use crate::data::trajectory::Trajectory;
use crate::project::dataset::{self, Selection, Sources};
use crate::project::quality::quality;
use crate::store::auth::{self, Role};
use crate::store::labels::{Choice, LeftIs};
use crate::store::stats::{self, LabelFilter};
use crate::store::{catalog, now_ms};

/// The routes, each served and described by one `routes!` (docs: [`super::openapi`]).
pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(super::openapi::openapi))
        .routes(routes!(list_trajectories))
        .routes(routes!(get_trajectory))
        .routes(routes!(trajectory_media))
        .routes(routes!(list_pairs))
        .routes(routes!(get_pair))
        .routes(routes!(list_labels))
        .routes(routes!(list_labelers, create_labeler))
        .routes(routes!(list_projects, create_project))
        .routes(routes!(update_project))
        .routes(routes!(disable_labeler))
        .routes(routes!(new_invite))
        .routes(routes!(list_tokens, create_token))
        .routes(routes!(revoke_token))
        .routes(routes!(get_stats))
        .routes(routes!(export))
        .routes(routes!(export_trajectories))
}

/// `Query<T>` whose rejections name the bad parameter.
#[derive(FromRequestParts)]
#[from_request(via(Query), rejection(ApiError))]
pub struct Params<T>(pub T);

impl From<QueryRejection> for ApiError {
    fn from(r: QueryRejection) -> Self {
        ApiError::new(r.status(), "bad_query", r.body_text())
    }
}

/// A page of a listing: the items after id `after`, at most `limit` (1 to 1000) of them.
#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct Page {
    #[serde(default)]
    after: i64,
    #[serde(default = "default_limit")]
    #[param(default = 100, minimum = 1, maximum = 1000)]
    limit: i64,
}

fn default_limit() -> i64 {
    100
}

impl Page {
    fn checked(&self) -> Result<i64, ApiError> {
        if !(1..=1000).contains(&self.limit) {
            return Err(ApiError::bad_request(format!(
                "limit must be 1 to 1000, got {}",
                self.limit
            )));
        }
        Ok(self.limit)
    }
}

/// A page of items and the `after` to pass for the next (null at the end).
#[derive(Serialize, ToSchema)]
struct Listing<T> {
    items: Vec<T>,
    next_after: Option<i64>,
}

fn listing<T>(items: Vec<T>, limit: i64, id: impl Fn(&T) -> i64) -> Listing<T> {
    let next_after = (items.len() as i64 == limit)
        .then(|| items.last().map(&id))
        .flatten();
    Listing { items, next_after }
}

#[utoipa::path(
    get,
    path = "/api/v1/trajectories",
    tag = "api",
    security(("bearer" = [])),
    params(Page),
    responses(
        (status = 200, description = "trajectories' metadata, by id", body = Listing<catalog::TrajectoryRow>),
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
    )
)]
async fn list_trajectories(
    State(state): State<AppState>,
    _: ApiReader,
    Params(page): Params<Page>,
) -> Result<Json<Listing<catalog::TrajectoryRow>>, ApiError> {
    let limit = page.checked()?;
    let items = catalog::trajectories(&state.store.read, page.after, limit).await?;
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
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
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

/// A page of pairs (as every listing), filtered.
#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct PairsQuery {
    #[serde(default)]
    after: i64,
    #[serde(default = "default_limit")]
    #[param(default = 100, minimum = 1, maximum = 1000)]
    limit: i64,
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
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
    )
)]
async fn list_pairs(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<PairsQuery>,
) -> Result<Json<Listing<catalog::PairRow>>, ApiError> {
    let limit = Page {
        after: q.after,
        limit: q.limit,
    }
    .checked()?;
    let f = catalog::PairFilter {
        project: project_id(&state, q.project.as_deref()).await?,
        labeled: q.labeled,
        gold: q.gold,
    };
    let items = catalog::pairs(&state.store.read, &f, q.after, limit).await?;
    Ok(Json(listing(items, limit, |p| p.id)))
}

/// A trajectory's rendered video or poster, for the admin page's pair browser.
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
            (inline(super::openapi::Binary) = "video/mp4"),
            (inline(super::openapi::Binary) = "image/png")
        )),
        (status = 206, description = "the requested range of the file", content(
            (inline(super::openapi::Binary) = "video/mp4"),
            (inline(super::openapi::Binary) = "image/png")
        ), headers(("Content-Range" = String, description = "`bytes <first>-<last>/<length>`"))),
        (status = 416, description = "the range is outside the file", headers(("Content-Range" = String, description = "`bytes */<length>`"))),
        (status = "4XX", description = "refused (no such trajectory, not rendered, no such file): the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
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
    let (object, kind, mime) = match file.as_str() {
        "video.mp4" => (video, "mp4", "video/mp4"),
        "poster.png" => (poster, "png", "image/png"),
        _ => return Err(ApiError::not_found(format!("no media {file:?}"))),
    };
    let path = state.objects.path(&object, kind)?;
    let bytes = tokio::fs::read(&path).await.map_err(ApiError::internal)?;
    Ok(super::media::respond(bytes, mime, req.headers()))
}

#[utoipa::path(
    get,
    path = "/api/v1/pairs/{id}",
    tag = "api",
    security(("bearer" = [])),
    params(("id" = i64, Path, description = "pair id")),
    responses(
        (status = 200, description = "one pair", body = catalog::PairRow),
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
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

/// Which human labels: by labeler name, created in `[since, until)` (ms since the epoch), of
/// one project's pairs.
#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct FilterQuery {
    labeler: Option<String>,
    since: Option<i64>,
    until: Option<i64>,
    /// A project's name: only its labels.
    project: Option<String>,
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

impl FilterQuery {
    async fn filter(&self, state: &AppState) -> Result<LabelFilter, ApiError> {
        Ok(LabelFilter {
            labeler: self.labeler.clone(),
            since: self.since,
            until: self.until,
            project: project_id(state, self.project.as_deref()).await?,
            pair: None,
        })
    }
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
    #[serde(default = "default_limit")]
    #[param(default = 100, minimum = 1, maximum = 1000)]
    limit: i64,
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
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
    )
)]
async fn list_labels(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<LabelsQuery>,
) -> Result<Json<Listing<LabelOut>>, ApiError> {
    let limit = Page {
        after: q.after,
        limit: q.limit,
    }
    .checked()?;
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
        stats::human_labels_page(&state.store.read, &filter, Some((q.after, limit))).await?;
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

#[utoipa::path(
    get,
    path = "/api/v1/labelers",
    tag = "api",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "every labeler", body = Vec<auth::Labeler>),
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
    )
)]
async fn list_labelers(
    State(state): State<AppState>,
    _: ApiReader,
) -> Result<Json<Vec<auth::Labeler>>, ApiError> {
    Ok(Json(auth::labelers(&state.store.read).await?))
}

#[utoipa::path(
    get,
    path = "/api/v1/projects",
    tag = "api",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "every project with its counts", body = Vec<crate::store::projects::ProjectSummary>),
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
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

#[utoipa::path(
    post,
    path = "/api/v1/projects",
    tag = "api",
    security(("bearer" = [])),
    request_body = NewProjectBody,
    responses(
        (status = 201, description = "the project", body = crate::store::projects::Project),
        (status = "4XX", description = "refused (a taken name, an unknown env, a question too long): the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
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

#[utoipa::path(
    patch,
    path = "/api/v1/projects/{name}",
    tag = "api",
    security(("bearer" = [])),
    params(("name" = String, Path, description = "the project's name")),
    request_body = EditProjectBody,
    responses(
        (status = 200, description = "the project as it is now", body = crate::store::projects::Project),
        (status = "4XX", description = "refused (an unknown project, an env change, a question too long): the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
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
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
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
struct NewTokenBody {
    name: String,
    role: Role,
    /// Hours until the token stops working (default: until revoked).
    #[serde(default)]
    expires_hours: Option<u64>,
}

/// A new API token (its secret shown once).
#[derive(Serialize, ToSchema)]
struct CreatedToken {
    name: String,
    role: Role,
    token: String,
}

#[utoipa::path(
    post,
    path = "/api/v1/tokens",
    tag = "api",
    security(("bearer" = [])),
    request_body = NewTokenBody,
    responses(
        (status = 201, description = "the token", body = CreatedToken),
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
    )
)]
async fn create_token(
    State(state): State<AppState>,
    _: ApiAdmin,
    JsonBody(body): JsonBody<NewTokenBody>,
) -> Result<(axum::http::StatusCode, Json<CreatedToken>), ApiError> {
    let ttl = match body.expires_hours {
        None => None,
        Some(h @ 1..=87_600) => Some(h as i64 * 3_600_000),
        Some(h) => {
            return Err(ApiError::bad_request(format!(
                "expires_hours must be 1 to 87600, got {h}"
            )));
        }
    };
    let token = auth::create_token(&state.store.write, &body.name, body.role, ttl).await?;
    Ok((
        axum::http::StatusCode::CREATED,
        Json(CreatedToken {
            name: body.name.trim().to_string(),
            role: body.role,
            token,
        }),
    ))
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct NameBody {
    name: String,
}

#[utoipa::path(
    get,
    path = "/api/v1/tokens",
    tag = "api",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "every token (never a secret)", body = Vec<auth::TokenInfo>),
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
    )
)]
async fn list_tokens(
    State(state): State<AppState>,
    _: ApiAdmin,
) -> Result<Json<Vec<auth::TokenInfo>>, ApiError> {
    Ok(Json(auth::tokens(&state.store.read).await?))
}

#[derive(Serialize, ToSchema)]
struct Revoked {
    name: String,
    /// How many live tokens of that name were revoked.
    revoked: u64,
}

/// Revokes the live tokens named `name`: their next request gets 401.
#[utoipa::path(
    post,
    path = "/api/v1/tokens/revoke",
    tag = "api",
    security(("bearer" = [])),
    request_body = NameBody,
    responses(
        (status = 200, description = "the tokens revoked", body = Revoked),
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
    )
)]
async fn revoke_token(
    State(state): State<AppState>,
    _: ApiAdmin,
    JsonBody(body): JsonBody<NameBody>,
) -> Result<Json<Revoked>, ApiError> {
    let n = auth::revoke_token(&state.store.write, &body.name).await?;
    state.access_changed();
    if n == 0 {
        return Err(ApiError::not_found(format!(
            "no live token named {:?}",
            body.name
        )));
    }
    Ok(Json(Revoked {
        name: body.name,
        revoked: n,
    }))
}

#[derive(Serialize, ToSchema)]
struct Disabled {
    name: String,
    disabled: bool,
}

/// Disables a labeler and ends their sessions: their next request gets 401.
#[utoipa::path(
    post,
    path = "/api/v1/labelers/disable",
    tag = "api",
    security(("bearer" = [])),
    request_body = NameBody,
    responses(
        (status = 200, description = "the labeler is disabled", body = Disabled),
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
    )
)]
async fn disable_labeler(
    State(state): State<AppState>,
    _: ApiAdmin,
    JsonBody(body): JsonBody<NameBody>,
) -> Result<Json<Disabled>, ApiError> {
    let found = auth::disable_labeler(&state.store.write, &body.name).await?;
    state.access_changed();
    if !found {
        return Err(ApiError::not_found(format!(
            "no labeler named {:?}",
            body.name
        )));
    }
    Ok(Json(Disabled {
        name: body.name,
        disabled: true,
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
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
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
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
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

#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ExportQuery {
    /// `pairlab`, `chosen-rejected` (alias `trl`), `soft` or `parquet` (docs/formats.md).
    #[serde(default = "default_format")]
    #[param(default = "pairlab")]
    format: String,
    /// `human`, `synthetic` or `both`.
    #[serde(default = "default_source")]
    #[param(default = "human")]
    source: String,
    labeler: Option<String>,
    since: Option<i64>,
    until: Option<i64>,
    /// Human labels only on pairs whose labels agree at least this much (0..1, majority share).
    min_agreement: Option<f64>,
    /// A project's name: only its labels.
    project: Option<String>,
}

fn default_format() -> String {
    "pairlab".into()
}
fn default_source() -> String {
    "human".into()
}

fn selection(
    source: &str,
    labeler: &Option<String>,
    since: Option<i64>,
    until: Option<i64>,
    min_agreement: Option<f64>,
    project: Option<i64>,
) -> Result<Selection, ApiError> {
    let sources: Sources = source.parse().map_err(ApiError::bad_request)?;
    if let Some(a) = min_agreement
        && !(0.0..=1.0).contains(&a)
    {
        return Err(ApiError::bad_request(format!(
            "min_agreement must be between 0 and 1, got {a}"
        )));
    }
    Ok(Selection {
        sources,
        filter: LabelFilter {
            labeler: labeler.clone(),
            since,
            until,
            project,
            pair: None,
        },
        min_agreement,
    })
}

/// The label selection of `/api/v1/export/trajectories` (the export's, without a format).
#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct TrajectoriesQuery {
    /// `human`, `synthetic` or `both`.
    #[serde(default = "default_source")]
    #[param(default = "human")]
    source: String,
    labeler: Option<String>,
    since: Option<i64>,
    until: Option<i64>,
    min_agreement: Option<f64>,
    /// A project's name: only its labels.
    project: Option<String>,
}

/// The trajectories the selected labels name, each once, as one Parquet file (column `id` is
/// what the preference rows of `format=parquet` name).
#[utoipa::path(
    get,
    path = "/api/v1/export/trajectories",
    tag = "api",
    security(("bearer" = [])),
    params(TrajectoriesQuery),
    responses(
        (status = 200, description = "the trajectories, each once, a Parquet file with an id column (docs/formats.md)", content_type = "application/vnd.apache.parquet", body = inline(super::openapi::Binary)),
        (status = "4XX", description = "refused: no labels selected, labels of several envs, or a bad parameter", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
    )
)]
async fn export_trajectories(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<TrajectoriesQuery>,
) -> Result<Response, ApiError> {
    let sel = selection(
        &q.source,
        &q.labeler,
        q.since,
        q.until,
        q.min_agreement,
        project_id(&state, q.project.as_deref()).await?,
    )?;
    let items = dataset::items(&state.store.read, &sel).await?;
    parquet_file(state.objects.clone(), items, true).await
}

/// Writes a Parquet export into the data dir's `tmp/` on a blocking thread, then streams the
/// file (already unlinked, so nothing is left behind whatever the client does).
async fn parquet_file(
    objects: crate::data::objects::Objects,
    items: Vec<crate::data::export::ExportItem>,
    trajectories: bool,
) -> Result<Response, ApiError> {
    let (file, name) = tokio::task::spawn_blocking(move || -> Result<_, ApiError> {
        let tmp = tempfile::NamedTempFile::new_in(objects.root().join("tmp"))
            .map_err(ApiError::internal)?;
        let path = tmp.path().to_path_buf();
        let r = if trajectories {
            dataset::write_parquet(&objects, &items, None, Some(&path))
        } else {
            dataset::write_parquet(&objects, &items, Some(&path), None)
        };
        r.map_err(|e| {
            if e.kind() == std::io::ErrorKind::InvalidInput {
                ApiError::bad_request(e.to_string())
            } else {
                ApiError::internal(e)
            }
        })?;
        // write_parquet replaced the temporary file by a whole one at the same path.
        let file = std::fs::File::open(&path).map_err(ApiError::internal)?;
        drop(tmp);
        Ok((
            file,
            if trajectories {
                "trajectories.parquet"
            } else {
                "preferences.parquet"
            },
        ))
    })
    .await
    .map_err(ApiError::internal)??;
    let len = file.metadata().map_err(ApiError::internal)?.len();
    let stream = tokio_util::io::ReaderStream::new(tokio::fs::File::from_std(file));
    Ok((
        [
            (
                header::CONTENT_TYPE,
                "application/vnd.apache.parquet".to_string(),
            ),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{name}\""),
            ),
            (header::CONTENT_LENGTH, len.to_string()),
        ],
        Body::from_stream(stream),
    )
        .into_response())
}

/// Streams the dataset as JSON lines: the records are built one at a time on a blocking
/// thread (trajectories are read from the data dir) and sent as they are made.
#[utoipa::path(
    get,
    path = "/api/v1/export",
    tag = "api",
    security(("bearer" = [])),
    params(ExportQuery),
    responses(
        (status = 200, description = "the preference records, one JSON object a line (docs/formats.md); with format=parquet, the preference rows, a Parquet file", content(
            (String = "application/x-ndjson"),
            (inline(super::openapi::Binary) = "application/vnd.apache.parquet")
        )),
        (status = "4XX", description = "refused: the error names the problem", body = ErrorBody),
        (status = "5XX", description = "a server failure (a reference into its log)", body = ErrorBody)
    )
)]
async fn export(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<ExportQuery>,
) -> Result<Response, ApiError> {
    let format: ExportFormat = q.format.parse().map_err(ApiError::bad_request)?;
    let sel = selection(
        &q.source,
        &q.labeler,
        q.since,
        q.until,
        q.min_agreement,
        project_id(&state, q.project.as_deref()).await?,
    )?;
    let items = dataset::items(&state.store.read, &sel).await?;
    if format == ExportFormat::Parquet {
        return parquet_file(state.objects.clone(), items, false).await;
    }
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Bytes, std::io::Error>>(8);
    let objects = state.objects.clone();
    tokio::task::spawn_blocking(move || {
        let sent = dataset::write_lines(&objects, format, &items, |line| {
            tx.blocking_send(Ok(Bytes::from(line)))
                .map_err(|_| std::io::Error::other("the client went away"))
        });
        // The stream breaks off on an error: the client sees an incomplete body, never a
        // silently shorter dataset.
        if let Err(e) = sent {
            let _ = tx.blocking_send(Err(e));
        }
    });
    let stream =
        futures_util::stream::unfold(rx, |mut rx| async move { rx.recv().await.map(|x| (x, rx)) });
    Ok((
        [
            (header::CONTENT_TYPE, "application/x-ndjson"),
            (
                header::CONTENT_DISPOSITION,
                "attachment; filename=\"preferences.jsonl\"",
            ),
        ],
        Body::from_stream(stream),
    )
        .into_response())
}
