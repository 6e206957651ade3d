//! Health, readiness, metrics and the OpenAPI spec: the routes that need no token.

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;

use super::error::ApiError;
use super::AppState;
use crate::wire::{Health, Ready, Workers};

/// The spec, as written in `api/openapi.yaml`.
pub const OPENAPI_YAML: &str = include_str!("../../api/openapi.yaml");

/// The spec as JSON bytes.
pub fn openapi_json() -> anyhow::Result<bytes::Bytes> {
    let value: serde_json::Value = serde_norway::from_str(OPENAPI_YAML)?;
    Ok(serde_json::to_vec(&value)?.into())
}

/// The process is up.
pub async fn healthz() -> Json<Health> {
    Json(Health {
        status: "ok".into(),
    })
}

/// The process can serve: the database answers and, when workers are configured, at least one
/// of them has looped recently (a worker that died or hangs stops beating).
pub async fn readyz(State(state): State<AppState>) -> Response {
    let database = state.db.ping().await;
    let configured = state.config.workers;
    let alive = state.jobs.workers_alive();
    let workers = Workers { configured, alive };
    let extension = || serde_json::to_value(workers).expect("workers serialise");
    if !database {
        return ApiError::unavailable("the database does not answer")
            .with_extension("workers", extension())
            .into_response();
    }
    if configured > 0 && alive == 0 {
        return ApiError::unavailable(format!(
            "none of the {configured} training workers has reported in the last {} s",
            crate::jobs::WORKER_STALE.as_secs()
        ))
        .with_extension("workers", extension())
        .into_response();
    }
    Json(Ready {
        status: "ready".into(),
        database: "ok".into(),
        workers,
    })
    .into_response()
}

pub async fn metrics(State(state): State<AppState>) -> Response {
    // One small query per scrape; when the database does not answer, the jobs-by-status
    // series are left out rather than failing the whole scrape.
    let by_status = match crate::store::jobs::count_by_status(&state.db.reader).await {
        Ok(rows) => Some(rows),
        Err(e) => {
            tracing::warn!(error = %e, "counting jobs by status for /metrics failed");
            None
        }
    };
    let training_speeds = state.jobs.training_speeds();
    let text = state.telemetry.render(&crate::telemetry::Scrape {
        sessions_open: state.sessions.len(),
        jobs_running: state.jobs.running_count(),
        policies_cached: state.policies.len(),
        jobs_by_status: by_status.as_deref(),
        training_speeds: &training_speeds,
    });
    (
        StatusCode::OK,
        [(header::CONTENT_TYPE, crate::telemetry::CONTENT_TYPE)],
        text,
    )
        .into_response()
}

pub async fn openapi(State(state): State<AppState>) -> Response {
    (
        StatusCode::OK,
        [(header::CONTENT_TYPE, "application/json")],
        state.openapi.as_ref().clone(),
    )
        .into_response()
}
