//! Policies: immutable artifacts written once by a succeeded job (a trigger refuses updates).

use sqlx::{Any, Executor, Row};

use super::now_ms;

#[derive(Debug, Clone, PartialEq)]
pub struct PolicyRow {
    pub id: i64,
    pub job_id: i64,
    pub dataset_id: i64,
    pub algorithm: String,
    pub config_json: String,
    pub train_config_json: String,
    pub metrics_json: String,
    pub weights_bytes: i64,
    pub created_at: i64,
}

const COLUMNS: &str = "id, job_id, dataset_id, algorithm, config_json, train_config_json,
    metrics_json, length(weights), created_at";

fn decode(r: sqlx::any::AnyRow) -> PolicyRow {
    PolicyRow {
        id: r.get(0),
        job_id: r.get(1),
        dataset_id: r.get(2),
        algorithm: r.get(3),
        config_json: r.get(4),
        train_config_json: r.get(5),
        metrics_json: r.get(6),
        weights_bytes: r.get(7),
        created_at: r.get(8),
    }
}

pub struct NewPolicy<'a> {
    pub job_id: i64,
    pub dataset_id: i64,
    pub algorithm: &'a str,
    pub config_json: &'a str,
    pub train_config_json: &'a str,
    pub metrics_json: &'a str,
    pub weights: &'a [u8],
}

pub async fn insert<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    p: &NewPolicy<'_>,
) -> sqlx::Result<i64> {
    sqlx::query_scalar(
        "INSERT INTO policies (job_id, dataset_id, algorithm, config_json, train_config_json,
             metrics_json, weights, created_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8) RETURNING id",
    )
    .bind(p.job_id)
    .bind(p.dataset_id)
    .bind(p.algorithm)
    .bind(p.config_json)
    .bind(p.train_config_json)
    .bind(p.metrics_json)
    .bind(p.weights)
    .bind(now_ms())
    .fetch_one(ex)
    .await
}

pub async fn get<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
) -> sqlx::Result<Option<PolicyRow>> {
    let row = sqlx::query(&format!("SELECT {COLUMNS} FROM policies WHERE id = $1"))
        .bind(id)
        .fetch_optional(ex)
        .await?;
    Ok(row.map(decode))
}

pub async fn weights<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
) -> sqlx::Result<Option<Vec<u8>>> {
    sqlx::query_scalar("SELECT weights FROM policies WHERE id = $1")
        .bind(id)
        .fetch_optional(ex)
        .await
}

/// Policies with `id > after`, oldest first, optionally of one dataset.
pub async fn list<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    after: i64,
    limit: i64,
    dataset_id: Option<i64>,
) -> sqlx::Result<Vec<PolicyRow>> {
    let rows = sqlx::query(&format!(
        "SELECT {COLUMNS} FROM policies WHERE id > $1 AND ($2 IS NULL OR dataset_id = $3)
         ORDER BY id LIMIT $4"
    ))
    .bind(after)
    .bind(dataset_id)
    .bind(dataset_id)
    .bind(limit)
    .fetch_all(ex)
    .await?;
    Ok(rows.into_iter().map(decode).collect())
}
