//! Datasets: a name and the schema every trace of it shares (and, optionally, the hierarchy its
//! annotated traces are replayed through), with running counts.
//!
//! A deleted dataset keeps its row as a tombstone (`deleted_at`), so the jobs and policies that
//! reference it keep their provenance on both stores; every read here skips tombstones.

use sqlx::{Any, Executor, Row};

use super::{from_json, now_ms};
use crate::domain::{HierarchySpec, Schema};

#[derive(Debug, Clone)]
pub struct DatasetRow {
    pub id: i64,
    pub name: String,
    pub schema: Schema,
    /// The hierarchy annotated uploads are replayed through, when one was given.
    pub hierarchy: Option<HierarchySpec>,
    pub trace_count: i64,
    pub step_count: i64,
    pub annotated_count: i64,
    pub created_at: i64,
    /// How many of its traces have been deleted: a job checked against the dataset is queued
    /// only while this is what it was ([`lock_for_job`]).
    pub deletions: i64,
}

const COLUMNS: &str =
    "id, name, schema_json, trace_count, step_count, annotated_count, created_at, \
                       hierarchy_json, deletions";

fn decode(r: sqlx::any::AnyRow) -> anyhow::Result<DatasetRow> {
    Ok(DatasetRow {
        id: r.get(0),
        name: r.get(1),
        schema: from_json(r.get::<&str, _>(2), "dataset schema")?,
        trace_count: r.get(3),
        step_count: r.get(4),
        annotated_count: r.get(5),
        created_at: r.get(6),
        hierarchy: r
            .get::<Option<&str>, _>(7)
            .map(|t| from_json(t, "dataset hierarchy"))
            .transpose()?,
        deletions: r.get(8),
    })
}

/// A new dataset without a hierarchy.
pub async fn insert<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    name: &str,
    schema: &Schema,
) -> anyhow::Result<DatasetRow> {
    create(ex, name, schema, None).await
}

/// A new dataset, with the hierarchy its annotated uploads are replayed through if given.
pub async fn create<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    name: &str,
    schema: &Schema,
    hierarchy: Option<&HierarchySpec>,
) -> anyhow::Result<DatasetRow> {
    let created_at = now_ms();
    let hierarchy = hierarchy.map(serde_json::to_string).transpose()?;
    let row = sqlx::query(&format!(
        "INSERT INTO datasets (name, schema_json, created_at, hierarchy_json) VALUES ($1, $2, $3, $4)
         RETURNING {COLUMNS}"
    ))
    .bind(name)
    .bind(serde_json::to_string(schema)?)
    .bind(created_at)
    .bind(hierarchy)
    .fetch_one(ex)
    .await?;
    decode(row)
}

pub async fn get<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
) -> anyhow::Result<Option<DatasetRow>> {
    let row = sqlx::query(&format!(
        "SELECT {COLUMNS} FROM datasets WHERE id = $1 AND deleted_at IS NULL"
    ))
    .bind(id)
    .fetch_optional(ex)
    .await?;
    row.map(decode).transpose()
}

/// Datasets with `id > after`, oldest first, at most `limit`.
pub async fn list<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    after: i64,
    limit: i64,
) -> anyhow::Result<Vec<DatasetRow>> {
    let rows = sqlx::query(&format!(
        "SELECT {COLUMNS} FROM datasets WHERE id > $1 AND deleted_at IS NULL ORDER BY id LIMIT $2"
    ))
    .bind(after)
    .bind(limit)
    .fetch_all(ex)
    .await?;
    rows.into_iter().map(decode).collect()
}

/// Adds an upload to a live dataset's running counts, in the transaction that inserts its
/// traces; false when the dataset is gone (deleted meanwhile: the upload must roll back).
/// On PostgreSQL the update takes the dataset's row lock, which a concurrent delete holds.
pub async fn add_counts<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
    traces: i64,
    steps: i64,
    annotated: i64,
) -> sqlx::Result<bool> {
    let done = sqlx::query(
        "UPDATE datasets SET trace_count = trace_count + $1, step_count = step_count + $2,
             annotated_count = annotated_count + $3 WHERE id = $4 AND deleted_at IS NULL",
    )
    .bind(traces)
    .bind(steps)
    .bind(annotated)
    .bind(id)
    .execute(ex)
    .await?;
    Ok(done.rows_affected() == 1)
}

/// Takes one deleted trace off a live dataset's counts and counts the deletion (the first
/// statement of the deleting transaction: on PostgreSQL it takes the dataset's row lock, so a
/// job being queued on the dataset waits for it, or it for the job); false when the dataset
/// is gone.
pub async fn count_deletion<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
    steps: i64,
    annotated: bool,
) -> sqlx::Result<bool> {
    let done = sqlx::query(
        "UPDATE datasets SET trace_count = trace_count - 1, step_count = step_count - $1,
             annotated_count = annotated_count - $2, deletions = deletions + 1
         WHERE id = $3 AND deleted_at IS NULL",
    )
    .bind(steps)
    .bind(i64::from(annotated))
    .bind(id)
    .execute(ex)
    .await?;
    Ok(done.rows_affected() == 1)
}

/// What the transaction that queues a job finds of its dataset: its `deletions`, or `None`
/// when it has been deleted. On PostgreSQL the row stays locked until the
/// transaction ends (a no-op update takes the lock on both stores; SQLite's writer is
/// already exclusive), so no delete of the dataset or of a trace commits in between.
pub async fn lock_for_job<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
) -> sqlx::Result<Option<i64>> {
    sqlx::query_scalar(
        "UPDATE datasets SET deletions = deletions WHERE id = $1 AND deleted_at IS NULL
         RETURNING deletions",
    )
    .bind(id)
    .fetch_optional(ex)
    .await
}

/// How many jobs on the dataset are queued or running.
pub async fn active_jobs<'e, E: Executor<'e, Database = Any>>(ex: E, id: i64) -> sqlx::Result<i64> {
    sqlx::query_scalar(
        "SELECT COUNT(*) FROM jobs WHERE dataset_id = $1 AND status IN ('queued', 'running')",
    )
    .bind(id)
    .fetch_one(ex)
    .await
}

/// Marks a live dataset deleted and zeroes its counts; false when there is no live dataset `id`.
/// (Its traces and feedback go with [`crate::store::traces::delete_all`] and
/// [`delete_feedback`], in the same transaction.) The first statement of the deleting
/// transaction: on PostgreSQL it takes the dataset's row lock before the transaction counts
/// the jobs on it, so a job queued meanwhile is either counted or refused.
pub async fn mark_deleted<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
    at: i64,
) -> sqlx::Result<bool> {
    let done = sqlx::query(
        "UPDATE datasets SET deleted_at = $1, trace_count = 0, step_count = 0, annotated_count = 0
         WHERE id = $2 AND deleted_at IS NULL",
    )
    .bind(at)
    .bind(id)
    .execute(ex)
    .await?;
    Ok(done.rows_affected() == 1)
}

/// Deletes the feedback recorded on a dataset (its labelled rollouts are training data).
pub async fn delete_feedback<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
) -> sqlx::Result<u64> {
    let done = sqlx::query("DELETE FROM feedback WHERE dataset_id = $1")
        .bind(id)
        .execute(ex)
        .await?;
    Ok(done.rows_affected())
}
