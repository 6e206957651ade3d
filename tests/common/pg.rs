//! The PostgreSQL run of the suite. With `HILT_TEST_POSTGRES` set to a server's URL (`.ci/run`
//! sets it for its second run), every test's data directory gets a fresh database of its own
//! on that server, so the same tests exercise the PostgreSQL backend; unset, they run on
//! SQLite in the data directory.
#![allow(dead_code)]

use std::path::Path;
use std::sync::Mutex;

use hilt::store::Location;

/// Databases this suite makes start with this; `.ci/run` drops them after the run.
pub const PREFIX: &str = "hilt_t_";

/// The PostgreSQL server of this run, if it is the PostgreSQL run.
pub fn server() -> Option<String> {
    std::env::var("HILT_TEST_POSTGRES")
        .ok()
        .filter(|s| !s.is_empty())
}

/// The database for the data directory `dir`: on the PostgreSQL run, a database of the
/// server, created on first use (the same directory always maps to the same database, so a
/// test that restarts a server on its directory finds its data); otherwise the SQLite file.
pub fn location(dir: &Path) -> Location {
    match database_url(dir) {
        Some(url) => Location::Postgres(url),
        None => Location::DataDir(dir.to_path_buf()),
    }
}

/// The database of the data directory `dir` (a server's), opened a second time: for tests
/// that look at its rows or change them as another server of it would.
pub async fn open(dir: &Path) -> hilt::store::Db {
    hilt::store::Db::connect(&location(dir), 1).await.unwrap()
}

/// The URL of `dir`'s database on the PostgreSQL run (created on first use).
pub fn database_url(dir: &Path) -> Option<String> {
    let server = server()?;
    let name = format!(
        "{PREFIX}{}_{:016x}",
        std::process::id(),
        fnv1a(dir.to_string_lossy().as_bytes())
    );
    let mut url = reqwest::Url::parse(&server).expect("HILT_TEST_POSTGRES is a URL");
    url.set_path(&format!("/{name}"));
    // Made once per directory: a test that restarts its server reuses it.
    static MADE: Mutex<Vec<String>> = Mutex::new(Vec::new());
    let mut made = MADE.lock().unwrap();
    if !made.contains(&name) {
        create_database(&server, &name);
        made.push(name);
    }
    Some(url.into())
}

fn create_database(server: &str, name: &str) {
    let (admin, db) = (server.to_string(), name.to_string());
    // On a thread of its own: the caller may be inside an async runtime, or not.
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            use sqlx::Connection;
            let mut c = sqlx::PgConnection::connect(&admin)
                .await
                .unwrap_or_else(|e| panic!("connecting to HILT_TEST_POSTGRES: {e}"));
            sqlx::query(&format!("CREATE DATABASE {db}"))
                .execute(&mut c)
                .await
                .unwrap_or_else(|e| panic!("creating the test database {db}: {e}"));
        })
    })
    .join()
    .expect("the test database is made");
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3)
    })
}
