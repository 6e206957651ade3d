//! What rollouts run on: loaded policies (cached), open sessions (capped, expired when idle) and
//! the key that signs the opaque states of the stateless `/act` route.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use base64::engine::general_purpose::URL_SAFE_NO_PAD;
use base64::Engine;
use rand::RngCore;
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;
use tokio::sync::OnceCell;

use crate::error::{ApiError, ApiResult};
use crate::learn::{Policy, PolicyArtifact, PolicyConfig, RolloutState, StepResult};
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

    /// Checks an observation against the schema (422 at `pointer`).
    pub fn check_observation(&self, obs: &[f32], pointer: &str) -> ApiResult<()> {
        check_vector(
            obs,
            self.config().schema.observation_dim(),
            "observation_dim",
            pointer,
        )
    }

    pub fn check_task(&self, task: &[f32], pointer: &str) -> ApiResult<()> {
        check_vector(task, self.config().schema.task_dim(), "task_dim", pointer)
    }

    /// One greedy step, as the API answers it, its call-stack decisions appended to `record`.
    pub fn step_recorded(
        &self,
        state: &mut RolloutState,
        obs: &[f32],
        record: &mut Vec<crate::policy::executor::RecordedDecision>,
    ) -> ApiResult<(StepAnswer, StepResult)> {
        let r = self
            .policy
            .step_recorded(state, obs, record)
            .map_err(|e| ApiError::conflict(format!("the rollout cannot go on: {e:#}")))?;
        Ok((self.answer(r.clone()), r))
    }

    /// One greedy step, as the API answers it.
    pub fn step(&self, state: &mut RolloutState, obs: &[f32]) -> ApiResult<StepAnswer> {
        let r = self
            .policy
            .step(state, obs)
            .map_err(|e| ApiError::conflict(format!("the rollout cannot go on: {e:#}")))?;
        Ok(self.answer(r))
    }

    fn answer(&self, r: StepResult) -> StepAnswer {
        StepAnswer {
            action: r
                .action
                .map(|a| self.config().schema.action_name(a).to_string()),
            arg: r.arg,
            done: r.done,
            stack: r.stack,
        }
    }
}

fn check_vector(v: &[f32], dim: usize, what: &str, pointer: &str) -> ApiResult<()> {
    if v.len() != dim {
        return Err(ApiError::invalid(
            pointer,
            format!("has {} values, the policy's {what} is {dim}", v.len()),
        ));
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(ApiError::invalid(
            format!("{pointer}/{i}"),
            "must be a finite number within the range of a 32-bit float",
        ));
    }
    Ok(())
}

