//! Interactive imitation over HTTP: a session's recorded trajectory
//! (`GET /v1/sessions/{id}/trajectory`), the teacher's feedback on a finished session
//! (`POST /v1/sessions/{id}/feedback`, stored in a dataset with its provenance and cost) and the
//! dataset's cost summary (`GET /v1/datasets/{id}/feedback`). See [`crate::learn::feedback`]
//! for what each kind means and costs.

use std::collections::BTreeMap;

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;

use super::error::{ApiError, ApiResult};
use super::extract::{Caller, JsonBody, PathId, PathKey};
use super::AppState;
use crate::learn::feedback::{parse_choice, Feedback, FeedbackKind, Label, LabelledRollout};
use crate::learn::rollout::DecisionRef;
use crate::store::feedback as store;
use crate::wire::{
    CreateFeedback, FeedbackCreated, FeedbackSummary, RoundCost, Trajectory, TrajectorySegment,
};

/// The owner a teacher's route asks for: none for a token of the write scope (a teacher
/// reviews rollouts that other tokens ran), the caller's own sessions otherwise.
fn owner_filter(caller: &super::auth::Principal) -> Option<&str> {
    (caller.scope < crate::store::tokens::Scope::Write).then_some(caller.token_id.as_str())
}

pub async fn trajectory(
    State(state): State<AppState>,
    PathKey(id): PathKey,
    Caller(caller): Caller,
) -> ApiResult<Json<Trajectory>> {
    let recorded = state
        .sessions
        .recorded(&state.db, &state.policies, &id, owner_filter(&caller), true)
        .await?;
    Ok(Json(view(id, &recorded)))
}

/// Ends a session where it stands (a rollout the client cut off at its horizon) and stores
/// its trajectory; a finished one is left as it is. Answers the trajectory.
pub async fn finish(
    State(state): State<AppState>,
    PathKey(id): PathKey,
    Caller(caller): Caller,
) -> ApiResult<Json<Trajectory>> {
    let owner = owner_filter(&caller);
    match state.sessions.finish(&state.db, &id, owner).await {
        Ok(()) | Err(crate::serving::Error::NotFound(_)) => {}
        Err(e) => return Err(e.into()),
    }
    let recorded = state
        .sessions
        .recorded(&state.db, &state.policies, &id, owner, true)
        .await?;
    Ok(Json(view(id, &recorded)))
}

/// The API's view of a recorded rollout.
fn view(id: String, r: &crate::serving::Recorded) -> Trajectory {
    let h = r.policy.policy.hierarchy();
    let t = &r.rollout;
    let segments: Vec<TrajectorySegment> = t
        .segments()
        .iter()
        .enumerate()
        .map(|(i, seg)| {
            let root = t.decision(seg.root).expect("a recorded root decision");
            TrajectorySegment {
                index: i,
                subgoal: h
                    .and_then(|h| crate::learn::feedback::choice_name(h, &root.frame, root.choice))
                    .map(str::to_string),
                root: seg.root,
                decisions: seg.decisions.clone(),
                returned_at: seg.returned_at,
            }
        })
        .collect();
    Trajectory {
        session_id: id,
        policy_id: r.policy.id,
        task: t.task.clone(),
        done: r.done,
        terminated: t.terminated,
        truncated: r.truncated,
        steps: t.view(h, &r.policy.config().schema),
        high_level: t.high_level(),
        segments,
    }
}

