//! Bearer-token authentication with scopes.
//!
//! Tokens `hilt_<id>_<secret>` are looked up by id; any other string is checked against the
//! bootstrap token (`HILT_ADMIN_TOKEN`, stored under the id `bootstrap`). Either way the SHA-256
//! of the secret is compared in constant time with the stored hash. Rows are cached for a third
//! of `config.revocation` (30 s by default), and open event streams and sessions check their
//! token as often, so a revocation made elsewhere takes effect everywhere within that bound.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use axum::http::{header, HeaderMap};
use sqlx::AnyPool;

use super::error::{ApiError, ApiResult};
use crate::store::tokens::{self, Scope};

/// The id under which a token of free form (from `HILT_ADMIN_TOKEN`) is stored.
pub const BOOTSTRAP_ID: &str = "bootstrap";

/// Who made a request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Principal {
    pub token_id: String,
    pub scope: Scope,
}

/// A token row (hash and scope; `None`: no such live token) and when it was read.
type Cached = (Option<(Vec<u8>, Scope)>, Instant);

pub struct Auth {
    reader: AnyPool,
    cache: Mutex<HashMap<String, Cached>>,
    /// How long a token row is trusted.
    ttl: Duration,
}

/// The `(id, secret)` a presented token is checked as.
pub fn token_key(token: &str) -> (&str, &str) {
    match tokens::split(token) {
        Some(p) => (p.id, p.secret),
        None => (BOOTSTRAP_ID, token),
    }
}

impl Auth {
    /// Checks tokens against the database read by `reader`, trusting a row for `ttl`.
    pub fn new(reader: AnyPool, ttl: Duration) -> Auth {
        Auth {
            reader,
            cache: Mutex::new(HashMap::new()),
            ttl,
        }
    }

    /// Whether token `id` is still live (not revoked), as known within the cache's time.
    pub async fn is_live(&self, id: &str) -> ApiResult<bool> {
        Ok(self.row(id).await?.is_some())
    }

    /// 401 without a valid token, 403 if its scope is below `needed`.
    pub async fn authorize(&self, headers: &HeaderMap, needed: Scope) -> ApiResult<Principal> {
        let value = headers.get(header::AUTHORIZATION).ok_or_else(|| {
            ApiError::unauthorized("this route needs Authorization: Bearer <token>")
        })?;
        let token = value
            .to_str()
            .ok()
            .and_then(|v| {
                let (scheme, rest) = v.split_once(' ')?;
                scheme.eq_ignore_ascii_case("bearer").then(|| rest.trim())
            })
            .filter(|t| !t.is_empty())
            .ok_or_else(|| {
                ApiError::unauthorized("the Authorization header must read Bearer <token>")
            })?;
        let (id, secret) = token_key(token);
        let row = self.row(id).await?;
        let scope = match row {
            Some((hash, scope)) if tokens::secret_matches(secret, &hash) => scope,
            _ => return Err(ApiError::unauthorized("the token is not valid")),
        };
        if scope < needed {
            return Err(ApiError::forbidden(format!(
                "this route needs the {needed} scope; the token has {scope}"
            ))
            .with_extension("required_scope", serde_json::json!(needed)));
        }
        Ok(Principal {
            token_id: id.to_string(),
            scope,
        })
    }

    async fn row(&self, id: &str) -> ApiResult<Option<(Vec<u8>, Scope)>> {
        if let Some((row, at)) = self.cache.lock().unwrap().get(id) {
            if at.elapsed() < self.ttl {
                return Ok(row.clone());
            }
        }
        let row = tokens::lookup(&self.reader, id).await?;
        let mut cache = self.cache.lock().unwrap();
        if cache.len() > 10_000 {
            // Unknown ids are cached too; keep a flood of them from growing the map.
            let ttl = self.ttl;
            cache.retain(|_, (_, at)| at.elapsed() < ttl);
        }
        cache.insert(id.to_string(), (row.clone(), Instant::now()));
        Ok(row)
    }

    /// Forgets a cached token (after a revocation through the API).
    pub fn forget(&self, id: &str) {
        self.cache.lock().unwrap().remove(id);
    }
}

/// What `hilt serve` did about the bootstrap admin token.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Bootstrap {
    /// `HILT_ADMIN_TOKEN` was stored as the admin token.
    FromEnv,
    /// `HILT_ADMIN_TOKEN` is a token that was revoked: it stays revoked.
    Revoked,
    /// A new admin token was made, written to this file, and is to be printed once.
    Generated {
        token: String,
        path: std::path::PathBuf,
    },
    /// An admin token already exists: nothing was made.
    Existing,
}

/// Makes sure an admin token exists: `HILT_ADMIN_TOKEN` when set (unless that very token was
/// revoked: a revocation holds across restarts; another value replaces it), else a generated
/// one written to `<data_dir>/admin-token` with mode 0600 (only when no admin token exists yet).
pub async fn bootstrap(
    db: &crate::store::Db,
    data_dir: &std::path::Path,
    from_env: Option<&str>,
) -> anyhow::Result<Bootstrap> {
    if let Some(token) = from_env {
        let (id, secret) = token_key(token);
        let parts = tokens::TokenParts { id, secret };
        let live =
            tokens::insert_unless_revoked(&db.writer, &parts, Scope::Admin, "HILT_ADMIN_TOKEN")
                .await?;
        if !live {
            tracing::warn!(
                "HILT_ADMIN_TOKEN was revoked and stays revoked: set a new value to make a \
                 live bootstrap token"
            );
            return Ok(Bootstrap::Revoked);
        }
        return Ok(Bootstrap::FromEnv);
    }
    if tokens::has_admin(&db.reader).await? {
        return Ok(Bootstrap::Existing);
    }
    let (token, id, secret) = tokens::generate();
    let path = data_dir.join("admin-token");
    crate::store::write_private(&path, format!("{token}\n").as_bytes())?;
    let parts = tokens::TokenParts {
        id: &id,
        secret: &secret,
    };
    tokens::insert(&db.writer, &parts, Scope::Admin, "bootstrap admin").await?;
    Ok(Bootstrap::Generated { token, path })
}
