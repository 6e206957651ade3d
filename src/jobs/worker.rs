//! One worker: claim a job, train it on a blocking thread while an async heartbeat renews the
//! lease and records progress, then write the outcome, every write fenced by the attempt.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use tokio::sync::watch;

use super::{Jobs, RunState};
use crate::domain::{Hierarchy, HierarchySpec};
use crate::learn::{
    self, Algorithm, Checkpoint, Control, Progress, TrainConfig, TrainObserver, TrainRequest,
    TrainResult, TrainingFit,
};
use crate::store::jobs::{self as q, JobRow, JobStatus};
use crate::store::{datasets, policies, traces};

/// An idle worker still counts itself alive this often, however long it waits between polls.
const IDLE_BEAT: Duration = Duration::from_secs(2);

/// How long a worker waits after a failed claim (the database did not answer).
const RETRY_CLAIM: Duration = Duration::from_secs(2);

pub(super) async fn run(jobs: Arc<Jobs>, index: usize, mut shutdown: watch::Receiver<bool>) {
    let worker_id = worker_id(std::process::id(), index);
    tracing::info!(worker = %worker_id, "worker started");
    loop {
        jobs.beat(index);
        if *shutdown.borrow() {
            break;
        }
        match next_job(&jobs, &worker_id).await {
            Ok(Some(job)) => {
                jobs.metrics.claimed.inc();
                let id = job.id;
                tracing::info!(job = id, attempt = job.attempt, "job claimed");
                if let Err(e) = run_job(&jobs, index, job, &mut shutdown).await {
                    tracing::error!(job = id, error = %format!("{e:#}"), "job bookkeeping failed");
                }
            }
            Ok(None) => idle(&jobs, index, &mut shutdown).await,
            Err(e) => {
                tracing::error!(error = %format!("{e:#}"), "claiming a job failed");
                tokio::time::sleep(RETRY_CLAIM).await;
            }
        }
    }
    jobs.stopped(index);
    tracing::info!(worker = %worker_id, "worker stopped");
}

/// Waits for work: until a job is queued here (or, on PostgreSQL, anywhere: see
/// `Jobs::listen`), the poll interval has passed, or shutdown.
async fn idle(jobs: &Jobs, index: usize, shutdown: &mut watch::Receiver<bool>) {
    let until = Instant::now() + jobs.config.poll;
    loop {
        jobs.beat(index);
        let left = until.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return;
        }
        tokio::select! {
            _ = jobs.wake.notified() => return,
            _ = tokio::time::sleep(left.min(IDLE_BEAT)) => {}
            _ = shutdown.changed() => return,
        }
    }
}

/// The id a worker claims jobs under: host, process and slot.
pub(super) fn worker_id(pid: u32, index: usize) -> String {
    format!("{}:{pid}:{index}", hostname())
}

fn hostname() -> String {
    std::fs::read_to_string("/etc/hostname")
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "localhost".into())
}

async fn next_job(jobs: &Jobs, worker_id: &str) -> anyhow::Result<Option<JobRow>> {
    let mut tx = jobs.db.write().await?;
    let reaped = q::reap_expired(&mut *tx, jobs.db.backend, jobs.backoff()).await?;
    let lease_ms = jobs.config.lease.as_millis() as i64;
    let job = q::claim(&mut *tx, jobs.db.backend, worker_id, lease_ms).await?;
    tx.commit().await?;
    if reaped > 0 {
        tracing::warn!(
            count = reaped,
            "jobs whose lease expired were put back in the queue or ended"
        );
    }
    Ok(job)
}

/// Everything training needs, read before the blocking thread starts.
struct Prepared {
    algorithm: Algorithm,
    config: TrainConfig,
    schema: crate::domain::Schema,
    hierarchy: Option<Hierarchy>,
    traces: Vec<crate::domain::Trace>,
    resume: Option<Checkpoint>,
    /// The dataset's labelled rollouts (interactive feedback); HVIL jobs train on them.
    labelled: Vec<crate::learn::feedback::LabelledRollout>,
    warm_start: Option<crate::learn::PolicyArtifact>,
}

