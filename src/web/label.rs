//! The labeling pages: invite links, the labeling page, its queue/answer/undo calls and the
//! videos. Nothing a labeler's browser receives names a pair, a trajectory, a return or the
//! pair's stored order: assignments are opaque random ids and so are their media URLs.
//!
//! Every route is in the OpenAPI document (tags `pages`, `label` and `media`), described by
//! its handler's `#[utoipa::path]` and served through `routes!` as the API is: the JSON calls
//! with their schemas, the pages as `text/html`, the labeler session cookie as the
//! `pairlab_session` security scheme.

use askama::Template;
use axum::Json;
use axum::extract::{Path, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{Html, IntoResponse, Redirect, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::{LabelerPost, LabelerSession, SESSION_COOKIE};
use super::error::{ApiError, Errors, JsonBody};
use super::media::{self, MediaFile};
use super::openapi::Binary;
use crate::store::labels::{AssignmentView, Choice, Submission};
use crate::store::projects;
use crate::store::{auth, catalog};

/// The labeling routes, each served and described by one `routes!`.
pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(home))
        .routes(routes!(join))
        .routes(routes!(page))
        .routes(routes!(queue))
        .routes(routes!(answer))
        .routes(routes!(undo))
        .routes(routes!(media))
        .routes(routes!(example_media))
        .routes(routes!(label_js))
        .routes(routes!(style_css))
        .routes(routes!(favicon))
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

/// The front page: where labelers and admins go from here.
#[utoipa::path(
    get,
    path = "/",
    tag = "pages",
    responses((status = 200, description = "an HTML page", content_type = "text/html", body = String))
)]
async fn home() -> Response {
    message(
        StatusCode::OK,
        "pairlab",
        "Labelers: open the invite link you were given. Admins: the API is at /api/v1 \
         (see /api/v1/openapi.json).",
    )
}

/// Opens a session for the invite's labeler (the `pairlab_session` cookie) and sends them to
/// the labeling page.
#[utoipa::path(
    get,
    path = "/join/{invite}",
    tag = "pages",
    params(("invite" = String, Path, description = "the invite secret of the labeler's invite link")),
    responses(
        (status = 303, description = "a session is open: on to the labeling page", headers(
            ("Location" = String, description = "`/label`"),
            ("Set-Cookie" = String, description = "`pairlab_session=<secret>; Path=/; HttpOnly; SameSite=Strict; Max-Age=<session TTL s>` (`; Secure` when configured)")
        )),
        (status = 404, description = "the invite is unknown, expired, replaced or its labeler disabled (an HTML page)", content_type = "text/html", body = String),
        Errors
    )
)]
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
    project_id: i64,
    project_name: &'a str,
    question: &'a str,
    has_instructions: bool,
    /// The instructions' paragraphs (split at blank lines).
    paragraphs: Vec<&'a str>,
    examples: Vec<ExampleView>,
}

/// An example clip as the page lists it.
struct ExampleView {
    id: i64,
    kind: &'static str,
    caption: String,
}

