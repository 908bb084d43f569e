//! The event stream: server-sent events of jobs, label counts and loops (`web::events`).

use std::convert::Infallible;

use axum::extract::State;
use axum::response::sse::{Event as Sse, KeepAlive};
use futures_util::Stream;
use tokio::sync::broadcast::error::RecvError;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::web::AppState;
use crate::web::auth::ApiReader;
use crate::web::error::Errors;
use crate::web::events::Event;

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(events))
}

/// Server-sent events (`text/event-stream`): `job` (a job queued, moving or ended: id, kind,
/// state, progress, stage), `labels` (a project's live label count), `round` (a loop's round
/// began, changed stage or ended, with its outcome), `loop` (a loop's state), each `data` one
/// JSON object with its `type`; `lagged` when this client fell behind and missed some (reload
/// what it shows). Changes are looked for every second; the first events after connecting
/// describe what is live now. A comment line keeps the connection alive every 15 s.
#[utoipa::path(
    get,
    path = "/api/v1/events",
    tag = "jobs",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "the event stream", content_type = "text/event-stream", body = Event),
        Errors
    )
)]
async fn events(
    State(state): State<AppState>,
    _: ApiReader,
) -> axum::response::sse::Sse<impl Stream<Item = Result<Sse, Infallible>>> {
    let (rx, stop) = state.events.subscribe();
    let stream = futures_util::stream::unfold((rx, stop), |(mut rx, mut stop)| async move {
        if *stop.borrow() {
            return None;
        }
        let next = tokio::select! {
            _ = stop.changed() => return None,
            r = rx.recv() => r,
        };
        let sse = match next {
            Ok(e) => Sse::default()
                .event(e.name())
                .json_data(&e)
                .unwrap_or_else(|_| Sse::default().event("lagged").data("0")),
            Err(RecvError::Lagged(n)) => Sse::default().event("lagged").data(n.to_string()),
            Err(RecvError::Closed) => return None,
        };
        Some((Ok(sse), (rx, stop)))
    });
    axum::response::sse::Sse::new(stream).keep_alive(KeepAlive::default())
}
