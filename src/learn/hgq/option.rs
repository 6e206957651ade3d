//! One option (subgoal) of hg-DAgger/Q as a Q-learner: its online and target networks, its
//! prioritized replay, its ε schedule and whether it is frozen.
//!
//! - **ε annealed per option** ([`Exploration`]), as Le et al.'s code: random play until the
//!   option first reaches its subgoal, then ε falls linearly from `start` to `end` over
//!   `anneal` of that option's own samples.
//! - **Freezing** ([`Freezing`]): once the option's success over its last `window` segments
//!   (those that entered its buffer) passes `threshold`, it stops learning and storing
//!   experience, and acts with ε = `end` (the authors: trailing 100, > 0.9).
//! - **Updates**: one Double-DQN step on a prioritized batch every `update_every` samples
//!   (Algorithm 3, line 11), the target network copied from the online one every
//!   `target_sync` updates.

use std::collections::VecDeque;

use anyhow::Result;
use candle_core::{Device, Tensor};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::dqn::{argmax, double_dqn_targets, weighted_huber, QConfig, QNet};
use super::replay::{PrioritizedReplay, ReplayConfig, Transition};
use crate::domain::Schema;
use crate::learn::params::{Adam, Params};

/// ε of ε-greedy, per option (`config.model.exploration`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Exploration {
    pub start: f64,
    pub end: f64,
    /// Samples of the option, counted from its first success, over which ε falls.
    pub anneal: u64,
}

impl Default for Exploration {
    fn default() -> Self {
        Exploration {
            start: 1.0,
            end: 0.02,
            anneal: 5_000,
        }
    }
}

impl Exploration {
    /// ε after `since_success` samples since the option first reached its subgoal (`None`:
    /// it never has, so it still plays at random).
    pub fn epsilon(&self, since_success: Option<u64>) -> f64 {
        match since_success {
            None => self.start,
            Some(k) => {
                let f = (k as f64 / self.anneal.max(1) as f64).min(1.0);
                self.start + (self.end - self.start) * f
            }
        }
    }
}

/// When an option stops learning (`config.model.freeze`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Freezing {
    /// Segments the success rate is taken over (the last ones).
    pub window: usize,
    /// Frozen once the rate over a full window exceeds this.
    pub threshold: f64,
}

impl Default for Freezing {
    fn default() -> Self {
        Freezing {
            window: 50,
            threshold: 0.9,
        }
    }
}

/// The learning settings of every option (`config.model` of hg-DAgger/Q, beside the networks).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QLearning {
    pub gamma: f64,
    pub batch: usize,
    pub learning_rate: f64,
    /// One update per this many samples of the option.
    pub update_every: u64,
    /// Updates between copies of the online network into the target network.
    pub target_sync: u64,
    /// Fewest transitions in the buffer before the first update.
    pub warmup: usize,
}

impl Default for QLearning {
    fn default() -> Self {
        QLearning {
            gamma: 0.99,
            batch: 32,
            learning_rate: 1e-3,
            update_every: 1,
            target_sync: 250,
            warmup: 200,
        }
    }
}

/// Everything an option learner is built from.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct OptionSettings {
    pub q: QConfig,
    pub learning: QLearning,
    pub replay: ReplayConfig,
    pub exploration: Exploration,
    pub freeze: Freezing,
}

/// One option's Q-learner.
pub struct OptionLearner {
    pub settings: OptionSettings,
    schema: Schema,
    params: Params,
    net: QNet,
    target_params: Params,
    target: QNet,
    adam: Adam,
    pub replay: PrioritizedReplay,
    /// Samples the option has taken (acting, whether or not they entered the buffer).
    pub samples: u64,
    /// `samples` when the option first reached its subgoal.
    first_success: Option<u64>,
    pub updates: u64,
    recent: VecDeque<bool>,
    pub frozen: bool,
}

