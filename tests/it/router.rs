//! The API's refusals, in process: the real router, database and data dir (`app::Application`),
//! requests sent straight to the router without a socket. What needs the real binary (kill -9,
//! leases over time, the browser) is in the other modules.

use std::time::Duration;

use axum::Router;
use axum::body::Body;
use axum::http::{Request, header};
use http_body_util::BodyExt;
use serde_json::{Value, json};
use tower::ServiceExt;

use pairlab::app::Application;
use pairlab::web::ServerConfig;

use crate::common::{ADMIN, validates};

/// The server's router on a fresh project, with an admin token.
struct TestApp {
    router: Router,
    /// The data dir.
    data: std::path::PathBuf,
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
            data: data.clone(),
            objects: None,
            writer: Default::default(),
            session_ttl: Duration::from_secs(3600),
            max_body: 64 * 1024,
            admin_token: Some(ADMIN.into()),
            workers: 0,
            jobs_in_process: true,
            conn: Default::default(),
            secure_cookies: false,
            exe: env!("CARGO_BIN_EXE_pairlab").into(),
        };
        let app = Application::build(config).await.unwrap();
        TestApp {
            router: app.router(),
            data,
            _dir: dir,
        }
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

/// The response the document gives for `method path` answering `status`: the status's own,
/// else its range's (`4XX`).
fn described<'a>(doc: &'a Value, method: &str, path: &str, status: u16) -> Option<&'a Value> {
    let responses = &doc["paths"][path][method]["responses"];
    let code = status.to_string();
    let range = format!("{}XX", &code[..1]);
    [&responses[&code], &responses[&range]]
        .into_iter()
        .find(|r| r.is_object())
}

/// Checks an answer against the document: its status is described; its content type is one
/// the response describes (or it has no body where the response describes no content); a
/// JSON body fits its schema.
fn fits(doc: &Value, method: &str, path: &str, status: u16, ct: Option<&str>, body: &[u8]) {
    let r = described(doc, method, path, status)
        .unwrap_or_else(|| panic!("{method} {path} answered {status}, which is not described"));
    let content = r["content"].as_object();
    let Some(content) = content.filter(|c| !c.is_empty()) else {
        assert!(
            body.is_empty(),
            "{method} {path} {status}: a body where none is described"
        );
        return;
    };
    let ct = ct
        .unwrap_or_else(|| panic!("{method} {path} {status}: no content type"))
        .split(';')
        .next()
        .unwrap()
        .trim();
    assert!(
        content.contains_key(ct),
        "{method} {path} {status}: {ct} is not among the described {:?}",
        content.keys()
    );
    if ct == "application/json" {
        let v: Value = serde_json::from_slice(body)
            .unwrap_or_else(|e| panic!("{method} {path} {status}: not JSON: {e}"));
        validates(doc, method, path, status, ct, &v);
    }
}

