//! API tokens: made, listed (never a secret) and revoked.

use axum::Json;
use axum::extract::State;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::NameBody;
use crate::store::auth::{self, Role};
use crate::web::AppState;
use crate::web::auth::ApiAdmin;
use crate::web::error::{ApiError, Errors, JsonBody};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list_tokens, create_token))
        .routes(routes!(revoke_token))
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
        Errors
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

#[utoipa::path(
    get,
    path = "/api/v1/tokens",
    tag = "api",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "every token (never a secret)", body = Vec<auth::TokenInfo>),
        Errors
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
        Errors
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