async fn prepare(jobs: &Jobs, job: &JobRow) -> anyhow::Result<Prepared> {
    let algorithm: Algorithm = job.algorithm.parse().map_err(anyhow::Error::msg)?;
    let config: TrainConfig =
        serde_json::from_str(&job.config_json).context("decoding the job's config")?;
    let ds = datasets::get(&jobs.db.reader, job.dataset_id)
        .await?
        .with_context(|| format!("dataset {} is gone", job.dataset_id))?;
    let hierarchy = match &job.hierarchy_json {
        Some(text) => {
            let spec: HierarchySpec =
                serde_json::from_str(text).context("decoding the job's hierarchy")?;
            Some(Hierarchy::new(spec, &ds.schema).map_err(|e| anyhow::anyhow!("hierarchy{e}"))?)
        }
        None => None,
    };
    let schema = ds.schema.clone();
    let packed = traces::fetch_packed(
        &jobs.db.reader,
        job.dataset_id,
        0,
        config.max_traces.map(|m| m as i64).unwrap_or(i64::MAX),
    )
    .await?;
    let traces = tokio::task::spawn_blocking({
        let schema = schema.clone();
        move || {
            packed
                .iter()
                .map(|(_, p)| p.to_trace(&schema))
                .collect::<anyhow::Result<Vec<_>>>()
        }
    })
    .await??;
    anyhow::ensure!(!traces.is_empty(), "the dataset has no traces");
    // Hindsight relabelling (goal-conditioned BC) of the first max_traces demonstrations,
    // fetched above: the relabelled set is what trains, whole.
    let (traces, config) = match &config.relabel {
        None => (traces, config),
        Some(r) => (
            r.apply(&schema, &traces, config.seed)?,
            TrainConfig {
                max_traces: None,
                ..config
            },
        ),
    };
    let resume = q::load_checkpoint(&jobs.db.reader, job.id)
        .await?
        .map(|(step, bytes)| Checkpoint {
            step: step as usize,
            bytes,
        });
    if let Some(c) = &resume {
        tracing::info!(job = job.id, step = c.step, "resuming from checkpoint");
    }
    let labelled = if algorithm.module().learns_experience() {
        // hg-DAgger/Q: the labelled rollouts, and the recorded sessions with their rewards
        // (its replay buffers are rebuilt from these on every attempt).
        crate::store::experience::training_rollouts(
            &jobs.db.reader,
            job.dataset_id,
            config.feedback_rounds.as_deref(),
        )
        .await?
    } else if algorithm.learns_labels() {
        crate::store::feedback::labelled(
            &jobs.db.reader,
            job.dataset_id,
            config.feedback_rounds.as_deref(),
        )
        .await?
    } else {
        Vec::new()
    };
    let warm_start = match job.warm_start_policy_id {
        None => None,
        Some(pid) => {
            let row = crate::store::policies::get(&jobs.db.reader, pid)
                .await?
                .with_context(|| format!("warm-start policy {pid} is gone"))?;
            let weights = crate::store::policies::weights(&jobs.db.reader, pid)
                .await?
                .with_context(|| format!("warm-start policy {pid} is gone"))?;
            Some(crate::learn::PolicyArtifact {
                config: serde_json::from_str(&row.config_json)
                    .context("decoding the warm-start policy's config")?,
                weights,
            })
        }
    };
    Ok(Prepared {
        labelled,
        warm_start,
        algorithm,
        config,
        schema,
        hierarchy,
        traces,
        resume,
    })
}

/// The observer handed to `train`: runs on the training thread.
struct Observer {
    run: Arc<RunState>,
    jobs: Arc<Jobs>,
    job_id: i64,
    attempt: i64,
    rt: tokio::runtime::Handle,
}

impl TrainObserver for Observer {
    fn progress(&mut self, progress: &Progress) -> Control {
        if let Some(at) = self.jobs.config.fault_panic_at_step {
            assert!(
                progress.step < at,
                "fault injection: training panics at step {}",
                progress.step
            );
        }
        self.run.record(progress);
        self.jobs.bump(self.job_id);
        if self.run.should_stop() {
            Control::Cancel
        } else if self.run.suspend.load(Ordering::Relaxed) {
            Control::Suspend
        } else {
            Control::Continue
        }
    }

