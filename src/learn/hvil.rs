//! HVIL: variational inference of control programs (Fox et al.), as the authors implemented it,
//! batched.
//!
//! - Generator `p`: one PHP per procedure, an MLP over `[frame features ‖ o_t]` with a softmax
//!   over `{terminate} ∪ callees`.
//! - Posterior `q`: the same structure with its own weights, reading a bidirectional-LSTM
//!   context `b_t` instead of `o_t`.
//! - Loss per unannotated trace: sample the call stack from `q` (no gradient), then at every
//!   decision the analytic one-step `KL(q‖p)`, plus the sequential score-function term
//!   `Σ_i KL_i.detach() · Σ_{j<i} log q(z_j)`; annotated decisions: `−log p(z) − log q(z)`.
//!
//! Batching: sampling runs in plain Rust on copies of the posterior's weights; once a batch's
//! call stacks are known, every decision's inputs are known, so each procedure's `p` and `q`
//! logits for all its decisions are one matmul each, and the loss a handful of tensor ops.

use candle_core::{Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::kernels::{self, Seq};
use super::lstm::{CpuDense, CpuLstm, Dense, LstmLayer};
use crate::domain::{Hierarchy, ProcId, Trace};
use crate::policy::executor::{self, CallStack, Choice, Decider, Frame, Guide};

/// Masked logits get this value: large enough to vanish, finite so `0 · log 0` stays 0.
pub const MASKED: f32 = -1e9;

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
    generator: Vec<Php>,
    posterior: Vec<Php>,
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

/// Picks decisions from a PHP set reading `[frame features ‖ input row]`: greedily, or by
/// sampling from the masked softmax.
pub struct PhpDecider<'a> {
    pub h: &'a Hierarchy,
    pub phps: &'a [CpuPhp],
    /// The current step's input row (`o_t` for the generator, `b_t` for the posterior).
    pub input: &'a [f32],
    /// `None`: greedy; `Some`: sample.
    pub rng: Option<&'a mut rand::rngs::StdRng>,
    /// Every decision taken, if recording.
    pub record: Option<&'a mut Vec<Recorded>>,
    scratch: Vec<f32>,
}

/// A decision as the loss needs it.
#[derive(Debug, Clone)]
pub struct Recorded {
    pub proc: ProcId,
    /// The frame had taken no step yet (τ = 0): the generator may not terminate.
    pub fresh: bool,
    pub features: Vec<f32>,
    pub choice: usize,
    pub mask_q: Vec<bool>,
}

impl<'a> PhpDecider<'a> {
    pub fn new(h: &'a Hierarchy, phps: &'a [CpuPhp], input: &'a [f32]) -> Self {
        PhpDecider {
            h,
            phps,
            input,
            rng: None,
            record: None,
            scratch: Vec::new(),
        }
    }
}

impl Decider for PhpDecider<'_> {
    fn decide(&mut self, _: &CallStack, f: &Frame, mask: &[bool]) -> anyhow::Result<Choice> {
        self.scratch.clear();
        executor::push_frame_features(self.h, f, &mut self.scratch);
        let nf = self.scratch.len();
        self.scratch.extend_from_slice(self.input);
        let logits = self.phps[f.proc].logits(&self.scratch);
        let index = match self.rng.as_deref_mut() {
            None => kernels::argmax_masked(&logits, mask),
            Some(rng) => sample_masked(&logits, mask, rng),
        };
        if let Some(rec) = self.record.as_deref_mut() {
            rec.push(Recorded {
                proc: f.proc,
                fresh: f.tau == 0,
                features: self.scratch[..nf].to_vec(),
                choice: index,
                mask_q: mask.to_vec(),
            });
        }
        Ok(Choice::from_index(index, None))
    }
}

