//! `/v1/datasets`: create, list, get, delete.

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::Value;

use super::error::{pointer_of, ApiError, ApiResult};
use super::extract::{JsonBody, Pagination, PathId, Query};
use super::{AppState, Page};
use crate::domain::{Hierarchy, HierarchySpec, Schema, SchemaSpec};
use crate::envs;
use crate::store::datasets::{self, DatasetRow};
use crate::store::rfc3339;
use crate::wire::{Dataset, DatasetHierarchy};

pub const MAX_NAME_CHARS: usize = 200;

pub fn to_json(d: &DatasetRow) -> Dataset {
    Dataset {
        id: d.id,
        name: d.name.clone(),
        schema: d.schema.clone(),
        trace_count: d.trace_count,
        step_count: d.step_count,
        annotated_count: d.annotated_count,
        created_at: rfc3339(d.created_at),
        preset: envs::with_schema(&d.schema).map(|e| e.name().to_string()),
        hierarchy: d.hierarchy.clone(),
    }
}

/// What `POST /v1/datasets` asks for.
#[derive(Debug)]
struct NewDataset {
    name: String,
    schema: Schema,
    hierarchy: Option<HierarchySpec>,
}

/// Reads the optional `"hierarchy"` ([`DatasetHierarchy`]): a hierarchy object, or a preset's
/// name for that environment's hierarchy; validated against the dataset's schema (pointers
/// under `/hierarchy`).
fn parse_hierarchy(value: Value, schema: &Schema) -> ApiResult<HierarchySpec> {
    let spec = match value {
        Value::String(preset) => DatasetHierarchy::Preset(preset.clone())
            .spec()
            .ok_or_else(|| unknown_preset(&Value::String(preset)).at("/hierarchy"))?,
        other => serde_path_to_error::deserialize(super::strict::Strict(other)).map_err(|e| {
            ApiError::invalid(
                format!("/hierarchy{}", pointer_of(e.path())),
                e.inner().to_string(),
            )
        })?,
    };
    Hierarchy::new(spec.clone(), schema).map_err(|e| ApiError::from(e.under("/hierarchy")))?;
    Ok(spec)
}

/// Reads `{name, observation_dim, actions, task_dim}` or `{name, preset}` (the schema of the
/// registry's environment of that name), either with an optional `hierarchy`.
fn parse_create(body: Value) -> ApiResult<NewDataset> {
    let Value::Object(mut o) = body else {
        return Err(ApiError::invalid("", "the body must be a JSON object"));
    };
    let name = match o.remove("name") {
        Some(Value::String(s)) => s,
        Some(_) => return Err(ApiError::invalid("/name", "must be a string")),
        None => return Err(ApiError::invalid("/name", "a dataset needs a name")),
    };
    let trimmed = name.trim();
    if trimmed.is_empty() || trimmed.chars().count() > MAX_NAME_CHARS {
        return Err(ApiError::invalid(
            "/name",
            format!("must have 1 to {MAX_NAME_CHARS} characters"),
        ));
    }
    let hierarchy = o.remove("hierarchy");
    let schema = match o.remove("preset") {
        Some(preset) => {
            let env = preset_env(&preset)?;
            if let Some(k) = o.keys().next() {
                return Err(ApiError::invalid(
                    format!("/{k}"),
                    "a preset gives the whole schema: leave this field out",
                ));
            }
            env.schema()
        }
        None => {
            let spec: SchemaSpec =
                serde_path_to_error::deserialize(super::strict::Strict(Value::Object(o)))
                    .map_err(|e| ApiError::invalid(pointer_of(e.path()), e.inner().to_string()))?;
            Schema::try_from(spec)?
        }
    };
    let hierarchy = hierarchy.map(|h| parse_hierarchy(h, &schema)).transpose()?;
    Ok(NewDataset {
        name: trimmed.to_string(),
        schema,
        hierarchy,
    })
}

/// The registry's environment named by `"preset"`, or 422 at `/preset` listing the known ones.
pub fn preset_env(preset: &Value) -> ApiResult<&'static dyn envs::Environment> {
    preset
        .as_str()
        .and_then(envs::get)
        .ok_or_else(|| unknown_preset(preset))
}

/// 422 at `/preset`: `preset` names no environment of the registry.
pub fn unknown_preset(preset: &Value) -> ApiError {
    ApiError::invalid(
        "/preset",
        format!(
            "unknown preset {preset} (known: {})",
            envs::names().join(", ")
        ),
    )
}

pub async fn create(
    State(state): State<AppState>,
    JsonBody(body): JsonBody<Value>,
) -> ApiResult<Response> {
    let new = parse_create(body)?;
    let row = datasets::create(
        &state.db.writer,
        &new.name,
        &new.schema,
        new.hierarchy.as_ref(),
    )
    .await?;
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, format!("/v1/datasets/{}", row.id))],
        Json(to_json(&row)),
    )
        .into_response())
}

pub async fn list(
    State(state): State<AppState>,
    Query(p): Query<Pagination>,
) -> ApiResult<Json<Page<Dataset>>> {
    let (after, limit) = p.bounds()?;
    let rows = datasets::list(&state.db.reader, after, limit + 1).await?;
    let rows: Vec<Dataset> = rows.iter().map(to_json).collect();
    Ok(Json(Page::from_rows(rows, limit, |d| d.id)))
}

pub async fn get_one(
    State(state): State<AppState>,
    PathId(id): PathId,
) -> ApiResult<Json<Dataset>> {
    let row = fetch(&state, id).await?;
    Ok(Json(to_json(&row)))
}

