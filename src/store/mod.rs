//! Every SQL query of pairlab. Nothing outside this module writes SQL.
//!
//! One query text serves both databases: the queries go through sqlx's `Any` driver
//! ([`Pool`], [`Conn`]) to SQLite (WAL, the zero-config default) or PostgreSQL
//! (`--database postgres://…`), with `$N` placeholders (SQLite accepts them too). What differs
//! between the two is said once, in [`Backend`]: how a writing transaction begins, the
//! database clock. Flags are 0/1 integers in both schemas and are read through [`Flag`].
//!
//! Reads go through a small pool. Every write goes through one writer task
//! ([`writer::Writer`]) that groups whatever requests are waiting into one transaction and
//! answers them after the commit: SQLite has a single writer anyway, and one synced commit for
//! many labels is what keeps throughput up while every acknowledged label is on disk
//! (`synchronous = FULL`: the WAL is fsynced at each commit).

pub mod auth;
pub mod catalog;
pub mod copy;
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
use sqlx::any::{AnyConnectOptions, AnyPoolOptions};
use sqlx::sqlite::{SqliteConnectOptions, SqliteConnection, SqliteJournalMode, SqliteSynchronous};
use sqlx::{ConnectOptions, Connection, Executor};

pub use writer::Writer;

/// The SQLite migrations (`migrations/`, byte-identical once applied: sqlx checks their
/// checksums, so an existing data dir keeps opening).
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations");

/// The PostgreSQL migrations (`migrations-postgres/`): the same schema, held to the SQLite
/// one by `tests/it/postgres.rs`.
pub static POSTGRES_MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations-postgres");

/// The database type every query of the store is written for (sqlx's `Any`: SQLite or
/// PostgreSQL, chosen by the URL at run time).
pub type Db = sqlx::Any;
/// A pool of connections to the project's database.
pub type Pool = sqlx::AnyPool;
/// One connection to the project's database.
pub type Conn = sqlx::AnyConnection;
/// A transaction on the project's database.
pub type Tx = sqlx::Transaction<'static, Db>;

/// Which database is behind a [`Pool`]: the few places where their SQL differs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

impl Backend {
    fn of_url(url: &str) -> Backend {
        if url.starts_with("postgres:") || url.starts_with("postgresql:") {
            Backend::Postgres
        } else {
            Backend::Sqlite
        }
    }

    /// The database behind `pool`.
    pub fn of(pool: &Pool) -> Backend {
        Backend::of_url(pool.connect_options().database_url.as_str())
    }

    /// The database behind `conn`.
    pub fn of_conn(conn: &Conn) -> Backend {
        if conn.backend_name().eq_ignore_ascii_case("postgresql") {
            Backend::Postgres
        } else {
            Backend::Sqlite
        }
    }

    /// Begins a transaction that reads before it writes, so that what it read cannot change
    /// under it: SQLite takes its write lock at once (`IMMEDIATE`); PostgreSQL runs it
    /// `SERIALIZABLE`, and a conflict fails it with a serialization error, which
    /// [`retry_busy`] retries like SQLite's busy.
    pub fn begin_write(self) -> &'static str {
        match self {
            Backend::Sqlite => "BEGIN IMMEDIATE",
            Backend::Postgres => "BEGIN ISOLATION LEVEL SERIALIZABLE",
        }
    }

    /// Begins a transaction that takes rows off a queue (a job, a pair to render): SQLite
    /// takes its write lock at once; PostgreSQL runs it `READ COMMITTED`, its select taking
    /// rows `FOR UPDATE SKIP LOCKED` ([`Backend::skip_locked`]), so that claimers never wait
    /// on or conflict with one another.
    pub fn begin_queue(self) -> &'static str {
        match self {
            Backend::Sqlite => "BEGIN IMMEDIATE",
            Backend::Postgres => "BEGIN",
        }
    }

    /// What ends a queue's select: nothing on SQLite (one writer at a time already),
    /// `FOR UPDATE SKIP LOCKED` on PostgreSQL.
    pub fn skip_locked(self) -> &'static str {
        match self {
            Backend::Sqlite => "",
            Backend::Postgres => " FOR UPDATE SKIP LOCKED",
        }
    }

    /// The values of a JSON array of strings bound at `$n`, as a subquery (`x IN …`).
    pub fn json_strings(self, n: usize) -> String {
        match self {
            Backend::Sqlite => format!("(SELECT value FROM json_each(${n}))"),
            Backend::Postgres => format!("(SELECT json_array_elements_text(CAST(${n} AS JSON)))"),
        }
    }

    /// The text of the top-level field `key` of the JSON in column `col`.
    pub fn json_field(self, col: &str, key: &str) -> String {
        match self {
            Backend::Sqlite => format!("json_extract({col}, '$.{key}')"),
            Backend::Postgres => format!("(CAST({col} AS JSON) ->> '{key}')"),
        }
    }

    /// The database's clock, in Unix milliseconds, as an SQL expression: leases compare
    /// against one clock however many hosts their workers run on.
    pub fn now_sql(self) -> &'static str {
        match self {
            Backend::Sqlite => "CAST((julianday('now') - 2440587.5) * 86400000.0 AS INTEGER)",
            Backend::Postgres => "CAST(EXTRACT(EPOCH FROM clock_timestamp()) * 1000 AS BIGINT)",
        }
    }
}

