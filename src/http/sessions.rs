//! Rollouts: sessions (`/v1/policies/{id}/sessions`, `/v1/sessions/{id}[/step]`), a batch step
//! over many sessions, and the stateless `/v1/policies/{id}/act`.
//!
//! The rollouts themselves are [`crate::serving`]'s; a step is a few small matrix products: it
//! runs inline on the request's task (well under a millisecond), so a step costs no thread
//! hand-off.

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;
use serde_json::{json, Value};

use super::extract::{JsonBody, PathId, PathKey};
use super::AppState;
use crate::error::{ApiError, ApiResult};
use crate::serving::StepAnswer;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreateSession {
    #[serde(default)]
    pub task: Vec<f32>,
}

pub async fn create(
    State(state): State<AppState>,
    PathId(policy_id): PathId,
    JsonBody(body): JsonBody<CreateSession>,
) -> ApiResult<Response> {
    let loaded = state.policies.get(&state.db, policy_id).await?;
    let id = state.sessions.open(loaded, &body.task)?;
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, format!("/v1/sessions/{id}"))],
        Json(json!({
            "id": id,
            "policy_id": policy_id,
            "idle_timeout_seconds": state.sessions.idle_timeout().as_secs(),
        })),
    )
        .into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepBody {
    pub observation: Vec<f32>,
}

/// Steps one session; `pointer` prefixes field errors (for the batch).
fn step_session(state: &AppState, id: &str, obs: &[f32], pointer: &str) -> ApiResult<StepAnswer> {
    let answer = state.sessions.step(id, obs, pointer)?;
    state.telemetry.rollout_steps.inc();
    Ok(answer)
}

pub async fn step(
    State(state): State<AppState>,
    PathKey(id): PathKey,
    JsonBody(body): JsonBody<StepBody>,
) -> ApiResult<Json<StepAnswer>> {
    step_session(&state, &id, &body.observation, "").map(Json)
}

pub async fn get_one(
    State(state): State<AppState>,
    PathKey(id): PathKey,
) -> ApiResult<Json<Value>> {
    let session = state.sessions.get(&id)?;
    let s = session.lock().unwrap();
    Ok(Json(json!({
        "id": id,
        "policy_id": s.policy.id,
        "steps": s.steps,
        "done": s.done,
        "age_seconds": s.created.elapsed().as_secs_f64(),
        "idle_seconds": s.last_used.elapsed().as_secs_f64(),
    })))
}

pub async fn remove(State(state): State<AppState>, PathKey(id): PathKey) -> ApiResult<StatusCode> {
    if state.sessions.remove(&id) {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::not_found(format!("no session {id:?}")))
    }
}

/// Most steps in one batch request.
pub const MAX_BATCH: usize = 1024;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchBody {
    pub steps: Vec<BatchItem>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchItem {
    pub session_id: String,
    pub observation: Vec<f32>,
}

/// Steps many sessions at once. Each item succeeds or fails on its own: a failed item holds
/// its problem object (with a pointer into the request) instead of an answer.
pub async fn batch_step(
    State(state): State<AppState>,
    JsonBody(body): JsonBody<BatchBody>,
) -> ApiResult<Json<Value>> {
    if body.steps.len() > MAX_BATCH {
        return Err(ApiError::invalid(
            "/steps",
            format!("at most {MAX_BATCH} steps a request"),
        ));
    }
    let run = move |state: AppState, items: Vec<BatchItem>| -> Vec<Value> {
        items
            .iter()
            .enumerate()
            .map(|(i, item)| {
                match step_session(
                    &state,
                    &item.session_id,
                    &item.observation,
                    &format!("/steps/{i}"),
                ) {
                    Ok(a) => json!({"session_id": item.session_id, "ok": true, "result": a}),
                    Err(e) => {
                        json!({"session_id": item.session_id, "ok": false, "error": e.body()})
                    }
                }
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
    Ok(Json(json!({ "results": results })))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActBody {
    /// The state `/act` returned last; absent to start a rollout.
    pub state: Option<String>,
    /// The task, to start a rollout (without `state`).
    pub task: Option<Vec<f32>>,
    pub observation: Vec<f32>,
}

/// Stateless rollout: the client holds the (signed, opaque) state between steps.
pub async fn act(
    State(state): State<AppState>,
    PathId(policy_id): PathId,
    JsonBody(body): JsonBody<ActBody>,
) -> ApiResult<Json<Value>> {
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
    let mut v = serde_json::to_value(&answer).expect("an answer serialises");
    v["state"] = json!(state.state_key.seal(policy_id, &rollout));
    Ok(Json(v))
}
