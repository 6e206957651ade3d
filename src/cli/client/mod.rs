//! The HTTP client subcommands (`hilt upload`, `train`, `jobs`, `policies`, `rollout`): the
//! same API a program would call, against `--server`, with the token from `HILT_TOKEN` or the
//! server's data directory.

pub mod commands;
pub mod rollout;
mod watch;

use std::fmt;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use reqwest::{Method, StatusCode};
use serde_json::Value;

pub use commands::{JobsCommand, PoliciesArgs, TrainArgs, UploadArgs};
pub use rollout::RolloutArgs;

/// Where the server is and how to authenticate; every client subcommand takes these.
#[derive(Args, Debug, Clone)]
pub struct Connection {
    /// The server's base URL.
    #[arg(
        long,
        env = "HILT_SERVER",
        default_value = "http://127.0.0.1:8080",
        global = true
    )]
    pub server: String,
    /// The server's data directory: its `admin-token` file is read when `HILT_TOKEN` is unset.
    #[arg(
        long,
        env = "HILT_DATA_DIR",
        default_value = "./hilt-data",
        global = true
    )]
    pub data_dir: PathBuf,
}

impl Connection {
    /// The bearer token: `HILT_TOKEN`, else the admin token `hilt serve` wrote.
    fn token(&self) -> anyhow::Result<String> {
        if let Some(t) = std::env::var("HILT_TOKEN").ok().filter(|t| !t.is_empty()) {
            return Ok(t);
        }
        let path = self.data_dir.join("admin-token");
        let t = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "no token: set HILT_TOKEN, or point --data-dir at the server's data directory \
                 (reading {} failed)",
                path.display()
            )
        })?;
        Ok(t.trim().to_string())
    }

    pub fn client(&self) -> anyhow::Result<Client> {
        Ok(Client {
            base: self.server.trim_end_matches('/').to_string(),
            token: self.token()?,
            http: reqwest::Client::new(),
        })
    }
}

/// A problem+json answer, shown as its title, detail and pointer.
#[derive(Debug)]
pub struct Problem {
    pub status: StatusCode,
    pub body: Value,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let title = self.body["title"]
            .as_str()
            .or(self.status.canonical_reason())
            .unwrap_or("error");
        write!(f, "{} {title}", self.status.as_u16())?;
        if let Some(d) = self.body["detail"].as_str() {
            write!(f, ": {d}")?;
        }
        if let Some(p) = self.body["pointer"].as_str() {
            write!(f, " (at {})", if p.is_empty() { "the body" } else { p })?;
        }
        if let Some(line) = self.body["line"].as_u64() {
            write!(f, " (line {line})")?;
        }
        Ok(())
    }
}

impl std::error::Error for Problem {}

pub struct Client {
    base: String,
    token: String,
    http: reqwest::Client,
}

impl Client {
    pub fn request(&self, method: Method, path: &str) -> reqwest::RequestBuilder {
        self.http
            .request(method, format!("{}{path}", self.base))
            .bearer_auth(&self.token)
    }

    /// Sends and reads a JSON answer; an error status becomes a [`Problem`].
    pub async fn send(&self, req: reqwest::RequestBuilder) -> anyhow::Result<Value> {
        let res = req
            .send()
            .await
            .with_context(|| format!("cannot reach the server at {}", self.base))?;
        let res = Self::check(res).await?;
        if res.status() == StatusCode::NO_CONTENT {
            return Ok(Value::Null);
        }
        res.json().await.context("reading the server's answer")
    }

    /// Passes a success through; turns an error status into a [`Problem`].
    pub async fn check(res: reqwest::Response) -> anyhow::Result<reqwest::Response> {
        let status = res.status();
        if status.is_success() {
            return Ok(res);
        }
        let text = res.text().await.unwrap_or_default();
        let body = serde_json::from_str(&text).unwrap_or_else(
            |_| serde_json::json!({"detail": text.chars().take(500).collect::<String>()}),
        );
        Err(Problem { status, body }.into())
    }

    pub async fn get(&self, path: &str) -> anyhow::Result<Value> {
        self.send(self.request(Method::GET, path)).await
    }

    pub async fn post(&self, path: &str, body: &Value) -> anyhow::Result<Value> {
        self.send(self.request(Method::POST, path).json(body)).await
    }

    /// Every item of a paginated listing, following `next_cursor`.
    pub async fn list_all(&self, path: &str) -> anyhow::Result<Vec<Value>> {
        let sep = if path.contains('?') { '&' } else { '?' };
        let mut items = Vec::new();
        let mut cursor: Option<String> = None;
        loop {
            let url = match &cursor {
                Some(c) => format!("{path}{sep}limit=500&cursor={c}"),
                None => format!("{path}{sep}limit=500"),
            };
            let page = self.get(&url).await?;
            if let Some(a) = page["items"].as_array() {
                items.extend(a.iter().cloned());
            }
            match page["next_cursor"].as_str() {
                Some(c) => cursor = Some(c.to_string()),
                None => return Ok(items),
            }
        }
    }
}

/// Ends the process on a client command's error: the message alone on stderr (no backtrace:
/// a refused request is the user's to fix, not a crash) and exit status 1.
pub fn exit_on_error(result: anyhow::Result<()>) -> anyhow::Result<()> {
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
    Ok(())
}

/// Runs a client command on a small runtime of its own.
pub fn block_on<F: std::future::Future<Output = anyhow::Result<()>>>(f: F) -> anyhow::Result<()> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?
        .block_on(f)
}