/// Draws an index from `softmax(logits)` restricted to `mask`.
pub fn sample_masked(logits: &[f32], mask: &[bool], rng: &mut impl Rng) -> usize {
    let max = logits
        .iter()
        .zip(mask)
        .filter(|(_, &m)| m)
        .map(|(&l, _)| l)
        .fold(f32::NEG_INFINITY, f32::max);
    let weights: Vec<f32> = logits
        .iter()
        .zip(mask)
        .map(|(&l, &m)| if m { (l - max).exp() } else { 0.0 })
        .collect();
    let total: f32 = weights.iter().sum();
    let mut u = rng.random::<f32>() * total;
    let mut last = 0;
    for (i, &w) in weights.iter().enumerate() {
        if w > 0.0 {
            last = i;
            if u < w {
                return i;
            }
            u -= w;
        }
    }
    last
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

/// How a decision enters the loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DecisionKind {
    /// Sampled from `q`: analytic KL plus the score-function term.
    Sampled,
    /// Given by the teacher's annotation: `−log p(z) − log q(z)`.
    Annotated,
}

/// Every decision of a batch, in execution order per trace.
pub struct BatchDecisions {
    /// `(trace, row, kind, decision)`.
    pub decisions: Vec<(usize, usize, DecisionKind, Recorded)>,
}

/// Samples call stacks for the batch from the posterior (annotated traces replay their
/// annotation instead). No gradient: plain Rust on `cpu`'s weights, reading the posterior
/// context `ctx` (`rows × 2H`, the values of [`HvilModel::packed_context`]).
pub fn sample_batch(
    model: &HvilModel,
    cpu: &CpuHvil,
    traces: &[&Trace],
    packed: &Packed,
    ctx: &[f32],
    rng: &mut rand::rngs::StdRng,
    annotations: &[Option<Vec<Vec<Choice>>>],
) -> anyhow::Result<BatchDecisions> {
    let h = &model.hierarchy;
    let cw = 2 * model.cfg.lstm_hidden;
    let mut decisions = Vec::new();
    for (i, trace) in traces.iter().enumerate() {
        let seq = packed.seqs[i];
        let mut stack = CallStack::new(h, trace.task(), trace.len());
        for t in 0..trace.len() {
            let row = seq.start + t;
            let mut rec = Vec::new();
            let guide = Guide::Observed(trace.action(t));
            let kind = match &annotations[i] {
                None => {
                    let mut d = PhpDecider::new(h, &cpu.posterior, &ctx[row * cw..(row + 1) * cw]);
                    d.rng = Some(rng);
                    d.record = Some(&mut rec);
                    stack.run_step(h, guide, &mut d)?;
                    DecisionKind::Sampled
                }
                Some(choices) => {
                    let mut d = Replayed {
                        h,
                        choices: &choices[t],
                        next: 0,
                        record: &mut rec,
                    };
                    stack.run_step(h, guide, &mut d)?;
                    DecisionKind::Annotated
                }
            };
            decisions.extend(rec.into_iter().map(|r| (i, row, kind, r)));
        }
    }
    Ok(BatchDecisions { decisions })
}

/// Replays known choices, recording them like sampled ones.
struct Replayed<'a> {
    h: &'a Hierarchy,
    choices: &'a [Choice],
    next: usize,
    record: &'a mut Vec<Recorded>,
}

impl Decider for Replayed<'_> {
    fn decide(&mut self, _: &CallStack, f: &Frame, mask: &[bool]) -> anyhow::Result<Choice> {
        let c = *self
            .choices
            .get(self.next)
            .ok_or_else(|| anyhow::anyhow!("annotation ran out of decisions"))?;
        self.next += 1;
        let mut features = Vec::new();
        executor::push_frame_features(self.h, f, &mut features);
        self.record.push(Recorded {
            proc: f.proc,
            fresh: f.tau == 0,
            features,
            choice: c.index(),
            mask_q: mask.to_vec(),
        });
        Ok(c)
    }
}

/// The loss of a batch, and what to report of it.
pub struct BatchLoss {
    /// The surrogate whose gradient is the estimator of eq. 6 (a sum over traces).
    pub loss: Tensor,
    /// Σ of the analytic KLs over sampled decisions (the negative ELBO estimate), plus
    /// `−log p(z)` over annotated ones.
    pub kl_sum: f64,
    /// Per batch trace and time step `t`: the KL of the sampled decisions after step `t`
    /// (what the score-function baseline estimates).
    pub future_kl: Vec<Vec<f32>>,
}

