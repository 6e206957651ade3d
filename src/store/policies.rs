//! Policies: immutable artifacts written once by a succeeded job (a trigger refuses updates).

use sqlx::{Any, Executor, Row};

use super::now_ms;

#[derive(Debug, Clone, PartialEq)]
pub struct PolicyRow {
    pub id: i64,
    pub job_id: i64,
    pub dataset_id: i64,
    pub algorithm: String,
    pub config_json: String,
    pub train_config_json: String,
    pub metrics_json: String,
    pub weights_bytes: i64,
    pub created_at: i64,
}

const COLUMNS: &str = "id, job_id, dataset_id, algorithm, config_json, train_config_json,
    metrics_json, length(weights), created_at";

fn decode(r: sqlx::any::AnyRow) -> PolicyRow {
    PolicyRow {
        id: r.get(0),
        job_id: r.get(1),
        dataset_id: r.get(2),
        algorithm: r.get(3),
        config_json: r.get(4),
        train_config_json: r.get(5),
        metrics_json: r.get(6),
        weights_bytes: r.get(7),
        created_at: r.get(8),
    }
}

pub struct NewPolicy<'a> {
    pub job_id: i64,
    pub dataset_id: i64,
    pub algorithm: &'a str,
    pub config_json: &'a str,
    pub train_config_json: &'a str,
    pub metrics_json: &'a str,
    pub weights: &'a [u8],
}

pub async fn insert<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    p: &NewPolicy<'_>,
) -> sqlx::Result<i64> {
    sqlx::query_scalar(
        "INSERT INTO policies (job_id, dataset_id, algorithm, config_json, train_config_json,
             metrics_json, weights, created_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8) RETURNING id",
    )
    .bind(p.job_id)
    .bind(p.dataset_id)
    .bind(p.algorithm)
    .bind(p.config_json)
    .bind(p.train_config_json)
    .bind(p.metrics_json)
    .bind(p.weights)
    .bind(now_ms())
    .fetch_one(ex)
    .await
}

pub async fn get<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
) -> sqlx::Result<Option<PolicyRow>> {
    let row = sqlx::query(&format!("SELECT {COLUMNS} FROM policies WHERE id = $1"))
        .bind(id)
        .fetch_optional(ex)
        .await?;
    Ok(row.map(decode))
}

pub async fn weights<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
) -> sqlx::Result<Option<Vec<u8>>> {
    sqlx::query_scalar("SELECT weights FROM policies WHERE id = $1")
        .bind(id)
        .fetch_optional(ex)
        .await
}

/// Policies with `id > after`, oldest first, optionally of one dataset.
pub async fn list<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    after: i64,
    limit: i64,
    dataset_id: Option<i64>,
) -> sqlx::Result<Vec<PolicyRow>> {
    let rows = sqlx::query(&format!(
        "SELECT {COLUMNS} FROM policies WHERE id > $1 AND ($2 IS NULL OR dataset_id = $3)
         ORDER BY id LIMIT $4"
    ))
    .bind(after)
    .bind(dataset_id)
    .bind(dataset_id)
    .bind(limit)
    .fetch_all(ex)
    .await?;
    Ok(rows.into_iter().map(decode).collect())
}

/// A named alias of a dataset's lineage (e.g. `production`) and the policy it points at.
#[derive(Debug, Clone, PartialEq)]
pub struct AliasRow {
    pub dataset_id: i64,
    pub name: String,
    pub policy_id: i64,
    /// The policy it pointed at before its last move (`None`: it was created by that move).
    pub previous_policy_id: Option<i64>,
    /// Moves so far, its creation included.
    pub moves: i64,
    pub moved_at: i64,
}

/// One move of an alias: who (the token), when, from which policy to which.
#[derive(Debug, Clone, PartialEq)]
pub struct AliasMove {
    pub id: i64,
    pub from_policy_id: Option<i64>,
    pub to_policy_id: i64,
    pub token_id: String,
    pub token_name: String,
    pub moved_at: i64,
}

const ALIAS_COLUMNS: &str = "dataset_id, name, policy_id, previous_policy_id, moves, moved_at";

fn decode_alias(r: sqlx::any::AnyRow) -> AliasRow {
    AliasRow {
        dataset_id: r.get(0),
        name: r.get(1),
        policy_id: r.get(2),
        previous_policy_id: r.get(3),
        moves: r.get(4),
        moved_at: r.get(5),
    }
}

