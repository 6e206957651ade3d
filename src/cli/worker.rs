//! `hilt worker`: a process that only trains. It claims jobs from the queue of the database
//! (the SQLite file in the data directory, or PostgreSQL with `--database-url`: then on any
//! machine), the one a `hilt serve` (perhaps started with `--workers 0`) fills,
//! under the same leases, heartbeats, fencing and checkpoints as the server's own workers:
//! several processes share one queue and each job runs once. It runs under the memory limit
//! `--worker-memory-mb` (a job past it aborts this process, not a server); `hilt serve
//! --workers N` starts and supervises N of them (`jobs::supervisor`).

use anyhow::Context;
use tokio::sync::watch;

use super::serve::{init_tracing, shutdown_signal};
use crate::config::{Config, WorkerArgs};
use crate::jobs::Jobs;
use crate::store::Db;

/// Read connections: a worker reads its job's dataset and little else.
const READERS: u32 = 2;

pub fn run(args: WorkerArgs) -> anyhow::Result<()> {
    init_tracing();
    let config = std::sync::Arc::new(Config::for_jobs(args.store, args.jobs)?);
    anyhow::ensure!(config.workers >= 1, "--workers must be at least 1");
    // Before any thread starts: every allocation of this process counts against it.
    if let Some(bytes) = config.worker_memory {
        crate::jobs::limit_memory(bytes).context("applying --worker-memory-mb")?;
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    rt.block_on(async move {
        let stop_signal = shutdown_signal();
        let db = Db::connect(&config.database, READERS).await?;
        let jobs = Jobs::new(db.clone(), config.clone());
        let (stop, stop_rx) = watch::channel(false);
        let handles = jobs.spawn_workers(stop_rx);
        println!(
            "hilt worker: {} training workers on {}",
            config.workers,
            db.describe()
        );
        stop_signal.await;
        // As in `serve`: running jobs checkpoint at their next batch and go back to the
        // queue with their lease released, so another process resumes them at once.
        tracing::info!("shutting down: checkpointing running jobs");
        let _ = stop.send(true);
        for h in handles {
            let _ = h.await;
        }
        db.close().await;
        Ok(())
    })
}
