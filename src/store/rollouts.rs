//! Rollouts known to the database: one row per session from its opening (so a session id is
//! never handed out twice, across restarts and servers), and its recorded trajectory once it
//! finishes, so the teacher's feedback on it outlives the server that served it.

use sqlx::{Any, Executor, Row};

use super::now_ms;

/// A session's row.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutRow {
    pub session_id: String,
    pub policy_id: i64,
    /// The id of the token that opened the session.
    pub owner: String,
    pub opened_at: i64,
    /// Its client closed it (`DELETE`).
    pub closed: bool,
    /// `None`: not finished (still running on its server, or lost with it).
    pub finished: Option<Finished>,
}

/// A finished session's trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct Finished {
    pub at: i64,
    pub steps: i64,
    pub terminated: bool,
    pub truncated: bool,
    /// A `learn::rollout::Rollout` as JSON.
    pub rollout_json: String,
}

/// Records a session opening under `session_id`; `false` if that id is taken (the caller
/// draws another).
pub async fn open<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    session_id: &str,
    policy_id: i64,
    owner: &str,
) -> sqlx::Result<bool> {
    let r = sqlx::query(
        "INSERT INTO rollouts (session_id, policy_id, owner, opened_at) VALUES ($1, $2, $3, $4)
         ON CONFLICT (session_id) DO NOTHING",
    )
    .bind(session_id)
    .bind(policy_id)
    .bind(owner)
    .bind(now_ms())
    .execute(ex)
    .await?;
    Ok(r.rows_affected() == 1)
}

/// Stores a finished session's trajectory; a second call (the session was stored already)
/// changes nothing. Returns whether this call stored it.
pub async fn finish<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    session_id: &str,
    steps: i64,
    terminated: bool,
    truncated: bool,
    rollout_json: &str,
) -> sqlx::Result<bool> {
    let r = sqlx::query(
        "UPDATE rollouts SET finished_at = $2, steps = $3, terminated = $4, truncated = $5,
             rollout_json = $6
         WHERE session_id = $1 AND finished_at IS NULL",
    )
    .bind(session_id)
    .bind(now_ms())
    .bind(steps)
    .bind(i64::from(terminated))
    .bind(i64::from(truncated))
    .bind(rollout_json)
    .execute(ex)
    .await?;
    Ok(r.rows_affected() == 1)
}

/// Records that the session's client closed it.
pub async fn close<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    session_id: &str,
) -> sqlx::Result<()> {
    sqlx::query("UPDATE rollouts SET closed_at = $2 WHERE session_id = $1 AND closed_at IS NULL")
        .bind(session_id)
        .bind(now_ms())
        .execute(ex)
        .await?;
    Ok(())
}

/// Session `session_id`'s row, with its trajectory when finished.
pub async fn get<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    session_id: &str,
) -> sqlx::Result<Option<RolloutRow>> {
    let row = sqlx::query(
        "SELECT session_id, policy_id, owner, opened_at, finished_at, steps, terminated,
             truncated, rollout_json, closed_at
         FROM rollouts WHERE session_id = $1",
    )
    .bind(session_id)
    .fetch_optional(ex)
    .await?;
    Ok(row.map(|r| RolloutRow {
        session_id: r.get(0),
        policy_id: r.get(1),
        owner: r.get(2),
        opened_at: r.get(3),
        closed: r.get::<Option<i64>, _>(9).is_some(),
        finished: r.get::<Option<i64>, _>(4).map(|at| Finished {
            at,
            steps: r.get(5),
            terminated: r.get::<i64, _>(6) != 0,
            truncated: r.get::<i64, _>(7) != 0,
            rollout_json: r.get(8),
        }),
    }))
}
