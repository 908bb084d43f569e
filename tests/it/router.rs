//! The API's refusals, in process: the real router, database and data dir (`web::prepare`),
//! requests sent straight to the router without a socket. What needs the real binary (kill -9,
//! leases over time, the browser) is in the other modules.

use std::time::Duration;

use axum::Router;
use axum::body::Body;
use axum::http::{Request, header};
use http_body_util::BodyExt;
use serde_json::{Value, json};
use tower::ServiceExt;

use pairlab::web::{self, ServerConfig};

use crate::common::ADMIN;

/// The server's router on a fresh project, with an admin token.
struct TestApp {
    router: Router,
    _dir: tempfile::TempDir,
}

impl TestApp {
    async fn new() -> TestApp {
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        Self::on(dir, data).await
    }

    /// On a copy of the test project (rendered Pusher pairs, made by the real binary).
    async fn with_pairs() -> TestApp {
        let dir = tempfile::tempdir().unwrap();
        let data = crate::common::project(dir.path());
        Self::on(dir, data).await
    }

    async fn on(dir: tempfile::TempDir, data: std::path::PathBuf) -> TestApp {
        let config = ServerConfig {
            bind: "127.0.0.1:0".parse().unwrap(),
            database: data.join("pairlab.sqlite").display().to_string(),
            data,
            writer: Default::default(),
            session_ttl: Duration::from_secs(3600),
            max_body: 64 * 1024,
            admin_token: Some(ADMIN.into()),
            workers: 0,
            jobs_in_process: true,
            conn: Default::default(),
            secure_cookies: false,
        };
        let p = web::prepare(config).await.unwrap();
        TestApp {
            router: web::app(p.state),
            _dir: dir,
        }
    }

    /// The status and the body (as JSON, else as a string) with the content type.
    async fn send_typed(&self, req: Request<Body>) -> (u16, Option<String>, Value) {
        let r = self.router.clone().oneshot(req).await.unwrap();
        let status = r.status().as_u16();
        let ct = r
            .headers()
            .get(header::CONTENT_TYPE)
            .map(|v| v.to_str().unwrap().to_owned());
        let bytes = r.into_body().collect().await.unwrap().to_bytes();
        (
            status,
            ct,
            serde_json::from_slice(&bytes)
                .unwrap_or(Value::String(String::from_utf8_lossy(&bytes).into_owned())),
        )
    }

    async fn send(&self, req: Request<Body>) -> (u16, Value) {
        let r = self.router.clone().oneshot(req).await.unwrap();
        let status = r.status().as_u16();
        let bytes = r.into_body().collect().await.unwrap().to_bytes();
        (
            status,
            serde_json::from_slice(&bytes)
                .unwrap_or(Value::String(String::from_utf8_lossy(&bytes).into_owned())),
        )
    }

    async fn get(&self, path: &str, token: Option<&str>) -> (u16, Value) {
        let mut b = Request::get(path);
        if let Some(t) = token {
            b = b.header(header::AUTHORIZATION, format!("Bearer {t}"));
        }
        self.send(b.body(Body::empty()).unwrap()).await
    }

    async fn post(&self, path: &str, token: Option<&str>, body: impl Into<Body>) -> (u16, Value) {
        let mut b = Request::post(path).header(header::CONTENT_TYPE, "application/json");
        if let Some(t) = token {
            b = b.header(header::AUTHORIZATION, format!("Bearer {t}"));
        }
        self.send(b.body(body.into()).unwrap()).await
    }

    async fn launch(&self, job: Value) -> (u16, Value) {
        self.post("/api/v1/jobs", Some(ADMIN), job.to_string())
            .await
    }
}

fn message(v: &Value) -> &str {
    v["error"]["message"].as_str().unwrap_or_default()
}

