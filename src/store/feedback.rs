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
    /// What makes two pieces of feedback on the session identical (a hash of the request):
    /// the second is not stored.
    pub fingerprint: &'a str,
}

/// Stores the feedback unless identical feedback on the session (same fingerprint) is stored
/// already. Returns the stored row's `(id, created_at)` and whether this call stored it.
pub async fn insert<'e, E: Executor<'e, Database = Any> + Copy>(
    ex: E,
    f: &NewFeedback<'_>,
) -> sqlx::Result<(i64, i64, bool)> {
    let now = now_ms();
    let row = sqlx::query(
        "INSERT INTO feedback (dataset_id, round, session_id, policy_id, kind, cost, passed,
             segment, labelled_json, created_at, fingerprint)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11)
         ON CONFLICT (session_id, fingerprint) DO NOTHING RETURNING id, created_at",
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
    .bind(f.fingerprint)
    .fetch_optional(ex)
    .await?;
    if let Some(row) = row {
        return Ok((row.get(0), row.get(1), true));
    }
    let row = sqlx::query(
        "SELECT id, created_at FROM feedback WHERE session_id = $1 AND fingerprint = $2",
    )
    .bind(f.session_id)
    .bind(f.fingerprint)
    .fetch_one(ex)
    .await?;
    Ok((row.get(0), row.get(1), false))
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

/// The dataset's labelled rollouts (of the given rounds only, when `rounds` names some): what
/// its jobs aggregate. All labelled feedback on one session is one labelled rollout, its
/// labels in the order they were posted, as the in-process drivers aggregate a rollout's
/// feedback ([`crate::learn::feedback::aggregate`]): a training item is a rollout, not a
/// request. Sessions come in the order of their first labelled feedback.
pub async fn labelled<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    dataset_id: i64,
    rounds: Option<&[i64]>,
) -> anyhow::Result<Vec<LabelledRollout>> {
    let rows = sqlx::query(
        "SELECT round, session_id, labelled_json FROM feedback
         WHERE dataset_id = $1 AND labelled_json IS NOT NULL ORDER BY id",
    )
    .bind(dataset_id)
    .fetch_all(ex)
    .await?;
    let mut out: Vec<LabelledRollout> = Vec::new();
    let mut by_session: std::collections::HashMap<String, usize> = Default::default();
    for r in rows {
        if rounds.is_some_and(|rs| !rs.contains(&r.get::<i64, _>(0))) {
            continue;
        }
        let piece: LabelledRollout = super::from_json(r.get::<&str, _>(2), "labelled rollout")?;
        match by_session.entry(r.get::<String, _>(1)) {
            std::collections::hash_map::Entry::Occupied(e) => {
                out[*e.get()].labels.extend(piece.labels)
            }
            std::collections::hash_map::Entry::Vacant(e) => {
                e.insert(out.len());
                out.push(piece);
            }
        }
    }
    Ok(out)
}
