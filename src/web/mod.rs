//! The HTTP server: one small router per area (labeling pages, API), merged here, and the
//! state the handlers share. Start-up (the database, the object storage, tokens, workers,
//! the listener) is [`crate::app`]; the config comes from flags, env vars or a TOML file
//! ([`config`], `pairlab serve --help`).

pub mod admin;
pub mod api;
pub mod auth;
pub mod cache;
pub mod config;
pub mod error;
pub mod events;
pub mod label;
pub mod media;
pub mod models;
pub mod net;
pub mod openapi;
pub mod query;
pub mod uploads;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use tower_http::limit::RequestBodyLimitLayer;
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;

use crate::data::objects::Objects;
use crate::store::auth::Session;
use crate::store::writer::WriterConfig;
use crate::store::{Store, auth as store_auth};
use cache::TtlCache;

/// Everything the server is started with.
#[derive(Clone, Debug)]
pub struct ServerConfig {
    pub bind: SocketAddr,
    /// Content-addressed trajectories and videos.
    pub data: PathBuf,
    /// `sqlite:<path>` or a path.
    pub database: String,
    /// Where the objects are (`None`: the data dir).
    pub objects: Option<crate::data::objects::ObjectsUrl>,
    pub writer: WriterConfig,
    pub session_ttl: Duration,
    /// Largest request body accepted, in bytes.
    pub max_body: usize,
    /// An admin token to accept (e.g. from PAIRLAB_ADMIN_TOKEN); without one and with no admin
    /// token in the database, one is made and printed at start-up.
    pub admin_token: Option<String>,
    /// Job workers inside the server (0: only `pairlab worker` processes run jobs).
    pub workers: usize,
    /// Run jobs on threads of the server process instead of supervised child processes.
    pub jobs_in_process: bool,
    /// Timeouts and caps on connections and requests.
    pub conn: net::ConnLimits,
    /// Session cookies carry `Secure` (set when the server is reached over TLS, e.g. behind
    /// a TLS-terminating proxy).
    pub secure_cookies: bool,
    /// The `pairlab` binary: uploaded models are compiled in child processes of it
    /// (`models compile-child`).
    pub exe: PathBuf,
}

impl ServerConfig {
    pub fn session_ttl_ms(&self) -> i64 {
        self.session_ttl.as_millis() as i64
    }
}

/// Looked-up sessions, valid for one modification time of `<data>/auth.epoch`.
struct SessionCache {
    epoch: Option<std::time::SystemTime>,
    entries: TtlCache<String, Session>,
}

/// How long a looked-up session is trusted without asking the database again (changes that
/// take access back drop the cache at once; this bounds only edits made behind pairlab's back).
const SESSION_CACHE_MS: i64 = 5_000;
/// How old a project's count of open pairs (every progress bar needs it) may be.
const OPEN_PAIRS_MS: i64 = 1_000;
/// How old a labeler's count of touched open pairs may be (once it costs a long scan).
const TOUCHED_MS: i64 = 2_000;
/// Entries any one cache holds at most.
const CACHE_ENTRIES: usize = 10_000;

#[derive(Clone)]
pub struct AppState {
    pub store: Store,
    pub objects: Objects,
    pub config: Arc<ServerConfig>,
    /// Per project, the count of its open pairs: counting on every answer would cost a scan
    /// per label.
    open_pairs: Arc<Mutex<TtlCache<i64, i64>>>,
    /// Per labeler, the open pairs they touched.
    touched: Arc<Mutex<TtlCache<i64, i64>>>,
    sessions: Arc<Mutex<SessionCache>>,
    epoch_file: std::path::PathBuf,
    /// The secret that fixes each assignment's media padding (`<data>/media.key`).
    pub media_key: [u8; 32],
    /// The event stream's broadcast (`/api/v1/events`; its watcher is started with the server).
    pub events: events::Events,
}

impl AppState {
    /// The state of a server on these backends (start-up is [`crate::app::Application`]).
    pub fn new(
        store: Store,
        objects: Objects,
        config: ServerConfig,
        media_key: [u8; 32],
    ) -> AppState {
        AppState {
            store,
            objects,
            sessions: Arc::new(Mutex::new(SessionCache {
                epoch: None,
                entries: TtlCache::new(SESSION_CACHE_MS, CACHE_ENTRIES),
            })),
            epoch_file: store_auth::epoch_path(&config.data),
            media_key,
            config: Arc::new(config),
            open_pairs: Arc::new(Mutex::new(TtlCache::new(OPEN_PAIRS_MS, CACHE_ENTRIES))),
            touched: Arc::new(Mutex::new(TtlCache::new(TOUCHED_MS, CACHE_ENTRIES))),
            events: events::Events::default(),
        }
    }

