//! `/v1/datasets/{id}/traces`: upload (JSON or NDJSON, streamed, all or nothing), list, and
//! download as NDJSON; `/v1/traces/{id}`: delete one.
//!
//! The body streams into a parser on a blocking thread chunk by chunk; NDJSON lines are parsed,
//! validated against the dataset's schema and packed as they arrive. Nothing is written unless
//! every trace is valid; then all of them go in one transaction.

use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use futures::StreamExt;
use serde_json::json;
use tokio::sync::mpsc;

use super::error::{decode, json_error, ApiError, ApiResult};
use super::extract::{content_length, media_type, Pagination, PathId, Query};
use super::{datasets, AppState, Page};
use crate::domain::{Hierarchy, Schema, Trace, TraceSpec};
use crate::store::traces::{self as store, PackedTrace};
use crate::wire::{UploadTraces, Uploaded};

/// Media types taken as NDJSON.
pub const NDJSON_TYPES: [&str; 4] = [
    "application/x-ndjson",
    "application/ndjson",
    "application/jsonl",
    "application/jsonlines",
];

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Format {
    Json,
    Ndjson,
}

/// What every trace of an upload is checked against: the dataset's schema and, when the
/// dataset has one, the hierarchy its annotations must replay through.
pub struct Rules {
    pub schema: Schema,
    pub hierarchy: Option<Hierarchy>,
}

impl Rules {
    /// The dataset's rules (its stored hierarchy was validated against its schema when made).
    pub fn of(dataset: &crate::store::datasets::DatasetRow) -> ApiResult<Rules> {
        let hierarchy = dataset
            .hierarchy
            .clone()
            .map(|spec| Hierarchy::new(spec, &dataset.schema))
            .transpose()
            .map_err(|e| ApiError::internal(format!("dataset {}'s hierarchy: {e}", dataset.id)))?;
        Ok(Rules {
            schema: dataset.schema.clone(),
            hierarchy,
        })
    }
}

/// Validates one parsed trace; the pointer is put under `/traces/{index}`. An annotated trace
/// of a dataset with a hierarchy must replay through it: else the pointer names the step and
/// the decision (`/traces/{index}/annotation/{step}/{decision}`).
fn validate(spec: TraceSpec, rules: &Rules, index: usize) -> ApiResult<PackedTrace> {
    let under = format!("/traces/{index}");
    let trace = Trace::parse(spec, &rules.schema).map_err(|e| ApiError::from(e.under(&under)))?;
    if let (Some(h), true) = (&rules.hierarchy, trace.annotation().is_some()) {
        crate::policy::replay_annotation(h, &trace).map_err(|e| {
            let e = e.under(&under);
            let at = describe_decision(&e.pointer, &under);
            ApiError::invalid(
                e.pointer.clone(),
                format!(
                    "the annotation does not replay through the dataset's hierarchy{at}: {}",
                    e.message
                ),
            )
        })?;
    }
    Ok(PackedTrace::pack(&trace))
}

/// ` at step K, decision J` for a pointer `{under}/annotation/K/J` (what is known of it).
fn describe_decision(pointer: &str, under: &str) -> String {
    let mut parts = pointer
        .strip_prefix(under)
        .and_then(|p| p.strip_prefix("/annotation/"))
        .unwrap_or("")
        .split('/')
        .filter(|p| !p.is_empty());
    match (parts.next(), parts.next()) {
        (Some(k), Some(j)) => format!(" at step {k}, decision {j}"),
        (Some(k), None) => format!(" at step {k}"),
        _ => String::new(),
    }
}

/// Parses one NDJSON line (the `index`-th trace, on 1-based line `line`): exactly one trace
/// object, strictly (see [`super::error::decode`]); a second value on the line refuses it.
fn parse_line(text: &[u8], rules: &Rules, index: usize, line: usize) -> ApiResult<PackedTrace> {
    let spec: TraceSpec = decode(text).map_err(|(e, at)| {
        let err = if at.is_empty() && e.is_syntax() && e.to_string().starts_with("trailing") {
            ApiError::bad_request(format!(
                "line {line} holds more than one JSON value: one trace a line ({e})"
            ))
        } else {
            json_error(&e, format!("/traces/{index}{at}"))
        };
        // A syntax error has no field to point at, but the broken trace is known.
        let err = if err.pointer.is_none() {
            err.at(format!("/traces/{index}"))
        } else {
            err
        };
        err.with_extension("line", json!(line))
    })?;
    validate(spec, rules, index).map_err(|e| e.with_extension("line", json!(line)))
}

