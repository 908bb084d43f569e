//! Every SQL query of pairlab (sqlx on SQLite, WAL). Nothing outside this module writes SQL.
//!
//! Reads go through a small pool. Every write goes through one writer task
//! ([`writer::Writer`]) that groups whatever requests are waiting into one transaction and
//! answers them after the commit: SQLite has a single writer anyway, and one synced commit for
//! many labels is what keeps throughput up while every acknowledged label is on disk
//! (`synchronous = FULL`: the WAL is fsynced at each commit).

pub mod auth;
pub mod catalog;
pub mod events;
pub mod exclusions;
pub mod jobs;
pub mod labels;
pub mod loops;
pub mod projects;
pub mod queue;
pub mod secrets;
pub mod stats;
pub mod writer;

use std::str::FromStr;
use std::time::Duration;

use sha2::{Digest, Sha256};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteConnection, SqliteJournalMode, SqlitePool, SqlitePoolOptions,
    SqliteSynchronous,
};
use sqlx::{ConnectOptions, Connection};

pub use writer::Writer;

/// The SQLite migrations (`migrations/`, byte-identical once applied: sqlx checks their
/// checksums, so an existing data dir keeps opening).
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations");

/// The PostgreSQL migrations (`migrations-postgres/`): the same schema, held to the SQLite
/// one by `tests/it/postgres.rs`. The store's queries do not run on PostgreSQL yet.
pub static POSTGRES_MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations-postgres");

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database {url}: {source}")]
    Open { url: String, source: sqlx::Error },
    #[error("database migrations: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("database: {0}")]
    Sql(#[from] sqlx::Error),
    #[error("the database writer has stopped")]
    WriterGone,
    /// The database stayed locked by other writers through every retry ([`retry_busy`]):
    /// contention, not a fault; the web layer answers 503 with `Retry-After`.
    #[error("{0}")]
    Busy(String),
    #[error("{0}")]
    Invalid(String),
}

/// The database: a read pool plus the single writer.
#[derive(Clone)]
pub struct Store {
    pub read: SqlitePool,
    /// For the rare writes outside labeling (catalog, labelers, tokens, sessions); one
    /// connection, taking SQLite's write lock only for its own short transactions.
    pub write: SqlitePool,
    pub writer: Writer,
}

fn options(url: &str) -> Result<SqliteConnectOptions, StoreError> {
    let open = |source| StoreError::Open {
        url: url.to_string(),
        source,
    };
    Ok(SqliteConnectOptions::from_str(url)
        .map_err(open)?
        .create_if_missing(true)
        .journal_mode(SqliteJournalMode::Wal)
        // FULL: a commit returns only after the WAL is on disk, so an acknowledged label
        // survives a power cut, not just a killed process.
        .synchronous(SqliteSynchronous::Full)
        .foreign_keys(true)
        .busy_timeout(Duration::from_secs(10))
        .disable_statement_logging())
}

impl Store {
    /// Opens (creating if missing) the database at `url` (`sqlite:path` or a path), runs the
    /// migrations and starts the writer.
    pub async fn open(url: &str, config: writer::WriterConfig) -> Result<Store, StoreError> {
        let url = if url.starts_with("sqlite:") {
            url.to_string()
        } else {
            format!("sqlite:{url}")
        };
        let opts = options(&url)?;
        // The labeling writer never checkpoints in its commit path (a checkpoint there is a
        // latency spike for every request of the batch); a background task does it instead.
        let mut conn =
            SqliteConnection::connect_with(&opts.clone().pragma("wal_autocheckpoint", "0"))
                .await
                .map_err(|source| StoreError::Open {
                    url: url.clone(),
                    source,
                })?;
        MIGRATOR.run(&mut conn).await?;
        let read = SqlitePoolOptions::new()
            .max_connections(2)
            .connect_with(opts.clone().read_only(true))
            .await
            .map_err(|source| StoreError::Open {
                url: url.clone(),
                source,
            })?;
        let write = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(opts)
            .await
            .map_err(|source| StoreError::Open {
                url: url.clone(),
                source,
            })?;
        let writer = Writer::start(conn, config);
        tokio::spawn(checkpoints(write.clone()));
        Ok(Store {
            read,
            write,
            writer,
        })
    }
}