/// The answer to one observation.
pub use crate::wire::StepAnswer;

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

    /// The loaded policy `id`, or 404.
    pub async fn get(&self, db: &Db, id: i64) -> ApiResult<Arc<Loaded>> {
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

async fn load(db: &Db, id: i64) -> ApiResult<Arc<Loaded>> {
    let row = policies::get(&db.reader, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no policy {id}")))?;
    let weights = policies::weights(&db.reader, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no policy {id}")))?;
    let config: PolicyConfig = crate::store::from_json(&row.config_json, "policy config")?;
    let artifact = PolicyArtifact { config, weights };
    let policy = tokio::task::spawn_blocking(move || Policy::load(&artifact))
        .await
        .map_err(ApiError::internal)?
        .map_err(|e| ApiError::internal(format!("loading policy {id}: {e:#}")))?;
    Ok(Arc::new(Loaded { id, policy }))
}

/// Most steps of a session's trajectory kept for feedback; a longer rollout goes on, but its
/// trajectory is marked truncated and takes no feedback.
pub const MAX_TRAJECTORY_STEPS: usize = 4_096;

/// One rollout in progress, or finished and waiting for feedback.
pub struct Session {
    pub policy: Arc<Loaded>,
    pub state: RolloutState,
    pub steps: u64,
    pub done: bool,
    pub created: Instant,
    pub last_used: Instant,
    /// What the rollout did: observations, actions and call-stack decisions, step by step.
    pub trajectory: crate::learn::interactive::Rollout,
    /// More steps than [`MAX_TRAJECTORY_STEPS`] were taken: the trajectory is incomplete.
    pub truncated: bool,
}

impl Session {
    /// Records one step (`decisions` taken on `observation`).
    pub fn record(
        &mut self,
        observation: &[f32],
        result: &StepResult,
        decisions: Vec<crate::policy::executor::RecordedDecision>,
    ) {
        if self.trajectory.steps.len() >= MAX_TRAJECTORY_STEPS {
            self.truncated = true;
            return;
        }
        self.trajectory
            .steps
            .push(crate::learn::interactive::RolloutStep {
                observation: observation.to_vec(),
                action: result.action,
                decisions,
            });
        self.trajectory.terminated = result.done;
    }
}

/// Open sessions, capped in number, closed when idle.
pub struct Sessions {
    map: RwLock<HashMap<String, Arc<Mutex<Session>>>>,
    capacity: usize,
    idle: Duration,
    /// How long a finished session is kept for the teacher's feedback (at least `idle`).
    finished: Duration,
}

impl Sessions {
    pub fn new(capacity: usize, idle: Duration, finished: Duration) -> Sessions {
        Sessions {
            map: RwLock::new(HashMap::new()),
            capacity,
            idle,
            finished: finished.max(idle),
        }
    }

    pub fn len(&self) -> usize {
        self.map.read().unwrap().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn idle_timeout(&self) -> Duration {
        self.idle
    }

    /// Opens a session; 429 when the cap is reached.
    pub fn open(
        &self,
        policy: Arc<Loaded>,
        state: RolloutState,
        task: &[f32],
    ) -> ApiResult<String> {
        let mut id_bytes = [0u8; 16];
        rand::rng().fill_bytes(&mut id_bytes);
        let id: String = id_bytes.iter().map(|b| format!("{b:02x}")).collect();
        let now = Instant::now();
        let session = Session {
            policy,
            state,
            steps: 0,
            done: false,
            created: now,
            last_used: now,
            trajectory: crate::learn::interactive::Rollout {
                task: task.to_vec(),
                steps: Vec::new(),
                terminated: false,
            },
            truncated: false,
        };
        let mut map = self.map.write().unwrap();
        if map.len() >= self.capacity {
            return Err(ApiError::too_many(
                format!(
                    "the server holds its limit of {} open sessions: delete finished ones \
                     (idle ones close after {} s)",
                    self.capacity,
                    self.idle.as_secs()
                ),
                5,
            ));
        }
        map.insert(id.clone(), Arc::new(Mutex::new(session)));
        Ok(id)
    }

    pub fn get(&self, id: &str) -> ApiResult<Arc<Mutex<Session>>> {
        self.map
            .read()
            .unwrap()
            .get(id)
            .cloned()
            .ok_or_else(|| ApiError::not_found(format!("no session {id:?} (it may have expired)")))
    }

    pub fn remove(&self, id: &str) -> bool {
        self.map.write().unwrap().remove(id).is_some()
    }

    /// Closes sessions idle for longer than the timeout, and finished ones after their own
    /// (longer) one: they wait for the teacher's feedback. Returns how many.
    pub fn expire(&self) -> usize {
        let (idle, finished) = (self.idle, self.finished);
        let mut map = self.map.write().unwrap();
        let before = map.len();
        map.retain(|_, s| match s.try_lock() {
            Ok(s) if s.done => s.last_used.elapsed() < finished,
            Ok(s) => s.last_used.elapsed() < idle,
            // In use right now: not idle.
            Err(_) => true,
        });
        before - map.len()
    }
}

/// The key that signs `/act` states (HMAC-SHA256), kept in the data directory so states
/// outlive a restart.
pub struct StateKey([u8; 32]);

impl StateKey {
    pub fn random() -> StateKey {
        let mut k = [0u8; 32];
        rand::rng().fill_bytes(&mut k);
        StateKey(k)
    }

    /// Reads `<data_dir>/state.key`, making it (mode 0600) on first use.
    pub fn load_or_create(data_dir: &std::path::Path) -> anyhow::Result<StateKey> {
        let path = data_dir.join("state.key");
        match std::fs::read(&path) {
            Ok(bytes) if bytes.len() == 32 => {
                let mut k = [0u8; 32];
                k.copy_from_slice(&bytes);
                Ok(StateKey(k))
            }
            Ok(_) => anyhow::bail!("{} is not a 32-byte key", path.display()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                let key = StateKey::random();
                super::auth::write_private(&path, &key.0)?;
                Ok(key)
            }
            Err(e) => Err(e.into()),
        }
    }

    fn mac(&self, policy_id: i64, payload: &[u8]) -> [u8; 32] {
        let mut k = [0u8; 64];
        k[..32].copy_from_slice(&self.0);
        let ipad: Vec<u8> = k.iter().map(|b| b ^ 0x36).collect();
        let opad: Vec<u8> = k.iter().map(|b| b ^ 0x5c).collect();
        let inner = Sha256::new()
            .chain_update(&ipad)
            .chain_update(policy_id.to_le_bytes())
            .chain_update(payload)
            .finalize();
        Sha256::new()
            .chain_update(&opad)
            .chain_update(inner)
            .finalize()
            .into()
    }

    /// The state as an opaque string bound to the policy.
    pub fn seal(&self, policy_id: i64, state: &RolloutState) -> String {
        let payload = serde_json::to_vec(state).expect("a rollout state serialises");
        let mac = self.mac(policy_id, &payload);
        format!(
            "{}.{}",
            URL_SAFE_NO_PAD.encode(&payload),
            URL_SAFE_NO_PAD.encode(mac)
        )
    }

    /// The state back; 422 at `/state` unless this server sealed it for this policy.
    pub fn open(&self, policy_id: i64, sealed: &str) -> ApiResult<RolloutState> {
        let bad = || {
            ApiError::invalid(
                "/state",
                format!("not a state this server issued for policy {policy_id}"),
            )
        };
        let (p, m) = sealed.split_once('.').ok_or_else(bad)?;
        let payload = URL_SAFE_NO_PAD.decode(p).map_err(|_| bad())?;
        let mac = URL_SAFE_NO_PAD.decode(m).map_err(|_| bad())?;
        if !bool::from(self.mac(policy_id, &payload).as_slice().ct_eq(&mac)) {
            return Err(bad());
        }
        serde_json::from_slice(&payload).map_err(|_| bad())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state() -> RolloutState {
        RolloutState::Reactive {
            task: vec![3.0],
            steps: 2,
            done: false,
        }
    }

    #[test]
    fn sealed_states_open_only_for_their_policy_and_untouched() {
        let key = StateKey::random();
        let sealed = key.seal(7, &state());
        assert_eq!(key.open(7, &sealed).unwrap(), state());
        assert_eq!(
            key.open(8, &sealed).unwrap_err().pointer.as_deref(),
            Some("/state")
        );
        let mut tampered = sealed.clone().into_bytes();
        tampered[3] ^= 1;
        assert!(key
            .open(7, std::str::from_utf8(&tampered).unwrap())
            .is_err());
        assert!(StateKey::random().open(7, &sealed).is_err());
    }

    #[test]
    fn observations_of_the_wrong_size_or_not_finite_are_rejected() {
        assert!(check_vector(&[1.0, 2.0], 2, "observation_dim", "/observation").is_ok());
        let e = check_vector(&[1.0], 2, "observation_dim", "/observation").unwrap_err();
        assert_eq!(e.pointer.as_deref(), Some("/observation"));
        let e =
            check_vector(&[1.0, f32::INFINITY], 2, "observation_dim", "/observation").unwrap_err();
        assert_eq!(e.pointer.as_deref(), Some("/observation/1"));
    }
}
