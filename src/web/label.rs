//! The labeling pages: invite links, the labeling page, its queue/answer/undo calls and the
//! videos. Nothing a labeler's browser receives names a pair, a trajectory, a return or the
//! pair's stored order: assignments are opaque random ids and so are their media URLs.

use askama::Template;
use axum::extract::{Path, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{Html, IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};

use super::AppState;
use super::auth::{LabelerPost, LabelerSession, SESSION_COOKIE};
use super::error::{ApiError, JsonBody};
use crate::store::labels::{AssignmentView, Choice, Submission};
use crate::store::{auth, catalog};

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/", get(home))
        .route("/join/{invite}", get(join))
        .route("/label", get(page))
        .route("/label/queue", post(queue))
        .route("/label/answer", post(answer))
        .route("/label/undo", post(undo))
        .route("/media/{assignment}/{file}", get(media))
        .route("/static/label.js", get(label_js))
        .route("/static/style.css", get(style_css))
        .route("/favicon.ico", get(|| async { StatusCode::NO_CONTENT }))
}

#[derive(Template)]
#[template(path = "message.html")]
struct MessagePage<'a> {
    title: &'a str,
    message: &'a str,
}

fn message(status: StatusCode, title: &str, message: &str) -> Response {
    let html = MessagePage { title, message }
        .render()
        .unwrap_or_else(|_| message.to_string());
    (status, Html(html)).into_response()
}

async fn home() -> Response {
    message(
        StatusCode::OK,
        "pairlab",
        "Labelers: open the invite link you were given. Admins: the API is at /api/v1 \
         (see /api/v1/openapi.json).",
    )
}

/// Opens a session for the invite's labeler and sends them to the labeling page.
async fn join(State(state): State<AppState>, Path(invite): Path<String>) -> Response {
    match auth::open_session(&state.store.write, &invite, state.config.session_ttl_ms()).await {
        Ok(Some((secret, _))) => {
            // Opening a session may have pushed out the labeler's oldest.
            state.access_changed();
            let cookie = format!(
                "{SESSION_COOKIE}={secret}; Path=/; HttpOnly; SameSite=Strict; Max-Age={}{}",
                state.config.session_ttl_ms() / 1000,
                if state.config.secure_cookies {
                    "; Secure"
                } else {
                    ""
                }
            );
            let mut r = Redirect::to("/label").into_response();
            if let Ok(v) = HeaderValue::from_str(&cookie) {
                r.headers_mut().insert(header::SET_COOKIE, v);
            }
            r
        }
        Ok(None) => message(
            StatusCode::NOT_FOUND,
            "Unknown invite",
            "This invite link is unknown, expired, replaced by a newer one, or its labeler was disabled; ask for a new one.",
        ),
        Err(e) => ApiError::from(e).into_response(),
    }
}

#[derive(Template)]
#[template(path = "label.html")]
struct LabelPage<'a> {
    name: &'a str,
    csrf: &'a str,
    undo_s: u64,
}

async fn page(
    State(state): State<AppState>,
    session: Result<LabelerSession, ApiError>,
) -> Response {
    let Ok(LabelerSession(s)) = session else {
        return message(
            StatusCode::UNAUTHORIZED,
            "Not signed in",
            "Open the invite link you were given to start labeling.",
        );
    };
    let page = LabelPage {
        name: &s.name,
        csrf: &s.csrf,
        undo_s: state.config.writer.undo_window.as_secs(),
    };
    match page.render() {
        Ok(html) => {
            let mut r = Html(html).into_response();
            r.headers_mut()
                .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
            r
        }
        Err(e) => ApiError::internal(e).into_response(),
    }
}

#[derive(Serialize)]
struct Media {
    video: String,
    poster: String,
}

#[derive(Serialize)]
struct Shown {
    id: String,
    lease_until: i64,
    left: Media,
    right: Media,
}

impl From<AssignmentView> for Shown {
    fn from(a: AssignmentView) -> Self {
        let m = |side: &str| Media {
            video: format!("/media/{}/{side}.mp4", a.id),
            poster: format!("/media/{}/{side}.png", a.id),
        };
        Shown {
            left: m("left"),
            right: m("right"),
            id: a.id,
            lease_until: a.lease_until,
        }
    }
}

#[derive(Serialize)]
struct Progress {
    done: i64,
    remaining: i64,
}

#[derive(Serialize)]
struct QueueAnswer {
    assignments: Vec<Shown>,
    progress: Progress,
}

