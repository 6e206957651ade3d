//! One error type for the HTTP API, answered as `application/problem+json` (RFC 9457).
//!
//! Client errors name what is wrong and, for a bad field, point at it with a JSON pointer
//! (`"pointer": "/traces/3/steps/17/observation"`). Server errors are logged in full and answered
//! with a generic detail.

use axum::http::{header, HeaderName, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde_json::{json, Map, Value};

use crate::domain::FieldError;

pub const PROBLEM_JSON: &str = "application/problem+json";

/// Problem kinds whose title is their own, not their status's reason: a 410 for a lost
/// session tells the client what to do, where "Gone" would not.
pub const KIND_TITLES: &[(&str, &str)] = &[("episode-must-restart", "Episode must restart")];

#[derive(Debug, Clone)]
pub struct ApiError {
    pub status: StatusCode,
    /// Short slug, the last part of the problem `type` URI.
    pub kind: &'static str,
    pub detail: String,
    pub pointer: Option<String>,
    /// Extension members of the problem object.
    pub extensions: Map<String, Value>,
    headers: Vec<(HeaderName, HeaderValue)>,
}

pub type ApiResult<T> = Result<T, ApiError>;

impl ApiError {
    /// A problem; its detail passes through [`clip_echoes`], so that no error carries back
    /// more than a short piece of what a client sent.
    pub fn new(status: StatusCode, kind: &'static str, detail: impl Into<String>) -> Self {
        ApiError {
            status,
            kind,
            detail: clip_echoes(detail.into()),
            pointer: None,
            extensions: Map::new(),
            headers: Vec::new(),
        }
    }

    /// 400: the request cannot be read (bad syntax, bad query parameter).
    pub fn bad_request(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "bad-request", detail)
    }
    /// 401, with `WWW-Authenticate: Bearer`.
    pub fn unauthorized(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::UNAUTHORIZED, "unauthorized", detail).with_header(
            header::WWW_AUTHENTICATE,
            HeaderValue::from_static("Bearer realm=\"hilt\""),
        )
    }
    /// 403: the token is valid but its scope is too small.
    pub fn forbidden(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::FORBIDDEN, "forbidden", detail)
    }
    pub fn not_found(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, "not-found", detail)
    }
    pub fn method_not_allowed() -> Self {
        Self::new(
            StatusCode::METHOD_NOT_ALLOWED,
            "method-not-allowed",
            "this route does not take that method",
        )
    }
    /// 409: the request fits, but not the resource's current state.
    pub fn conflict(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::CONFLICT, "conflict", detail)
    }
    pub fn payload_too_large(limit: usize) -> Self {
        Self::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "payload-too-large",
            format!("the request body exceeds the limit of {limit} bytes"),
        )
        .with_extension("limit_bytes", json!(limit))
    }
    pub fn unsupported_media_type(detail: impl Into<String>) -> Self {
        Self::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported-media-type",
            detail,
        )
    }
    /// 422 at a field.
    pub fn invalid(pointer: impl Into<String>, detail: impl Into<String>) -> Self {
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid-field", detail).at(pointer)
    }
    /// 429: a capacity limit (e.g. open sessions) is reached.
    pub fn too_many(detail: impl Into<String>, retry_after_secs: u64) -> Self {
        Self::new(StatusCode::TOO_MANY_REQUESTS, "capacity-reached", detail).with_header(
            header::RETRY_AFTER,
            HeaderValue::from_str(&retry_after_secs.to_string()).expect("digits are a header"),
        )
    }
    pub fn unavailable(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::SERVICE_UNAVAILABLE, "unavailable", detail)
    }
    /// 503 with `Retry-After`: a passing condition (a busy database, a slow request).
    pub fn unavailable_retry(detail: impl Into<String>, retry_after_secs: u64) -> Self {
        Self::unavailable(detail).with_header(
            header::RETRY_AFTER,
            HeaderValue::from_str(&retry_after_secs.to_string()).expect("digits are a header"),
        )
    }
    /// 500: logged in full, answered generically.
    pub fn internal(err: impl std::fmt::Display) -> Self {
        tracing::error!(error = %err, "internal error");
        Self::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            "the server failed to handle the request; the error is in its log",
        )
    }

    /// Points at a field; a segment of the pointer past [`MAX_ECHO_CHARS`] (a key the client
    /// made up) is cut there and marked `…`, as quoted input is in the detail.
    pub fn at(mut self, pointer: impl Into<String>) -> Self {
        let pointer: String = pointer.into();
        let pointer = if pointer.len() <= MAX_ECHO_CHARS {
            pointer
        } else {
            pointer
                .split('/')
                .map(|seg| match seg.char_indices().nth(MAX_ECHO_CHARS) {
                    Some((i, _)) => format!("{}…", &seg[..i]),
                    None => seg.to_string(),
                })
                .collect::<Vec<_>>()
                .join("/")
        };
        self.pointer = Some(pointer);
        self
    }
    pub fn with_extension(mut self, key: &str, value: Value) -> Self {
        self.extensions.insert(key.to_string(), value);
        self
    }
    pub fn with_header(mut self, name: HeaderName, value: HeaderValue) -> Self {
        self.headers.push((name, value));
        self
    }

    /// The problem's title: the status's reason, or the kind's own title where one says more
    /// ([`KIND_TITLES`]).
    pub fn title(&self) -> &'static str {
        KIND_TITLES
            .iter()
            .find(|(k, _)| *k == self.kind)
            .map(|(_, t)| *t)
            .unwrap_or_else(|| self.status.canonical_reason().unwrap_or("Error"))
    }

    /// The problem object.
    pub fn problem(&self) -> crate::wire::Problem {
        crate::wire::Problem {
            kind: format!("urn:hilt:problem:{}", self.kind),
            title: self.title().to_string(),
            status: self.status.as_u16(),
            detail: self.detail.clone(),
            pointer: self.pointer.clone(),
            errors: self.pointer.as_ref().map(|p| {
                vec![crate::wire::FieldProblem {
                    pointer: p.clone(),
                    detail: self.detail.clone(),
                }]
            }),
            extensions: self.extensions.clone(),
        }
    }
}

