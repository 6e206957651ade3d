//! hg-DAgger/Q's replay data: the reward and termination a session's client sent for each of
//! the session's actions, with its provenance (session, step, option in force, action).
//!
//! The observations are not copied: a transition's `s_t` and `s_{t+1}` are steps `step` and
//! `step + 1` of the session's recorded trajectory ([`super::rollouts`]), which is stored in
//! the same transaction as its transitions.

use std::collections::HashMap;

use sqlx::{Any, Executor, Row};

use crate::learn::feedback::{LabelledRollout, StepReward};
use crate::learn::rollout::Rollout;

/// One transition's row.
#[derive(Debug, Clone, PartialEq)]
pub struct NewTransition {
    pub step: i64,
    /// The root's callee in force when the action was taken (`None`: a flat policy).
    pub option: Option<i64>,
    pub action: i64,
    pub reward: f64,
    pub terminal: bool,
}

/// Stores one transition of session `session_id` (a second one for the same step changes
/// nothing).
pub async fn insert<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    session_id: &str,
    t: &NewTransition,
) -> sqlx::Result<()> {
    sqlx::query(
        "INSERT INTO experience (session_id, step, option_index, action, reward, terminal)
         VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT (session_id, step) DO NOTHING",
    )
    .bind(session_id)
    .bind(t.step)
    .bind(t.option)
    .bind(t.action)
    .bind(t.reward)
    .bind(i64::from(t.terminal))
    .execute(ex)
    .await?;
    Ok(())
}

/// How many transitions the recorded sessions of dataset `dataset_id`'s policies hold.
pub async fn count<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    dataset_id: i64,
) -> sqlx::Result<i64> {
    let row = sqlx::query(
        "SELECT COUNT(*) FROM experience e
         JOIN rollouts r ON r.session_id = e.session_id
         JOIN policies p ON p.id = r.policy_id
         WHERE p.dataset_id = $1 AND r.rollout_json IS NOT NULL",
    )
    .bind(dataset_id)
    .fetch_one(ex)
    .await?;
    Ok(row.get(0))
}

/// The transitions of one session, in step order.
pub async fn of_session<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    session_id: &str,
) -> sqlx::Result<Vec<NewTransition>> {
    let rows = sqlx::query(
        "SELECT step, option_index, action, reward, terminal FROM experience
         WHERE session_id = $1 ORDER BY step",
    )
    .bind(session_id)
    .fetch_all(ex)
    .await?;
    Ok(rows
        .into_iter()
        .map(|r| NewTransition {
            step: r.get(0),
            option: r.get(1),
            action: r.get(2),
            reward: r.get(3),
            terminal: r.get::<i64, _>(4) != 0,
        })
        .collect())
}

/// What an hg-DAgger/Q job on dataset `dataset_id` trains on besides its demonstrations: every
/// labelled rollout of the dataset's feedback (of `rounds` only, when given; as
/// [`super::feedback::labelled`] aggregates them), and every recorded session of the
/// dataset's policies whose client sent rewards, with its rewards and the labels given on it.
/// Sessions in the order they were opened, then labelled sessions without rewards in the
/// order of their first feedback.
pub async fn training_rollouts<'e, E: Executor<'e, Database = Any> + Copy>(
    ex: E,
    dataset_id: i64,
    rounds: Option<&[i64]>,
) -> anyhow::Result<Vec<LabelledRollout>> {
    let rows = sqlx::query(
        "SELECT r.session_id, r.rollout_json, e.step, e.reward, e.terminal FROM experience e
         JOIN rollouts r ON r.session_id = e.session_id
         JOIN policies p ON p.id = r.policy_id
         WHERE p.dataset_id = $1 AND r.rollout_json IS NOT NULL
         ORDER BY r.opened_at, r.session_id, e.step",
    )
    .bind(dataset_id)
    .fetch_all(ex)
    .await?;
    let mut out: Vec<LabelledRollout> = Vec::new();
    let mut at: HashMap<String, usize> = HashMap::new();
    for r in rows {
        let id: String = r.get(0);
        let i = match at.get(&id) {
            Some(&i) => i,
            None => {
                let rollout: Rollout = super::from_json(r.get::<&str, _>(1), "rollout")?;
                out.push(LabelledRollout {
                    rollout,
                    labels: Vec::new(),
                    rewards: Vec::new(),
                });
                at.insert(id, out.len() - 1);
                out.len() - 1
            }
        };
        out[i].rewards.push(StepReward {
            step: r.get::<i64, _>(2) as usize,
            reward: r.get::<f64, _>(3) as f32,
            terminal: r.get::<i64, _>(4) != 0,
        });
    }
    let labels = sqlx::query(
        "SELECT round, session_id, labelled_json FROM feedback
         WHERE dataset_id = $1 AND labelled_json IS NOT NULL ORDER BY id",
    )
    .bind(dataset_id)
    .fetch_all(ex)
    .await?;
    for r in labels {
        if rounds.is_some_and(|rs| !rs.contains(&r.get::<i64, _>(0))) {
            continue;
        }
        let piece: LabelledRollout = super::from_json(r.get::<&str, _>(2), "labelled rollout")?;
        let id: String = r.get(1);
        match at.get(&id) {
            Some(&i) => out[i].labels.extend(piece.labels),
            None => {
                at.insert(id, out.len());
                out.push(piece);
            }
        }
    }
    Ok(out)
}
