//! Training in supervised child processes: `hilt serve --workers N` runs each training slot as
//! a `hilt worker --workers 1` child under a memory limit, so that a job that exhausts memory
//! (or crashes its process any other way) takes nothing down but its child. The supervisor
//! restarts a child that died and ends the attempt of the job it was running with the reason
//! (its exit signal and last words), so the queue's bounded retries apply at once instead of
//! after the lease expires.
//!
//! Each slot lives on one blocking thread for the supervisor's whole life: the children are
//! started from it with `PR_SET_PDEATHSIG`, which fires when the *thread* that started them
//! ends, so a server killed outright takes its children with it.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Write};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::watch;

use super::Jobs;
use crate::store::jobs as q;
use crate::store::Location;

/// How often a slot looks at its child (and counts itself alive for `/readyz`).
const POLL: Duration = Duration::from_millis(200);
/// Wait before restarting a child, doubled while children die young, at most [`MAX_RESTART`].
const RESTART: Duration = Duration::from_millis(500);
const MAX_RESTART: Duration = Duration::from_secs(30);
/// A child that lived this long is not crash-looping: its restart delay starts over.
const HEALTHY: Duration = Duration::from_secs(60);
/// Lines of a child's stderr kept to explain its death.
const LAST_WORDS: usize = 32;

/// Applies a memory limit to this process: `RLIMIT_DATA` (heap, anonymous mappings and thread
/// stacks; code and reserved address space are not counted). An allocation past it fails, and
/// Rust aborts the process (`memory allocation of … bytes failed`, SIGABRT).
pub fn limit_memory(bytes: u64) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        let limit = libc::rlimit {
            rlim_cur: bytes as libc::rlim_t,
            rlim_max: bytes as libc::rlim_t,
        };
        // SAFETY: setrlimit reads the struct it is given and nothing else.
        if unsafe { libc::setrlimit(libc::RLIMIT_DATA, &limit) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    #[cfg(not(unix))]
    let _ = bytes;
    Ok(())
}

impl Jobs {
    /// Starts `config.workers` supervised worker processes of `program`; they are asked to
    /// stop (SIGTERM: they checkpoint and hand their jobs back) when `shutdown` turns true.
    pub(super) fn spawn_supervisor(
        self: &Arc<Self>,
        program: std::path::PathBuf,
        shutdown: watch::Receiver<bool>,
    ) -> Vec<tokio::task::JoinHandle<()>> {
        (0..self.config.workers).for_each(|i| self.beat(i));
        let rt = tokio::runtime::Handle::current();
        (0..self.config.workers)
            .map(|index| {
                let slot = Slot {
                    jobs: self.clone(),
                    index,
                    program: program.clone(),
                    shutdown: shutdown.clone(),
                    rt: rt.clone(),
                };
                tokio::task::spawn_blocking(move || slot.run())
            })
            .collect()
    }
}

/// One training slot: a child process, restarted when it dies.
struct Slot {
    jobs: Arc<Jobs>,
    index: usize,
    program: std::path::PathBuf,
    shutdown: watch::Receiver<bool>,
    rt: tokio::runtime::Handle,
}

impl Slot {
    fn stopping(&self) -> bool {
        *self.shutdown.borrow()
    }

    fn run(self) {
        let mut delay = RESTART;
        while !self.stopping() {
            let started = Instant::now();
            let (mut child, last_words) = match self.spawn() {
                Ok(c) => c,
                Err(e) => {
                    tracing::error!(slot = self.index, error = %format!("{e:#}"), "cannot start a worker process");
                    self.pause(&mut delay);
                    continue;
                }
            };
            let pid = child.id();
            tracing::info!(slot = self.index, pid, "worker process started");
            let status = self.watch(&mut child);
            let Some(status) = status else { break };
            if started.elapsed() >= HEALTHY {
                delay = RESTART;
            }
            if status.success() && self.stopping() {
                break;
            }
            // Let the reader thread take the child's last lines.
            std::thread::sleep(Duration::from_millis(100));
            let words = last_words
                .lock()
                .unwrap()
                .iter()
                .cloned()
                .collect::<Vec<_>>();
            let reason = self.death_reason(status, &words);
            tracing::error!(slot = self.index, pid, reason = %reason, "worker process died; restarting it");
            self.fail_jobs_of(pid, &reason);
            self.pause(&mut delay);
        }
        self.jobs.stopped(self.index);
    }

    /// Waits out `delay` (unless shutting down) and doubles it.
    fn pause(&self, delay: &mut Duration) {
        let until = Instant::now() + *delay;
        while Instant::now() < until && !self.stopping() {
            self.jobs.beat(self.index);
            std::thread::sleep(POLL);
        }
        *delay = (*delay * 2).min(MAX_RESTART);
    }

