//! Storage: plain SQL in small functions that take an executor, so that one transaction can
//! span several of them. Two backends run the same SQL text through sqlx's `Any` driver:
//!
//! - **SQLite** (the embedded default): one file in WAL mode, pragmas set on every connection, a
//!   single writer connection (every write transaction `BEGIN IMMEDIATE`, so writers queue on
//!   the pool instead of failing with `SQLITE_BUSY` half-way) and a pool of readers.
//! - **PostgreSQL** (`--database-url postgres://…`): one pool for reads and writes, shared by
//!   any number of server and worker processes on any machines; claims use
//!   `FOR UPDATE SKIP LOCKED` ([`jobs::claim`]) and wake-ups arrive by LISTEN/NOTIFY
//!   ([`Db::listen`]).
//!
//! The SQL both run is the common dialect: `$n` parameters, `RETURNING`, `ON CONFLICT`, and
//! every integer (flags too) a 64-bit integer; each backend has its own migration set with the
//! same tables (`migrations/sqlite`, `migrations/postgres`).

pub mod datasets;
pub mod experience;
pub mod feedback;
pub mod jobs;
pub mod policies;
pub mod rollouts;
pub mod tokens;
pub mod traces;

use std::path::Path;
use std::time::Duration;

use anyhow::Context;
use sqlx::any::AnyPoolOptions;
use sqlx::AnyPool;
use sqlx::{Any, Executor, Transaction};

/// The database file's name inside the data directory.
pub const DB_FILE: &str = "hilt.sqlite";

static SQLITE_MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations/sqlite");
static POSTGRES_MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations/postgres");

/// Pragmas of every SQLite connection (besides its busy timeout). FULL: a write acknowledged to
/// a client survives a power cut, not only a crash.
const SQLITE_PRAGMAS: &str = "PRAGMA foreign_keys = ON;
    PRAGMA synchronous = FULL; PRAGMA temp_store = memory; PRAGMA cache_size = -32000;";

/// How long a connection of [`Db::connect`] waits for SQLite's write lock (its busy timeout):
/// long enough that a training worker's checkpoint or outcome outlasts another process's write.
/// Request handlers wait less ([`Db::connect_with`], the server's `--db-lock-wait-ms`) and
/// answer 503 with `Retry-After` instead.
pub const SQLITE_BUSY_TIMEOUT: Duration = Duration::from_secs(10);

/// The LISTEN/NOTIFY channel of the job queue (see `migrations/postgres/0001_init.sql`).
pub const JOBS_CHANNEL: &str = "hilt_jobs";

/// Which database a process uses: chosen once, from the configuration.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    /// The SQLite file in this data directory.
    DataDir(std::path::PathBuf),
    /// A PostgreSQL server (`postgres://` or `postgresql://` URL).
    Postgres(String),
}

impl Location {
    /// `database_url` when one is given (it must be PostgreSQL's), else the data directory.
    pub fn new(data_dir: &Path, database_url: Option<&str>) -> anyhow::Result<Location> {
        match database_url {
            None => Ok(Location::DataDir(data_dir.to_path_buf())),
            Some(url) if url.starts_with("postgres://") || url.starts_with("postgresql://") => {
                Ok(Location::Postgres(url.to_string()))
            }
            Some(url) => anyhow::bail!(
                "--database-url must be a postgres:// URL (got {:?}); without it hilt uses \
                 SQLite in --data-dir",
                redact(url)
            ),
        }
    }

    /// For messages: the file, or the URL without its password.
    pub fn describe(&self) -> String {
        match self {
            Location::DataDir(dir) => dir.join(DB_FILE).display().to_string(),
            Location::Postgres(url) => redact(url),
        }
    }
}

