//! Open rollouts: sessions capped in number, closed when idle, each recording its trajectory
//! (observations, actions and call-stack decisions, as learn's rollout types) for the
//! teacher's feedback.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use rand::RngCore;

use super::{Error, Loaded, Result, StepAnswer};
use crate::learn::rollout::{Rollout, RolloutStep};
use crate::learn::{RolloutState, StepResult};
use crate::policy::executor::RecordedDecision;

/// Most steps of a session's trajectory kept for feedback; a longer rollout goes on, but its
/// trajectory is marked truncated and takes no feedback.
pub const MAX_TRAJECTORY_STEPS: usize = 4_096;

/// One rollout in progress, or finished and waiting for feedback.
pub struct Session {
    pub policy: Arc<Loaded>,
    /// The id of the token that opened it: only that token may step, read or close it.
    pub owner: String,
    pub state: RolloutState,
    pub steps: u64,
    pub done: bool,
    pub created: Instant,
    pub last_used: Instant,
    /// What the rollout did: observations, actions and call-stack decisions, step by step.
    pub trajectory: Rollout,
    /// More steps than [`MAX_TRAJECTORY_STEPS`] were taken: the trajectory is incomplete.
    pub truncated: bool,
}

impl Session {
    /// Records one step (`decisions` taken on `observation`).
    fn record(
        &mut self,
        observation: &[f32],
        result: &StepResult,
        decisions: Vec<RecordedDecision>,
    ) {
        if self.trajectory.steps.len() >= MAX_TRAJECTORY_STEPS {
            self.truncated = true;
            return;
        }
        self.trajectory.steps.push(RolloutStep {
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

    /// Starts a rollout of `policy` on `task` and opens a session for it, owned by the token
    /// `owner`; returns its id. A bad task is invalid at `/task…`; [`Error::Capacity`] when
    /// the cap is reached.
    pub fn open(&self, policy: Arc<Loaded>, owner: &str, task: &[f32]) -> Result<String> {
        let state = policy.start(task)?;
        let mut id_bytes = [0u8; 16];
        rand::rng().fill_bytes(&mut id_bytes);
        let id: String = id_bytes.iter().map(|b| format!("{b:02x}")).collect();
        let now = Instant::now();
        let session = Session {
            policy,
            owner: owner.to_string(),
            state,
            steps: 0,
            done: false,
            created: now,
            last_used: now,
            trajectory: Rollout {
                task: task.to_vec(),
                steps: Vec::new(),
                terminated: false,
            },
            truncated: false,
        };
        let mut map = self.map.write().unwrap();
        if map.len() >= self.capacity {
            return Err(Error::Capacity {
                message: format!(
                    "the server holds its limit of {} open sessions: delete finished ones \
                     (idle ones close after {} s)",
                    self.capacity,
                    self.idle.as_secs()
                ),
                retry_after_secs: 5,
            });
        }
        map.insert(id.clone(), Arc::new(Mutex::new(session)));
        Ok(id)
    }

    /// Session `id`, if `owner` (a token id) opened it; `None`: whoever opened it. Another
    /// token's session is not found, as one that does not exist.
    pub fn get(&self, id: &str, owner: Option<&str>) -> Result<Arc<Mutex<Session>>> {
        let not_found = || Error::NotFound(format!("no session {id:?} (it may have expired)"));
        let session = self
            .map
            .read()
            .unwrap()
            .get(id)
            .cloned()
            .ok_or_else(not_found)?;
        if let Some(owner) = owner {
            if session.lock().unwrap().owner != owner {
                return Err(not_found());
            }
        }
        Ok(session)
    }

    /// Steps session `id` (opened by `owner`) on `obs` and records the step in its
    /// trajectory; `prefix` is the request's path to the step (e.g. `/steps/2` in a batch)
    /// for bad observation values. A rollout that cannot go on (its step limit reached) ends
    /// the session: it is `done` from then on.
    pub fn step(&self, id: &str, owner: &str, obs: &[f32], prefix: &str) -> Result<StepAnswer> {
        let session = self.get(id, Some(owner))?;
        let mut s = session.lock().unwrap();
        if s.done {
            return Err(Error::Conflict(format!(
                "session {id} has terminated: start a new one"
            )));
        }
        let policy = s.policy.clone();
        let mut decisions = Vec::new();
        let (answer, result) = match policy.step_recorded(&mut s.state, obs, prefix, &mut decisions)
        {
            Ok(r) => r,
            Err(e @ Error::Conflict(_)) => {
                s.done = true;
                s.last_used = Instant::now();
                return Err(e);
            }
            Err(e) => return Err(e),
        };
        s.record(obs, &result, decisions);
        s.steps += 1;
        s.done = answer.done;
        s.last_used = Instant::now();
        Ok(answer)
    }

    /// Closes session `id` if `owner` opened it.
    pub fn remove(&self, id: &str, owner: &str) -> bool {
        let mut map = self.map.write().unwrap();
        let owned = map
            .get(id)
            .is_some_and(|s| s.lock().unwrap().owner == owner);
        owned && map.remove(id).is_some()
    }

    /// The tokens that own open sessions.
    pub fn owners(&self) -> Vec<String> {
        let map = self.map.read().unwrap();
        let mut owners: Vec<String> = map
            .values()
            .map(|s| s.lock().unwrap().owner.clone())
            .collect();
        owners.sort_unstable();
        owners.dedup();
        owners
    }

    /// Closes every session `owner` opened (its token was revoked); returns how many.
    pub fn close_owned_by(&self, owner: &str) -> usize {
        let mut map = self.map.write().unwrap();
        let before = map.len();
        map.retain(|_, s| s.lock().unwrap().owner != owner);
        before - map.len()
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