pub async fn create(
    State(state): State<AppState>,
    PathKey(id): PathKey,
    Caller(caller): Caller,
    JsonBody(body): JsonBody<CreateFeedback>,
) -> ApiResult<Response> {
    let kind = FeedbackKind::from_name(&body.kind).ok_or_else(|| {
        ApiError::invalid(
            "/kind",
            format!(
                "unknown kind {:?} (expected one of {})",
                body.kind,
                FeedbackKind::ALL.map(|k| k.name()).join(", ")
            ),
        )
    })?;
    if body.round < 0 {
        return Err(ApiError::invalid("/round", "must be zero or positive"));
    }
    let inspection = kind.is_inspection();
    let low = matches!(
        kind,
        FeedbackKind::LowLevelLabels | FeedbackKind::LowLevelInspection
    );
    match (&body.passed, inspection) {
        (None, true) => {
            return Err(ApiError::invalid(
                "/passed",
                "an inspection needs a verdict",
            ))
        }
        (Some(_), false) => {
            return Err(ApiError::invalid(
                "/passed",
                "only inspections take a verdict",
            ))
        }
        _ => {}
    }
    match (&body.labels, inspection) {
        (None, false) => return Err(ApiError::invalid("/labels", "give the labels")),
        (Some(_), true) => return Err(ApiError::invalid("/labels", "inspections take no labels")),
        _ => {}
    }
    match (body.segment, low) {
        (None, true) => {
            return Err(ApiError::invalid(
                "/segment",
                "low-level feedback names its segment",
            ))
        }
        (Some(_), false) => {
            return Err(ApiError::invalid(
                "/segment",
                "only low-level feedback is about a segment",
            ))
        }
        _ => {}
    }

    // The finished rollout: from this server, or from the database (after a restart, or
    // on another server). An unfinished one is refused.
    let recorded = state
        .sessions
        .recorded(
            &state.db,
            &state.policies,
            &id,
            owner_filter(&caller),
            false,
        )
        .await?;
    let (feedback, rollout, policy) = {
        let s = &recorded;
        if s.truncated {
            return Err(ApiError::conflict(format!(
                "session {id} ran past {} steps: its trajectory is incomplete",
                crate::serving::MAX_TRAJECTORY_STEPS
            )));
        }
        let labels = match &body.labels {
            None => Vec::new(),
            Some(ls) => {
                let Some(h) = s.policy.policy.hierarchy() else {
                    return Err(ApiError::invalid(
                        "/kind",
                        "labels are on call-stack decisions: the policy is not hierarchical",
                    ));
                };
                let mut out = Vec::with_capacity(ls.len());
                for (i, l) in ls.iter().enumerate() {
                    let at = DecisionRef {
                        step: l.step,
                        decision: l.decision,
                    };
                    let d = s.rollout.decision(at).ok_or_else(|| {
                        ApiError::invalid(
                            format!("/labels/{i}/decision"),
                            format!(
                                "the rollout has no decision {} at step {}",
                                l.decision, l.step
                            ),
                        )
                    })?;
                    let choice = parse_choice(h, &d.frame, l.choice.as_deref(), l.arg)
                        .map_err(|m| ApiError::invalid(format!("/labels/{i}/choice"), m))?;
                    out.push(Label { at, choice });
                }
                out
            }
        };
        let segment = body.segment.unwrap_or(0);
        let passed = body.passed.unwrap_or(false);
        let feedback = match kind {
            FeedbackKind::FullInspection => Feedback::FullInspection { passed },
            FeedbackKind::FullLabels => Feedback::FullLabels { labels },
            FeedbackKind::HighLevelLabels => Feedback::HighLevelLabels { labels },
            FeedbackKind::LowLevelLabels => Feedback::LowLevelLabels { segment, labels },
            FeedbackKind::LowLevelInspection => Feedback::LowLevelInspection { segment, passed },
        };
        if let Some(h) = s.policy.policy.hierarchy() {
            feedback.validate(&s.rollout, h)?;
        } else if low {
            return Err(ApiError::invalid(
                "/segment",
                "a flat policy's rollout has no segments",
            ));
        }
        (feedback, s.rollout.clone(), s.policy.clone())
    };

    let dataset = crate::store::datasets::get(&state.db.reader, body.dataset_id)
        .await?
        .ok_or_else(|| {
            ApiError::invalid("/dataset_id", format!("no dataset {}", body.dataset_id))
        })?;
    if dataset.schema != policy.config().schema {
        return Err(ApiError::invalid(
            "/dataset_id",
            format!(
                "dataset {} has another schema than policy {}",
                dataset.id, policy.id
            ),
        ));
    }
    let labelled_json = (!feedback.labels().is_empty()).then(|| {
        serde_json::to_string(&LabelledRollout {
            rollout,
            labels: feedback.labels().to_vec(),
            rewards: Vec::new(),
        })
        .expect("a labelled rollout serialises")
    });
    let cost = feedback.cost() as i64;
    let fingerprint = fingerprint(&body);
    let (fid, _, fresh) = store::insert(
        &state.db.writer,
        &store::NewFeedback {
            dataset_id: dataset.id,
            round: body.round,
            session_id: &id,
            policy_id: policy.id,
            kind,
            cost,
            passed: inspection.then_some(body.passed.unwrap_or(false)),
            segment: body.segment.map(|s| s as i64),
            labelled_json: labelled_json.as_deref(),
            fingerprint: &fingerprint,
        },
    )
    .await?;
    // Identical feedback repeated is stored once: the repeat answers the stored one, 200.
    let status = if fresh {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((
        status,
        [(
            header::LOCATION,
            format!("/v1/datasets/{}/feedback", dataset.id),
        )],
        Json(FeedbackCreated {
            id: fid,
            dataset_id: dataset.id,
            session_id: id,
            policy_id: policy.id,
            round: body.round,
            kind: kind.name().to_string(),
            cost,
            labels: feedback.labels().len(),
        }),
    )
        .into_response())
}

/// The natural key of a piece of feedback on a session: SHA-256 of the request as the server
/// read it (every field, in a fixed order, omitted ones as their defaults), hex.
fn fingerprint(body: &CreateFeedback) -> String {
    use sha2::{Digest, Sha256};
    let canonical = serde_json::to_vec(body).expect("a feedback request serialises");
    Sha256::digest(&canonical)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Cost by kind, overall and per round.
pub async fn summary(
    State(state): State<AppState>,
    PathId(dataset_id): PathId,
) -> ApiResult<Json<FeedbackSummary>> {
    crate::store::datasets::get(&state.db.reader, dataset_id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no dataset {dataset_id}")))?;
    let rows = store::summary(&state.db.reader, dataset_id).await?;
    let zero = || -> BTreeMap<String, i64> {
        FeedbackKind::ALL
            .iter()
            .map(|k| (k.name().to_string(), 0))
            .collect()
    };
    let (mut cost, mut count) = (zero(), zero());
    let mut rounds: BTreeMap<i64, BTreeMap<String, i64>> = BTreeMap::new();
    let (mut labels, mut inspections) = (0, 0);
    for (round, kind, n, c) in rows {
        *cost.get_mut(kind.name()).expect("every kind") += c;
        *count.get_mut(kind.name()).expect("every kind") += n;
        *rounds
            .entry(round)
            .or_insert_with(zero)
            .get_mut(kind.name())
            .expect("every kind") += c;
        if kind.is_inspection() {
            inspections += c;
        } else {
            labels += c;
        }
    }
    Ok(Json(FeedbackSummary {
        dataset_id,
        cost,
        count,
        labels,
        inspections,
        rounds: rounds
            .into_iter()
            .map(|(round, cost)| RoundCost { round, cost })
            .collect(),
    }))
}
