//! Training jobs: the worker pool over the database's queue (supervised child processes, see
//! [`supervisor`], or tasks of this process), and the live view of running jobs that the SSE
//! stream and cancel use.
//!
//! Training itself runs on a blocking thread (`spawn_blocking`), never on the async runtime.

mod supervisor;
mod worker;

pub use supervisor::limit_memory;

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{watch, Notify};

use crate::config::Config;
use crate::learn::Progress;
use crate::store::{Backend, Db};
use crate::telemetry::JobMetrics;

/// What a running job shares with the outside: its latest progress, the reports still to be
/// saved to its curve, and the flags that stop it.
#[derive(Debug, Default)]
pub struct RunState {
    pub latest: Mutex<Option<Progress>>,
    pub history: Mutex<History>,
    /// Cancel was asked for: the trainer stops at its next report.
    pub cancel: AtomicBool,
    /// The lease was lost (another attempt owns the job): stop and write nothing.
    pub lost: AtomicBool,
    /// The server is shutting down: checkpoint, then stop (the job goes back to the queue).
    pub suspend: AtomicBool,
}

impl RunState {
    pub fn should_stop(&self) -> bool {
        self.cancel.load(Ordering::Relaxed) || self.lost.load(Ordering::Relaxed)
    }

    /// Takes a progress report from the trainer.
    pub fn record(&self, progress: &Progress) {
        *self.latest.lock().unwrap() = Some(progress.clone());
        self.history.lock().unwrap().push(progress);
    }
}

/// Which progress reports of an attempt go into the job's stored curve: the first report in
/// each of [`History::CAPACITY`] equal slices of the run's steps (a curve needs no more points
/// than it has pixels, and a long job reports tens of thousands), plus every report that
/// brings a new validation figure, so no validation point is thinned away.
#[derive(Debug, Clone, Default)]
pub struct History {
    unsaved: Vec<Progress>,
    last_slice: Option<usize>,
    last_validation: Option<f64>,
}

impl History {
    pub const CAPACITY: usize = 2048;

    pub fn push(&mut self, progress: &Progress) {
        let slice = progress.step * Self::CAPACITY / progress.total_steps.max(1);
        let new_validation = progress.validation_exact_match.is_some()
            && progress.validation_exact_match != self.last_validation;
        self.last_validation = progress.validation_exact_match;
        if self.last_slice == Some(slice) && !new_validation {
            return;
        }
        self.last_slice = Some(slice);
        self.unsaved.push(progress.clone());
    }

    /// The kept reports not saved yet, oldest first.
    pub fn take_unsaved(&mut self) -> Vec<Progress> {
        std::mem::take(&mut self.unsaved)
    }
}

/// At most `limit` of a curve's points, evenly spread by index, the first and last included.
pub fn thin<T: Clone>(points: &[T], limit: usize) -> Vec<T> {
    if points.len() <= limit || limit < 2 {
        return points.to_vec();
    }
    let last = points.len() - 1;
    (0..limit)
        .map(|i| points[i * last / (limit - 1)].clone())
        .collect()
}

/// A worker that has not looped for this long counts as dead for `/readyz`. Workers loop at
/// least every 2 s while idle and every job heartbeat (at most 1 s).
pub const WORKER_STALE: Duration = Duration::from_secs(10);

/// A beat at `beat` ms is recent at `now` ms (0 is "never" or "stopped").
fn beat_is_fresh(beat: u64, now: u64) -> bool {
    beat > 0 && now.saturating_sub(beat) <= WORKER_STALE.as_millis() as u64
}

/// The job system: wakes workers, tracks running jobs, publishes live progress.
pub struct Jobs {
    db: Db,
    config: Arc<Config>,
    wake: Notify,
    running: Mutex<HashMap<i64, Arc<RunState>>>,
    /// Bumped on every progress report or status change of a job, to wake SSE streams.
    live: Mutex<HashMap<i64, watch::Sender<u64>>>,
    /// Attempts by outcome, checkpoints and job durations (exposed by the server's `/metrics`).
    pub metrics: JobMetrics,
    /// Per worker: milliseconds after `epoch` of its last loop (0: not started).
    beats: Vec<AtomicU64>,
    epoch: Instant,
}

impl Jobs {
    pub fn new(db: Db, config: Arc<Config>) -> Arc<Jobs> {
        Arc::new(Jobs {
            db,
            wake: Notify::new(),
            running: Mutex::new(HashMap::new()),
            live: Mutex::new(HashMap::new()),
            metrics: JobMetrics::default(),
            beats: (0..config.workers).map(|_| AtomicU64::new(0)).collect(),
            epoch: Instant::now(),
            config,
        })
    }