#[tokio::test]
async fn jobs_are_refused_naming_the_kind_the_parameter_or_the_value() {
    let app = TestApp::new().await;
    let (s, v) = app
        .launch(json!({"kind": "train_dpo", "params": {"base": "x", "betta": 1.0}}))
        .await;
    assert_eq!(s, 422, "{v}");
    assert!(
        message(&v).contains("unknown parameter `betta` for train_dpo"),
        "{v}"
    );
    let (s, v) = app
        .launch(json!({"kind": "train_dpo", "params": {"variant": "sft"}}))
        .await;
    assert_eq!(s, 422);
    assert!(message(&v).contains("sft"), "{v}");
    let (s, v) = app.launch(json!({"kind": "fly", "params": {}})).await;
    assert_eq!(s, 422);
    assert!(message(&v).contains("fly"), "{v}");
    let (s, v) = app.launch(json!({"kind": "train_dpo", "params": {}})).await;
    assert_eq!(s, 422);
    assert!(message(&v).contains("base checkpoint is required"), "{v}");
    let (s, v) = app
        .launch(json!({"kind": "train_ppo", "params": {"steps": 0}}))
        .await;
    assert_eq!(s, 422);
    assert!(message(&v).contains("steps"), "{v}");
    // Nothing was queued.
    let (s, v) = app.get("/api/v1/jobs", Some(ADMIN)).await;
    assert_eq!(s, 200);
    assert_eq!(v.as_array().map_or(usize::MAX, Vec::len), 0, "{v}");
}

#[tokio::test]
async fn the_defaults_the_form_shows_are_the_algorithms_defaults() {
    let app = TestApp::new().await;
    let (s, v) = app.get("/api/v1/jobs/defaults", Some(ADMIN)).await;
    assert_eq!(s, 200);
    let dpo = pairlab::learn::dpo::DpoConfig::default();
    assert_eq!(v["train_dpo"]["beta"], json!(dpo.beta));
    assert_eq!(v["train_dpo"]["lambda"], json!(dpo.lambda));
    assert_eq!(v["train_dpo"]["variant"], json!(dpo.variant.to_string()));
    let ppo = pairlab::learn::ppo::PpoConfig::default();
    assert_eq!(v["train_ppo"]["steps"], json!(ppo.steps));
    assert_eq!(v["train_ppo"]["n_envs"], json!(ppo.n_envs));
}

#[tokio::test]
async fn requests_without_the_right_credentials_or_shape_are_refused() {
    let app = TestApp::new().await;
    let (s, _) = app.get("/api/v1/jobs", None).await;
    assert_eq!(s, 401);
    let (s, _) = app.get("/api/v1/jobs", Some("not-a-token-at-all-xx")).await;
    assert_eq!(s, 401);
    let (s, v) = app.post("/api/v1/jobs", Some(ADMIN), "{not json").await;
    assert!(s == 400 || s == 422, "{s} {v}");
    let (s, v) = app.get("/api/v1/export?format=csv", Some(ADMIN)).await;
    assert_eq!(s, 400, "{v}");
    assert!(message(&v).contains("unknown export format \"csv\""), "{v}");
    let (s, v) = app.get("/api/v1/export?source=robots", Some(ADMIN)).await;
    assert_eq!(s, 400, "{v}");
    assert!(message(&v).contains("human, synthetic or both"), "{v}");
    let big = format!(
        "{{\"kind\": \"render_pairs\", \"x\": \"{}\"}}",
        "a".repeat(70_000)
    );
    let (s, _) = app.post("/api/v1/jobs", Some(ADMIN), big).await;
    assert_eq!(s, 413);
}

/// The paths the router serves, read from the router itself (axum's `Debug` lists each
/// route's path).
fn served_paths(router: &Router) -> Vec<String> {
    let debug = format!("{router:?}");
    let mut paths: Vec<String> = debug
        .split("RouteId(")
        .skip(1)
        .filter_map(|s| s.split_once("): \"").map(|(_, rest)| rest))
        .filter_map(|s| s.split('"').next())
        .filter(|p| !p.contains("__private__"))
        .map(str::to_owned)
        .collect();
    paths.sort();
    paths.dedup();
    paths
}

const METHODS: [&str; 5] = ["get", "post", "put", "delete", "patch"];

