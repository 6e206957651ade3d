//! `hilt serve`: the HTTP service with its training workers: supervised `hilt worker` child
//! processes (each under a memory limit), or tasks of this process with `--in-process-workers`.

use anyhow::Context;

use crate::config::{Config, ServeArgs};
use crate::http::auth::Bootstrap;
use crate::http::server;

/// Logs go to stderr: `RUST_LOG` filters them (default `info`), `HILT_LOG_FORMAT=json` makes
/// them JSON lines.
pub fn init_tracing() {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    use std::io::IsTerminal;
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        // Colour codes only for a person watching, not in a file or a collector's pipe.
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr);
    let json = std::env::var("HILT_LOG_FORMAT").is_ok_and(|v| v == "json");
    let _ = if json {
        builder.json().try_init()
    } else {
        builder.try_init()
    };
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    init_tracing();
    let config = Config::from_args(args)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    rt.block_on(async move {
        let stop = shutdown_signal();
        let server = server::start(config).await?;
        match &server.bootstrap {
            Bootstrap::Generated { token, path } => {
                println!(
                    "admin token (shown once; also saved to {}): {token}",
                    path.display()
                );
            }
            Bootstrap::FromEnv => println!("admin token: the one in HILT_ADMIN_TOKEN"),
            Bootstrap::Revoked => {
                println!("admin token: HILT_ADMIN_TOKEN was revoked and stays revoked")
            }
            Bootstrap::Existing => {}
        }
        println!("hilt listening on {}", server.url());
        stop.await;
        tracing::info!("shutting down: stopping jobs and draining requests");
        server.shutdown().await
    })
}

/// Waits for one signal of a registered handler (forever when it could not be registered).
#[cfg(unix)]
async fn recv(signal: Option<tokio::signal::unix::Signal>) {
    match signal {
        Some(mut s) => {
            s.recv().await;
        }
        None => std::future::pending::<()>().await,
    }
}

/// Resolves on SIGINT or SIGTERM. The handlers are registered when this is called, not when
/// the future is first polled: call it before the server starts answering, so that a signal
/// arriving at once (a supervisor stopping a server it has just started) shuts it down
/// cleanly instead of killing it with the signal's default action. Must be called inside the
/// runtime.
pub(crate) fn shutdown_signal() -> impl std::future::Future<Output = ()> {
    #[cfg(unix)]
    let handlers = {
        use tokio::signal::unix::{signal, SignalKind};
        (
            signal(SignalKind::interrupt()).ok(),
            signal(SignalKind::terminate()).ok(),
        )
    };
    async move {
        #[cfg(unix)]
        {
            let (int, term) = handlers;
            tokio::select! {
                _ = recv(int) => {}
                _ = recv(term) => {}
            }
        }
        #[cfg(not(unix))]
        {
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}