/// Running means of the KL still to come after each time step, per training trace: the
/// control variate of [`HvilConfig::score_baseline`].
#[derive(Debug, Clone, Default)]
pub struct ScoreBaselines {
    /// Per training trace: `None` until first seen, then one value per time step.
    pub means: Vec<Option<Vec<f32>>>,
}

impl ScoreBaselines {
    /// Weight of the newest observation in the running mean.
    pub const RATE: f32 = 0.2;

    pub fn new(traces: usize) -> Self {
        ScoreBaselines {
            means: vec![None; traces],
        }
    }

    /// Folds one observed `future_kl` of training trace `i` into its running mean.
    pub fn update(&mut self, i: usize, observed: &[f32]) {
        match &mut self.means[i] {
            Some(m) => m
                .iter_mut()
                .zip(observed)
                .for_each(|(m, &o)| *m += Self::RATE * (o - *m)),
            slot @ None => *slot = Some(observed.to_vec()),
        }
    }
}

/// Everything the per-procedure evaluation needs, grouped by procedure.
struct Group {
    /// Positions in `BatchDecisions::decisions`.
    ids: Vec<usize>,
    rows: Vec<u32>,
    features: Vec<f32>,
    mask_p: Vec<f32>,
    mask_q: Vec<f32>,
    choices: Vec<u32>,
}

fn mask_add(allowed: &[bool]) -> impl Iterator<Item = f32> + '_ {
    allowed.iter().map(|&a| if a { 0.0 } else { MASKED })
}

/// Generator mask for a recorded decision: no termination at τ = 0.
fn generator_allowed(model: &HvilModel, r: &Recorded) -> Vec<bool> {
    let mut m = vec![true; model.hierarchy.procedure(r.proc).num_choices()];
    m[0] = !r.fresh;
    m
}

/// The analytic one-step `KL(q‖p) = Σ_c q(c)(log q(c) − log p(c))` per row, from log-probs
/// (`n × choices` → `n`).
pub fn analytic_kl(logq: &Tensor, logp: &Tensor) -> Result<Tensor> {
    (logq.exp()? * (logq - logp)?)?.sum(D::Minus1)
}

