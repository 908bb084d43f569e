//! The HTTP server: one small router per area (labeling pages, API), merged here; shared
//! state; start-up from a config (flags, env vars or a TOML file, see `pairlab serve --help`).

pub mod admin;
pub mod api;
pub mod auth;
pub mod config;
pub mod error;
pub mod label;
pub mod media;
pub mod models;
pub mod net;
pub mod openapi;
pub mod uploads;

use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use tower_http::limit::RequestBodyLimitLayer;
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;

use crate::data::objects::Objects;
use crate::store::auth::{Role, Session};
use crate::store::writer::WriterConfig;
use crate::store::{Store, auth as store_auth};

/// Everything the server is started with.
#[derive(Clone, Debug)]
pub struct ServerConfig {
    pub bind: SocketAddr,
    /// Content-addressed trajectories and videos.
    pub data: PathBuf,
    /// `sqlite:<path>` or a path.
    pub database: String,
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

#[derive(Default)]
struct SessionCache {
    epoch: Option<std::time::SystemTime>,
    entries: HashMap<String, (i64, Session)>,
}

/// How long a looked-up session is trusted without asking the database again (changes that
/// take access back drop the cache at once; this bounds only edits made behind pairlab's back).
const SESSION_CACHE_MS: i64 = 5_000;

#[derive(Clone)]
pub struct AppState {
    pub store: Store,
    pub objects: Objects,
    pub config: Arc<ServerConfig>,
    /// Per project: (when, value) of the last count of its open pairs: every progress bar
    /// needs it, and counting on every answer would cost a scan per label.
    open_pairs: Arc<std::sync::Mutex<HashMap<i64, (i64, i64)>>>,
    /// Per labeler: (when, open pairs they touched), refreshed every two seconds.
    touched: Arc<std::sync::Mutex<HashMap<i64, (i64, i64)>>>,
    /// Sessions looked up in the last few seconds, by cookie secret, valid for one
    /// modification time of `<data>/auth.epoch`.
    sessions: Arc<std::sync::Mutex<SessionCache>>,
    epoch_file: std::path::PathBuf,
    /// The secret that fixes each assignment's media padding (`<data>/media.key`).
    pub media_key: [u8; 32],
}

impl AppState {
    /// The number of open pairs of `project`, at most a second old.
    pub async fn open_pairs(&self, project: i64) -> Result<i64, crate::store::StoreError> {
        let now = crate::store::now_ms();
        {
            let c = self.open_pairs.lock().expect("open-pairs cache");
            if let Some(&(at, n)) = c.get(&project)
                && now - at < 1000
            {
                return Ok(n);
            }
        }
        let n = crate::store::catalog::open_pairs(&self.store.read, project).await?;
        self.open_pairs
            .lock()
            .expect("open-pairs cache")
            .insert(project, (now, n));
        Ok(n)
    }

    /// The open pairs `labeler` holds or answered: exact for a short history, otherwise at
    /// most two seconds old (a long history costs a scan per answer).
    pub async fn touched_open(&self, labeler: i64) -> Result<i64, crate::store::StoreError> {
        let now = crate::store::now_ms();
        if let Some(&(at, n)) = self.touched.lock().expect("touched cache").get(&labeler)
            && now - at < 2000
        {
            return Ok(n);
        }
        let crate::store::catalog::TouchedOpen { open: n, scanned } =
            crate::store::catalog::touched_open(&self.store.read, labeler).await?;
        if scanned >= 200 {
            self.touched
                .lock()
                .expect("touched cache")
                .insert(labeler, (now, n));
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
            if let Some((at, s)) = c.entries.get(secret)
                && now - *at < SESSION_CACHE_MS
                && s.expires_at > now
            {
                return Ok(Some(s.clone()));
            }
        }
        let s = store_auth::session(&self.store.read, secret).await?;
        let mut c = self.sessions.lock().expect("session cache");
        if c.epoch != epoch {
            // Access changed while we read: do not cache what we read before it.
            return Ok(s);
        }
        if c.entries.len() > 10_000 {
            c.entries.retain(|_, (at, _)| now - *at < SESSION_CACHE_MS);
        }
        match &s {
            Some(s) => {
                c.entries.insert(secret.to_string(), (now, s.clone()));
            }
            None => {
                c.entries.remove(secret);
            }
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

/// A started (not yet serving) server: its state, its bound listener, and the admin token it
/// made at start-up, if it made one.
pub struct Prepared {
    pub state: AppState,
    pub listener: tokio::net::TcpListener,
    pub new_admin_token: Option<String>,
}

/// Opens the database (running migrations), the data dir, registers tokens and binds.
pub async fn prepare(config: ServerConfig) -> anyhow::Result<Prepared> {
    use anyhow::Context;
    let objects = Objects::open(&config.data)
        .with_context(|| format!("data dir {}", config.data.display()))?;
    let store = Store::open(&config.database, config.writer.clone()).await?;
    let json = crate::project::migrate::json_objects_left(&store, &objects).await?;
    if json > 0 {
        tracing::warn!(
            "{json} trajectory objects are still JSON from an older pairlab: they are read as they are; `pairlab migrate --data {}` converts them to Parquet",
            config.data.display()
        );
    }
    let mut new_admin_token = None;
    if let Some(t) = &config.admin_token {
        if t.len() < 16 {
            anyhow::bail!("the admin token must be at least 16 characters");
        }
        store_auth::ensure_token(&store.write, store_auth::CONFIG_TOKEN, Role::Admin, t).await?;
    }
    // A token given by flag lives only while it is given.
    let retired =
        store_auth::retire_config_tokens(&store.write, config.admin_token.as_deref()).await?;
    if retired > 0 {
        tracing::info!("revoked {retired} earlier --admin-token token(s) no longer configured");
    }
    if config.admin_token.is_none()
        && store_auth::count_tokens(&store.read, Role::Admin).await? == 0
    {
        new_admin_token =
            Some(store_auth::create_token(&store.write, "first admin", Role::Admin, None).await?);
    }
    let listener = tokio::net::TcpListener::bind(config.bind)
        .await
        .with_context(|| format!("binding {}", config.bind))?;
    Ok(Prepared {
        state: AppState {
            store,
            objects,
            sessions: Arc::default(),
            epoch_file: store_auth::epoch_path(&config.data),
            media_key: media::secret(&config.data)
                .with_context(|| format!("the media key in {}", config.data.display()))?,
            config: Arc::new(config),
            open_pairs: Arc::new(std::sync::Mutex::new(HashMap::new())),
            touched: Arc::default(),
        },
        listener,
        new_admin_token,
    })
}

/// Serves until Ctrl-C or SIGTERM, then finishes the requests in flight.
pub async fn serve(p: Prepared) -> anyhow::Result<()> {
    let c = &p.state.config;
    let runner = if c.jobs_in_process {
        crate::jobs::worker::Runner::InProcess
    } else {
        crate::jobs::worker::Runner::child(&c.data, &c.database)?
    };
    crate::jobs::worker::spawn(
        p.state.store.clone(),
        p.state.objects.clone(),
        c.workers,
        runner,
    );
    let limits = p.state.config.conn.clone();
    let app = app(p.state);
    net::run(p.listener, app, limits, shutdown()).await?;
    Ok(())
}

/// Resolves on Ctrl-C or SIGTERM.
pub async fn shutdown() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}
