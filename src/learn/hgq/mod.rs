//! hg-DAgger/Q (Le et al. 2018, Algorithm 3): hierarchically guided DAgger at the high level,
//! Q-learning at the low level. The teacher only names subgoals; each option learns from the
//! pseudo-reward of its own termination test, and hierarchical guidance decides which of the
//! learner's experience enters which option's replay buffer.
//!
//! - [`replay`]: proportional prioritized replay over a sum-tree, importance weights.
//! - [`dqn`]: an option's Q-network over the convolutional encoder, the Double-DQN target and
//!   the weighted Huber loss.
//! - [`option`]: one option as a learner: online and target networks, replay, ε annealed on its
//!   own samples, freezing once its recent success passes a threshold.
//! - [`meta`]: the meta-controller, a classifier over subgoals trained on the teacher's
//!   high-level labels.
//!
//! [`HgDaggerQ::episode`] runs one round of Algorithm 3 against a [`SubgoalEpisode`] (an
//! environment instance that knows its subgoals' termination tests and pseudo-rewards, and a
//! teacher that names subgoals): the meta-controller picks a subgoal, the option acts
//! ε-greedily until its termination test holds (one Q-update per sample, line 11), and once
//! the episode is over, if it failed, the teacher labels every high-level state, the labels
//! join `D_HI`, and each segment's transitions join its option's buffer only as long as the
//! meta-controller's choices agree with the teacher's (lines 17–20); a successful episode's
//! segments all join (line 22). The meta-controller is refit every `meta_every` episodes
//! (line 23).

pub mod dqn;
pub mod job;
pub mod meta;
pub mod option;
pub mod replay;

use std::sync::Arc;

use anyhow::Result;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::domain::{FieldError, Schema};
use meta::{MetaConfig, MetaController};
use option::{Exploration, Freezing, OptionLearner, OptionSettings, QLearning};
use replay::{ReplayConfig, Transition};

/// hg-DAgger/Q's settings (`config.model` of an `hg-dagger-q` job).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HgqConfig {
    pub meta: MetaConfig,
    pub q: dqn::QConfig,
    pub learning: QLearning,
    pub replay: ReplayConfig,
    pub exploration: Exploration,
    pub freeze: Freezing,
    /// Most primitive steps one option may take before control returns to the
    /// meta-controller (a guard against an option that never terminates).
    pub option_steps: usize,
    /// Episodes between refits of the meta-controller.
    pub meta_every: usize,
}

impl Default for HgqConfig {
    fn default() -> Self {
        HgqConfig {
            meta: MetaConfig::default(),
            q: dqn::QConfig::default(),
            learning: QLearning::default(),
            replay: ReplayConfig::default(),
            exploration: Exploration::default(),
            freeze: Freezing::default(),
            option_steps: 20,
            meta_every: 10,
        }
    }
}

impl HgqConfig {
    /// Checks every size against `schema`; pointers are relative to the model object.
    pub fn check(&self, schema: &Schema) -> Result<(), FieldError> {
        self.meta.check().map_err(|e| e.under("/meta"))?;
        self.q.check(schema).map_err(|e| e.under("/q"))?;
        let l = &self.learning;
        if !(0.0..=1.0).contains(&l.gamma) {
            return Err(FieldError::new("/learning/gamma", "must be in [0, 1]"));
        }
        if !(1..=4_096).contains(&l.batch) {
            return Err(FieldError::new("/learning/batch", "must be in 1..=4096"));
        }
        if !(l.learning_rate > 0.0 && l.learning_rate <= 1.0) {
            return Err(FieldError::new(
                "/learning/learning_rate",
                "must be in (0, 1]",
            ));
        }
        let r = &self.replay;
        if !(1..=1_000_000).contains(&r.capacity) {
            return Err(FieldError::new(
                "/replay/capacity",
                "must be in 1..=1000000",
            ));
        }
        if !(0.0..=1.0).contains(&r.alpha) || !(0.0..=1.0).contains(&r.beta) {
            return Err(FieldError::new(
                "/replay",
                "alpha and beta must be in [0, 1]",
            ));
        }
        let e = &self.exploration;
        if !(0.0..=1.0).contains(&e.start) || !(0.0..=1.0).contains(&e.end) {
            return Err(FieldError::new(
                "/exploration",
                "start and end must be in [0, 1]",
            ));
        }
        if !(0.0..=1.0).contains(&self.freeze.threshold) {
            return Err(FieldError::new("/freeze/threshold", "must be in [0, 1]"));
        }
        if !(1..=10_000).contains(&self.option_steps) {
            return Err(FieldError::new("/option_steps", "must be in 1..=10000"));
        }
        if self.meta_every == 0 {
            return Err(FieldError::new("/meta_every", "must be at least 1"));
        }
        Ok(())
    }