    /// Until the child exits: beats while it runs; at shutdown asks it to stop (SIGTERM),
    /// then kills it if it has not within the shutdown timeout. `None`: it was stopped.
    fn watch(&self, child: &mut Child) -> Option<ExitStatus> {
        let mut term_sent: Option<Instant> = None;
        let grace = self
            .jobs
            .config
            .shutdown_timeout
            .max(Duration::from_secs(10));
        loop {
            match child.try_wait() {
                Ok(Some(status)) => {
                    return if term_sent.is_some() {
                        None
                    } else {
                        Some(status)
                    };
                }
                Ok(None) => {}
                Err(e) => {
                    tracing::error!(slot = self.index, error = %e, "cannot wait for a worker process");
                    let _ = child.kill();
                    let _ = child.wait();
                    return None;
                }
            }
            self.jobs.beat(self.index);
            if self.stopping() {
                match term_sent {
                    None => {
                        signal(child, Signal::Term);
                        term_sent = Some(Instant::now());
                    }
                    Some(at) if at.elapsed() > grace => {
                        tracing::warn!(
                            slot = self.index,
                            "a worker process did not stop within {} s of SIGTERM; killing it",
                            grace.as_secs()
                        );
                        let _ = child.kill();
                    }
                    Some(_) => {}
                }
            }
            std::thread::sleep(POLL);
        }
    }

    /// Starts `hilt worker --workers 1` on this server's database and job settings, with its
    /// stderr relayed to ours (and its last lines kept).
    fn spawn(&self) -> anyhow::Result<(Child, Arc<Mutex<VecDeque<String>>>)> {
        let c = &self.jobs.config;
        let mut cmd = Command::new(&self.program);
        cmd.arg("worker")
            .env("HILT_WORKERS", "1")
            .env("HILT_DATA_DIR", &c.data_dir)
            .env("HILT_LEASE_SECS", c.lease.as_secs().to_string())
            .env("HILT_POLL_MS", c.poll.as_millis().to_string())
            .env("HILT_MAX_ATTEMPTS", c.max_attempts.to_string())
            .env(
                "HILT_RETRY_BACKOFF_MS",
                c.retry_backoff.as_millis().to_string(),
            )
            .env(
                "HILT_WORKER_MEMORY_MB",
                c.fault_child_memory
                    .or(c.worker_memory)
                    .map_or(0, |b| b.div_ceil(1 << 20))
                    .to_string(),
            )
            .env_remove("HILT_DATABASE_URL")
            // A training process has no use for the admin token.
            .env_remove("HILT_ADMIN_TOKEN")
            .env_remove("HILT_FAULT_CHECKPOINT_PAUSE_MS")
            .env_remove("HILT_FAULT_PANIC_AT_STEP")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        // Through the environment, not argv: a URL's password stays out of `ps`.
        if let Location::Postgres(url) = &c.database {
            cmd.env("HILT_DATABASE_URL", url);
        }
        if let Some(pause) = c.fault_checkpoint_pause {
            cmd.env(
                "HILT_FAULT_CHECKPOINT_PAUSE_MS",
                pause.as_millis().to_string(),
            );
        }
        if let Some(step) = c.fault_panic_at_step {
            cmd.env("HILT_FAULT_PANIC_AT_STEP", step.to_string());
        }
        #[cfg(target_os = "linux")]
        {
            use std::os::unix::process::CommandExt;
            // SAFETY: prctl is async-signal-safe and touches nothing of the parent's.
            unsafe {
                cmd.pre_exec(|| {
                    if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL, 0, 0, 0) != 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                    Ok(())
                });
            }
        }
        let mut child = cmd.spawn()?;
        let stderr = child.stderr.take().expect("stderr is piped");
        let last = Arc::new(Mutex::new(VecDeque::with_capacity(LAST_WORDS)));
        let keep = last.clone();
        std::thread::spawn(move || {
            let mut out = std::io::stderr();
            for line in BufReader::new(stderr).lines() {
                let Ok(line) = line else { break };
                let _ = writeln!(out, "{line}");
                let mut k = keep.lock().unwrap();
                if k.len() == LAST_WORDS {
                    k.pop_front();
                }
                k.push_back(line);
            }
        });
        Ok((child, last))
    }

    /// "worker process died: killed by signal 6 (SIGABRT): memory allocation of … bytes
    /// failed (worker memory limit 4096 MiB)".
    fn death_reason(&self, status: ExitStatus, last_words: &[String]) -> String {
        let how = describe_exit(status);
        let limit = self
            .jobs
            .config
            .fault_child_memory
            .or(self.jobs.config.worker_memory);
        let limit = limit.map_or("no memory limit".to_string(), |b| {
            format!("worker memory limit {} MiB", b.div_ceil(1 << 20))
        });
        match last_words_of(last_words) {
            Some(words) => format!("worker process died: {how}: {words} ({limit})"),
            None => format!("worker process died: {how} ({limit})"),
        }
    }

    /// Ends the attempt of every job the dead child `pid` held: retried after a backoff while
    /// attempts are left, failed with `reason` on the last.
    fn fail_jobs_of(&self, pid: u32, reason: &str) {
        let worker_id = super::worker::worker_id(pid, 0);
        let jobs = self.jobs.clone();
        let outcome = self.rt.block_on(async {
            let held = q::running_on(&jobs.db.reader, &worker_id).await?;
            let mut ended = Vec::new();
            for (id, attempt) in held {
                let msg = format!("attempt {attempt}: {reason}");
                let retried =
                    q::fail_attempt(&jobs.db.writer, id, attempt, &msg, jobs.backoff(), None)
                        .await?;
                if retried == Some(false) {
                    jobs.metrics.failed.inc();
                }
                jobs.close_live(id);
                ended.push((id, attempt, retried));
            }
            anyhow::Ok(ended)
        });
        match outcome {
            Ok(ended) => {
                for (job, attempt, retried) in ended {
                    match retried {
                        Some(true) => tracing::warn!(
                            job,
                            attempt,
                            "job of a dead worker process will be retried after a backoff"
                        ),
                        Some(false) => tracing::warn!(
                            job,
                            attempt,
                            "job of a dead worker process failed: no attempts left"
                        ),
                        None => {}
                    }
                }
            }
            // Its lease expires instead: the reaper puts it back or ends it.
            Err(e) => {
                tracing::error!(error = %format!("{e:#}"), "cannot end the jobs of a dead worker process")
            }
        }
    }
}

