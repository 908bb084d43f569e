//! The REST API under /api/v1 (JSON, bearer tokens; docs/api.md and /api/v1/openapi.json).

use axum::body::{Body, Bytes};
use axum::extract::rejection::QueryRejection;
use axum::extract::{FromRequestParts, Path, Query, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::AppState;
use super::auth::{ApiAdmin, ApiReader};
use super::error::{ApiError, JsonBody};
use crate::data::export::ExportFormat;
use crate::data::objects::Objects;
use crate::data::trajectory::Trajectory;
use crate::project::dataset::{self, Selection, Sources};
use crate::project::quality::quality;
use crate::store::auth::{self, Role};
use crate::store::labels::{Choice, LeftIs};
use crate::store::stats::{self, LabelFilter};
use crate::store::{catalog, now_ms};

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/api/v1/openapi.json", get(openapi))
        .route("/api/v1/trajectories", get(list_trajectories))
        .route("/api/v1/trajectories/{id}", get(get_trajectory))
        .route("/api/v1/pairs", get(list_pairs))
        .route("/api/v1/pairs/{id}", get(get_pair))
        .route("/api/v1/labels", get(list_labels))
        .route("/api/v1/labelers", get(list_labelers).post(create_labeler))
        .route(
            "/api/v1/labelers/disable",
            axum::routing::post(disable_labeler),
        )
        .route("/api/v1/labelers/invite", axum::routing::post(new_invite))
        .route("/api/v1/tokens", get(list_tokens).post(create_token))
        .route("/api/v1/tokens/revoke", axum::routing::post(revoke_token))
        .route("/api/v1/stats", get(get_stats))
        .route("/api/v1/export", get(export))
        .route("/api/v1/export/trajectories", get(export_trajectories))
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

async fn openapi() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "application/json")],
        include_str!("openapi.json"),
    )
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Page {
    #[serde(default)]
    after: i64,
    #[serde(default = "default_limit")]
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

/// A page of items and the `after` to pass for the next (absent at the end).
#[derive(Serialize)]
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

async fn list_trajectories(
    State(state): State<AppState>,
    _: ApiReader,
    Params(page): Params<Page>,
) -> Result<Json<Listing<catalog::TrajectoryRow>>, ApiError> {
    let limit = page.checked()?;
    let items = catalog::trajectories(&state.store.read, page.after, limit).await?;
    Ok(Json(listing(items, limit, |t| t.id)))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TrajectoryQuery {
    #[serde(default)]
    arrays: bool,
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

async fn get_trajectory(
    State(state): State<AppState>,
    _: ApiReader,
    Path(id): Path<i64>,
    Params(q): Params<TrajectoryQuery>,
) -> Result<Json<Value>, ApiError> {
    let row = catalog::trajectory(&state.store.read, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no trajectory {id}")))?;
    let mut v = serde_json::to_value(&row).map_err(ApiError::internal)?;
    if q.arrays {
        let t = load_trajectory(state.objects.clone(), row.object.clone()).await?;
        v["trajectory"] = serde_json::to_value(t).map_err(ApiError::internal)?;
    }
    Ok(Json(v))
}

async fn list_pairs(
    State(state): State<AppState>,
    _: ApiReader,
    Params(page): Params<Page>,
) -> Result<Json<Listing<catalog::PairRow>>, ApiError> {
    let limit = page.checked()?;
    let items = catalog::pairs(&state.store.read, page.after, limit).await?;
    Ok(Json(listing(items, limit, |p| p.id)))
}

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

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FilterQuery {
    labeler: Option<String>,
    since: Option<i64>,
    until: Option<i64>,
}

impl FilterQuery {
    fn filter(&self) -> LabelFilter {
        LabelFilter {
            labeler: self.labeler.clone(),
            since: self.since,
            until: self.until,
        }
    }
}

#[derive(Serialize)]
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

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LabelsQuery {
    labeler: Option<String>,
    since: Option<i64>,
    until: Option<i64>,
    #[serde(default)]
    after: i64,
    #[serde(default = "default_limit")]
    limit: i64,
}

/// Live human labels, a page at a time (`after`, `limit` as every listing).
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
    let filter = FilterQuery {
        labeler: q.labeler,
        since: q.since,
        until: q.until,
    }
    .filter();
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

async fn list_labelers(
    State(state): State<AppState>,
    _: ApiReader,
) -> Result<Json<Vec<auth::Labeler>>, ApiError> {
    Ok(Json(auth::labelers(&state.store.read).await?))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct NewLabelerBody {
    name: String,
    /// Hours the invite link works (default 168, a week; at most 8760, a year).
    #[serde(default)]
    invite_hours: Option<u64>,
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

async fn create_labeler(
    State(state): State<AppState>,
    _: ApiAdmin,
    JsonBody(body): JsonBody<NewLabelerBody>,
) -> Result<(axum::http::StatusCode, Json<Value>), ApiError> {
    let ttl = invite_ttl(body.invite_hours)?;
    let made = auth::create_labeler(&state.store.write, &body.name, ttl).await?;
    Ok((
        axum::http::StatusCode::CREATED,
        Json(json!({
            "labeler": made.labeler,
            "invite_path": format!("/join/{}", made.invite),
        })),
    ))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct NewTokenBody {
    name: String,
    role: Role,
    /// Hours until the token stops working (default: until revoked).
    #[serde(default)]
    expires_hours: Option<u64>,
}

async fn create_token(
    State(state): State<AppState>,
    _: ApiAdmin,
    JsonBody(body): JsonBody<NewTokenBody>,
) -> Result<(axum::http::StatusCode, Json<Value>), ApiError> {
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
        Json(json!({"name": body.name.trim(), "role": body.role, "token": token})),
    ))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct NameBody {
    name: String,
}

async fn list_tokens(
    State(state): State<AppState>,
    _: ApiAdmin,
) -> Result<Json<Vec<auth::TokenInfo>>, ApiError> {
    Ok(Json(auth::tokens(&state.store.read).await?))
}

/// Revokes the live tokens named `name`: their next request gets 401.
async fn revoke_token(
    State(state): State<AppState>,
    _: ApiAdmin,
    JsonBody(body): JsonBody<NameBody>,
) -> Result<Json<Value>, ApiError> {
    let n = auth::revoke_token(&state.store.write, &body.name).await?;
    state.access_changed();
    if n == 0 {
        return Err(ApiError::not_found(format!(
            "no live token named {:?}",
            body.name
        )));
    }
    Ok(Json(json!({"name": body.name, "revoked": n})))
}

/// Disables a labeler and ends their sessions: their next request gets 401.
async fn disable_labeler(
    State(state): State<AppState>,
    _: ApiAdmin,
    JsonBody(body): JsonBody<NameBody>,
) -> Result<Json<Value>, ApiError> {
    let found = auth::disable_labeler(&state.store.write, &body.name).await?;
    state.access_changed();
    if !found {
        return Err(ApiError::not_found(format!(
            "no labeler named {:?}",
            body.name
        )));
    }
    Ok(Json(json!({"name": body.name, "disabled": true})))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct InviteBody {
    name: String,
    #[serde(default)]
    invite_hours: Option<u64>,
}

/// A new invite link for a labeler (the old one stops working; a disabled labeler is
/// enabled again).
async fn new_invite(
    State(state): State<AppState>,
    _: ApiAdmin,
    JsonBody(body): JsonBody<InviteBody>,
) -> Result<Json<Value>, ApiError> {
    let ttl = invite_ttl(body.invite_hours)?;
    let invite = auth::new_invite(&state.store.write, &body.name, ttl).await?;
    state.access_changed();
    let Some(invite) = invite else {
        return Err(ApiError::not_found(format!(
            "no labeler named {:?}",
            body.name
        )));
    };
    Ok(Json(
        json!({"name": body.name, "invite_path": format!("/join/{invite}")}),
    ))
}

async fn get_stats(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<FilterQuery>,
) -> Result<Json<Value>, ApiError> {
    let counts = stats::counts(&state.store.read).await?;
    let labels = stats::human_labels(&state.store.read, &q.filter()).await?;
    let q = tokio::task::spawn_blocking(move || quality(&labels))
        .await
        .map_err(ApiError::internal)?;
    Ok(Json(
        json!({"counts": counts, "quality": q, "at": now_ms()}),
    ))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ExportQuery {
    #[serde(default = "default_format")]
    format: String,
    #[serde(default = "default_source")]
    source: String,
    labeler: Option<String>,
    since: Option<i64>,
    until: Option<i64>,
    /// Human labels only on pairs whose labels agree at least this much (0..1, majority share).
    min_agreement: Option<f64>,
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
        },
        min_agreement,
    })
}

/// The label selection of `/api/v1/export/trajectories` (the export's, without a format).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TrajectoriesQuery {
    #[serde(default = "default_source")]
    source: String,
    labeler: Option<String>,
    since: Option<i64>,
    until: Option<i64>,
    min_agreement: Option<f64>,
}

/// The trajectories the selected labels name, each once, as one Parquet file (column `id` is
/// what the preference rows of `format=parquet` name).
async fn export_trajectories(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<TrajectoriesQuery>,
) -> Result<Response, ApiError> {
    let sel = selection(&q.source, &q.labeler, q.since, q.until, q.min_agreement)?;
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
async fn export(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<ExportQuery>,
) -> Result<Response, ApiError> {
    let format: ExportFormat = q.format.parse().map_err(ApiError::bad_request)?;
    let sel = selection(&q.source, &q.labeler, q.since, q.until, q.min_agreement)?;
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
