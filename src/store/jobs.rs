//! The job queue.
//!
//! A worker claims a job in one `UPDATE … RETURNING` that bumps its `attempt`; every later write
//! of that worker is fenced with `WHERE id = ? AND attempt = ? AND status = 'running'`, so once
//! another worker has claimed the job (after the first one's lease expired) the stale worker's
//! writes change nothing and it learns that it lost the job.

use serde::{Deserialize, Serialize};
use sqlx::{Any, Executor, Row};

use super::{now_ms, Backend};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobStatus {
    pub const ALL: [JobStatus; 5] = [
        JobStatus::Queued,
        JobStatus::Running,
        JobStatus::Succeeded,
        JobStatus::Failed,
        JobStatus::Cancelled,
    ];

    pub fn as_str(&self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Succeeded => "succeeded",
            JobStatus::Failed => "failed",
            JobStatus::Cancelled => "cancelled",
        }
    }
    pub fn parse(s: &str) -> Option<JobStatus> {
        Some(match s {
            "queued" => JobStatus::Queued,
            "running" => JobStatus::Running,
            "succeeded" => JobStatus::Succeeded,
            "failed" => JobStatus::Failed,
            "cancelled" => JobStatus::Cancelled,
            _ => return None,
        })
    }
    pub fn is_terminal(&self) -> bool {
        matches!(
            self,
            JobStatus::Succeeded | JobStatus::Failed | JobStatus::Cancelled
        )
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct JobRow {
    pub id: i64,
    pub dataset_id: i64,
    pub algorithm: String,
    pub hierarchy_json: Option<String>,
    pub config_json: String,
    pub status: JobStatus,
    pub attempt: i64,
    pub max_attempts: i64,
    pub cancel_requested: bool,
    pub progress_json: Option<String>,
    pub error: Option<String>,
    pub policy_id: Option<i64>,
    pub created_at: i64,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
    pub updated_at: i64,
    pub lease_expires_at: Option<i64>,
    pub heartbeat_at: Option<i64>,
    /// Attempts that ended abnormally; retries stop when it reaches `max_attempts`.
    pub failed_attempts: i64,
    /// A job waiting out its retry backoff is not claimed before this time.
    pub run_after: Option<i64>,
    /// The checkpoint step the current (or last) attempt resumed from.
    pub resumed_from_step: Option<i64>,
    /// The step of the latest saved checkpoint.
    pub checkpoint_step: Option<i64>,
    /// The policy whose weights the job starts from.
    pub warm_start_policy_id: Option<i64>,
}

const COLUMNS: &str = "id, dataset_id, algorithm, hierarchy_json, config_json, status, attempt,
    max_attempts, cancel_requested, progress_json, error, policy_id, created_at, started_at,
    finished_at, updated_at, lease_expires_at, heartbeat_at, failed_attempts, run_after,
    resumed_from_step, checkpoint_step, warm_start_policy_id";

fn decode(r: sqlx::any::AnyRow) -> sqlx::Result<JobRow> {
    let status: String = r.get(5);
    Ok(JobRow {
        id: r.get(0),
        dataset_id: r.get(1),
        algorithm: r.get(2),
        hierarchy_json: r.get(3),
        config_json: r.get(4),
        status: JobStatus::parse(&status)
            .ok_or_else(|| sqlx::Error::Decode(format!("unknown job status {status:?}").into()))?,
        attempt: r.get(6),
        max_attempts: r.get(7),
        cancel_requested: r.get::<i64, _>(8) != 0,
        progress_json: r.get(9),
        error: r.get(10),
        policy_id: r.get(11),
        created_at: r.get(12),
        started_at: r.get(13),
        finished_at: r.get(14),
        updated_at: r.get(15),
        lease_expires_at: r.get(16),
        heartbeat_at: r.get(17),
        failed_attempts: r.get(18),
        run_after: r.get(19),
        resumed_from_step: r.get(20),
        checkpoint_step: r.get(21),
        warm_start_policy_id: r.get(22),
    })
}

/// What a new job is made of.
pub struct NewJob<'a> {
    pub dataset_id: i64,
    pub algorithm: &'a str,
    pub hierarchy_json: Option<&'a str>,
    pub config_json: &'a str,
    pub max_attempts: i64,
    pub warm_start_policy_id: Option<i64>,
}

