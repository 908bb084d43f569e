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