/// Points alias `name` of `dataset_id` at `policy_id` (creating it) in one statement, and
/// records the move by token `token_id` in the same transaction `conn`. Returns the alias and
/// the move; no move when it pointed there already.
pub async fn move_alias(
    conn: &mut sqlx::AnyConnection,
    dataset_id: i64,
    name: &str,
    policy_id: i64,
    token_id: &str,
) -> sqlx::Result<(AliasRow, Option<AliasMove>)> {
    let now = now_ms();
    let moved = sqlx::query(&format!(
        "INSERT INTO policy_aliases (dataset_id, name, policy_id, previous_policy_id, moves,
             moved_at)
         VALUES ($1, $2, $3, NULL, 1, $4)
         ON CONFLICT (dataset_id, name) DO UPDATE SET
             previous_policy_id = policy_aliases.policy_id, policy_id = excluded.policy_id,
             moves = policy_aliases.moves + 1, moved_at = excluded.moved_at
         WHERE policy_aliases.policy_id <> excluded.policy_id
         RETURNING {ALIAS_COLUMNS}"
    ))
    .bind(dataset_id)
    .bind(name)
    .bind(policy_id)
    .bind(now)
    .fetch_optional(&mut *conn)
    .await?
    .map(decode_alias);
    let Some(alias) = moved else {
        let same = get_alias(&mut *conn, dataset_id, name)
            .await?
            .ok_or(sqlx::Error::RowNotFound)?;
        return Ok((same, None));
    };
    let token_name: String = sqlx::query_scalar("SELECT name FROM tokens WHERE id = $1")
        .bind(token_id)
        .fetch_optional(&mut *conn)
        .await?
        .unwrap_or_default();
    let id: i64 = sqlx::query_scalar(
        "INSERT INTO policy_alias_moves (dataset_id, name, from_policy_id, to_policy_id,
             token_id, token_name, moved_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7) RETURNING id",
    )
    .bind(dataset_id)
    .bind(name)
    .bind(alias.previous_policy_id)
    .bind(policy_id)
    .bind(token_id)
    .bind(&token_name)
    .bind(now)
    .fetch_one(&mut *conn)
    .await?;
    let m = AliasMove {
        id,
        from_policy_id: alias.previous_policy_id,
        to_policy_id: policy_id,
        token_id: token_id.to_string(),
        token_name,
        moved_at: now,
    };
    Ok((alias, Some(m)))
}

pub async fn get_alias<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    dataset_id: i64,
    name: &str,
) -> sqlx::Result<Option<AliasRow>> {
    let row = sqlx::query(&format!(
        "SELECT {ALIAS_COLUMNS} FROM policy_aliases WHERE dataset_id = $1 AND name = $2"
    ))
    .bind(dataset_id)
    .bind(name)
    .fetch_optional(ex)
    .await?;
    Ok(row.map(decode_alias))
}

/// The dataset's aliases, by name.
pub async fn list_aliases<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    dataset_id: i64,
) -> sqlx::Result<Vec<AliasRow>> {
    let rows = sqlx::query(&format!(
        "SELECT {ALIAS_COLUMNS} FROM policy_aliases WHERE dataset_id = $1 ORDER BY name"
    ))
    .bind(dataset_id)
    .fetch_all(ex)
    .await?;
    Ok(rows.into_iter().map(decode_alias).collect())
}

/// Alias `name`'s moves, newest first.
pub async fn alias_history<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    dataset_id: i64,
    name: &str,
) -> sqlx::Result<Vec<AliasMove>> {
    let rows = sqlx::query(
        "SELECT id, from_policy_id, to_policy_id, token_id, token_name, moved_at
         FROM policy_alias_moves WHERE dataset_id = $1 AND name = $2 ORDER BY id DESC",
    )
    .bind(dataset_id)
    .bind(name)
    .fetch_all(ex)
    .await?;
    Ok(rows
        .into_iter()
        .map(|r| AliasMove {
            id: r.get(0),
            from_policy_id: r.get(1),
            to_policy_id: r.get(2),
            token_id: r.get(3),
            token_name: r.get(4),
            moved_at: r.get(5),
        })
        .collect())
}
