//! `application/problem+json` (RFC 9457): every error answer of the API.

use std::fmt;

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

/// A problem object. Client errors name what is wrong and, for a bad field, point at it with a
/// JSON pointer into the request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Problem {
    /// `urn:hilt:problem:<kind>`.
    #[serde(rename = "type", default)]
    pub kind: String,
    #[serde(default)]
    pub title: String,
    pub status: u16,
    #[serde(default)]
    pub detail: String,
    /// The offending field of the request.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pointer: Option<String>,
    /// The same field, as the list RFC 9457 suggests.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub errors: Option<Vec<FieldProblem>>,
    /// Extension members (`line`, `limit_bytes`, `workers`, `trace_id`, …).
    #[serde(flatten)]
    pub extensions: Map<String, Value>,
}

/// One entry of [`Problem::errors`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldProblem {
    pub pointer: String,
    pub detail: String,
}

impl Problem {
    /// The problem a non-problem error answer stands for (a proxy's HTML page, say): its
    /// status, and its text as the detail.
    pub fn from_text(status: u16, title: &str, text: &str) -> Problem {
        Problem {
            kind: String::new(),
            title: title.to_string(),
            status,
            detail: text.chars().take(500).collect(),
            pointer: None,
            errors: None,
            extensions: Map::new(),
        }
    }
}

/// `422 Unprocessable Entity: <detail> (at /pointer) (line N)`, as the CLI shows it.
impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} {}", self.status, self.title)?;
        if !self.detail.is_empty() {
            write!(f, ": {}", self.detail)?;
        }
        if let Some(p) = &self.pointer {
            write!(f, " (at {})", if p.is_empty() { "the body" } else { p })?;
        }
        if let Some(line) = self.extensions.get("line").and_then(Value::as_u64) {
            write!(f, " (line {line})")?;
        }
        Ok(())
    }
}

impl std::error::Error for Problem {}
