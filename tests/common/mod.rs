//! A real server on port 0 with a temporary data directory (and its own PostgreSQL database
//! on the PostgreSQL run, see `pg.rs`), and a small client for it ([`Http`], shared with the
//! tests of the `hilt serve` binary, see `child.rs`).
#![allow(dead_code)]

#[path = "child.rs"]
pub mod child;
// Not every test uses every helper (as `dead_code` above).
#[allow(unused_imports)]
pub use child::http::{valid_trace, Http};
#[allow(unused_imports)]
pub use child::{pg, short_demos, ADMIN};

use hilt::config::Config;
use hilt::http::server::{self, Server};
use hilt::wire::Job;

pub struct TestServer {
    pub server: Server,
    pub dir: tempfile::TempDir,
    client: Http,
}

impl std::ops::Deref for TestServer {
    type Target = Http;
    fn deref(&self) -> &Http {
        &self.client
    }
}

pub async fn start() -> TestServer {
    start_with(|_| {}).await
}

pub async fn start_with(tune: impl FnOnce(&mut Config)) -> TestServer {
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config::for_data_dir(dir.path());
    config.database = pg::location(dir.path());
    config.admin_token = Some(ADMIN.into());
    tune(&mut config);
    let server = server::start(config).await.expect("the server starts");
    TestServer {
        client: Http::new(server.url()),
        server,
        dir,
    }
}

impl TestServer {
    /// The server's database, opened a second time (for tests that look at its rows).
    pub async fn open_db(&self) -> hilt::store::Db {
        pg::open(self.dir.path()).await
    }

    pub async fn stop(self) {
        self.server
            .shutdown()
            .await
            .expect("the server stops cleanly");
    }
}

pub fn is_terminal(j: &Job) -> bool {
    j.status.is_terminal()
}
