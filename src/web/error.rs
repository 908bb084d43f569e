//! One error type for every handler; it owns the mapping to HTTP status codes. Every error
//! answers JSON `{"error": {"code": ..., "message": ...}}` naming the problem.
//!
//! A failure of the server itself (code `internal`, status 500) is the exception: its cause
//! (database paths, SQL, file names) is for the operator, not for whoever sent the request. The
//! full cause chain goes to the log under a short random reference, and the client gets only
//! `internal error (ref 3f9a01c2); the server log has the details`, which is enough to find it.
//!
//! Contention is not a failure: a database that stayed busy with other writes through the
//! store's retries answers 503 `busy` with `Retry-After`, never 500.

use axum::Json;
use axum::extract::FromRequest;
use axum::extract::rejection::JsonRejection;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};

use crate::data::objects::ObjectError;
use crate::store::StoreError;
use crate::store::labels::LabelError;

#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        ApiError {
            status,
            code,
            message: message.into(),
        }
    }
    pub fn bad_request(message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "bad_request", message)
    }
    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, "not_found", message)
    }
    pub fn unauthorized(message: impl Into<String>) -> Self {
        Self::new(StatusCode::UNAUTHORIZED, "unauthorized", message)
    }
    pub fn forbidden(message: impl Into<String>) -> Self {
        Self::new(StatusCode::FORBIDDEN, "forbidden", message)
    }
    /// A failure of the server: `cause` and its whole source chain are logged under a fresh
    /// reference; the client sees only the reference (see the module's doc).
    pub fn internal(cause: impl std::error::Error) -> Self {
        Self::logged(cause_chain(&cause))
    }

    /// [`ApiError::internal`] for a cause that is only a message.
    pub fn internal_message(cause: impl std::fmt::Display) -> Self {
        Self::logged(cause.to_string())
    }

    fn logged(cause: String) -> Self {
        let mut id = [0u8; 4];
        rand::RngCore::fill_bytes(&mut rand::rng(), &mut id);
        let reference = hex::encode(id);
        tracing::error!(reference = %reference, "internal error (ref {reference}): {cause}");
        Self::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            format!("internal error (ref {reference}); the server log has the details"),
        )
    }
}

/// `e: its source: the source's source: ...`, each link once (an error whose message already
/// ends with its source's, as `thiserror`'s `{0}` with `#[from]` makes, does not repeat it).
fn cause_chain(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut next = e.source();
    while let Some(s) = next {
        let m = s.to_string();
        if !out.ends_with(&m) {
            out.push_str(": ");
            out.push_str(&m);
        }
        next = s.source();
    }
    out
}

/// The error responses every route may give, declared once for the OpenAPI document (each
/// handler's `responses(..., Errors)`); which refusals a route makes is in its description.
/// Never built: handlers answer with [`ApiError`], whose body is [`ErrorBody`].
#[derive(utoipa::IntoResponses)]
#[allow(
    dead_code,
    reason = "a description for the OpenAPI document, never built"
)]
pub enum Errors {
    /// refused: the error names the problem
    #[response(status = "4XX")]
    Refused(ErrorBody),
    /// a server failure (a reference into its log)
    #[response(status = "5XX")]
    Failed(ErrorBody),
}

/// What every error answers (the OpenAPI document's `ErrorBody`).
#[derive(serde::Serialize, utoipa::ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(serde::Serialize, utoipa::ToSchema)]
pub struct ErrorDetail {
    /// A stable machine-readable code, e.g. `bad_request`, `not_found`, `bad_job`.
    pub code: String,
    /// What was wrong, naming the parameter or value.
    pub message: String,
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code.to_string(),
                message: self.message,
            },
        };
        let mut r = (self.status, Json(body)).into_response();
        if self.status == StatusCode::SERVICE_UNAVAILABLE {
            r.headers_mut()
                .entry(axum::http::header::RETRY_AFTER)
                .or_insert(axum::http::HeaderValue::from_static(RETRY_AFTER_SECS));
        }
        r
    }
}

/// What a 503 tells the client to wait before trying again, in seconds.
pub const RETRY_AFTER_SECS: &str = "1";

impl From<LabelError> for ApiError {
    fn from(e: LabelError) -> Self {
        let (status, code) = match &e {
            LabelError::NoSuchAssignment(_) => (StatusCode::NOT_FOUND, "no_such_assignment"),
            LabelError::Foreign(_) => (StatusCode::FORBIDDEN, "foreign_assignment"),
            LabelError::Expired(_) => (StatusCode::GONE, "lease_expired"),
            LabelError::AlreadyAnswered { .. } => (StatusCode::CONFLICT, "already_answered"),
            LabelError::NothingToUndo { .. } => (StatusCode::CONFLICT, "nothing_to_undo"),
            LabelError::Internal(_) => return ApiError::internal(e),
            LabelError::Busy(_) => (StatusCode::SERVICE_UNAVAILABLE, "busy"),
        };
        ApiError::new(status, code, e.to_string())
    }
}

