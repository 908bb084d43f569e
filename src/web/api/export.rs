//! The dataset out: preferences in pairlab JSON lines, JSONL views or Parquet, and the trajectories.

use axum::body::{Body, Bytes};
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use utoipa::IntoParams;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::project_id;
use crate::data::export::ExportFormat;
use crate::project::dataset::{self, Selection, Sources};
use crate::store::stats::LabelFilter;
use crate::web::AppState;
use crate::web::auth::ApiReader;
use crate::web::error::{ApiError, Errors};
use crate::web::query::{MinAgreement, Params, parsed};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(export))
        .routes(routes!(export_trajectories))
}

#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ExportQuery {
    /// `pairlab`, `chosen-rejected` (alias `trl`), `soft` or `parquet` (docs/formats.md).
    #[serde(default = "default_format", deserialize_with = "parsed")]
    #[param(value_type = String, default = "pairlab")]
    format: ExportFormat,
    /// `human`, `synthetic` or `both`.
    #[serde(default, deserialize_with = "parsed")]
    #[param(value_type = String, default = "human")]
    source: Sources,
    labeler: Option<String>,
    since: Option<i64>,
    until: Option<i64>,
    /// Human labels only on pairs whose labels agree at least this much (0..1, majority share).
    #[param(value_type = Option<f64>, minimum = 0, maximum = 1)]
    min_agreement: Option<MinAgreement>,
    /// A project's name: only its labels.
    project: Option<String>,
    /// Keep excluded labels in (default false: left out, and reported in the
    /// `X-Pairlab-Excluded-*` headers).
    #[serde(default)]
    include_excluded: bool,
}

fn default_format() -> ExportFormat {
    ExportFormat::Pairlab
}

fn selection(
    sources: Sources,
    labeler: &Option<String>,
    since: Option<i64>,
    until: Option<i64>,
    min_agreement: Option<MinAgreement>,
    project: Option<i64>,
    include_excluded: bool,
) -> Selection {
    Selection {
        sources,
        filter: LabelFilter {
            labeler: labeler.clone(),
            since,
            until,
            project,
            pair: None,
            upto: None,
        },
        min_agreement: min_agreement.map(|a| a.0),
        include_excluded,
    }
}

/// At most this many excluded label ids go in `X-Pairlab-Excluded-Ids` (a header has to stay
/// small; `GET /api/v1/exclusions` lists them all).
const IDS_IN_HEADER: usize = 1000;

/// `s` percent-encoded (all but RFC 3986's unreserved characters), for a header value.
fn percent(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'.' | b'_' | b'~' => {
                (b as char).to_string()
            }
            b => format!("%{b:02X}"),
        })
        .collect()
}

/// What the exclusions left out, as response headers (docs/formats.md): the count, the count
/// per labeler (`name=n&...`, names percent-encoded) and the label ids (comma-separated; left
/// out beyond [`IDS_IN_HEADER`]).
fn excluded_headers(e: &dataset::Excluded, r: &mut Response) {
    let h = r.headers_mut();
    let mut put = |name: &'static str, v: String| {
        if let Ok(v) = axum::http::HeaderValue::from_str(&v) {
            h.insert(name, v);
        }
    };
    put("x-pairlab-excluded-labels", e.labels.to_string());
    let per: Vec<String> = e
        .by_labeler
        .iter()
        .map(|(l, n)| format!("{}={n}", percent(l)))
        .collect();
    put("x-pairlab-excluded-by-labeler", per.join("&"));
    if e.label_ids.len() <= IDS_IN_HEADER {
        let ids: Vec<String> = e.label_ids.iter().map(i64::to_string).collect();
        put("x-pairlab-excluded-ids", ids.join(","));
    }
}

/// The label selection of `/api/v1/export/trajectories` (the export's, without a format).
#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct TrajectoriesQuery {
    /// `human`, `synthetic` or `both`.
    #[serde(default, deserialize_with = "parsed")]
    #[param(value_type = String, default = "human")]
    source: Sources,
    labeler: Option<String>,
    since: Option<i64>,
    until: Option<i64>,
    #[param(value_type = Option<f64>, minimum = 0, maximum = 1)]
    min_agreement: Option<MinAgreement>,
    /// A project's name: only its labels.
    project: Option<String>,
    /// Keep excluded labels in (default false).
    #[serde(default)]
    include_excluded: bool,
}

/// The trajectories the selected labels name, each once, as one Parquet file (column `id` is
/// what the preference rows of `format=parquet` name).
/// Refused (the error names which): no labels selected, labels of several envs, or a bad parameter.
#[utoipa::path(
    get,
    path = "/api/v1/export/trajectories",
    tag = "api",
    security(("bearer" = [])),
    params(TrajectoriesQuery),
    responses(
        (status = 200, description = "the trajectories, each once, a Parquet file with an id column (docs/formats.md)", content_type = "application/vnd.apache.parquet", body = inline(crate::web::openapi::Binary)),
        Errors
    )
)]
async fn export_trajectories(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<TrajectoriesQuery>,
) -> Result<Response, ApiError> {
    let sel = selection(
        q.source,
        &q.labeler,
        q.since,
        q.until,
        q.min_agreement,
        project_id(&state, q.project.as_deref()).await?,
        q.include_excluded,
    );
    let chosen = dataset::select(&state.store.read, &sel).await?;
    let mut r = parquet_file(state.objects.clone(), chosen.items, true).await?;
    excluded_headers(&chosen.excluded, &mut r);
    Ok(r)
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
            (inline(crate::web::openapi::Binary) = "application/vnd.apache.parquet")
        )),
        Errors
    )
)]
async fn export(
    State(state): State<AppState>,
    _: ApiReader,
    Params(q): Params<ExportQuery>,
) -> Result<Response, ApiError> {
    let format = q.format;
    let sel = selection(
        q.source,
        &q.labeler,
        q.since,
        q.until,
        q.min_agreement,
        project_id(&state, q.project.as_deref()).await?,
        q.include_excluded,
    );
    let dataset::Chosen { items, excluded } = dataset::select(&state.store.read, &sel).await?;
    if format == ExportFormat::Parquet {
        let mut r = parquet_file(state.objects.clone(), items, false).await?;
        excluded_headers(&excluded, &mut r);
        return Ok(r);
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
    let mut r = (
        [
            (header::CONTENT_TYPE, "application/x-ndjson"),
            (
                header::CONTENT_DISPOSITION,
                "attachment; filename=\"preferences.jsonl\"",
            ),
        ],
        Body::from_stream(stream),
    )
        .into_response();
    excluded_headers(&excluded, &mut r);
    Ok(r)
}
