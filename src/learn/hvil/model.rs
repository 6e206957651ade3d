//! HVIL's networks: the generator and posterior PHPs, the posterior's bidirectional LSTM over
//! a trace, their plain-Rust copies for sampling and serving, and the packing of a batch's
//! traces row after row.

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::domain::{Hierarchy, Trace};
use crate::learn::kernels::Seq;
use crate::learn::lstm::{CpuDense, CpuLstm, Dense, LstmLayer};
use crate::policy::executor;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HvilConfig {
    /// Hidden units of every PHP's MLP (the paper: 16).
    pub php_hidden: usize,
    /// Units of each direction of the posterior's LSTM (the paper: 32).
    pub lstm_hidden: usize,
    /// Subtract a control variate from the score-function weights: per trace and time step, a
    /// running mean of the KL still to come after that step. It does not depend on the current
    /// sample, so the gradient stays unbiased; it cuts the variance of the long sums of future
    /// KLs. Off in the authors' method.
    pub score_baseline: bool,
}

impl Default for HvilConfig {
    fn default() -> Self {
        HvilConfig {
            php_hidden: 16,
            lstm_hidden: 32,
            score_baseline: false,
        }
    }
}

/// One parametrized hierarchical procedure: `[features ‖ context] → hidden → choices`.
#[derive(Debug, Clone)]
pub struct Php {
    hidden: Dense,
    out: Dense,
}

impl Php {
    pub fn new(input: usize, hidden: usize, choices: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Php {
            hidden: Dense::new(input, hidden, vb.pp("hidden"))?,
            out: Dense::new(hidden, choices, vb.pp("out"))?,
        })
    }

    /// `x`: `n × input` → logits `n × choices` (unmasked).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.out.forward(&self.hidden.forward(x)?.relu()?)
    }

    pub fn to_cpu(&self) -> Result<CpuPhp> {
        Ok(CpuPhp {
            hidden: self.hidden.to_cpu()?,
            out: self.out.to_cpu()?,
        })
    }
}

/// A PHP's weights as plain vectors, for per-decision evaluation while sampling and serving.
#[derive(Debug, Clone)]
pub struct CpuPhp {
    hidden: CpuDense,
    out: CpuDense,
}

impl CpuPhp {
    /// Logits for one input row.
    pub fn logits(&self, x: &[f32]) -> Vec<f32> {
        let mut h = vec![0.0; self.hidden.out_dim()];
        self.hidden.apply(x, &mut h);
        h.iter_mut().for_each(|v| *v = v.max(0.0));
        let mut y = vec![0.0; self.out.out_dim()];
        self.out.apply(&h, &mut y);
        y
    }
}

/// The generator and posterior PHPs and the posterior's bidirectional LSTM.
pub struct HvilModel {
    pub cfg: HvilConfig,
    pub hierarchy: Hierarchy,
    pub observation_dim: usize,
    pub(super) generator: Vec<Php>,
    pub(super) posterior: Vec<Php>,
    lstm_fwd: LstmLayer,
    lstm_bwd: LstmLayer,
}

/// Width of the posterior LSTM's input row: previous action (with "none"), `o_t`, and `a_t`
/// (with "terminate").
pub fn lstm_input_dim(num_actions: usize, observation_dim: usize) -> usize {
    2 * (num_actions + 1) + observation_dim
}

/// Appends the posterior LSTM's input rows for `trace` to `out`.
pub fn push_lstm_inputs(trace: &Trace, num_actions: usize, out: &mut Vec<f32>) {
    let a1 = num_actions + 1;
    for t in 0..trace.len() {
        let start = out.len();
        out.resize(start + a1, 0.0);
        let prev = if t == 0 {
            num_actions
        } else {
            trace.actions()[t - 1]
        };
        out[start + prev] = 1.0;
        out.extend_from_slice(trace.observation(t));
        let start = out.len();
        out.resize(start + a1, 0.0);
        out[start + trace.action(t).unwrap_or(num_actions)] = 1.0;
    }
}