    /// Starts `config.workers` workers: supervised `hilt worker` processes when the
    /// configuration names the program ([`Config::worker_program`]), else tasks of this
    /// process. They stop when `shutdown` turns true, after their current job has been
    /// stopped cooperatively (checkpointed and handed back to the queue).
    pub fn spawn_workers(
        self: &Arc<Self>,
        shutdown: watch::Receiver<bool>,
    ) -> Vec<tokio::task::JoinHandle<()>> {
        if let Some(program) = &self.config.worker_program {
            return self.spawn_supervisor(program.clone(), shutdown);
        }
        // Counted alive from the start, before each task first runs.
        (0..self.config.workers).for_each(|i| self.beat(i));
        let mut handles: Vec<_> = (0..self.config.workers)
            .map(|i| {
                let jobs = self.clone();
                let shutdown = shutdown.clone();
                tokio::spawn(async move { worker::run(jobs, i, shutdown).await })
            })
            .collect();
        if self.config.workers > 0 && self.db.backend == Backend::Postgres {
            let jobs = self.clone();
            handles.push(tokio::spawn(async move { jobs.listen(shutdown).await }));
        }
        handles
    }

    /// On PostgreSQL, what other processes do reaches this one by NOTIFY (see
    /// `migrations/postgres/0001_init.sql`): a job queued anywhere wakes an idle worker here
    /// at once (polling stays as the fallback), and a cancel asked of a job running here
    /// stops it at its next step instead of at its next heartbeat.
    async fn listen(self: Arc<Self>, mut shutdown: watch::Receiver<bool>) {
        let mut listener = loop {
            match self.db.listen().await {
                Ok(Some(l)) => break l,
                Ok(None) => return,
                Err(e) => {
                    tracing::warn!(error = %format!("{e:#}"), "cannot listen for job events; polling only");
                    tokio::select! {
                        _ = tokio::time::sleep(Duration::from_secs(5)) => continue,
                        _ = shutdown.changed() => return,
                    }
                }
            }
        };
        loop {
            tokio::select! {
                n = listener.recv() => match n {
                    Ok(n) => self.on_event(n.payload()),
                    // The listener reconnects on the next recv; what was sent meanwhile is
                    // lost, which the workers' polling makes up for.
                    Err(e) => {
                        tracing::warn!(error = %e, "job events connection lost; reconnecting");
                        tokio::time::sleep(Duration::from_secs(1)).await;
                    }
                },
                _ = shutdown.changed() => return,
            }
        }
    }

    fn on_event(&self, payload: &str) {
        if payload == "queued" {
            self.notify_queued();
        } else if let Some(id) = payload
            .strip_prefix("cancel:")
            .and_then(|id| id.parse().ok())
        {
            self.cancel_running(id);
        }
    }

    /// Tells an idle worker that a job was queued.
    pub fn notify_queued(&self) {
        self.wake.notify_one();
    }

    /// Latest in-memory progress of a job running in this process.
    pub fn live_progress(&self, id: i64) -> Option<Progress> {
        let run = self.running.lock().unwrap().get(&id).cloned()?;
        let p = run.latest.lock().unwrap().clone();
        p
    }

    /// Asks a job running in this process to stop now (the database flag reaches it too,
    /// through the heartbeat, when it runs elsewhere).
    pub fn cancel_running(&self, id: i64) {
        if let Some(run) = self.running.lock().unwrap().get(&id) {
            run.cancel.store(true, Ordering::Relaxed);
        }
        self.bump(id);
    }

    /// A receiver that changes whenever job `id` reports progress or changes status here.
    pub fn subscribe(&self, id: i64) -> watch::Receiver<u64> {
        self.live
            .lock()
            .unwrap()
            .entry(id)
            .or_insert_with(|| watch::channel(0).0)
            .subscribe()
    }

    fn bump(&self, id: i64) {
        let live = self.live.lock().unwrap();
        if let Some(tx) = live.get(&id) {
            tx.send_modify(|v| *v += 1);
        }
    }

    /// Wakes the job's streams one last time and forgets its channel.
    fn close_live(&self, id: i64) {
        if let Some(tx) = self.live.lock().unwrap().remove(&id) {
            tx.send_modify(|v| *v += 1);
        }
    }

    /// The queue's retry policy, from the configuration.
    pub fn backoff(&self) -> crate::store::jobs::Backoff {
        crate::store::jobs::Backoff {
            base_ms: self.config.retry_backoff.as_millis() as i64,
            max_ms: 300_000,
        }
    }