pub async fn insert<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    job: &NewJob<'_>,
) -> sqlx::Result<JobRow> {
    let now = now_ms();
    let row = sqlx::query(&format!(
        "INSERT INTO jobs (dataset_id, algorithm, hierarchy_json, config_json, max_attempts,
             created_at, updated_at, warm_start_policy_id)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8) RETURNING {COLUMNS}"
    ))
    .bind(job.dataset_id)
    .bind(job.algorithm)
    .bind(job.hierarchy_json)
    .bind(job.config_json)
    .bind(job.max_attempts)
    .bind(now)
    .bind(now)
    .bind(job.warm_start_policy_id)
    .fetch_one(ex)
    .await?;
    decode(row)
}

pub async fn get<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
) -> sqlx::Result<Option<JobRow>> {
    let row = sqlx::query(&format!("SELECT {COLUMNS} FROM jobs WHERE id = $1"))
        .bind(id)
        .fetch_optional(ex)
        .await?;
    row.map(decode).transpose()
}

/// Jobs with `id > after`, oldest first, optionally of one dataset and one status.
pub async fn list<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    after: i64,
    limit: i64,
    dataset_id: Option<i64>,
    status: Option<JobStatus>,
) -> sqlx::Result<Vec<JobRow>> {
    let rows = sqlx::query(&format!(
        "SELECT {COLUMNS} FROM jobs WHERE id > $1
             AND ($2 IS NULL OR dataset_id = $3) AND ($4 IS NULL OR status = $5)
         ORDER BY id LIMIT $6"
    ))
    .bind(after)
    .bind(dataset_id)
    .bind(dataset_id)
    .bind(status.map(|s| s.as_str()))
    .bind(status.map(|s| s.as_str()))
    .bind(limit)
    .fetch_all(ex)
    .await?;
    rows.into_iter().map(decode).collect()
}

/// How many jobs have each status (statuses with none are left out).
pub async fn count_by_status<'e, E: Executor<'e, Database = Any>>(
    ex: E,
) -> sqlx::Result<Vec<(String, i64)>> {
    sqlx::query_as("SELECT status, COUNT(*) FROM jobs GROUP BY status")
        .fetch_all(ex)
        .await
}

/// Claims the oldest runnable job: a queued one whose retry backoff (if any) is over. Bumps
/// `attempt`, the fencing token (a trigger records the new attempt in `job_attempts`).
///
/// A running job whose worker died is not claimed here: [`reap_expired`] first puts it back in
/// the queue (with a backoff) or ends it.
///
/// On SQLite the one writer connection serialises claims. On PostgreSQL many processes claim
/// at once: `FOR UPDATE SKIP LOCKED` gives each the oldest job no other claim holds, so none
/// waits on another and no job is handed out twice.
pub async fn claim<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    backend: Backend,
    worker_id: &str,
    lease_ms: i64,
) -> sqlx::Result<Option<JobRow>> {
    let now = now_ms();
    let lock = match backend {
        Backend::Sqlite => "",
        Backend::Postgres => "FOR UPDATE SKIP LOCKED",
    };
    let row = sqlx::query(&format!(
        "UPDATE jobs SET status = 'running', attempt = attempt + 1, worker_id = $1,
             lease_expires_at = $2 + $3, heartbeat_at = $2, started_at = coalesce(started_at, $2),
             updated_at = $2, error = NULL, run_after = NULL, resumed_from_step = NULL
         WHERE id = (
             SELECT id FROM jobs
             WHERE status = 'queued' AND (run_after IS NULL OR run_after <= $2)
             ORDER BY id LIMIT 1 {lock})
         RETURNING {COLUMNS}"
    ))
    .bind(worker_id)
    .bind(now)
    .bind(lease_ms)
    .fetch_optional(ex)
    .await?;
    row.map(decode).transpose()
}

