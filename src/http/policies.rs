//! `/v1/policies`: metadata, weights (safetensors), config.json, per-dataset listing, and
//! evaluation on a dataset or on traces in the request.

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;

use super::error::{ApiError, ApiResult};
use super::extract::{JsonBody, Pagination, PathId, Query};
use super::{datasets, traces, AppState, Page};
use crate::learn::{evaluate as run_evaluation, PolicyConfig};
use crate::store::policies::{self, PolicyRow};
use crate::store::{from_json, rfc3339};
use crate::wire::{Evaluate, EvaluationAnswer, EvaluationSource, Policy, PolicyLinks};

pub fn to_json(p: &PolicyRow) -> ApiResult<Policy> {
    Ok(Policy {
        id: p.id,
        job_id: p.job_id,
        dataset_id: p.dataset_id,
        algorithm: p.algorithm.clone(),
        config: from_json(&p.config_json, "policy config")?,
        train_config: from_json(&p.train_config_json, "train config")?,
        metrics: from_json(&p.metrics_json, "metrics")?,
        weights_bytes: p.weights_bytes,
        created_at: rfc3339(p.created_at),
        links: PolicyLinks::of(p.id),
    })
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
) -> ApiResult<Json<Page<Policy>>> {
    let (after, limit) = p.bounds()?;
    let rows = policies::list(&state.db.reader, after, limit + 1, dataset_id).await?;
    let rows = rows.iter().map(to_json).collect::<ApiResult<Vec<_>>>()?;
    Ok(Json(Page::from_rows(rows, limit, |p| p.id)))
}

pub async fn list(
    State(state): State<AppState>,
    Query(p): Query<Pagination>,
) -> ApiResult<Json<Page<Policy>>> {
    page(&state, &p, p.dataset_id).await
}

pub async fn list_for_dataset(
    State(state): State<AppState>,
    PathId(id): PathId,
    Query(p): Query<Pagination>,
) -> ApiResult<Json<Page<Policy>>> {
    datasets::fetch(&state, id).await?;
    page(&state, &p, Some(id)).await
}

pub async fn get_one(State(state): State<AppState>, PathId(id): PathId) -> ApiResult<Json<Policy>> {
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

pub async fn evaluate(
    State(state): State<AppState>,
    PathId(id): PathId,
    JsonBody(body): JsonBody<Evaluate>,
) -> ApiResult<Json<EvaluationAnswer>> {
    if body.max_traces == Some(0) {
        return Err(ApiError::invalid(
            "/max_traces",
            "must be at least 1 (leave it out for every trace)",
        ));
    }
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
                EvaluationSource::Dataset { dataset_id: ds },
                rows.into_iter().map(|(_, t)| t).collect::<Vec<_>>(),
            )
        }
        (None, Some(specs)) => (
            EvaluationSource::REQUEST,
            traces::parse_inline(specs, &schema)?,
        ),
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
    Ok(Json(EvaluationAnswer {
        policy_id: id,
        source,
        evaluation,
    }))
}