/// A URL with its password (if any) replaced by `***`.
pub fn redact(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    let (authority, tail) = rest.split_at(rest.find('/').unwrap_or(rest.len()));
    match authority.rsplit_once('@') {
        Some((userinfo, host)) if userinfo.contains(':') => {
            let user = userinfo.split(':').next().unwrap_or_default();
            format!("{scheme}://{user}:***@{host}{tail}")
        }
        _ => url.to_string(),
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

/// The pools of one database.
#[derive(Clone, Debug)]
pub struct Db {
    /// Where writes go: SQLite's one writer connection, or the PostgreSQL pool.
    pub writer: AnyPool,
    /// Where reads go: SQLite's read-only connections, or the same PostgreSQL pool.
    pub reader: AnyPool,
    pub backend: Backend,
    location: Location,
}

/// A write transaction (`BEGIN IMMEDIATE` on SQLite's writer).
pub type WriteTx = Transaction<'static, Any>;

/// `sqlite://` URL of a file, percent-encoded so that any path survives URL parsing.
fn sqlite_url(path: &Path, mode: &str) -> String {
    let mut url = String::from("sqlite://");
    for b in path.to_string_lossy().bytes() {
        match b {
            b'a'..=b'z' | b'A'..=b'Z' | b'0'..=b'9' | b'/' | b'-' | b'_' | b'.' => {
                url.push(b as char)
            }
            _ => url.push_str(&format!("%{b:02X}")),
        }
    }
    url.push_str("?mode=");
    url.push_str(mode);
    url
}

fn sqlite_pool(max: u32, busy: Duration) -> AnyPoolOptions {
    let busy = format!("PRAGMA busy_timeout = {};", busy.as_millis());
    AnyPoolOptions::new()
        .max_connections(max)
        .acquire_timeout(Duration::from_secs(30))
        .after_connect(move |conn, _| {
            let busy = busy.clone();
            Box::pin(async move {
                conn.execute(SQLITE_PRAGMAS).await?;
                conn.execute(busy.as_str()).await?;
                Ok(())
            })
        })
}

impl Db {
    /// Opens the database at `location` and applies its migrations. `readers`: SQLite's read
    /// connections; a PostgreSQL pool gets `readers + 2` connections.
    /// A lock another writer holds is waited for [`SQLITE_BUSY_TIMEOUT`] on SQLite and
    /// without end on PostgreSQL: the connections of a process that trains.
    pub async fn connect(location: &Location, readers: u32) -> anyhow::Result<Db> {
        Db::connect_with(location, readers, None).await
    }

    /// As [`Db::connect`], except that a statement waits at most `lock_wait` for a lock
    /// (SQLite's busy timeout, PostgreSQL's `lock_timeout`), then fails with a busy error
    /// (which the HTTP layer answers 503 with `Retry-After`): the connections of request
    /// handlers, whose clients should hear promptly that the database is busy.
    pub async fn connect_with(
        location: &Location,
        readers: u32,
        lock_wait: Option<Duration>,
    ) -> anyhow::Result<Db> {
        match location {
            Location::DataDir(dir) => {
                Db::open_with(dir, readers, lock_wait.unwrap_or(SQLITE_BUSY_TIMEOUT)).await
            }
            Location::Postgres(url) => {
                sqlx::any::install_default_drivers();
                let set_lock_timeout =
                    lock_wait.map(|w| format!("SET lock_timeout = {}", w.as_millis().max(1)));
                let pool = AnyPoolOptions::new()
                    .max_connections(readers.max(1) + 2)
                    .acquire_timeout(Duration::from_secs(30))
                    .after_connect(move |conn, _| {
                        let set = set_lock_timeout.clone();
                        Box::pin(async move {
                            if let Some(set) = set {
                                conn.execute(set.as_str()).await?;
                            }
                            Ok(())
                        })
                    })
                    .connect(url)
                    .await
                    .with_context(|| format!("connecting to {}", redact(url)))?;
                POSTGRES_MIGRATOR
                    .run(&pool)
                    .await
                    .context("applying the database migrations")?;
                Ok(Db {
                    writer: pool.clone(),
                    reader: pool,
                    backend: Backend::Postgres,
                    location: location.clone(),
                })
            }
        }
    }

    /// Opens (creating if needed) the SQLite database in `data_dir` and applies the migrations.
    pub async fn open(data_dir: &Path, readers: u32) -> anyhow::Result<Db> {
        Db::open_with(data_dir, readers, SQLITE_BUSY_TIMEOUT).await
    }

    async fn open_with(data_dir: &Path, readers: u32, busy: Duration) -> anyhow::Result<Db> {
        sqlx::any::install_default_drivers();
        create_data_dir(data_dir)?;
        let path = data_dir.join(DB_FILE);
        let writer = sqlite_pool(1, busy)
            .min_connections(1)
            .connect(&sqlite_url(&path, "rwc"))
            .await
            .with_context(|| format!("opening {}", path.display()))?;
        // Persistent in the file: set once, before any reader opens it.
        writer
            .execute("PRAGMA journal_mode = WAL")
            .await
            .with_context(|| format!("switching {} to WAL", path.display()))?;
        SQLITE_MIGRATOR
            .run(&writer)
            .await
            .context("applying the database migrations")?;
        // The database holds token hashes and the users' traces: owner only.
        for suffix in ["", "-wal", "-shm"] {
            let mut p = path.clone().into_os_string();
            p.push(suffix);
            let p = std::path::PathBuf::from(p);
            if p.exists() {
                restrict(&p, 0o600);
            }
        }
        let reader = sqlite_pool(readers.max(1), busy)
            .connect(&sqlite_url(&path, "ro"))
            .await
            .with_context(|| format!("opening {} for reading", path.display()))?;
        Ok(Db {
            writer,
            reader,
            backend: Backend::Sqlite,
            location: Location::DataDir(data_dir.to_path_buf()),
        })
    }

    /// Starts a write transaction. On SQLite `BEGIN IMMEDIATE` takes the write lock at once,
    /// so the transaction cannot fail later on a lock upgrade.
    pub async fn write(&self) -> sqlx::Result<WriteTx> {
        match self.backend {
            Backend::Sqlite => self.writer.begin_with("BEGIN IMMEDIATE").await,
            Backend::Postgres => self.writer.begin().await,
        }
    }

    /// Where this database lives, for messages.
    pub fn describe(&self) -> String {
        self.location.describe()
    }

    /// A listener on the job queue's channel (PostgreSQL only: `None` on SQLite, whose
    /// processes poll). Each notification is `queued` or `cancel:<job id>`.
    pub async fn listen(&self) -> anyhow::Result<Option<sqlx::postgres::PgListener>> {
        let Location::Postgres(url) = &self.location else {
            return Ok(None);
        };
        let mut listener = sqlx::postgres::PgListener::connect(url)
            .await
            .with_context(|| format!("connecting to {} to listen", redact(url)))?;
        listener.listen(JOBS_CHANNEL).await?;
        Ok(Some(listener))
    }

    /// Whether the pools answer (on PostgreSQL reader and writer are one pool).
    pub async fn ping(&self) -> bool {
        let writer = sqlx::query("SELECT 1").execute(&self.writer).await.is_ok();
        match self.backend {
            Backend::Sqlite => {
                writer && sqlx::query("SELECT 1").execute(&self.reader).await.is_ok()
            }
            Backend::Postgres => writer,
        }
    }

    pub async fn close(&self) {
        if self.backend == Backend::Sqlite {
            // What `optimize_on_close` did: refresh the planner's statistics where stale.
            let _ = self.writer.execute("PRAGMA optimize").await;
        }
        self.reader.close().await;
        self.writer.close().await;
    }
}
/// Creates the data directory if needed, owner only: it holds the SQLite database (token
/// hashes, the users' traces), the generated admin token and the session key.
pub fn create_data_dir(data_dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(data_dir)
        .with_context(|| format!("creating the data directory {}", data_dir.display()))?;
    restrict(data_dir, 0o700);
    Ok(())
}

/// Writes a file only its owner may read (mode 0600 from the start).
pub fn write_private(path: &std::path::Path, contents: &[u8]) -> anyhow::Result<()> {
    use std::io::Write;
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).create(true).truncate(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        opts.mode(0o600);
    }
    let mut f = opts.open(path)?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        f.set_permissions(std::fs::Permissions::from_mode(0o600))?;
    }
    f.write_all(contents)?;
    Ok(())
}

