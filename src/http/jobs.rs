//! `/v1/jobs`: queue a training job, follow it (get, list, SSE events) and cancel it.

use std::convert::Infallible;
use std::time::Duration;

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::json;

use super::error::{ApiError, ApiResult};
use super::extract::{Caller, JsonBody, Pagination, PathId, Query};
use super::{AppState, Page};
use crate::domain::{Hierarchy, HierarchySpec};
use crate::envs;
use crate::jobs::{thin, History};
use crate::learn::{Algorithm, MemoryRefusal, Progress, TrainConfig};
use crate::store::jobs::{self as q, CancelOutcome, JobRow, JobStatus};
use crate::store::{from_json, rfc3339};
use crate::wire::{CreateJob, Job, JobAttempt, JobEvent, WarmStart};

/// The one validation of a training config ([`TrainConfig::validate`]), pointed under `/config`.
fn check_config(c: &TrainConfig, algorithm: Algorithm) -> ApiResult<()> {
    c.validate(algorithm)
        .map_err(|e| ApiError::invalid(format!("/config{}", e.pointer), e.message))
}

/// The last progress the job stored (a finished job's carries its training fit).
fn stored_progress(job: &JobRow) -> Option<Progress> {
    job.progress_json
        .as_deref()
        .and_then(|t| serde_json::from_str::<Progress>(t).ok())
}

/// The job's progress object: the last reported one, or zeros before the first report.
fn progress_json(job: &JobRow, live: Option<Progress>) -> crate::wire::Progress {
    match live.or_else(|| stored_progress(job)) {
        Some(p) => p.into(),
        None => {
            let total = serde_json::from_str::<TrainConfig>(&job.config_json)
                .map(|c| c.steps)
                .unwrap_or(0);
            crate::wire::Progress::zero(total)
        }
    }
}

pub fn to_json(job: &JobRow, live: Option<Progress>) -> ApiResult<Job> {
    let config: TrainConfig = from_json(&job.config_json, "job config")?;
    let hierarchy: Option<HierarchySpec> = job
        .hierarchy_json
        .as_deref()
        .map(|t| from_json(t, "job hierarchy"))
        .transpose()?;
    Ok(Job {
        id: job.id,
        dataset_id: job.dataset_id,
        algorithm: job.algorithm.clone(),
        status: job.status,
        progress: progress_json(job, live),
        policy_id: job.policy_id,
        error: job.error.clone(),
        attempt: job.attempt,
        max_attempts: job.max_attempts,
        failed_attempts: job.failed_attempts,
        retry_at: job.run_after.map(rfc3339),
        resumed_from_step: job.resumed_from_step,
        checkpoint_step: job.checkpoint_step,
        cancel_requested: job.cancel_requested,
        warm_start: job
            .warm_start_policy_id
            .map(|policy_id| WarmStart { policy_id }),
        config,
        hierarchy,
        created_at: rfc3339(job.created_at),
        started_at: job.started_at.map(rfc3339),
        finished_at: job.finished_at.map(rfc3339),
        heartbeat_at: job.heartbeat_at.map(rfc3339),
        training_fit: stored_progress(job).and_then(|p| p.training_fit),
        selection: stored_progress(job).and_then(|p| p.selection),
        attempts: None,
    })
}

