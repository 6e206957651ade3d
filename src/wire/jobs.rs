//! Training jobs (`/v1/jobs`): the request that queues one, the job as it is answered, and
//! the server-sent events that follow it.

use serde::{Deserialize, Serialize};

use crate::domain::HierarchySpec;
use crate::learn::TrainConfig;
use crate::store::jobs::JobStatus;

/// `POST /v1/jobs`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreateJob {
    pub dataset_id: i64,
    /// `hvil`, `bc-lstm` or `bc-mlp` (checked by the server, which names the field).
    pub algorithm: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hierarchy: Option<HierarchySpec>,
    /// A built-in environment's hierarchy, by preset name (instead of `hierarchy`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<String>,
    /// Absent: every default.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config: Option<TrainConfig>,
    /// Start from this policy's weights (a DAgger round retrains its predecessor).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub warm_start: Option<WarmStart>,
}

impl CreateJob {
    /// A job of `algorithm` on `dataset_id` with the server's defaults.
    pub fn new(dataset_id: i64, algorithm: impl Into<String>) -> CreateJob {
        CreateJob {
            dataset_id,
            algorithm: algorithm.into(),
            hierarchy: None,
            preset: None,
            config: None,
            warm_start: None,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WarmStart {
    pub policy_id: i64,
}

/// A job's live metrics: the last report, or zeros and nulls before the first one.
/// (The figures are `null` until training reports them, so they are options here where
/// [`crate::learn::Progress`], which the trainer reports, has plain numbers.)
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// Training traces seen so far.
    pub step: usize,
    pub total_steps: usize,
    pub loss: Option<f64>,
    /// HVIL: the KL (negative ELBO) per trace of the last batch; BC: the cross-entropy.
    pub kl: Option<f64>,
    pub validation_exact_match: Option<f64>,
    pub best_validation_exact_match: Option<f64>,
    pub traces_per_second: Option<f64>,
    pub eta_seconds: Option<f64>,
}

impl Progress {
    /// Before the first report.
    pub fn zero(total_steps: usize) -> Progress {
        Progress {
            step: 0,
            total_steps,
            loss: None,
            kl: None,
            validation_exact_match: None,
            best_validation_exact_match: None,
            traces_per_second: None,
            eta_seconds: None,
        }
    }
}

/// A number the trainer reports; not finite (JSON `null`) is none.
fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

impl From<crate::learn::Progress> for Progress {
    fn from(p: crate::learn::Progress) -> Progress {
        Progress {
            step: p.step,
            total_steps: p.total_steps,
            loss: finite(p.loss),
            kl: p.kl.and_then(finite),
            validation_exact_match: p.validation_exact_match.and_then(finite),
            best_validation_exact_match: p.best_validation_exact_match.and_then(finite),
            traces_per_second: finite(p.traces_per_second),
            eta_seconds: finite(p.eta_seconds),
        }
    }
}

/// A job, as every job route answers it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Job {
    pub id: i64,
    pub dataset_id: i64,
    pub algorithm: String,
    pub status: JobStatus,
    pub progress: Progress,
    pub policy_id: Option<i64>,
    pub error: Option<String>,
    /// The attempt running or last run (0 before the first).
    pub attempt: i64,
    pub max_attempts: i64,
    pub failed_attempts: i64,
    /// When a failed attempt is retried (RFC 3339).
    pub retry_at: Option<String>,
    pub resumed_from_step: Option<i64>,
    pub checkpoint_step: Option<i64>,
    pub cancel_requested: bool,
    pub warm_start: Option<WarmStart>,
    pub config: TrainConfig,
    pub hierarchy: Option<HierarchySpec>,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    pub heartbeat_at: Option<String>,
    /// A succeeded job's policy on its own training demos, with a warning when it underfits;
    /// null before the job succeeds.
    #[serde(default)]
    pub training_fit: Option<crate::learn::TrainingFit>,
    /// A succeeded job's model selection (`config.select`): every run's held-out figures and
    /// the choice; null without one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selection: Option<crate::learn::Selection>,
    /// The history of its attempts: `GET /v1/jobs/{id}` only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub attempts: Option<Vec<JobAttempt>>,
}

/// One attempt of a job: where it resumed from and how it ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobAttempt {
    pub attempt: i64,
    /// `host:pid:index`.
    pub worker_id: Option<String>,
    pub started_at: String,
    pub resumed_from_step: Option<i64>,
    pub ended_at: Option<String>,
    /// `succeeded`, `failed`, `cancelled`, `retried`, `released`, or `null` while it runs.
    pub outcome: Option<String>,
    pub error: Option<String>,
}