/// How long a job waits before its next attempt after `failed` failed attempts:
/// `base · 2^(failed − 1)`, at most `max`.
pub fn backoff_ms(base_ms: i64, max_ms: i64, failed: i64) -> i64 {
    let doublings = (failed - 1).clamp(0, 20) as u32;
    base_ms.saturating_mul(1i64 << doublings).min(max_ms)
}

/// [`backoff_ms`] in SQL both backends run, for the row being updated (whose `failed_attempts`
/// is the count before this failure): `base · 2^min(failed_attempts, 20)`, at most `max`;
/// `base` and `max` are parameters such as `$2`.
fn backoff_sql(base: &str, max: &str) -> String {
    let delay = format!(
        "{base} * (1 << CAST(CASE WHEN failed_attempts < 20 THEN failed_attempts ELSE 20 END \
         AS INTEGER))"
    );
    format!("CASE WHEN {delay} < {max} THEN {delay} ELSE {max} END")
}

/// Retry policy of the queue.
#[derive(Debug, Clone, Copy)]
pub struct Backoff {
    pub base_ms: i64,
    pub max_ms: i64,
}

/// Deals with running jobs whose lease expired (their worker died or hung): cancelled if a
/// cancel was asked for, failed once `max_attempts` attempts have failed, otherwise back in the
/// queue after a backoff, with the reason recorded. Returns how many jobs it touched.
pub async fn reap_expired<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    backend: Backend,
    backoff: Backoff,
) -> sqlx::Result<u64> {
    let now = now_ms();
    let backoff_sql = backoff_sql("$2", "$3");
    // On PostgreSQL two processes may reap at once: each takes the rows the other has not
    // locked, so neither waits on the other (nor deadlocks on rows taken in another order).
    let expired = match backend {
        Backend::Sqlite => "status = 'running' AND lease_expires_at < $1",
        Backend::Postgres => {
            "id IN (SELECT id FROM jobs WHERE status = 'running' AND lease_expires_at < $1
                    FOR UPDATE SKIP LOCKED)"
        }
    };
    // In SET, every column reads its value from before the update.
    let r = sqlx::query(&format!(
        "UPDATE jobs SET
             failed_attempts = failed_attempts + 1,
             status = CASE WHEN cancel_requested = 1 THEN 'cancelled'
                           WHEN failed_attempts + 1 >= max_attempts THEN 'failed'
                           ELSE 'queued' END,
             error = CASE WHEN cancel_requested = 1 THEN NULL
                     ELSE 'the worker stopped answering (lease expired) on attempt ' || attempt ||
                          CASE WHEN failed_attempts + 1 >= max_attempts
                               THEN ', its last' ELSE '; retrying' END END,
             run_after = CASE WHEN cancel_requested = 0 AND failed_attempts + 1 < max_attempts
                              THEN $1 + {backoff_sql} END,
             finished_at = CASE WHEN cancel_requested = 1 OR failed_attempts + 1 >= max_attempts
                                THEN $1 END,
             updated_at = $1, lease_expires_at = NULL, worker_id = NULL
         WHERE {expired}"
    ))
    .bind(now)
    .bind(backoff.base_ms)
    .bind(backoff.max_ms)
    .execute(ex)
    .await?;
    Ok(r.rows_affected())
}

