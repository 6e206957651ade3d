//! The job queue.
//!
//! A worker claims a job in one `UPDATE … RETURNING` that bumps its `attempt`; every later write
//! of that worker is fenced with `WHERE id = ? AND attempt = ? AND status = 'running'`, so once
//! another worker has claimed the job (after the first one's lease expired) the stale worker's
//! writes change nothing and it learns that it lost the job.

use serde::{Deserialize, Serialize};
use sqlx::{Executor, Row, Sqlite};

use super::now_ms;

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
}

const COLUMNS: &str = "id, dataset_id, algorithm, hierarchy_json, config_json, status, attempt,
    max_attempts, cancel_requested, progress_json, error, policy_id, created_at, started_at,
    finished_at, updated_at, lease_expires_at, heartbeat_at";

fn decode(r: sqlx::sqlite::SqliteRow) -> sqlx::Result<JobRow> {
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
        cancel_requested: r.get(8),
        progress_json: r.get(9),
        error: r.get(10),
        policy_id: r.get(11),
        created_at: r.get(12),
        started_at: r.get(13),
        finished_at: r.get(14),
        updated_at: r.get(15),
        lease_expires_at: r.get(16),
        heartbeat_at: r.get(17),
    })
}

/// What a new job is made of.
pub struct NewJob<'a> {
    pub dataset_id: i64,
    pub algorithm: &'a str,
    pub hierarchy_json: Option<&'a str>,
    pub config_json: &'a str,
    pub max_attempts: i64,
}

pub async fn insert<'e, E: Executor<'e, Database = Sqlite>>(
    ex: E,
    job: &NewJob<'_>,
) -> sqlx::Result<JobRow> {
    let now = now_ms();
    let row = sqlx::query(&format!(
        "INSERT INTO jobs (dataset_id, algorithm, hierarchy_json, config_json, max_attempts,
             created_at, updated_at)
         VALUES (?, ?, ?, ?, ?, ?, ?) RETURNING {COLUMNS}"
    ))
    .bind(job.dataset_id)
    .bind(job.algorithm)
    .bind(job.hierarchy_json)
    .bind(job.config_json)
    .bind(job.max_attempts)
    .bind(now)
    .bind(now)
    .fetch_one(ex)
    .await?;
    decode(row)
}

pub async fn get<'e, E: Executor<'e, Database = Sqlite>>(
    ex: E,
    id: i64,
) -> sqlx::Result<Option<JobRow>> {
    let row = sqlx::query(&format!("SELECT {COLUMNS} FROM jobs WHERE id = ?"))
        .bind(id)
        .fetch_optional(ex)
        .await?;
    row.map(decode).transpose()
}