/// Computes the batched loss on sampled (or annotated) call stacks.
///
/// `frozen_weights`, when given, replaces the score-function weights `Σ_{i>j} KL_i` (used by
/// the finite-difference test, which must hold them fixed). `baselines`, per batch trace, are
/// subtracted from them (see [`HvilConfig::score_baseline`]).
pub fn batch_loss(
    model: &HvilModel,
    packed: &Packed,
    ctx: &Tensor,
    batch: &BatchDecisions,
    frozen_weights: Option<&[f32]>,
    baselines: Option<&[Option<Vec<f32>>]>,
) -> Result<BatchLoss> {
    let dev = Device::Cpu;
    let h = &model.hierarchy;
    let n_rows = packed.rows;
    let obs = Tensor::from_slice(&packed.observations, (n_rows, model.observation_dim), &dev)?;

    let mut groups: Vec<Group> = (0..h.procedures().len())
        .map(|_| Group {
            ids: Vec::new(),
            rows: Vec::new(),
            features: Vec::new(),
            mask_p: Vec::new(),
            mask_q: Vec::new(),
            choices: Vec::new(),
        })
        .collect();
    for (id, (_, row, _, r)) in batch.decisions.iter().enumerate() {
        let g = &mut groups[r.proc];
        g.ids.push(id);
        g.rows.push(*row as u32);
        g.features.extend_from_slice(&r.features);
        g.mask_p.extend(mask_add(&generator_allowed(model, r)));
        g.mask_q.extend(mask_add(&r.mask_q));
        g.choices.push(r.choice as u32);
    }

    let mut kls = Vec::new();
    let mut logq_zs = Vec::new();
    let mut logp_zs = Vec::new();
    let mut order = Vec::new();
    for (k, g) in groups.iter().enumerate() {
        let n = g.ids.len();
        if n == 0 {
            continue;
        }
        let c = h.procedure(k).num_choices();
        let fdim = g.features.len() / n;
        let rows = Tensor::from_slice(&g.rows, n, &dev)?;
        let feats = Tensor::from_slice(&g.features, (n, fdim), &dev)?;
        let xp = Tensor::cat(&[&feats, &obs.index_select(&rows, 0)?], 1)?;
        let xq = Tensor::cat(&[&feats, &ctx.index_select(&rows, 0)?], 1)?;
        let lp = (model.generator[k].forward(&xp)? + Tensor::from_slice(&g.mask_p, (n, c), &dev)?)?;
        let lq = (model.posterior[k].forward(&xq)? + Tensor::from_slice(&g.mask_q, (n, c), &dev)?)?;
        let logp = candle_nn::ops::log_softmax(&lp, D::Minus1)?;
        let logq = candle_nn::ops::log_softmax(&lq, D::Minus1)?;
        let kl = analytic_kl(&logq, &logp)?;
        let idx = Tensor::from_slice(&g.choices, (n, 1), &dev)?;
        logq_zs.push(logq.gather(&idx, 1)?.squeeze(1)?);
        logp_zs.push(logp.gather(&idx, 1)?.squeeze(1)?);
        kls.push(kl);
        order.extend_from_slice(&g.ids);
    }
    let kl = Tensor::cat(&kls, 0)?;
    let logq_z = Tensor::cat(&logq_zs, 0)?;
    let logp_z = Tensor::cat(&logp_zs, 0)?;
    let kl_vals = kl.to_vec1::<f32>()?;
    let logp_vals = logp_z.to_vec1::<f32>()?;

    // Coefficients per decision (in grouped order): which terms it contributes to.
    let total = batch.decisions.len();
    let mut pos = vec![0usize; total];
    for (j, &id) in order.iter().enumerate() {
        pos[id] = j;
    }
    let mut a_kl = vec![0.0f32; total];
    let mut c_sup = vec![0.0f32; total];
    let mut w_sf = vec![0.0f32; total];
    let mut kl_sum = 0.0f64;
    // Score-function weights: Σ of the KLs of the *later* decisions of the same trace, less
    // the baseline of the decision's time step when there is one.
    let mut future_kl: Vec<Vec<f32>> = packed.seqs.iter().map(|q| vec![0.0; q.len]).collect();
    let mut future = 0.0f32;
    let mut current_trace = usize::MAX;
    let mut current_step = usize::MAX;
    for id in (0..total).rev() {
        let (trace, row, kind, _) = &batch.decisions[id];
        let j = pos[id];
        let t = row - packed.seqs[*trace].start;
        if *trace != current_trace {
            current_trace = *trace;
            future = 0.0;
            current_step = usize::MAX;
        }
        if t != current_step {
            // Entering step t (walking backwards): `future` is the KL of the steps after it.
            let steps = &mut future_kl[*trace];
            let upto = current_step.min(steps.len());
            for v in &mut steps[t..upto] {
                *v = future;
            }
            current_step = t;
        }
        match kind {
            DecisionKind::Sampled => {
                a_kl[j] = 1.0;
                let b = baselines
                    .and_then(|b| b[*trace].as_ref())
                    .map_or(0.0, |m| m[t]);
                w_sf[j] = future - b;
                future += kl_vals[j];
                kl_sum += f64::from(kl_vals[j]);
            }
            DecisionKind::Annotated => {
                c_sup[j] = 1.0;
                kl_sum -= f64::from(logp_vals[j]);
            }
        }
    }
    if let Some(w) = frozen_weights {
        for (id, &v) in w.iter().enumerate() {
            w_sf[pos[id]] = v;
        }
    }
    let t = |v: Vec<f32>| Tensor::from_vec(v, total, &dev);
    let loss = ((kl * t(a_kl)?)?.sum_all()? + (&logq_z * t(w_sf)?)?.sum_all()?
        - ((logp_z + logq_z)? * t(c_sup)?)?.sum_all()?)?;
    Ok(BatchLoss {
        loss,
        kl_sum,
        future_kl,
    })
}