/// Ends an attempt that failed (training error), fenced: back in the queue after a backoff
/// while attempts are left, otherwise failed. `Ok(None)`: the fence failed; `Ok(Some(true))`:
/// it will be retried.
pub async fn fail_attempt<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
    attempt: i64,
    error: &str,
    backoff: Backoff,
    progress_json: Option<&str>,
) -> sqlx::Result<Option<bool>> {
    let now = now_ms();
    let backoff_sql = backoff_sql("$3", "$4");
    let row = sqlx::query(&format!(
        "UPDATE jobs SET
             failed_attempts = failed_attempts + 1,
             status = CASE WHEN failed_attempts + 1 >= max_attempts THEN 'failed'
                           ELSE 'queued' END,
             error = $2,
             run_after = CASE WHEN failed_attempts + 1 < max_attempts
                              THEN $1 + {backoff_sql} END,
             finished_at = CASE WHEN failed_attempts + 1 >= max_attempts THEN $1 END,
             progress_json = coalesce($5, progress_json),
             updated_at = $1, lease_expires_at = NULL, worker_id = NULL
         WHERE id = $6 AND attempt = $7 AND status = 'running'
         RETURNING status"
    ))
    .bind(now)
    .bind(error)
    .bind(backoff.base_ms)
    .bind(backoff.max_ms)
    .bind(progress_json)
    .bind(id)
    .bind(attempt)
    .fetch_optional(ex)
    .await?;
    Ok(row.map(|r| r.get::<String, _>(0) == "queued"))
}

/// The steps of the `longest` longest traces among the first `max_traces` of a dataset (the
/// ones a job loads), longest first, and the steps of all of those.
pub async fn trace_lengths(
    pool: &sqlx::Pool<Any>,
    dataset_id: i64,
    longest: i64,
    max_traces: i64,
) -> sqlx::Result<crate::learn::TraceLengths> {
    let loaded = "SELECT steps FROM traces WHERE dataset_id = $1 ORDER BY id LIMIT $2";
    let rows = sqlx::query(&format!(
        "SELECT CAST(steps AS BIGINT) FROM ({loaded}) t ORDER BY steps DESC LIMIT $3"
    ))
    .bind(dataset_id)
    .bind(max_traces)
    .bind(longest)
    .fetch_all(pool)
    .await?;
    let total: i64 = sqlx::query_scalar(&format!(
        "SELECT CAST(coalesce(sum(steps), 0) AS BIGINT) FROM ({loaded}) t"
    ))
    .bind(dataset_id)
    .bind(max_traces)
    .fetch_one(pool)
    .await?;
    Ok(crate::learn::TraceLengths {
        longest: rows.iter().map(|r| r.get::<i64, _>(0) as u64).collect(),
        total: total as u64,
    })
}

/// `(id, attempt)` of the jobs running under `worker_id`.
pub async fn running_on<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    worker_id: &str,
) -> sqlx::Result<Vec<(i64, i64)>> {
    let rows =
        sqlx::query("SELECT id, attempt FROM jobs WHERE status = 'running' AND worker_id = $1")
            .bind(worker_id)
            .fetch_all(ex)
            .await?;
    Ok(rows.iter().map(|r| (r.get(0), r.get(1))).collect())
}

/// Hands a running job back to the queue (graceful shutdown), fenced: no failure is counted
/// and no backoff applies; the checkpoint stays. False if the fence failed.
pub async fn release<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
    attempt: i64,
    progress_json: Option<&str>,
) -> sqlx::Result<bool> {
    let r = sqlx::query(
        "UPDATE jobs SET status = 'queued', lease_expires_at = NULL, worker_id = NULL,
             error = NULL, run_after = NULL, progress_json = coalesce($1, progress_json),
             updated_at = $2
         WHERE id = $3 AND attempt = $4 AND status = 'running'",
    )
    .bind(progress_json)
    .bind(now_ms())
    .bind(id)
    .bind(attempt)
    .execute(ex)
    .await?;
    Ok(r.rows_affected() == 1)
}

/// Records that this attempt resumed from the checkpoint at `step`, fenced.
pub async fn record_resume<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
    attempt: i64,
    step: i64,
) -> sqlx::Result<bool> {
    let r = sqlx::query(
        "UPDATE jobs SET resumed_from_step = $1, updated_at = $2
         WHERE id = $3 AND attempt = $4 AND status = 'running'",
    )
    .bind(step)
    .bind(now_ms())
    .bind(id)
    .bind(attempt)
    .execute(ex)
    .await?;
    Ok(r.rows_affected() == 1)
}