    fn checkpoint(&mut self, checkpoint: &Checkpoint) -> anyhow::Result<()> {
        let (id, attempt) = (self.job_id, self.attempt);
        let db = self.jobs.db.clone();
        let pause = self.jobs.config.fault_checkpoint_pause;
        let saved = self.rt.block_on(async {
            let mut tx = db.write().await?;
            let saved = q::save_checkpoint(
                &mut *tx,
                id,
                attempt,
                checkpoint.step as i64,
                &checkpoint.bytes,
            )
            .await?;
            if let Some(pause) = pause {
                tracing::warn!(
                    job = id,
                    step = checkpoint.step,
                    "fault injection: checkpoint write paused before commit"
                );
                tokio::time::sleep(pause).await;
            }
            tx.commit().await?;
            anyhow::Ok(saved)
        })?;
        if !saved {
            self.run.lost.store(true, Ordering::Relaxed);
            anyhow::bail!("the job's lease was lost; another attempt owns it");
        }
        self.jobs.metrics.checkpoints.inc();
        Ok(())
    }
}

async fn run_job(
    jobs: &Arc<Jobs>,
    index: usize,
    job: JobRow,
    shutdown: &mut watch::Receiver<bool>,
) -> anyhow::Result<()> {
    let started = Instant::now();
    let (id, attempt) = (job.id, job.attempt);
    jobs.bump(id);
    let prepared = match prepare(jobs, &job).await {
        Ok(p) => p,
        Err(e) if is_transient(&e) => {
            let msg = format!(
                "attempt {attempt}: the job could not start: {}",
                error_text(&e)
            );
            tracing::warn!(job = id, error = %msg, "job cannot start; will retry");
            fail_attempt(jobs, id, attempt, started, &msg, None).await?;
            return Ok(());
        }
        Err(e) => {
            let msg = format!("attempt {attempt}: the job cannot run: {}", error_text(&e));
            tracing::warn!(job = id, error = %msg, "job cannot start");
            let failed = (JobStatus::Failed, started);
            end(jobs, id, attempt, failed, Some(&msg), None, None).await?;
            return Ok(());
        }
    };
    if let Some(c) = &prepared.resume {
        if !q::record_resume(&jobs.db.writer, id, attempt, c.step as i64).await? {
            jobs.metrics.lease_lost.inc();
            tracing::warn!(job = id, attempt, "lease lost before training started");
            jobs.close_live(id);
            return Ok(());
        }
    }
    // The stored curve restarts where this attempt does.
    let from = prepared.resume.as_ref().map_or(-1, |c| c.step as i64);
    q::truncate_progress(&jobs.db.writer, id, attempt, from).await?;
    let run = Arc::new(RunState::default());
    if job.cancel_requested {
        run.cancel.store(true, Ordering::Relaxed);
    }
    jobs.running.lock().unwrap().insert(id, run.clone());

    let observer = Observer {
        run: run.clone(),
        jobs: jobs.clone(),
        job_id: id,
        attempt,
        rt: tokio::runtime::Handle::current(),
    };
    let training = tokio::task::spawn_blocking(move || {
        let mut observer = observer;
        let p = prepared;
        let req = TrainRequest {
            algorithm: p.algorithm,
            schema: &p.schema,
            hierarchy: p.hierarchy.as_ref(),
            traces: &p.traces,
            config: &p.config,
            resume: p.resume.as_ref(),
            labelled: &p.labelled,
            warm_start: p.warm_start.as_ref(),
        };
        let result = learn::train(req, &mut observer)?;
        let fit = match &result {
            TrainResult::Finished { policy, .. } => training_fit(&p, policy)?,
            TrainResult::Cancelled { .. } => None,
        };
        anyhow::Ok((result, fit))
    });

    // Heartbeat until training returns.
    let outcome = {
        tokio::pin!(training);
        let mut beat = tokio::time::interval(jobs.config.heartbeat);
        beat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                res = &mut training => break res,
                _ = beat.tick() => {
                    jobs.beat(index);
                    heartbeat(jobs, &run, id, attempt).await
                }
                _ = shutdown.changed() => {
                    // Checkpoint and stop; the job goes back to the queue below.
                    run.suspend.store(true, Ordering::Relaxed);
                }
            }
        }
    };
    jobs.running.lock().unwrap().remove(&id);
    // The last reports join the curve before the job ends (fenced: a lost attempt writes none).
    heartbeat(jobs, &run, id, attempt).await;
    let mut fit = None;
    let mut selection = None;
    let outcome = outcome.map(|r| {
        r.map(|(result, f)| {
            fit = f;
            if let TrainResult::Finished { metrics, .. } = &result {
                selection = metrics.selection.clone();
            }
            result
        })
    });
    // A finished job's last report carries the policy's fit to its own training demos, and
    // what a model selection did.
    let progress_json = run.latest.lock().unwrap().as_ref().map(|p| {
        let p = Progress {
            training_fit: fit.clone(),
            selection: selection.clone(),
            ..p.clone()
        };
        serde_json::to_string(&p).expect("progress serialises")
    });
    let progress_json = progress_json.as_deref();

    if run.lost.load(Ordering::Relaxed) {
        jobs.metrics.lease_lost.inc();
        tracing::warn!(
            job = id,
            attempt,
            "lease lost; dropping this attempt's result"
        );
        jobs.close_live(id);
        return Ok(());
    }
    let shutting_down = *shutdown.borrow();
    match outcome {
        Ok(Ok(TrainResult::Finished { policy, metrics })) => {
            let config_json = serde_json::to_string(&policy.config)?;
            let metrics_json = serde_json::to_string(&metrics)?;
            let mut tx = jobs.db.write().await?;
            let policy_id = policies::insert(
                &mut *tx,
                &policies::NewPolicy {
                    job_id: id,
                    dataset_id: job.dataset_id,
                    algorithm: policy.config.algorithm.name(),
                    config_json: &config_json,
                    train_config_json: &job.config_json,
                    metrics_json: &metrics_json,
                    weights: &policy.weights,
                },
            )
            .await?;
            let ok = q::finish(
                &mut *tx,
                id,
                attempt,
                JobStatus::Succeeded,
                None,
                Some(policy_id),
                progress_json,
            )
            .await?;
            if ok {
                tx.commit().await?;
                jobs.metrics.succeeded.inc();
                jobs.observe_end(JobStatus::Succeeded, started.elapsed());
                tracing::info!(job = id, policy = policy_id, "job succeeded");
            } else {
                tx.rollback().await?;
                jobs.metrics.lease_lost.inc();
                tracing::warn!(job = id, attempt, "lease lost before the policy was saved");
            }
            jobs.close_live(id);
        }
        Ok(Ok(TrainResult::Cancelled { step }))
            if shutting_down && !job_cancel_requested(jobs, id).await =>
        {
            // Shutdown, not a user's cancel: give the job back to the queue (its checkpoint stays).
            if !q::release(&jobs.db.writer, id, attempt, progress_json).await? {
                jobs.metrics.lease_lost.inc();
            }
            jobs.close_live(id);
            tracing::info!(job = id, step, "job handed back to the queue at shutdown");
        }
        Ok(Ok(TrainResult::Cancelled { step })) => {
            end(
                jobs,
                id,
                attempt,
                (JobStatus::Cancelled, started),
                None,
                None,
                progress_json,
            )
            .await?;
            tracing::info!(job = id, step, "job cancelled");
        }
        Ok(Err(e)) if is_transient(&e) => {
            let msg = format!("attempt {attempt}: training failed: {}", error_text(&e));
            tracing::warn!(job = id, error = %msg, "training failed; will retry");
            fail_attempt(jobs, id, attempt, started, &msg, progress_json).await?;
        }
        Ok(Err(e)) => {
            // Training is deterministic given its config, data and seed: another attempt
            // would fail the same way, so the job fails now.
            let msg = format!(
                "attempt {attempt}: training failed (not retried: it would fail again): {}",
                error_text(&e)
            );
            tracing::warn!(job = id, error = %msg, "training failed");
            let failed = (JobStatus::Failed, started);
            end(jobs, id, attempt, failed, Some(&msg), None, progress_json).await?;
        }
        Err(join) if join.is_panic() => {
            // A panic is a bug that the same config, data and seed reach again: the job fails
            // now, with the panic's message (its backtrace, if any, went to the log only).
            let msg = format!(
                "attempt {attempt}: training panicked (not retried: it would panic again): {}",
                panic_text(join.into_panic())
            );
            tracing::error!(job = id, error = %msg, "training panicked");
            let failed = (JobStatus::Failed, started);
            end(jobs, id, attempt, failed, Some(&msg), None, progress_json).await?;
        }
        Err(join) => {
            // The training task was cancelled (the runtime is going down): try again later.
            let msg = format!("attempt {attempt}: training stopped: {join}");
            tracing::error!(job = id, error = %msg);
            fail_attempt(jobs, id, attempt, started, &msg, progress_json).await?;
        }
    }
    Ok(())
}