impl HvilModel {
    pub fn new(
        cfg: HvilConfig,
        hierarchy: Hierarchy,
        observation_dim: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        if let Some((p, c)) = hierarchy.procedures().iter().find_map(|p| {
            p.callees
                .iter()
                .find(|&&c| hierarchy.callee_arg_size(c) > 0)
                .map(|&c| (p, c))
        }) {
            candle_core::bail!(
                "HVIL does not yet learn callee arguments: procedure {:?} calls {:?}, which takes one",
                p.name,
                hierarchy.callee_name(c)
            );
        }
        let ctx = 2 * cfg.lstm_hidden;
        let na = hierarchy.num_actions();
        let mut generator = Vec::new();
        let mut posterior = Vec::new();
        for (k, p) in hierarchy.procedures().iter().enumerate() {
            let f = executor::frame_feature_dim(&hierarchy, k);
            let choices = p.num_choices();
            generator.push(Php::new(
                f + observation_dim,
                cfg.php_hidden,
                choices,
                vb.pp("generator").pp(&p.name),
            )?);
            posterior.push(Php::new(
                f + ctx,
                cfg.php_hidden,
                choices,
                vb.pp("posterior").pp(&p.name),
            )?);
        }
        let lin = lstm_input_dim(na, observation_dim);
        Ok(HvilModel {
            lstm_fwd: LstmLayer::new(lin, cfg.lstm_hidden, vb.pp("posterior").pp("lstm_fwd"))?,
            lstm_bwd: LstmLayer::new(lin, cfg.lstm_hidden, vb.pp("posterior").pp("lstm_bwd"))?,
            cfg,
            hierarchy,
            observation_dim,
            generator,
            posterior,
        })
    }

    /// Posterior context `b` of packed traces: `x` is `rows × lstm_input_dim` → `rows × 2H`.
    pub fn context(&self, x: &Tensor, seqs: &[Seq]) -> Result<Tensor> {
        let f = self.lstm_fwd.forward(x, seqs, false)?;
        let b = self.lstm_bwd.forward(x, seqs, true)?;
        Tensor::cat(&[f, b], 1)
    }

    /// Posterior context of a packed batch, with gradient: computed once, read (as values) by
    /// the sampler and (as a tensor) by the loss.
    pub fn packed_context(&self, packed: &Packed) -> Result<Tensor> {
        let lin = packed.lstm_inputs.len() / packed.rows;
        let x = Tensor::from_slice(&packed.lstm_inputs, (packed.rows, lin), &Device::Cpu)?;
        self.context(&x, &packed.seqs)
    }

    /// Plain-Rust copies of the weights, for sampling, serving and evaluation.
    pub fn to_cpu(&self) -> Result<CpuHvil> {
        Ok(CpuHvil {
            generator: self
                .generator
                .iter()
                .map(Php::to_cpu)
                .collect::<Result<_>>()?,
            posterior: self
                .posterior
                .iter()
                .map(Php::to_cpu)
                .collect::<Result<_>>()?,
            lstm_fwd: self.lstm_fwd.to_cpu()?,
            lstm_bwd: self.lstm_bwd.to_cpu()?,
        })
    }
}

/// The model's weights as plain vectors.
#[derive(Debug, Clone)]
pub struct CpuHvil {
    pub generator: Vec<CpuPhp>,
    pub posterior: Vec<CpuPhp>,
    lstm_fwd: CpuLstm,
    lstm_bwd: CpuLstm,
}

impl CpuHvil {
    /// Posterior context of packed traces (`rows × 2H`, row-major), without gradient.
    pub fn context(&self, x: &[f32], seqs: &[Seq]) -> Vec<f32> {
        let f = self.lstm_fwd.run(x, seqs, false);
        let b = self.lstm_bwd.run(x, seqs, true);
        let hd = self.lstm_fwd.hidden;
        let rows = f.len() / hd;
        let mut out = Vec::with_capacity(rows * 2 * hd);
        for r in 0..rows {
            out.extend_from_slice(&f[r * hd..(r + 1) * hd]);
            out.extend_from_slice(&b[r * hd..(r + 1) * hd]);
        }
        out
    }
}

/// The traces of a batch, packed row after row.
pub struct Packed {
    pub seqs: Vec<Seq>,
    /// `rows × observation_dim`.
    pub observations: Vec<f32>,
    /// `rows × lstm_input_dim`.
    pub lstm_inputs: Vec<f32>,
    pub rows: usize,
}

impl Packed {
    pub fn new(traces: &[&Trace], num_actions: usize) -> Self {
        let mut seqs = Vec::with_capacity(traces.len());
        let mut observations = Vec::new();
        let mut lstm_inputs = Vec::new();
        let mut rows = 0;
        for t in traces {
            seqs.push(Seq {
                start: rows,
                len: t.len(),
            });
            rows += t.len();
            observations.extend_from_slice(t.observations());
            push_lstm_inputs(t, num_actions, &mut lstm_inputs);
        }
        Packed {
            seqs,
            observations,
            lstm_inputs,
            rows,
        }
    }
}