impl OptionLearner {
    /// A fresh learner over observations of `schema`, weights drawn from `seed`.
    pub fn new(settings: OptionSettings, schema: &Schema, seed: u64) -> Result<OptionLearner> {
        let (params, vb) = Params::seeded(seed);
        let net = QNet::new(&settings.q, schema, vb)?;
        let (target_params, tvb) = Params::seeded(seed);
        let target = QNet::new(&settings.q, schema, tvb)?;
        target_params.load(&params.tensors())?;
        let adam = Adam::new(&params, settings.learning.learning_rate, 0.0);
        Ok(OptionLearner {
            replay: PrioritizedReplay::new(settings.replay.clone()),
            schema: schema.clone(),
            settings,
            params,
            net,
            target_params,
            target,
            adam,
            samples: 0,
            first_success: None,
            updates: 0,
            recent: VecDeque::new(),
            frozen: false,
        })
    }

    pub fn params(&self) -> &Params {
        &self.params
    }

    /// What the network reads for a full observation.
    pub fn prepare(&self, obs: &[f32]) -> Vec<f32> {
        self.settings.q.prepare(&self.schema, obs)
    }

    /// The current ε.
    pub fn epsilon(&self) -> f64 {
        if self.frozen {
            return self.settings.exploration.end;
        }
        let since = self.first_success.map(|s| self.samples - s);
        self.settings.exploration.epsilon(since)
    }

    /// Q-values of a prepared observation.
    pub fn values(&self, x: &[f32]) -> Result<Vec<f32>> {
        Ok(self.net.values(&[x])?.remove(0))
    }

    /// The greedy action for a prepared observation.
    pub fn greedy(&self, x: &[f32]) -> Result<usize> {
        Ok(argmax(&self.values(x)?))
    }

    /// ε-greedy with `epsilon`.
    pub fn act(&self, x: &[f32], epsilon: f64, rng: &mut impl Rng) -> Result<usize> {
        if rng.random::<f64>() < epsilon {
            Ok(rng.random_range(0..self.net.actions()))
        } else {
            self.greedy(x)
        }
    }

    /// Counts one sample of the option; `reached`: it reached its subgoal on it.
    pub fn count_sample(&mut self, reached: bool) {
        self.samples += 1;
        if reached && self.first_success.is_none() {
            self.first_success = Some(self.samples);
        }
    }

    /// Records the outcome of a segment that entered the option's buffer, and freezes the
    /// option when its recent success passes the threshold.
    pub fn record_outcome(&mut self, success: bool) {
        let f = &self.settings.freeze;
        self.recent.push_back(success);
        while self.recent.len() > f.window.max(1) {
            self.recent.pop_front();
        }
        if self.recent.len() >= f.window.max(1) {
            let rate = self.recent.iter().filter(|&&s| s).count() as f64 / self.recent.len() as f64;
            if rate > f.threshold {
                self.frozen = true;
            }
        }
    }

    /// The success rate of the last segments, and how many it is taken over.
    pub fn recent_success(&self) -> (f64, usize) {
        let n = self.recent.len();
        let s = self.recent.iter().filter(|&&s| s).count();
        (if n == 0 { 0.0 } else { s as f64 / n as f64 }, n)
    }

    /// Stores a transition (nothing once frozen).
    pub fn store(&mut self, t: Transition) {
        if !self.frozen {
            self.replay.push(t);
        }
    }

    /// One Double-DQN step on a prioritized batch if one is due (every `update_every`
    /// samples, once the buffer holds `warmup`, never when frozen); returns its loss.
    pub fn maybe_update(&mut self, rng: &mut impl Rng) -> Result<Option<f32>> {
        let l = &self.settings.learning;
        if self.frozen
            || self.replay.len() < l.warmup.max(l.batch)
            || !self.samples.is_multiple_of(l.update_every.max(1))
        {
            return Ok(None);
        }
        self.update(rng).map(Some)
    }

