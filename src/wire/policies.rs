//! Trained policies (`/v1/policies`) and their evaluation (`POST /v1/policies/{id}/evaluate`).

use serde::{Deserialize, Serialize};

use crate::domain::TraceSpec;
use crate::learn::{Evaluation, PolicyConfig, TrainConfig};

/// A policy's metadata (its weights and `config.json` are downloads of their own).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Policy {
    pub id: i64,
    pub job_id: i64,
    pub dataset_id: i64,
    pub algorithm: String,
    /// What rebuilds its models beside the weights.
    pub config: PolicyConfig,
    /// The training config of the job that trained it.
    pub train_config: TrainConfig,
    /// The run's summary ([`crate::learn::TrainMetrics`] as stored: a figure the run could
    /// not compute is `null`, which that type cannot read back).
    pub metrics: serde_json::Value,
    pub weights_bytes: i64,
    pub created_at: String,
    pub links: PolicyLinks,
}

/// Where a policy's downloads are.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyLinks {
    pub weights: String,
    pub config: String,
}

impl PolicyLinks {
    pub fn of(policy_id: i64) -> PolicyLinks {
        PolicyLinks {
            weights: format!("/v1/policies/{policy_id}/weights"),
            config: format!("/v1/policies/{policy_id}/config.json"),
        }
    }
}

/// `POST /v1/policies/{id}/evaluate`: on a dataset's traces or on traces in the request.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Evaluate {
    /// Evaluate on this dataset's traces …
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dataset_id: Option<i64>,
    /// … (at most this many, the first ones) …
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_traces: Option<usize>,
    /// … or on these traces.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub traces: Option<Vec<TraceSpec>>,
}

/// The evaluation, with what it was run on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvaluationAnswer {
    pub policy_id: i64,
    pub source: EvaluationSource,
    #[serde(flatten)]
    pub evaluation: Evaluation,
}

/// What an evaluation ran on: `{"dataset_id": …}` or `"request"` ([`EvaluationSource::REQUEST`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum EvaluationSource {
    Dataset { dataset_id: i64 },
    Request(RequestSource),
}

impl EvaluationSource {
    /// The traces came in the request.
    pub const REQUEST: EvaluationSource = EvaluationSource::Request(RequestSource::Request);
}

/// The traces came in the request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RequestSource {
    Request,
}

/// `PUT /v1/datasets/{id}/aliases/{name}`: point the alias at this policy of the dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MoveAlias {
    pub policy_id: i64,
}

/// A named alias (e.g. `production`) of a dataset's lineage and the policy it points at.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Alias {
    pub dataset_id: i64,
    pub name: String,
    pub policy_id: i64,
    /// Where it pointed before its last move (`null`: that move created it).
    pub previous_policy_id: Option<i64>,
    /// Moves so far, its creation included.
    pub moves: i64,
    pub moved_at: String,
}

/// `GET /v1/datasets/{id}/aliases`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AliasList {
    pub items: Vec<Alias>,
}

/// One move of an alias: who (the token), when, from which policy to which.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AliasMove {
    pub id: i64,
    pub from_policy_id: Option<i64>,
    pub to_policy_id: i64,
    /// The id and name of the token that moved it.
    pub token_id: String,
    pub token_name: String,
    pub moved_at: String,
}

/// `GET /v1/datasets/{id}/aliases/{name}/history`: every move, newest first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AliasHistory {
    pub dataset_id: i64,
    pub name: String,
    pub moves: Vec<AliasMove>,
}