/// What an algorithm that learns from recorded sessions' rewards (hg-dagger-q) needs at
/// submit: rollouts that fit the hierarchy, and high-level labels for its meta-controller
/// (annotated traces or the teacher's labels); experience alone trains no meta-controller.
async fn check_experience(
    state: &AppState,
    config: &TrainConfig,
    algorithm: Algorithm,
    dataset: &crate::store::datasets::DatasetRow,
    h: &Hierarchy,
) -> ApiResult<()> {
    use crate::learn::hgq::job::{check_rollouts, Shape};
    let shape = Shape::of(h).map_err(|e| ApiError::from(e.under("/hierarchy")))?;
    let rollouts = crate::store::experience::training_rollouts(
        &state.db.reader,
        dataset.id,
        config.feedback_rounds.as_deref(),
    )
    .await?;
    if let Err(i) = check_rollouts(&shape, &dataset.schema, &rollouts) {
        return Err(ApiError::invalid(
            "/hierarchy",
            format!(
                "recorded rollout {i} of dataset {} (experience or feedback, which {} trains \
                 on) does not fit this hierarchy: it was recorded on a policy of another one",
                dataset.id,
                algorithm.name()
            ),
        ));
    }
    if dataset.annotated_count == 0 && rollouts.iter().all(|l| l.labels.is_empty()) {
        let experience = rollouts.iter().map(|l| l.rewards.len()).sum::<usize>();
        return Err(ApiError::invalid(
            "/dataset_id",
            format!(
                "{} trains its meta-controller on high-level labels, and dataset {} has none: \
                 no annotated traces and no labelled rollouts ({experience} transitions of \
                 experience alone do not say which option to choose); upload annotated \
                 demonstrations or give high-level feedback first",
                algorithm.name(),
                dataset.id
            ),
        ));
    }
    Ok(())
}

