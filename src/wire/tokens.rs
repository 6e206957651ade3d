//! API tokens (`/v1/tokens`, admin only).

use serde::{Deserialize, Serialize};

use crate::store::tokens::Scope;

/// `POST /v1/tokens`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreateToken {
    pub scope: Scope,
    #[serde(default)]
    pub name: String,
}

/// The token made: the only time its secret (`token`) is shown.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TokenCreated {
    pub id: String,
    pub token: String,
    pub scope: Scope,
    pub name: String,
}

/// A token in the listing (without its secret).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TokenInfo {
    pub id: String,
    pub scope: Scope,
    pub name: String,
    pub created_at: String,
    pub revoked: bool,
}

/// `GET /v1/tokens`: every token on one page (`next_cursor` is always `null`).
pub type TokenList = super::Page<TokenInfo>;
