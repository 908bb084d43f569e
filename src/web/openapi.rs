//! The OpenAPI 3.1 document of every route the server serves (the API under `/api/v1`, the
//! labeling calls, the pages and the media), generated from the code: each handler carries a
//! `#[utoipa::path]` and is registered through `utoipa_axum::routes!`, so a route is served and
//! described by the same line ([`super::routes`]), and its request and response types derive
//! `ToSchema`. Served at `/api/v1/openapi.json`.

use std::sync::OnceLock;

use axum::http::header;
use axum::response::IntoResponse;
use utoipa::openapi::security::{ApiKey, ApiKeyValue, HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::openapi::{RefOr, Schema};
use utoipa::{Modify, OpenApi, PartialSchema, ToSchema};

use super::auth::SESSION_COOKIE;
use crate::jobs::defaults;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "pairlab API",
        version = "1",
        description = "Preference labels for robot trajectories, jobs that learn from them, and their results. See docs/api.md."
    ),
    modifiers(&Schemes),
    components(schemas(super::error::ErrorBody)),
    tags(
        (name = "api", description = "labels, pairs, trajectories, labelers, tokens, statistics and exports (bearer token)"),
        (name = "jobs", description = "jobs that learn from the labels, their artifacts and the results table (bearer token)"),
        (name = "uploads", description = "checkpoints and trajectory files brought in (admin bearer token)"),
        (name = "label", description = "the labeling page's calls (session cookie and X-CSRF-Token)"),
        (name = "media", description = "the videos and posters of a labeler's assignments (session cookie)"),
        (name = "pages", description = "HTML pages, their scripts and style sheet, and the invite link")
    )
)]
pub struct ApiDoc;

/// The security schemes the operations name: `bearer` (API tokens) and `pairlab_session`
/// (the labeler session cookie an invite link opens).
struct Schemes;

/// The name of the cookie scheme, the cookie's own name: the labeling operations'
/// `security(("pairlab_session" = []))` must spell it so (a unit test checks).
pub const SESSION_SCHEME: &str = "pairlab_session";

impl Modify for Schemes {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some("an API token (role reader or admin)"))
                    .build(),
            ),
        );
        components.add_security_scheme(
            SESSION_SCHEME,
            SecurityScheme::ApiKey(ApiKey::Cookie(ApiKeyValue::with_description(
                SESSION_COOKIE,
                "a labeler session, opened by the labeler's invite link (GET /join/{invite}); \
                 POSTs also carry the session's CSRF token in X-CSRF-Token",
            ))),
        );
    }
}

/// The document, as built from the routes (once per process).
pub fn document() -> &'static utoipa::openapi::OpenApi {
    static DOC: OnceLock<utoipa::openapi::OpenApi> = OnceLock::new();
    DOC.get_or_init(|| super::routes(0).split_for_parts().1)
}

/// This document.
#[utoipa::path(
    get,
    path = "/api/v1/openapi.json",
    tag = "api",
    responses((status = 200, description = "the OpenAPI 3.1 document", body = Object))
)]
pub(super) async fn openapi() -> impl IntoResponse {
    static JSON: OnceLock<String> = OnceLock::new();
    let json = JSON.get_or_init(|| {
        document()
            .to_pretty_json()
            .expect("the document serialises")
    });
    ([(header::CONTENT_TYPE, "application/json")], json.as_str())
}

/// A file's bytes as they are (`{"type": "string", "format": "binary"}`): a video, a poster,
/// a Parquet file, an upload, an artifact's file. (`Vec<u8>`'s own schema, an array of
/// integers, would describe a JSON array, which none of these bodies is.)
pub struct Binary;

impl ToSchema for Binary {}

impl PartialSchema for Binary {
    fn schema() -> RefOr<Schema> {
        use utoipa::openapi::schema::{KnownFormat, ObjectBuilder, SchemaFormat, Type};
        ObjectBuilder::new()
            .schema_type(Type::String)
            .format(Some(SchemaFormat::KnownFormat(KnownFormat::Binary)))
            .into()
    }
}

