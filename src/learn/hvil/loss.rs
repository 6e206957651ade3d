//! HVIL's losses on sampled call stacks: the batched surrogate of eq. 6 (analytic one-step KLs
//! and the score-function term), its decision-by-decision reference, the score-function
//! baselines, and the supervised loss of a teacher's labels.

use candle_core::{Device, Result, Tensor, D};

use super::model::{HvilModel, Packed};
use super::sampling::{BatchDecisions, DecisionKind, Recorded};
use super::values::value_terms;
use crate::policy::executor::{self, Choice, Frame};

/// Masked logits get this value: large enough to vanish, finite so `0 · log 0` stays 0.
pub const MASKED: f32 = -1e9;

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
    /// Per packed trace: `log p(x, z) − log q(z | x)` of its sampled call stack (annotated
    /// decisions add their `log p(z)` only), the log importance weight of
    /// [`log_mean_exp`]'s estimate of `log p(x)`.
    pub log_weights: Vec<f64>,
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
    /// Procedures whose callees take arguments: the posterior's additive argument mask, and
    /// per decision the chosen argument's position in the head's output (0 when the chosen
    /// callee takes none) and whether it has one (1.0 / 0.0).
    arg_mask_q: Vec<f32>,
    arg_index: Vec<u32>,
    has_arg: Vec<f32>,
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

/// The argument terms of one procedure's decisions (`n` each), for a procedure whose callees
/// take arguments: the decision is the pair (callee `c`, argument `v`), so its one-step KL
/// gains `Σ_c q(c) · KL(q(v | c) ‖ p(v | c))` and its log-probabilities `log q(v | c)` and
/// `log p(v | c)` of the chosen pair.
struct ArgTerms {
    kl: Tensor,
    logq_z: Tensor,
    logp_z: Tensor,
}

impl ArgTerms {
    fn of(
        model: &HvilModel,
        k: usize,
        g: &Group,
        xp: &Tensor,
        xq: &Tensor,
        logq: &Tensor,
    ) -> Result<Option<ArgTerms>> {
        let (Some(hp), Some(hq)) = (&model.generator[k].args, &model.posterior[k].args) else {
            return Ok(None);
        };
        let dev = Device::Cpu;
        let n = g.ids.len();
        let w = hp.slices().width();
        let mask = Tensor::from_slice(&g.arg_mask_q, (n, w), &dev)?;
        let ap = hp.log_probs(&hp.forward(xp)?)?;
        let aq = hq.log_probs(&(hq.forward(xq)? + mask)?)?;
        let mut kl: Option<Tensor> = None;
        for (c, o, size) in hp.slices().with_args() {
            let q_c = logq.narrow(1, 1 + c, 1)?.squeeze(1)?.exp()?;
            let term = (q_c * analytic_kl(&aq.narrow(1, o, size)?, &ap.narrow(1, o, size)?)?)?;
            kl = Some(match kl {
                None => term,
                Some(t) => (t + term)?,
            });
        }
        let idx = Tensor::from_slice(&g.arg_index, (n, 1), &dev)?;
        let has = Tensor::from_slice(&g.has_arg, n, &dev)?;
        Ok(Some(ArgTerms {
            kl: kl.expect("a procedure with an argument head has a callee with an argument"),
            logq_z: (aq.gather(&idx, 1)?.squeeze(1)? * &has)?,
            logp_z: (ap.gather(&idx, 1)?.squeeze(1)? * has)?,
        }))
    }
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
    batch_loss_grouped(model, packed, ctx, batch, frozen_weights, baselines, 1)
}

