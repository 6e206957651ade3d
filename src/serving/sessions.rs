//! Open rollouts: sessions capped in number, closed when idle, each recording its trajectory
//! (observations, actions and call-stack decisions, as learn's rollout types) for the
//! teacher's feedback.
//!
//! A session's rollout state lives in this process's memory only (a step is a few matrix
//! products; it never waits for the database). Its id and, once it finishes, its recorded
//! trajectory are in the database ([`crate::store::rollouts`]): the id is never handed out
//! twice, across restarts and servers sharing the database; the trajectory is written before
//! the finishing answer is sent, so feedback on it works after a restart or on another server.
//! A session whose server restarted (or that another server holds) is answered as lost
//! ([`Error::Gone`]): its episode must restart.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use rand::RngCore;

use super::{Error, Loaded, PolicyCache, Result, StepAnswer};
use crate::domain::FieldError;
use crate::learn::feedback::StepReward;
use crate::learn::rollout::{Rollout, RolloutStep};
use crate::learn::{RolloutState, StepResult};
use crate::policy::executor::{Choice, RecordedDecision};
use crate::store::experience::NewTransition;
use crate::store::{rollouts as store, Db};
use crate::wire::sessions::reward_problem;

/// What the client's environment said about the session's previous action, sent with a step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EnvFeedback {
    pub reward: Option<f64>,
    /// The episode ended after the previous action: the step's observation is the last one.
    pub terminated: bool,
}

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
    /// The finished trajectory is in the database.
    pub stored: bool,
    /// Created with `sample` (continuous values are drawn from this generator) or an
    /// `epsilon` (the options' ε-greedy draws).
    pub noise: Option<rand::rngs::StdRng>,
    /// The rewards the client sent, per recorded step whose action they answer.
    pub rewards: Vec<StepReward>,
}

impl Session {
    /// Records the reward of the last recorded step's action (nothing when that step was not
    /// recorded: the trajectory is truncated).
    fn record_reward(&mut self, reward: f32, terminal: bool) {
        let step = self.steps as usize - 1;
        if step < self.trajectory.steps.len() && self.trajectory.steps[step].action.is_some() {
            self.rewards.push(StepReward {
                step,
                reward,
                terminal,
            });
        }
    }

    /// The rewarded transitions of the trajectory, with the option in force at each (the
    /// root's callee last called) and the action: what [`crate::store::experience`] keeps.
    pub fn transitions(&self) -> Vec<NewTransition> {
        let mut option = Vec::with_capacity(self.trajectory.steps.len());
        let mut cur = None;
        for st in &self.trajectory.steps {
            for d in st.decisions.iter().filter(|d| d.depth == 0) {
                cur = match d.choice {
                    Choice::Call { callee, .. } => Some(callee as i64),
                    Choice::Terminate => None,
                };
            }
            option.push(cur);
        }
        self.rewards
            .iter()
            .filter_map(|r| {
                let action = self.trajectory.steps.get(r.step)?.action?;
                Some(NewTransition {
                    step: r.step as i64,
                    option: option[r.step],
                    action: action as i64,
                    reward: f64::from(r.reward),
                    terminal: r.terminal,
                })
            })
            .collect()
    }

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
            value: result.value.clone(),
        });
        self.trajectory.terminated = result.done;
    }
}

/// A session's recorded rollout and the policy that ran it.
pub struct Recorded {
    pub policy: Arc<Loaded>,
    pub rollout: Rollout,
    pub done: bool,
    pub truncated: bool,
}