/// One attempt of a job, from `job_attempts`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AttemptRow {
    pub attempt: i64,
    pub worker_id: Option<String>,
    pub started_at: i64,
    pub resumed_from_step: Option<i64>,
    pub ended_at: Option<i64>,
    pub outcome: Option<String>,
    pub error: Option<String>,
}

/// The job's attempts, oldest first.
pub async fn attempts<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
) -> sqlx::Result<Vec<AttemptRow>> {
    let rows = sqlx::query(
        "SELECT attempt, worker_id, started_at, resumed_from_step, ended_at, outcome, error
         FROM job_attempts WHERE job_id = $1 ORDER BY attempt",
    )
    .bind(id)
    .fetch_all(ex)
    .await?;
    Ok(rows
        .into_iter()
        .map(|r| AttemptRow {
            attempt: r.get(0),
            worker_id: r.get(1),
            started_at: r.get(2),
            resumed_from_step: r.get(3),
            ended_at: r.get(4),
            outcome: r.get(5),
            error: r.get(6),
        })
        .collect())
}

/// Renews the lease and records progress. `Ok(None)`: the fence failed (the job is no longer
/// this attempt's); otherwise whether a cancel has been requested.
pub async fn heartbeat<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
    attempt: i64,
    lease_ms: i64,
    progress_json: Option<&str>,
) -> sqlx::Result<Option<bool>> {
    let now = now_ms();
    let row = sqlx::query(
        "UPDATE jobs SET lease_expires_at = $1 + $2, heartbeat_at = $1, updated_at = $1,
             progress_json = coalesce($3, progress_json)
         WHERE id = $4 AND attempt = $5 AND status = 'running'
         RETURNING cancel_requested",
    )
    .bind(now)
    .bind(lease_ms)
    .bind(progress_json)
    .bind(id)
    .bind(attempt)
    .fetch_optional(ex)
    .await?;
    Ok(row.map(|r| r.get::<i64, _>(0) != 0))
}

/// Saves the job's checkpoint (replacing the previous one) and its step on the job row, fenced;
/// false if the fence failed (then nothing is written). Both statements run in one transaction
/// (a savepoint when `conn` is already in one).
pub async fn save_checkpoint<'a, A: sqlx::Acquire<'a, Database = Any>>(
    conn: A,
    id: i64,
    attempt: i64,
    step: i64,
    bytes: &[u8],
) -> sqlx::Result<bool> {
    let mut conn = conn.begin().await?;
    let now = now_ms();
    let fenced = sqlx::query(
        "UPDATE jobs SET checkpoint_step = $1, updated_at = $2
         WHERE id = $3 AND attempt = $4 AND status = 'running'",
    )
    .bind(step)
    .bind(now)
    .bind(id)
    .bind(attempt)
    .execute(&mut *conn)
    .await?;
    if fenced.rows_affected() != 1 {
        conn.rollback().await?;
        return Ok(false);
    }
    sqlx::query(
        "INSERT INTO job_checkpoints (job_id, attempt, step, bytes, created_at)
         VALUES ($1, $2, $3, $4, $5)
         ON CONFLICT (job_id) DO UPDATE SET attempt = excluded.attempt, step = excluded.step,
             bytes = excluded.bytes, created_at = excluded.created_at",
    )
    .bind(id)
    .bind(attempt)
    .bind(step)
    .bind(bytes)
    .bind(now)
    .execute(&mut *conn)
    .await?;
    conn.commit().await?;
    Ok(true)
}

/// The job's latest checkpoint: `(step, bytes)`.
pub async fn load_checkpoint<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
) -> sqlx::Result<Option<(i64, Vec<u8>)>> {
    let row = sqlx::query("SELECT step, bytes FROM job_checkpoints WHERE job_id = $1")
        .bind(id)
        .fetch_optional(ex)
        .await?;
    Ok(row.map(|r| (r.get(0), r.get(1))))
}

