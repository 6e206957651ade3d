//! The HTTP client subcommands (`hilt upload`, `train`, `jobs`, `policies`, `rollout`): the
//! same API a program would call, against `--server`, with the token from `HILT_TOKEN` or the
//! server's data directory. They call it through the typed client [`crate::wire::Client`].

pub mod commands;
pub mod rollout;
mod watch;

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

pub use crate::wire::Client;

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
        Client::new(&self.server, &self.token()?)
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