    /// One Double-DQN step on a prioritized batch; updates the priorities of its transitions.
    pub fn update(&mut self, rng: &mut impl Rng) -> Result<f32> {
        let l = self.settings.learning.clone();
        let beta = self.settings.replay.beta_at(self.updates);
        let batch = self.replay.sample(l.batch, beta, rng);
        let ts: Vec<&Transition> = batch.indices.iter().map(|&i| self.replay.get(i)).collect();
        let next: Vec<&[f32]> = ts.iter().map(|t| &*t.next).collect();
        let online_next = self.net.values(&next)?;
        let target_next = self.target.values(&next)?;
        let rewards: Vec<f32> = ts.iter().map(|t| t.reward).collect();
        let done: Vec<bool> = ts.iter().map(|t| t.done).collect();
        let y = double_dqn_targets(&rewards, &done, &online_next, &target_next, l.gamma as f32);
        let flat: Vec<f32> = ts.iter().flat_map(|t| t.obs.iter().copied()).collect();
        let x = Tensor::from_vec(flat, (ts.len(), self.net.in_dim()), &Device::Cpu)?;
        let actions: Vec<usize> = ts.iter().map(|t| t.action).collect();
        let q = self.net.forward(&x)?;
        let (loss, td) = weighted_huber(&q, &actions, &y, &batch.weights)?;
        let grads = loss.backward()?;
        let g = self.adam.collect(&grads)?;
        self.adam.step_with(&g)?;
        self.replay.update(&batch.indices, &td);
        self.updates += 1;
        if self.updates.is_multiple_of(l.target_sync.max(1)) {
            self.target_params.load(&self.params.tensors())?;
        }
        Ok(loss.to_scalar::<f32>()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn epsilon_is_one_until_the_first_success_then_falls_linearly_to_its_end() {
        let e = Exploration {
            start: 1.0,
            end: 0.1,
            anneal: 100,
        };
        assert_eq!(e.epsilon(None), 1.0);
        assert_eq!(e.epsilon(Some(0)), 1.0);
        // A quarter of the way: 1 − 0.25 · 0.9 = 0.775.
        assert!((e.epsilon(Some(25)) - 0.775).abs() < 1e-12);
        assert!((e.epsilon(Some(100)) - 0.1).abs() < 1e-12);
        assert!((e.epsilon(Some(10_000)) - 0.1).abs() < 1e-12);
    }

    fn learner(freeze: Freezing) -> OptionLearner {
        let schema = super::super::tests::schema(4, 2);
        let settings = OptionSettings {
            freeze,
            exploration: Exploration {
                start: 1.0,
                end: 0.0,
                anneal: 10,
            },
            ..OptionSettings::default()
        };
        OptionLearner::new(settings, &schema, 1).unwrap()
    }

    #[test]
    fn an_option_anneals_on_its_own_samples_from_its_first_success_and_freezes_on_its_window() {
        let mut o = learner(Freezing {
            window: 4,
            threshold: 0.7,
        });
        for _ in 0..5 {
            o.count_sample(false);
        }
        assert_eq!(o.epsilon(), 1.0);
        o.count_sample(true);
        for _ in 0..5 {
            o.count_sample(false);
        }
        // 5 samples since the first success, of 10: ε = 0.5.
        assert!((o.epsilon() - 0.5).abs() < 1e-12, "{}", o.epsilon());
        // 3 of 4 = 0.75 > 0.7 only once the window is full.
        for s in [true, true, true] {
            o.record_outcome(s);
            assert!(!o.frozen);
        }
        o.record_outcome(false);
        assert!(o.frozen);
        assert_eq!(o.epsilon(), 0.0);
        let x: std::sync::Arc<[f32]> = std::sync::Arc::from(vec![0.0f32; 4]);
        o.store(Transition {
            obs: x.clone(),
            action: 0,
            reward: 0.0,
            next: x,
            done: true,
        });
        assert!(o.replay.is_empty(), "a frozen option stores nothing");
    }

    #[test]
    fn updates_move_q_toward_a_terminal_reward() {
        let mut o = learner(Freezing::default());
        let x: std::sync::Arc<[f32]> = std::sync::Arc::from(vec![1.0f32, 0.0, 0.5, 0.0]);
        for _ in 0..64 {
            o.store(Transition {
                obs: x.clone(),
                action: 1,
                reward: 1.0,
                next: x.clone(),
                done: true,
            });
        }
        let rng = &mut <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0);
        for _ in 0..300 {
            o.update(rng).unwrap();
        }
        let q = o.values(&x).unwrap();
        assert!((q[1] - 1.0).abs() < 0.05, "{q:?}");
        // Every replayed transition now has a small TD error: priorities fell from 1.
        assert!(o.replay.mass(0) < 0.5);
    }
}