/// The labeling page (its CSRF token in `<meta name="csrf-token">`).
#[utoipa::path(
    get,
    path = "/label",
    operation_id = "label_page",
    tag = "pages",
    security(("pairlab_session" = [])),
    responses(
        (status = 200, description = "the labeling page", content_type = "text/html", body = String),
        (status = 401, description = "no live session: an HTML page saying to open the invite link", content_type = "text/html", body = String),
        Errors
    )
)]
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
    let project = match projects::by_id(&state.store.read, s.project).await {
        Ok(Some(p)) => p,
        Ok(None) => {
            return ApiError::internal_message(format!("no project {}", s.project)).into_response();
        }
        Err(e) => return ApiError::from(e).into_response(),
    };
    let examples = match projects::examples(&state.store.read, project.id).await {
        Ok(e) => e,
        Err(e) => return ApiError::from(e).into_response(),
    };
    let paragraphs: Vec<&str> = project
        .instructions
        .split("\n\n")
        .map(str::trim)
        .filter(|p| !p.is_empty())
        .collect();
    let page = LabelPage {
        name: &s.name,
        csrf: &s.csrf,
        undo_s: state.config.writer.undo_window.as_secs(),
        project_id: project.id,
        project_name: &project.name,
        question: &project.question,
        has_instructions: !paragraphs.is_empty() || !examples.is_empty(),
        paragraphs,
        examples: examples
            .into_iter()
            .map(|e| ExampleView {
                id: e.id,
                kind: match e.kind {
                    projects::ExampleKind::Good => "good",
                    projects::ExampleKind::Bad => "bad",
                },
                caption: e.caption,
            })
            .collect(),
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

/// One side of an assignment: its media URLs (`GET /media/{assignment}/{file}`).
#[derive(Serialize, ToSchema)]
struct Media {
    /// The side's video, `/media/<assignment>/<side>.mp4`.
    video: String,
    /// The side's poster (a still of the video), `/media/<assignment>/<side>.png`.
    poster: String,
}

/// An assignment as the labeler sees it: an opaque id and two sides.
#[derive(Serialize, ToSchema)]
struct Shown {
    /// The assignment's id (32 hex characters, random: it names no pair).
    id: String,
    /// When the lease ends (ms since the Unix epoch); answers after it are refused.
    lease_until: i64,
    left: Media,
    right: Media,
    /// A segment pair: the steps `[start, end)` of both episodes the clips show (each clip
    /// ends early where its episode did); absent: whole episodes.
    #[serde(skip_serializing_if = "Option::is_none")]
    segment: Option<[i64; 2]>,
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
            segment: a.segment_start.zip(a.segment_end).map(|(s, e)| [s, e]),
            id: a.id,
            lease_until: a.lease_until,
        }
    }
}

/// The labeler's progress.
#[derive(Serialize, ToSchema)]
struct Progress {
    /// Answers the labeler has given.
    done: i64,
    /// Pairs still to go for them (the open pairs they have not touched, plus what they hold).
    remaining: i64,
}

/// What the labeler holds, oldest first, and their progress.
#[derive(Serialize, ToSchema)]
struct QueueAnswer {
    assignments: Vec<Shown>,
    progress: Progress,
}

/// Done is exact; to go is the open pairs the labeler has not touched plus what they hold,
/// from counts at most a second or two old (exact counting on every answer would read the
/// labeler's whole history each time).
async fn progress(state: &AppState, labeler: i64, project: i64) -> Result<Progress, ApiError> {
    let open = state.open_pairs(project).await?;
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
/// Refused (the error names which): no session, a wrong CSRF token.
#[utoipa::path(
    post,
    path = "/label/queue",
    tag = "label",
    security(("pairlab_session" = [])),
    params(CsrfHeader),
    responses(
        (status = 200, description = "the assignments the labeler holds (at most 2: the current and the next), oldest first", body = QueueAnswer),
        Errors
    )
)]
async fn queue(
    State(state): State<AppState>,
    LabelerPost(s): LabelerPost,
) -> Result<Json<QueueAnswer>, ApiError> {
    let held = state.store.writer.lease(s.labeler, QUEUE).await?;
    Ok(Json(QueueAnswer {
        assignments: held.into_iter().map(Shown::from).collect(),
        progress: progress(&state, s.labeler, s.project).await?,
    }))
}

/// The `X-CSRF-Token` header every labeler POST carries: the session's CSRF token, from the
/// labeling page's `<meta name="csrf-token">`.
#[derive(utoipa::IntoParams)]
#[into_params(parameter_in = Header)]
#[allow(dead_code)] // Only its description is used: `LabelerPost` reads the header.
struct CsrfHeader {
    /// The session's CSRF token (the labeling page's `<meta name="csrf-token">`).
    #[param(rename = "X-CSRF-Token")]
    x_csrf_token: String,
}