impl From<crate::store::exclusions::ExclusionError> for ApiError {
    fn from(e: crate::store::exclusions::ExclusionError) -> Self {
        use crate::store::exclusions::ExclusionError as E;
        let (status, code) = match &e {
            E::UnknownLabeler(_) => (StatusCode::NOT_FOUND, "no_such_labeler"),
            E::UnknownLabel(_) => (StatusCode::NOT_FOUND, "no_such_label"),
            E::LabelUndone(_) => (StatusCode::CONFLICT, "label_undone"),
            E::OtherProject { .. } => (StatusCode::CONFLICT, "other_project"),
            E::AlreadyExcluded(..) => (StatusCode::CONFLICT, "already_excluded"),
            E::NotExcluded(_) => (StatusCode::CONFLICT, "not_excluded"),
            E::ReasonTooLong(_) => (StatusCode::BAD_REQUEST, "bad_request"),
            E::Store(_) => {
                let E::Store(s) = e else { unreachable!() };
                return s.into();
            }
        };
        ApiError::new(status, code, e.to_string())
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::Invalid(m) => ApiError::bad_request(m),
            e if e.is_busy() => {
                tracing::warn!("answered 503: {e}");
                let message = match e {
                    StoreError::Busy(m) => m,
                    _ => "the database is busy with other writes; nothing was changed, try again"
                        .to_string(),
                };
                ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "busy", message)
            }
            e => ApiError::internal(e),
        }
    }
}

impl From<ObjectError> for ApiError {
    fn from(e: ObjectError) -> Self {
        ApiError::internal(e)
    }
}

/// `Json<T>` whose rejections (malformed JSON, a missing or mistyped field, a body too large,
/// no JSON content type) are [`ApiError`]s that say what was wrong.
#[derive(FromRequest)]
#[from_request(via(Json), rejection(ApiError))]
pub struct JsonBody<T>(pub T);

impl From<JsonRejection> for ApiError {
    fn from(r: JsonRejection) -> Self {
        let status = r.status();
        let code = match status {
            StatusCode::PAYLOAD_TOO_LARGE => "body_too_large",
            StatusCode::UNSUPPORTED_MEDIA_TYPE => "not_json",
            _ => "bad_body",
        };
        ApiError::new(status, code, r.body_text())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("reading /secret/path/db.sqlite")]
    struct Outer(#[source] std::io::Error);

    #[test]
    fn internal_errors_tell_the_client_only_a_reference() {
        let e = ApiError::internal(Outer(std::io::Error::other("disk on fire")));
        assert_eq!(e.status, StatusCode::INTERNAL_SERVER_ERROR);
        assert_eq!(e.code, "internal");
        assert!(!e.message.contains("secret") && !e.message.contains("fire"));
        let reference = e
            .message
            .strip_prefix("internal error (ref ")
            .and_then(|m| m.strip_suffix("); the server log has the details"))
            .unwrap_or_else(|| panic!("{}", e.message));
        assert!(reference.len() == 8 && reference.chars().all(|c| c.is_ascii_hexdigit()));
        let again = ApiError::internal_message("x");
        assert_ne!(again.message, e.message, "a fresh reference each time");
    }

    #[test]
    fn contention_is_a_503_with_retry_after() {
        let e = ApiError::from(StoreError::Busy("disabling labeler \"ann\": busy".into()));
        assert_eq!(
            (e.status, e.code),
            (StatusCode::SERVICE_UNAVAILABLE, "busy")
        );
        assert!(e.message.contains("disabling labeler"), "{}", e.message);
        let r = e.into_response();
        assert_eq!(r.status(), StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(r.headers()["retry-after"], RETRY_AFTER_SECS);
        // Any other store failure stays a 500 with only a reference.
        let e = ApiError::from(StoreError::WriterGone);
        assert_eq!(e.status, StatusCode::INTERNAL_SERVER_ERROR);
    }

    #[test]
    fn the_log_gets_the_whole_chain_once() {
        let chain = cause_chain(&Outer(std::io::Error::other("disk on fire")));
        assert_eq!(chain, "reading /secret/path/db.sqlite: disk on fire");
        // thiserror's "database: {0}" with #[from] already holds its source's text.
        let e = StoreError::Invalid("x".into());
        assert_eq!(cause_chain(&e), "x");
    }
}