/// Whether an error may not recur on another attempt: the store or the file system failed
/// (a database restarting, a locked file, a full disk). Every other error of preparing or
/// training a job is deterministic (its config, data and seed decide it) and permanent.
/// How well the trained policy reproduces (a bounded sample of) its own training demos: the
/// training split exactly as `train` drew it, labelled rollouts aside.
/// None when the job trained on labelled rollouts only.
fn training_fit(
    p: &Prepared,
    artifact: &learn::PolicyArtifact,
) -> anyhow::Result<Option<TrainingFit>> {
    let policy = learn::Policy::load(artifact)?;
    let train_set = learn::training_split(&p.traces, &p.config, true)?;
    let sample = &train_set[..train_set.len().min(TrainingFit::MAX_TRACES)];
    if sample.is_empty() {
        return Ok(None);
    }
    let (mut exact, mut correct, mut steps) = (0, 0, 0);
    for trace in sample {
        let s = learn::score_trace(&policy, trace)?;
        exact += usize::from(s.exact);
        correct += s.correct_steps;
        steps += trace.len();
    }
    Ok(Some(TrainingFit::new(
        sample.len(),
        exact as f64 / sample.len() as f64,
        correct as f64 / steps.max(1) as f64,
    )))
}

fn is_transient(e: &anyhow::Error) -> bool {
    e.chain()
        .any(|c| c.is::<sqlx::Error>() || c.is::<std::io::Error>())
}

