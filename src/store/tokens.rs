//! Bearer tokens, stored as the SHA-256 of their secret part.
//!
//! A token reads `hilt_<id>_<secret>`: `id` (16 hex digits) finds the row, the secret (64 hex
//! digits, 256 random bits) is hashed and compared in constant time with the stored hash.

use rand::RngCore;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use sqlx::{Any, Executor, Row};
use subtle::ConstantTimeEq;

use super::now_ms;

/// What a token may do. Each scope includes the ones below it: read < write < admin.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Scope {
    /// Read resources, run rollouts and evaluations.
    Read,
    /// Also create datasets, upload traces, queue and cancel jobs.
    Write,
    /// Also manage tokens.
    Admin,
}

impl Scope {
    pub fn as_str(&self) -> &'static str {
        match self {
            Scope::Read => "read",
            Scope::Write => "write",
            Scope::Admin => "admin",
        }
    }
}

impl std::str::FromStr for Scope {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "read" => Ok(Scope::Read),
            "write" => Ok(Scope::Write),
            "admin" => Ok(Scope::Admin),
            other => Err(format!(
                "unknown scope {other:?} (expected read, write or admin)"
            )),
        }
    }
}

impl std::fmt::Display for Scope {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The two parts of a presented token.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenParts<'a> {
    pub id: &'a str,
    pub secret: &'a str,
}

/// Splits `hilt_<id>_<secret>`; `None` if it does not have that shape.
pub fn split(token: &str) -> Option<TokenParts<'_>> {
    let rest = token.strip_prefix("hilt_")?;
    let (id, secret) = rest.split_once('_')?;
    let hex = |s: &str, n: usize| s.len() == n && s.bytes().all(|b| b.is_ascii_hexdigit());
    (hex(id, 16) && hex(secret, 64)).then_some(TokenParts { id, secret })
}

pub fn hash_secret(secret: &str) -> [u8; 32] {
    Sha256::digest(secret.as_bytes()).into()
}

/// Constant-time comparison of a presented secret with a stored hash.
pub fn secret_matches(secret: &str, stored_hash: &[u8]) -> bool {
    let h = hash_secret(secret);
    stored_hash.len() == 32 && bool::from(h.as_slice().ct_eq(stored_hash))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// A fresh random token: `(full token, id, secret)`.
pub fn generate() -> (String, String, String) {
    let mut rng = rand::rng();
    let mut id = [0u8; 8];
    let mut secret = [0u8; 32];
    rng.fill_bytes(&mut id);
    rng.fill_bytes(&mut secret);
    let (id, secret) = (hex(&id), hex(&secret));
    (format!("hilt_{id}_{secret}"), id, secret)
}

/// A stored token (without its hash).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TokenRow {
    pub id: String,
    pub scope: Scope,
    pub name: String,
    pub created_at: i64,
    pub revoked: bool,
}

/// Stores a token given in full (e.g. `HILT_ADMIN_TOKEN`), replacing a token of the same id.
pub async fn insert<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    parts: &TokenParts<'_>,
    scope: Scope,
    name: &str,
) -> sqlx::Result<()> {
    sqlx::query(
        "INSERT INTO tokens (id, secret_hash, scope, name, created_at) VALUES ($1, $2, $3, $4, $5)
         ON CONFLICT (id) DO UPDATE SET secret_hash = excluded.secret_hash,
             scope = excluded.scope, name = excluded.name, revoked_at = NULL",
    )
    .bind(parts.id)
    .bind(hash_secret(parts.secret).as_slice())
    .bind(scope.as_str())
    .bind(name)
    .bind(now_ms())
    .execute(ex)
    .await?;
    Ok(())
}