/// An answer to an assignment the labeler holds.
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct AnswerBody {
    /// The assignment's id (32 hex characters).
    #[schema(pattern = "^[0-9a-fA-F]{32}$")]
    assignment: String,
    choice: Choice,
    /// The key or button that gave the answer: 1 to 32 printable characters (no control,
    /// bidi or other invisible format characters).
    #[schema(min_length = 1, max_length = 32)]
    key: String,
    /// How long the labeler took, in ms (0 to 86400000).
    #[schema(minimum = 0, maximum = 86_400_000)]
    decision_ms: i64,
}

/// An answer's `key` is shown to admins (the labels table, exports): printable text only, so
/// that it can neither hide (a NUL, a zero-width character) nor reorder what is around it (a
/// bidi control), nor break a line or a terminal (a control character).
fn checked_key(key: &str) -> Result<(), String> {
    let n = key.chars().count();
    if n == 0 || n > 32 {
        return Err(format!("key must be 1 to 32 characters, got {n}"));
    }
    // Unicode's Cc (control) and the Cf (format) characters that are invisible or steer
    // layout: soft hyphen, Arabic letter mark, zero-width and joiner characters, directional
    // marks, embeddings, overrides and isolates, invisible operators, the BOM, interlinear
    // annotation; and the line and paragraph separators.
    let unprintable = |c: char| {
        c.is_control()
            || matches!(c,
                '\u{ad}' | '\u{61c}' | '\u{180e}' | '\u{200b}'..='\u{200f}' | '\u{2028}'..='\u{202e}'
                | '\u{2060}'..='\u{206f}' | '\u{feff}' | '\u{fff9}'..='\u{fffb}'
                | '\u{e0000}'..='\u{e007f}')
    };
    match key.chars().find(|&c| unprintable(c)) {
        Some(c) => Err(format!(
            "key must be printable text; it holds U+{:04X}, a control or invisible formatting character",
            c as u32
        )),
        None => Ok(()),
    }
}

/// The answer as recorded, and what the labeler holds now.
#[derive(Serialize, ToSchema)]
struct AnswerReply {
    assignment: String,
    choice: Choice,
    /// The same answer was already recorded (a retry): nothing new was stored.
    replayed: bool,
    /// What the labeler holds now, topped up: the page goes straight on to the next.
    assignments: Vec<Shown>,
    progress: Progress,
}

/// Records an answer; replies only once it is on disk.
/// Refused (the error names which): a bad body, an unknown, foreign, expired or already answered assignment, no session, a wrong CSRF token.
#[utoipa::path(
    post,
    path = "/label/answer",
    tag = "label",
    security(("pairlab_session" = [])),
    params(CsrfHeader),
    request_body = AnswerBody,
    responses(
        (status = 200, description = "the answer is on disk; the labeler's assignments, topped up", body = AnswerReply),
        Errors
    )
)]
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
    checked_key(&body.key).map_err(ApiError::bad_request)?;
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
        progress: progress(&state, s.labeler, s.project).await?,
    }))
}

/// The assignment given back to the labeler by an undo.
#[derive(Serialize, ToSchema)]
struct UndoReply {
    assignment: Shown,
    progress: Progress,
}

/// Takes back the labeler's last answer (within the undo window): its assignment is theirs
/// again, to answer anew.
/// Refused (the error names which): nothing to undo, no session, a wrong CSRF token.
#[utoipa::path(
    post,
    path = "/label/undo",
    tag = "label",
    security(("pairlab_session" = [])),
    params(CsrfHeader),
    responses(
        (status = 200, description = "the answer is taken back; its assignment", body = UndoReply),
        Errors
    )
)]
async fn undo(
    State(state): State<AppState>,
    LabelerPost(s): LabelerPost,
) -> Result<Json<UndoReply>, ApiError> {
    let a = state.store.writer.undo(s.labeler).await?;
    Ok(Json(UndoReply {
        assignment: a.into(),
        progress: progress(&state, s.labeler, s.project).await?,
    }))
}