pub async fn create(
    State(state): State<AppState>,
    JsonBody(body): JsonBody<CreateJob>,
) -> ApiResult<Response> {
    let algorithm: Algorithm = body
        .algorithm
        .parse()
        .map_err(|e: String| ApiError::invalid("/algorithm", e))?;
    let config: TrainConfig = body.config.unwrap_or_default();
    check_config(&config, algorithm)?;
    let dataset = crate::store::datasets::get(&state.db.reader, body.dataset_id)
        .await?
        .ok_or_else(|| {
            ApiError::invalid("/dataset_id", format!("no dataset {}", body.dataset_id))
        })?;
    if let Some(r) = &config.relabel {
        r.check_schema(&dataset.schema).map_err(|e| {
            ApiError::invalid(
                format!("/config/relabel{}", e.pointer),
                format!("dataset {}: {}", dataset.id, e.message),
            )
        })?;
    }
    if dataset.trace_count == 0 {
        return Err(ApiError::conflict(format!(
            "dataset {} has no traces yet: upload some first",
            dataset.id
        )));
    }
    // A model selection needs demos to hold out (config.select); images need an invariance.
    let n_traces = usize::try_from(dataset.trace_count).unwrap_or(0);
    config
        .check_traces(n_traces)
        .and_then(|()| config.check_images(&dataset.schema, n_traces))
        .map_err(|e| ApiError::invalid(format!("/config{}", e.pointer), e.message))?;
    if body.warm_start.is_some() && config.select.is_some() {
        return Err(ApiError::invalid(
            "/config/select",
            "a warm-started job trains its policy's model: it has no model to select (drop \
             warm_start or config.select)",
        ));
    }
    let spec: Option<HierarchySpec> = match (body.hierarchy, body.preset) {
        (Some(_), Some(_)) => {
            return Err(ApiError::invalid(
                "/preset",
                "give either a hierarchy or a preset, not both",
            ))
        }
        (None, Some(p)) => Some(
            envs::get(&p)
                .ok_or_else(|| super::datasets::unknown_preset(&serde_json::Value::String(p)))?
                .hierarchy_spec(),
        ),
        (Some(spec), None) => Some(spec),
        // A dataset given a hierarchy lends it to the jobs that need one and name none.
        (None, None) if algorithm.needs_hierarchy() => dataset.hierarchy.clone(),
        (None, None) => None,
    };
    let hierarchy = match spec.clone() {
        Some(spec) => Some(
            Hierarchy::new(spec, &dataset.schema)
                .map_err(|e| ApiError::from(e.under("/hierarchy")))?,
        ),
        None if algorithm.needs_hierarchy() => {
            return Err(ApiError::invalid(
                "/hierarchy",
                format!(
                    "{} needs a hierarchy: give one, or preset {} (or create the dataset with \
                     one, which its jobs then inherit)",
                    algorithm.name(),
                    envs::quoted_names()
                ),
            ))
        }
        None => None,
    };
    algorithm
        .module()
        .check_job(config.validation_split, hierarchy.as_ref())
        .map_err(ApiError::from)?;
    check_memory(&state, &config, algorithm, &dataset, hierarchy.as_ref()).await?;
    if let (Some(h), true) = (&hierarchy, algorithm.module().learns_experience()) {
        check_experience(&state, &config, algorithm, &dataset, h).await?;
    }
    if let (Some(h), true) = (&hierarchy, algorithm.learns_labels()) {
        let labelled = crate::store::feedback::labelled(
            &state.db.reader,
            dataset.id,
            config.feedback_rounds.as_deref(),
        )
        .await?;
        if let Err(i) = crate::learn::check_labelled(h, &dataset.schema, &labelled) {
            return Err(ApiError::invalid(
                "/hierarchy",
                format!(
                    "labelled rollout {i} of dataset {} (the teacher's feedback, which {} \
                     trains on) does not fit this hierarchy: it was given on a policy of \
                     another one",
                    dataset.id,
                    algorithm.name()
                ),
            ));
        }
    }
    // Annotated traces the job will train on must fit the hierarchy.
    if let Some(h) = hierarchy {
        if dataset.annotated_count > 0 {
            check_annotations(&state, dataset.id, &dataset.schema, h, config.max_traces).await?;
        }
    }

    if let Some(ws) = &body.warm_start {
        check_warm_start(
            &state,
            ws.policy_id,
            algorithm,
            &dataset.schema,
            spec.as_ref(),
        )
        .await?;
    }

    let config_json = serde_json::to_string(&config).expect("a config serialises");
    let hierarchy_json = spec.map(|s| serde_json::to_string(&s).expect("a hierarchy serialises"));
    // Checked against the dataset as it was read above; queued only if that still holds. The
    // transaction takes the dataset's row first (SQLite's writer is exclusive; PostgreSQL
    // locks the row), so a delete of the dataset or of one of its traces commits either
    // before (and the job is refused here) or after (and sees the job: 409).
    let mut tx = state.db.write().await?;
    match crate::store::datasets::lock_for_job(&mut *tx, dataset.id).await? {
        None => {
            return Err(ApiError::invalid(
                "/dataset_id",
                format!("no dataset {}", dataset.id),
            ))
        }
        Some(deletions) if deletions != dataset.deletions => {
            return Err(ApiError::conflict(format!(
                "traces of dataset {} were deleted while the job was being checked: submit it \
                 again",
                dataset.id
            )))
        }
        Some(_) => {}
    }
    let job = q::insert(
        &mut *tx,
        &q::NewJob {
            dataset_id: dataset.id,
            algorithm: algorithm.name(),
            hierarchy_json: hierarchy_json.as_deref(),
            config_json: &config_json,
            max_attempts: i64::from(state.config.max_attempts),
            warm_start_policy_id: body.warm_start.as_ref().map(|w| w.policy_id),
        },
    )
    .await?;
    tx.commit().await?;
    state.jobs.notify_queued();
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, format!("/v1/jobs/{}", job.id))],
        Json(to_json(&job, None)?),
    )
        .into_response())
}