/// The blocking side of an upload: reads chunks until the channel closes.
fn parse_stream(
    format: Format,
    rules: Rules,
    mut chunks: mpsc::Receiver<bytes::Bytes>,
) -> ApiResult<Vec<PackedTrace>> {
    match format {
        Format::Json => {
            let mut buf = Vec::new();
            while let Some(c) = chunks.blocking_recv() {
                buf.extend_from_slice(&c);
            }
            let up: UploadTraces = super::error::parse_json(&buf)?;
            super::extract::require_object(&buf)?;
            drop(buf);
            up.traces
                .into_iter()
                .enumerate()
                .map(|(i, t)| validate(t, &rules, i))
                .collect()
        }
        Format::Ndjson => {
            let mut out = Vec::new();
            let mut pending: Vec<u8> = Vec::new();
            let mut line_no = 0usize;
            let handle = |line: &[u8], line_no: usize, out: &mut Vec<PackedTrace>| {
                let trimmed = line.trim_ascii();
                if trimmed.is_empty() {
                    return Ok(());
                }
                let index = out.len();
                out.push(parse_line(trimmed, &rules, index, line_no)?);
                Ok::<(), ApiError>(())
            };
            while let Some(chunk) = chunks.blocking_recv() {
                let mut rest: &[u8] = &chunk;
                while let Some(nl) = rest.iter().position(|&b| b == b'\n') {
                    line_no += 1;
                    if pending.is_empty() {
                        handle(&rest[..nl], line_no, &mut out)?;
                    } else {
                        pending.extend_from_slice(&rest[..nl]);
                        let line = std::mem::take(&mut pending);
                        handle(&line, line_no, &mut out)?;
                    }
                    rest = &rest[nl + 1..];
                }
                pending.extend_from_slice(rest);
            }
            if !pending.is_empty() {
                line_no += 1;
                handle(&pending, line_no, &mut out)?;
            }
            Ok(out)
        }
    }
}

pub async fn upload(
    State(state): State<AppState>,
    PathId(id): PathId,
    req: Request,
) -> ApiResult<Response> {
    let format = match media_type(req.headers()).as_deref() {
        Some("application/json") => Format::Json,
        Some(m) if NDJSON_TYPES.contains(&m) => Format::Ndjson,
        other => {
            return Err(ApiError::unsupported_media_type(format!(
                "send traces as application/json ({{\"traces\": [...]}}) or application/x-ndjson \
                 (one trace a line), not {}",
                other.unwrap_or("a body without Content-Type")
            )))
        }
    };
    let limit = state.config.max_upload_bytes;
    if content_length(req.headers()).is_some_and(|n| n > limit as u64) {
        return Err(ApiError::payload_too_large(limit));
    }
    let dataset = datasets::fetch(&state, id).await?;

    let (tx, rx) = mpsc::channel::<bytes::Bytes>(32);
    let rules = Rules::of(&dataset)?;
    let parser = tokio::task::spawn_blocking(move || parse_stream(format, rules, rx));
    let mut body = req.into_body().into_data_stream();
    let mut received = 0usize;
    let mut read_error = None;
    while let Some(chunk) = body.next().await {
        match chunk {
            Ok(c) => {
                received += c.len();
                if received > limit {
                    read_error = Some(ApiError::payload_too_large(limit));
                    break;
                }
                if tx.send(c).await.is_err() {
                    // The parser stopped at an invalid trace: its error is the answer.
                    break;
                }
            }
            Err(e) => {
                read_error = Some(ApiError::bad_request(format!(
                    "reading the body failed: {e}"
                )));
                break;
            }
        }
    }
    drop(tx);
    let parsed = parser.await.map_err(ApiError::internal)?;
    if let Some(e) = read_error {
        return Err(e);
    }
    let packed = parsed?;
    if packed.is_empty() {
        return Err(ApiError::invalid("/traces", "the upload holds no trace"));
    }

    let steps: i64 = packed.iter().map(|p| p.steps).sum();
    let annotated = packed.iter().filter(|p| p.annotation.is_some()).count() as i64;
    let now = crate::store::now_ms();
    let mut wtx = state.db.write().await?;
    // The dataset's row first: deleted while the body streamed in, the upload goes nowhere.
    let live =
        crate::store::datasets::add_counts(&mut *wtx, id, packed.len() as i64, steps, annotated)
            .await?;
    if !live {
        return Err(ApiError::not_found(format!("no dataset {id}")));
    }
    let mut ids = Vec::with_capacity(packed.len());
    for p in &packed {
        ids.push(store::insert(&mut *wtx, id, p, now).await?);
    }
    wtx.commit().await?;
    state.telemetry.traces_uploaded.inc_by(ids.len() as u64);
    state.telemetry.steps_uploaded.inc_by(steps as u64);
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, format!("/v1/datasets/{id}/traces"))],
        Json(Uploaded {
            inserted: ids.len(),
            steps,
            trace_ids: ids,
        }),
    )
        .into_response())
}

