//! `hilt serve` as a child process on a data directory, and a small client for it (shared by
//! the crash and load tests through `#[path]`).
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[path = "http.rs"]
pub mod http;
#[path = "pg.rs"]
pub mod pg;

use hilt::envs::bubblesort;
use hilt::learn::TrainConfig;
use hilt::wire::{CreateDataset, CreateJob, Dataset, Job, Page, Policy, Uploaded};
use reqwest::StatusCode;
use serde_json::Value;

pub const ADMIN: &str = "crash-test-admin-token-of-at-least-32-chars";
/// Short leases and backoffs so a restarted server picks a dead worker's job up quickly.
const LEASE_SECS: &str = "2";
const BACKOFF_MS: &str = "200";

/// A `hilt serve` child process.
pub struct Hilt {
    pub child: Child,
    pub api: Api,
    /// Everything it wrote (its log on stderr, and stdout), line by line.
    pub log: Arc<Mutex<Vec<String>>>,
}

/// A client of one server.
#[derive(Clone)]
pub struct Api {
    pub url: String,
    pub http: reqwest::Client,
}

impl std::ops::Deref for Hilt {
    type Target = Api;
    fn deref(&self) -> &Api {
        &self.api
    }
}

impl Hilt {
    pub fn start(dir: &Path, workers: usize, env: &[(&str, &str)]) -> Hilt {
        Hilt::start_with(dir, workers, &[], env)
    }