/// Jobs with `id > after`, oldest first, optionally of one dataset and one status.
pub async fn list<'e, E: Executor<'e, Database = Sqlite>>(
    ex: E,
    after: i64,
    limit: i64,
    dataset_id: Option<i64>,
    status: Option<JobStatus>,
) -> sqlx::Result<Vec<JobRow>> {
    let rows = sqlx::query(&format!(
        "SELECT {COLUMNS} FROM jobs WHERE id > ?
             AND (? IS NULL OR dataset_id = ?) AND (? IS NULL OR status = ?)
         ORDER BY id LIMIT ?"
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

/// Claims the oldest runnable job: a queued one, or a running one whose lease has expired and
/// that has attempts left (its worker died). Bumps `attempt`, the fencing token.
pub async fn claim<'e, E: Executor<'e, Database = Sqlite>>(
    ex: E,
    worker_id: &str,
    lease_ms: i64,
) -> sqlx::Result<Option<JobRow>> {
    let now = now_ms();
    let row = sqlx::query(&format!(
        "UPDATE jobs SET status = 'running', attempt = attempt + 1, worker_id = ?1,
             lease_expires_at = ?2 + ?3, heartbeat_at = ?2, started_at = coalesce(started_at, ?2),
             updated_at = ?2, error = NULL
         WHERE id = (
             SELECT id FROM jobs
             WHERE status = 'queued'
                OR (status = 'running' AND lease_expires_at < ?2 AND attempt < max_attempts
                    AND cancel_requested = 0)
             ORDER BY id LIMIT 1)
         RETURNING {COLUMNS}"
    ))
    .bind(worker_id)
    .bind(now)
    .bind(lease_ms)
    .fetch_optional(ex)
    .await?;
    row.map(decode).transpose()
}

/// Ends running jobs whose lease expired and that will not be claimed again: cancelled if a
/// cancel was asked for, failed once their attempts are used up. Returns how many it ended.
pub async fn reap_expired<'e, E: Executor<'e, Database = Sqlite>>(ex: E) -> sqlx::Result<u64> {
    let now = now_ms();
    let r = sqlx::query(
        "UPDATE jobs SET
             status = CASE WHEN cancel_requested = 1 THEN 'cancelled' ELSE 'failed' END,
             error = CASE WHEN cancel_requested = 1 THEN NULL
                     ELSE 'the worker stopped answering (lease expired) on its last attempt' END,
             finished_at = ?1, updated_at = ?1, lease_expires_at = NULL
         WHERE status = 'running' AND lease_expires_at < ?1
           AND (cancel_requested = 1 OR attempt >= max_attempts)",
    )
    .bind(now)
    .execute(ex)
    .await?;
    Ok(r.rows_affected())
}

/// Renews the lease and records progress. `Ok(None)`: the fence failed (the job is no longer
/// this attempt's); otherwise whether a cancel has been requested.
pub async fn heartbeat<'e, E: Executor<'e, Database = Sqlite>>(
    ex: E,
    id: i64,
    attempt: i64,
    lease_ms: i64,
    progress_json: Option<&str>,
) -> sqlx::Result<Option<bool>> {
    let now = now_ms();
    let row = sqlx::query(
        "UPDATE jobs SET lease_expires_at = ?1 + ?2, heartbeat_at = ?1, updated_at = ?1,
             progress_json = coalesce(?3, progress_json)
         WHERE id = ?4 AND attempt = ?5 AND status = 'running'
         RETURNING cancel_requested",
    )
    .bind(now)
    .bind(lease_ms)
    .bind(progress_json)
    .bind(id)
    .bind(attempt)
    .fetch_optional(ex)
    .await?;
    Ok(row.map(|r| r.get::<bool, _>(0)))
}

/// Saves the job's checkpoint (replacing the previous one), fenced; false if the fence failed.
pub async fn save_checkpoint<'e, E: Executor<'e, Database = Sqlite>>(
    ex: E,
    id: i64,
    attempt: i64,
    step: i64,
    bytes: &[u8],
) -> sqlx::Result<bool> {
    let r = sqlx::query(
        "INSERT INTO job_checkpoints (job_id, attempt, step, bytes, created_at)
         SELECT ?1, ?2, ?3, ?4, ?5
         WHERE EXISTS (SELECT 1 FROM jobs WHERE id = ?1 AND attempt = ?2 AND status = 'running')
         ON CONFLICT (job_id) DO UPDATE SET attempt = excluded.attempt, step = excluded.step,
             bytes = excluded.bytes, created_at = excluded.created_at",
    )
    .bind(id)
    .bind(attempt)
    .bind(step)
    .bind(bytes)
    .bind(now_ms())
    .execute(ex)
    .await?;
    Ok(r.rows_affected() == 1)
}

/// The job's latest checkpoint: `(step, bytes)`.
pub async fn load_checkpoint<'e, E: Executor<'e, Database = Sqlite>>(
    ex: E,
    id: i64,
) -> sqlx::Result<Option<(i64, Vec<u8>)>> {
    let row = sqlx::query("SELECT step, bytes FROM job_checkpoints WHERE job_id = ?")
        .bind(id)
        .fetch_optional(ex)
        .await?;
    Ok(row.map(|r| (r.get(0), r.get(1))))
}

/// Ends a running job, fenced; false if the fence failed.
pub async fn finish<'e, E: Executor<'e, Database = Sqlite>>(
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
        "UPDATE jobs SET status = ?1, error = ?2, policy_id = ?3,
             progress_json = coalesce(?4, progress_json), finished_at = ?5, updated_at = ?5,
             lease_expires_at = NULL
         WHERE id = ?6 AND attempt = ?7 AND status = 'running'",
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
    let Some(job) = get(&mut **tx, id).await? else {
        return Ok(CancelOutcome::NotFound);
    };
    let now = now_ms();
    Ok(match job.status {
        JobStatus::Queued => {
            sqlx::query(
                "UPDATE jobs SET status = 'cancelled', cancel_requested = 1, finished_at = ?1,
                     updated_at = ?1 WHERE id = ?2",
            )
            .bind(now)
            .bind(id)
            .execute(&mut **tx)
            .await?;
            CancelOutcome::Cancelled
        }
        JobStatus::Running => {
            sqlx::query("UPDATE jobs SET cancel_requested = 1, updated_at = ?1 WHERE id = ?2")
                .bind(now)
                .bind(id)
                .execute(&mut **tx)
                .await?;
            CancelOutcome::Requested
        }
        s => CancelOutcome::AlreadyEnded(s),
    })
}
