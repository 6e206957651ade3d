//! Loaded policies by id, and the one step that answers an observation.
//!
//! A step is a few small matrix products: callers run it inline (well under a millisecond).
//! The observation and the task are checked by the policy itself: its refusal of bad input
//! is an [`Error::Invalid`] at the request's field, every other refusal an [`Error::Conflict`].

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use anyhow::Context;
use tokio::sync::OnceCell;

use super::{refused, Error, Result, StepAnswer};
use crate::learn::{Policy, PolicyArtifact, PolicyConfig, RolloutState, StepResult};
use crate::policy::executor::RecordedDecision;
use crate::store::{policies, Db};

/// A policy loaded for rollouts.
pub struct Loaded {
    pub id: i64,
    pub policy: Policy,
}

impl Loaded {
    pub fn config(&self) -> &PolicyConfig {
        self.policy.config()
    }

    /// A fresh rollout for `task`; bad values are invalid at `/task…`.
    pub fn start(&self, task: &[f32]) -> Result<RolloutState> {
        self.policy
            .start(task)
            .map_err(|e| refused(e, "", "the policy cannot start a rollout"))
    }

    /// One step, as the API answers it, its call-stack decisions appended to `record`;
    /// bad observation values are invalid at `<prefix>/observation…`. Greedy, but for a
    /// continuous action's value drawn with `noise` when given.
    pub fn step_recorded(
        &self,
        state: &mut RolloutState,
        obs: &[f32],
        prefix: &str,
        record: &mut Vec<RecordedDecision>,
        noise: Option<&mut dyn rand::RngCore>,
    ) -> Result<(StepAnswer, StepResult)> {
        let r = self
            .policy
            .step_sampled(state, obs, record, noise)
            .map_err(|e| refused(e, prefix, "the rollout cannot go on"))?;
        Ok((self.answer(r.clone()), r))
    }

    /// One greedy step, as the API answers it (bad values invalid at `/observation…`).
    pub fn step(&self, state: &mut RolloutState, obs: &[f32]) -> Result<StepAnswer> {
        let r = self
            .policy
            .step(state, obs)
            .map_err(|e| refused(e, "", "the rollout cannot go on"))?;
        Ok(self.answer(r))
    }

    fn answer(&self, r: StepResult) -> StepAnswer {
        StepAnswer {
            action: r
                .action
                .map(|a| self.config().schema.action_name(a).to_string()),
            arg: r.arg,
            value: r.value,
            done: r.done,
            stack: r.stack,
        }
    }
}

struct CacheEntry {
    cell: Arc<OnceCell<Arc<Loaded>>>,
    last_used: AtomicU64,
}

/// Loaded policies by id; a policy is loaded once (on a blocking thread) and stays until
/// the cache is full and it is the least recently used.
pub struct PolicyCache {
    capacity: usize,
    entries: Mutex<HashMap<i64, Arc<CacheEntry>>>,
    clock: AtomicU64,
}

impl PolicyCache {
    pub fn new(capacity: usize) -> PolicyCache {
        PolicyCache {
            capacity: capacity.max(1),
            entries: Mutex::new(HashMap::new()),
            clock: AtomicU64::new(0),
        }
    }

    pub fn len(&self) -> usize {
        self.entries.lock().unwrap().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The loaded policy `id` ([`Error::NotFound`] if there is none).
    pub async fn get(&self, db: &Db, id: i64) -> Result<Arc<Loaded>> {
        let tick = self.clock.fetch_add(1, Ordering::Relaxed);
        let entry = {
            let mut map = self.entries.lock().unwrap();
            if !map.contains_key(&id) && map.len() >= self.capacity {
                if let Some(old) = map
                    .iter()
                    .min_by_key(|(_, e)| e.last_used.load(Ordering::Relaxed))
                    .map(|(k, _)| *k)
                {
                    map.remove(&old);
                }
            }
            map.entry(id)
                .or_insert_with(|| {
                    Arc::new(CacheEntry {
                        cell: Arc::new(OnceCell::new()),
                        last_used: AtomicU64::new(tick),
                    })
                })
                .clone()
        };
        entry.last_used.store(tick, Ordering::Relaxed);
        let loaded = entry
            .cell
            .get_or_try_init(|| load(db, id))
            .await
            .inspect_err(|_| {
                // Do not keep a failed load around.
                self.entries.lock().unwrap().remove(&id);
            })?;
        Ok(loaded.clone())
    }
}

async fn load(db: &Db, id: i64) -> Result<Arc<Loaded>> {
    let missing = || Error::NotFound(format!("no policy {id}"));
    let row = policies::get(&db.reader, id).await?.ok_or_else(missing)?;
    let weights = policies::weights(&db.reader, id)
        .await?
        .ok_or_else(missing)?;
    let config: PolicyConfig =
        crate::store::from_json(&row.config_json, "policy config").map_err(Error::Internal)?;
    let artifact = PolicyArtifact { config, weights };
    let policy = tokio::task::spawn_blocking(move || Policy::load(&artifact))
        .await
        .map_err(|e| Error::Internal(e.into()))?
        .with_context(|| format!("loading policy {id}"))
        .map_err(Error::Internal)?;
    Ok(Arc::new(Loaded { id, policy }))
}
