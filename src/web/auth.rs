//! Who may call what, as extractors: a handler's signature says it. Labeler pages need a
//! session cookie (opened by an invite link); their POSTs also carry the session's CSRF token
//! in `X-CSRF-Token`; the API needs a bearer token of the right role.

use axum::extract::FromRequestParts;
use axum::http::header::{AUTHORIZATION, COOKIE};
use axum::http::request::Parts;
use subtle::ConstantTimeEq;

use super::AppState;
use super::error::ApiError;
use crate::store::auth::{self, Role, Session};

pub const SESSION_COOKIE: &str = "pairlab_session";
pub const CSRF_HEADER: &str = "x-csrf-token";

fn cookie<'a>(parts: &'a Parts, name: &str) -> Option<&'a str> {
    cookie_in(&parts.headers, name)
}

/// The value of cookie `name` among `headers`' `Cookie` headers.
pub fn cookie_in<'a>(headers: &'a axum::http::HeaderMap, name: &str) -> Option<&'a str> {
    headers
        .get_all(COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == name)
        .map(|(_, v)| v)
}

/// A labeler with a live session (any method).
pub struct LabelerSession(pub Session);

impl FromRequestParts<AppState> for LabelerSession {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        let secret = cookie(parts, SESSION_COOKIE).ok_or_else(|| {
            ApiError::unauthorized("no labeler session: open your invite link (/join/...) first")
        })?;
        state
            .session(secret)
            .await?
            .map(LabelerSession)
            .ok_or_else(|| {
                ApiError::unauthorized(
                    "the labeler session has expired or is unknown: open your invite link again",
                )
            })
    }
}

/// A labeler's state-changing request: a session plus its CSRF token in `X-CSRF-Token`.
pub struct LabelerPost(pub Session);

impl FromRequestParts<AppState> for LabelerPost {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        let LabelerSession(s) = LabelerSession::from_request_parts(parts, state).await?;
        let sent = parts
            .headers
            .get(CSRF_HEADER)
            .and_then(|v| v.to_str().ok())
            .ok_or_else(|| ApiError::forbidden("missing X-CSRF-Token header"))?;
        if !bool::from(sent.as_bytes().ct_eq(s.csrf.as_bytes())) {
            return Err(ApiError::forbidden(
                "X-CSRF-Token does not match the session",
            ));
        }
        Ok(LabelerPost(s))
    }
}

async fn bearer_role(parts: &Parts, state: &AppState) -> Result<Role, ApiError> {
    let value = parts
        .headers
        .get(AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .ok_or_else(|| ApiError::unauthorized("missing Authorization: Bearer <token>"))?;
    let token = value.strip_prefix("Bearer ").ok_or_else(|| {
        ApiError::unauthorized("the Authorization header must be 'Bearer <token>'")
    })?;
    auth::token_role(&state.store.read, token.trim())
        .await?
        .ok_or_else(|| ApiError::unauthorized("unknown or revoked API token"))
}

/// Any API token (reader or admin): read access.
pub struct ApiReader;

impl FromRequestParts<AppState> for ApiReader {
    type Rejection = ApiError;
    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        bearer_role(parts, state).await.map(|_| ApiReader)
    }
}

/// An admin token.
pub struct ApiAdmin;

impl FromRequestParts<AppState> for ApiAdmin {
    type Rejection = ApiError;
    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        match bearer_role(parts, state).await? {
            Role::Admin => Ok(ApiAdmin),
            Role::Reader => Err(ApiError::forbidden("this needs an admin token")),
        }
    }
}

/// An admin token, with its name: for changes that record who made them (exclusions).
pub struct ApiAdminNamed(pub String);

impl FromRequestParts<AppState> for ApiAdminNamed {
    type Rejection = ApiError;
    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        let value = parts
            .headers
            .get(AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .ok_or_else(|| ApiError::unauthorized("missing Authorization: Bearer <token>"))?;
        let token = value.strip_prefix("Bearer ").ok_or_else(|| {
            ApiError::unauthorized("the Authorization header must be 'Bearer <token>'")
        })?;
        match auth::token_who(&state.store.read, token.trim()).await? {
            None => Err(ApiError::unauthorized("unknown or revoked API token")),
            Some((Role::Admin, name)) => Ok(ApiAdminNamed(name)),
            Some((Role::Reader, _)) => Err(ApiError::forbidden("this needs an admin token")),
        }
    }
}
