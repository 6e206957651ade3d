//! Prometheus text metrics: request counts and latency histograms per route, jobs by status,
//! job durations, training speed, and a few service gauges and counters.

use std::collections::HashMap;
use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::http::HeaderValue;
use axum::middleware::Next;
use axum::response::Response;

use super::AppState;

/// Upper bounds of the request latency buckets, in seconds.
const BUCKETS: [f64; 14] = [
    50e-6, 100e-6, 200e-6, 500e-6, 1e-3, 2e-3, 5e-3, 10e-3, 25e-3, 50e-3, 0.1, 0.5, 1.0, 5.0,
];

/// Upper bounds of the job duration buckets, in seconds: training runs take seconds to hours.
pub const JOB_BUCKETS: [f64; 12] = [
    1.0, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0, 7200.0, 14400.0,
];

#[derive(Debug, Clone)]
pub struct Histogram {
    bounds: &'static [f64],
    counts: Vec<u64>,
    count: u64,
    sum: f64,
}

impl Histogram {
    pub fn new(bounds: &'static [f64]) -> Histogram {
        Histogram {
            bounds,
            counts: vec![0; bounds.len()],
            count: 0,
            sum: 0.0,
        }
    }

    pub fn observe(&mut self, secs: f64) {
        if let Some(i) = self.bounds.iter().position(|b| secs <= *b) {
            self.counts[i] += 1;
        }
        self.count += 1;
        self.sum += secs;
    }

    /// The `_bucket`, `_sum` and `_count` lines; `labels` is `k="v",…` (may be empty).
    fn write(&self, out: &mut String, name: &str, labels: &str) {
        let sep = if labels.is_empty() { "" } else { "," };
        let mut cum = 0;
        for (b, c) in self.bounds.iter().zip(&self.counts) {
            cum += c;
            let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {cum}");
        }
        let _ = writeln!(
            out,
            "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {}",
            self.count
        );
        let _ = writeln!(out, "{name}_sum{{{labels}}} {}", self.sum);
        let _ = writeln!(out, "{name}_count{{{labels}}} {}", self.count);
    }
}

#[derive(Debug, Default)]
struct RouteStats {
    /// By (method, status).
    requests: HashMap<(String, u16), u64>,
    /// By method.
    latency: HashMap<String, Histogram>,
}

#[derive(Debug, Default)]
pub struct Metrics {
    routes: Mutex<HashMap<String, RouteStats>>,
    pub traces_uploaded: AtomicU64,
    pub steps_uploaded: AtomicU64,
    pub rollout_steps: AtomicU64,
    pub sessions_expired: AtomicU64,
}

impl Metrics {
    pub fn observe(&self, route: &str, method: &str, status: u16, secs: f64) {
        let mut routes = self.routes.lock().unwrap();
        let stats = match routes.get_mut(route) {
            Some(s) => s,
            None => routes.entry(route.to_string()).or_default(),
        };
        *stats
            .requests
            .entry((method.to_string(), status))
            .or_insert(0) += 1;
        match stats.latency.get_mut(method) {
            Some(h) => h.observe(secs),
            None => stats
                .latency
                .entry(method.to_string())
                .or_insert_with(|| Histogram::new(&BUCKETS))
                .observe(secs),
        }
    }