/// Ends a running job, fenced; false if the fence failed.
pub async fn finish<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
    attempt: i64,
    status: JobStatus,
    error: Option<&str>,
    policy_id: Option<i64>,
    progress_json: Option<&str>,
) -> sqlx::Result<bool> {
    debug_assert!(status.is_terminal());
    let now = now_ms();
    let r = sqlx::query(
        "UPDATE jobs SET status = $1, error = $2, policy_id = $3,
             progress_json = coalesce($4, progress_json), finished_at = $5, updated_at = $5,
             lease_expires_at = NULL
         WHERE id = $6 AND attempt = $7 AND status = 'running'",
    )
    .bind(status.as_str())
    .bind(error)
    .bind(policy_id)
    .bind(progress_json)
    .bind(now)
    .bind(id)
    .bind(attempt)
    .execute(ex)
    .await?;
    Ok(r.rows_affected() == 1)
}

/// What a cancel request did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CancelOutcome {
    /// The job was queued: it is cancelled now.
    Cancelled,
    /// The job is running: its worker will stop at its next step.
    Requested,
    /// The job had already ended with this status.
    AlreadyEnded(JobStatus),
    NotFound,
}

pub async fn request_cancel(tx: &mut super::WriteTx, id: i64) -> sqlx::Result<CancelOutcome> {
    // Each UPDATE names the status it expects: on PostgreSQL a worker may claim the job between
    // the read and the write, and then the read is taken again.
    loop {
        let Some(job) = get(&mut **tx, id).await? else {
            return Ok(CancelOutcome::NotFound);
        };
        let now = now_ms();
        let (sql, outcome) = match job.status {
            JobStatus::Queued => (
                "UPDATE jobs SET status = 'cancelled', cancel_requested = 1, finished_at = $1,
                     updated_at = $1 WHERE id = $2 AND status = 'queued'",
                CancelOutcome::Cancelled,
            ),
            JobStatus::Running => (
                "UPDATE jobs SET cancel_requested = 1, updated_at = $1
                 WHERE id = $2 AND status = 'running'",
                CancelOutcome::Requested,
            ),
            s => return Ok(CancelOutcome::AlreadyEnded(s)),
        };
        let r = sqlx::query(sql)
            .bind(now)
            .bind(id)
            .execute(&mut **tx)
            .await?;
        if r.rows_affected() == 1 {
            return Ok(outcome);
        }
    }
}

/// Appends points (step, progress JSON) to a job's stored curve, fenced: nothing is written
/// unless `attempt` still owns the running job.
pub async fn append_progress(
    tx: &mut super::WriteTx,
    id: i64,
    attempt: i64,
    points: &[(i64, String)],
) -> sqlx::Result<()> {
    for (step, json) in points {
        sqlx::query(
            "INSERT INTO job_progress (job_id, step, progress_json)
             SELECT $1, $2, $3 WHERE EXISTS
                 (SELECT 1 FROM jobs WHERE id = $1 AND attempt = $4 AND status = 'running')
             ON CONFLICT (job_id, step) DO UPDATE SET progress_json = excluded.progress_json",
        )
        .bind(id)
        .bind(step)
        .bind(json)
        .bind(attempt)
        .execute(&mut **tx)
        .await?;
    }
    Ok(())
}

/// Drops a job's stored curve past `step` (all of it for a negative step): the attempt that
/// starts there redraws it. Fenced like [`append_progress`].
pub async fn truncate_progress<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
    attempt: i64,
    step: i64,
) -> sqlx::Result<()> {
    sqlx::query(
        "DELETE FROM job_progress WHERE job_id = $1 AND step > $2 AND EXISTS
             (SELECT 1 FROM jobs WHERE id = $1 AND attempt = $3 AND status = 'running')",
    )
    .bind(id)
    .bind(step)
    .bind(attempt)
    .execute(ex)
    .await?;
    Ok(())
}

/// A job's stored curve: its progress reports as JSON, by step.
pub async fn progress_history<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
) -> sqlx::Result<Vec<String>> {
    let rows =
        sqlx::query("SELECT progress_json FROM job_progress WHERE job_id = $1 ORDER BY step")
            .bind(id)
            .fetch_all(ex)
            .await?;
    Ok(rows.iter().map(|r| r.get(0)).collect())
}