#[tokio::test]
async fn the_openapi_document_describes_every_api_route_the_router_serves() {
    let app = TestApp::new().await;
    let (s, doc) = app.get("/api/v1/openapi.json", None).await;
    assert_eq!(s, 200, "{doc}");
    assert_eq!(
        doc["openapi"].as_str().unwrap().get(..3),
        Some("3.1"),
        "{doc}"
    );
    let described = doc["paths"].as_object().unwrap();
    let served = served_paths(&app.router);
    // The labeling and admin pages (HTML, cookies) are the pages' own, not the API.
    let api: Vec<&String> = served.iter().filter(|p| p.starts_with("/api/")).collect();
    assert!(api.len() >= 20, "routes read from the router: {served:?}");
    assert!(served.iter().any(|p| p == "/label/answer"), "{served:?}");
    for p in &api {
        assert!(
            described.contains_key(p.as_str()),
            "{p} is served but not described"
        );
    }
    for (p, item) in described {
        assert!(served.contains(p), "{p} is described but not served");
        // Every method the router answers on the path is described, and no other: an
        // undescribed one is refused with 405 before any handler runs.
        let concrete = p.replace("{id}", "1").replace("{name}", "config.json");
        for m in METHODS {
            let req = Request::builder()
                .method(m.to_uppercase().as_str())
                .uri(&concrete)
                .header(header::CONTENT_TYPE, "application/json")
                .body(Body::from("{}"))
                .unwrap();
            let (status, _) = app.send(req).await;
            let op = &item[m];
            if op.is_null() {
                assert_eq!(status, 405, "{m} {p} is answered but not described");
                continue;
            }
            assert_ne!(status, 405, "{m} {p} is described but not served");
            // Each operation has a success response with a schema, the error schema, and the
            // bearer scheme where a token is needed.
            let ok = op["responses"]
                .as_object()
                .unwrap()
                .iter()
                .find(|(code, _)| code.starts_with('2'))
                .unwrap_or_else(|| panic!("{m} {p}: no success response"))
                .1;
            let content = ok["content"].as_object().unwrap();
            assert!(
                content.values().all(|c| c["schema"].is_object()),
                "{m} {p}: a response without a schema: {ok}"
            );
            // Whatever can be refused (a token, parameters or a body to check) describes the
            // error body.
            let refusable = ["security", "parameters", "requestBody"]
                .iter()
                .any(|k| !op[*k].is_null());
            if refusable {
                assert_eq!(
                    op["responses"]["4XX"]["content"]["application/json"]["schema"]["$ref"],
                    "#/components/schemas/ErrorBody",
                    "{m} {p}"
                );
            }
            if status == 401 {
                assert_eq!(op["security"][0]["bearer"], json!([]), "{m} {p}");
            }
            if m == "post" && op["requestBody"].is_null() {
                assert!(
                    p.ends_with("/cancel"),
                    "{m} {p} takes a body it does not describe"
                );
            }
        }
    }
}