    /// Worker `index` is looping.
    fn beat(&self, index: usize) {
        let now = self.epoch.elapsed().as_millis() as u64;
        // At least 1, so that a beat at the epoch is not mistaken for "never".
        self.beats[index].store(now.max(1), Ordering::Relaxed);
    }

    /// Worker `index` stopped on purpose (shutdown).
    fn stopped(&self, index: usize) {
        self.beats[index].store(0, Ordering::Relaxed);
    }

    /// Workers that have looped within [`WORKER_STALE`].
    pub fn workers_alive(&self) -> usize {
        let now = self.epoch.elapsed().as_millis() as u64;
        self.beats
            .iter()
            .filter(|b| beat_is_fresh(b.load(Ordering::Relaxed), now))
            .count()
    }

    /// Records how long the attempt that ended a job took.
    fn observe_end(&self, status: crate::store::jobs::JobStatus, took: Duration) {
        self.metrics.observe_end(status.as_str(), took);
    }

    /// `(job id, traces per second)` of every job running here that has reported progress.
    pub fn training_speeds(&self) -> Vec<(i64, f64)> {
        let running = self.running.lock().unwrap();
        let mut v: Vec<(i64, f64)> = running
            .iter()
            .filter_map(|(id, run)| {
                let p = run.latest.lock().unwrap();
                p.as_ref().map(|p| (*id, p.traces_per_second))
            })
            .collect();
        v.sort_by_key(|(id, _)| *id);
        v
    }

    pub fn running_count(&self) -> usize {
        self.running.lock().unwrap().len()
    }

    pub fn db(&self) -> &Db {
        &self.db
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(step: usize) -> Progress {
        Progress {
            step,
            total_steps: 100_000,
            loss: 1.0,
            kl: Some(1.0),
            validation_exact_match: None,
            best_validation_exact_match: None,
            traces_per_second: 1.0,
            eta_seconds: 1.0,
            training_fit: None,
            selection: None,
        }
    }

    #[test]
    fn a_long_run_keeps_a_bounded_curve_from_its_first_report_with_every_validation() {
        let mut h = History::default();
        let mut kept = Vec::new();
        for step in 1..=100_000 {
            let mut r = report(step);
            // A validation every 997 reports, with a new figure each time.
            r.validation_exact_match = Some((step / 997) as f64 / 1000.0).filter(|_| step >= 997);
            h.push(&r);
            if step % 1000 == 0 {
                kept.extend(h.take_unsaved());
            }
        }
        kept.extend(h.take_unsaved());
        let steps: Vec<usize> = kept.iter().map(|p| p.step).collect();
        assert_eq!(steps[0], 1);
        assert!(
            steps.windows(2).all(|w| w[0] < w[1]),
            "in order, no repeats"
        );
        let validations = 100_000 / 997;
        assert!(
            steps.len() <= History::CAPACITY + validations + 1,
            "{} kept",
            steps.len()
        );
        assert_eq!(*steps.last().unwrap(), 100_000, "the last report is kept");
        for v in (997..=100_000).step_by(997) {
            assert!(steps.contains(&v), "the validation at {v} is kept");
        }
        let thinned = thin(&steps, 500);
        assert_eq!(thinned.len(), 500);
        assert_eq!((thinned[0], thinned[499]), (1, *steps.last().unwrap()));
    }

    #[test]
    fn a_worker_counts_alive_only_while_it_beats() {
        assert!(!beat_is_fresh(0, 5), "never beaten");
        assert!(beat_is_fresh(1_000, 1_000 + 10_000));
        assert!(
            !beat_is_fresh(1_000, 1_000 + 10_001),
            "stale past WORKER_STALE"
        );
    }

    #[tokio::test]
    async fn workers_are_alive_from_their_start_until_they_stop() {
        let dir = tempfile::tempdir().unwrap();
        let mut config = Config::for_data_dir(dir.path());
        config.workers = 2;
        let db = Db::open(dir.path(), 1).await.unwrap();
        let jobs = Jobs::new(db, Arc::new(config));
        assert_eq!(jobs.workers_alive(), 0, "not started");
        let (stop, rx) = watch::channel(false);
        let handles = jobs.spawn_workers(rx);
        assert_eq!(jobs.workers_alive(), 2);
        stop.send(true).unwrap();
        for h in handles {
            h.await.unwrap();
        }
        assert_eq!(jobs.workers_alive(), 0, "stopped workers are not alive");
    }
}