/// The job's estimated peak memory must fit a worker's memory limit
/// ([`TrainConfig::check_memory`]): refused at submit rather than aborting its worker.
async fn check_memory(
    state: &AppState,
    config: &TrainConfig,
    algorithm: Algorithm,
    dataset: &crate::store::datasets::DatasetRow,
    hierarchy: Option<&Hierarchy>,
) -> ApiResult<()> {
    let Some(limit) = state.config.worker_memory else {
        return Ok(());
    };
    let max_traces = config.max_traces.map_or(i64::MAX, |m| m as i64);
    let lengths = q::trace_lengths(
        &state.db.reader,
        dataset.id,
        TrainConfig::OBJECTIVE_CHUNK as i64,
        max_traces,
    )
    .await?;
    match config.check_memory(algorithm, &dataset.schema, hierarchy, &lengths, limit) {
        Ok(_) => Ok(()),
        Err(MemoryRefusal::Config(e)) => Err(ApiError::invalid(
            format!("/config{}", e.pointer),
            e.message,
        )),
        Err(MemoryRefusal::Dataset(m)) => Err(ApiError::invalid(
            "/dataset_id",
            format!("dataset {}: {m}", dataset.id),
        )),
    }
}

/// A warm start must come from a policy of the same algorithm, schema and hierarchy: its
/// weights initialise the new model.
async fn check_warm_start(
    state: &AppState,
    policy_id: i64,
    algorithm: Algorithm,
    schema: &crate::domain::Schema,
    spec: Option<&HierarchySpec>,
) -> ApiResult<()> {
    let pointer = "/warm_start/policy_id";
    let row = crate::store::policies::get(&state.db.reader, policy_id)
        .await?
        .ok_or_else(|| ApiError::invalid(pointer, format!("no policy {policy_id}")))?;
    let config: crate::learn::PolicyConfig = from_json(&row.config_json, "policy config")?;
    if config.algorithm != algorithm {
        return Err(ApiError::invalid(
            pointer,
            format!(
                "policy {policy_id} was trained with {}, the job asks for {}",
                config.algorithm.name(),
                algorithm.name()
            ),
        ));
    }
    if config.schema != *schema || config.hierarchy.as_ref() != spec {
        return Err(ApiError::invalid(
            pointer,
            format!("policy {policy_id} has another schema or hierarchy than this job"),
        ));
    }
    Ok(())
}

async fn check_annotations(
    state: &AppState,
    dataset_id: i64,
    schema: &crate::domain::Schema,
    h: Hierarchy,
    max_traces: Option<usize>,
) -> ApiResult<()> {
    let rows = crate::store::traces::fetch_packed(
        &state.db.reader,
        dataset_id,
        0,
        max_traces.map(|m| m as i64).unwrap_or(i64::MAX),
    )
    .await?;
    let schema = schema.clone();
    tokio::task::spawn_blocking(move || {
        // Every annotated trace that does not replay is named, not just the first.
        let mut misfits = Vec::new();
        for (index, (trace_id, packed)) in rows.iter().enumerate() {
            if packed.annotation.is_none() {
                continue;
            }
            let trace = packed.to_trace(&schema)?;
            if let Err(e) = crate::policy::replay_annotation(&h, &trace) {
                misfits.push((*trace_id, index, e));
            }
        }
        let Some((first_id, first_index, first)) = misfits.first() else {
            return Ok(());
        };
        let ids: Vec<String> = misfits.iter().map(|(id, ..)| id.to_string()).collect();
        Err(ApiError::invalid(
            "/hierarchy",
            format!(
                "{} trace(s) have an annotation the hierarchy cannot replay (ids {}); the first, \
                 trace {first_id} (number {first_index} of the dataset): {}: {}",
                misfits.len(),
                ids.join(", "),
                first.pointer,
                first.message
            ),
        )
        .with_extension("trace_id", json!(first_id))
        .with_extension("trace_pointer", json!(first.pointer))
        .with_extension(
            "traces",
            json!(misfits
                .iter()
                .map(
                    |(id, _, e)| json!({"trace_id": id, "pointer": e.pointer, "detail": e.message})
                )
                .collect::<Vec<_>>()),
        ))
    })
    .await
    .map_err(ApiError::internal)?
}

