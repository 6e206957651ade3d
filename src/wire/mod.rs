//! The wire types: one serde struct for every request and response body of the HTTP API
//! (`api/openapi.yaml`), shared by the server's handlers, the CLI client, the benches and the
//! tests, and the one typed HTTP client ([`client::Client`]) they call the API with.
//!
//! Where a domain or learning type already is the wire form (a schema, a hierarchy, a trace,
//! a training config, an evaluation, a policy's config) it is used as it is, not copied.
//!
//! Layering: above `domain`, `learn` and `store` (whose types some bodies carry), below
//! `serving`, `http` and `cli`.

pub mod client;
pub mod datasets;
pub mod feedback;
pub mod health;
pub mod jobs;
pub mod policies;
pub mod problem;
pub mod sessions;
pub mod tokens;

use serde::{Deserialize, Serialize};

pub use client::Client;
pub use datasets::{CreateDataset, Dataset, DatasetSource, TraceSummary, UploadTraces, Uploaded};
pub use feedback::{
    CreateFeedback, FeedbackCreated, FeedbackSummary, LabelRequest, RoundCost, Trajectory,
    TrajectorySegment,
};
pub use health::{Health, Ready, Workers};
pub use jobs::{CreateJob, Job, JobAttempt, JobEvent, Progress, WarmStart};
pub use policies::{Evaluate, EvaluationAnswer, EvaluationSource, Policy, PolicyLinks};
pub use problem::{FieldProblem, Problem};
pub use sessions::{
    Act, ActAnswer, BatchAnswer, BatchItem, BatchResult, BatchStep, CreateSession, SessionCreated,
    SessionInfo, Step, StepAnswer,
};
pub use tokens::{CreateToken, TokenCreated, TokenInfo, TokenList};

/// A page of a listing with the cursor of the next page (`null` on the last page).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Page<T> {
    pub items: Vec<T>,
    pub next_cursor: Option<String>,
}

impl<T> Page<T> {
    /// Builds a page from up to `limit + 1` rows fetched (the extra row says there is more).
    pub fn from_rows(mut rows: Vec<T>, limit: i64, cursor_of: impl Fn(&T) -> i64) -> Page<T> {
        let more = rows.len() as i64 > limit;
        rows.truncate(limit as usize);
        let next_cursor = if more {
            rows.last().map(|r| cursor_of(r).to_string())
        } else {
            None
        };
        Page {
            items: rows,
            next_cursor,
        }
    }
}