impl std::fmt::Display for ApiError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.pointer {
            Some(p) => write!(f, "{} {}: {}", self.status.as_u16(), p, self.detail),
            None => write!(f, "{} {}", self.status.as_u16(), self.detail),
        }
    }
}

impl std::error::Error for ApiError {}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = serde_json::to_vec(&self.problem()).expect("a problem serialises");
        let mut res = (self.status, body).into_response();
        let h = res.headers_mut();
        h.insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
        for (k, v) in self.headers {
            h.insert(k, v);
        }
        res
    }
}

impl From<FieldError> for ApiError {
    fn from(e: FieldError) -> Self {
        ApiError::invalid(e.pointer, e.message)
    }
}

/// A busy or locked database (SQLite's busy timeout passed, a PostgreSQL lock or connection
/// limit, no pooled connection free in time) is a passing condition: 503 with `Retry-After`.
/// Anything else from the database is a 500.
impl From<sqlx::Error> for ApiError {
    fn from(e: sqlx::Error) -> Self {
        if is_busy(&e) {
            tracing::warn!(error = %e, "database busy");
            return ApiError::unavailable_retry(
                "the database is busy (locked by another writer); retry shortly",
                1,
            );
        }
        ApiError::internal(format!("database: {e}"))
    }
}

/// SQLite: BUSY and LOCKED with their extended codes; PostgreSQL: lock not available,
/// serialization failure, deadlock, too many connections, cannot connect now.
pub fn is_busy(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::PoolTimedOut => true,
        sqlx::Error::Database(d) => matches!(
            d.code().as_deref(),
            Some(
                "5" | "6"
                    | "261"
                    | "262"
                    | "517"
                    | "773"
                    | "55P03"
                    | "40001"
                    | "40P01"
                    | "53300"
                    | "57P03"
            )
        ),
        _ => false,
    }
}

impl From<anyhow::Error> for ApiError {
    fn from(e: anyhow::Error) -> Self {
        match e.downcast::<ApiError>() {
            Ok(api) => api,
            Err(e) => match e.downcast::<sqlx::Error>() {
                Ok(db) => db.into(),
                Err(e) => ApiError::internal(format!("{e:#}")),
            },
        }
    }
}

/// Longest piece of a client's input an error quotes back (between quotes or backticks).
pub const MAX_ECHO_CHARS: usize = 64;
/// Longest detail of any problem.
pub const MAX_DETAIL_CHARS: usize = 2048;