/// Begins a writing transaction on `pool` ([`Backend::begin_write`]).
pub async fn begin_write(pool: &Pool) -> Result<Tx, sqlx::Error> {
    pool.begin_with(Backend::of(pool).begin_write()).await
}

/// A query built piece by piece, its values bound as `$1`, `$2`, … (sqlx's `QueryBuilder`
/// writes `?` for `Any`, which PostgreSQL refuses).
pub struct Sql {
    text: String,
    args: sqlx::any::AnyArguments<'static>,
}

impl Sql {
    pub fn new(text: &str) -> Sql {
        Sql {
            text: text.to_string(),
            args: Default::default(),
        }
    }

    pub fn push(&mut self, text: &str) -> &mut Sql {
        self.text.push_str(text);
        self
    }

    /// Appends the next placeholder and binds `value` to it.
    pub fn push_bind<T>(&mut self, value: T) -> &mut Sql
    where
        T: for<'q> sqlx::Encode<'q, Db> + sqlx::Type<Db> + Send + 'static,
    {
        use sqlx::Arguments;
        // Encoding into `Any`'s buffer only copies the value: it cannot fail for the types
        // the store binds; if it did, the query would fail on its missing value.
        if let Err(e) = self.args.add(value) {
            tracing::error!("binding a query value: {e}");
        }
        self.text.push_str(&format!("${}", self.args.len()));
        self
    }

    /// Runs it, every row read as an `O`.
    pub async fn fetch_all<O>(self, pool: &Pool) -> Result<Vec<O>, sqlx::Error>
    where
        O: for<'r> sqlx::FromRow<'r, sqlx::any::AnyRow> + Send + Unpin,
    {
        sqlx::query_as_with(&self.text, self.args)
            .fetch_all(pool)
            .await
    }
}

/// A 0/1 flag column, read as a `bool` (the schemas keep flags as integers; sqlx's `Any`
/// decodes no integer as a `bool`). Use with `#[sqlx(try_from = "Flag")]`, or `.0`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Flag(pub bool);

impl sqlx::Type<Db> for Flag {
    fn type_info() -> sqlx::any::AnyTypeInfo {
        <i64 as sqlx::Type<Db>>::type_info()
    }
    fn compatible(ty: &sqlx::any::AnyTypeInfo) -> bool {
        <i64 as sqlx::Type<Db>>::compatible(ty) || <bool as sqlx::Type<Db>>::compatible(ty)
    }
}

impl<'r> sqlx::Decode<'r, Db> for Flag {
    fn decode(value: sqlx::any::AnyValueRef<'r>) -> Result<Self, sqlx::error::BoxDynError> {
        match <i64 as sqlx::Decode<Db>>::decode(value.clone()) {
            Ok(i) => Ok(Flag(i != 0)),
            Err(_) => Ok(Flag(<bool as sqlx::Decode<Db>>::decode(value)?)),
        }
    }
}

impl From<Flag> for bool {
    fn from(f: Flag) -> bool {
        f.0
    }
}

