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
use crate::serving;
use crate::wire::sessions::reward_problem;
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
    open_on(&state, policy_id, &caller.token_id, body).await
}

/// Opens a session of policy `policy_id` for the token `owner`.
pub(super) async fn open_on(
    state: &AppState,
    policy_id: i64,
    owner: &str,
    body: CreateSession,
) -> ApiResult<Response> {
    let loaded = state.policies.get(&state.db, policy_id).await?;
    let id = state
        .sessions
        .open(
            &state.db,
            loaded,
            owner,
            &body.task,
            body.sample,
            body.epsilon,
        )
        .await?;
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

/// Steps one session of `owner`; `pointer` prefixes field errors (for the batch). Runs
/// inline: no database on the way.
fn step_session(
    state: &AppState,
    id: &str,
    owner: &str,
    obs: &[f32],
    env: serving::sessions::EnvFeedback,
    pointer: &str,
) -> serving::Result<StepAnswer> {
    let answer = state.sessions.step(id, owner, obs, env, pointer)?;
    state.telemetry.rollout_steps.inc();
    Ok(answer)
}

/// After a step: a session that finished has its trajectory stored before the answer goes
/// out; a session not here is explained from the database (lost: the episode must restart).
async fn settle(
    state: &AppState,
    id: &str,
    owner: &str,
    outcome: serving::Result<StepAnswer>,
) -> ApiResult<StepAnswer> {
    match outcome {
        Ok(answer) => {
            if answer.done {
                state.sessions.store(&state.db, id).await?;
            }
            Ok(answer)
        }
        Err(e @ serving::Error::Conflict(_)) => {
            // The rollout cannot go on: it has ended, and is stored as finished.
            state.sessions.store(&state.db, id).await?;
            Err(e.into())
        }
        Err(serving::Error::NotFound(_)) => Err(state
            .sessions
            .missing(&state.db, id, Some(owner))
            .await
            .into()),
        Err(e) => Err(e.into()),
    }
}

pub async fn step(
    State(state): State<AppState>,
    PathKey(id): PathKey,
    Caller(caller): Caller,
    JsonBody(body): JsonBody<Step>,
) -> ApiResult<Json<StepAnswer>> {
    let env = serving::sessions::EnvFeedback {
        reward: body.reward,
        terminated: body.terminated,
    };
    let observation = body
        .observation()
        .map_err(|(field, problem)| ApiError::invalid(field, problem))?;
    let outcome = match step_session(&state, &id, &caller.token_id, &observation, env, "") {
        // A compact observation of the wrong length is the compact field's problem.
        Err(serving::Error::Invalid(mut f))
            if body.observation_f32.is_some() && f.pointer.starts_with("/observation") =>
        {
            f.pointer = "/observation_f32".into();
            Err(serving::Error::Invalid(f))
        }
        other => other,
    };
    settle(&state, &id, &caller.token_id, outcome)
        .await
        .map(Json)
}

pub async fn get_one(
    State(state): State<AppState>,
    PathKey(id): PathKey,
    Caller(caller): Caller,
) -> ApiResult<Json<SessionInfo>> {
    let session = match state.sessions.get(&id, Some(&caller.token_id)) {
        Ok(session) => session,
        Err(_) => {
            // A finished session closed since is not found here (its trajectory still is).
            return Err(
                match state
                    .sessions
                    .missing(&state.db, &id, Some(&caller.token_id))
                    .await
                {
                    serving::Error::Conflict(m) => ApiError::not_found(m),
                    e => e.into(),
                },
            );
        }
    };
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
    if state
        .sessions
        .close(&state.db, &id, &caller.token_id)
        .await?
    {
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
    // What an item's own fields break is the request's fault, refused whole, as a malformed
    // item is; what depends on its session (unknown, finished, wrong width) is that item's.
    for (i, item) in body.steps.iter().enumerate() {
        if item.session_id.is_empty() {
            return Err(ApiError::invalid(
                format!("/steps/{i}/session_id"),
                "must not be empty",
            ));
        }
        if let Some(problem) = item.reward.and_then(reward_problem) {
            return Err(ApiError::invalid(format!("/steps/{i}/reward"), problem));
        }
    }
    let owner = caller.token_id;
    type Outcome = (String, serving::Result<StepAnswer>);
    let run = {
        let owner = owner.clone();
        move |state: AppState, items: Vec<BatchItem>| -> Vec<Outcome> {
            items
                .into_iter()
                .enumerate()
                .map(|(i, item)| {
                    let outcome = step_session(
                        &state,
                        &item.session_id,
                        &owner,
                        &item.observation,
                        serving::sessions::EnvFeedback {
                            reward: item.reward,
                            terminated: item.terminated,
                        },
                        &format!("/steps/{i}"),
                    );
                    (item.session_id, outcome)
                })
                .collect()
        }
    };
    // A large batch is real work: keep it off the async threads.
    let outcomes = if body.steps.len() > 16 {
        let st = state.clone();
        tokio::task::spawn_blocking(move || run(st, body.steps))
            .await
            .map_err(ApiError::internal)?
    } else {
        run(state.clone(), body.steps)
    };
    // The sessions that finished are stored before the answer.
    let mut results = Vec::with_capacity(outcomes.len());
    for (id, outcome) in outcomes {
        let settled = settle(&state, &id, &owner, outcome).await;
        results.push(BatchResult::of(id, settled.map_err(|e| e.problem())));
    }
    Ok(Json(BatchAnswer { results }))
}

/// Stateless rollout: the client holds the (signed, opaque) state between steps.
pub async fn act(
    State(state): State<AppState>,
    PathId(policy_id): PathId,
    JsonBody(body): JsonBody<Act>,
) -> ApiResult<Json<ActAnswer>> {
    act_on(&state, policy_id, &[], body).await
}

/// A stateless step of policy `policy_id`; a state may also be one sealed for a policy of
/// `earlier` (those an alias pointed at before): the episode goes on with the policy it
/// started on, as a session's does.
pub(super) async fn act_on(
    state: &AppState,
    policy_id: i64,
    earlier: &[i64],
    body: Act,
) -> ApiResult<Json<ActAnswer>> {
    let current = state.policies.get(&state.db, policy_id).await?;
    let (loaded, mut rollout) = match (body.state, body.task) {
        (Some(_), Some(_)) => {
            return Err(ApiError::invalid(
                "/task",
                "give either a state (to go on) or a task (to start), not both",
            ))
        }
        (Some(sealed), None) => match state.state_key.open(policy_id, &sealed) {
            Ok(rollout) => (current, rollout),
            Err(e) => {
                let started_on = earlier
                    .iter()
                    .find_map(|&p| state.state_key.open(p, &sealed).ok().map(|r| (p, r)));
                match started_on {
                    Some((p, rollout)) => (state.policies.get(&state.db, p).await?, rollout),
                    None => return Err(e.into()),
                }
            }
        },
        (None, task) => {
            let rollout = current.start(&task.unwrap_or_default())?;
            (current, rollout)
        }
    };
    let policy_id = loaded.id;
    let answer = loaded.step(&mut rollout, &body.observation)?;
    state.telemetry.rollout_steps.inc();
    Ok(Json(ActAnswer {
        answer,
        state: state.state_key.seal(policy_id, &rollout),
        policy_id,
    }))
}
