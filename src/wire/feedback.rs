//! Interactive imitation: a session's recorded trajectory, the teacher's feedback on it and a
//! dataset's feedback cost (see [`crate::learn::feedback`] for what each kind means).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::learn::feedback::StepView;
use crate::learn::rollout::DecisionRef;

/// `GET /v1/sessions/{id}/trajectory`: what the rollout did, step by step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    pub session_id: String,
    pub policy_id: i64,
    pub task: Vec<f32>,
    pub done: bool,
    pub terminated: bool,
    /// More steps were taken than a trajectory keeps: it takes no feedback.
    pub truncated: bool,
    pub steps: Vec<StepView>,
    /// The root's decisions.
    pub high_level: Vec<DecisionRef>,
    pub segments: Vec<TrajectorySegment>,
}

/// What the root delegated to one sub-procedure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrajectorySegment {
    pub index: usize,
    /// The callee's name.
    pub subgoal: Option<String>,
    pub root: DecisionRef,
    pub decisions: Vec<DecisionRef>,
    /// The step at which control was back at the root; `null` when the episode ended inside.
    pub returned_at: Option<usize>,
}

/// `POST /v1/sessions/{id}/feedback`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreateFeedback {
    /// The dataset the feedback is aggregated into.
    pub dataset_id: i64,
    /// The interactive round, for provenance.
    #[serde(default)]
    pub round: i64,
    /// `full_inspection`, `full_labels`, `high_level_labels`, `low_level_labels` or
    /// `low_level_inspection` (checked by the server, which names the field).
    pub kind: String,
    /// Inspections: the verdict.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub passed: Option<bool>,
    /// Low-level kinds: which segment (the root's n-th call).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segment: Option<usize>,
    /// Label kinds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub labels: Option<Vec<LabelRequest>>,
}

/// The teacher's choice at one decision of the rollout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelRequest {
    pub step: usize,
    pub decision: usize,
    /// A callee's name, `null` to return.
    pub choice: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arg: Option<u32>,
}

/// The feedback stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeedbackCreated {
    pub id: i64,
    pub dataset_id: i64,
    pub session_id: String,
    pub policy_id: i64,
    pub round: i64,
    pub kind: String,
    pub cost: i64,
    /// Labels it holds.
    pub labels: usize,
}

/// `GET /v1/datasets/{id}/feedback`: expert cost by kind, overall and per round.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeedbackSummary {
    pub dataset_id: i64,
    /// Units by kind (one per label, one per inspection).
    pub cost: BTreeMap<String, i64>,
    /// Pieces of feedback by kind.
    pub count: BTreeMap<String, i64>,
    pub labels: i64,
    pub inspections: i64,
    pub rounds: Vec<RoundCost>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoundCost {
    pub round: i64,
    pub cost: BTreeMap<String, i64>,
}