/// The error of a job for its `error` field: every cause, outermost first, joined as anyhow's
/// `{:#}` does, without the backtraces candle embeds in its errors' text when
/// `RUST_BACKTRACE` is set; at most [`MAX_ERROR_CHARS`] characters.
pub(crate) fn error_text(e: &anyhow::Error) -> String {
    let mut parts = Vec::new();
    for cause in e.chain() {
        match cause.downcast_ref::<candle_core::Error>() {
            Some(c) => {
                parts.push(candle_text(c));
                break;
            }
            None => parts.push(cause.to_string()),
        }
    }
    let text = parts.join(": ");
    match text.char_indices().nth(MAX_ERROR_CHARS) {
        Some((at, _)) => format!("{}…", &text[..at]),
        None => text,
    }
}

const MAX_ERROR_CHARS: usize = 2_000;

/// A panic's message (`panic!`'s payload is a `&str` or a `String`), on one line, at most
/// [`MAX_ERROR_CHARS`] characters.
fn panic_text(payload: Box<dyn std::any::Any + Send>) -> String {
    let text = if let Some(s) = payload.downcast_ref::<&str>() {
        s.to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic without a message".to_string()
    };
    let line = text.split_whitespace().collect::<Vec<_>>().join(" ");
    match line.char_indices().nth(MAX_ERROR_CHARS) {
        Some((at, _)) => format!("{}…", &line[..at]),
        None => line,
    }
}

fn candle_text(e: &candle_core::Error) -> String {
    use candle_core::Error as E;
    match e {
        E::WithBacktrace { inner, .. } => candle_text(inner),
        E::Context { inner, context } => format!("{context}: {}", candle_text(inner)),
        E::WithPath { inner, path } => format!("{}: {}", path.display(), candle_text(inner)),
        E::WrappedContext { wrapped, context } => format!("{context}: {wrapped}"),
        other => other.to_string(),
    }
}

/// A failed attempt: retried after a backoff while attempts are left, else the job fails.
async fn fail_attempt(
    jobs: &Jobs,
    id: i64,
    attempt: i64,
    started: Instant,
    msg: &str,
    progress_json: Option<&str>,
) -> anyhow::Result<()> {
    match q::fail_attempt(
        &jobs.db.writer,
        id,
        attempt,
        msg,
        jobs.backoff(),
        progress_json,
    )
    .await?
    {
        Some(true) => tracing::info!(job = id, attempt, "job will be retried after a backoff"),
        Some(false) => {
            jobs.metrics.failed.inc();
            jobs.observe_end(JobStatus::Failed, started.elapsed());
            tracing::warn!(job = id, attempt, "job failed: no attempts left");
        }
        None => {
            jobs.metrics.lease_lost.inc();
            tracing::warn!(
                job = id,
                attempt,
                "lease lost before the failure was written"
            );
        }
    }
    jobs.close_live(id);
    Ok(())
}

