//! Domain types that parse their input: a value of these types is valid by construction.
//!
//! Every parse error carries a JSON pointer to the offending field (RFC 6901), so the HTTP
//! layer can answer with a problem+json body that names it.

mod hierarchy;
mod schema;
mod trace;

pub use hierarchy::{Callee, Hierarchy, HierarchySpec, ProcId, Procedure, ProcedureSpec};
pub use schema::{
    ActionId, ActionSpec, ContinuousSpec, GoalSpec, ObservationShape, OrdinalSpec, Schema,
    SchemaSpec, MAX_VALUE_DIM,
};
pub use trace::{Annotation, Decision, DecisionSpec, StepSpec, Trace, TraceSpec, MAX_TRACE_STEPS};

/// A validation failure that names the field it is about.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{pointer}: {message}")]
pub struct FieldError {
    /// JSON pointer to the offending field, e.g. `/traces/3/steps/17/observation`.
    pub pointer: String,
    pub message: String,
}

impl FieldError {
    pub fn new(pointer: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            pointer: pointer.into(),
            message: message.into(),
        }
    }

    /// The same error with `prefix` put in front of its pointer (for nesting).
    pub fn under(mut self, prefix: &str) -> Self {
        self.pointer = format!("{prefix}{}", self.pointer);
        self
    }
}

/// A JSON pointer (RFC 6901) from a serde path, e.g. `traces[3].steps[17]` → `/traces/3/steps/17`.
pub fn pointer_of(path: &serde_path_to_error::Path) -> String {
    use serde_path_to_error::Segment;
    let mut out = String::new();
    for seg in path.iter() {
        match seg {
            Segment::Seq { index } => {
                out.push('/');
                out.push_str(&index.to_string());
            }
            Segment::Map { key } | Segment::Enum { variant: key } => {
                out.push('/');
                out.push_str(&key.replace('~', "~0").replace('/', "~1"));
            }
            Segment::Unknown => {}
        }
    }
    out
}