/// [`batch_loss`] over packed traces that come in groups of `group` posterior samples of one
/// demonstration each ([`posterior_samples`](super::HvilConfig::posterior_samples)): the surrogate and `kl_sum` are the
/// means over a group's samples, and each sample's score-function weights are less the mean
/// future KL of its siblings (a leave-one-out baseline, in place of `baselines`).
pub fn batch_loss_grouped(
    model: &HvilModel,
    packed: &Packed,
    ctx: &Tensor,
    batch: &BatchDecisions,
    frozen_weights: Option<&[f32]>,
    baselines: Option<&[Option<Vec<f32>>]>,
    group: usize,
) -> Result<BatchLoss> {
    let baselines = if group > 1 { None } else { baselines };
    let dev = Device::Cpu;
    let h = &model.hierarchy;
    let n_rows = packed.rows;
    let obs = Tensor::from_slice(&packed.observations, (n_rows, model.observation_dim), &dev)?;
    let shared = model.shared_embedding(&obs)?;

    let mut groups: Vec<Group> = (0..h.procedures().len())
        .map(|_| Group {
            ids: Vec::new(),
            rows: Vec::new(),
            features: Vec::new(),
            mask_p: Vec::new(),
            mask_q: Vec::new(),
            choices: Vec::new(),
            arg_mask_q: Vec::new(),
            arg_index: Vec::new(),
            has_arg: Vec::new(),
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
        if let Some(head) = &model.generator[r.proc].args {
            g.arg_mask_q.extend(mask_add(&r.arg_mask_q));
            let at = r.choice.checked_sub(1).and_then(|c| head.slices().get(c));
            match (at, r.arg) {
                (Some((o, _)), Some(v)) => {
                    g.arg_index.push(o as u32 + v);
                    g.has_arg.push(1.0);
                }
                _ => {
                    g.arg_index.push(0);
                    g.has_arg.push(0.0);
                }
            }
        }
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
        let xp = Tensor::cat(
            &[
                &feats,
                &model.generator_obs(k, &obs, &rows, shared.as_ref())?,
            ],
            1,
        )?;
        let xq = Tensor::cat(&[&feats, &ctx.index_select(&rows, 0)?], 1)?;
        let lp = (model.generator[k].forward(&xp)? + Tensor::from_slice(&g.mask_p, (n, c), &dev)?)?;
        let lq = (model.posterior[k].forward(&xq)? + Tensor::from_slice(&g.mask_q, (n, c), &dev)?)?;
        let logp = candle_nn::ops::log_softmax(&lp, D::Minus1)?;
        let logq = candle_nn::ops::log_softmax(&lq, D::Minus1)?;
        let kl = analytic_kl(&logq, &logp)?;
        let idx = Tensor::from_slice(&g.choices, (n, 1), &dev)?;
        let logq_z = logq.gather(&idx, 1)?.squeeze(1)?;
        let logp_z = logp.gather(&idx, 1)?.squeeze(1)?;
        let (kl, logq_z, logp_z) = match ArgTerms::of(model, k, g, &xp, &xq, &logq)? {
            None => (kl, logq_z, logp_z),
            Some(a) => ((kl + a.kl)?, (logq_z + a.logq_z)?, (logp_z + a.logp_z)?),
        };
        let (kl, logp_z) = match value_terms(model, k, &g.rows, &g.choices, packed, &xp, &logq)? {
            None => (kl, logp_z),
            Some(v) => ((kl + v.kl)?, (logp_z + v.logp_z)?),
        };
        logq_zs.push(logq_z);
        logp_zs.push(logp_z);
        kls.push(kl);
        order.extend_from_slice(&g.ids);
    }
    let kl = Tensor::cat(&kls, 0)?;
    let logq_z = Tensor::cat(&logq_zs, 0)?;
    let logp_z = Tensor::cat(&logp_zs, 0)?;
    let kl_vals = kl.to_vec1::<f32>()?;
    let logp_vals = logp_z.to_vec1::<f32>()?;

    let logq_vals = logq_z.to_vec1::<f32>()?;

    // Coefficients per decision (in grouped order): which terms it contributes to.
    let total = batch.decisions.len();
    let mut pos = vec![0usize; total];
    for (j, &id) in order.iter().enumerate() {
        pos[id] = j;
    }
    let running = |trace: usize, t: usize| {
        baselines
            .and_then(|b| b[trace].as_ref())
            .map_or(0.0, |m| m[t])
    };
    let mut w = walk(batch, packed, &pos, &kl_vals, &logp_vals, &running);
    if group > 1 {
        // Each trace's siblings are the other samples of the same demonstration: the mean of
        // their future KLs does not depend on this sample, so the gradient stays unbiased.
        let loo = sibling_baselines(&w.future_kl, group);
        w = walk(batch, packed, &pos, &kl_vals, &logp_vals, &|trace, t| {
            loo[trace][t]
        });
    }
    let Walk {
        a_kl,
        c_sup,
        mut w_sf,
        kl_sum,
        future_kl,
    } = w;
    let mut log_weights = vec![0.0f64; packed.seqs.len()];
    for (id, (trace, _, kind, _)) in batch.decisions.iter().enumerate() {
        let j = pos[id];
        log_weights[*trace] += f64::from(logp_vals[j]);
        if *kind == DecisionKind::Sampled {
            log_weights[*trace] -= f64::from(logq_vals[j]);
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
    let per_sample = 1.0 / group as f64;
    Ok(BatchLoss {
        loss: if group > 1 {
            (loss * per_sample)?
        } else {
            loss
        },
        kl_sum: kl_sum * per_sample,
        future_kl,
        log_weights,
    })
}

/// The per-decision coefficients of the surrogate, from the decisions' KLs.
struct Walk {
    a_kl: Vec<f32>,
    c_sup: Vec<f32>,
    w_sf: Vec<f32>,
    kl_sum: f64,
    future_kl: Vec<Vec<f32>>,
}

/// Walks the decisions backwards: which terms each contributes to, and the score-function
/// weights `Σ` of the KLs of the *later* decisions of the same trace, less `baseline(trace, t)`
/// of the decision's time step `t`. `pos` maps a decision to its grouped position.
fn walk(
    batch: &BatchDecisions,
    packed: &Packed,
    pos: &[usize],
    kl_vals: &[f32],
    logp_vals: &[f32],
    baseline: &dyn Fn(usize, usize) -> f32,
) -> Walk {
    let total = batch.decisions.len();
    let mut a_kl = vec![0.0f32; total];
    let mut c_sup = vec![0.0f32; total];
    let mut w_sf = vec![0.0f32; total];
    let mut kl_sum = 0.0f64;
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
                w_sf[j] = future - baseline(*trace, t);
                future += kl_vals[j];
                kl_sum += f64::from(kl_vals[j]);
            }
            DecisionKind::Annotated => {
                c_sup[j] = 1.0;
                kl_sum -= f64::from(logp_vals[j]);
            }
        }
    }
    Walk {
        a_kl,
        c_sup,
        w_sf,
        kl_sum,
        future_kl,
    }
}

