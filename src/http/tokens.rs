//! `/v1/tokens` (admin): make, list and revoke bearer tokens.

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;

use super::error::{ApiError, ApiResult};
use super::extract::{JsonBody, PathKey};
use super::AppState;
use crate::store::rfc3339;
use crate::store::tokens::{self, TokenParts};
use crate::wire::{CreateToken, Page, TokenCreated, TokenInfo, TokenList};

/// Makes a token; the answer is the only time its secret is shown.
pub async fn create(
    State(state): State<AppState>,
    JsonBody(body): JsonBody<CreateToken>,
) -> ApiResult<Response> {
    if body.name.chars().count() > 200 {
        return Err(ApiError::invalid(
            "/name",
            "must have at most 200 characters",
        ));
    }
    let (token, id, secret) = tokens::generate();
    tokens::insert(
        &state.db.writer,
        &TokenParts {
            id: &id,
            secret: &secret,
        },
        body.scope,
        &body.name,
    )
    .await?;
    Ok((
        StatusCode::CREATED,
        Json(TokenCreated {
            id,
            token,
            scope: body.scope,
            name: body.name,
        }),
    )
        .into_response())
}

pub async fn list(State(state): State<AppState>) -> ApiResult<Json<TokenList>> {
    let rows = tokens::list(&state.db.reader).await?;
    let items = rows
        .iter()
        .map(|t| TokenInfo {
            id: t.id.clone(),
            scope: t.scope,
            name: t.name.clone(),
            created_at: rfc3339(t.created_at),
            revoked: t.revoked,
        })
        .collect();
    Ok(Json(Page {
        items,
        next_cursor: None,
    }))
}

/// Revokes a token: on this server its requests are refused and its sessions closed at once
/// (its open event streams end within a third of `config.revocation`); on the other servers
/// of a shared database everything within `config.revocation`. The bootstrap token's
/// revocation holds across restarts, however `HILT_ADMIN_TOKEN` is set: only a new value
/// makes a live bootstrap token again.
pub async fn revoke(State(state): State<AppState>, PathKey(id): PathKey) -> ApiResult<StatusCode> {
    if tokens::revoke(&state.db.writer, &id).await? {
        state.auth.forget(&id);
        let closed = state.sessions.close_owned_by(&id);
        if closed > 0 {
            tracing::info!(token = %id, sessions = closed, "sessions of a revoked token closed");
        }
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::not_found(format!("no live token {id:?}")))
    }
}
