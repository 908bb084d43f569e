//! The HTTP server: one small router per area (labeling pages, API), merged here; shared
//! state; start-up from a config (flags, env vars or a TOML file, see `pairlab serve --help`).

pub mod api;
pub mod auth;
pub mod error;
pub mod label;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use tower_http::limit::RequestBodyLimitLayer;

use crate::data::objects::Objects;
use crate::store::auth::Role;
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
}

impl ServerConfig {
    pub fn session_ttl_ms(&self) -> i64 {
        self.session_ttl.as_millis() as i64
    }
}

#[derive(Clone)]
pub struct AppState {
    pub store: Store,
    pub objects: Objects,
    pub config: Arc<ServerConfig>,
}

/// The application: every route, with the body-size limit.
pub fn app(state: AppState) -> Router {
    let limit = state.config.max_body;
    Router::new()
        .merge(label::router())
        .merge(api::router())
        .layer(DefaultBodyLimit::max(limit))
        .layer(RequestBodyLimitLayer::new(limit))
        .with_state(state)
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
    let mut new_admin_token = None;
    if let Some(t) = &config.admin_token {
        if t.len() < 16 {
            anyhow::bail!("the admin token must be at least 16 characters");
        }
        store_auth::ensure_token(&store.write, "from config", Role::Admin, t).await?;
    } else if store_auth::count_tokens(&store.read, Role::Admin).await? == 0 {
        new_admin_token =
            Some(store_auth::create_token(&store.write, "first admin", Role::Admin).await?);
    }
    let listener = tokio::net::TcpListener::bind(config.bind)
        .await
        .with_context(|| format!("binding {}", config.bind))?;
    Ok(Prepared {
        state: AppState {
            store,
            objects,
            config: Arc::new(config),
        },
        listener,
        new_admin_token,
    })
}

/// Serves until Ctrl-C or SIGTERM, then finishes the requests in flight.
pub async fn serve(p: Prepared) -> anyhow::Result<()> {
    let app = app(p.state);
    axum::serve(p.listener, app)
        .with_graceful_shutdown(shutdown())
        .await?;
    Ok(())
}

async fn shutdown() {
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