#[tokio::test]
async fn the_openapi_document_describes_every_route_the_router_serves() {
    let app = TestApp::new().await;
    let (s, doc) = app.get("/api/v1/openapi.json", None).await;
    assert_eq!(s, 200, "{doc}");
    assert_eq!(
        doc["openapi"].as_str().unwrap().get(..3),
        Some("3.1"),
        "{doc}"
    );
    let described_paths = doc["paths"].as_object().unwrap();
    let served = served_paths(&app.router);
    // Every route: the API, the labeling calls, the pages, the media.
    assert!(
        served.iter().filter(|p| p.starts_with("/api/")).count() >= 20,
        "routes read from the router: {served:?}"
    );
    for p in ["/", "/label/answer", "/media/{assignment}/{file}", "/admin"] {
        assert!(served.iter().any(|s| s == p), "{p}: {served:?}");
    }
    for p in &served {
        assert!(
            described_paths.contains_key(p.as_str()),
            "{p} is served but not described"
        );
    }
    let schemes = doc["components"]["securitySchemes"].as_object().unwrap();
    assert_eq!(
        schemes["pairlab_session"],
        json!({
            "type": "apiKey",
            "in": "cookie",
            "name": pairlab::web::auth::SESSION_COOKIE,
            "description": schemes["pairlab_session"]["description"],
        })
    );
    let mut operation_ids = std::collections::BTreeSet::new();
    for (p, item) in described_paths {
        assert!(served.contains(p), "{p} is described but not served");
        // Every method the router answers on the path is described, and no other: an
        // undescribed one is refused with 405 before any handler runs.
        let concrete = p
            .replace("{id}", "1")
            .replace("{name}", "config.json")
            .replace("{invite}", "not-an-invite")
            .replace("{assignment}", &"0".repeat(32))
            .replace("{file}", "left.mp4");
        for m in METHODS {
            let req = Request::builder()
                .method(m.to_uppercase().as_str())
                .uri(&concrete)
                .header(header::CONTENT_TYPE, "application/json")
                .body(Body::from("{}"))
                .unwrap();
            let r = app.router.clone().oneshot(req).await.unwrap();
            let status = r.status().as_u16();
            let ct = r
                .headers()
                .get(header::CONTENT_TYPE)
                .map(|v| v.to_str().unwrap().to_owned());
            let body = r.into_body().collect().await.unwrap().to_bytes();
            let op = &item[m];
            if op.is_null() {
                assert_eq!(status, 405, "{m} {p} is answered but not described");
                continue;
            }
            assert_ne!(status, 405, "{m} {p} is described but not served");
            // What it answered (no credentials, an empty JSON body) is described.
            fits(&doc, m, p, status, ct.as_deref(), &body);
            let id = op["operationId"].as_str().unwrap_or_default();
            assert!(
                !id.is_empty() && operation_ids.insert(id.to_owned()),
                "{m} {p}: operationId {id:?} missing or not unique"
            );
            let tag = op["tags"][0].as_str().unwrap_or_default();
            assert!(
                ["api", "jobs", "uploads", "label", "media", "pages"].contains(&tag),
                "{m} {p}: tag {tag:?}"
            );
            // Each operation has a success response (a redirect for the invite link), and each
            // content of each response has a schema; JSON errors are ErrorBody.
            let responses = op["responses"].as_object().unwrap();
            assert!(
                responses
                    .keys()
                    .any(|code| code.starts_with('2') || code.starts_with('3')),
                "{m} {p}: no success response"
            );
            for (code, r) in responses {
                for (ct, c) in r["content"].as_object().into_iter().flatten() {
                    assert!(
                        c["schema"].is_object(),
                        "{m} {p} {code} {ct}: no schema: {r}"
                    );
                    if !code.starts_with('2') && ct == "application/json" {
                        assert_eq!(
                            c["schema"]["$ref"], "#/components/schemas/ErrorBody",
                            "{m} {p} {code}"
                        );
                    }
                }
            }
            // Whatever can be refused (a token, a session, parameters or a body to check)
            // describes its refusals.
            let refusable = ["security", "parameters", "requestBody"]
                .iter()
                .any(|k| !op[*k].is_null());
            if refusable {
                assert!(
                    responses.keys().any(|c| c.starts_with('4')),
                    "{m} {p}: refusals not described"
                );
            }
            if status == 401 {
                let scheme = if p.starts_with("/api/") {
                    "bearer"
                } else {
                    "pairlab_session"
                };
                assert_eq!(op["security"][0][scheme], json!([]), "{m} {p}");
            }
            // A labeler's POST carries the session's CSRF token.
            if m == "post" && !op["security"][0]["pairlab_session"].is_null() {
                let csrf = op["parameters"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .find(|q| q["in"] == "header" && q["name"] == "X-CSRF-Token");
                assert_eq!(
                    csrf.map(|q| &q["required"]),
                    Some(&json!(true)),
                    "{m} {p}: no required X-CSRF-Token header"
                );
            }
            if m == "post" && op["requestBody"].is_null() {
                assert!(
                    p.ends_with("/cancel")
                        || p.ends_with("/{action}")
                        || p == "/label/queue"
                        || p == "/label/undo",
                    "{m} {p} takes a body it does not describe"
                );
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn real_responses_fit_their_schemas() {
    use base64::Engine;
    let app = TestApp::with_pairs().await;
    let (_, doc) = app.get("/api/v1/openapi.json", None).await;
    let mut checked = std::collections::BTreeSet::new();
    // Sends `req` for `method path`; the answer (status, content type, JSON body) is checked
    // against the document. Gives the status, headers and body (JSON, else a string).
    macro_rules! checked {
        ($method:literal, $path:literal, $req:expr) => {{
            let r = app.router.clone().oneshot($req).await.unwrap();
            let status = r.status().as_u16();
            let headers = r.headers().clone();
            let bytes = r.into_body().collect().await.unwrap().to_bytes();
            let ct = headers
                .get(header::CONTENT_TYPE)
                .map(|v| v.to_str().unwrap().to_owned());
            fits(&doc, $method, $path, status, ct.as_deref(), &bytes);
            checked.insert(format!("{} {} {status}", $method, $path));
            let v = serde_json::from_slice(&bytes)
                .unwrap_or(Value::String(String::from_utf8_lossy(&bytes).into_owned()));
            (status, headers, v)
        }};
    }
    // `method path` with a concrete URI and body and the admin token.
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
            let (status, _, v) = checked!($method, $path, req);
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
        "get",
        "/api/v1/pairs",
        "/api/v1/pairs?project=default&labeled=false&gold=false",
        None
    );
    assert_eq!(s, 200, "{v}");
    let traj = v["items"][0]["traj_a"].as_i64().unwrap();
    for (file, range, want) in [
        ("video.mp4", None, 200),
        ("poster.png", None, 200),
        ("video.mp4", Some("bytes=0-9"), 206),
        ("video.mp4", Some("bytes=999999999-"), 416),
        ("audio.mp3", None, 404),
    ] {
        let mut b = Request::get(format!("/api/v1/trajectories/{traj}/{file}"))
            .header(header::AUTHORIZATION, format!("Bearer {ADMIN}"));
        if let Some(r) = range {
            b = b.header(header::RANGE, r);
        }
        let (s, _, _) = checked!(
            "get",
            "/api/v1/trajectories/{id}/{file}",
            b.body(Body::empty()).unwrap()
        );
        assert_eq!(s, want, "{file} {range:?}");
    }
    let (s, v) = check!(
        "post",
        "/api/v1/labelers",
        "/api/v1/labelers",
        Some(json!({"name": "ann"}))
    );
    assert_eq!(s, 201, "{v}");
    let (s, _) = check!("get", "/api/v1/labelers", "/api/v1/labelers", None);
    assert_eq!(s, 200);
    let (s, v) = check!(
        "post",
        "/api/v1/projects",
        "/api/v1/projects",
        Some(json!({"name": "reach", "env": "Pusher-v5", "instructions": "Push it."}))
    );
    assert_eq!(s, 201, "{v}");
    let (s, v) = check!(
        "post",
        "/api/v1/projects",
        "/api/v1/projects",
        Some(json!({"name": "reach", "env": "Pusher-v5"}))
    );
    assert_eq!(s, 400, "{v}");
    let (s, v) = check!("get", "/api/v1/projects", "/api/v1/projects", None);
    assert_eq!((s, v.as_array().unwrap().len()), (200, 2), "{v}");
    let (s, v) = check!(
        "patch",
        "/api/v1/projects/{name}",
        "/api/v1/projects/reach",
        Some(json!({"question": "Which arm pushes better?"}))
    );
    assert_eq!(
        (s, v["question"].as_str()),
        (200, Some("Which arm pushes better?")),
        "{v}"
    );
    let (s, v) = check!(
        "patch",
        "/api/v1/projects/{name}",
        "/api/v1/projects/reach",
        Some(json!({"env": "Humanoid-v5"}))
    );
    assert_eq!(s, 400, "{v}");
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
    let (s, v) = check!(
        "post",
        "/api/v1/exclusions",
        "/api/v1/exclusions",
        Some(json!({"labeler": "ann", "reason": "a test"}))
    );
    assert_eq!(s, 201, "{v}");
    let (s, v) = check!(
        "post",
        "/api/v1/exclusions",
        "/api/v1/exclusions",
        Some(json!({"labeler": "ann"}))
    );
    assert_eq!(s, 409, "{v}");
    let (s, _) = check!("get", "/api/v1/exclusions", "/api/v1/exclusions", None);
    assert_eq!(s, 200);
    let (s, v) = check!(
        "post",
        "/api/v1/exclusions/include",
        "/api/v1/exclusions/include",
        Some(json!({"labeler": "ann"}))
    );
    assert_eq!(s, 200, "{v}");
    let (s, _) = check!(
        "get",
        "/api/v1/exclusions",
        "/api/v1/exclusions?history=true",
        None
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
    // Loops: refused, started, listed, shown, changed, paused (no supervisor runs in process).
    let bc = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/pusher-bc");
    let (s, v) = check!(
        "post",
        "/api/v1/loops",
        "/api/v1/loops",
        Some(json!({"policy": bc, "rounds": 0}))
    );
    assert_eq!((s, &v["error"]["code"]), (422, &json!("bad_loop")), "{v}");
    let (s, v) = check!(
        "post",
        "/api/v1/loops",
        "/api/v1/loops",
        Some(json!({"policy": bc, "labels_per_round": 10}))
    );
    assert_eq!(s, 201, "{v}");
    let lp = v["id"].as_i64().unwrap();
    let (s, _) = check!("get", "/api/v1/loops", "/api/v1/loops", None);
    assert_eq!(s, 200);
    let (s, _) = check!(
        "get",
        "/api/v1/loops/{id}",
        format!("/api/v1/loops/{lp}"),
        None
    );
    assert_eq!(s, 200);
    let (s, v) = check!(
        "get",
        "/api/v1/loops/{id}",
        "/api/v1/loops/999".to_string(),
        None
    );
    assert_eq!(s, 404, "{v}");
    let (s, v) = check!(
        "patch",
        "/api/v1/loops/{id}",
        format!("/api/v1/loops/{lp}"),
        Some(json!({"rounds": 3}))
    );
    assert_eq!((s, &v["config"]["rounds"]), (200, &json!(3)), "{v}");
    let (s, v) = check!(
        "post",
        "/api/v1/loops/{id}/{action}",
        format!("/api/v1/loops/{lp}/pause"),
        None
    );
    assert_eq!((s, &v["state"]), (200, &json!("paused")), "{v}");
    let (s, v) = check!(
        "post",
        "/api/v1/loops/{id}/{action}",
        format!("/api/v1/loops/{lp}/pause"),
        None
    );
    assert_eq!(s, 422, "{v}");
    // The event stream without a token (a stream with one never ends in process: the
    // real server's stream is tests/it/events.rs).
    let (s, _, _) = checked!(
        "get",
        "/api/v1/events",
        Request::builder()
            .uri("/api/v1/events")
            .body(Body::empty())
            .unwrap()
    );
    assert_eq!(s, 401);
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
    let (s, _, v) = checked!("post", "/api/v1/uploads/trajectories", req);
    assert_eq!(s, 201, "{v}");
    // Models: registered from an MJCF body, listed beside Gymnasium's; a broken one refused.
    let arm =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/models/arm/arm.xml");
    let xml = std::fs::read_to_string(arm)
        .unwrap()
        .replace(r#"<mesh name="paddle" file="paddle.obj"/>"#, "")
        .replace(
            r#"type="mesh" mesh="paddle""#,
            r#"type="box" size=".03 .02 .01""#,
        );
    for (name, body, want) in [
        ("arm", xml.as_str(), 201),
        ("arm", xml.as_str(), 409),
        ("broken", "<mujoco><worldbody>", 422),
    ] {
        let req = Request::post(format!("/api/v1/models?name={name}&max_steps=20"))
            .header(header::AUTHORIZATION, format!("Bearer {ADMIN}"))
            .header(header::CONTENT_TYPE, "application/xml")
            .body(Body::from(body.to_string()))
            .unwrap();
        let (s, _, v) = checked!("post", "/api/v1/models", req);
        assert_eq!(s, want, "{name}: {v}");
    }
    let (s, v) = check!("get", "/api/v1/models", "/api/v1/models", None);
    assert_eq!(s, 200);
    assert!(
        v.as_array().unwrap().iter().any(|m| m["name"] == "arm"),
        "{v}"
    );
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
    let (s, v) = check!(
        "get",
        "/api/v1/results/table",
        "/api/v1/results/table?format=csv",
        None
    );
    assert_eq!(s, 200, "{v}");
    assert!(
        v.as_str().unwrap().starts_with("env,policy,checkpoint,"),
        "{v}"
    );
    let (s, v) = check!(
        "get",
        "/api/v1/results/table",
        "/api/v1/results/table",
        None
    );
    assert_eq!(s, 200, "{v}");
    assert!(v.as_str().unwrap().starts_with("| env | policy |"), "{v}");
    let (s, v) = check!(
        "get",
        "/api/v1/results/table",
        "/api/v1/results/table?format=xlsx",
        None
    );
    assert_eq!(s, 400, "{v}");
    assert!(v.to_string().contains("xlsx"), "{v}");
    let (s, _) = check!("get", "/api/v1/openapi.json", "/api/v1/openapi.json", None);
    assert_eq!(s, 200);

    // The labeling routes, as a labeler's browser calls them.
    let (s, v) = check!(
        "post",
        "/api/v1/labelers",
        "/api/v1/labelers",
        Some(json!({"name": "bob"}))
    );
    assert_eq!(s, 201, "{v}");
    let invite = v["invite_path"].as_str().unwrap().to_owned();
    let get = |uri: &str, cookie: Option<&str>| {
        let mut b = Request::get(uri);
        if let Some(c) = cookie {
            b = b.header(header::COOKIE, c);
        }
        b.body(Body::empty()).unwrap()
    };
    let (s, h, _) = checked!("get", "/join/{invite}", get(&invite, None));
    assert_eq!(s, 303);
    let cookie = h[header::SET_COOKIE].to_str().unwrap();
    let cookie = cookie.split(';').next().unwrap().to_owned();
    assert!(cookie.starts_with("pairlab_session="), "{cookie}");
    let (s, _, _) = checked!("get", "/join/{invite}", get("/join/nope", None));
    assert_eq!(s, 404);
    let (s, _, page) = checked!("get", "/label", get("/label", Some(&cookie)));
    assert_eq!(s, 200);
    let csrf = page
        .as_str()
        .unwrap()
        .split("name=\"csrf-token\" content=\"")
        .nth(1)
        .and_then(|s| s.split('"').next())
        .expect("csrf meta")
        .to_owned();
    let (s, _, _) = checked!("get", "/label", get("/label", None));
    assert_eq!(s, 401);
    let post = |uri: &str, csrf: Option<&str>, body: Option<Value>| {
        let mut b = Request::post(uri).header(header::COOKIE, &cookie);
        if let Some(t) = csrf {
            b = b.header("x-csrf-token", t);
        }
        match body {
            Some(v) => b
                .header(header::CONTENT_TYPE, "application/json")
                .body(Body::from(v.to_string())),
            None => b.body(Body::empty()),
        }
        .unwrap()
    };
    let (s, _, v) = checked!(
        "post",
        "/label/queue",
        post("/label/queue", Some(&csrf), None)
    );
    assert_eq!(s, 200, "{v}");
    let a = v["assignments"][0]["id"].as_str().unwrap().to_owned();
    assert_eq!(
        v["assignments"][0]["left"]["video"],
        format!("/media/{a}/left.mp4")
    );
    let (s, _, v) = checked!("post", "/label/queue", post("/label/queue", None, None));
    assert_eq!(s, 403, "{v}");
    for file in ["left.mp4", "right.png"] {
        let uri = format!("/media/{a}/{file}");
        let (s, h, _) = checked!(
            "get",
            "/media/{assignment}/{file}",
            get(&uri, Some(&cookie))
        );
        assert_eq!(s, 200);
        assert!(
            h[header::CONTENT_TYPE]
                .to_str()
                .unwrap()
                .starts_with(if file.ends_with("mp4") {
                    "video/mp4"
                } else {
                    "image/png"
                })
        );
        let mut req = get(&uri, Some(&cookie));
        req.headers_mut()
            .insert(header::RANGE, "bytes=0-9".parse().unwrap());
        let (s, _, _) = checked!("get", "/media/{assignment}/{file}", req);
        assert_eq!(s, 206);
    }
    let uri = format!("/media/{a}/left.mp4");
    let mut req = get(&uri, Some(&cookie));
    req.headers_mut()
        .insert(header::RANGE, "bytes=999999999-".parse().unwrap());
    let (s, _, _) = checked!("get", "/media/{assignment}/{file}", req);
    assert_eq!(s, 416);
    let uri = format!("/media/{a}/top.mp4");
    let (s, _, _) = checked!(
        "get",
        "/media/{assignment}/{file}",
        get(&uri, Some(&cookie))
    );
    assert_eq!(s, 404);
    // An example clip of the labeler's project (made by the real binary).
    crate::common::ok(crate::common::pairlab(&[
        "project",
        "example",
        "--data",
        app.data.to_str().unwrap(),
        "default",
        "--kind",
        "good",
        "--trajectories",
        crate::common::template_rollouts().to_str().unwrap(),
    ]));
    let (s, _, page) = checked!("get", "/label", get("/label", Some(&cookie)));
    assert_eq!(s, 200);
    assert!(page.as_str().unwrap().contains("/examples/1/video.mp4"));
    for (file, want) in [("video.mp4", 200), ("poster.png", 200), ("audio.mp3", 404)] {
        let (s, _, _) = checked!(
            "get",
            "/examples/{id}/{file}",
            get(&format!("/examples/1/{file}"), Some(&cookie))
        );
        assert_eq!(s, want, "{file}");
    }
    let mut req = get("/examples/1/video.mp4", Some(&cookie));
    req.headers_mut()
        .insert(header::RANGE, "bytes=0-9".parse().unwrap());
    let (s, _, _) = checked!("get", "/examples/{id}/{file}", req);
    assert_eq!(s, 206);
    let mut req = get("/examples/1/video.mp4", Some(&cookie));
    req.headers_mut()
        .insert(header::RANGE, "bytes=999999999-".parse().unwrap());
    let (s, _, _) = checked!("get", "/examples/{id}/{file}", req);
    assert_eq!(s, 416);
    let (s, _, _) = checked!(
        "get",
        "/examples/{id}/{file}",
        get("/examples/7/video.mp4", Some(&cookie))
    );
    assert_eq!(s, 404);
    let answer = json!({"assignment": a, "choice": "left", "key": "1", "decision_ms": 1234});
    let (s, _, v) = checked!(
        "post",
        "/label/answer",
        post("/label/answer", Some(&csrf), Some(answer.clone()))
    );
    assert_eq!((s, &v["replayed"]), (200, &json!(false)), "{v}");
    let (s, _, v) = checked!(
        "post",
        "/label/answer",
        post("/label/answer", Some(&csrf), Some(answer))
    );
    assert_eq!((s, &v["replayed"]), (200, &json!(true)), "{v}");
    let (s, _, _) = checked!(
        "post",
        "/label/answer",
        post(
            "/label/answer",
            Some(&csrf),
            Some(json!({"assignment": "x", "choice": "left", "key": "1", "decision_ms": 1}))
        )
    );
    assert_eq!(s, 400);
    let (s, _, _) = checked!(
        "post",
        "/label/answer",
        post("/label/answer", Some(&csrf), Some(json!({"assignment": a})))
    );
    assert_eq!(s, 422);
    let (s, _, v) = checked!(
        "post",
        "/label/undo",
        post("/label/undo", Some(&csrf), None)
    );
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["assignment"]["id"], a.as_str());
    let (s, _, v) = checked!(
        "post",
        "/label/undo",
        post("/label/undo", Some(&csrf), None)
    );
    assert_eq!((s, &v["error"]["code"]), (409, &json!("nothing_to_undo")));
    // The pages and their files.
    let (s, _, _) = checked!("get", "/", get("/", None));
    assert_eq!(s, 200);
    let (s, _, _) = checked!("get", "/static/label.js", get("/static/label.js", None));
    assert_eq!(s, 200);
    let (s, _, _) = checked!("get", "/static/style.css", get("/static/style.css", None));
    assert_eq!(s, 200);
    let (s, _, _) = checked!("get", "/favicon.ico", get("/favicon.ico", None));
    assert_eq!(s, 204);
    let (s, _, _) = checked!("get", "/admin", get("/admin", None));
    assert_eq!(s, 200);
    let (s, _, _) = checked!("get", "/static/admin.js", get("/static/admin.js", None));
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
