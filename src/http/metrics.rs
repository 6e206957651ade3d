//! Prometheus text metrics: request counts and latency histograms per route, and a few
//! service gauges and counters.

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

/// Upper bounds of the latency buckets, in seconds.
const BUCKETS: [f64; 14] = [
    50e-6, 100e-6, 200e-6, 500e-6, 1e-3, 2e-3, 5e-3, 10e-3, 25e-3, 50e-3, 0.1, 0.5, 1.0, 5.0,
];

#[derive(Debug, Default, Clone)]
struct Histogram {
    counts: [u64; BUCKETS.len()],
    count: u64,
    sum: f64,
}

impl Histogram {
    fn observe(&mut self, secs: f64) {
        if let Some(i) = BUCKETS.iter().position(|b| secs <= *b) {
            self.counts[i] += 1;
        }
        self.count += 1;
        self.sum += secs;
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
                .or_default()
                .observe(secs),
        }
    }

    /// The exposition text.
    pub fn render(&self, state: &AppState) -> String {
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
                let mut cum = 0;
                for (b, c) in BUCKETS.iter().zip(h.counts) {
                    cum += c;
                    let _ = writeln!(
                        out,
                        "hilt_http_request_duration_seconds_bucket{{route=\"{r}\",method=\"{m}\",le=\"{b}\"}} {cum}"
                    );
                }
                let _ = writeln!(
                    out,
                    "hilt_http_request_duration_seconds_bucket{{route=\"{r}\",method=\"{m}\",le=\"+Inf\"}} {}",
                    h.count
                );
                let _ = writeln!(
                    out,
                    "hilt_http_request_duration_seconds_sum{{route=\"{r}\",method=\"{m}\"}} {}",
                    h.sum
                );
                let _ = writeln!(
                    out,
                    "hilt_http_request_duration_seconds_count{{route=\"{r}\",method=\"{m}\"}} {}",
                    h.count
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
