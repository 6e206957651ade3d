//! Datasets (`/v1/datasets`) and their traces (`/v1/datasets/{id}/traces`).

use serde::{Deserialize, Serialize};

use crate::domain::{HierarchySpec, Schema, SchemaSpec, TraceSpec};

pub use crate::store::traces::TraceSummary;

/// `POST /v1/datasets`: a name, either a preset or a whole schema, and optionally the
/// hierarchy annotated uploads are replayed through. (The server reads the body field by
/// field, to point at the one that is wrong; this is what a client sends.)
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CreateDataset {
    pub name: String,
    #[serde(flatten)]
    pub source: DatasetSource,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hierarchy: Option<DatasetHierarchy>,
}

/// A dataset's hierarchy as `POST /v1/datasets` takes it: a preset's name (that environment's
/// hierarchy) or a whole hierarchy object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum DatasetHierarchy {
    /// `"hierarchy": "bubblesort"`.
    Preset(String),
    /// `"hierarchy": {"root", "procedures"}`.
    Spec(HierarchySpec),
}

impl DatasetHierarchy {
    /// The hierarchy it names: a preset's (`None` when no environment has that name) or the
    /// object itself.
    pub fn spec(&self) -> Option<HierarchySpec> {
        match self {
            DatasetHierarchy::Preset(name) => crate::envs::get(name).map(|e| e.hierarchy_spec()),
            DatasetHierarchy::Spec(spec) => Some(spec.clone()),
        }
    }
}

/// Where a new dataset's schema comes from.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(untagged)]
pub enum DatasetSource {
    /// A built-in environment's schema, by preset name (`{"preset": "bubblesort"}`).
    Preset { preset: String },
    /// `{"observation_dim", "actions", "task_dim"}`.
    Schema(SchemaSpec),
}

impl CreateDataset {
    /// A dataset with a preset's schema.
    pub fn preset(name: impl Into<String>, preset: impl Into<String>) -> CreateDataset {
        CreateDataset {
            name: name.into(),
            source: DatasetSource::Preset {
                preset: preset.into(),
            },
            hierarchy: None,
        }
    }

    /// A dataset with its own schema.
    pub fn schema(name: impl Into<String>, spec: SchemaSpec) -> CreateDataset {
        CreateDataset {
            name: name.into(),
            source: DatasetSource::Schema(spec),
            hierarchy: None,
        }
    }

    /// The same dataset, its annotated uploads replayed through `hierarchy`.
    pub fn with_hierarchy(mut self, hierarchy: DatasetHierarchy) -> CreateDataset {
        self.hierarchy = Some(hierarchy);
        self
    }
}

/// A dataset: its schema and what it holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dataset {
    pub id: i64,
    pub name: String,
    #[serde(flatten)]
    pub schema: Schema,
    pub trace_count: i64,
    pub step_count: i64,
    pub annotated_count: i64,
    /// RFC 3339.
    pub created_at: String,
    /// The built-in environment whose schema this is (the dashboard loads its drawing module).
    pub preset: Option<String>,
    /// The hierarchy its annotated uploads are replayed through (given at creation), if any.
    #[serde(default)]
    pub hierarchy: Option<HierarchySpec>,
}

/// `POST /v1/datasets/{id}/traces` as `application/json` (NDJSON sends one [`TraceSpec`] a
/// line instead).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UploadTraces {
    pub traces: Vec<TraceSpec>,
}

/// The answer to an upload: every trace went in, in order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Uploaded {
    pub inserted: usize,
    pub steps: i64,
    pub trace_ids: Vec<i64>,
}