/// Done is exact; to go is the open pairs the labeler has not touched plus what they hold,
/// from counts at most a second or two old (exact counting on every answer would read the
/// labeler's whole history each time).
async fn progress(state: &AppState, labeler: i64) -> Result<Progress, ApiError> {
    let open = state.open_pairs().await?;
    let touched = state.touched_open(labeler).await?;
    let catalog::DoneAndHeld { done, held } =
        catalog::done_and_held(&state.store.read, labeler).await?;
    Ok(Progress {
        done,
        remaining: (open - touched).max(0) + held,
    })
}

/// How many assignments a page holds: the current pair and the next, preloaded.
const QUEUE: usize = 2;

/// Leases pairs so the labeler holds [`QUEUE`]; returns what they hold, oldest first.
async fn queue(
    State(state): State<AppState>,
    LabelerPost(s): LabelerPost,
) -> Result<Json<QueueAnswer>, ApiError> {
    let held = state.store.writer.lease(s.labeler, QUEUE).await?;
    Ok(Json(QueueAnswer {
        assignments: held.into_iter().map(Shown::from).collect(),
        progress: progress(&state, s.labeler).await?,
    }))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct AnswerBody {
    assignment: String,
    choice: Choice,
    key: String,
    decision_ms: i64,
}

#[derive(Serialize)]
struct AnswerReply {
    assignment: String,
    choice: Choice,
    replayed: bool,
    /// What the labeler holds now, topped up: the page goes straight on to the next.
    assignments: Vec<Shown>,
    progress: Progress,
}

/// Records an answer; replies only once it is on disk.
async fn answer(
    State(state): State<AppState>,
    LabelerPost(s): LabelerPost,
    JsonBody(body): JsonBody<AnswerBody>,
) -> Result<Json<AnswerReply>, ApiError> {
    if body.assignment.len() != 32 || !body.assignment.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(ApiError::bad_request(format!(
            "assignment must be a 32-character hex id, got {:?}",
            body.assignment
        )));
    }
    if body.key.is_empty() || body.key.chars().count() > 32 {
        return Err(ApiError::bad_request("key must be 1 to 32 characters"));
    }
    if !(0..=86_400_000).contains(&body.decision_ms) {
        return Err(ApiError::bad_request(format!(
            "decision_ms must be between 0 and 86400000, got {}",
            body.decision_ms
        )));
    }
    let (receipt, held) = state
        .store
        .writer
        .submit(
            s.labeler,
            Submission {
                assignment: body.assignment,
                choice: body.choice,
                key: body.key,
                decision_ms: body.decision_ms,
            },
            QUEUE,
        )
        .await?;
    Ok(Json(AnswerReply {
        assignment: receipt.assignment,
        choice: receipt.choice,
        replayed: receipt.replayed,
        assignments: held.into_iter().map(Shown::from).collect(),
        progress: progress(&state, s.labeler).await?,
    }))
}

#[derive(Serialize)]
struct UndoReply {
    assignment: Shown,
    progress: Progress,
}

async fn undo(
    State(state): State<AppState>,
    LabelerPost(s): LabelerPost,
) -> Result<Json<UndoReply>, ApiError> {
    let a = state.store.writer.undo(s.labeler).await?;
    Ok(Json(UndoReply {
        assignment: a.into(),
        progress: progress(&state, s.labeler).await?,
    }))
}

/// One side's video or poster, with Range support (seeking needs 206 answers).
async fn media(
    State(state): State<AppState>,
    LabelerSession(s): LabelerSession,
    Path((assignment, file)): Path<(String, String)>,
    req: Request,
) -> Result<Response, ApiError> {
    let (side, kind) = file
        .split_once('.')
        .ok_or_else(|| ApiError::not_found(format!("no media {file:?}")))?;
    let left = match side {
        "left" => true,
        "right" => false,
        _ => return Err(ApiError::not_found(format!("no media {file:?}"))),
    };
    if kind != "mp4" && kind != "png" {
        return Err(ApiError::not_found(format!("no media {file:?}")));
    }
    let (video, poster) =
        catalog::assignment_media(&state.store.read, &assignment, s.labeler, left)
            .await?
            .ok_or_else(|| ApiError::not_found(format!("no assignment {assignment} of yours")))?;
    let object = if kind == "mp4" { video } else { poster };
    let path = state.objects.path(&object, kind)?;
    let bytes = tokio::fs::read(&path).await.map_err(ApiError::internal)?;
    let n = super::media::pad_len(&state.media_key, &assignment, &file);
    let body = super::media::padded(bytes, kind, n);
    let mime = if kind == "mp4" {
        "video/mp4"
    } else {
        "image/png"
    };
    Ok(super::media::respond(body, mime, req.headers()))
}

async fn label_js() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/javascript; charset=utf-8")],
        include_str!("../../static/label.js"),
    )
}

async fn style_css() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/css; charset=utf-8")],
        include_str!("../../static/style.css"),
    )
}