fn unfinished(id: &str) -> Error {
    Error::Conflict(format!(
        "session {id} has not finished: feedback is on finished rollouts (step it until the \
         policy stops, or POST /v1/sessions/{id}/finish to end it where it stands)"
    ))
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
    /// The id is recorded in `db` first: one taken already (by this or another server, now or
    /// before a restart) is never handed out again.
    pub async fn open(
        &self,
        db: &Db,
        policy: Arc<Loaded>,
        owner: &str,
        task: &[f32],
        sample: bool,
        epsilon: Option<f64>,
    ) -> Result<String> {
        let mut state = policy.start(task)?;
        if let Some(e) = epsilon {
            if !(0.0..=1.0).contains(&e) {
                return Err(FieldError::new("/epsilon", "must be between 0 and 1").into());
            }
            match &mut state {
                RolloutState::Options { epsilon, .. } => *epsilon = e,
                _ => {
                    return Err(FieldError::new(
                        "/epsilon",
                        format!(
                            "only an hg-dagger-q policy explores (its options act ε-greedily); \
                             policy {} is {}",
                            policy.id,
                            policy.config().algorithm.name()
                        ),
                    )
                    .into())
                }
            }
        }
        let explores = epsilon.is_some_and(|e| e > 0.0);
        if self.map.read().unwrap().len() >= self.capacity {
            return Err(self.full());
        }
        let id = loop {
            let mut id_bytes = [0u8; 16];
            rand::rng().fill_bytes(&mut id_bytes);
            let id: String = id_bytes.iter().map(|b| format!("{b:02x}")).collect();
            if store::open(&db.writer, &id, policy.id, owner).await? {
                break id;
            }
        };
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
            stored: false,
            noise: (sample || explores)
                .then(|| <rand::rngs::StdRng as rand::SeedableRng>::from_rng(&mut rand::rng())),
            rewards: Vec::new(),
        };
        let mut map = self.map.write().unwrap();
        if map.len() >= self.capacity {
            return Err(self.full());
        }
        map.insert(id.clone(), Arc::new(Mutex::new(session)));
        Ok(id)
    }

    fn full(&self) -> Error {
        Error::Capacity {
            message: format!(
                "the server holds its limit of {} open sessions: delete finished ones \
                 (idle ones close after {} s)",
                self.capacity,
                self.idle.as_secs()
            ),
            retry_after_secs: 5,
        }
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
    ///
    /// `env` is what the client's environment gave for the previous action: its reward is
    /// recorded for that action (refused on the first step, which has none); `terminated`
    /// records `obs` as the episode's last observation and finishes the session without a
    /// step of the policy (its answer takes no action).
    pub fn step(
        &self,
        id: &str,
        owner: &str,
        obs: &[f32],
        env: EnvFeedback,
        prefix: &str,
    ) -> Result<StepAnswer> {
        let session = self.get(id, Some(owner))?;
        let mut s = session.lock().unwrap();
        if s.done {
            return Err(Error::Conflict(format!(
                "session {id} has terminated: start a new one"
            )));
        }
        let at = |f: &str| format!("{prefix}/{f}");
        if let Some(r) = env.reward {
            if let Some(problem) = reward_problem(r) {
                return Err(FieldError::new(at("reward"), problem).into());
            }
            if s.steps == 0 {
                return Err(FieldError::new(
                    at("reward"),
                    "the session's first step has no previous action to reward",
                )
                .into());
            }
        }
        if env.terminated {
            if s.steps == 0 {
                return Err(FieldError::new(
                    at("terminated"),
                    "the session's first step has no previous action that could end the episode",
                )
                .into());
            }
            if env.reward.is_none() {
                return Err(FieldError::new(
                    at("reward"),
                    "give the reward of the action that ended the episode with terminated",
                )
                .into());
            }
            let schema = &s.policy.config().schema;
            if obs.len() != schema.observation_dim() {
                return Err(FieldError::new(
                    at("observation"),
                    format!(
                        "has {} values, the policy's observation_dim is {}",
                        obs.len(),
                        schema.observation_dim()
                    ),
                )
                .into());
            }
            if let Some(i) = obs.iter().position(|v| !v.is_finite()) {
                return Err(FieldError::new(
                    format!("{prefix}/observation/{i}"),
                    "must be a finite number",
                )
                .into());
            }
        }
        if let Some(r) = env.reward {
            s.record_reward(r as f32, env.terminated);
        }
        if env.terminated {
            if s.trajectory.steps.len() < MAX_TRAJECTORY_STEPS {
                s.trajectory.steps.push(RolloutStep {
                    observation: obs.to_vec(),
                    action: None,
                    decisions: Vec::new(),
                    value: None,
                });
            } else {
                s.truncated = true;
            }
            s.trajectory.terminated = true;
            s.done = true;
            s.last_used = Instant::now();
            return Ok(StepAnswer {
                action: None,
                arg: None,
                value: None,
                done: true,
                stack: Vec::new(),
            });
        }
        let policy = s.policy.clone();
        let mut decisions = Vec::new();
        let s = &mut *s;
        let noise = s.noise.as_mut().map(|r| r as &mut dyn RngCore);
        let (answer, result) =
            match policy.step_recorded(&mut s.state, obs, prefix, &mut decisions, noise) {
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

    /// Ends session `id` (opened by `owner`, `None`: by anyone) where it stands, if it has not
    /// ended: a rollout the client cut off at its horizon (not terminated). Its trajectory is
    /// stored as a finished one's.
    pub async fn finish(&self, db: &Db, id: &str, owner: Option<&str>) -> Result<()> {
        {
            let session = self.get(id, owner)?;
            let mut s = session.lock().unwrap();
            s.done = true;
            s.last_used = Instant::now();
        }
        self.store(db, id).await
    }

    /// Writes session `id`'s trajectory to `db` if it has finished and is not stored yet
    /// (idempotent); call it before answering the step that finished it. A session no longer
    /// here (closed meanwhile) is left as it is.
    pub async fn store(&self, db: &Db, id: &str) -> Result<()> {
        let Some(session) = self.map.read().unwrap().get(id).cloned() else {
            return Ok(());
        };
        let snapshot = {
            let s = session.lock().unwrap();
            (s.done && !s.stored)
                .then(|| (s.steps, s.truncated, s.trajectory.clone(), s.transitions()))
        };
        let Some((steps, truncated, rollout, transitions)) = snapshot else {
            return Ok(());
        };
        let json = serde_json::to_string(&rollout).expect("a rollout serialises");
        // The trajectory and its replay data commit together.
        let mut tx = db.write().await?;
        let stored = store::finish(
            &mut *tx,
            id,
            steps as i64,
            rollout.terminated,
            truncated,
            &json,
        )
        .await?;
        if stored {
            for t in &transitions {
                crate::store::experience::insert(&mut *tx, id, t).await?;
            }
        }
        tx.commit().await?;
        session.lock().unwrap().stored = true;
        Ok(())
    }

    /// Why session `id` is not here, from the database: never opened (or another token's):
    /// [`Error::NotFound`]; finished (and closed since): [`Error::Conflict`]; opened but not
    /// finished (its server restarted, another server holds it, or it idled out):
    /// [`Error::Gone`], the episode must restart.
    pub async fn missing(&self, db: &Db, id: &str, owner: Option<&str>) -> Error {
        let not_found = || Error::NotFound(format!("no session {id:?}"));
        let row = match store::get(&db.reader, id).await {
            Ok(Some(row)) if owner.is_none_or(|o| o == row.owner) => row,
            Ok(_) => return not_found(),
            Err(e) => return e.into(),
        };
        match row.finished {
            None if row.closed => Error::NotFound(format!("session {id} was closed")),
            Some(_) => Error::Conflict(format!(
                "session {id} has finished and is closed: start a new one (its trajectory \
                 takes feedback at /v1/sessions/{id}/trajectory and /feedback)"
            )),
            None => Error::Gone(format!(
                "the episode must restart: session {id} holds no rollout state on this server \
                 (its server restarted, another server sharing the database holds it, or it \
                 idled out); open a new session and start the episode again"
            )),
        }
    }

    /// Session `id`'s recorded rollout (opened by `owner`, `None`: anyone's): from this
    /// server while it is here, from the database otherwise (after a restart, or from
    /// another server). An unfinished session's is a [`Error::Conflict`] unless `live` asks
    /// for it as it stands.
    pub async fn recorded(
        &self,
        db: &Db,
        cache: &PolicyCache,
        id: &str,
        owner: Option<&str>,
        live: bool,
    ) -> Result<Recorded> {
        if let Ok(session) = self.get(id, owner) {
            let (done, recorded) = {
                let s = session.lock().unwrap();
                let recorded = Recorded {
                    policy: s.policy.clone(),
                    rollout: s.trajectory.clone(),
                    done: s.done,
                    truncated: s.truncated,
                };
                (s.done, recorded)
            };
            if !done && !live {
                return Err(unfinished(id));
            }
            if done {
                self.store(db, id).await?;
            }
            return Ok(recorded);
        }
        let row = store::get(&db.reader, id).await?;
        let Some(row) = row.filter(|r| owner.is_none_or(|o| o == r.owner)) else {
            return Err(Error::NotFound(format!(
                "no session {id:?} (it may have expired)"
            )));
        };
        let Some(finished) = row.finished else {
            return Err(if live {
                self.missing(db, id, owner).await
            } else {
                unfinished(id)
            });
        };
        let rollout: Rollout =
            crate::store::from_json(&finished.rollout_json, "rollout").map_err(Error::Internal)?;
        Ok(Recorded {
            policy: cache.get(db, row.policy_id).await?,
            rollout,
            done: true,
            truncated: finished.truncated,
        })
    }

    /// Closes session `id` if `owner` opened it, and records that in `db` (a step on it is
    /// then not found, not lost). A finished one's trajectory is stored first.
    pub async fn close(&self, db: &Db, id: &str, owner: &str) -> Result<bool> {
        if self.get(id, Some(owner)).is_err() {
            return Ok(false);
        }
        self.store(db, id).await?;
        let closed = self.remove(id, owner);
        if closed {
            store::close(&db.writer, id).await?;
        }
        Ok(closed)
    }

    /// Closes session `id` if `owner` opened it (in memory only: see [`Sessions::close`]).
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