/// One server-sent event of `GET /v1/jobs/{id}/events`.
#[derive(Debug, Clone, PartialEq)]
pub enum JobEvent {
    /// First: the job's stored curve (at most 2048 reports).
    History(Vec<Progress>),
    /// The job, when its status changes.
    Status(Box<Job>),
    /// A report while it runs.
    Progress(Progress),
    /// The job as it ended; the stream closes after it.
    End(Box<Job>),
    /// The job can no longer be read; the stream closes after it.
    Error(String),
}

impl JobEvent {
    /// The SSE event name.
    pub fn name(&self) -> &'static str {
        match self {
            JobEvent::History(_) => "history",
            JobEvent::Status(_) => "status",
            JobEvent::Progress(_) => "progress",
            JobEvent::End(_) => "end",
            JobEvent::Error(_) => "error",
        }
    }

    /// The SSE data line.
    pub fn data(&self) -> String {
        let json = |r: serde_json::Result<String>| r.expect("an event serialises");
        match self {
            JobEvent::History(h) => json(serde_json::to_string(h)),
            JobEvent::Status(j) | JobEvent::End(j) => json(serde_json::to_string(j)),
            JobEvent::Progress(p) => json(serde_json::to_string(p)),
            JobEvent::Error(e) => e.clone(),
        }
    }

    /// Reads an event from its name and data; `None` for a name this API does not send.
    pub fn parse(event: &str, data: &str) -> Option<serde_json::Result<JobEvent>> {
        Some(match event {
            "history" => serde_json::from_str(data).map(JobEvent::History),
            "status" => serde_json::from_str(data).map(JobEvent::Status),
            "progress" => serde_json::from_str(data).map(JobEvent::Progress),
            "end" => serde_json::from_str(data).map(JobEvent::End),
            "error" => Ok(JobEvent::Error(data.to_string())),
            _ => return None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn progress_before_the_first_report_is_zeros_and_nulls() {
        let v = serde_json::to_value(Progress::zero(40)).unwrap();
        assert_eq!(
            v,
            serde_json::json!({
                "step": 0, "total_steps": 40, "loss": null, "kl": null,
                "validation_exact_match": null, "best_validation_exact_match": null,
                "traces_per_second": null, "eta_seconds": null,
            })
        );
    }

    #[test]
    fn a_reported_progress_reads_back_as_the_trainer_wrote_it() {
        let p = crate::learn::Progress {
            step: 8,
            total_steps: 40,
            loss: 1.5,
            kl: Some(0.25),
            validation_exact_match: None,
            best_validation_exact_match: Some(0.5),
            traces_per_second: 700.0,
            eta_seconds: f64::NAN,
            training_fit: None,
            selection: None,
        };
        let stored = serde_json::to_string(&p).unwrap();
        let read: Progress = serde_json::from_str(&stored).unwrap();
        assert_eq!(read, Progress::from(p.clone()));
        assert_eq!(serde_json::to_string(&read).unwrap(), stored);
    }

    #[test]
    fn events_read_back_from_their_name_and_data() {
        let ev = JobEvent::Progress(Progress::zero(3));
        let back = JobEvent::parse(ev.name(), &ev.data()).unwrap().unwrap();
        assert_eq!(back, ev);
        assert!(JobEvent::parse("message", "{}").is_none());
    }
}