/// Sets the mode of a path the service owns; a failure (e.g. a mounted volume owned by
/// someone else) is logged, not fatal.
fn restrict(path: &Path, mode: u32) {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        if let Err(e) = std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)) {
            tracing::warn!(path = %path.display(), error = %e, "could not tighten permissions");
        }
    }
    #[cfg(not(unix))]
    let _ = (path, mode);
}

/// Now as Unix milliseconds, the unit of every time column.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// A Unix-milliseconds time as RFC 3339 UTC (`2024-05-01T12:00:00.123Z`).
pub fn rfc3339(ms: i64) -> String {
    let secs = ms.div_euclid(1000);
    let millis = ms.rem_euclid(1000);
    let days = secs.div_euclid(86_400);
    let rem = secs.rem_euclid(86_400);
    // Civil from days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = if m <= 2 { y + 1 } else { y };
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{millis:03}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// Parses a column that holds JSON written by this program.
pub fn from_json<T: serde::de::DeserializeOwned>(text: &str, what: &str) -> anyhow::Result<T> {
    serde_json::from_str(text).with_context(|| format!("decoding the stored {what}"))
}

/// Path of the database file (for messages).
pub fn db_path(data_dir: &Path) -> std::path::PathBuf {
    data_dir.join(DB_FILE)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_database_url_must_be_postgres_and_its_password_stays_out_of_messages() {
        let dir = Path::new("/data");
        assert_eq!(
            Location::new(dir, None).unwrap(),
            Location::DataDir(dir.into())
        );
        let pg = Location::new(dir, Some("postgres://hilt:s3cret@db:5432/hilt")).unwrap();
        assert_eq!(pg.describe(), "postgres://hilt:***@db:5432/hilt");
        assert_eq!(
            redact("postgresql://hilt@db/hilt?sslmode=require"),
            "postgresql://hilt@db/hilt?sslmode=require"
        );
        let err = Location::new(dir, Some("mysql://root:pw@db/hilt")).unwrap_err();
        assert!(err.to_string().contains("postgres://"), "{err}");
        assert!(!err.to_string().contains("pw"), "{err}");
    }

    #[test]
    fn sqlite_urls_survive_any_path() {
        assert_eq!(
            sqlite_url(Path::new("/tmp/a b/é?#.sqlite"), "ro"),
            "sqlite:///tmp/a%20b/%C3%A9%3F%23.sqlite?mode=ro"
        );
    }

    #[tokio::test]
    async fn a_data_dir_with_spaces_and_accents_opens_for_writing_and_reading() {
        let parent = tempfile::tempdir().unwrap();
        let dir = parent.path().join("my data é#1");
        let db = Db::open(&dir, 1).await.unwrap();
        let schema = crate::envs::bubblesort::schema();
        let made = datasets::insert(&db.writer, "d", &schema).await.unwrap();
        let read = datasets::get(&db.reader, made.id).await.unwrap().unwrap();
        assert_eq!(read.name, "d");
        db.close().await;
        assert!(dir.join(DB_FILE).exists());
    }

    #[test]
    fn times_format_as_rfc3339_utc() {
        assert_eq!(rfc3339(0), "1970-01-01T00:00:00.000Z");
        assert_eq!(rfc3339(1_709_251_199_999), "2024-02-29T23:59:59.999Z");
        assert_eq!(rfc3339(951_782_400_000), "2000-02-29T00:00:00.000Z");
    }
}
