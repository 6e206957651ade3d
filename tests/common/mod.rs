//! A real server on port 0 with a temporary data directory (and its own PostgreSQL database
//! on the PostgreSQL run, see `pg.rs`), and a small client for it.
#![allow(dead_code)]

use std::time::{Duration, Instant};

#[path = "child.rs"]
pub mod child;
pub use child::pg;

use hilt::config::Config;
use hilt::envs::bubblesort;
use hilt::http::server::{self, Server};
use hilt::wire::{CreateDataset, Dataset, Job};
use reqwest::{Method, StatusCode};
use serde::de::DeserializeOwned;
use serde_json::Value;

pub const ADMIN: &str = "test-admin-token";

pub struct TestServer {
    pub server: Server,
    pub url: String,
    pub http: reqwest::Client,
    pub dir: tempfile::TempDir,
}

/// A response read whole.
#[derive(Debug)]
pub struct Answer {
    pub status: StatusCode,
    pub content_type: String,
    pub headers: reqwest::header::HeaderMap,
    pub body: Vec<u8>,
}

impl Answer {
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&self.body)))
    }
    /// The body as a wire type.
    pub fn parse<T: DeserializeOwned>(&self) -> T {
        serde_json::from_slice(&self.body).unwrap_or_else(|e| {
            panic!(
                "not the expected body ({e}): {}",
                String::from_utf8_lossy(&self.body)
            )
        })
    }
    /// Asserts a problem+json answer with this status and returns it.
    pub fn problem(&self, status: u16) -> Value {
        assert_eq!(
            self.status.as_u16(),
            status,
            "{}",
            String::from_utf8_lossy(&self.body)
        );
        assert_eq!(self.content_type, "application/problem+json");
        let p = self.json();
        assert_eq!(p["status"], status);
        assert!(p["type"].as_str().unwrap().starts_with("urn:hilt:problem:"));
        assert!(p["detail"].as_str().is_some_and(|d| !d.is_empty()));
        p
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
        url: server.url(),
        server,
        http: reqwest::Client::new(),
        dir,
    }
}

impl TestServer {
    /// The server's database, opened a second time (for tests that look at its rows).
    pub async fn open_db(&self) -> hilt::store::Db {
        hilt::store::Db::connect(&pg::location(self.dir.path()), 1)
            .await
            .unwrap()
    }

    pub async fn send(
        &self,
        method: Method,
        path: &str,
        token: Option<&str>,
        content_type: Option<&str>,
        body: Vec<u8>,
    ) -> Answer {
        let mut req = self.http.request(method, format!("{}{path}", self.url));
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        if let Some(ct) = content_type {
            req = req.header("content-type", ct);
        }
        let res = req
            .body(body)
            .send()
            .await
            .expect("the request is answered");
        let status = res.status();
        let headers = res.headers().clone();
        let content_type = headers
            .get("content-type")
            .map(|v| v.to_str().unwrap().to_string())
            .unwrap_or_default();
        let body = res.bytes().await.unwrap().to_vec();
        Answer {
            status,
            content_type,
            headers,
            body,
        }
    }

    pub async fn get(&self, path: &str) -> Answer {
        self.send(Method::GET, path, Some(ADMIN), None, Vec::new())
            .await
    }

    /// A typed client of this server (the admin token).
    pub fn client(&self) -> hilt::wire::Client {
        hilt::wire::Client::with_http(self.http.clone(), &self.url, ADMIN).unwrap()
    }

    pub async fn post<B: serde::Serialize + ?Sized>(&self, path: &str, body: &B) -> Answer {
        self.send(
            Method::POST,
            path,
            Some(ADMIN),
            Some("application/json"),
            serde_json::to_vec(body).unwrap(),
        )
        .await
    }

    pub async fn delete(&self, path: &str) -> Answer {
        self.send(Method::DELETE, path, Some(ADMIN), None, Vec::new())
            .await
    }

    /// A BubbleSort dataset; returns its id.
    pub async fn bubblesort_dataset(&self) -> i64 {
        let a = self
            .post(
                "/v1/datasets",
                &CreateDataset::preset("bubblesort", "bubblesort"),
            )
            .await;
        assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
        a.parse::<Dataset>().id
    }

    /// Uploads traces as NDJSON; returns the answer.
    pub async fn upload_ndjson(&self, dataset: i64, traces: &[hilt::domain::Trace]) -> Answer {
        let schema = bubblesort::schema();
        let mut body = Vec::new();
        for t in traces {
            serde_json::to_writer(&mut body, &t.to_spec(&schema)).unwrap();
            body.push(b'\n');
        }
        self.send(
            Method::POST,
            &format!("/v1/datasets/{dataset}/traces"),
            Some(ADMIN),
            Some("application/x-ndjson"),
            body,
        )
        .await
    }

    /// Polls a job until `done(job)` holds, for at most `limit`.
    pub async fn wait_job(&self, id: i64, limit: Duration, done: impl Fn(&Job) -> bool) -> Job {
        let start = Instant::now();
        loop {
            let j: Job = self.get(&format!("/v1/jobs/{id}")).await.parse();
            if done(&j) {
                return j;
            }
            assert!(
                start.elapsed() < limit,
                "job {id} did not get there in time: {j:?}"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    pub async fn stop(self) {
        self.server
            .shutdown()
            .await
            .expect("the server stops cleanly");
    }
}

/// Short BubbleSort demos (arrays of 2 and 3 values), as the learning tests make them.
pub fn short_demos(count: usize, seed: u64) -> Vec<hilt::domain::Trace> {
    use rand::Rng;
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(seed);
    (0..count)
        .map(|_| {
            let n = rng.random_range(2..=3);
            let values = (0..n).map(|_| rng.random_range(0..10u8)).collect();
            bubblesort::demonstrate(bubblesort::Env::new(values)).without_annotation()
        })
        .collect()
}

pub fn is_terminal(j: &Job) -> bool {
    j.status.is_terminal()
}