/// A flag as the schemas store it (0/1).
pub fn flag(b: bool) -> i64 {
    i64::from(b)
}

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
    pub read: Pool,
    /// For the rare writes outside labeling (catalog, labelers, tokens, sessions); one
    /// connection, taking SQLite's write lock only for its own short transactions.
    pub write: Pool,
    pub writer: Writer,
    pub backend: Backend,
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
    /// Opens the database at `url` and runs its migrations: `postgres://…` (or
    /// `postgresql://…`) is a PostgreSQL server; anything else is a SQLite file (`sqlite:path`
    /// or a path), created if missing. Starts the writer.
    pub async fn open(url: &str, config: writer::WriterConfig) -> Result<Store, StoreError> {
        sqlx::any::install_default_drivers();
        match Backend::of_url(url) {
            Backend::Postgres => Store::open_postgres(url, config).await,
            Backend::Sqlite => Store::open_sqlite(url, config).await,
        }
    }

    async fn open_sqlite(url: &str, config: writer::WriterConfig) -> Result<Store, StoreError> {
        let url = if url.starts_with("sqlite:") {
            url.to_string()
        } else {
            format!("sqlite:{url}")
        };
        let open = |source| StoreError::Open {
            url: url.clone(),
            source,
        };
        // Migrations (and WAL, which the file keeps) on a native connection first.
        let opts = options(&url)?;
        let mut conn = SqliteConnection::connect_with(&opts).await.map_err(open)?;
        MIGRATOR.run(&mut conn).await?;
        conn.close().await.map_err(open)?;
        let path = opts.get_filename().to_string_lossy().into_owned();
        let any = |params: &str| -> Result<AnyConnectOptions, StoreError> {
            let u = format!("sqlite://{}{params}", encode_path(&path));
            Ok(AnyConnectOptions::from_str(&u)
                .map_err(open)?
                .disable_statement_logging()
                .clone())
        };
        let read = AnyPoolOptions::new()
            .max_connections(2)
            .after_connect(|c, _| Box::pin(async move { sqlite_pragmas(c, false).await }))
            .connect_with(any("?mode=ro")?)
            .await
            .map_err(open)?;
        let write = AnyPoolOptions::new()
            .max_connections(1)
            .after_connect(|c, _| Box::pin(async move { sqlite_pragmas(c, false).await }))
            .connect_with(any("?mode=rw")?)
            .await
            .map_err(open)?;
        // The labeling writer never checkpoints in its commit path (a checkpoint there is a
        // latency spike for every request of the batch); a background task does it instead.
        let mut writer_conn = Conn::connect_with(&any("?mode=rw")?).await.map_err(open)?;
        sqlite_pragmas(&mut writer_conn, true).await.map_err(open)?;
        let writer = Writer::start(writer_conn, config);
        tokio::spawn(checkpoints(write.clone()));
        Ok(Store {
            read,
            write,
            writer,
            backend: Backend::Sqlite,
        })
    }

    async fn open_postgres(url: &str, config: writer::WriterConfig) -> Result<Store, StoreError> {
        let open = |source| StoreError::Open {
            url: redact(url),
            source,
        };
        let opts = AnyConnectOptions::from_str(url)
            .map_err(open)?
            .disable_statement_logging()
            .clone();
        let mut conn = sqlx::PgConnection::connect(url).await.map_err(open)?;
        POSTGRES_MIGRATOR.run(&mut conn).await?;
        conn.close().await.map_err(open)?;
        let read = AnyPoolOptions::new()
            .max_connections(4)
            .connect_with(opts.clone())
            .await
            .map_err(open)?;
        let write = AnyPoolOptions::new()
            .max_connections(4)
            .connect_with(opts.clone())
            .await
            .map_err(open)?;
        let writer_conn = Conn::connect_with(&opts).await.map_err(open)?;
        let writer = Writer::start(writer_conn, config);
        Ok(Store {
            read,
            write,
            writer,
            backend: Backend::Postgres,
        })
    }
}

/// `url` without its password, for messages and logs.
pub fn redact(url: &str) -> String {
    match url::Url::parse(url) {
        Ok(mut u) if u.password().is_some() => {
            let _ = u.set_password(Some("***"));
            u.to_string()
        }
        _ => url.to_string(),
    }
}

/// A file path as the path of a `sqlite://` URL (`%`, `?` and `#` escaped).
fn encode_path(path: &str) -> String {
    path.replace('%', "%25")
        .replace('?', "%3F")
        .replace('#', "%23")
}

/// What every SQLite connection of the store sets: FULL sync (a commit returns only after the
/// WAL is on disk, so an acknowledged label survives a power cut, not just a killed process),
/// foreign keys, a 10 s busy wait; the writer's also turns off automatic checkpoints.
async fn sqlite_pragmas(c: &mut Conn, writer: bool) -> Result<(), sqlx::Error> {
    c.execute("PRAGMA synchronous = FULL; PRAGMA foreign_keys = ON; PRAGMA busy_timeout = 10000;")
        .await?;
    if writer {
        c.execute("PRAGMA wal_autocheckpoint = 0;").await?;
    }
    Ok(())
}

