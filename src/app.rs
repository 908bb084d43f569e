//! Start-up in one place (zero2prod's `startup.rs`): [`Application::build`] opens what the
//! server stands on (the database with its migrations, the object storage, the token
//! bootstrap, the media key), binds the listener, and [`Application::run_until_stopped`]
//! starts the job workers and serves until stopped. The `worker` command opens the same
//! backends through [`Backends::open`] and runs only the workers ([`run_workers`]). The web
//! layer (`web`) only routes and holds state; nothing below this file starts anything.
//!
//! This is where the backends are chosen: today a SQLite database (a path or `sqlite:` URL)
//! and a data dir of content-addressed files.

use std::future::Future;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use axum::Router;

use crate::data::objects::{ObjectError, Objects, ObjectsUrl};
use crate::jobs::worker::{self, Runner};
use crate::store::auth::{self as store_auth, Role};
use crate::store::writer::WriterConfig;
use crate::store::{Store, StoreError};
use crate::web::{self, AppState, ServerConfig};

/// Why the server or a worker could not start (or stopped serving).
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error("objects (data dir {}): {source}", dir.display())]
    Objects { dir: PathBuf, source: ObjectError },
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("the admin token must be at least 16 characters")]
    ShortAdminToken,
    #[error("binding {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("the media key in {}: {source}", dir.display())]
    MediaKey {
        dir: PathBuf,
        source: std::io::Error,
    },
    #[error("the job runner (the pairlab binary's path): {0}")]
    Runner(std::io::Error),
    #[error("serving: {0}")]
    Serve(std::io::Error),
}

/// What every process of a project stands on: its database and its object storage.
#[derive(Clone)]
pub struct Backends {
    pub store: Store,
    pub objects: Objects,
}

impl Backends {
    /// Opens the data dir's object storage and the database (running its migrations).
    pub async fn open(
        data: &Path,
        database: &str,
        objects: Option<&ObjectsUrl>,
        writer: WriterConfig,
    ) -> Result<Backends, StartError> {
        let objects = Objects::open_url(data, objects).map_err(|source| StartError::Objects {
            dir: data.to_path_buf(),
            source,
        })?;
        let store = Store::open(database, writer).await?;
        Ok(Backends { store, objects })
    }
}

/// How jobs run: on threads of this process, or each in a supervised child process of this
/// binary that opens the same data dir and database.
pub fn runner(in_process: bool, b: &Backends, database: &str) -> Result<Runner, StartError> {
    if in_process {
        Ok(Runner::InProcess)
    } else {
        Runner::child(b.objects.root(), database, b.objects.url()).map_err(StartError::Runner)
    }
}

/// Starts `slots` job workers on the backends (they run until the process ends).
pub fn run_workers(b: &Backends, slots: usize, runner: Runner, kinds: Option<Vec<&'static str>>) {
    worker::spawn(b.store.clone(), b.objects.clone(), slots, runner, kinds);
}

/// The server, built and bound, not yet serving.
pub struct Application {
    state: AppState,
    listener: tokio::net::TcpListener,
    new_admin_token: Option<String>,
}

impl Application {
    /// Opens the backends, registers the admin tokens, reads (or makes) the media key and
    /// binds `config.bind` (port 0: any free port, see [`Application::local_addr`]).
    pub async fn build(config: ServerConfig) -> Result<Application, StartError> {
        let b = Backends::open(
            &config.data,
            &config.database,
            config.objects.as_ref(),
            config.writer.clone(),
        )
        .await?;
        let json = crate::project::migrate::json_objects_left(&b.store, &b.objects).await?;
        if json > 0 {
            tracing::warn!(
                "{json} trajectory objects are still JSON from an older pairlab: they are read as they are; `pairlab migrate --data {}` converts them to Parquet",
                config.data.display()
            );
        }
        let new_admin_token = bootstrap_tokens(&b.store, config.admin_token.as_deref()).await?;
        let candidate =
            web::media::key_candidate(&config.data).map_err(|source| StartError::MediaKey {
                dir: config.data.clone(),
                source,
            })?;
        let media_key = crate::store::secrets::media_key(&b.store.write, candidate).await?;
        let listener = tokio::net::TcpListener::bind(config.bind)
            .await
            .map_err(|source| StartError::Bind {
                addr: config.bind,
                source,
            })?;
        Ok(Application {
            state: AppState::new(b.store, b.objects, config, media_key),
            listener,
            new_admin_token,
        })
    }

    /// The address actually bound.
    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// The admin token made at start-up (no admin token was configured or stored), to be
    /// shown once.
    pub fn new_admin_token(&self) -> Option<&str> {
        self.new_admin_token.as_deref()
    }

    /// The application's router on its state, for requests sent in process (tests); no
    /// workers run.
    pub fn router(&self) -> Router {
        web::app(self.state.clone())
    }

    /// Starts the configured job workers, the loops' supervisor and the event stream's
    /// watcher, and serves until `stop` resolves, then ends the event streams and finishes the
    /// requests in flight.
    pub async fn run_until_stopped(
        self,
        stop: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), StartError> {
        let c = self.state.config.clone();
        let b = Backends {
            store: self.state.store.clone(),
            objects: self.state.objects.clone(),
        };
        let runner = runner(c.jobs_in_process, &b, &c.database)?;
        run_workers(&b, c.workers, runner, None);
        crate::loops::supervisor::spawn(self.state.store.clone(), c.data.clone());
        let events = self.state.events.clone();
        events.spawn_watcher(self.state.store.clone(), std::time::Duration::from_secs(1));
        // Open event streams end when the server stops (they would hold its drain).
        let stop = async move {
            stop.await;
            events.close();
        };
        web::net::run(self.listener, web::app(self.state), c.conn.clone(), stop)
            .await
            .map_err(StartError::Serve)
    }
}

/// Registers the configured admin token (retiring earlier configured ones no longer given)
/// and, when no admin token exists at all, makes one and returns it.
async fn bootstrap_tokens(
    store: &Store,
    admin_token: Option<&str>,
) -> Result<Option<String>, StartError> {
    if let Some(t) = admin_token {
        if t.len() < 16 {
            return Err(StartError::ShortAdminToken);
        }
        store_auth::ensure_token(&store.write, store_auth::CONFIG_TOKEN, Role::Admin, t).await?;
    }
    // A token given by flag lives only while it is given.
    let retired = store_auth::retire_config_tokens(&store.write, admin_token).await?;
    if retired > 0 {
        tracing::info!("revoked {retired} earlier --admin-token token(s) no longer configured");
    }
    if admin_token.is_none() && store_auth::count_tokens(&store.read, Role::Admin).await? == 0 {
        return Ok(Some(
            store_auth::create_token(&store.write, "first admin", Role::Admin, None).await?,
        ));
    }
    Ok(None)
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