/// One side's video or poster, with Range support (seeking needs 206 answers).
/// Refused (the error names which): no session, not the labeler's assignment, no such file.
#[utoipa::path(
    get,
    path = "/media/{assignment}/{file}",
    tag = "media",
    security(("pairlab_session" = [])),
    params(
        ("assignment" = String, Path, description = "an assignment the labeler holds or held"),
        ("file" = String, Path, description = "`left.mp4`, `right.mp4` (the videos) or `left.png`, `right.png` (their posters)")
    ),
    responses(
        (status = 200, description = "the file", content(
            (inline(Binary) = "video/mp4"),
            (inline(Binary) = "image/png")
        )),
        (status = 206, description = "the requested range of the file", content(
            (inline(Binary) = "video/mp4"),
            (inline(Binary) = "image/png")
        ), headers(("Content-Range" = String, description = "`bytes <first>-<last>/<length>`"))),
        (status = 416, description = "the range is outside the file", headers(("Content-Range" = String, description = "`bytes */<length>`"))),
        Errors
    )
)]
async fn media(
    State(state): State<AppState>,
    LabelerSession(s): LabelerSession,
    Path((assignment, file)): Path<(String, String)>,
    req: Request,
) -> Result<Response, ApiError> {
    let no_media = || ApiError::not_found(format!("no media {file:?}"));
    let (side, ext) = file.split_once('.').ok_or_else(no_media)?;
    let left = match side {
        "left" => true,
        "right" => false,
        _ => return Err(no_media()),
    };
    let kind = MediaFile::with_extension(ext).ok_or_else(no_media)?;
    let objects = catalog::assignment_media(&state.store.read, &assignment, s.labeler, left)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no assignment {assignment} of yours")))?;
    let n = media::pad_len(&state.media_key, &assignment, &file);
    media::serve(
        &state.objects,
        &kind.of(objects),
        kind,
        Some(n),
        req.headers(),
    )
    .await
}

/// An example clip of the labeler's project (shown with its instructions).
/// Refused (the error names which): no session, not an example of the labeler's project, no such file.
#[utoipa::path(
    get,
    path = "/examples/{id}/{file}",
    tag = "media",
    security(("pairlab_session" = [])),
    params(
        ("id" = i64, Path, description = "an example of the labeler's project"),
        ("file" = String, Path, description = "`video.mp4` or `poster.png`")
    ),
    responses(
        (status = 200, description = "the file", content(
            (inline(Binary) = "video/mp4"),
            (inline(Binary) = "image/png")
        )),
        (status = 206, description = "the requested range of the file", content(
            (inline(Binary) = "video/mp4"),
            (inline(Binary) = "image/png")
        ), headers(("Content-Range" = String, description = "`bytes <first>-<last>/<length>`"))),
        (status = 416, description = "the range is outside the file", headers(("Content-Range" = String, description = "`bytes */<length>`"))),
        Errors
    )
)]
async fn example_media(
    State(state): State<AppState>,
    LabelerSession(s): LabelerSession,
    Path((id, file)): Path<(i64, String)>,
    req: Request,
) -> Result<Response, ApiError> {
    let e = projects::example(&state.store.read, id)
        .await?
        .filter(|e| e.project_id == s.project)
        .ok_or_else(|| ApiError::not_found(format!("no example {id} in your project")))?;
    let kind = MediaFile::named(&file)?;
    let object = kind.of((e.video, e.poster));
    media::serve(&state.objects, &object, kind, None, req.headers()).await
}

/// The labeling page's script.
#[utoipa::path(
    get,
    path = "/static/label.js",
    tag = "pages",
    responses((status = 200, description = "JavaScript", content_type = "text/javascript", body = String))
)]
async fn label_js() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/javascript; charset=utf-8")],
        include_str!("../../static/label.js"),
    )
}

/// The pages' style sheet.
#[utoipa::path(
    get,
    path = "/static/style.css",
    tag = "pages",
    responses((status = 200, description = "CSS", content_type = "text/css", body = String))
)]
async fn style_css() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/css; charset=utf-8")],
        include_str!("../../static/style.css"),
    )
}

/// No icon: an empty answer, so browsers stop asking.
#[utoipa::path(
    get,
    path = "/favicon.ico",
    tag = "pages",
    responses((status = 204, description = "no icon"))
)]
async fn favicon() -> StatusCode {
    StatusCode::NO_CONTENT
}
