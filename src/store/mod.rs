//! SQLite storage: plain SQL in small functions that take an executor, so that one transaction
//! can span several of them.
//!
//! One file in WAL mode, pragmas on the connect options, a single writer connection (every write
//! transaction `BEGIN IMMEDIATE`, so writers queue on the pool instead of failing with
//! `SQLITE_BUSY` half-way) and a pool of readers.

pub mod datasets;
pub mod feedback;
pub mod jobs;
pub mod policies;
pub mod tokens;
pub mod traces;

use std::path::Path;
use std::time::Duration;

use anyhow::Context;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{Sqlite, Transaction};

/// The database file's name inside the data directory.
pub const DB_FILE: &str = "hilt.sqlite";

static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations");

/// The two pools over one database file.
#[derive(Clone, Debug)]
pub struct Db {
    /// Exactly one connection: all writes go through it.
    pub writer: SqlitePool,
    /// Read-only connections.
    pub reader: SqlitePool,
}

/// A write transaction (`BEGIN IMMEDIATE` on the writer).
pub type WriteTx = Transaction<'static, Sqlite>;

fn options(path: &Path) -> SqliteConnectOptions {
    SqliteConnectOptions::new()
        .filename(path)
        .journal_mode(SqliteJournalMode::Wal)
        // FULL: a write acknowledged to a client survives a power cut, not only a crash.
        .synchronous(SqliteSynchronous::Full)
        .foreign_keys(true)
        .busy_timeout(Duration::from_secs(10))
        .pragma("temp_store", "memory")
        .pragma("cache_size", "-32000")
        .optimize_on_close(true, None)
}

impl Db {
    /// Opens (creating if needed) the database in `data_dir` and applies the migrations.
    pub async fn open(data_dir: &Path, readers: u32) -> anyhow::Result<Db> {
        std::fs::create_dir_all(data_dir)
            .with_context(|| format!("creating the data directory {}", data_dir.display()))?;
        restrict(data_dir, 0o700);
        let path = data_dir.join(DB_FILE);
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .min_connections(1)
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(options(&path).create_if_missing(true))
            .await
            .with_context(|| format!("opening {}", path.display()))?;
        MIGRATOR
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
        let reader = SqlitePoolOptions::new()
            .max_connections(readers.max(1))
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(options(&path).read_only(true))
            .await
            .with_context(|| format!("opening {} for reading", path.display()))?;
        Ok(Db { writer, reader })
    }

    /// Starts a write transaction. `BEGIN IMMEDIATE` takes the write lock at once, so the
    /// transaction cannot fail later on a lock upgrade.
    pub async fn write(&self) -> sqlx::Result<WriteTx> {
        self.writer.begin_with("BEGIN IMMEDIATE").await
    }

    /// Whether both pools answer.
    pub async fn ping(&self) -> bool {
        let r = sqlx::query("SELECT 1").execute(&self.reader).await;
        let w = sqlx::query("SELECT 1").execute(&self.writer).await;
        r.is_ok() && w.is_ok()
    }

    pub async fn close(&self) {
        self.reader.close().await;
        self.writer.close().await;
    }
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
    fn times_format_as_rfc3339_utc() {
        assert_eq!(rfc3339(0), "1970-01-01T00:00:00.000Z");
        assert_eq!(rfc3339(1_709_251_199_999), "2024-02-29T23:59:59.999Z");
        assert_eq!(rfc3339(951_782_400_000), "2000-02-29T00:00:00.000Z");
    }
}
