//! The PostgreSQL run of the suite. With `HILT_TEST_POSTGRES` set to a server's URL (`.ci/run`
//! sets it for its second run), every test's data directory gets a fresh database of its own
//! on that server, so the same tests exercise the PostgreSQL backend; unset, they run on
//! SQLite in the data directory.
#![allow(dead_code)]

use std::path::Path;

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

/// The URL of `dir`'s database on the PostgreSQL run (created on first use).
pub fn database_url(dir: &Path) -> Option<String> {
    let server = server()?;
    let name = format!(
        "{PREFIX}{}_{:016x}",
        std::process::id(),
        fnv1a(dir.to_string_lossy().as_bytes())
    );
    let (admin, db) = (server.clone(), name.clone());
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
            if let Err(e) = sqlx::query(&format!("CREATE DATABASE {db}"))
                .execute(&mut c)
                .await
            {
                // 42P04: it exists (this directory's database was made before).
                let exists = e
                    .as_database_error()
                    .and_then(|d| d.code())
                    .is_some_and(|c| c == "42P04");
                assert!(exists, "creating the test database {db}: {e}");
            }
        })
    })
    .join()
    .expect("the test database is made");
    Some(with_database(&server, &name))
}

/// `url` naming database `name` instead of its own.
fn with_database(url: &str, name: &str) -> String {
    let start = url.find("://").map(|i| i + 3).unwrap_or(0);
    let (head, rest) = url.split_at(start);
    let (authority, tail) = rest.split_at(rest.find('/').unwrap_or(rest.len()));
    let query = tail.find('?').map(|i| &tail[i..]).unwrap_or("");
    format!("{head}{authority}/{name}{query}")
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3)
    })
}
