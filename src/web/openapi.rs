//! The OpenAPI 3.1 document of `/api/v1`, generated from the code: each API handler carries a
//! `#[utoipa::path]` and is registered through `utoipa_axum::routes!`, so a route is served and
//! described by the same line ([`super::routes`]), and its request and response types derive
//! `ToSchema`. Served at `/api/v1/openapi.json`.

use std::sync::OnceLock;

use axum::http::header;
use axum::response::IntoResponse;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::openapi::{RefOr, Schema};
use utoipa::{Modify, OpenApi, PartialSchema, ToSchema};

use crate::jobs::defaults;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "pairlab API",
        version = "1",
        description = "Preference labels for robot trajectories, jobs that learn from them, and their results. See docs/api.md."
    ),
    modifiers(&Bearer),
    components(schemas(super::error::ErrorBody))
)]
pub struct ApiDoc;

/// The `bearer` security scheme every protected operation names.
struct Bearer;

impl Modify for Bearer {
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
