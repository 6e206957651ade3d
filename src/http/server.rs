//! Starting and stopping the whole service: database, tokens, workers, sweeper, listener.

use std::net::SocketAddr;
use std::sync::Arc;

use anyhow::Context;
use tokio::sync::watch;
use tokio::task::JoinHandle;

use super::auth::{bootstrap, Bootstrap};
use super::{router, AppState};
use crate::config::Config;
use crate::jobs::Jobs;
use crate::serving::StateKey;
use crate::store::Db;

/// A running service.
pub struct Server {
    /// The address it listens on (the real port when the config said 0).
    pub addr: SocketAddr,
    pub state: AppState,
    /// What happened to the bootstrap admin token.
    pub bootstrap: Bootstrap,
    shutdown: watch::Sender<bool>,
    http: JoinHandle<std::io::Result<()>>,
    workers: Vec<JoinHandle<()>>,
}

/// Read connections in the pool.
const READERS: u32 = 4;

/// Opens the store, makes sure an admin token exists, starts the workers and the listener.
pub async fn start(config: Config) -> anyhow::Result<Server> {
    let config = Arc::new(config);
    // On PostgreSQL too: the admin token file and the session key live there.
    crate::store::create_data_dir(&config.data_dir)?;
    let db = Db::connect(&config.database, READERS).await?;
    let bootstrap = bootstrap(&db, &config.data_dir, config.admin_token.as_deref()).await?;
    let key = StateKey::load_or_create(&config.data_dir)?;
    let db_name = db.describe();
    let jobs = Jobs::new(db.clone(), config.clone());
    let state = AppState::new(config.clone(), db, jobs.clone(), key);
    let (shutdown, shutdown_rx) = watch::channel(false);
    let workers = jobs.spawn_workers(shutdown_rx.clone());

    // Close idle sessions.
    {
        let state = state.clone();
        let mut stop = shutdown_rx.clone();
        let every = (config.session_idle / 4).clamp(
            std::time::Duration::from_millis(100),
            std::time::Duration::from_secs(30),
        );
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            loop {
                tokio::select! {
                    _ = tick.tick() => {
                        let n = state.sessions.expire();
                        if n > 0 {
                            state.telemetry.sessions_expired.inc_by(n as u64);
                            tracing::debug!(count = n, "idle sessions closed");
                        }
                    }
                    _ = stop.changed() => break,
                }
            }
        });
    }

    let listener = tokio::net::TcpListener::bind(config.addr)
        .await
        .with_context(|| format!("listening on {}", config.addr))?;
    let addr = listener.local_addr()?;
    let app = router(state.clone());
    let mut stop = shutdown_rx;
    let http = tokio::spawn(async move {
        axum::serve(listener, app)
            .with_graceful_shutdown(async move {
                let _ = stop.wait_for(|v| *v).await;
            })
            .await
    });
    tracing::info!(%addr, workers = config.workers, database = %db_name, "hilt is serving");
    Ok(Server {
        addr,
        state,
        bootstrap,
        shutdown,
        http,
        workers,
    })
}

impl Server {
    /// The base URL, e.g. `http://127.0.0.1:41234`.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Graceful shutdown: stops accepting connections and claiming jobs, stops running jobs
    /// cooperatively at their next batch (they go back to the queue, lease released, and
    /// resume from their last checkpoint), lets in-flight requests finish for at most
    /// `shutdown_timeout` (then closes what is left, e.g. SSE streams), and closes the database.
    pub async fn shutdown(self) -> anyhow::Result<()> {
        let _ = self.shutdown.send(true);
        for w in self.workers {
            let _ = w.await;
        }
        let limit = self.state.config.shutdown_timeout;
        let mut http = self.http;
        match tokio::time::timeout(limit, &mut http).await {
            Ok(joined) => joined??,
            Err(_) => {
                tracing::warn!(
                    timeout_secs = limit.as_secs(),
                    "requests still open at the shutdown timeout were closed"
                );
                http.abort();
            }
        }
        self.state.db.close().await;
        Ok(())
    }
}