    /// The number of open pairs of `project`, at most a second old.
    pub async fn open_pairs(&self, project: i64) -> Result<i64, crate::store::StoreError> {
        let now = crate::store::now_ms();
        if let Some(n) = self
            .open_pairs
            .lock()
            .expect("open-pairs cache")
            .get(&project, now)
        {
            return Ok(n);
        }
        let n = crate::store::catalog::open_pairs(&self.store.read, project).await?;
        self.open_pairs
            .lock()
            .expect("open-pairs cache")
            .put(project, n, now);
        Ok(n)
    }

    /// The open pairs `labeler` holds or answered: exact for a short history, otherwise at
    /// most two seconds old (a long history costs a scan per answer).
    pub async fn touched_open(&self, labeler: i64) -> Result<i64, crate::store::StoreError> {
        let now = crate::store::now_ms();
        if let Some(n) = self
            .touched
            .lock()
            .expect("touched cache")
            .get(&labeler, now)
        {
            return Ok(n);
        }
        let crate::store::catalog::TouchedOpen { open: n, scanned } =
            crate::store::catalog::touched_open(&self.store.read, labeler).await?;
        if scanned >= 200 {
            self.touched
                .lock()
                .expect("touched cache")
                .put(labeler, n, now);
        }
        Ok(n)
    }

    /// The live session of a cookie secret. Looked-up sessions are cached for a few seconds,
    /// and the cache is dropped whenever access was taken back (this process's own changes
    /// call [`AppState::access_changed`]; other processes', e.g. `pairlab labeler disable`,
    /// touch `<data>/auth.epoch`, whose mtime is checked on every lookup), so a disabled
    /// labeler's or an ended session fails on its next request.
    pub async fn session(&self, secret: &str) -> Result<Option<Session>, crate::store::StoreError> {
        let now = crate::store::now_ms();
        let epoch = std::fs::metadata(&self.epoch_file)
            .and_then(|m| m.modified())
            .ok();
        {
            let mut c = self.sessions.lock().expect("session cache");
            if c.epoch != epoch {
                c.entries.clear();
                c.epoch = epoch;
            }
            if let Some(s) = c.entries.get(&secret.to_string(), now)
                && s.expires_at > now
            {
                return Ok(Some(s));
            }
        }
        let s = store_auth::session(&self.store.read, secret).await?;
        let mut c = self.sessions.lock().expect("session cache");
        if c.epoch != epoch {
            // Access changed while we read: do not cache what we read before it.
            return Ok(s);
        }
        match &s {
            Some(s) => c.entries.put(secret.to_string(), s.clone(), now),
            None => c.entries.remove(&secret.to_string()),
        }
        Ok(s)
    }

    /// Access was taken back by this process: drop the session cache and tell other
    /// servers on the project (through `<data>/auth.epoch`).
    pub fn access_changed(&self) {
        self.sessions.lock().expect("session cache").entries.clear();
        if let Err(e) = store_auth::touch_epoch(&self.config.data) {
            tracing::warn!("touching {}: {e}", self.epoch_file.display());
        }
    }
}

/// Every route, with the body-size limit `limit`, each with its OpenAPI description
/// ([`openapi`]): what is served and what is documented come from one place.
pub fn routes(limit: usize) -> OpenApiRouter<AppState> {
    OpenApiRouter::with_openapi(openapi::ApiDoc::openapi())
        .merge(label::router())
        .merge(api::router())
        .merge(admin::router())
        .layer(DefaultBodyLimit::max(limit))
        .layer(RequestBodyLimitLayer::new(limit))
        // Added after the layers above: uploads have their own, larger limit.
        .merge(uploads::router())
        .merge(models::router())
}

/// The application: every route, with the body-size limit.
pub fn app(state: AppState) -> Router {
    let (router, _) = routes(state.config.max_body).split_for_parts();
    router
        .layer(axum::middleware::map_response(security_headers))
        .with_state(state)
}

/// Headers every response carries: scripts, styles, media and frames from this origin only
/// (the pages have no inline script or style), no MIME sniffing, no framing by other sites,
/// no referrer (invite links and assignment ids stay out of other sites' logs).
async fn security_headers(mut r: axum::response::Response) -> axum::response::Response {
    use axum::http::HeaderValue;
    let h = r.headers_mut();
    for (name, value) in [
        (
            "content-security-policy",
            "default-src 'self'; img-src 'self' data: blob:; media-src 'self' blob:; object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'",
        ),
        ("x-content-type-options", "nosniff"),
        ("x-frame-options", "DENY"),
        ("referrer-policy", "no-referrer"),
    ] {
        h.entry(name).or_insert(HeaderValue::from_static(value));
    }
    r
}