/// Copies the WAL back into the database file every five seconds, off the writer's path. PASSIVE:
/// it never waits for (or blocks) the writer; the WAL stays bounded because each pass catches
/// up with whatever was committed before it.
async fn checkpoints(pool: Pool) {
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

/// Whether `e` is contention: SQLite's `SQLITE_BUSY` (and `SQLITE_BUSY_SNAPSHOT`, a deferred
/// transaction whose snapshot another writer moved past) or `SQLITE_LOCKED`, by the primary
/// result code of the extended one sqlx reports; PostgreSQL's serialization failure (`40001`),
/// deadlock (`40P01`) or lock not available (`55P03`).
pub fn is_busy(e: &sqlx::Error) -> bool {
    const SQLITE_BUSY: i64 = 5;
    const SQLITE_LOCKED: i64 = 6;
    match e {
        sqlx::Error::Database(d) => d.code().is_some_and(|c| {
            matches!(&*c, "40001" | "40P01" | "55P03")
                || c.parse::<i64>()
                    .is_ok_and(|c| matches!(c & 0xff, SQLITE_BUSY | SQLITE_LOCKED))
        }),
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

/// The test PostgreSQL server (the integration tests' harness, shared so that the store's
/// unit tests can run on it too).
#[cfg(test)]
#[path = "../../tests/it/pg.rs"]
pub(crate) mod pg_server;

/// A fresh database with the real migrations, for the store's unit tests: in memory on SQLite
/// (one connection that never closes, as an in-memory SQLite database lives as long as its
/// connection, so hold at most one `acquire()` at a time); with `PAIRLAB_TEST_STORE=postgres`,
/// a new database on the test PostgreSQL server ([`pg_server`]), on one connection as well.
#[cfg(test)]
pub(crate) async fn memory_pool() -> Pool {
    sqlx::any::install_default_drivers();
    let opts = AnyPoolOptions::new()
        .max_connections(1)
        .min_connections(1)
        .idle_timeout(None)
        .max_lifetime(None);
    if std::env::var("PAIRLAB_TEST_STORE").is_ok_and(|v| v == "postgres") {
        let pg = pg_server::server().expect("PAIRLAB_TEST_STORE=postgres: no test server");
        let url = pg.database("store").await;
        let pool = opts.connect(&url).await.expect("test database");
        POSTGRES_MIGRATOR.run(&pool).await.expect("migrations");
        return pool;
    }
    let pool = opts
        .after_connect(|c, _| {
            Box::pin(async move {
                c.execute("PRAGMA foreign_keys = ON;").await?;
                Ok(())
            })
        })
        .connect("sqlite::memory:")
        .await
        .expect("in-memory database");
    MIGRATOR.run(&pool).await.expect("migrations");
    pool
}

/// Stores a fieldless enum as TEXT with the given spellings (the serde ones): `Type`,
/// `Encode` and `Decode` for [`Db`]. An unknown spelling in the database is a decode error
/// that names the type and the text.
#[macro_export]
macro_rules! sql_text {
    ($t:ty { $($v:ident => $s:literal),+ $(,)? }) => {
        impl sqlx::Type<$crate::store::Db> for $t {
            fn type_info() -> sqlx::any::AnyTypeInfo {
                <str as sqlx::Type<$crate::store::Db>>::type_info()
            }
            fn compatible(ty: &sqlx::any::AnyTypeInfo) -> bool {
                <str as sqlx::Type<$crate::store::Db>>::compatible(ty)
            }
        }
        impl<'q> sqlx::Encode<'q, $crate::store::Db> for $t {
            fn encode_by_ref(
                &self,
                buf: &mut <$crate::store::Db as sqlx::Database>::ArgumentBuffer<'q>,
            ) -> Result<sqlx::encode::IsNull, sqlx::error::BoxDynError> {
                let s: &'static str = match self { $(<$t>::$v => $s,)+ };
                <&'q str as sqlx::Encode<'q, $crate::store::Db>>::encode(s, buf)
            }
        }
        impl<'r> sqlx::Decode<'r, $crate::store::Db> for $t {
            fn decode(
                value: sqlx::any::AnyValueRef<'r>,
            ) -> Result<Self, sqlx::error::BoxDynError> {
                let s = <&'r str as sqlx::Decode<'r, $crate::store::Db>>::decode(value)?;
                match s {
                    $($s => Ok(<$t>::$v),)+
                    other => Err(format!(
                        "{:?} is not a {} (one of {})",
                        other,
                        stringify!($t),
                        [$($s),+].join(", ")
                    ).into()),
                }
            }
        }
    };
}
