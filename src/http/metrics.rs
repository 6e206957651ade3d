//! The request metrics middleware: counts and times every request by its matched route into
//! the service's [`crate::telemetry`], and tells the client the server's time.

use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::http::HeaderValue;
use axum::middleware::Next;
use axum::response::Response;

use super::AppState;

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
        .telemetry
        .requests
        .observe(route, method.as_str(), res.status().as_u16(), secs);
    // The time the server spent, for clients that tell it from the round trip.
    if let Ok(v) = HeaderValue::from_str(&format!("app;dur={:.3}", secs * 1e3)) {
        res.headers_mut().insert("server-timing", v);
    }
    res
}
