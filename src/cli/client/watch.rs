//! `hilt jobs watch`: follows `GET /v1/jobs/{id}/events` (server-sent events) and shows the
//! job's progress, as a bar on a terminal and as plain lines otherwise.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use anyhow::Context;
use futures::StreamExt;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use reqwest::Method;
use serde_json::Value;

use super::Client;

/// One server-sent event.
#[derive(Debug, PartialEq)]
pub struct SseEvent {
    pub event: String,
    pub data: String,
}

/// Splits a growing buffer into complete events, leaving an incomplete tail in `buf`.
pub fn drain_events(buf: &mut String) -> Vec<SseEvent> {
    let mut out = Vec::new();
    while let Some(end) = buf.find("\n\n") {
        let block: String = buf.drain(..end + 2).collect();
        let mut event = String::from("message");
        let mut data: Vec<&str> = Vec::new();
        for line in block.lines() {
            // Lines starting with ':' are comments (the keep-alives).
            if let Some(v) = line.strip_prefix("event:") {
                event = v.trim_start().to_string();
            } else if let Some(v) = line.strip_prefix("data:") {
                data.push(v.strip_prefix(' ').unwrap_or(v));
            }
        }
        if !data.is_empty() {
            out.push(SseEvent {
                event,
                data: data.join("\n"),
            });
        }
    }
    out
}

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
fn summary(algorithm: &str, p: &Value) -> String {
    let mut parts = Vec::new();
    if let Some(kl) = p["kl"].as_f64() {
        if algorithm == "hvil" {
            parts.push(format!("ELBO {:.3}", -kl));
        } else {
            parts.push(format!("loss {kl:.4}"));
        }
    }
    if let Some(v) = p["validation_exact_match"].as_f64() {
        parts.push(format!("val exact match {v:.2}"));
    }
    if let Some(t) = p["traces_per_second"].as_f64() {
        parts.push(format!("{t:.0} traces/s"));
    }
    if let Some(e) = p["eta_seconds"].as_f64() {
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

    fn progress(&mut self, id: i64, algorithm: &str, p: &Value) {
        let step = p["step"].as_u64().unwrap_or(0);
        let total = p["total_steps"].as_u64().unwrap_or(0);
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

    fn status(&mut self, id: i64, job: &Value) {
        let line = format!("job {id} {}", job["status"].as_str().unwrap_or("?"));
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
    let res = client
        .request(Method::GET, &format!("/v1/jobs/{id}/events"))
        .header("accept", "text/event-stream")
        .send()
        .await
        .context("cannot reach the server")?;
    let res = Client::check(res).await?;
    let mut stream = res.bytes_stream();
    let mut view = View::new();
    let mut algorithm = String::new();
    let mut buf = String::new();
    let mut newest = 0;
    while let Some(chunk) = stream.next().await {
        let chunk = chunk.context("reading the job's event stream")?;
        buf.push_str(&String::from_utf8_lossy(&chunk).replace("\r\n", "\n"));
        for ev in drain_events(&mut buf) {
            let data: Value = serde_json::from_str(&ev.data).unwrap_or(Value::Null);
            match ev.event.as_str() {
                "status" => {
                    algorithm = data["algorithm"].as_str().unwrap_or_default().to_string();
                    view.status(id, &data);
                    if data["status"] == "running" && newer(&data["progress"], &mut newest) {
                        view.progress(id, &algorithm, &data["progress"]);
                    }
                }
                "progress" if newer(&data, &mut newest) => view.progress(id, &algorithm, &data),
                "end" => {
                    if let View::Bar(_) = view {
                        algorithm = data["algorithm"].as_str().unwrap_or_default().to_string();
                        view.progress(id, &algorithm, &data["progress"]);
                    }
                    view.finish();
                    return ended(id, &data);
                }
                "error" => anyhow::bail!("job {id}: {}", ev.data),
                _ => {}
            }
        }
    }
    view.finish();
    anyhow::bail!("the server closed the event stream of job {id} before the job ended")
}

/// A report worth showing: one with figures, past the newest shown. (Near the end of a run
/// the stream can fall back from the live progress to the last one stored, a little older.)
fn newer(p: &Value, newest: &mut u64) -> bool {
    let step = p["step"].as_u64().unwrap_or(0);
    if p["kl"].is_null() || step <= *newest {
        return false;
    }
    *newest = step;
    true
}

fn ended(id: i64, job: &Value) -> anyhow::Result<()> {
    let status = job["status"].as_str().unwrap_or("?");
    if status == "succeeded" {
        let m = &job["progress"];
        let val = m["best_validation_exact_match"]
            .as_f64()
            .map(|v| format!(", best val exact match {v:.2}"))
            .unwrap_or_default();
        println!(
            "job {id} succeeded: policy {} (step {}/{}{val})",
            job["policy_id"], m["step"], m["total_steps"]
        );
        Ok(())
    } else {
        let why = job["error"]
            .as_str()
            .map(|e| format!(": {e}"))
            .unwrap_or_default();
        anyhow::bail!("job {id} {status}{why}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn events_are_split_at_blank_lines_and_comments_skipped() {
        let mut buf = String::from(
            ":keep-alive\n\nevent: progress\ndata: {\"step\":1}\n\nevent: end\ndata: {",
        );
        let evs = drain_events(&mut buf);
        assert_eq!(
            evs,
            vec![SseEvent {
                event: "progress".into(),
                data: "{\"step\":1}".into()
            }]
        );
        assert_eq!(buf, "event: end\ndata: {");
        buf.push_str("}\n\n");
        assert_eq!(drain_events(&mut buf)[0].event, "end");
        assert!(buf.is_empty());
    }
}