/// A teacher's label on a learner's decision: the observation and frame the learner decided
/// in, and the teacher's choice (see [`super::interactive`]).
pub type LabelledDecision<'a> = (&'a [f32], &'a Frame, Choice);

/// `−Σ log p(choice | frame, observation)` of the generator over labelled decisions, with the
/// generator's mask (no termination at τ = 0): the supervised term an annotated decision
/// contributes, without the posterior (the learner's rollout is not a demonstration).
pub fn labelled_loss(model: &HvilModel, labels: &[LabelledDecision]) -> Result<Tensor> {
    let dev = Device::Cpu;
    let h = &model.hierarchy;
    let mut total: Option<Tensor> = None;
    for k in 0..h.procedures().len() {
        let mine: Vec<&LabelledDecision> = labels.iter().filter(|(_, f, _)| f.proc == k).collect();
        if mine.is_empty() {
            continue;
        }
        let n = mine.len();
        let c = h.procedure(k).num_choices();
        let mut x = Vec::new();
        let mut mask = Vec::with_capacity(n * c);
        let mut choices = Vec::with_capacity(n);
        for (obs, frame, choice) in &mine {
            executor::push_frame_features(h, frame, &mut x);
            x.extend_from_slice(obs);
            mask.push(if frame.tau == 0 { MASKED } else { 0.0 });
            mask.extend(std::iter::repeat_n(0.0, c - 1));
            choices.push(choice.index() as u32);
        }
        let width = x.len() / n;
        let xs = Tensor::from_vec(x, (n, width), &dev)?;
        let logits = (model.generator[k].forward(&xs)? + Tensor::from_vec(mask, (n, c), &dev)?)?;
        let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
        let idx = Tensor::from_vec(choices, (n, 1), &dev)?;
        let nll = logp.gather(&idx, 1)?.sum_all()?.neg()?;
        total = Some(match total {
            None => nll,
            Some(t) => (t + nll)?,
        });
    }
    match total {
        Some(t) => Ok(t),
        None => Tensor::new(0f32, &dev),
    }
}

/// Score-function weights in decision order (for tests that hold them fixed).
#[cfg(test)]
fn score_weights(batch: &BatchDecisions, kl_in_decision_order: &[f32]) -> Vec<f32> {
    let mut w = vec![0.0; batch.decisions.len()];
    let mut future = 0.0;
    let mut current = usize::MAX;
    for id in (0..batch.decisions.len()).rev() {
        let (trace, _, kind, _) = &batch.decisions[id];
        if *trace != current {
            current = *trace;
            future = 0.0;
        }
        if *kind == DecisionKind::Sampled {
            w[id] = future;
            future += kl_in_decision_order[id];
        }
    }
    w
}

