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
    evaluate_on(&state, id, body).await
}

async fn evaluate_on(
    state: &AppState,
    id: i64,
    body: Evaluate,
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

/// `{id}/aliases/{name}` in the path: a dataset and an alias name.
pub struct AliasPath(pub i64, pub String);

impl<S: Send + Sync> axum::extract::FromRequestParts<S> for AliasPath {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        state: &S,
    ) -> Result<Self, ApiError> {
        let axum::extract::Path((raw, name)) =
            axum::extract::Path::<(String, String)>::from_request_parts(parts, state)
                .await
                .map_err(|e| ApiError::bad_request(e.body_text()))?;
        let id = raw
            .parse::<i64>()
            .ok()
            .filter(|v| *v > 0)
            .ok_or_else(|| ApiError::not_found(format!("no resource has the id {raw:?}")))?;
        Ok(AliasPath(id, name))
    }
}

/// Longest alias name.
pub const MAX_ALIAS_CHARS: usize = 64;

/// An alias name: 1 to 64 ASCII letters, digits, `.`, `_` or `-`, starting with a letter or
/// a digit (e.g. `production`).
pub fn valid_alias_name(name: &str) -> bool {
    let mut chars = name.chars();
    chars.next().is_some_and(|c| c.is_ascii_alphanumeric())
        && name.len() <= MAX_ALIAS_CHARS
        && chars.all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
}

fn alias_json(a: &policies::AliasRow) -> crate::wire::Alias {
    crate::wire::Alias {
        dataset_id: a.dataset_id,
        name: a.name.clone(),
        policy_id: a.policy_id,
        previous_policy_id: a.previous_policy_id,
        moves: a.moves,
        moved_at: rfc3339(a.moved_at),
    }
}

async fn dataset_exists(state: &AppState, id: i64) -> ApiResult<()> {
    crate::store::datasets::get(&state.db.reader, id)
        .await?
        .map(|_| ())
        .ok_or_else(|| ApiError::not_found(format!("no dataset {id}")))
}

/// Alias `name` of dataset `ds`, or 404.
async fn resolve(state: &AppState, ds: i64, name: &str) -> ApiResult<policies::AliasRow> {
    dataset_exists(state, ds).await?;
    policies::get_alias(&state.db.reader, ds, name)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("dataset {ds} has no alias {name:?}")))
}

/// Points an alias at a policy of the dataset's lineage (creating it: 201), in one statement,
/// and records the move (the caller's token, when, from which policy).
pub async fn put_alias(
    State(state): State<AppState>,
    AliasPath(ds, name): AliasPath,
    super::extract::Caller(caller): super::extract::Caller,
    JsonBody(body): JsonBody<crate::wire::MoveAlias>,
) -> ApiResult<Response> {
    if !valid_alias_name(&name) {
        return Err(ApiError::bad_request(format!(
            "an alias name is 1 to {MAX_ALIAS_CHARS} letters, digits, '.', '_' or '-', \
             starting with a letter or a digit"
        )));
    }
    dataset_exists(&state, ds).await?;
    let policy = policies::get(&state.db.reader, body.policy_id).await?;
    match policy {
        None => {
            return Err(ApiError::invalid(
                "/policy_id",
                format!("no policy {}", body.policy_id),
            ))
        }
        Some(p) if p.dataset_id != ds => {
            return Err(ApiError::invalid(
                "/policy_id",
                format!(
                    "policy {} was trained on dataset {}, not {ds}: an alias points into its \
                     dataset's lineage",
                    p.id, p.dataset_id
                ),
            ))
        }
        Some(_) => {}
    }
    let mut tx = state.db.write().await?;
    let (alias, moved) =
        policies::move_alias(&mut tx, ds, &name, body.policy_id, &caller.token_id).await?;
    tx.commit().await?;
    let created = moved.is_some() && alias.moves == 1;
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((
        status,
        [(
            header::LOCATION,
            format!("/v1/datasets/{ds}/aliases/{name}"),
        )],
        Json(alias_json(&alias)),
    )
        .into_response())
}

pub async fn get_alias(
    State(state): State<AppState>,
    AliasPath(ds, name): AliasPath,
) -> ApiResult<Json<crate::wire::Alias>> {
    Ok(Json(alias_json(&resolve(&state, ds, &name).await?)))
}

pub async fn list_aliases(
    State(state): State<AppState>,
    PathId(ds): PathId,
) -> ApiResult<Json<crate::wire::AliasList>> {
    dataset_exists(&state, ds).await?;
    let rows = policies::list_aliases(&state.db.reader, ds).await?;
    Ok(Json(crate::wire::AliasList {
        items: rows.iter().map(alias_json).collect(),
    }))
}

pub async fn alias_history(
    State(state): State<AppState>,
    AliasPath(ds, name): AliasPath,
) -> ApiResult<Json<crate::wire::AliasHistory>> {
    resolve(&state, ds, &name).await?;
    let moves = policies::alias_history(&state.db.reader, ds, &name).await?;
    Ok(Json(crate::wire::AliasHistory {
        dataset_id: ds,
        name,
        moves: moves
            .into_iter()
            .map(|m| crate::wire::AliasMove {
                id: m.id,
                from_policy_id: m.from_policy_id,
                to_policy_id: m.to_policy_id,
                token_id: m.token_id,
                token_name: m.token_name,
                moved_at: rfc3339(m.moved_at),
            })
            .collect(),
    }))
}

/// A session of the policy the alias points at now (the session keeps it when the alias
/// moves).
pub async fn alias_sessions(
    State(state): State<AppState>,
    AliasPath(ds, name): AliasPath,
    super::extract::Caller(caller): super::extract::Caller,
    JsonBody(body): JsonBody<crate::wire::CreateSession>,
) -> ApiResult<Response> {
    let alias = resolve(&state, ds, &name).await?;
    super::sessions::open_on(&state, alias.policy_id, &caller.token_id, body).await
}

/// Most earlier targets of an alias a stateless episode may have started on.
const ACT_EARLIER_TARGETS: usize = 16;

/// `act` on the policy the alias points at; an episode started before the alias moved goes
/// on with the policy it started on.
pub async fn alias_act(
    State(state): State<AppState>,
    AliasPath(ds, name): AliasPath,
    JsonBody(body): JsonBody<crate::wire::Act>,
) -> ApiResult<Json<crate::wire::ActAnswer>> {
    let alias = resolve(&state, ds, &name).await?;
    let earlier: Vec<i64> = if body.state.is_some() {
        let mut earlier: Vec<i64> = policies::alias_history(&state.db.reader, ds, &name)
            .await?
            .into_iter()
            .filter_map(|m| m.from_policy_id)
            .filter(|&p| p != alias.policy_id)
            .collect();
        earlier.dedup();
        earlier.truncate(ACT_EARLIER_TARGETS);
        earlier
    } else {
        Vec::new()
    };
    super::sessions::act_on(&state, alias.policy_id, &earlier, body).await
}

pub async fn alias_evaluate(
    State(state): State<AppState>,
    AliasPath(ds, name): AliasPath,
    JsonBody(body): JsonBody<Evaluate>,
) -> ApiResult<Json<EvaluationAnswer>> {
    let alias = resolve(&state, ds, &name).await?;
    evaluate_on(&state, alias.policy_id, body).await
}