pub async fn list(
    State(state): State<AppState>,
    PathId(id): PathId,
    Query(p): Query<Pagination>,
) -> ApiResult<Json<Page<store::TraceSummary>>> {
    let (after, limit) = p.bounds()?;
    datasets::fetch(&state, id).await?;
    let rows = store::list(&state.db.reader, id, after, limit + 1).await?;
    Ok(Json(Page::from_rows(rows, limit, |t| t.id)))
}

/// Deletes one trace (204) and takes it off its dataset's counts. 404 when there is no such
/// trace; 409 while a job on its dataset is queued or running (cancel it first). Policies
/// trained on it keep serving: a policy holds its weights, not its traces.
pub async fn remove(State(state): State<AppState>, PathId(id): PathId) -> ApiResult<Response> {
    let mut tx = state.db.write().await?;
    let gone = || ApiError::not_found(format!("no trace {id}"));
    let meta = store::meta(&mut *tx, id).await?.ok_or_else(gone)?;
    // The dataset's row first (its lock on PostgreSQL), then the jobs, then the trace (deleted
    // by another request meanwhile: 404); every early return drops `tx`, which rolls back.
    let counted = crate::store::datasets::count_deletion(
        &mut *tx,
        meta.dataset_id,
        meta.steps,
        meta.annotated,
    )
    .await?;
    if !counted {
        return Err(gone());
    }
    datasets::refuse_while_training(&mut tx, meta.dataset_id).await?;
    if !store::delete(&mut *tx, id).await? {
        return Err(gone());
    }
    tx.commit().await?;
    Ok(StatusCode::NO_CONTENT.into_response())
}

/// Rows read per page while streaming a download.
const DOWNLOAD_PAGE: i64 = 200;

/// The whole dataset as NDJSON, one trace a line, in upload order: the same text `hilt gen`
/// writes, so an upload round-trips exactly.
pub async fn download(State(state): State<AppState>, PathId(id): PathId) -> ApiResult<Response> {
    let dataset = datasets::fetch(&state, id).await?;
    let reader = state.db.reader.clone();
    let schema = dataset.schema;
    let stream = futures::stream::try_unfold(Some(0i64), move |cursor| {
        let reader = reader.clone();
        let schema = schema.clone();
        async move {
            let Some(after) = cursor else {
                return Ok::<_, std::io::Error>(None);
            };
            let rows = store::fetch_packed(&reader, id, after, DOWNLOAD_PAGE)
                .await
                .map_err(std::io::Error::other)?;
            if rows.is_empty() {
                return Ok(None);
            }
            let next = (rows.len() as i64 == DOWNLOAD_PAGE)
                .then(|| rows.last().map(|r| r.0))
                .flatten();
            let mut out = Vec::new();
            for (_, p) in &rows {
                let spec = p.to_spec(&schema).map_err(std::io::Error::other)?;
                serde_json::to_writer(&mut out, &spec).map_err(std::io::Error::other)?;
                out.push(b'\n');
            }
            Ok(Some((bytes::Bytes::from(out), next)))
        }
    });
    Ok((
        StatusCode::OK,
        [
            (header::CONTENT_TYPE, "application/x-ndjson".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"dataset-{id}.ndjson\""),
            ),
        ],
        Body::from_stream(stream),
    )
        .into_response())
}