pub async fn list(
    State(state): State<AppState>,
    Query(p): Query<Pagination>,
) -> ApiResult<Json<Page<Job>>> {
    let (after, limit) = p.bounds()?;
    let status = match p.status.as_deref() {
        None => None,
        Some(s) => Some(JobStatus::parse(s).ok_or_else(|| {
            ApiError::bad_request(format!(
                "status must be queued, running, succeeded, failed or cancelled, not {s:?}"
            ))
            .with_extension("parameter", json!("status"))
        })?),
    };
    let rows = q::list(&state.db.reader, after, limit + 1, p.dataset_id, status).await?;
    let rows = rows
        .iter()
        .map(|j| to_json(j, state.jobs.live_progress(j.id)))
        .collect::<ApiResult<Vec<_>>>()?;
    Ok(Json(Page::from_rows(rows, limit, |j| j.id)))
}

async fn fetch(state: &AppState, id: i64) -> ApiResult<JobRow> {
    q::get(&state.db.reader, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no job {id}")))
}

/// One job, with the history of its attempts (where each resumed from and how it ended).
pub async fn get_one(State(state): State<AppState>, PathId(id): PathId) -> ApiResult<Json<Job>> {
    let job = fetch(&state, id).await?;
    let attempts = q::attempts(&state.db.reader, id).await?;
    let mut body = to_json(&job, live_if_running(&state, &job))?;
    body.attempts = Some(
        attempts
            .iter()
            .map(|a| JobAttempt {
                attempt: a.attempt,
                worker_id: a.worker_id.clone(),
                started_at: rfc3339(a.started_at),
                resumed_from_step: a.resumed_from_step,
                ended_at: a.ended_at.map(rfc3339),
                outcome: a.outcome.clone(),
                error: a.error.clone(),
            })
            .collect(),
    );
    Ok(Json(body))
}

fn live_if_running(state: &AppState, job: &JobRow) -> Option<Progress> {
    (job.status == JobStatus::Running)
        .then(|| state.jobs.live_progress(job.id))
        .flatten()
}

/// Cancels a queued job at once, or asks a running one to stop at its next step (202).
/// A job that has ended is a 409.
pub async fn cancel(State(state): State<AppState>, PathId(id): PathId) -> ApiResult<Response> {
    let mut tx = state.db.write().await?;
    let outcome = q::request_cancel(&mut tx, id).await?;
    tx.commit().await?;
    let code = match outcome {
        CancelOutcome::NotFound => return Err(ApiError::not_found(format!("no job {id}"))),
        CancelOutcome::AlreadyEnded(s) => {
            return Err(
                ApiError::conflict(format!("job {id} has already {}", s.as_str()))
                    .with_extension("job_status", json!(s)),
            )
        }
        CancelOutcome::Cancelled => StatusCode::OK,
        CancelOutcome::Requested => {
            state.jobs.cancel_running(id);
            StatusCode::ACCEPTED
        }
    };
    let job = fetch(&state, id).await?;
    Ok((code, Json(to_json(&job, None)?)).into_response())
}

/// One server-sent event.
fn sse(ev: JobEvent) -> Event {
    Event::default().event(ev.name()).data(ev.data())
}

/// How often a stream re-reads the job when nothing wakes it.
const EVENTS_POLL: Duration = Duration::from_secs(1);

/// Server-sent events: `history` first (the job's stored curve, at most
/// [`History::CAPACITY`] reports, so a late subscriber draws the run from its start), `status` when the status changes, `progress` on
/// every report while running, and a last `end` event with the final job when it has ended.
pub async fn events(
    State(state): State<AppState>,
    PathId(id): PathId,
    Caller(caller): Caller,
) -> ApiResult<Response> {
    let job = fetch(&state, id).await?;
    let check_every = super::revocation_check(&state.config);
    let rx = state.jobs.subscribe(id);
    let stored = q::progress_history(&state.db.reader, id).await?;
    let history = thin(&stored, History::CAPACITY);
    struct S {
        state: AppState,
        id: i64,
        rx: tokio::sync::watch::Receiver<u64>,
        first: Option<JobRow>,
        /// Progress reports as JSON, until sent.
        history: Option<Vec<String>>,
        last_status: Option<JobStatus>,
        last_step: Option<usize>,
        ended: bool,
        live: bool,
        /// The token that opened the stream, looked at again every `check_every`: once it
        /// is revoked the stream says so in an `error` event and ends.
        token: String,
        checked: std::time::Instant,
    }
    let init = S {
        state,
        id,
        rx,
        first: Some(job),
        history: Some(history),
        last_status: None,
        last_step: None,
        ended: false,
        live: true,
        token: caller.token_id,
        checked: std::time::Instant::now(),
    };
    let stream = futures::stream::unfold(init, move |mut s| async move {
        if s.ended {
            return None;
        }
        // First, always: the progress so far (empty for a job that never ran).
        if let Some(history) = s.history.take() {
            let data = format!("[{}]", history.join(","));
            return Some((Ok(Event::default().event("history").data(data)), s));
        }
        loop {
            if s.checked.elapsed() >= check_every {
                s.checked = std::time::Instant::now();
                if !matches!(s.state.auth.is_live(&s.token).await, Ok(true)) {
                    s.ended = true;
                    let ev = sse(JobEvent::Error("the stream's token was revoked".into()));
                    return Some((Ok::<_, Infallible>(ev), s));
                }
            }
            let job = match s.first.take() {
                Some(j) => j,
                None => {
                    if s.live {
                        if let Ok(Err(_)) = tokio::time::timeout(EVENTS_POLL, s.rx.changed()).await
                        {
                            s.live = false;
                        }
                    } else {
                        tokio::time::sleep(EVENTS_POLL).await;
                    }
                    match q::get(&s.state.db.reader, s.id).await {
                        Ok(Some(j)) => j,
                        Ok(None) | Err(_) => {
                            s.ended = true;
                            let ev = sse(JobEvent::Error("the job can no longer be read".into()));
                            return Some((Ok::<_, Infallible>(ev), s));
                        }
                    }
                }
            };
            let live = live_if_running(&s.state, &job);
            let step = live.as_ref().map(|p| p.step).or_else(|| {
                job.progress_json
                    .as_deref()
                    .and_then(|t| serde_json::from_str::<Progress>(t).ok())
                    .map(|p| p.step)
            });
            let body = match to_json(&job, live) {
                Ok(v) => v,
                Err(_) => continue,
            };
            if job.status.is_terminal() {
                s.ended = true;
                let ev = sse(JobEvent::End(Box::new(body)));
                return Some((Ok(ev), s));
            }
            if s.last_status != Some(job.status) {
                s.last_status = Some(job.status);
                s.last_step = step;
                let ev = sse(JobEvent::Status(Box::new(body)));
                return Some((Ok(ev), s));
            }
            // Only forward: as a run ends, its live progress is gone before its status changes
            // and the stored one (the last heartbeat's) can be a little older.
            if step.is_some() && step > s.last_step {
                s.last_step = step;
                let ev = sse(JobEvent::Progress(body.progress));
                return Some((Ok(ev), s));
            }
        }
    });
    Ok((
        [(header::CACHE_CONTROL, "no-cache")],
        Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))),
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_checks_name_the_field() {
        let mut c = TrainConfig::default();
        assert!(check_config(&c, Algorithm::Hvil).is_ok());
        c.validation_split = 1.0;
        assert_eq!(
            check_config(&c, Algorithm::Hvil)
                .unwrap_err()
                .pointer
                .as_deref(),
            Some("/config/validation_split")
        );
        let c = TrainConfig {
            batch_size: 0,
            ..TrainConfig::default()
        };
        assert_eq!(
            check_config(&c, Algorithm::Hvil)
                .unwrap_err()
                .pointer
                .as_deref(),
            Some("/config/batch_size")
        );
    }
}
