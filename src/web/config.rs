//! The server's configuration, layered: a flag (or its env var) wins over the TOML file
//! (`--config`), which wins over the default. The binary's `serve`, `worker` and project
//! commands take these flags; [`ServeArgs::server_config`] is the one place they are merged.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use serde::Deserialize;

use super::ServerConfig;
use super::net::ConnLimits;
use crate::data::objects::{Objects, ObjectsUrl};
use crate::store::writer::WriterConfig;

/// Where a project lives; shared by every server subcommand.
#[derive(Args, Clone, Debug)]
pub struct Project {
    /// Data dir (content-addressed trajectories and videos) [default: ./pairlab-data]
    #[arg(long, env = "PAIRLAB_DATA")]
    pub data: Option<PathBuf>,
    /// Database URL or path [default: <data>/pairlab.sqlite]
    #[arg(long, env = "PAIRLAB_DATABASE")]
    pub database: Option<String>,
    /// Where trajectories, videos and posters are stored: `file://DIR` or `s3://bucket/prefix`
    /// (endpoint, region and credentials from `AWS_ENDPOINT_URL`, `AWS_REGION`,
    /// `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`) [default: the data dir]
    #[arg(long, env = "PAIRLAB_OBJECTS")]
    pub objects: Option<String>,
    /// A TOML file with any of: bind, data, database, objects, lease_secs, undo_secs, session_hours,
    /// max_body_kib, seed, secure_cookies, repeat_gap_pairs, repeat_gap_minutes. Flags and env
    /// vars win over it.
    #[arg(long, env = "PAIRLAB_CONFIG")]
    pub config: Option<PathBuf>,
}

#[derive(Deserialize, Default, Debug)]
#[serde(deny_unknown_fields)]
pub struct FileConfig {
    bind: Option<SocketAddr>,
    data: Option<PathBuf>,
    database: Option<String>,
    objects: Option<String>,
    lease_secs: Option<u64>,
    undo_secs: Option<u64>,
    session_hours: Option<u64>,
    max_body_kib: Option<usize>,
    seed: Option<u64>,
    secure_cookies: Option<bool>,
    repeat_gap_pairs: Option<i64>,
    repeat_gap_minutes: Option<i64>,
}

impl Project {
    pub fn file(&self) -> anyhow::Result<FileConfig> {
        let Some(p) = &self.config else {
            return Ok(FileConfig::default());
        };
        let text =
            std::fs::read_to_string(p).with_context(|| format!("config file {}", p.display()))?;
        toml::from_str(&text).with_context(|| format!("config file {}", p.display()))
    }

    /// The data dir and database; the data dir's registered models become usable in this
    /// process (`sim::models`), so every command that opens a data dir sees them.
    pub fn resolve(&self, file: &FileConfig) -> (PathBuf, String) {
        let data = self
            .data
            .clone()
            .or_else(|| file.data.clone())
            .unwrap_or_else(|| PathBuf::from("pairlab-data"));
        let database = self
            .database
            .clone()
            .or_else(|| file.database.clone())
            .unwrap_or_else(|| data.join("pairlab.sqlite").display().to_string());
        crate::sim::models::use_data_dir(&data);
        (data, database)
    }

    /// The object storage's URL (`--objects`, else the file's `objects`), parsed; `None`: the
    /// data dir.
    pub fn objects(&self, file: &FileConfig) -> anyhow::Result<Option<ObjectsUrl>> {
        let Some(u) = self.objects.as_ref().or(file.objects.as_ref()) else {
            return Ok(None);
        };
        Ok(Some(u.parse()?))
    }

    /// The data dir, the database and the object storage's URL.
    pub fn locate(&self) -> anyhow::Result<(PathBuf, String, Option<ObjectsUrl>)> {
        let file = self.file()?;
        let (data, database) = self.resolve(&file);
        Ok((data, database, self.objects(&file)?))
    }

    /// The project's object storage (made if missing, a bucket reached once).
    pub fn open_objects(&self) -> anyhow::Result<Objects> {
        let (data, _, url) = self.locate()?;
        Objects::open_url(&data, url.as_ref()).with_context(|| match &url {
            Some(u) => format!("objects {u} (data dir {})", data.display()),
            None => format!("data dir {}", data.display()),
        })
    }
}

