//! hg-DAgger/Q's meta-controller: a classifier over the root's subgoals, trained by DAgger on
//! the teacher's high-level labels only (Algorithm 3, lines 18, 21 and 23).
//!
//! The network reads the whole observation through the convolutional encoder (when the schema
//! has a shape), then a hidden ReLU layer and a softmax over the subgoals. A refit is `epochs`
//! passes over the aggregated labels in shuffled batches, cross-entropy, Adam, warm from the
//! current weights (the authors refit their meta-controller without re-initialising it).

use std::sync::Arc;

use anyhow::Result;
use candle_core::{Device, Tensor};
use candle_nn::{Module, VarBuilder};
use rand::seq::SliceRandom;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::dqn::argmax;
use crate::domain::{FieldError, Schema};
use crate::learn::conv::{ConvConfig, ObsInput};
use crate::learn::lstm::Dense;
use crate::learn::params::{Adam, Params};

/// The meta-controller's network and refits (`config.model.meta`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MetaConfig {
    pub conv: ConvConfig,
    pub hidden: usize,
    pub learning_rate: f64,
    pub batch: usize,
    /// Passes over the aggregated labels per refit.
    pub epochs: f64,
}

impl Default for MetaConfig {
    fn default() -> Self {
        MetaConfig {
            conv: ConvConfig {
                blocks: vec![16, 32],
                kernel: 3,
                dense: 128,
                grid: None,
                beside: None,
            },
            hidden: 128,
            learning_rate: 1e-3,
            batch: 32,
            epochs: 2.0,
        }
    }
}

impl MetaConfig {
    pub fn check(&self) -> std::result::Result<(), FieldError> {
        self.conv.check().map_err(|e| e.under("/conv"))?;
        if !(1..=4_096).contains(&self.hidden) {
            return Err(FieldError::new("/hidden", "must be between 1 and 4096"));
        }
        if !(self.learning_rate > 0.0 && self.learning_rate <= 1.0) {
            return Err(FieldError::new("/learning_rate", "must be in (0, 1]"));
        }
        if !(1..=4_096).contains(&self.batch) {
            return Err(FieldError::new("/batch", "must be between 1 and 4096"));
        }
        if !(self.epochs > 0.0 && self.epochs <= 1_000.0) {
            return Err(FieldError::new("/epochs", "must be in (0, 1000]"));
        }
        Ok(())
    }
}

/// The classifier: observations → logits over `choices`.
pub struct MetaNet {
    input: ObsInput,
    hidden: Dense,
    out: Dense,
    in_dim: usize,
}

impl MetaNet {
    /// Weights `enc.*`, `hidden.*`, `out.*` under `vb`.
    pub fn new(cfg: &MetaConfig, schema: &Schema, choices: usize, vb: VarBuilder) -> Result<Self> {
        let input = ObsInput::new(schema, &cfg.conv, vb.pp("enc"))?;
        let hidden = Dense::new(input.dim(), cfg.hidden, vb.pp("hidden"))?;
        let out = Dense::new(cfg.hidden, choices, vb.pp("out"))?;
        Ok(MetaNet {
            input,
            hidden,
            out,
            in_dim: schema.observation_dim(),
        })
    }

    /// `x`: `n × observation_dim` → `n × choices` logits.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let e = self.input.forward(x)?;
        self.out.forward(&self.hidden.forward(&e)?.relu()?)
    }

    /// Logits of one observation, without a gradient.
    pub fn logits(&self, obs: &[f32]) -> Result<Vec<f32>> {
        let x = Tensor::from_slice(obs, (1, self.in_dim), &Device::Cpu)?;
        Ok(self.forward(&x)?.detach().to_vec2::<f32>()?.remove(0))
    }
}

/// The meta-controller with its optimiser and its aggregated labels `D_HI`.
pub struct MetaController {
    pub cfg: MetaConfig,
    params: Params,
    net: MetaNet,
    adam: Adam,
    /// `(s, g*)`: observations and the teacher's subgoal there.
    pub labels: Vec<(Arc<[f32]>, usize)>,
}

impl MetaController {
    pub fn new(cfg: MetaConfig, schema: &Schema, choices: usize, seed: u64) -> Result<Self> {
        let (params, vb) = Params::seeded(seed);
        let net = MetaNet::new(&cfg, schema, choices, vb)?;
        let adam = Adam::new(&params, cfg.learning_rate, 0.0);
        Ok(MetaController {
            cfg,
            params,
            net,
            adam,
            labels: Vec::new(),
        })
    }

    pub fn params(&self) -> &Params {
        &self.params
    }

    /// The greedy subgoal at `obs` (the untrained network's too: Algorithm 3 starts from it).
    pub fn choose(&self, obs: &[f32]) -> Result<usize> {
        Ok(argmax(&self.net.logits(obs)?))
    }

    /// Refits on every aggregated label; returns the last batch's mean cross-entropy.
    pub fn refit(&mut self, rng: &mut impl Rng) -> Result<f32> {
        let n = self.labels.len();
        if n == 0 {
            return Ok(0.0);
        }
        let batch = self.cfg.batch.min(n);
        let steps = ((self.cfg.epochs * n as f64) / batch as f64)
            .ceil()
            .max(1.0) as usize;
        let mut order: Vec<usize> = (0..n).collect();
        let mut cursor = n;
        let mut last = 0.0;
        for _ in 0..steps {
            if cursor + batch > n {
                order.shuffle(rng);
                cursor = 0;
            }
            let idx = &order[cursor..cursor + batch];
            cursor += batch;
            let flat: Vec<f32> = idx
                .iter()
                .flat_map(|&i| self.labels[i].0.iter().copied())
                .collect();
            let x = Tensor::from_vec(flat, (batch, self.net.in_dim), &Device::Cpu)?;
            let logits = self.net.forward(&x)?;
            let lp = candle_nn::ops::log_softmax(&logits, 1)?;
            let targets: Vec<u32> = idx.iter().map(|&i| self.labels[i].1 as u32).collect();
            let t = Tensor::from_vec(targets, (batch, 1), &Device::Cpu)?;
            let loss = (lp.gather(&t, 1)?.mean_all()? * -1.0)?;
            let grads = loss.backward()?;
            let g = self.adam.collect(&grads)?;
            self.adam.step_with(&g)?;
            last = loss.to_scalar::<f32>()?;
        }
        Ok(last)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn a_refit_learns_the_labels_it_aggregated() {
        let schema = super::super::tests::schema(3, 1);
        let cfg = MetaConfig {
            epochs: 200.0,
            batch: 4,
            ..MetaConfig::default()
        };
        let mut m = MetaController::new(cfg, &schema, 3, 5).unwrap();
        for k in 0..3 {
            let mut o = vec![0.0f32; 3];
            o[k] = 1.0;
            m.labels.push((Arc::from(o), (k + 1) % 3));
        }
        let rng = &mut rand::rngs::StdRng::seed_from_u64(1);
        let loss = m.refit(rng).unwrap();
        assert!(loss < 0.05, "{loss}");
        for (o, g) in m.labels.clone() {
            assert_eq!(m.choose(&o).unwrap(), g);
        }
    }
}