    /// Starts `hilt serve` with extra flags.
    pub fn start_with(dir: &Path, workers: usize, args: &[&str], env: &[(&str, &str)]) -> Hilt {
        let mut cmd = hilt_command("serve", dir, workers);
        cmd.args(["--addr", "127.0.0.1:0", "--shutdown-timeout-secs", "5"])
            .env("HILT_ADMIN_TOKEN", ADMIN)
            .args(args);
        for (k, v) in env {
            cmd.env(k, v);
        }
        let (child, log, url) = spawn_until(cmd, "hilt listening on ");
        Hilt {
            child,
            api: Api {
                url,
                http: reqwest::Client::new(),
            },
            log,
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// SIGKILL: no shutdown code runs.
    pub fn kill(mut self) {
        self.child.kill().expect("SIGKILL is delivered");
        self.child.wait().unwrap();
    }

    /// SIGTERM, then waits for the process to exit; returns its exit status and how long it took.
    pub fn terminate(mut self) -> (std::process::ExitStatus, Duration) {
        let start = Instant::now();
        let sent = Command::new("kill")
            .args(["-TERM", &self.pid().to_string()])
            .status()
            .unwrap();
        assert!(sent.success());
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return (status, start.elapsed());
            }
            assert!(
                start.elapsed() < Duration::from_secs(30),
                "hilt did not exit within 30 s of SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Resident memory of the server process, in bytes (from /proc).
    pub fn rss_bytes(&self) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.pid())).unwrap();
        let kb: u64 = status
            .lines()
            .find_map(|l| l.strip_prefix("VmRSS:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .expect("VmRSS in /proc/<pid>/status");
        kb * 1024
    }

    /// SIGTERM, waits for the exit, and returns the exit status and the whole log.
    pub fn terminate_keep_log(self) -> (std::process::ExitStatus, Vec<String>) {
        let log = self.log.clone();
        let (status, _) = self.terminate();
        // Let the reader thread take the last lines.
        std::thread::sleep(Duration::from_millis(200));
        let lines = log.lock().unwrap().clone();
        (status, lines)
    }

    pub fn logged(&self, needle: &str) -> usize {
        count_lines(&self.log, needle)
    }
}

impl Api {
    pub async fn call(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<Value>,
    ) -> (StatusCode, Value) {
        let mut req = self
            .http
            .request(method, format!("{}{path}", self.url))
            .bearer_auth(ADMIN);
        if let Some(b) = body {
            req = req.json(&b);
        }
        let res = req.send().await.expect("the request is answered");
        let status = res.status();
        let bytes = res.bytes().await.unwrap();
        let value = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
        (status, value)
    }

    pub async fn get(&self, path: &str) -> Value {
        let (status, v) = self.call(reqwest::Method::GET, path, None).await;
        assert_eq!(status, 200, "GET {path}: {v}");
        v
    }

    pub async fn post(&self, path: &str, body: impl serde::Serialize) -> (StatusCode, Value) {
        let body = serde_json::to_value(body).expect("a request body serialises");
        self.call(reqwest::Method::POST, path, Some(body)).await
    }

    /// A typed client of this server (the admin token).
    pub fn client(&self) -> hilt::wire::Client {
        hilt::wire::Client::with_http(self.http.clone(), &self.url, ADMIN).unwrap()
    }

    pub async fn dataset(&self) -> i64 {
        let (status, v) = self
            .post("/v1/datasets", CreateDataset::preset("crash", "bubblesort"))
            .await;
        assert_eq!(status, 201, "{v}");
        serde_json::from_value::<Dataset>(v).unwrap().id
    }

    /// Uploads NDJSON text; `Ok(trace ids)` on 201, `Err` when the connection broke.
    pub async fn upload(&self, dataset: i64, body: String) -> Result<Vec<i64>, String> {
        let res = self
            .http
            .post(format!("{}/v1/datasets/{dataset}/traces", self.url))
            .bearer_auth(ADMIN)
            .header("content-type", "application/x-ndjson")
            .body(body)
            .send()
            .await
            .map_err(|e| e.to_string())?;
        let status = res.status();
        let bytes = res.bytes().await.map_err(|e| e.to_string())?;
        assert_eq!(status, 201, "{}", String::from_utf8_lossy(&bytes));
        let uploaded: Uploaded = serde_json::from_slice(&bytes).unwrap();
        Ok(uploaded.trace_ids)
    }

    /// Queues an HVIL job on the BubbleSort preset; returns its id.
    pub async fn job(&self, dataset: i64, config: TrainConfig) -> i64 {
        let (status, v) = self
            .post(
                "/v1/jobs",
                CreateJob {
                    preset: Some("bubblesort".into()),
                    config: Some(config),
                    ..CreateJob::new(dataset, "hvil")
                },
            )
            .await;
        assert_eq!(status, 202, "{v}");
        serde_json::from_value::<Job>(v).unwrap().id
    }

    /// The job, with its attempts.
    pub async fn get_job(&self, id: i64) -> Job {
        serde_json::from_value(self.get(&format!("/v1/jobs/{id}")).await).unwrap()
    }

    /// Polls a job until `done` holds; panics after `limit` or if it ends first (unless
    /// `done` accepts that).
    pub async fn wait_job(&self, id: i64, limit: Duration, done: impl Fn(&Job) -> bool) -> Job {
        let start = Instant::now();
        loop {
            let j = self.get_job(id).await;
            if done(&j) {
                return j;
            }
            assert!(
                !j.status.is_terminal(),
                "job {id} ended before the awaited point: {j:?}"
            );
            assert!(
                start.elapsed() < limit,
                "job {id} did not get there in time: {j:?}"
            );
            tokio::time::sleep(Duration::from_millis(25)).await;
        }
    }

    pub async fn wait_ended(&self, id: i64, limit: Duration) -> Job {
        let start = Instant::now();
        loop {
            let j = self.get_job(id).await;
            if j.status.is_terminal() {
                return j;
            }
            assert!(
                start.elapsed() < limit,
                "job {id} did not end in time: {j:?}"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    pub async fn weights(&self, policy: i64) -> Vec<u8> {
        let res = self
            .http
            .get(format!("{}/v1/policies/{policy}/weights", self.url))
            .bearer_auth(ADMIN)
            .send()
            .await
            .unwrap();
        assert_eq!(res.status(), 200);
        res.bytes().await.unwrap().to_vec()
    }

    pub async fn policies_of(&self, dataset: i64) -> Vec<Policy> {
        let page: Page<Policy> = serde_json::from_value(
            self.get(&format!("/v1/datasets/{dataset}/policies?limit=500"))
                .await,
        )
        .unwrap();
        page.items
    }
}

/// `hilt <subcommand>` (`serve` or `worker`) on `dir` with `workers` training workers, short
/// leases and backoffs, and its output piped.
fn hilt_command(subcommand: &str, dir: &Path, workers: usize) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_hilt"));
    cmd.arg(subcommand).arg("--data-dir").arg(dir);
    if let Some(url) = pg::database_url(dir) {
        cmd.arg("--database-url").arg(url);
    }
    cmd.args(["--workers", &workers.to_string()])
        .args(["--lease-secs", LEASE_SECS, "--retry-backoff-ms", BACKOFF_MS])
        .env("RAYON_NUM_THREADS", "1")
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    cmd
}

/// Spawns `cmd` with its stderr and stdout collected line by line, and waits (at most a minute) for the
/// stdout line that starts with `ready`; returns the rest of that line.
fn spawn_until(mut cmd: Command, ready: &'static str) -> (Child, Arc<Mutex<Vec<String>>>, String) {
    let mut child = cmd.spawn().expect("the hilt binary starts");
    let log = Arc::new(Mutex::new(Vec::new()));
    {
        let stderr = child.stderr.take().unwrap();
        let log = log.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                log.lock().unwrap().push(line);
            }
        });
    }
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    {
        let log = log.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                log.lock().unwrap().push(line.clone());
                if let Some(rest) = line.strip_prefix(ready) {
                    let _ = tx.send(rest.trim().to_string());
                }
            }
        });
    }
    let rest = rx
        .recv_timeout(Duration::from_secs(60))
        .unwrap_or_else(|_| panic!("hilt did not start: {:?}", log.lock().unwrap()));
    (child, log, rest)
}