/// Shortens what an error message quotes of the input: every quoted run (`"…"` or `` `…` ``)
/// past [`MAX_ECHO_CHARS`] characters is cut there and marked `…`, and the whole message is
/// cut at [`MAX_DETAIL_CHARS`]. A 50 MB unknown action name comes back as 64 characters.
pub fn clip_echoes(detail: String) -> String {
    if detail.len() <= MAX_ECHO_CHARS {
        return detail;
    }
    let mut out = String::with_capacity(detail.len().min(MAX_DETAIL_CHARS + 8));
    let mut quote: Option<char> = None;
    let mut run = 0usize;
    let mut total = 0usize;
    for c in detail.chars() {
        if total >= MAX_DETAIL_CHARS {
            out.push('…');
            break;
        }
        match quote {
            Some(q) if c == q => {
                quote = None;
                out.push(c);
                total += 1;
            }
            Some(_) => {
                run += 1;
                if run <= MAX_ECHO_CHARS {
                    out.push(c);
                    total += 1;
                } else if run == MAX_ECHO_CHARS + 1 {
                    out.push('…');
                    total += 1;
                }
            }
            None => {
                if c == '"' || c == '`' {
                    quote = Some(c);
                    run = 0;
                }
                out.push(c);
                total += 1;
            }
        }
    }
    out
}

pub use crate::domain::pointer_of;

/// Deserializes one JSON document strictly: objects where `T` has structs (never their
/// sequence form, see [`super::strict`]) and nothing after the value but whitespace.
/// Syntax errors (trailing text included) are 400, type errors 422 at the field.
pub fn parse_json<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> ApiResult<T> {
    decode(bytes).map_err(|(e, pointer)| json_error(&e, pointer))
}

/// [`parse_json`]'s decoding: the value, or the serde error and the pointer it happened at
/// (empty for one of the syntax).
pub fn decode<T: serde::de::DeserializeOwned>(
    bytes: &[u8],
) -> Result<T, (serde_json::Error, String)> {
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let value =
        serde_path_to_error::deserialize::<_, T>(super::strict::Strict(&mut de)).map_err(|e| {
            let pointer = pointer_of(e.path());
            (e.into_inner(), pointer)
        })?;
    de.end().map_err(|e| (e, String::new()))?;
    Ok(value)
}

/// The problem for a serde_json error found at `pointer`.
pub fn json_error(e: &serde_json::Error, pointer: String) -> ApiError {
    use serde_json::error::Category;
    match e.classify() {
        Category::Data => ApiError::invalid(pointer, strip_position(&e.to_string())),
        Category::Syntax | Category::Eof | Category::Io => {
            ApiError::bad_request(format!("the body is not valid JSON: {e}"))
                .with_extension("line", json!(e.line()))
                .with_extension("column", json!(e.column()))
        }
    }
}

fn strip_position(msg: &str) -> String {
    match msg.rfind(" at line ") {
        Some(i) => msg[..i].to_string(),
        None => msg.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Deserialize, Debug)]
    #[allow(dead_code)]
    struct Body {
        traces: Vec<Inner>,
    }
    #[derive(serde::Deserialize, Debug)]
    #[allow(dead_code)]
    struct Inner {
        steps: Vec<Vec<f32>>,
    }

    #[test]
    fn a_type_error_points_at_its_field() {
        let e =
            parse_json::<Body>(br#"{"traces":[{"steps":[[1]]},{"steps":[[1,"x"]]}]}"#).unwrap_err();
        assert_eq!(e.status, StatusCode::UNPROCESSABLE_ENTITY);
        assert_eq!(e.pointer.as_deref(), Some("/traces/1/steps/0/1"));
        let body = e.problem();
        assert_eq!(body.pointer.as_deref(), Some("/traces/1/steps/0/1"));
        assert_eq!(body.status, 422);
    }

    #[test]
    fn broken_json_is_a_bad_request() {
        let e = parse_json::<Body>(br#"{"traces":[}"#).unwrap_err();
        assert_eq!(e.status, StatusCode::BAD_REQUEST);
        assert!(e.pointer.is_none());
    }

    #[test]
    fn pointers_escape_slashes_and_tildes() {
        let e =
            parse_json::<std::collections::HashMap<String, u8>>(br#"{"a/b~c": "x"}"#).unwrap_err();
        assert_eq!(e.pointer.as_deref(), Some("/a~1b~0c"));
    }
}