#[derive(Args, Debug)]
pub struct ServeArgs {
    #[command(flatten)]
    pub project: Project,
    /// Address to listen on (port 0: any free port; the chosen one is printed) [default: 127.0.0.1:8080]
    #[arg(long, env = "PAIRLAB_BIND")]
    pub bind: Option<SocketAddr>,
    /// Seconds a leased pair stays with a labeler before returning to the queue [default: 300]
    #[arg(long, env = "PAIRLAB_LEASE_SECS")]
    pub lease_secs: Option<u64>,
    /// Seconds after an answer during which it can be undone [default: 30]
    #[arg(long, env = "PAIRLAB_UNDO_SECS")]
    pub undo_secs: Option<u64>,
    /// Seed of the left/right draw (a ChaCha20 CSPRNG) [default: from the OS]
    #[arg(long, env = "PAIRLAB_SEED")]
    pub seed: Option<u64>,
    /// Job workers inside the server (0: leave jobs to `pairlab worker` processes) [default: 1]
    #[arg(long, env = "PAIRLAB_WORKERS")]
    pub workers: Option<usize>,
    /// Run jobs on threads of the server process, not in supervised child processes (a job
    /// that aborts or is killed for memory then takes the server with it).
    #[arg(long, env = "PAIRLAB_JOBS_IN_PROCESS")]
    pub jobs_in_process: bool,
    /// Seconds a client has to send a request's headers; also how long an idle keep-alive
    /// connection stays open [default: 10]
    #[arg(long, env = "PAIRLAB_HEADER_TIMEOUT_SECS")]
    pub header_timeout_secs: Option<u64>,
    /// Seconds a request's handler may take before the client gets 408 [default: 300]
    #[arg(long, env = "PAIRLAB_REQUEST_TIMEOUT_SECS")]
    pub request_timeout_secs: Option<u64>,
    /// Connections open at once; one over it is answered 503 [default: half the open-file
    /// limit]
    #[arg(long, env = "PAIRLAB_MAX_CONNECTIONS")]
    pub max_connections: Option<usize>,
    /// Requests in flight per client (its session cookie or bearer token, else its address);
    /// more are answered 429 [default: 32]
    #[arg(long, env = "PAIRLAB_MAX_IN_FLIGHT_PER_CLIENT")]
    pub max_in_flight_per_client: Option<usize>,
    /// A repeat is handed to a labeler only this many pairs after its original ... [default: 20]
    #[arg(long, env = "PAIRLAB_REPEAT_GAP_PAIRS")]
    pub repeat_gap_pairs: Option<i64>,
    /// ... or this many minutes after it, whichever comes first [default: 10]
    #[arg(long, env = "PAIRLAB_REPEAT_GAP_MINUTES")]
    pub repeat_gap_minutes: Option<i64>,
    /// Mark session cookies `Secure` (serve behind TLS, e.g. a TLS-terminating proxy).
    #[arg(long, env = "PAIRLAB_SECURE_COOKIES")]
    pub secure_cookies: bool,
    /// An admin API token to accept (at least 16 characters).
    #[arg(long, env = "PAIRLAB_ADMIN_TOKEN", hide_env_values = true)]
    pub admin_token: Option<String>,
}

pub fn writer_config(file: &FileConfig, a: Option<&ServeArgs>) -> WriterConfig {
    let d = WriterConfig::default();
    WriterConfig {
        lease: a
            .and_then(|a| a.lease_secs)
            .or(file.lease_secs)
            .map(Duration::from_secs)
            .unwrap_or(d.lease),
        undo_window: a
            .and_then(|a| a.undo_secs)
            .or(file.undo_secs)
            .map(Duration::from_secs)
            .unwrap_or(d.undo_window),
        seed: a.and_then(|a| a.seed).or(file.seed),
        repeat_gap: crate::store::labels::RepeatGap {
            pairs: a
                .and_then(|a| a.repeat_gap_pairs)
                .or(file.repeat_gap_pairs)
                .unwrap_or(d.repeat_gap.pairs)
                .max(0),
            ms: a
                .and_then(|a| a.repeat_gap_minutes)
                .or(file.repeat_gap_minutes)
                .map_or(d.repeat_gap.ms, |m| m.max(0) * 60_000),
        },
        ..d
    }
}

impl ServeArgs {
    /// The flags over the file over the defaults.
    pub fn server_config(&self) -> anyhow::Result<ServerConfig> {
        let a = self;
        let file = a.project.file()?;
        let (data, database) = a.project.resolve(&file);
        let objects = a.project.objects(&file)?;
        Ok(ServerConfig {
            objects,
            bind: a
                .bind
                .or(file.bind)
                .unwrap_or_else(|| SocketAddr::from(([127, 0, 0, 1], 8080))),
            data,
            database,
            writer: writer_config(&file, Some(a)),
            session_ttl: Duration::from_secs(3600 * file.session_hours.unwrap_or(24 * 7)),
            max_body: 1024 * file.max_body_kib.unwrap_or(1024),
            admin_token: a.admin_token.clone(),
            workers: a.workers.unwrap_or(1),
            jobs_in_process: a.jobs_in_process,
            exe: std::env::current_exe().context("finding this binary (the model compiler)")?,
            secure_cookies: a.secure_cookies || file.secure_cookies.unwrap_or(false),
            conn: {
                let d = ConnLimits::default();
                ConnLimits {
                    header_timeout: a
                        .header_timeout_secs
                        .map_or(d.header_timeout, Duration::from_secs),
                    request_timeout: a
                        .request_timeout_secs
                        .map_or(d.request_timeout, Duration::from_secs),
                    max_connections: a.max_connections.unwrap_or(d.max_connections).max(1),
                    per_client: a.max_in_flight_per_client.unwrap_or(d.per_client).max(1),
                }
            },
        })
    }
}