/// Leave-one-out baselines of packed traces that come in groups of `group` samples of one
/// demonstration each (`future_kl[g·group + k]`, sample `k` of group `g`): per sample and time
/// step, the mean future KL of the group's other samples.
pub fn sibling_baselines(future_kl: &[Vec<f32>], group: usize) -> Vec<Vec<f32>> {
    let mut out = Vec::with_capacity(future_kl.len());
    for g in future_kl.chunks(group) {
        let len = g[0].len();
        let sum: Vec<f32> = (0..len).map(|t| g.iter().map(|s| s[t]).sum()).collect();
        let others = (g.len().max(2) - 1) as f32;
        for s in g {
            out.push(sum.iter().zip(s).map(|(a, b)| (a - b) / others).collect());
        }
    }
    out
}

/// The importance-sampled estimate of `log p(x)` from `K` samples' log weights
/// `log p(x, z_k) − log q(z_k | x)`: `log (1/K) Σ_k exp(w_k)`, computed stably.
pub fn log_mean_exp(log_weights: &[f64]) -> f64 {
    let max = log_weights
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max);
    if !max.is_finite() {
        return max;
    }
    let sum: f64 = log_weights.iter().map(|w| (w - max).exp()).sum();
    max + (sum / log_weights.len() as f64).ln()
}