fn count_lines(log: &Mutex<Vec<String>>, needle: &str) -> usize {
    log.lock()
        .unwrap()
        .iter()
        .filter(|l| l.contains(needle))
        .count()
}

/// `hilt serve` as a child process on a temporary data directory of its own, with a client
/// whose answers are read whole: the server of the hardening tests.
pub struct Binary {
    pub hilt: Hilt,
    pub dir: tempfile::TempDir,
    client: http::Http,
}

impl Binary {
    /// Starts `hilt serve --workers <workers>` with extra flags and environment.
    pub fn start(workers: usize, args: &[&str], env: &[(&str, &str)]) -> Binary {
        let dir = tempfile::tempdir().unwrap();
        let hilt = Hilt::start_with(dir.path(), workers, args, env);
        let client = http::Http::new(hilt.url.clone());
        Binary { hilt, dir, client }
    }

    /// The server's database, opened a second time (as another server of it would).
    pub async fn open_db(&self) -> hilt::store::Db {
        pg::open(self.dir.path()).await
    }

    /// SIGTERM: asserts that the server shuts down cleanly.
    pub fn stop(self) {
        let (status, took) = self.hilt.terminate();
        assert!(status.success(), "hilt exited with {status} after {took:?}");
    }
}

impl std::ops::Deref for Binary {
    type Target = http::Http;
    fn deref(&self) -> &http::Http {
        &self.client
    }
}

/// A `hilt worker` child process: trains jobs from the queue of a data directory.
pub struct Worker {
    pub child: Child,
    pub log: Arc<Mutex<Vec<String>>>,
}

impl Worker {
    /// Starts `hilt worker` on `dir` with the same short leases and backoffs as [`Hilt`].
    pub fn start(dir: &Path, workers: usize) -> Worker {
        Worker::start_with(dir, workers, &[])
    }

    /// Starts `hilt worker` with extra flags.
    pub fn start_with(dir: &Path, workers: usize, args: &[&str]) -> Worker {
        let mut cmd = hilt_command("worker", dir, workers);
        cmd.args(args);
        let (child, log, _) = spawn_until(cmd, "hilt worker: ");
        Worker { child, log }
    }

    /// Log lines that contain `needle`.
    pub fn logged(&self, needle: &str) -> usize {
        count_lines(&self.log, needle)
    }

    /// SIGKILL: no shutdown code runs.
    pub fn kill(mut self) {
        self.child.kill().expect("SIGKILL is delivered");
        self.child.wait().unwrap();
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Hilt {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// An acknowledged upload: the trace ids the server answered and the NDJSON lines sent.
pub type Acked = (Vec<i64>, Vec<String>);

/// NDJSON lines, exactly as `hilt gen` and the download write them.
pub fn ndjson_lines(traces: &[hilt::domain::Trace]) -> Vec<String> {
    let schema = bubblesort::schema();
    traces
        .iter()
        .map(|t| serde_json::to_string(&t.to_spec(&schema)).unwrap())
        .collect()
}

/// Short BubbleSort demos (arrays of 2 and 3 values).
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
