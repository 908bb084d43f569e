//! The admin page (`/admin`) and its script. The page is a client of the API (admin bearer
//! token, kept in the tab's sessionStorage): no cookie, so no CSRF surface. What it calls,
//! the jobs, artifacts and results, is in web/api/ as any other resource.

use askama::Template;
use axum::http::header;
use axum::response::{Html, IntoResponse, Response};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::error::{ApiError, Errors};

/// The page and its script, each route served and described by one `routes!`.
pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(page))
        .routes(routes!(admin_js))
}

#[derive(Template)]
#[template(path = "admin.html")]
struct AdminPage;

/// The admin page (it asks for an admin token and calls the API with it).
#[utoipa::path(
    get,
    path = "/admin",
    operation_id = "admin_page",
    tag = "pages",
    responses(
        (status = 200, description = "the admin page", content_type = "text/html", body = String),
        Errors
    )
)]
async fn page() -> Response {
    match AdminPage.render() {
        Ok(h) => Html(h).into_response(),
        Err(e) => ApiError::internal(e).into_response(),
    }
}

/// The admin page's script.
#[utoipa::path(
    get,
    path = "/static/admin.js",
    tag = "pages",
    responses((status = 200, description = "JavaScript", content_type = "text/javascript", body = String))
)]
async fn admin_js() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/javascript; charset=utf-8")],
        include_str!("../../static/admin.js"),
    )
}