/// `POST /api/v1/jobs`'s body: `{"kind": ..., "params": {...}}`. Its schema is built from
/// [`defaults`], the same table the job parser and the admin form use: one alternative per
/// kind, whose params may name only that kind's parameters, each typed as its default is.
pub struct JobRequest;

impl ToSchema for JobRequest {}

impl PartialSchema for JobRequest {
    fn schema() -> RefOr<Schema> {
        use utoipa::openapi::schema::{
            AdditionalProperties, AllOfBuilder, ObjectBuilder, OneOfBuilder, Type,
        };
        let kinds = defaults();
        let kinds = kinds.as_object().expect("defaults() is an object per kind");
        let mut one_of = OneOfBuilder::new();
        for (kind, params) in kinds {
            let mut p = ObjectBuilder::new()
                .schema_type(Type::Object)
                .additional_properties(Some(AdditionalProperties::<Schema>::FreeForm(false)));
            for (name, default) in params.as_object().into_iter().flatten() {
                p = p.property(name, typed_like(default));
            }
            one_of = one_of.item(
                ObjectBuilder::new()
                    .schema_type(Type::Object)
                    .title(Some(kind.as_str()))
                    .property(
                        "kind",
                        ObjectBuilder::new()
                            .schema_type(Type::String)
                            .enum_values(Some([kind.as_str()])),
                    )
                    .property("params", p)
                    .required("kind"),
            );
        }
        let outer = ObjectBuilder::new()
            .schema_type(Type::Object)
            .description(Some(
                "a job: its kind and parameters (missing parameters take the defaults of GET /api/v1/jobs/defaults)",
            ))
            .property(
                "kind",
                ObjectBuilder::new()
                    .schema_type(Type::String)
                    .enum_values(Some(kinds.keys().map(String::as_str))),
            )
            .property("params", ObjectBuilder::new().schema_type(Type::Object))
            .required("kind");
        RefOr::T(Schema::AllOf(
            AllOfBuilder::new().item(outer).item(one_of).build(),
        ))
    }
}

/// A schema accepting values of the JSON type of `default` (any value where the default is
/// null: an optional parameter).
fn typed_like(default: &serde_json::Value) -> utoipa::openapi::schema::Object {
    use serde_json::Value::*;
    use utoipa::openapi::schema::{ObjectBuilder, SchemaType, Type};
    let t = match default {
        Null => {
            return ObjectBuilder::new()
                .schema_type(SchemaType::AnyValue)
                .build();
        }
        Bool(_) => Type::Boolean,
        Number(n) if n.is_f64() => Type::Number,
        Number(_) => Type::Integer,
        String(_) => Type::String,
        Array(_) => Type::Array,
        Object(_) => Type::Object,
    };
    ObjectBuilder::new()
        .schema_type(t)
        .default(Some(default.clone()))
        .build()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_security_requirement_names_a_scheme_of_the_document() {
        assert_eq!(
            SESSION_SCHEME, SESSION_COOKIE,
            "the scheme is named after the cookie"
        );
        let doc = serde_json::to_value(document()).unwrap();
        let schemes = doc["components"]["securitySchemes"].as_object().unwrap();
        assert_eq!(
            schemes[SESSION_SCHEME],
            serde_json::json!({
                "type": "apiKey",
                "in": "cookie",
                "name": SESSION_COOKIE,
                "description": schemes[SESSION_SCHEME]["description"],
            })
        );
        let mut named = std::collections::BTreeSet::new();
        for (path, item) in doc["paths"].as_object().unwrap() {
            for (method, op) in item.as_object().unwrap() {
                for req in op["security"].as_array().into_iter().flatten() {
                    for name in req.as_object().unwrap().keys() {
                        assert!(schemes.contains_key(name), "{method} {path}: {name}");
                        named.insert(name.clone());
                    }
                }
            }
        }
        assert_eq!(
            named.len(),
            schemes.len(),
            "every scheme is used: {named:?}"
        );
    }
}