    fn option_settings(&self) -> OptionSettings {
        OptionSettings {
            q: self.q.clone(),
            learning: self.learning.clone(),
            replay: self.replay.clone(),
            exploration: self.exploration.clone(),
            freeze: self.freeze.clone(),
        }
    }
}

/// What one primitive step under a subgoal gave.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SubgoalStep {
    /// The pseudo-reward `pseudo(s̃; g)`.
    pub reward: f32,
    /// `terminal(s̃; g)`: the subgoal is reached.
    pub reached: bool,
}

/// An environment instance seen through its subgoals, with a teacher that names them.
pub trait SubgoalEpisode {
    fn observation(&self) -> Vec<f32>;
    /// A new subgoal `g` starts at the current state (its termination test is relative to it).
    fn begin(&mut self, g: usize);
    /// Takes primitive action `a` under the subgoal begun last.
    fn act(&mut self, a: usize) -> SubgoalStep;
    /// The episode has ended in an absorbing state (the task achieved): no bootstrapping.
    fn terminal(&self) -> bool;
    /// No more actions: terminal, or the horizon reached.
    fn over(&self) -> bool;
    /// `Inspect_FULL`.
    fn success(&self) -> bool;
    /// `Label_HI` at the current state: the teacher's subgoal.
    fn teacher_subgoal(&self) -> usize;
}

/// One high-level step of an episode: `(s_h, g_h, τ_h)`, with the teacher's `g*_h`.
struct Segment {
    obs: Arc<[f32]>,
    chosen: usize,
    teacher: usize,
    transitions: Vec<Transition>,
    reached: bool,
}

/// What one training episode did.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EpisodeReport {
    pub success: bool,
    /// High-level labels the teacher gave (0 when the episode succeeded).
    pub high_level_labels: u64,
    /// Primitive environment steps taken.
    pub samples: u64,
    /// Transitions that entered the options' buffers.
    pub stored: u64,
}

/// The learner: a meta-controller and one Q-learner per subgoal.
pub struct HgDaggerQ {
    pub cfg: HgqConfig,
    pub meta: MetaController,
    pub options: Vec<OptionLearner>,
    pub episodes: u64,
    /// A diagnostic of the low level alone: training episodes follow the teacher's subgoals
    /// instead of the meta-controller's (so every segment agrees and enters its buffer).
    pub teacher_chooses: bool,
}

impl HgDaggerQ {
    /// Fresh networks for `subgoals` subgoals over observations of `schema` (the options'
    /// actions are the schema's), drawn from `seed`.
    pub fn new(cfg: HgqConfig, schema: &Schema, subgoals: usize, seed: u64) -> Result<Self> {
        let meta = MetaController::new(cfg.meta.clone(), schema, subgoals, seed)?;
        let options = (0..subgoals)
            .map(|g| OptionLearner::new(cfg.option_settings(), schema, seed + 1 + g as u64))
            .collect::<Result<Vec<_>>>()?;
        Ok(HgDaggerQ {
            cfg,
            meta,
            options,
            episodes: 0,
            teacher_chooses: false,
        })
    }

