//! Request ids and the request log: every request gets an id (the client's `x-request-id` when
//! it sends a sensible one), runs inside a tracing span carrying it, is logged once when it is
//! answered (method, route, status, latency), and the id is echoed in the response.
//!
//! Successful rollout steps (`/step`, `/batch`, `/act`: thousands a second under load) are
//! logged at debug level, every other answer at info, server errors as warnings.
//!
//! The log names the route's template (`/v1/sessions/{id}/step`), never the path itself, the
//! query, the headers or the body: session ids, tokens and trace contents stay out of it.

use std::time::Instant;

use axum::extract::{MatchedPath, Request};
use axum::http::{HeaderName, HeaderValue};
use axum::middleware::Next;
use axum::response::Response;
use tracing::Instrument;

pub const HEADER: HeaderName = HeaderName::from_static("x-request-id");

/// The rollout step routes, logged at debug level when they succeed.
const HOT: [&str; 3] = [
    "/v1/sessions/{id}/step",
    "/v1/sessions/batch",
    "/v1/policies/{id}/act",
];

/// Longest client-chosen id kept; a longer or odd one is replaced.
const MAX_LEN: usize = 128;

/// The client's id if it is 1–128 characters of `[A-Za-z0-9._:-]`, else a fresh one.
fn choose(req: &Request) -> String {
    req.headers()
        .get(&HEADER)
        .and_then(|v| v.to_str().ok())
        .filter(|v| {
            !v.is_empty()
                && v.len() <= MAX_LEN
                && v.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b"._:-".contains(&b))
        })
        .map(str::to_owned)
        .unwrap_or_else(|| format!("{:032x}", rand::random::<u128>()))
}

pub async fn track(req: Request, next: Next) -> Response {
    let id = choose(&req);
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_owned(), |p| p.as_str().to_owned());
    let hot = HOT.contains(&route.as_str());
    // A span formats its fields when it is made: on the rollout routes (thousands a second)
    // only when debug logging is on, which keeps ~20% of their throughput.
    let span = if hot {
        tracing::debug_span!("request", request_id = %id, method = %req.method(), route = %route)
    } else {
        tracing::info_span!("request", request_id = %id, method = %req.method(), route = %route)
    };
    let start = Instant::now();
    let mut res = next.run(req).instrument(span.clone()).await;
    let status = res.status().as_u16();
    let latency_ms = start.elapsed().as_secs_f64() * 1e3;
    if status >= 500 && span.is_disabled() {
        // No span to carry them: the warning names the request itself.
        tracing::warn!(request_id = %id, route = %route, status, latency_ms, "answered");
    }
    span.in_scope(|| {
        if status >= 500 {
            if !span.is_disabled() {
                tracing::warn!(status, latency_ms, "answered");
            }
        } else if status < 400 && hot {
            tracing::debug!(status, latency_ms, "answered");
        } else {
            tracing::info!(status, latency_ms, "answered");
        }
    });
    if let Ok(v) = HeaderValue::from_str(&id) {
        res.headers_mut().insert(HEADER, v);
    }
    res
}