/// The same loss computed decision by decision, as the authors' code walks it (slow; the
/// reference the batched loss is tested against).
pub fn sequential_loss(
    model: &HvilModel,
    packed: &Packed,
    batch: &BatchDecisions,
) -> Result<(Tensor, Vec<f32>)> {
    let dev = Device::Cpu;
    let n_rows = packed.rows;
    let lin = packed.lstm_inputs.len() / n_rows;
    let x = Tensor::from_slice(&packed.lstm_inputs, (n_rows, lin), &dev)?;
    let ctx = model.context(&x, &packed.seqs)?;
    let obs = Tensor::from_slice(&packed.observations, (n_rows, model.observation_dim), &dev)?;
    let mut kls = Vec::new();
    let mut terms = Vec::new();
    let mut logqs: Vec<Tensor> = Vec::new();
    for (trace, row, kind, r) in &batch.decisions {
        let c = model.hierarchy.procedure(r.proc).num_choices();
        let f = Tensor::from_slice(&r.features, (1, r.features.len()), &dev)?;
        let xp = Tensor::cat(&[&f, &obs.narrow(0, *row, 1)?], 1)?;
        let xq = Tensor::cat(&[&f, &ctx.narrow(0, *row, 1)?], 1)?;
        let mp: Vec<f32> = mask_add(&generator_allowed(model, r)).collect();
        let mq: Vec<f32> = mask_add(&r.mask_q).collect();
        let lp = (model.generator[r.proc].forward(&xp)? + Tensor::from_vec(mp, (1, c), &dev)?)?;
        let lq = (model.posterior[r.proc].forward(&xq)? + Tensor::from_vec(mq, (1, c), &dev)?)?;
        let logp = candle_nn::ops::log_softmax(&lp, D::Minus1)?;
        let logq = candle_nn::ops::log_softmax(&lq, D::Minus1)?;
        let logq_z = logq.narrow(1, r.choice, 1)?.sum_all()?;
        let logp_z = logp.narrow(1, r.choice, 1)?.sum_all()?;
        match kind {
            DecisionKind::Sampled => {
                let kl = analytic_kl(&logq, &logp)?.sum_all()?;
                let kl_v = kl.to_scalar::<f32>()?;
                kls.push(kl_v);
                // KL_i.detach() · Σ_{j<i, same trace} log q(z_j)
                let earlier: Vec<&Tensor> = logqs
                    .iter()
                    .zip(&batch.decisions)
                    .filter(|(_, d)| d.0 == *trace && d.2 == DecisionKind::Sampled)
                    .map(|(t, _)| t)
                    .collect();
                if !earlier.is_empty() {
                    let s = Tensor::stack(&earlier, 0)?.sum_all()?;
                    terms.push((s * f64::from(kl_v))?);
                }
                terms.push(kl);
            }
            DecisionKind::Annotated => {
                kls.push(0.0);
                terms.push((logp_z + &logq_z)?.neg()?);
            }
        }
        logqs.push(logq_z);
    }
    let loss = Tensor::stack(&terms, 0)?.sum_all()?;
    Ok((loss, kls))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::{ActionSpec, HierarchySpec, ProcedureSpec, Schema, StepSpec, TraceSpec};
    use crate::envs::bubblesort;
    use crate::learn::params::Params;
    use rand::SeedableRng;

    fn tiny() -> (Schema, Hierarchy, Vec<Trace>) {
        let a = |n: &str| ActionSpec {
            name: n.into(),
            arg_choices: 0,
        };
        let schema = Schema::new(2, vec![a("l"), a("r")], 1).unwrap();
        let p = |name: &str, calls: &[&str], clocked| ProcedureSpec {
            name: name.into(),
            calls: calls.iter().map(|s| s.to_string()).collect(),
            clocked,
            arg_size: 0,
        };
        let spec = HierarchySpec {
            root: "top".into(),
            procedures: vec![
                p("top", &["pair", "r"], true),
                p("pair", &["l", "r"], false),
            ],
        };
        let h = Hierarchy::new(spec, &schema).unwrap();
        let trace = |acts: &[&str]| {
            let mut steps: Vec<StepSpec> = acts
                .iter()
                .enumerate()
                .map(|(i, a)| StepSpec {
                    observation: vec![i as f32 * 0.1, 1.0 - i as f32 * 0.2],
                    action: Some(a.to_string()),
                    arg: None,
                })
                .collect();
            steps.push(StepSpec {
                observation: vec![0.5, 0.5],
                action: None,
                arg: None,
            });
            Trace::parse(
                TraceSpec {
                    task: vec![acts.len() as f32],
                    steps,
                    annotation: None,
                },
                &schema,
            )
            .unwrap()
        };
        let traces = vec![trace(&["l", "r", "r"]), trace(&["r", "l", "l", "r"])];
        (schema, h, traces)
    }

    fn sampled(model: &HvilModel, traces: &[Trace], seed: u64) -> (Packed, BatchDecisions) {
        let refs: Vec<&Trace> = traces.iter().collect();
        let packed = Packed::new(&refs, model.hierarchy.num_actions());
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let cpu = model.to_cpu().unwrap();
        let none = vec![None; refs.len()];
        let ctx = model.packed_context(&packed).unwrap();
        let ctx = ctx.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let d = sample_batch(model, &cpu, &refs, &packed, &ctx, &mut rng, &none).unwrap();
        (packed, d)
    }

    #[test]
    fn the_analytic_kl_is_non_negative_and_zero_when_q_equals_p() {
        let dev = Device::Cpu;
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let logits = |rng: &mut rand::rngs::StdRng| {
            let v: Vec<f32> = (0..40).map(|_| rng.random_range(-3.0..3.0)).collect();
            candle_nn::ops::log_softmax(&Tensor::from_vec(v, (8, 5), &dev).unwrap(), D::Minus1)
                .unwrap()
        };
        let (q, p) = (logits(&mut rng), logits(&mut rng));
        let kl = analytic_kl(&q, &p).unwrap().to_vec1::<f32>().unwrap();
        assert!(kl.iter().all(|&k| k >= 0.0), "{kl:?}");
        assert!(kl.iter().any(|&k| k > 1e-3));
        let same = analytic_kl(&q, &q).unwrap().to_vec1::<f32>().unwrap();
        assert!(same.iter().all(|&k| k.abs() < 1e-6), "{same:?}");
        // A masked choice (q = 0 there) contributes nothing, not NaN.
        let masked = Tensor::new(&[[0.0f32, MASKED, 0.0]], &dev).unwrap();
        let lq = candle_nn::ops::log_softmax(&masked, D::Minus1).unwrap();
        let lp = candle_nn::ops::log_softmax(
            &Tensor::new(&[[0.0f32, 0.0, 0.0]], &dev).unwrap(),
            D::Minus1,
        )
        .unwrap();
        let k = analytic_kl(&lq, &lp).unwrap().to_vec1::<f32>().unwrap()[0];
        assert!((k - (1.5f32).ln()).abs() < 1e-5, "{k}");
    }

    #[test]
    fn the_batched_loss_equals_the_decision_by_decision_loss() {
        let h = bubblesort::hierarchy();
        let (_, vb) = Params::seeded(5);
        let model =
            HvilModel::new(HvilConfig::default(), h, bubblesort::OBSERVATION_DIM, vb).unwrap();
        let mut traces: Vec<Trace> = bubblesort::generate(4, 8)
            .into_iter()
            .map(|t| t.without_annotation())
            .collect();
        // One annotated trace, so both kinds of decision are compared.
        traces[1] = bubblesort::generate(2, 9).pop().unwrap();
        let refs: Vec<&Trace> = traces.iter().collect();
        let packed = Packed::new(&refs, 5);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let cpu = model.to_cpu().unwrap();
        let ann: Vec<_> = traces
            .iter()
            .map(|t| {
                t.annotation()
                    .map(|_| crate::policy::replay_annotation(&model.hierarchy, t).unwrap())
            })
            .collect();
        let ctx_t = model.packed_context(&packed).unwrap();
        let ctx = ctx_t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let d = sample_batch(&model, &cpu, &refs, &packed, &ctx, &mut rng, &ann).unwrap();
        assert!(d.decisions.iter().any(|x| x.2 == DecisionKind::Annotated));
        let batched = batch_loss(
            &model,
            &packed,
            &model.packed_context(&packed).unwrap(),
            &d,
            None,
            None,
        )
        .unwrap()
        .loss
        .to_scalar::<f32>()
        .unwrap();
        let (seq, _) = sequential_loss(&model, &packed, &d).unwrap();
        let seq = seq.to_scalar::<f32>().unwrap();
        assert!(
            ((batched - seq) / seq.abs().max(1.0)).abs() < 1e-5,
            "batched {batched} vs sequential {seq}"
        );
    }

    #[test]
    fn the_loss_gradient_matches_finite_differences_on_a_tiny_hierarchy() {
        let (schema, h, traces) = tiny();
        let (params, vb) = Params::seeded(11);
        let model = HvilModel::new(
            HvilConfig {
                php_hidden: 6,
                lstm_hidden: 4,
                score_baseline: false,
            },
            h,
            schema.observation_dim(),
            vb,
        )
        .unwrap();
        let (packed, d) = sampled(&model, &traces, 2);
        // Hold the score-function weights fixed at their sampled values, as the estimator does.
        let (_, kls) = sequential_loss(&model, &packed, &d).unwrap();
        let w = score_weights(&d, &kls);
        let loss_at = || {
            f64::from(
                batch_loss(
                    &model,
                    &packed,
                    &model.packed_context(&packed).unwrap(),
                    &d,
                    Some(&w),
                    None,
                )
                .unwrap()
                .loss
                .to_scalar::<f32>()
                .unwrap(),
            )
        };
        let loss = batch_loss(
            &model,
            &packed,
            &model.packed_context(&packed).unwrap(),
            &d,
            Some(&w),
            None,
        )
        .unwrap()
        .loss;
        let grads = loss.backward().unwrap();
        let mut checked = 0;
        for (name, var) in params.vars() {
            let g = grads
                .get(var.as_tensor())
                .map(|g| g.flatten_all().unwrap().to_vec1::<f32>().unwrap());
            let base = var
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            for j in [0, base.len() / 2, base.len() - 1] {
                let eps = 1e-2f32;
                let set = |v: f32| {
                    let mut x = base.clone();
                    x[j] = v;
                    var.set(&Tensor::from_vec(x, var.shape(), &Device::Cpu).unwrap())
                        .unwrap();
                };
                set(base[j] + eps);
                let up = loss_at();
                set(base[j] - eps);
                let down = loss_at();
                set(base[j]);
                let fd = (up - down) / (2.0 * f64::from(eps));
                let an = g.as_ref().map_or(0.0, |g| f64::from(g[j]));
                assert!(
                    (fd - an).abs() <= 2e-2 * fd.abs().max(an.abs()).max(0.1),
                    "{name}[{j}]: finite difference {fd}, backprop {an}"
                );
                checked += 1;
            }
        }
        assert!(checked > 20);
    }

    #[test]
    fn sampled_stacks_respect_the_posterior_masks_and_reproduce_the_actions() {
        let (schema, h, traces) = tiny();
        let (_, vb) = Params::seeded(1);
        let model = HvilModel::new(HvilConfig::default(), h, schema.observation_dim(), vb).unwrap();
        let (_, d) = sampled(&model, &traces, 4);
        assert!(d.decisions.iter().all(|(_, _, _, r)| r.mask_q[r.choice]));
        // Each step ends in its action: as many action decisions as actions in the traces.
        let acts = d
            .decisions
            .iter()
            .filter(|(_, _, _, r)| {
                r.choice > 0
                    && matches!(
                        model.hierarchy.procedure(r.proc).callees[r.choice - 1],
                        crate::domain::Callee::Action(_)
                    )
            })
            .count();
        assert_eq!(
            acts,
            traces.iter().map(|t| t.actions().len()).sum::<usize>()
        );
    }

    #[test]
    fn future_kl_sums_the_kl_of_every_later_step_of_its_trace() {
        let (schema, h, traces) = tiny();
        let (_, vb) = Params::seeded(3);
        let model = HvilModel::new(HvilConfig::default(), h, schema.observation_dim(), vb).unwrap();
        let (packed, d) = sampled(&model, &traces, 6);
        let (_, kls) = sequential_loss(&model, &packed, &d).unwrap();
        let out = batch_loss(
            &model,
            &packed,
            &model.packed_context(&packed).unwrap(),
            &d,
            None,
            None,
        )
        .unwrap();
        for (i, seq) in packed.seqs.iter().enumerate() {
            for t in 0..seq.len {
                let expected: f32 = d
                    .decisions
                    .iter()
                    .zip(&kls)
                    .filter(|((tr, row, _, _), _)| *tr == i && *row > seq.start + t)
                    .map(|(_, k)| k)
                    .sum();
                let got = out.future_kl[i][t];
                assert!(
                    (got - expected).abs() < 1e-4,
                    "trace {i} step {t}: {got} vs {expected}"
                );
            }
        }
        // A baseline shifts the loss (through the score-function weights) but not the KL report.
        let base: Vec<Option<Vec<f32>>> = out.future_kl.iter().map(|f| Some(f.clone())).collect();
        let with = batch_loss(
            &model,
            &packed,
            &model.packed_context(&packed).unwrap(),
            &d,
            None,
            Some(&base),
        )
        .unwrap();
        assert_eq!(with.kl_sum, out.kl_sum);
    }
}
