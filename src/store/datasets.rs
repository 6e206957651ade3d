//! Datasets: a name and the schema every trace of it shares, with running counts.

use sqlx::{Any, Executor, Row};

use super::{from_json, now_ms};
use crate::domain::Schema;

#[derive(Debug, Clone)]
pub struct DatasetRow {
    pub id: i64,
    pub name: String,
    pub schema: Schema,
    pub trace_count: i64,
    pub step_count: i64,
    pub annotated_count: i64,
    pub created_at: i64,
}

const COLUMNS: &str = "id, name, schema_json, trace_count, step_count, annotated_count, created_at";

fn decode(r: sqlx::any::AnyRow) -> anyhow::Result<DatasetRow> {
    Ok(DatasetRow {
        id: r.get(0),
        name: r.get(1),
        schema: from_json(r.get::<&str, _>(2), "dataset schema")?,
        trace_count: r.get(3),
        step_count: r.get(4),
        annotated_count: r.get(5),
        created_at: r.get(6),
    })
}

pub async fn insert<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    name: &str,
    schema: &Schema,
) -> anyhow::Result<DatasetRow> {
    let created_at = now_ms();
    let row = sqlx::query(&format!(
        "INSERT INTO datasets (name, schema_json, created_at) VALUES ($1, $2, $3) RETURNING {COLUMNS}"
    ))
    .bind(name)
    .bind(serde_json::to_string(schema)?)
    .bind(created_at)
    .fetch_one(ex)
    .await?;
    decode(row)
}

pub async fn get<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
) -> anyhow::Result<Option<DatasetRow>> {
    let row = sqlx::query(&format!("SELECT {COLUMNS} FROM datasets WHERE id = $1"))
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
        "SELECT {COLUMNS} FROM datasets WHERE id > $1 ORDER BY id LIMIT $2"
    ))
    .bind(after)
    .bind(limit)
    .fetch_all(ex)
    .await?;
    rows.into_iter().map(decode).collect()
}

/// Adds to the running counts (in the transaction that inserts the traces).
pub async fn add_counts<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
    traces: i64,
    steps: i64,
    annotated: i64,
) -> sqlx::Result<()> {
    sqlx::query(
        "UPDATE datasets SET trace_count = trace_count + $1, step_count = step_count + $2,
             annotated_count = annotated_count + $3 WHERE id = $4",
    )
    .bind(traces)
    .bind(steps)
    .bind(annotated)
    .bind(id)
    .execute(ex)
    .await?;
    Ok(())
}
