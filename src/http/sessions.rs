//! Rollouts: sessions (`/v1/policies/{id}/sessions`, `/v1/sessions/{id}[/step]`), a batch step
//! over many sessions, and the stateless `/v1/policies/{id}/act`.
//!
//! The rollouts themselves are [`crate::serving`]'s; a step is a few small matrix products: it
//! runs inline on the request's task (well under a millisecond), so a step costs no thread
//! hand-off.
//!
//! A session belongs to the token that opened it: any other token gets 404 for it, as for a
//! session that does not exist (a session id is a capability only together with its token).
//! The teacher's routes on a session (trajectory, feedback) also take any token of the write
//! scope. A revoked token's sessions are closed within `config.revocation`.

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;

use super::error::{ApiError, ApiResult};
use super::extract::{Caller, JsonBody, PathId, PathKey};
use super::AppState;
use crate::wire::{
    Act, ActAnswer, BatchAnswer, BatchItem, BatchResult, BatchStep, CreateSession, SessionCreated,
    SessionInfo, Step, StepAnswer,
};

pub async fn create(
    State(state): State<AppState>,
    PathId(policy_id): PathId,
    Caller(caller): Caller,
    JsonBody(body): JsonBody<CreateSession>,
) -> ApiResult<Response> {
    let loaded = state.policies.get(&state.db, policy_id).await?;
    let id = state.sessions.open(loaded, &caller.token_id, &body.task)?;
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, format!("/v1/sessions/{id}"))],
        Json(SessionCreated {
            id,
            policy_id,
            idle_timeout_seconds: state.sessions.idle_timeout().as_secs(),
        }),
    )
        .into_response())
}

/// Steps one session of `owner`; `pointer` prefixes field errors (for the batch).
fn step_session(
    state: &AppState,
    id: &str,
    owner: &str,
    obs: &[f32],
    pointer: &str,
) -> ApiResult<StepAnswer> {
    let answer = state.sessions.step(id, owner, obs, pointer)?;
    state.telemetry.rollout_steps.inc();
    Ok(answer)
}

pub async fn step(
    State(state): State<AppState>,
    PathKey(id): PathKey,
    Caller(caller): Caller,
    JsonBody(body): JsonBody<Step>,
) -> ApiResult<Json<StepAnswer>> {
    step_session(&state, &id, &caller.token_id, &body.observation, "").map(Json)
}

pub async fn get_one(
    State(state): State<AppState>,
    PathKey(id): PathKey,
    Caller(caller): Caller,
) -> ApiResult<Json<SessionInfo>> {
    let session = state.sessions.get(&id, Some(&caller.token_id))?;
    let s = session.lock().unwrap();
    Ok(Json(SessionInfo {
        policy_id: s.policy.id,
        steps: s.steps,
        done: s.done,
        age_seconds: s.created.elapsed().as_secs_f64(),
        idle_seconds: s.last_used.elapsed().as_secs_f64(),
        id,
    }))
}

pub async fn remove(
    State(state): State<AppState>,
    PathKey(id): PathKey,
    Caller(caller): Caller,
) -> ApiResult<StatusCode> {
    if state.sessions.remove(&id, &caller.token_id) {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::not_found(format!("no session {id:?}")))
    }
}

/// Most steps in one batch request.
pub const MAX_BATCH: usize = 1024;

/// Steps many sessions at once. Each item succeeds or fails on its own: a failed item holds
/// its problem object (with a pointer into the request) instead of an answer.
pub async fn batch_step(
    State(state): State<AppState>,
    Caller(caller): Caller,
    JsonBody(body): JsonBody<BatchStep>,
) -> ApiResult<Json<BatchAnswer>> {
    if body.steps.len() > MAX_BATCH {
        return Err(ApiError::invalid(
            "/steps",
            format!("at most {MAX_BATCH} steps a request"),
        ));
    }
    let owner = caller.token_id;
    let run = move |state: AppState, items: Vec<BatchItem>| -> Vec<BatchResult> {
        items
            .into_iter()
            .enumerate()
            .map(|(i, item)| {
                let outcome = step_session(
                    &state,
                    &item.session_id,
                    &owner,
                    &item.observation,
                    &format!("/steps/{i}"),
                );
                BatchResult::of(item.session_id, outcome.map_err(|e| e.problem()))
            })
            .collect()
    };
    // A large batch is real work: keep it off the async threads.
    let results = if body.steps.len() > 16 {
        let st = state.clone();
        tokio::task::spawn_blocking(move || run(st, body.steps))
            .await
            .map_err(ApiError::internal)?
    } else {
        run(state, body.steps)
    };
    Ok(Json(BatchAnswer { results }))
}

/// Stateless rollout: the client holds the (signed, opaque) state between steps.
pub async fn act(
    State(state): State<AppState>,
    PathId(policy_id): PathId,
    JsonBody(body): JsonBody<Act>,
) -> ApiResult<Json<ActAnswer>> {
    let loaded = state.policies.get(&state.db, policy_id).await?;
    let mut rollout = match (body.state, body.task) {
        (Some(_), Some(_)) => {
            return Err(ApiError::invalid(
                "/task",
                "give either a state (to go on) or a task (to start), not both",
            ))
        }
        (Some(sealed), None) => state.state_key.open(policy_id, &sealed)?,
        (None, task) => loaded.start(&task.unwrap_or_default())?,
    };
    let answer = loaded.step(&mut rollout, &body.observation)?;
    state.telemetry.rollout_steps.inc();
    Ok(Json(ActAnswer {
        answer,
        state: state.state_key.seal(policy_id, &rollout),
    }))
}