/// Copies the WAL back into the database file every five seconds, off the writer's path. PASSIVE:
/// it never waits for (or blocks) the writer; the WAL stays bounded because each pass catches
/// up with whatever was committed before it.
async fn checkpoints(pool: SqlitePool) {
    let mut tick = tokio::time::interval(Duration::from_secs(5));
    loop {
        tick.tick().await;
        if let Err(e) = sqlx::query("PRAGMA wal_checkpoint(PASSIVE)")
            .execute(&pool)
            .await
        {
            tracing::warn!("WAL checkpoint: {e}");
        }
    }
}

/// Whether `e` is SQLite's contention: `SQLITE_BUSY` (and `SQLITE_BUSY_SNAPSHOT`, a deferred
/// transaction whose snapshot another writer moved past) or `SQLITE_LOCKED`, by the primary
/// result code of the extended one sqlx reports.
pub fn is_busy(e: &sqlx::Error) -> bool {
    const SQLITE_BUSY: i64 = 5;
    const SQLITE_LOCKED: i64 = 6;
    match e {
        sqlx::Error::Database(d) => d
            .code()
            .and_then(|c| c.parse::<i64>().ok())
            .is_some_and(|c| matches!(c & 0xff, SQLITE_BUSY | SQLITE_LOCKED)),
        _ => false,
    }
}

impl StoreError {
    /// Contention ([`StoreError::Busy`], or a busy error not yet retried).
    pub fn is_busy(&self) -> bool {
        match self {
            StoreError::Busy(_) => true,
            StoreError::Sql(e) => is_busy(e),
            _ => false,
        }
    }
}

/// Attempts [`retry_busy`] makes in all.
pub const BUSY_ATTEMPTS: u32 = 4;

/// Runs `attempt` (one whole transaction, started with `BEGIN IMMEDIATE` when it reads before
/// it writes) again while it fails with contention ([`is_busy`]), [`BUSY_ATTEMPTS`] times in
/// all with a growing pause; then gives up with [`StoreError::Busy`] naming `what`.
///
/// Why both: each attempt already waits out a held lock (the connection's `busy_timeout`), but
/// a deferred transaction that read first gets `SQLITE_BUSY_SNAPSHOT` at its first write with
/// no wait at all, and a lock held past the timeout is still only contention. Every write
/// that reads first therefore begins `IMMEDIATE` (it takes the write lock before reading, so
/// its snapshot cannot go stale) and runs through here.
pub async fn retry_busy<T, F, Fut>(what: &str, mut attempt: F) -> Result<T, StoreError>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, StoreError>>,
{
    let mut pause = Duration::from_millis(50);
    for n in 1..=BUSY_ATTEMPTS {
        match attempt().await {
            Err(e) if e.is_busy() => {
                tracing::warn!(
                    "{what}: the database is busy (attempt {n} of {BUSY_ATTEMPTS}): {e}"
                );
                if n < BUSY_ATTEMPTS {
                    tokio::time::sleep(pause).await;
                    pause *= 4;
                }
            }
            r => return r,
        }
    }
    Err(StoreError::Busy(format!(
        "{what}: the database stayed busy with other writes through {BUSY_ATTEMPTS} attempts; nothing was changed, try again"
    )))
}

/// Now, in Unix milliseconds.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// SHA-256 of a secret token: what the database keeps instead of the token.
pub fn token_hash(token: &str) -> Vec<u8> {
    Sha256::digest(token.as_bytes()).to_vec()
}

/// A fresh secret (32 random bytes from the OS, hex).
pub fn new_secret() -> String {
    let mut b = [0u8; 32];
    // ThreadRng: ChaCha12 seeded from the OS, reseeded periodically.
    rand::RngCore::fill_bytes(&mut rand::rng(), &mut b);
    hex::encode(b)
}

/// A fresh in-memory database with the real migrations, for the store's unit tests: one
/// connection that never closes (an in-memory SQLite database lives as long as its
/// connection), so hold at most one `acquire()` at a time.
#[cfg(test)]
pub(crate) async fn memory_pool() -> SqlitePool {
    let opts = SqliteConnectOptions::from_str("sqlite::memory:")
        .expect("in-memory url")
        .foreign_keys(true);
    let pool = SqlitePoolOptions::new()
        .max_connections(1)
        .min_connections(1)
        .idle_timeout(None)
        .max_lifetime(None)
        .connect_with(opts)
        .await
        .expect("in-memory database");
    MIGRATOR.run(&pool).await.expect("migrations");
    pool
}
