//! `hilt jobs watch`: follows `GET /v1/jobs/{id}/events` (server-sent events) and shows the
//! job's progress, as a bar on a terminal and as plain lines otherwise.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use futures::StreamExt;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::Client;
use crate::store::jobs::JobStatus;
use crate::wire::{Job, JobEvent, Progress};

/// How progress is shown.
enum View {
    Bar(ProgressBar),
    /// Plain lines, at most one a second, never the same step twice; the last report held
    /// back is printed when the job ends.
    Lines {
        last: Option<(Instant, u64)>,
        held: Option<String>,
    },
}

/// `ELBO …` for HVIL (its `kl` is the negative ELBO per trace), `loss …` for the baselines.
fn summary(algorithm: &str, p: &Progress) -> String {
    let mut parts = Vec::new();
    match (p.kl, p.loss) {
        (Some(kl), _) if algorithm == "hvil" => parts.push(format!("ELBO {:.3}", -kl)),
        (_, Some(loss)) => parts.push(format!("loss {loss:.4}")),
        _ => {}
    }
    if let Some(v) = p.validation_exact_match {
        parts.push(format!("val exact match {v:.2}"));
    }
    if let Some(t) = p.traces_per_second {
        parts.push(format!("{t:.0} traces/s"));
    }
    if let Some(e) = p.eta_seconds {
        parts.push(format!("ETA {}", eta(e)));
    }
    parts.join(", ")
}

fn eta(secs: f64) -> String {
    let s = secs.max(0.0).round() as u64;
    if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{s}s")
    }
}

impl View {
    fn new() -> View {
        if std::io::stdout().is_terminal() {
            // On stdout, where the outcome line goes too.
            let bar = ProgressBar::with_draw_target(Some(0), ProgressDrawTarget::stdout());
            bar.set_style(
                ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg}")
                    .expect("the template is valid")
                    .progress_chars("=> "),
            );
            View::Bar(bar)
        } else {
            View::Lines {
                last: None,
                held: None,
            }
        }
    }

    fn progress(&mut self, id: i64, algorithm: &str, p: &Progress) {
        let step = p.step as u64;
        let total = p.total_steps as u64;
        match self {
            View::Bar(bar) => {
                bar.set_prefix(format!("job {id}"));
                bar.set_length(total);
                bar.set_position(step);
                bar.set_message(summary(algorithm, p));
            }
            View::Lines { last, held } => {
                if last.is_some_and(|(_, shown)| shown == step) {
                    return;
                }
                let summary = summary(algorithm, p);
                let sep = if summary.is_empty() { "" } else { ", " };
                let line = format!("job {id} running: step {step}/{total}{sep}{summary}");
                if last.is_some_and(|(at, _)| at.elapsed() < Duration::from_secs(1)) {
                    *held = Some(line);
                    return;
                }
                *last = Some((Instant::now(), step));
                *held = None;
                println!("{line}");
            }
        }
    }

    fn status(&mut self, id: i64, job: &Job) {
        let line = format!("job {id} {}", job.status.as_str());
        match self {
            View::Bar(bar) => bar.println(line),
            View::Lines { .. } => println!("{line}"),
        }
    }

    fn finish(&mut self) {
        match self {
            // The bar gives way to a plain line: a bar left on screen can share its last
            // row with the outcome line on some terminals.
            View::Bar(bar) => {
                bar.finish_and_clear();
                if bar.prefix().is_empty() {
                    return; // the job had ended before the watch began
                }
                println!(
                    "{}: step {}/{}, {}",
                    bar.prefix(),
                    bar.position(),
                    bar.length().unwrap_or(0),
                    bar.message()
                );
            }
            View::Lines { held, .. } => {
                if let Some(line) = held.take() {
                    println!("{line}");
                }
            }
        }
    }
}

/// Follows job `id` to its end: `Ok` when it succeeded, an error when it failed or was cancelled.
pub async fn watch(client: &Client, id: i64) -> anyhow::Result<()> {
    let mut events = client.job_events(id).await?;
    let mut view = View::new();
    let mut algorithm = String::new();
    let mut newest = 0;
    while let Some(ev) = events.next().await {
        match ev? {
            JobEvent::Status(job) => {
                algorithm = job.algorithm.clone();
                view.status(id, &job);
                if job.status == JobStatus::Running && newer(&job.progress, &mut newest) {
                    view.progress(id, &algorithm, &job.progress);
                }
            }
            JobEvent::Progress(p) if newer(&p, &mut newest) => view.progress(id, &algorithm, &p),
            JobEvent::End(job) => {
                if let View::Bar(_) = view {
                    algorithm = job.algorithm.clone();
                    view.progress(id, &algorithm, &job.progress);
                }
                view.finish();
                return ended(id, &job);
            }
            JobEvent::Error(message) => anyhow::bail!("job {id}: {message}"),
            JobEvent::History(_) | JobEvent::Progress(_) => {}
        }
    }
    view.finish();
    anyhow::bail!("the server closed the event stream of job {id} before the job ended")
}

/// A report worth showing: one with figures, past the newest shown. (Near the end of a run
/// the stream can fall back from the live progress to the last one stored, a little older.)
fn newer(p: &Progress, newest: &mut u64) -> bool {
    let step = p.step as u64;
    if (p.kl.is_none() && p.loss.is_none()) || step <= *newest {
        return false;
    }
    *newest = step;
    true
}

fn ended(id: i64, job: &Job) -> anyhow::Result<()> {
    let status = job.status.as_str();
    if job.status == JobStatus::Succeeded {
        let m = &job.progress;
        let val = m
            .best_validation_exact_match
            .map(|v| format!(", best val exact match {v:.2}"))
            .unwrap_or_default();
        let policy = job
            .policy_id
            .map_or_else(|| "null".to_string(), |p| p.to_string());
        let fit = job
            .training_fit
            .as_ref()
            .map(|f| {
                format!(
                    ", training exact match {:.2} on {} demos",
                    f.exact_match, f.traces
                )
            })
            .unwrap_or_default();
        println!(
            "job {id} succeeded: policy {policy} (step {}/{}{val}{fit})",
            m.step, m.total_steps
        );
        if let Some(warning) = job.training_fit.as_ref().and_then(|f| f.warning.as_ref()) {
            eprintln!("warning: {warning}");
        }
        Ok(())
    } else {
        let why = job
            .error
            .as_deref()
            .map(|e| format!(": {e}"))
            .unwrap_or_default();
        anyhow::bail!("job {id} {status}{why}")
    }
}