enum Signal {
    Term,
}

fn signal(child: &Child, s: Signal) {
    #[cfg(unix)]
    {
        let sig = match s {
            Signal::Term => libc::SIGTERM,
        };
        // SAFETY: kill sends a signal to the child we started and still hold (not reaped).
        unsafe {
            libc::kill(child.id() as libc::pid_t, sig);
        }
    }
    #[cfg(not(unix))]
    let _ = (child, s);
}

/// "exit status 1", "killed by signal 9 (SIGKILL)".
fn describe_exit(status: ExitStatus) -> String {
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = status.signal() {
            let name = match sig {
                libc::SIGABRT => " (SIGABRT: out of memory or a fatal runtime error)",
                libc::SIGKILL => " (SIGKILL: killed, e.g. by the kernel's OOM killer)",
                libc::SIGSEGV => " (SIGSEGV: segmentation fault, e.g. a stack overflow)",
                libc::SIGBUS => " (SIGBUS)",
                libc::SIGTERM => " (SIGTERM)",
                _ => "",
            };
            return format!("killed by signal {sig}{name}");
        }
    }
    match status.code() {
        Some(code) => format!("exit status {code}"),
        None => "exited".to_string(),
    }
}

/// What a dying process said last: its last line that is not a log record (an abort or panic
/// message), at most 300 characters.
fn last_words_of(lines: &[String]) -> Option<String> {
    let is_log =
        |l: &str| l.starts_with('{') || l.as_bytes().first().is_some_and(|b| b.is_ascii_digit());
    let line = lines.iter().rev().map(|l| l.trim()).find(|l| {
        !l.is_empty()
            && !is_log(l)
            && !l.starts_with("note: ")
            && !l.starts_with("skipping backtrace printing")
    })?;
    Some(line.chars().take(300).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dying_process_is_described_by_its_signal_and_its_last_words_not_its_log() {
        let lines: Vec<String> = [
            "2026-12-16T17:00:00.000Z  INFO hilt::jobs: job claimed job=1",
            "{\"level\":\"INFO\",\"fields\":{\"message\":\"job claimed\"}}",
            "memory allocation of 27600000000 bytes failed",
            "skipping backtrace printing to avoid potential recursion",
            "2026-12-16T17:00:01.000Z  INFO hilt::jobs: something after",
        ]
        .map(String::from)
        .to_vec();
        assert_eq!(
            last_words_of(&lines).as_deref(),
            Some("memory allocation of 27600000000 bytes failed")
        );
        assert_eq!(last_words_of(&lines[..2]), None);
        #[cfg(unix)]
        {
            use std::os::unix::process::ExitStatusExt;
            let abort = ExitStatus::from_raw(libc::SIGABRT);
            assert!(describe_exit(abort).starts_with("killed by signal 6 (SIGABRT"));
            assert_eq!(describe_exit(ExitStatus::from_raw(1 << 8)), "exit status 1");
        }
    }
}