/// Deletes a dataset with its traces and feedback: 204. Its row stays as a tombstone, so the
/// jobs and policies made from it keep pointing at it (a policy still serves and still names
/// its dataset); every dataset route then answers 404. 409 while a job on it is queued or
/// running (cancel it first): an accepted job must not fail later for lack of data.
pub async fn remove(State(state): State<AppState>, PathId(id): PathId) -> ApiResult<Response> {
    let mut tx = state.db.write().await?;
    // The row first (its lock on PostgreSQL), then the jobs: dropped, `tx` rolls back.
    if !datasets::mark_deleted(&mut *tx, id, crate::store::now_ms()).await? {
        return Err(ApiError::not_found(format!("no dataset {id}")));
    }
    refuse_while_training(&mut tx, id).await?;
    crate::store::traces::delete_all(&mut *tx, id).await?;
    datasets::delete_feedback(&mut *tx, id).await?;
    tx.commit().await?;
    Ok(StatusCode::NO_CONTENT.into_response())
}

/// 409 when a job on the dataset is queued or running. Called in the deleting transaction
/// after its first write to the dataset's row, so a job is queued either before (and counted
/// here) or after (and refused: [`datasets::lock_for_job`]), on SQLite's single writer and
/// under PostgreSQL's row lock alike.
pub async fn refuse_while_training(tx: &mut crate::store::WriteTx, id: i64) -> ApiResult<()> {
    let active = datasets::active_jobs(&mut **tx, id).await?;
    if active > 0 {
        return Err(ApiError::conflict(format!(
            "{active} job(s) on dataset {id} are queued or running: cancel them first"
        )));
    }
    Ok(())
}

/// The dataset, or 404.
pub async fn fetch(state: &AppState, id: i64) -> ApiResult<DatasetRow> {
    datasets::get(&state.db.reader, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no dataset {id}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn a_schema_error_points_at_the_top_level_field() {
        let e =
            parse_create(json!({"name": "x", "observation_dim": 0, "actions": ["a"]})).unwrap_err();
        assert_eq!(e.pointer.as_deref(), Some("/observation_dim"));
        let e = parse_create(json!({"name": "x", "observation_dim": 2, "actions": ["a", 3]}))
            .unwrap_err();
        assert_eq!(e.status, StatusCode::UNPROCESSABLE_ENTITY);
        let e = parse_create(json!({"observation_dim": 2, "actions": ["a"]})).unwrap_err();
        assert_eq!(e.pointer.as_deref(), Some("/name"));
        let e =
            parse_create(json!({"name": "x", "observation_dim": 2, "actions": ["a"], "extra": 1}))
                .unwrap_err();
        assert_eq!(e.status, StatusCode::UNPROCESSABLE_ENTITY);
    }

    #[test]
    fn the_bubblesort_preset_gives_its_schema() {
        let new = parse_create(json!({"name": " bs ", "preset": "bubblesort"})).unwrap();
        assert_eq!(new.name, "bs");
        assert_eq!(new.schema, crate::envs::bubblesort::schema());
        assert_eq!(new.hierarchy, None);
    }

    #[test]
    fn a_hierarchy_is_a_presets_name_or_an_object_checked_against_the_schema() {
        let bs = crate::envs::bubblesort::hierarchy_spec();
        let new =
            parse_create(json!({"name": "d", "preset": "bubblesort", "hierarchy": "bubblesort"}))
                .unwrap();
        assert_eq!(new.hierarchy.as_ref(), Some(&bs));
        let new =
            parse_create(json!({"name": "d", "preset": "bubblesort", "hierarchy": bs})).unwrap();
        assert_eq!(new.hierarchy, Some(bs));
        // The maze's hierarchy does not fit BubbleSort's actions.
        let e = parse_create(json!({"name": "d", "preset": "bubblesort", "hierarchy": "maze"}))
            .unwrap_err();
        assert!(
            e.pointer.as_deref().unwrap().starts_with("/hierarchy"),
            "{e:?}"
        );
        let e = parse_create(json!({"name": "d", "preset": "bubblesort", "hierarchy": "chess"}))
            .unwrap_err();
        assert_eq!(e.pointer.as_deref(), Some("/hierarchy"));
        let e =
            parse_create(json!({"name": "d", "preset": "bubblesort", "hierarchy": {"root": 1}}))
                .unwrap_err();
        assert_eq!(e.pointer.as_deref(), Some("/hierarchy/root"));
    }

    #[test]
    fn an_unknown_preset_is_answered_with_the_known_ones() {
        for preset in [json!("chess"), json!(3)] {
            let e = parse_create(json!({"name": "x", "preset": preset})).unwrap_err();
            assert_eq!(e.status, StatusCode::UNPROCESSABLE_ENTITY);
            assert_eq!(e.pointer.as_deref(), Some("/preset"));
            let known = format!("(known: {})", crate::envs::names().join(", "));
            assert!(e.detail.contains(&known), "{}", e.detail);
        }
    }

    #[test]
    fn a_dataset_names_the_environment_whose_schema_it_has() {
        let row = |body| DatasetRow {
            id: 1,
            name: "d".into(),
            schema: parse_create(body).unwrap().schema,
            trace_count: 0,
            step_count: 0,
            annotated_count: 0,
            created_at: 0,
            hierarchy: None,
            deletions: 0,
        };
        for env in crate::envs::all() {
            let v = to_json(&row(json!({"name": "d", "preset": env.name()})));
            assert_eq!(v.preset.as_deref(), Some(env.name()));
        }
        let custom = row(json!({"name": "d", "observation_dim": 2, "actions": ["a"]}));
        assert_eq!(to_json(&custom).preset, None);
    }
}
