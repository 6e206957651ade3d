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
pub use datasets::{
    CreateDataset, Dataset, DatasetHierarchy, DatasetSource, TraceSummary, UploadTraces, Uploaded,
};
pub use feedback::{
    CreateFeedback, FeedbackCreated, FeedbackSummary, LabelRequest, RoundCost, Trajectory,
    TrajectorySegment,
};
pub use health::{Health, Ready, Workers};
pub use jobs::{CreateJob, Job, JobAttempt, JobEvent, Progress, WarmStart};
pub use policies::{
    Alias, AliasHistory, AliasList, AliasMove, Evaluate, EvaluationAnswer, EvaluationSource,
    MoveAlias, Policy, PolicyLinks,
};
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

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;

    fn round_trip<T: Serialize + serde::de::DeserializeOwned + PartialEq + std::fmt::Debug>(
        v: serde_json::Value,
    ) -> T {
        let t: T = serde_json::from_value(v.clone()).unwrap();
        assert_eq!(serde_json::to_value(&t).unwrap(), v);
        t
    }

    #[test]
    fn a_dataset_carries_its_schema_at_the_top_level() {
        let d: Dataset = round_trip(json!({
            "id": 3, "name": "bs", "observation_dim": 2, "actions": ["a", {"name": "b", "arg_choices": 4}],
            "task_dim": 1, "trace_count": 0, "step_count": 0, "annotated_count": 0,
            "created_at": "2026-01-01T00:00:00Z", "preset": null, "hierarchy": null,
        }));
        assert_eq!(d.schema.observation_dim(), 2);
    }

    #[test]
    fn a_new_dataset_names_a_preset_or_gives_a_schema() {
        let preset = CreateDataset::preset("bs", "bubblesort");
        assert_eq!(
            serde_json::to_value(&preset).unwrap(),
            json!({"name": "bs", "preset": "bubblesort"})
        );
        let own: CreateDataset =
            serde_json::from_value(json!({"name": "x", "observation_dim": 2, "actions": ["a"]}))
                .unwrap();
        assert!(matches!(own.source, DatasetSource::Schema(_)));
        assert_eq!(own.hierarchy, None);
    }

    #[test]
    fn a_new_datasets_hierarchy_is_a_presets_name_or_an_object() {
        let named = CreateDataset::preset("bs", "bubblesort")
            .with_hierarchy(DatasetHierarchy::Preset("bubblesort".into()));
        assert_eq!(
            serde_json::to_value(&named).unwrap(),
            json!({"name": "bs", "preset": "bubblesort", "hierarchy": "bubblesort"})
        );
        let spec = crate::envs::bubblesort::hierarchy_spec();
        assert_eq!(
            named.hierarchy.as_ref().unwrap().spec().as_ref(),
            Some(&spec)
        );
        let given: CreateDataset = serde_json::from_value(json!({
            "name": "x", "observation_dim": 22, "actions": ["a"], "hierarchy": spec,
        }))
        .unwrap();
        assert!(matches!(given.source, DatasetSource::Schema(_)));
        assert_eq!(given.hierarchy, Some(DatasetHierarchy::Spec(spec)));
        assert_eq!(DatasetHierarchy::Preset("chess".into()).spec(), None);
    }

    #[test]
    fn the_act_answer_is_the_step_answer_and_its_state() {
        let a: ActAnswer = round_trip(json!({
            "action": "swap", "arg": 2, "done": false, "stack": ["sort"], "state": "s.m",
            "policy_id": 4,
        }));
        assert_eq!((a.answer.arg, a.policy_id), (Some(2), 4));
        round_trip::<ActAnswer>(
            json!({"action": null, "done": true, "stack": [], "state": "s", "policy_id": 1}),
        );
    }

    #[test]
    fn an_evaluation_names_its_source() {
        let e = json!({"traces": 2, "exact_match": 0.5, "per_step_accuracy": 0.75,
                       "structure_recovery": null});
        let mut on_dataset = e.clone();
        on_dataset["policy_id"] = json!(1);
        on_dataset["source"] = json!({"dataset_id": 4});
        let a: EvaluationAnswer = round_trip(on_dataset);
        assert_eq!(a.source, EvaluationSource::Dataset { dataset_id: 4 });
        let mut inline = e;
        inline["policy_id"] = json!(1);
        inline["source"] = json!("request");
        round_trip::<EvaluationAnswer>(inline);
    }

    #[test]
    fn a_batch_item_holds_its_answer_or_its_problem() {
        round_trip::<BatchAnswer>(json!({"results": [
            {"session_id": "a", "ok": true, "result": {"action": "swap", "done": false, "stack": []}},
            {"session_id": "b", "ok": false, "error": {
                "type": "urn:hilt:problem:not-found", "title": "Not Found", "status": 404,
                "detail": "no session \"b\""}},
        ]}));
    }

    #[test]
    fn a_problem_keeps_its_pointer_and_extensions() {
        let p: Problem = round_trip(json!({
            "type": "urn:hilt:problem:invalid-field", "title": "Unprocessable Entity",
            "status": 422, "detail": "must be a number", "pointer": "/traces/0",
            "errors": [{"pointer": "/traces/0", "detail": "must be a number"}], "line": 3,
        }));
        assert_eq!(
            p.to_string(),
            "422 Unprocessable Entity: must be a number (at /traces/0) (line 3)"
        );
    }
}
