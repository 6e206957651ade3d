//! Feedback on rollouts (interactive imitation): stored per dataset with its provenance and
//! cost; the labelled ones are training data for the dataset's jobs.

use sqlx::{Any, Executor, Row};

use super::now_ms;
use crate::learn::feedback::{FeedbackKind, LabelledRollout};

/// A piece of feedback to store.
pub struct NewFeedback<'a> {
    pub dataset_id: i64,
    pub round: i64,
    pub session_id: &'a str,
    pub policy_id: i64,
    pub kind: FeedbackKind,
    pub cost: i64,
    pub passed: Option<bool>,
    pub segment: Option<i64>,
    pub labelled_json: Option<&'a str>,
}

pub async fn insert<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    f: &NewFeedback<'_>,
) -> sqlx::Result<(i64, i64)> {
    let now = now_ms();
    let row = sqlx::query(
        "INSERT INTO feedback (dataset_id, round, session_id, policy_id, kind, cost, passed,
             segment, labelled_json, created_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10) RETURNING id, created_at",
    )
    .bind(f.dataset_id)
    .bind(f.round)
    .bind(f.session_id)
    .bind(f.policy_id)
    .bind(f.kind.name())
    .bind(f.cost)
    .bind(f.passed.map(i64::from))
    .bind(f.segment)
    .bind(f.labelled_json)
    .bind(now)
    .fetch_one(ex)
    .await?;
    Ok((row.get(0), row.get(1)))
}

/// Per round and kind: pieces of feedback and their summed cost.
pub async fn summary<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    dataset_id: i64,
) -> anyhow::Result<Vec<(i64, FeedbackKind, i64, i64)>> {
    let rows = sqlx::query(
        "SELECT round, kind, COUNT(*), CAST(SUM(cost) AS BIGINT) FROM feedback WHERE dataset_id = $1
         GROUP BY round, kind ORDER BY round, kind",
    )
    .bind(dataset_id)
    .fetch_all(ex)
    .await?;
    rows.into_iter()
        .map(|r| {
            let kind: String = r.get(1);
            let kind = FeedbackKind::from_name(&kind)
                .ok_or_else(|| anyhow::anyhow!("unknown feedback kind {kind:?}"))?;
            Ok((r.get(0), kind, r.get(2), r.get(3)))
        })
        .collect()
}

/// Every labelled rollout of the dataset, oldest first: what its jobs aggregate.
pub async fn labelled<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    dataset_id: i64,
) -> anyhow::Result<Vec<LabelledRollout>> {
    let rows = sqlx::query(
        "SELECT labelled_json FROM feedback WHERE dataset_id = $1 AND labelled_json IS NOT NULL
         ORDER BY id",
    )
    .bind(dataset_id)
    .fetch_all(ex)
    .await?;
    rows.into_iter()
        .map(|r| super::from_json(r.get::<&str, _>(0), "labelled rollout"))
        .collect()
}