    /// The exposition text; `jobs_by_status` is the queue's `(status, count)` read at scrape
    /// time (`None` when it could not be read).
    pub fn render(&self, state: &AppState, jobs_by_status: Option<&[(String, i64)]>) -> String {
        let mut out = String::new();
        let routes = self.routes.lock().unwrap();
        let mut names: Vec<&String> = routes.keys().collect();
        names.sort();
        out.push_str("# HELP hilt_http_requests_total HTTP requests answered, by route, method and status.\n");
        out.push_str("# TYPE hilt_http_requests_total counter\n");
        for r in &names {
            let mut rows: Vec<_> = routes[*r].requests.iter().collect();
            rows.sort();
            for ((m, s), n) in rows {
                let _ = writeln!(
                    out,
                    "hilt_http_requests_total{{route=\"{r}\",method=\"{m}\",status=\"{s}\"}} {n}"
                );
            }
        }
        out.push_str("# HELP hilt_http_request_duration_seconds Time to answer a request, by route and method.\n");
        out.push_str("# TYPE hilt_http_request_duration_seconds histogram\n");
        for r in &names {
            let mut rows: Vec<_> = routes[*r].latency.iter().collect();
            rows.sort_by(|a, b| a.0.cmp(b.0));
            for (m, h) in rows {
                h.write(
                    &mut out,
                    "hilt_http_request_duration_seconds",
                    &format!("route=\"{r}\",method=\"{m}\""),
                );
            }
        }
        drop(routes);
        let c = &state.jobs.counters;
        let counters: [(&str, &str, u64); 10] = [
            (
                "hilt_traces_uploaded_total",
                "Traces stored by uploads.",
                self.traces_uploaded.load(Ordering::Relaxed),
            ),
            (
                "hilt_steps_uploaded_total",
                "Trace steps stored by uploads.",
                self.steps_uploaded.load(Ordering::Relaxed),
            ),
            (
                "hilt_rollout_steps_total",
                "Policy steps answered (sessions, act, batch).",
                self.rollout_steps.load(Ordering::Relaxed),
            ),
            (
                "hilt_sessions_expired_total",
                "Sessions closed for being idle.",
                self.sessions_expired.load(Ordering::Relaxed),
            ),
            (
                "hilt_jobs_claimed_total",
                "Job attempts started by this process.",
                c.claimed.load(Ordering::Relaxed),
            ),
            (
                "hilt_jobs_succeeded_total",
                "Jobs that made a policy.",
                c.succeeded.load(Ordering::Relaxed),
            ),
            (
                "hilt_jobs_failed_total",
                "Jobs that failed.",
                c.failed.load(Ordering::Relaxed),
            ),
            (
                "hilt_jobs_cancelled_total",
                "Jobs cancelled while running here.",
                c.cancelled.load(Ordering::Relaxed),
            ),
            (
                "hilt_jobs_lease_lost_total",
                "Attempts whose result was dropped because the lease was lost.",
                c.lost.load(Ordering::Relaxed),
            ),
            (
                "hilt_checkpoints_total",
                "Training checkpoints saved.",
                c.checkpoints.load(Ordering::Relaxed),
            ),
        ];
        for (name, help, v) in counters {
            let _ = writeln!(
                out,
                "# HELP {name} {help}\n# TYPE {name} counter\n{name} {v}"
            );
        }
        let gauges: [(&str, &str, usize); 3] = [
            (
                "hilt_sessions_open",
                "Rollout sessions open.",
                state.sessions.len(),
            ),
            (
                "hilt_jobs_running",
                "Jobs training in this process.",
                state.jobs.running_count(),
            ),
            (
                "hilt_policies_cached",
                "Policies loaded in memory.",
                state.policies.len(),
            ),
        ];
        for (name, help, v) in gauges {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {v}");
        }
        if let Some(rows) = jobs_by_status {
            out.push_str("# HELP hilt_jobs Jobs in the database, by status.\n");
            out.push_str("# TYPE hilt_jobs gauge\n");
            // Every status is listed, at 0 when no job has it, so a series never vanishes.
            for status in crate::store::jobs::JobStatus::ALL {
                let n = rows
                    .iter()
                    .find(|(s, _)| s == status.as_str())
                    .map_or(0, |(_, n)| *n);
                let _ = writeln!(out, "hilt_jobs{{status=\"{}\"}} {n}", status.as_str());
            }
        }
        out.push_str(
            "# HELP hilt_job_duration_seconds Wall time of the attempt that ended a job, by how it ended.\n",
        );
        out.push_str("# TYPE hilt_job_duration_seconds histogram\n");
        for (status, h) in state.jobs.durations() {
            h.write(
                &mut out,
                "hilt_job_duration_seconds",
                &format!("status=\"{status}\""),
            );
        }
        out.push_str(
            "# HELP hilt_job_training_traces_per_second Training speed of each job running here, from its last progress report.\n",
        );
        out.push_str("# TYPE hilt_job_training_traces_per_second gauge\n");
        for (job, tps) in state.jobs.training_speeds() {
            let _ = writeln!(
                out,
                "hilt_job_training_traces_per_second{{job=\"{job}\"}} {tps}"
            );
        }
        out
    }
}

/// Middleware: counts and times every request by its matched route, and reports the time in
/// a `Server-Timing: app;dur=<ms>` header.
pub async fn record(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let start = Instant::now();
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_owned());
    let method = req.method().clone();
    let mut res = next.run(req).await;
    let secs = start.elapsed().as_secs_f64();
    let route = route.as_deref().unwrap_or("unmatched");
    state
        .metrics
        .observe(route, method.as_str(), res.status().as_u16(), secs);
    // The time the server spent, for clients that tell it from the round trip.
    if let Ok(v) = HeaderValue::from_str(&format!("app;dur={:.3}", secs * 1e3)) {
        res.headers_mut().insert("server-timing", v);
    }
    res
}
