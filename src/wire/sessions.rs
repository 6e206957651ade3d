//! Rollouts: sessions (`/v1/policies/{id}/sessions`, `/v1/sessions/{id}[/step]`), the batch
//! step (`/v1/sessions/batch`) and the stateless `/v1/policies/{id}/act`.

use std::borrow::Cow;

use serde::{Deserialize, Serialize};

use super::Problem;

/// `POST /v1/policies/{id}/sessions`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreateSession {
    /// The task vector (`task_dim` values; empty for a schema without one).
    #[serde(default)]
    pub task: Vec<f32>,
    /// Continuous actions: draw each value from the policy's Gaussian instead of answering
    /// its mean (the default, deterministic).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub sample: bool,
    /// An hg-dagger-q policy only: its options act ε-greedily with this `epsilon` (in
    /// `[0, 1]`) instead of greedily (the default). Refused for any other policy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epsilon: Option<f64>,
}

/// The largest reward magnitude a step may carry.
pub const MAX_REWARD: f64 = 1e9;

/// Why a step's `reward` is refused, if it is: it must be finite, within ±[`MAX_REWARD`]
/// (the single step and every batch item check it so).
pub fn reward_problem(r: f64) -> Option<String> {
    (!(r.is_finite() && r.abs() <= MAX_REWARD))
        .then(|| format!("must be a finite number between -{MAX_REWARD:e} and {MAX_REWARD:e}"))
}

/// The session opened.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionCreated {
    pub id: String,
    pub policy_id: i64,
    pub idle_timeout_seconds: u64,
}

/// `POST /v1/sessions/{id}/step`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Step {
    /// The observation as JSON numbers; or, instead, `observation_f32`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub observation: Vec<f32>,
    /// The observation in its compact form: the standard base64 of its values as
    /// little-endian `f32` ([`encode_f32`]). Exactly one of the two is given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub observation_f32: Option<String>,
    /// The reward the environment gave for the session's previous action (none on the first
    /// step): stored with the recorded trajectory as replay data.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reward: Option<f64>,
    /// The environment ended the episode after the previous action: `observation` is its
    /// last one, the policy takes no step, and the session finishes (`reward` required).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub terminated: bool,
}

impl Step {
    /// A step carrying only an observation.
    pub fn new(observation: Vec<f32>) -> Step {
        Step {
            observation,
            observation_f32: None,
            reward: None,
            terminated: false,
        }
    }

    /// A step carrying only an observation, in the compact form.
    pub fn compact(observation: &[f32]) -> Step {
        Step {
            observation: Vec::new(),
            observation_f32: Some(encode_f32(observation)),
            reward: None,
            terminated: false,
        }
    }

    /// The observation, from whichever form the step carries; `Err((field, problem))` when it
    /// carries both, or a compact form that does not decode to finite numbers.
    pub fn observation(&self) -> Result<Cow<'_, [f32]>, (&'static str, String)> {
        match &self.observation_f32 {
            None => Ok(Cow::Borrowed(&self.observation)),
            Some(_) if !self.observation.is_empty() => Err((
                "/observation_f32",
                "give the observation once: observation or observation_f32, not both".into(),
            )),
            Some(s) => decode_f32(s)
                .map(Cow::Owned)
                .map_err(|e| ("/observation_f32", e)),
        }
    }
}

/// The compact form of an observation: standard base64 (with padding) of its values as
/// little-endian `f32`, 4 bytes each.
pub fn encode_f32(values: &[f32]) -> String {
    use base64::Engine;
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// The values of a compact observation ([`encode_f32`]): every one finite.
pub fn decode_f32(s: &str) -> Result<Vec<f32>, String> {
    use base64::Engine;
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(s)
        .map_err(|e| format!("not standard base64: {e}"))?;
    if bytes.len() % 4 != 0 {
        return Err(format!(
            "{} bytes: little-endian f32 values take 4 bytes each",
            bytes.len()
        ));
    }
    let values: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(format!("value {i} is not a finite number")),
        None => Ok(values),
    }
}

/// The answer to one observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepAnswer {
    /// The action's name, `null` for termination.
    pub action: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub arg: Option<u32>,
    /// The value of a continuous action (its `dim` numbers, within its bounds).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub value: Option<Vec<f32>>,
    pub done: bool,
    /// Procedure names, root first.
    pub stack: Vec<String>,
}

/// `GET /v1/sessions/{id}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionInfo {
    pub id: String,
    pub policy_id: i64,
    pub steps: u64,
    pub done: bool,
    pub age_seconds: f64,
    pub idle_seconds: f64,
}

/// `POST /v1/sessions/batch`: one step of each of many sessions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchStep {
    pub steps: Vec<BatchItem>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchItem {
    pub session_id: String,
    pub observation: Vec<f32>,
    /// As [`Step::reward`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reward: Option<f64>,
    /// As [`Step::terminated`].
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub terminated: bool,
}

/// The batch's answers, in the request's order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BatchAnswer {
    pub results: Vec<BatchResult>,
}

/// One item's outcome: its answer, or its problem (with a pointer into the request).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BatchResult {
    pub session_id: String,
    pub ok: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result: Option<StepAnswer>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<Problem>,
}

impl BatchResult {
    pub fn of(session_id: String, outcome: Result<StepAnswer, Problem>) -> BatchResult {
        match outcome {
            Ok(a) => BatchResult {
                session_id,
                ok: true,
                result: Some(a),
                error: None,
            },
            Err(p) => BatchResult {
                session_id,
                ok: false,
                result: None,
                error: Some(p),
            },
        }
    }
}

/// `POST /v1/policies/{id}/act`: the client holds the rollout's (signed, opaque) state.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Act {
    /// The state `/act` returned last; absent to start a rollout.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<String>,
    /// The task, to start a rollout (without `state`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task: Option<Vec<f32>>,
    pub observation: Vec<f32>,
}

/// The step's answer and the state to send with the next observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActAnswer {
    #[serde(flatten)]
    pub answer: StepAnswer,
    pub state: String,
    /// The policy that took the step (through an alias: the one the episode started on).
    pub policy_id: i64,
}
