//! `/v1/policies`: metadata, weights (safetensors), config.json, per-dataset listing, and
//! evaluation on a dataset or on traces in the request.

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;
use serde_json::{json, Value};

use super::extract::{JsonBody, Pagination, PathId, Query};
use super::{datasets, traces, AppState, Page};
use crate::error::{ApiError, ApiResult};
use crate::learn::{evaluate as run_evaluation, PolicyConfig};
use crate::store::policies::{self, PolicyRow};
use crate::store::{from_json, rfc3339};

pub fn to_json(p: &PolicyRow) -> ApiResult<Value> {
    let config: Value = from_json(&p.config_json, "policy config")?;
    let train_config: Value = from_json(&p.train_config_json, "train config")?;
    let metrics: Value = from_json(&p.metrics_json, "metrics")?;
    Ok(json!({
        "id": p.id,
        "job_id": p.job_id,
        "dataset_id": p.dataset_id,
        "algorithm": p.algorithm,
        "config": config,
        "train_config": train_config,
        "metrics": metrics,
        "weights_bytes": p.weights_bytes,
        "created_at": rfc3339(p.created_at),
        "links": {
            "weights": format!("/v1/policies/{}/weights", p.id),
            "config": format!("/v1/policies/{}/config.json", p.id),
        },
    }))
}

async fn fetch(state: &AppState, id: i64) -> ApiResult<PolicyRow> {
    policies::get(&state.db.reader, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no policy {id}")))
}

async fn page(
    state: &AppState,
    p: &Pagination,
    dataset_id: Option<i64>,
) -> ApiResult<Json<Page<Value>>> {
    let (after, limit) = p.bounds()?;
    let rows = policies::list(&state.db.reader, after, limit + 1, dataset_id).await?;
    let rows = rows.iter().map(to_json).collect::<ApiResult<Vec<_>>>()?;
    Ok(Json(Page::from_rows(rows, limit, |v| {
        v["id"].as_i64().unwrap_or(0)
    })))
}

pub async fn list(
    State(state): State<AppState>,
    Query(p): Query<Pagination>,
) -> ApiResult<Json<Page<Value>>> {
    page(&state, &p, p.dataset_id).await
}

pub async fn list_for_dataset(
    State(state): State<AppState>,
    PathId(id): PathId,
    Query(p): Query<Pagination>,
) -> ApiResult<Json<Page<Value>>> {
    datasets::fetch(&state, id).await?;
    page(&state, &p, Some(id)).await
}

pub async fn get_one(State(state): State<AppState>, PathId(id): PathId) -> ApiResult<Json<Value>> {
    Ok(Json(to_json(&fetch(&state, id).await?)?))
}

pub async fn weights(State(state): State<AppState>, PathId(id): PathId) -> ApiResult<Response> {
    let bytes = policies::weights(&state.db.reader, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no policy {id}")))?;
    Ok((
        StatusCode::OK,
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"policy-{id}.safetensors\""),
            ),
        ],
        bytes,
    )
        .into_response())
}

/// `config.json`: what rebuilds the policy's models beside the weights.
pub async fn config_json(State(state): State<AppState>, PathId(id): PathId) -> ApiResult<Response> {
    let row = fetch(&state, id).await?;
    let config: PolicyConfig = from_json(&row.config_json, "policy config")?;
    Ok((
        StatusCode::OK,
        [(
            header::CONTENT_DISPOSITION,
            format!("attachment; filename=\"policy-{id}.config.json\""),
        )],
        Json(config),
    )
        .into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluateBody {
    /// Evaluate on this dataset's traces …
    pub dataset_id: Option<i64>,
    /// … (at most this many, the first ones) …
    pub max_traces: Option<usize>,
    /// … or on these traces.
    pub traces: Option<Vec<Value>>,
}

pub async fn evaluate(
    State(state): State<AppState>,
    PathId(id): PathId,
    JsonBody(body): JsonBody<EvaluateBody>,
) -> ApiResult<Json<Value>> {
    let loaded = state.policies.get(&state.db, id).await?;
    let schema = loaded.config().schema.clone();
    let (source, traces) = match (body.dataset_id, body.traces) {
        (Some(_), Some(_)) => {
            return Err(ApiError::invalid(
                "/traces",
                "give either dataset_id or traces, not both",
            ))
        }
        (None, None) => {
            return Err(ApiError::invalid(
                "/dataset_id",
                "give a dataset_id or traces to evaluate on",
            ))
        }
        (Some(ds), None) => {
            let dataset = crate::store::datasets::get(&state.db.reader, ds)
                .await?
                .ok_or_else(|| ApiError::invalid("/dataset_id", format!("no dataset {ds}")))?;
            if dataset.schema != schema {
                return Err(ApiError::invalid(
                    "/dataset_id",
                    format!("dataset {ds} has another schema than the policy"),
                ));
            }
            let rows =
                crate::store::traces::load_all(&state.db.reader, ds, &schema, body.max_traces)
                    .await?;
            (
                json!({"dataset_id": ds}),
                rows.into_iter().map(|(_, t)| t).collect::<Vec<_>>(),
            )
        }
        (None, Some(specs)) => (json!("request"), traces::parse_inline(specs, &schema)?),
    };
    if traces.is_empty() {
        return Err(ApiError::invalid(
            "/traces",
            "there is no trace to evaluate on",
        ));
    }
    let evaluation = tokio::task::spawn_blocking(move || run_evaluation(&loaded.policy, &traces))
        .await
        .map_err(ApiError::internal)?
        .map_err(|e| ApiError::internal(format!("evaluating policy {id}: {e:#}")))?;
    let mut v = serde_json::to_value(evaluation).expect("an evaluation serialises");
    v["policy_id"] = json!(id);
    v["source"] = source;
    Ok(Json(v))
}