/// A teacher's label on a learner's decision: the observation and frame the learner decided
/// in, and the teacher's choice (see [`crate::learn::feedback`]).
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
        let flat = model.generator_encoders.is_empty();
        let mut images = Vec::new();
        for (obs, frame, choice) in &mine {
            executor::push_frame_features(h, frame, &mut x);
            if flat {
                x.extend_from_slice(obs);
            } else {
                images.extend_from_slice(obs);
            }
            mask.push(if frame.tau == 0 { MASKED } else { 0.0 });
            mask.extend(std::iter::repeat_n(0.0, c - 1));
            choices.push(choice.index() as u32);
        }
        let width = x.len() / n;
        let mut xs = Tensor::from_vec(x, (n, width), &dev)?;
        if !flat {
            let od = model.observation_dim;
            let images = Tensor::from_vec(images, (n, od), &dev)?;
            let all = Tensor::arange(0u32, n as u32, &dev)?;
            xs = Tensor::cat(&[xs, model.generator_obs(k, &images, &all, None)?], 1)?;
        }
        let logits = (model.generator[k].forward(&xs)? + Tensor::from_vec(mask, (n, c), &dev)?)?;
        let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
        let idx = Tensor::from_vec(choices, (n, 1), &dev)?;
        let mut nll = logp.gather(&idx, 1)?.sum_all()?.neg()?;
        // The labelled arguments: `−log p(v | c)` of every call that takes one.
        if let Some(head) = &model.generator[k].args {
            let args: Vec<(u32, usize, u32)> = mine
                .iter()
                .enumerate()
                .filter_map(|(j, (_, _, choice))| match *choice {
                    Choice::Call {
                        callee,
                        arg: Some(v),
                    } => Some((j as u32, callee, v)),
                    _ => None,
                })
                .collect();
            if !args.is_empty() {
                nll = (nll + head.nll(&xs, &args)?)?;
            }
        }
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
pub(super) fn score_weights(batch: &BatchDecisions, kl_in_decision_order: &[f32]) -> Vec<f32> {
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
    let ctx = model.packed_context(packed)?;
    let obs = Tensor::from_slice(&packed.observations, (n_rows, model.observation_dim), &dev)?;
    let mut kls = Vec::new();
    let mut terms = Vec::new();
    let mut logqs: Vec<Tensor> = Vec::new();
    for (trace, row, kind, r) in &batch.decisions {
        let c = model.hierarchy.procedure(r.proc).num_choices();
        let f = Tensor::from_slice(&r.features, (1, r.features.len()), &dev)?;
        let one = Tensor::new(&[*row as u32], &dev)?;
        let xp = Tensor::cat(&[&f, &model.generator_obs(r.proc, &obs, &one, None)?], 1)?;
        let xq = Tensor::cat(&[&f, &ctx.narrow(0, *row, 1)?], 1)?;
        let mp: Vec<f32> = mask_add(&generator_allowed(model, r)).collect();
        let mq: Vec<f32> = mask_add(&r.mask_q).collect();
        let lp = (model.generator[r.proc].forward(&xp)? + Tensor::from_vec(mp, (1, c), &dev)?)?;
        let lq = (model.posterior[r.proc].forward(&xq)? + Tensor::from_vec(mq, (1, c), &dev)?)?;
        let logp = candle_nn::ops::log_softmax(&lp, D::Minus1)?;
        let logq = candle_nn::ops::log_softmax(&lq, D::Minus1)?;
        let mut logq_z = logq.narrow(1, r.choice, 1)?.sum_all()?;
        let mut logp_z = logp.narrow(1, r.choice, 1)?.sum_all()?;
        let mut kl = analytic_kl(&logq, &logp)?.sum_all()?;
        let heads = (&model.generator[r.proc].args, &model.posterior[r.proc].args);
        if let (Some(hp), Some(hq)) = heads {
            let w = hp.slices().width();
            let mask: Vec<f32> = mask_add(&r.arg_mask_q).collect();
            let ap = hp.log_probs(&hp.forward(&xp)?)?;
            let aq = hq.log_probs(&(hq.forward(&xq)? + Tensor::from_vec(mask, (1, w), &dev)?)?)?;
            for (c, o, size) in hp.slices().with_args() {
                let q_c = logq.narrow(1, 1 + c, 1)?.sum_all()?.exp()?;
                let kl_c = analytic_kl(&aq.narrow(1, o, size)?, &ap.narrow(1, o, size)?)?;
                kl = (kl + (q_c * kl_c.sum_all()?)?)?;
                if r.choice == 1 + c {
                    let v = o + r.arg.expect("a callee with an argument was given one") as usize;
                    logq_z = (logq_z + aq.narrow(1, v, 1)?.sum_all()?)?;
                    logp_z = (logp_z + ap.narrow(1, v, 1)?.sum_all()?)?;
                }
            }
        }
        let one = [*row as u32];
        if let Some(v) = value_terms(model, r.proc, &one, &[r.choice as u32], packed, &xp, &logq)? {
            kl = (kl + v.kl.sum_all()?)?;
            logp_z = (logp_z + v.logp_z.sum_all()?)?;
        }
        match kind {
            DecisionKind::Sampled => {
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