/// Stores a token given in full (`HILT_ADMIN_TOKEN`) as [`insert`] does, except that a token
/// of that id and that very secret that was revoked stays revoked (a revocation holds across
/// restarts; a new secret makes a live token). Returns whether the token is live.
pub async fn insert_unless_revoked<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    parts: &TokenParts<'_>,
    scope: Scope,
    name: &str,
) -> sqlx::Result<bool> {
    let revoked: Option<i64> = sqlx::query_scalar(
        "INSERT INTO tokens (id, secret_hash, scope, name, created_at) VALUES ($1, $2, $3, $4, $5)
         ON CONFLICT (id) DO UPDATE SET
             revoked_at = CASE WHEN tokens.secret_hash = excluded.secret_hash
                 THEN tokens.revoked_at ELSE NULL END,
             secret_hash = excluded.secret_hash, scope = excluded.scope, name = excluded.name
         RETURNING revoked_at",
    )
    .bind(parts.id)
    .bind(hash_secret(parts.secret).as_slice())
    .bind(scope.as_str())
    .bind(name)
    .bind(now_ms())
    .fetch_one(ex)
    .await?;
    Ok(revoked.is_none())
}

/// The stored hash and scope of token `id`, if it exists and is not revoked.
pub async fn lookup<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: &str,
) -> sqlx::Result<Option<(Vec<u8>, Scope)>> {
    let row =
        sqlx::query("SELECT secret_hash, scope FROM tokens WHERE id = $1 AND revoked_at IS NULL")
            .bind(id)
            .fetch_optional(ex)
            .await?;
    Ok(row.and_then(|r| {
        let scope: String = r.get(1);
        Some((r.get(0), scope.parse().ok()?))
    }))
}

pub async fn list<'e, E: Executor<'e, Database = Any>>(ex: E) -> sqlx::Result<Vec<TokenRow>> {
    let rows = sqlx::query(
        "SELECT id, scope, name, created_at, revoked_at FROM tokens ORDER BY created_at, id",
    )
    .fetch_all(ex)
    .await?;
    Ok(rows
        .into_iter()
        .filter_map(|r| {
            let scope: String = r.get(1);
            Some(TokenRow {
                id: r.get(0),
                scope: scope.parse().ok()?,
                name: r.get(2),
                created_at: r.get(3),
                revoked: r.get::<Option<i64>, _>(4).is_some(),
            })
        })
        .collect())
}

/// Revokes token `id`; false if there is no such live token.
pub async fn revoke<'e, E: Executor<'e, Database = Any>>(ex: E, id: &str) -> sqlx::Result<bool> {
    let r = sqlx::query("UPDATE tokens SET revoked_at = $1 WHERE id = $2 AND revoked_at IS NULL")
        .bind(now_ms())
        .bind(id)
        .execute(ex)
        .await?;
    Ok(r.rows_affected() == 1)
}

/// Whether any live admin token exists.
pub async fn has_admin<'e, E: Executor<'e, Database = Any>>(ex: E) -> sqlx::Result<bool> {
    let n: i64 = sqlx::query_scalar(
        "SELECT count(*) FROM tokens WHERE scope = 'admin' AND revoked_at IS NULL",
    )
    .fetch_one(ex)
    .await?;
    Ok(n > 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generated_tokens_split_and_match_their_hash() {
        let (token, id, secret) = generate();
        let parts = split(&token).unwrap();
        assert_eq!(parts.id, id);
        assert_eq!(parts.secret, secret);
        let h = hash_secret(&secret);
        assert!(secret_matches(parts.secret, &h));
        let (_, _, other) = generate();
        assert!(!secret_matches(&other, &h));
    }

    #[test]
    fn malformed_tokens_do_not_split() {
        assert!(split("hilt_abc_def").is_none());
        assert!(split("Bearer x").is_none());
        assert!(split(&format!("hilt_{}_{}", "g".repeat(16), "0".repeat(64))).is_none());
    }

    #[test]
    fn scopes_are_ordered_read_write_admin() {
        assert!(Scope::Read < Scope::Write && Scope::Write < Scope::Admin);
        assert_eq!("write".parse::<Scope>().unwrap(), Scope::Write);
        assert!("root".parse::<Scope>().is_err());
    }
}