/// Checks `body` against the schema the document gives for `method path` answering
/// `status` (or its `4XX`/`5XX` range) with `content_type`.
fn validates(doc: &Value, method: &str, path: &str, status: u16, content_type: &str, body: &Value) {
    let responses = &doc["paths"][path][method]["responses"];
    let code = status.to_string();
    let range = format!("{}XX", code.chars().next().unwrap());
    let response = if responses[&code].is_object() {
        &responses[&code]
    } else {
        &responses[&range]
    };
    let schema = &response["content"][content_type]["schema"];
    assert!(
        schema.is_object(),
        "{method} {path} {status} {content_type}: no schema in {responses}"
    );
    // The schema with the document's components beside it, so `#/components/...` resolves.
    let root = json!({"allOf": [schema], "components": doc["components"]});
    let validator = jsonschema::draft202012::new(&root)
        .unwrap_or_else(|e| panic!("{method} {path}: not a schema: {e}"));
    let errors: Vec<String> = validator.iter_errors(body).map(|e| e.to_string()).collect();
    assert!(
        errors.is_empty(),
        "{method} {path} {status}: the response does not fit its schema: {errors:?}\n{body}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn real_responses_fit_their_schemas() {
    use base64::Engine;
    let app = TestApp::with_pairs().await;
    let (_, doc) = app.get("/api/v1/openapi.json", None).await;
    let mut checked = std::collections::BTreeSet::new();
    // `method path` with a concrete URI and body; the answer is checked against the document.
    macro_rules! check {
        ($method:literal, $path:literal, $uri:expr, $body:expr) => {{
            let uri: String = $uri.into();
            let mut b = Request::builder()
                .method($method.to_uppercase().as_str())
                .uri(&uri)
                .header(header::AUTHORIZATION, format!("Bearer {ADMIN}"));
            let body: Option<Value> = $body;
            let req = match body {
                Some(v) => b
                    .header(header::CONTENT_TYPE, "application/json")
                    .body(Body::from(v.to_string())),
                None => {
                    b = b.header(header::CONTENT_TYPE, "application/json");
                    b.body(Body::empty())
                }
            }
            .unwrap();
            let (status, ct, v) = app.send_typed(req).await;
            let ct = ct.unwrap_or_default();
            let ct = ct.split(';').next().unwrap().to_owned();
            if ct == "application/json" {
                validates(&doc, $method, $path, status, &ct, &v);
            }
            checked.insert(format!("{} {} {status}", $method, $path));
            (status, v)
        }};
    }
    let (s, v) = check!(
        "get",
        "/api/v1/trajectories",
        "/api/v1/trajectories?limit=3",
        None
    );
    assert_eq!(s, 200, "{v}");
    let traj = v["items"][0]["id"]
        .as_i64()
        .expect("the project has trajectories");
    assert_eq!(v["items"].as_array().unwrap().len(), 3);
    let (s, v) = check!(
        "get",
        "/api/v1/trajectories/{id}",
        format!("/api/v1/trajectories/{traj}?arrays=true"),
        None
    );
    assert_eq!(s, 200, "{v}");
    assert!(v["trajectory"]["observations"].is_array(), "{v}");
    let (s, v) = check!(
        "get",
        "/api/v1/trajectories/{id}",
        "/api/v1/trajectories/999999",
        None
    );
    assert_eq!(s, 404, "{v}");
    let (s, v) = check!("get", "/api/v1/pairs", "/api/v1/pairs", None);
    assert_eq!(s, 200, "{v}");
    let pair = v["items"][0]["id"].as_i64().expect("the project has pairs");
    let (s, _) = check!(
        "get",
        "/api/v1/pairs/{id}",
        format!("/api/v1/pairs/{pair}"),
        None
    );
    assert_eq!(s, 200);
    let (s, _) = check!("get", "/api/v1/pairs", "/api/v1/pairs?limit=0", None);
    assert_eq!(s, 400);
    let (s, v) = check!(
        "post",
        "/api/v1/labelers",
        "/api/v1/labelers",
        Some(json!({"name": "ann"}))
    );
    assert_eq!(s, 201, "{v}");
    let (s, _) = check!("get", "/api/v1/labelers", "/api/v1/labelers", None);
    assert_eq!(s, 200);
    let (s, _) = check!(
        "post",
        "/api/v1/labelers/invite",
        "/api/v1/labelers/invite",
        Some(json!({"name": "ann", "invite_hours": 2}))
    );
    assert_eq!(s, 200);
    let (s, _) = check!(
        "post",
        "/api/v1/labelers/disable",
        "/api/v1/labelers/disable",
        Some(json!({"name": "ann"}))
    );
    assert_eq!(s, 200);
    let (s, _) = check!("get", "/api/v1/labels", "/api/v1/labels?labeler=ann", None);
    assert_eq!(s, 200);
    let (s, v) = check!(
        "post",
        "/api/v1/tokens",
        "/api/v1/tokens",
        Some(json!({"name": "robot", "role": "reader", "expires_hours": 1}))
    );
    assert_eq!(s, 201, "{v}");
    let (s, _) = check!("get", "/api/v1/tokens", "/api/v1/tokens", None);
    assert_eq!(s, 200);
    let (s, _) = check!(
        "post",
        "/api/v1/tokens/revoke",
        "/api/v1/tokens/revoke",
        Some(json!({"name": "robot"}))
    );
    assert_eq!(s, 200);
    let (s, _) = check!(
        "post",
        "/api/v1/tokens/revoke",
        "/api/v1/tokens/revoke",
        Some(json!({"name": "robot"}))
    );
    assert_eq!(s, 404);
    let (s, _) = check!("get", "/api/v1/stats", "/api/v1/stats", None);
    assert_eq!(s, 200);
    let (s, v) = check!(
        "get",
        "/api/v1/export",
        "/api/v1/export?source=synthetic",
        None
    );
    assert_eq!(s, 200, "{v}");
    let (s, _) = check!("get", "/api/v1/export", "/api/v1/export?format=csv", None);
    assert_eq!(s, 400);
    let (s, v) = check!(
        "get",
        "/api/v1/export/trajectories",
        "/api/v1/export/trajectories?source=synthetic",
        None
    );
    assert_eq!(s, 200);
    assert!(
        v.as_str().is_some_and(|b| b.starts_with("PAR1")),
        "a Parquet file"
    );
    let (s, v) = check!(
        "get",
        "/api/v1/export/trajectories",
        "/api/v1/export/trajectories?source=human",
        None
    );
    assert_eq!(s, 400, "no labels selected: {v}");
    let (s, _) = check!(
        "get",
        "/api/v1/jobs/defaults",
        "/api/v1/jobs/defaults",
        None
    );
    assert_eq!(s, 200);
    // Jobs stay queued (the TestApp has no workers).
    let (s, v) = check!(
        "post",
        "/api/v1/jobs",
        "/api/v1/jobs",
        Some(json!({"kind": "train_ppo", "params": {"env": "CartPole-v1", "steps": 100}}))
    );
    assert_eq!(s, 201, "{v}");
    let job = v["id"].as_i64().unwrap();
    let (s, _) = check!(
        "post",
        "/api/v1/jobs",
        "/api/v1/jobs",
        Some(json!({"kind": "fly"}))
    );
    assert_eq!(s, 422);
    let (s, _) = check!("get", "/api/v1/jobs", "/api/v1/jobs", None);
    assert_eq!(s, 200);
    let (s, _) = check!(
        "get",
        "/api/v1/jobs/{id}",
        format!("/api/v1/jobs/{job}"),
        None
    );
    assert_eq!(s, 200);
    let (s, v) = check!(
        "post",
        "/api/v1/jobs/{id}/cancel",
        format!("/api/v1/jobs/{job}/cancel"),
        None
    );
    assert_eq!((s, v["state"].as_str()), (200, Some("cancelled")), "{v}");
    // Uploads: a checkpoint and a trajectory file become artifacts.
    let base = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/pusher-bc");
    let config: Value =
        serde_json::from_slice(&std::fs::read(base.join("config.json")).unwrap()).unwrap();
    let weights = base64::engine::general_purpose::STANDARD
        .encode(std::fs::read(base.join("model.safetensors")).unwrap());
    let (s, v) = check!(
        "post",
        "/api/v1/uploads/checkpoint",
        "/api/v1/uploads/checkpoint?name=bc",
        Some(json!({"config": config, "weights": weights}))
    );
    assert_eq!(s, 201, "{v}");
    let (s, _) = check!(
        "post",
        "/api/v1/uploads/checkpoint",
        "/api/v1/uploads/checkpoint?name=bc",
        Some(json!({"config": config, "weights": "not base64!"}))
    );
    assert_eq!(s, 422);
    let episode = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/policy/pusher-bc-episode.jsonl");
    let req = Request::post("/api/v1/uploads/trajectories?name=demo")
        .header(header::AUTHORIZATION, format!("Bearer {ADMIN}"))
        .body(Body::from(std::fs::read(&episode).unwrap()))
        .unwrap();
    let (s, _, v) = app.send_typed(req).await;
    assert_eq!(s, 201, "{v}");
    validates(
        &doc,
        "post",
        "/api/v1/uploads/trajectories",
        s,
        "application/json",
        &v,
    );
    checked.insert("post /api/v1/uploads/trajectories 201".into());
    let (s, v) = check!("get", "/api/v1/artifacts", "/api/v1/artifacts", None);
    assert_eq!(s, 200);
    let art = v[0]["id"].as_i64().unwrap();
    let (s, _) = check!(
        "get",
        "/api/v1/artifacts/{id}/files/{name}",
        format!("/api/v1/artifacts/{art}/files/nope.json"),
        None
    );
    assert_eq!(s, 404);
    let (s, _) = check!("get", "/api/v1/results", "/api/v1/results", None);
    assert_eq!(s, 200);
    let (s, _) = check!("get", "/api/v1/openapi.json", "/api/v1/openapi.json", None);
    assert_eq!(s, 200);
    // Every described operation was called at least once.
    for (p, item) in doc["paths"].as_object().unwrap() {
        for m in item.as_object().unwrap().keys() {
            assert!(
                checked.iter().any(|c| c.starts_with(&format!("{m} {p} "))),
                "{m} {p} was not checked: {checked:?}"
            );
        }
    }
}
