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
    yaml_to_json(OPENAPI_YAML)
}

/// YAML to JSON bytes, refusing a mapping that repeats a key: read straight into a JSON value,
/// the last of two `restarts:` would silently win, so the spec is read as YAML's own value
/// type first, whose mappings reject duplicates.
fn yaml_to_json(yaml: &str) -> anyhow::Result<bytes::Bytes> {
    let value: serde_norway::Value = serde_norway::from_str(yaml)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_spec_parses_and_has_no_duplicate_keys() {
        let json: serde_json::Value = serde_json::from_slice(&openapi_json().unwrap()).unwrap();
        assert_eq!(json["openapi"].as_str().map(|v| &v[..2]), Some("3."));
        assert!(json["paths"].as_object().is_some_and(|p| !p.is_empty()));
    }

    #[test]
    fn a_spec_that_repeats_a_key_is_refused() {
        let err = yaml_to_json("a:\n  restarts: 1\n  restarts: 2\n").unwrap_err();
        assert!(
            err.to_string()
                .contains("duplicate entry with key \"restarts\""),
            "{err}"
        );
    }
}