/// Traces of a request body (`{"traces": [...]}` in evaluate), validated against `schema`.
pub fn parse_inline(specs: Vec<TraceSpec>, schema: &Schema) -> ApiResult<Vec<Trace>> {
    specs
        .into_iter()
        .enumerate()
        .map(|(i, spec)| {
            Trace::parse(spec, schema).map_err(|e| e.under(&format!("/traces/{i}")).into())
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::bubblesort;

    fn feed(format: Format, parts: Vec<&[u8]>) -> ApiResult<Vec<PackedTrace>> {
        feed_with(format, parts_rules(None), parts)
    }

    fn parts_rules(hierarchy: Option<Hierarchy>) -> Rules {
        Rules {
            schema: bubblesort::schema(),
            hierarchy,
        }
    }

    fn feed_with(format: Format, rules: Rules, parts: Vec<&[u8]>) -> ApiResult<Vec<PackedTrace>> {
        let (tx, rx) = mpsc::channel(parts.len().max(1));
        for p in parts {
            tx.try_send(bytes::Bytes::copy_from_slice(p)).unwrap();
        }
        drop(tx);
        parse_stream(format, rules, rx)
    }

    #[test]
    fn an_annotation_the_hierarchy_cannot_replay_names_the_trace_step_and_decision() {
        let schema = bubblesort::schema();
        let h = Hierarchy::new(bubblesort::hierarchy_spec(), &schema).unwrap();
        let good = bubblesort::generate(1, 1)[0].to_spec(&schema);
        let mut bad = bubblesort::generate(1, 2)[0].to_spec(&schema);
        // The root calls a procedure that is not among its callees.
        let ann = bad.annotation.as_mut().unwrap();
        let first = ann[0].iter().position(Option::is_some).unwrap();
        ann[0][first] = Some(crate::domain::DecisionSpec::Call(
            "no_such_procedure".into(),
        ));
        let text = format!(
            "{}\n{}\n",
            serde_json::to_string(&good).unwrap(),
            serde_json::to_string(&bad).unwrap()
        );
        let e = feed_with(
            Format::Ndjson,
            parts_rules(Some(h.clone())),
            vec![text.as_bytes()],
        )
        .unwrap_err();
        assert_eq!(e.status, StatusCode::UNPROCESSABLE_ENTITY);
        assert_eq!(
            e.pointer.as_deref(),
            Some(format!("/traces/1/annotation/0/{first}").as_str())
        );
        assert!(
            e.detail.contains(&format!("step 0, decision {first}")),
            "{}",
            e.detail
        );
        assert_eq!(e.extensions["line"], 2);
        // Without a hierarchy the same upload goes in; unannotated traces need none.
        assert_eq!(
            feed(Format::Ndjson, vec![text.as_bytes()]).unwrap().len(),
            2
        );
        let plain = serde_json::to_string(
            &bubblesort::generate(1, 3)[0]
                .without_annotation()
                .to_spec(&schema),
        )
        .unwrap();
        assert_eq!(
            feed_with(Format::Ndjson, parts_rules(Some(h)), vec![plain.as_bytes()])
                .unwrap()
                .len(),
            1
        );
    }

    #[test]
    fn ndjson_lines_split_across_chunks_parse_in_order() {
        let schema = bubblesort::schema();
        let traces = bubblesort::generate(3, 9);
        let mut text = String::new();
        for t in &traces {
            text.push_str(&serde_json::to_string(&t.to_spec(&schema)).unwrap());
            text.push('\n');
        }
        let bytes = text.as_bytes();
        let parts: Vec<&[u8]> = bytes.chunks(777).collect();
        let packed = feed(Format::Ndjson, parts).unwrap();
        assert_eq!(packed.len(), 3);
        for (p, t) in packed.iter().zip(&traces) {
            assert_eq!(&p.to_trace(&schema).unwrap(), t);
        }
    }

    #[test]
    fn a_bad_observation_in_ndjson_names_the_trace_step_and_line() {
        let schema = bubblesort::schema();
        let good = serde_json::to_string(&bubblesort::generate(1, 1)[0].to_spec(&schema)).unwrap();
        let mut bad = bubblesort::generate(1, 2)[0].to_spec(&schema);
        bad.steps[4].observation.pop();
        let bad = serde_json::to_string(&bad).unwrap();
        let text = format!("{good}\n\n{bad}\n");
        let e = feed(Format::Ndjson, vec![text.as_bytes()]).unwrap_err();
        assert_eq!(e.pointer.as_deref(), Some("/traces/1/steps/4/observation"));
        assert_eq!(e.extensions["line"], 3);
    }

    #[test]
    fn a_json_upload_with_a_wrong_type_points_into_the_traces() {
        let e = feed(
            Format::Json,
            vec![br#"{"traces":[{"task":[1],"steps":[{"observation":"x","action":null}]}]}"#],
        )
        .unwrap_err();
        assert_eq!(e.status, StatusCode::UNPROCESSABLE_ENTITY);
        assert_eq!(e.pointer.as_deref(), Some("/traces/0/steps/0/observation"));
    }
}