async fn job_cancel_requested(jobs: &Jobs, id: i64) -> bool {
    matches!(q::get(&jobs.db.reader, id).await, Ok(Some(j)) if j.cancel_requested)
}

/// Writes a job's final status; `status` comes with the start of the attempt ending it.
async fn end(
    jobs: &Jobs,
    id: i64,
    attempt: i64,
    (status, started): (JobStatus, Instant),
    error: Option<&str>,
    policy_id: Option<i64>,
    progress_json: Option<&str>,
) -> anyhow::Result<()> {
    let ok = q::finish(
        &jobs.db.writer,
        id,
        attempt,
        status,
        error,
        policy_id,
        progress_json,
    )
    .await?;
    if ok {
        let c = match status {
            JobStatus::Failed => &jobs.metrics.failed,
            JobStatus::Cancelled => &jobs.metrics.cancelled,
            _ => &jobs.metrics.succeeded,
        };
        c.inc();
        jobs.observe_end(status, started.elapsed());
    } else {
        jobs.metrics.lease_lost.inc();
        tracing::warn!(
            job = id,
            attempt,
            "lease lost before the outcome was written"
        );
    }
    jobs.close_live(id);
    Ok(())
}

async fn heartbeat(jobs: &Jobs, run: &RunState, id: i64, attempt: i64) {
    let progress = run
        .latest
        .lock()
        .unwrap()
        .as_ref()
        .map(|p| serde_json::to_string(p).expect("progress serialises"));
    let points: Vec<(i64, String)> = run
        .history
        .lock()
        .unwrap()
        .take_unsaved()
        .iter()
        .map(|p| {
            let json = serde_json::to_string(p).expect("progress serialises");
            (p.step as i64, json)
        })
        .collect();
    let lease_ms = jobs.config.lease.as_millis() as i64;
    // The lease, the latest progress and the curve's new points in one fenced transaction.
    let beat = async {
        let mut tx = jobs.db.write().await?;
        let r = q::heartbeat(&mut *tx, id, attempt, lease_ms, progress.as_deref()).await?;
        if r.is_some() {
            q::append_progress(&mut tx, id, attempt, &points).await?;
        }
        tx.commit().await?;
        Ok::<_, sqlx::Error>(r)
    };
    match beat.await {
        Ok(Some(cancel)) => {
            if cancel {
                run.cancel.store(true, Ordering::Relaxed);
            }
        }
        Ok(None) => {
            tracing::warn!(job = id, attempt, "heartbeat fenced off: lease lost");
            run.lost.store(true, Ordering::Relaxed);
        }
        // A failed heartbeat is retried at the next tick; the lease outlives several ticks.
        // Its curve points are lost: the curve has a gap there, the job nothing worse.
        Err(e) => tracing::warn!(job = id, error = %e, "heartbeat failed"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_job_error_holds_every_cause_and_no_backtrace() {
        let inner = candle_core::Error::Msg("shape mismatch in matmul".into());
        let candle = candle_core::Error::WithBacktrace {
            inner: Box::new(inner),
            backtrace: Box::new(std::backtrace::Backtrace::force_capture()),
        };
        assert!(
            candle.to_string().len() > 200,
            "candle's text holds the backtrace"
        );
        let e = anyhow::Error::new(candle).context("building the model");
        assert_eq!(
            error_text(&e),
            "building the model: shape mismatch in matmul"
        );
        assert!(!is_transient(&e), "a model error recurs");
        let db = anyhow::Error::new(sqlx::Error::PoolTimedOut).context("loading the dataset");
        assert!(
            is_transient(&db),
            "a database that did not answer may answer next time"
        );
        assert_eq!(
            panic_text(Box::new("index out of bounds:\n  the len is 3")),
            "index out of bounds: the len is 3"
        );
        assert_eq!(
            panic_text(Box::new(format!("step {}", 7))),
            "step 7",
            "a formatted panic's payload is a String"
        );
        let long = anyhow::anyhow!("{}", "x".repeat(10_000));
        assert_eq!(error_text(&long).chars().count(), MAX_ERROR_CHARS + 1);
    }
}
