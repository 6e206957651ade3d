//! Extractors whose rejections are problem+json.

use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap};
use futures::StreamExt;
use serde::de::DeserializeOwned;
use serde::Deserialize;

use super::error::{parse_json, ApiError, ApiResult};
use super::AppState;

/// Whether the request says its body is JSON (`application/json` or `…+json`).
pub fn is_json(headers: &HeaderMap) -> bool {
    media_type(headers).is_some_and(|m| m == "application/json" || m.ends_with("+json"))
}

/// The request's media type, lower-cased, without parameters.
pub fn media_type(headers: &HeaderMap) -> Option<String> {
    let v = headers.get(header::CONTENT_TYPE)?.to_str().ok()?;
    Some(v.split(';').next()?.trim().to_ascii_lowercase())
}

/// Reads a whole body, answering 413 past `limit` bytes (checked against `Content-Length`
/// first, then while reading).
pub async fn read_body(req: Request, limit: usize) -> ApiResult<bytes::Bytes> {
    if let Some(len) = content_length(req.headers()) {
        if len > limit as u64 {
            return Err(ApiError::payload_too_large(limit));
        }
    }
    let mut stream = req.into_body().into_data_stream();
    let mut buf = bytes::BytesMut::new();
    while let Some(chunk) = stream.next().await {
        let chunk =
            chunk.map_err(|e| ApiError::bad_request(format!("reading the body failed: {e}")))?;
        if buf.len() + chunk.len() > limit {
            return Err(ApiError::payload_too_large(limit));
        }
        buf.extend_from_slice(&chunk);
    }
    Ok(buf.freeze())
}

pub fn content_length(headers: &HeaderMap) -> Option<u64> {
    headers
        .get(header::CONTENT_LENGTH)?
        .to_str()
        .ok()?
        .parse()
        .ok()
}

/// A JSON body: 415 unless the content type is JSON, 413 past the limit, 400 for bad syntax
/// (text after the value included), 422 with a pointer for a field of the wrong type, and 422
/// at `""` for a body that is not a JSON object (every body of the API is one). Parsed by
/// [`parse_json`], strictly: no struct in its sequence form at any depth.
pub struct JsonBody<T>(pub T);

/// 422 unless the document (already parsed) is a JSON object.
pub fn require_object(bytes: &[u8]) -> ApiResult<()> {
    match bytes.iter().find(|b| !b.is_ascii_whitespace()) {
        Some(b'{') => Ok(()),
        _ => Err(ApiError::invalid("", "the body must be a JSON object")),
    }
}

impl<T: DeserializeOwned> FromRequest<AppState> for JsonBody<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &AppState) -> Result<Self, ApiError> {
        if !is_json(req.headers()) {
            return Err(ApiError::unsupported_media_type(
                "send the body as application/json",
            ));
        }
        let bytes = read_body(req, state.config.max_json_bytes).await?;
        let value = parse_json(&bytes)?;
        require_object(&bytes)?;
        Ok(JsonBody(value))
    }
}

/// A numeric id in the path; anything else is a 404 (no such resource can exist).
pub struct PathId(pub i64);

impl<S: Send + Sync> FromRequestParts<S> for PathId {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        let axum::extract::Path(raw) =
            axum::extract::Path::<String>::from_request_parts(parts, state)
                .await
                .map_err(|e| ApiError::bad_request(e.body_text()))?;
        raw.parse::<i64>()
            .ok()
            .filter(|v| *v > 0)
            .map(PathId)
            .ok_or_else(|| ApiError::not_found(format!("no resource has the id {raw:?}")))
    }
}

/// Who is calling a protected route (the authenticating middleware put it there).
pub struct Caller(pub super::auth::Principal);

impl<S: Send + Sync> FromRequestParts<S> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, ApiError> {
        parts
            .extensions
            .get::<super::auth::Principal>()
            .cloned()
            .map(Caller)
            .ok_or_else(|| ApiError::unauthorized("this route needs Authorization: Bearer <token>"))
    }
}

/// A string id in the path (sessions, tokens).
pub struct PathKey(pub String);

impl<S: Send + Sync> FromRequestParts<S> for PathKey {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        let axum::extract::Path(raw) =
            axum::extract::Path::<String>::from_request_parts(parts, state)
                .await
                .map_err(|e| ApiError::bad_request(e.body_text()))?;
        Ok(PathKey(raw))
    }
}

/// Query parameters; a bad one is a 400 naming it.
pub struct Query<T>(pub T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequestParts<S> for Query<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, ApiError> {
        axum::extract::Query::<T>::try_from_uri(&parts.uri)
            .map(|axum::extract::Query(v)| Query(v))
            .map_err(|e| ApiError::bad_request(format!("bad query string: {}", e.body_text())))
    }
}

/// `?limit=&cursor=` of the listings.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pagination {
    pub limit: Option<i64>,
    pub cursor: Option<String>,
    /// Filters some listings take.
    pub dataset_id: Option<i64>,
    pub status: Option<String>,
}

pub const DEFAULT_LIMIT: i64 = 50;
pub const MAX_LIMIT: i64 = 500;

impl Pagination {
    /// `(after_id, limit)`; 400 for a limit out of range or a cursor this server did not make.
    pub fn bounds(&self) -> ApiResult<(i64, i64)> {
        let limit = self.limit.unwrap_or(DEFAULT_LIMIT);
        if !(1..=MAX_LIMIT).contains(&limit) {
            return Err(
                ApiError::bad_request(format!("limit must be between 1 and {MAX_LIMIT}"))
                    .with_extension("parameter", serde_json::json!("limit")),
            );
        }
        let after = match self.cursor.as_deref().filter(|c| !c.is_empty()) {
            None => 0,
            Some(c) => c.parse::<i64>().ok().filter(|v| *v >= 0).ok_or_else(|| {
                ApiError::bad_request("cursor is not one this server returned")
                    .with_extension("parameter", serde_json::json!("cursor"))
            })?,
        };
        Ok((after, limit))
    }
}
