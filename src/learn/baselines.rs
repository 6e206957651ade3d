//! Flat behaviour-cloning baselines: the paper's end-to-end RNN (`bc-lstm`) and a reactive MLP
//! (`bc-mlp`). Both predict a softmax over the actions and termination (index `A`).

use candle_core::{Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::kernels::{self, Seq};
use super::lstm::{CpuDense, CpuLstm, Dense, LstmLayer};
use crate::domain::{ActionId, Trace};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BcLstmConfig {
    /// Units of every LSTM layer (the paper: 64).
    pub hidden: usize,
    /// Stacked LSTM layers (the paper: 4).
    pub layers: usize,
    /// Units of the input and output MLPs (the paper: 64).
    pub mlp: usize,
}

impl Default for BcLstmConfig {
    fn default() -> Self {
        BcLstmConfig {
            hidden: 64,
            layers: 4,
            mlp: 64,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BcMlpConfig {
    pub hidden: usize,
}

impl Default for BcMlpConfig {
    fn default() -> Self {
        BcMlpConfig { hidden: 64 }
    }
}

/// Input row of the recurrent baseline at step `t`: `[task ‖ o_t ‖ onehot(a_{t−1}, with none)]`.
/// Giving it its own previous action makes it a stronger baseline than observations alone.
pub fn push_lstm_input(
    task: &[f32],
    obs: &[f32],
    prev: Option<ActionId>,
    num_actions: usize,
    out: &mut Vec<f32>,
) {
    out.extend_from_slice(task);
    out.extend_from_slice(obs);
    let s = out.len();
    out.resize(s + num_actions + 1, 0.0);
    out[s + prev.unwrap_or(num_actions)] = 1.0;
}

pub fn lstm_input_dim(task_dim: usize, obs_dim: usize, num_actions: usize) -> usize {
    task_dim + obs_dim + num_actions + 1
}

/// Target class of step `t`: its action, or `A` for termination.
fn target(trace: &Trace, t: usize, num_actions: usize) -> u32 {
    trace.action(t).unwrap_or(num_actions) as u32
}

/// Sum over steps of `−log p(a_t)` from logits `rows × (A + 1)`.
fn cross_entropy_sum(logits: &Tensor, targets: &[u32]) -> Result<Tensor> {
    let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    let idx = Tensor::from_slice(targets, (targets.len(), 1), &Device::Cpu)?;
    logp.gather(&idx, 1)?.sum_all()?.neg()
}

/// The paper's RNN baseline: MLP in, stacked LSTM, MLP out.
pub struct BcLstm {
    pub cfg: BcLstmConfig,
    input: Dense,
    layers: Vec<LstmLayer>,
    post: Dense,
    out: Dense,
    num_actions: usize,
    in_dim: usize,
}

impl BcLstm {
    pub fn new(
        cfg: BcLstmConfig,
        task_dim: usize,
        obs_dim: usize,
        num_actions: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let in_dim = lstm_input_dim(task_dim, obs_dim, num_actions);
        let layers = (0..cfg.layers)
            .map(|l| {
                let input = if l == 0 { cfg.mlp } else { cfg.hidden };
                LstmLayer::new(input, cfg.hidden, vb.pp(format!("lstm{l}")))
            })
            .collect::<Result<_>>()?;
        Ok(BcLstm {
            input: Dense::new(in_dim, cfg.mlp, vb.pp("input"))?,
            post: Dense::new(cfg.hidden, cfg.mlp, vb.pp("post"))?,
            out: Dense::new(cfg.mlp, num_actions + 1, vb.pp("out"))?,
            layers,
            num_actions,
            in_dim,
            cfg,
        })
    }

    /// Summed cross-entropy of the traces (packed): `rows × in` → scalar.
    pub fn loss(&self, traces: &[&Trace]) -> Result<Tensor> {
        let mut x = Vec::new();
        let mut targets = Vec::new();
        let mut seqs = Vec::new();
        let mut rows = 0;
        for tr in traces {
            seqs.push(Seq {
                start: rows,
                len: tr.len(),
            });
            rows += tr.len();
            for t in 0..tr.len() {
                let prev = t.checked_sub(1).and_then(|p| tr.action(p));
                push_lstm_input(tr.task(), tr.observation(t), prev, self.num_actions, &mut x);
                targets.push(target(tr, t, self.num_actions));
            }
        }
        let x = Tensor::from_vec(x, (rows, self.in_dim), &Device::Cpu)?;
        let mut h = self.input.forward(&x)?.relu()?;
        for layer in &self.layers {
            h = layer.forward(&h, &seqs, false)?;
        }
        let logits = self.out.forward(&self.post.forward(&h)?.relu()?)?;
        cross_entropy_sum(&logits, &targets)
    }

    pub fn to_cpu(&self) -> Result<CpuBcLstm> {
        Ok(CpuBcLstm {
            input: self.input.to_cpu()?,
            layers: self
                .layers
                .iter()
                .map(LstmLayer::to_cpu)
                .collect::<Result<_>>()?,
            post: self.post.to_cpu()?,
            out: self.out.to_cpu()?,
            num_actions: self.num_actions,
        })
    }
}

/// The recurrent baseline's weights as plain vectors, for step-by-step inference.
pub struct CpuBcLstm {
    input: CpuDense,
    layers: Vec<CpuLstm>,
    post: CpuDense,
    out: CpuDense,
    num_actions: usize,
}

impl CpuBcLstm {
    /// Size of the state vectors `h` and `c` (all layers concatenated).
    pub fn state_size(&self) -> usize {
        self.layers.iter().map(|l| l.hidden).sum()
    }

    /// One step: updates the state, returns the logits over actions and termination.
    pub fn step(
        &self,
        task: &[f32],
        obs: &[f32],
        prev: Option<ActionId>,
        h: &mut [f32],
        c: &mut [f32],
    ) -> Vec<f32> {
        let mut x = Vec::new();
        push_lstm_input(task, obs, prev, self.num_actions, &mut x);
        let mut z = vec![0.0; self.input.out_dim()];
        self.input.apply(&x, &mut z);
        z.iter_mut().for_each(|v| *v = v.max(0.0));
        let mut off = 0;
        for layer in &self.layers {
            let (hs, cs) = (
                &mut h[off..off + layer.hidden],
                &mut c[off..off + layer.hidden],
            );
            layer.step(&z, hs, cs);
            z = hs.to_vec();
            off += layer.hidden;
        }
        let mut p = vec![0.0; self.post.out_dim()];
        self.post.apply(&z, &mut p);
        p.iter_mut().for_each(|v| *v = v.max(0.0));
        let mut y = vec![0.0; self.out.out_dim()];
        self.out.apply(&p, &mut y);
        y
    }
}

/// The reactive baseline: `[task ‖ o_t] → hidden → hidden → A + 1`.
pub struct BcMlp {
    pub cfg: BcMlpConfig,
    l1: Dense,
    l2: Dense,
    out: Dense,
    num_actions: usize,
    in_dim: usize,
}

impl BcMlp {
    pub fn new(
        cfg: BcMlpConfig,
        task_dim: usize,
        obs_dim: usize,
        num_actions: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let in_dim = task_dim + obs_dim;
        Ok(BcMlp {
            l1: Dense::new(in_dim, cfg.hidden, vb.pp("l1"))?,
            l2: Dense::new(cfg.hidden, cfg.hidden, vb.pp("l2"))?,
            out: Dense::new(cfg.hidden, num_actions + 1, vb.pp("out"))?,
            num_actions,
            in_dim,
            cfg,
        })
    }

    pub fn loss(&self, traces: &[&Trace]) -> Result<Tensor> {
        let mut x = Vec::new();
        let mut targets = Vec::new();
        for tr in traces {
            for t in 0..tr.len() {
                x.extend_from_slice(tr.task());
                x.extend_from_slice(tr.observation(t));
                targets.push(target(tr, t, self.num_actions));
            }
        }
        let x = Tensor::from_vec(x, (targets.len(), self.in_dim), &Device::Cpu)?;
        let h = self.l2.forward(&self.l1.forward(&x)?.relu()?)?.relu()?;
        cross_entropy_sum(&self.out.forward(&h)?, &targets)
    }

    pub fn to_cpu(&self) -> Result<CpuBcMlp> {
        Ok(CpuBcMlp {
            l1: self.l1.to_cpu()?,
            l2: self.l2.to_cpu()?,
            out: self.out.to_cpu()?,
        })
    }
}

pub struct CpuBcMlp {
    l1: CpuDense,
    l2: CpuDense,
    out: CpuDense,
}

impl CpuBcMlp {
    pub fn logits(&self, task: &[f32], obs: &[f32]) -> Vec<f32> {
        let x: Vec<f32> = task.iter().chain(obs).copied().collect();
        let mut a = vec![0.0; self.l1.out_dim()];
        self.l1.apply(&x, &mut a);
        a.iter_mut().for_each(|v| *v = v.max(0.0));
        let mut b = vec![0.0; self.l2.out_dim()];
        self.l2.apply(&a, &mut b);
        b.iter_mut().for_each(|v| *v = v.max(0.0));
        let mut y = vec![0.0; self.out.out_dim()];
        self.out.apply(&b, &mut y);
        y
    }
}

/// Greedy choice among actions and termination: `None` is termination.
pub fn greedy(logits: &[f32], num_actions: usize) -> Option<ActionId> {
    let mask = vec![true; logits.len()];
    let i = kernels::argmax_masked(logits, &mask);
    (i < num_actions).then_some(i)
}