    /// Runs option `g` from the current state until its termination test, the episode's end
    /// or `option_steps`; `learn`: ε-greedy with a Q-update per sample (else greedy).
    fn run_option(
        &mut self,
        env: &mut dyn SubgoalEpisode,
        g: usize,
        learn: bool,
        rng: &mut impl Rng,
    ) -> Result<(Vec<Transition>, bool)> {
        env.begin(g);
        let opt = &mut self.options[g];
        let mut x: Arc<[f32]> = Arc::from(opt.prepare(&env.observation()));
        let mut out = Vec::new();
        for _ in 0..self.cfg.option_steps {
            let eps = if learn { opt.epsilon() } else { 0.0 };
            let a = opt.act(&x, eps, rng)?;
            let step = env.act(a);
            let next: Arc<[f32]> = Arc::from(opt.prepare(&env.observation()));
            let done = step.reached || env.terminal();
            out.push(Transition {
                obs: x,
                action: a,
                reward: step.reward,
                next: next.clone(),
                done,
            });
            x = next;
            if learn {
                opt.count_sample(step.reached);
                opt.maybe_update(rng)?;
            }
            if done || env.over() {
                return Ok((out, step.reached));
            }
        }
        Ok((out, false))
    }

    /// One episode of Algorithm 3 (lines 4–23).
    pub fn episode(
        &mut self,
        env: &mut dyn SubgoalEpisode,
        rng: &mut impl Rng,
    ) -> Result<EpisodeReport> {
        let mut sigma = Vec::new();
        let mut report = EpisodeReport::default();
        while !env.over() {
            let obs: Arc<[f32]> = Arc::from(env.observation());
            let teacher = env.teacher_subgoal();
            let chosen = if self.teacher_chooses {
                teacher
            } else {
                self.meta.choose(&obs)?
            };
            let (transitions, reached) = self.run_option(env, chosen, true, rng)?;
            report.samples += transitions.len() as u64;
            sigma.push(Segment {
                obs,
                chosen,
                teacher,
                transitions,
                reached,
            });
        }
        report.success = env.success();
        let agreeing = if report.success {
            sigma.len()
        } else {
            report.high_level_labels = sigma.len() as u64;
            for s in &sigma {
                self.meta.labels.push((s.obs.clone(), s.teacher));
            }
            sigma
                .iter()
                .position(|s| s.chosen != s.teacher)
                .unwrap_or(sigma.len())
        };
        for s in sigma.into_iter().take(agreeing) {
            let opt = &mut self.options[s.chosen];
            if !opt.frozen {
                report.stored += s.transitions.len() as u64;
            }
            for t in s.transitions {
                opt.store(t);
            }
            opt.record_outcome(s.reached);
        }
        self.episodes += 1;
        if self.episodes.is_multiple_of(self.cfg.meta_every as u64) {
            self.meta.refit(rng)?;
        }
        Ok(report)
    }

    /// A greedy episode (no learning): the meta-controller's subgoals, or the teacher's when
    /// `teacher_subgoals` (a test of the options alone). Whether it achieved the task.
    pub fn evaluate(
        &mut self,
        env: &mut dyn SubgoalEpisode,
        teacher_subgoals: bool,
        rng: &mut impl Rng,
    ) -> Result<bool> {
        // A cap on high-level steps (Le et al.'s test loop has none; see maze-domain.md § 6).
        for _ in 0..10_000 {
            if env.over() {
                break;
            }
            let g = if teacher_subgoals {
                env.teacher_subgoal()
            } else {
                self.meta.choose(&env.observation())?
            };
            self.run_option(env, g, false, rng)?;
        }
        Ok(env.success())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use crate::domain::Schema;

    /// A schema of `dim` flat floats and `actions` actions without arguments.
    pub fn schema(dim: usize, actions: usize) -> Schema {
        let actions = (0..actions)
            .map(|i| serde_json::from_value(serde_json::json!({ "name": format!("a{i}") })))
            .collect::<Result<Vec<_>, _>>()
            .unwrap();
        Schema::new(dim, actions, 0).unwrap()
    }
}
