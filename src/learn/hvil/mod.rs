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
//! - Arguments: where callees take a categorical argument, each PHP has an argument head (a
//!   slice per such callee, so the argument is conditioned on the callee) and a decision `z` is
//!   the pair (callee, argument): its KL gains `Σ_c q(c) KL(q(v | c) ‖ p(v | c))`, its `log q(z)`
//!   and `log p(z)` the argument's. A procedure's argument is latent (sampled by `q`), an
//!   action's observed (`q` is held to it), an annotation's supervised.
//!
//! Batching: sampling runs in plain Rust on copies of the posterior's weights; once a batch's
//! call stacks are known, every decision's inputs are known, so each procedure's `p` and `q`
//! logits for all its decisions are one matmul each, and the loss a handful of tensor ops.
//!
//! The seams: `model` (the networks), `sampling` (call stacks from the posterior), `loss` (the
//! surrogate and the labels' loss), `serve` (the served model); this module is the
//! [`HvilAlgorithm`] the registry lists, and its learner.

mod loss;
mod model;
mod sampling;
mod serve;
#[cfg(test)]
mod tests;
#[cfg(test)]
mod tests_samples;
mod values;

use std::collections::HashMap;
use std::sync::Mutex;

use anyhow::Context;
use candle_core::{Device, Tensor};

pub use loss::*;
pub use model::*;
pub use sampling::*;

use super::algorithm::{
    arg_footprint, at_least_one, at_most, check_labelled, parse_model, AlgorithmModule, Footprint,
    Learner, LearnerInput, LossOut, ModelInput, ServedModel, MAX_WIDTH,
};
use super::params::Params;
use crate::domain::{FieldError, Hierarchy, Schema, Trace};
use crate::policy::executor::{Choice, Frame};

/// The most call stacks [`HvilConfig::posterior_samples`] draws per trace.
pub const MAX_POSTERIOR_SAMPLES: usize = 16;

/// The HVIL algorithm (`"hvil"`): needs a hierarchy, learns from labels.
pub struct HvilAlgorithm;

impl AlgorithmModule for HvilAlgorithm {
    fn name(&self) -> &'static str {
        "hvil"
    }
    fn needs_hierarchy(&self) -> bool {
        true
    }
    fn learns_labels(&self) -> bool {
        true
    }
    /// Policies stored before `php_linear` existed (session 8) have no linear path.
    fn upgrade_stored_model(&self, model: &mut serde_json::Value) {
        if let Some(m) = model.as_object_mut() {
            m.entry("php_linear").or_insert(false.into());
        }
    }
    fn check_model(&self, model: Option<&serde_json::Value>) -> Result<(), FieldError> {
        let c: HvilConfig = parse_model(model)?;
        at_least_one(&[
            ("php_hidden", c.php_hidden),
            ("lstm_hidden", c.lstm_hidden),
            ("posterior_samples", c.posterior_samples),
        ])?;
        at_most(&[
            ("php_hidden", c.php_hidden, MAX_WIDTH),
            ("lstm_hidden", c.lstm_hidden, MAX_WIDTH),
            (
                "posterior_samples",
                c.posterior_samples,
                MAX_POSTERIOR_SAMPLES,
            ),
        ])?;
        c.conv.check().map_err(|e| e.under("/conv"))?;
        match &c.option_encoder {
            Some(e) => e.check(None).map_err(|e| e.under("/option_encoder")),
            None => Ok(()),
        }
    }
    fn footprint(
        &self,
        model: Option<&serde_json::Value>,
        schema: &crate::domain::Schema,
        hierarchy: Option<&crate::domain::Hierarchy>,
    ) -> Result<Footprint, FieldError> {
        Ok(footprint(&parse_model(model)?, schema, hierarchy))
    }
    fn reports_kl(&self) -> bool {
        true
    }
    fn learner<'a>(&self, input: LearnerInput<'a>) -> anyhow::Result<Box<dyn Learner + 'a>> {
        let LearnerInput {
            schema,
            hierarchy,
            traces,
            labelled,
            model,
            params,
            vb,
        } = input;
        let h = hierarchy.context("HVIL needs a hierarchy")?.clone();
        let annotations = traces
            .iter()
            .enumerate()
            .map(|(i, t)| {
                t.annotation()
                    .map(|_| crate::policy::replay_annotation(&h, t))
                    .transpose()
                    .map_err(|e| anyhow::anyhow!("trace {i}: {e}"))
            })
            .collect::<anyhow::Result<_>>()?;
        let cfg: HvilConfig = parse_model(model).context("config.model")?;
        let model = HvilModel::for_schema(cfg, h, schema, vb)?;
        let baselines = Mutex::new(ScoreBaselines::new(traces.len()));
        // Labels recorded under another hierarchy would index past this model's networks.
        if let Err(i) = check_labelled(&model.hierarchy, schema, labelled) {
            anyhow::bail!("labelled rollout {i} does not fit the job's hierarchy and schema");
        }
        let labelled: Vec<Vec<LabelledDecision>> =
            labelled.iter().map(|l| l.examples().collect()).collect();
        let generator_only = generator_only(&model.cfg, &model.hierarchy);
        let teacher = traces
            .iter()
            .zip(&annotations)
            .map(|(t, a): (&&Trace, &Option<Vec<Vec<Choice>>>)| match a {
                Some(choices) if generator_only => {
                    annotated_frames(&model.hierarchy, t, choices).map(Some)
                }
                _ => Ok(None),
            })
            .collect::<anyhow::Result<_>>()?;
        Ok(Box::new(HvilLearner {
            model,
            params,
            traces,
            labelled,
            annotations,
            teacher,
            baselines,
        }))
    }
    fn load(&self, input: ModelInput<'_>) -> anyhow::Result<Box<dyn ServedModel>> {
        Ok(Box::new(serve::ServedHvil::load(input)?))
    }
}

struct HvilLearner<'a> {
    model: HvilModel,
    params: Params,
    traces: Vec<&'a Trace>,
    /// Training items past the traces: the teacher's labels on one learner rollout each.
    labelled: Vec<Vec<LabelledDecision<'a>>>,
    /// The teacher's decisions of annotated traces.
    annotations: Vec<Option<Vec<Vec<Choice>>>>,
    /// Annotated traces that train the generator alone ([`generator_only`]): per decision its
    /// time step, frame and choice, learnt like a teacher's labels.
    teacher: Vec<Option<Vec<(usize, Frame, Choice)>>>,
    baselines: Mutex<ScoreBaselines>,
}

impl Learner for HvilLearner<'_> {
    fn params(&self) -> &Params {
        &self.params
    }
    fn loss(&self, batch: &[usize], rng: &mut rand::rngs::StdRng) -> anyhow::Result<LossOut> {
        let n = self.traces.len();
        let (batch, rollouts): (Vec<usize>, Vec<usize>) = batch.iter().partition(|&&i| i < n);
        let (taught, batch): (Vec<usize>, Vec<usize>) =
            batch.iter().partition(|&&i| self.teacher[i].is_some());
        let labels: Vec<LabelledDecision> = rollouts
            .iter()
            .flat_map(|&i| self.labelled[i - n].iter().copied())
            .chain(taught.iter().flat_map(|&i| {
                let trace = self.traces[i];
                self.teacher[i]
                    .iter()
                    .flatten()
                    .map(move |(t, f, c)| (trace.observation(*t), f, *c))
            }))
            .collect();
        let labelled = (!labels.is_empty())
            .then(|| labelled_loss(&self.model, &labels))
            .transpose()?;
        let labelled_report = labelled
            .as_ref()
            .map(|l| l.to_scalar::<f32>().map(f64::from))
            .transpose()?
            .unwrap_or(0.0);
        if batch.is_empty() {
            let loss = match labelled {
                Some(l) => l,
                None => Tensor::new(0f32, &candle_core::Device::Cpu)?,
            };
            return Ok(LossOut {
                loss,
                report: labelled_report,
                updates: Vec::new(),
            });
        }
        let k = self.model.cfg.posterior_samples.max(1);
        let l = self.sampled_loss(&batch, k, rng)?;
        let updates = if self.model.cfg.score_baseline && k == 1 {
            batch.iter().copied().zip(l.future_kl).collect()
        } else {
            Vec::new()
        };
        let loss = match labelled {
            Some(lab) => (l.loss + lab)?,
            None => l.loss,
        };
        Ok(LossOut {
            loss,
            report: l.kl_sum + labelled_report,
            updates,
        })
    }
    fn model_config(&self) -> serde_json::Value {
        serde_json::to_value(&self.model.cfg).expect("config serialises")
    }
    fn objective_samples(&self) -> usize {
        4
    }
    /// The importance-sampled estimate `log (1/K) Σ_k p(x, z_k) / q(z_k | x)` with `K =
    /// samples` call stacks drawn from the posterior per trace (one trace at a time).
    fn log_likelihood(
        &self,
        items: &[usize],
        samples: usize,
        rng: &mut rand::rngs::StdRng,
    ) -> anyhow::Result<Vec<f64>> {
        let k = samples.max(1);
        let n = self.traces.len();
        let mut out = Vec::with_capacity(items.len());
        for &i in items {
            anyhow::ensure!(i < n, "only demonstrations have a likelihood");
            let l = self.sampled_loss(&[i], k, rng)?;
            out.push(log_mean_exp(&l.log_weights));
        }
        Ok(out)
    }
    fn apply(&self, updates: Vec<(usize, Vec<f32>)>) {
        let mut b = self.baselines.lock().expect("baselines");
        for (i, f) in updates {
            b.update(i, &f);
        }
    }
    fn state(&self) -> anyhow::Result<HashMap<String, Tensor>> {
        let b = self.baselines.lock().expect("baselines");
        let mut out = HashMap::new();
        for (i, m) in b.means.iter().enumerate() {
            if let Some(m) = m {
                out.insert(
                    format!("baseline.{i}"),
                    Tensor::new(m.as_slice(), &candle_core::Device::Cpu)?,
                );
            }
        }
        Ok(out)
    }
    fn load_state(&self, tensors: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        let mut b = self.baselines.lock().expect("baselines");
        for (i, m) in b.means.iter_mut().enumerate() {
            *m = tensors
                .get(&format!("baseline.{i}"))
                .map(|t| t.to_vec1())
                .transpose()?;
        }
        Ok(())
    }
}

impl HvilLearner<'_> {
    /// The surrogate loss of the demonstrations `batch` (indices below the traces' count),
    /// with `k` call stacks sampled from the posterior per trace, side by side.
    fn sampled_loss(
        &self,
        batch: &[usize],
        k: usize,
        rng: &mut rand::rngs::StdRng,
    ) -> anyhow::Result<BatchLoss> {
        let cpu = self.model.to_cpu()?;
        let traces: Vec<&Trace> = batch.iter().map(|&i| self.traces[i]).collect();
        let packed = Packed::new(&traces, &self.model.hierarchy);
        let ann: Vec<_> = batch
            .iter()
            .flat_map(|&i| std::iter::repeat_n(self.annotations[i].clone(), k))
            .collect();
        // The posterior runs on annotated batches too: it is what recovers an h-BC policy's
        // structure on held-out traces (a zero context there was tried and left it untrained).
        let ctx = self.model.packed_context(&packed)?;
        // K samples of each trace, side by side, reading the one context of their trace.
        let (traces, packed, ctx) = if k > 1 {
            let dup: Vec<&Trace> = traces
                .iter()
                .flat_map(|&t| std::iter::repeat_n(t, k))
                .collect();
            let rows = packed.repeated_rows(k);
            let rows = Tensor::from_vec(rows, packed.rows * k, &Device::Cpu)?;
            let ctx = ctx.index_select(&rows, 0)?;
            (dup.clone(), Packed::new(&dup, &self.model.hierarchy), ctx)
        } else {
            (traces, packed, ctx)
        };
        let ctx_values = ctx.flatten_all()?.to_vec1::<f32>()?;
        let decisions = sample_batch(&self.model, &cpu, &traces, &packed, &ctx_values, rng, &ann)?;
        let baselines: Option<Vec<Option<Vec<f32>>>> = self.model.cfg.score_baseline.then(|| {
            let b = self.baselines.lock().expect("baselines");
            batch.iter().map(|&i| b.means[i].clone()).collect()
        });
        Ok(batch_loss_grouped(
            &self.model,
            &packed,
            &ctx,
            &decisions,
            None,
            baselines.as_deref(),
            k,
        )?)
    }
}

/// Whether annotated traces train the generator alone ([`HvilConfig::train_posterior`]): asked
/// for, or a flat hierarchy (its root calls actions only, so its call stacks are known); not
/// with continuous actions, whose value terms only the full loss computes.
fn generator_only(c: &HvilConfig, h: &Hierarchy) -> bool {
    let flat = h
        .procedure(h.root())
        .callees
        .iter()
        .all(|c| matches!(c, crate::domain::Callee::Action(_)));
    (flat || !c.train_posterior) && max_action_value(h) == 0
}

/// What an HVIL model of `c` holds while it trains on `schema` (the memory estimate of
/// a job, [`crate::learn::TrainConfig::check_memory`]).
fn footprint(c: &HvilConfig, schema: &Schema, hierarchy: Option<&Hierarchy>) -> Footprint {
    let (ph, lh) = (c.php_hidden as u64, c.lstm_hidden as u64);
    let Some(h) = hierarchy else {
        return Footprint {
            params: 0,
            per_step: 0,
            widest: "php_hidden",
        };
    };
    // The generator's encoder (one shared, or one per procedure) and the posterior's.
    let generators = if c.shared_encoder {
        1
    } else {
        h.procedures().len() as u64
    };
    let (mut enc_params, mut enc_acts, od) =
        Footprint::observations(&c.conv, schema, generators + 1);
    // The option encoder in place of the shared one's share below the root (an estimate).
    if let (Some(e), Some(shape)) = (&c.option_encoder, schema.observation_shape()) {
        let (p, a, _) = e.footprint(shape);
        enc_params += p;
        enc_acts += a;
    }
    let mut php_params = 0;
    let mut php_acts = 0;
    for (k, p) in h.procedures().iter().enumerate() {
        let f = crate::policy::executor::frame_feature_dim(h, k) as u64;
        let choices = p.num_choices() as u64;
        // The generator reads the observation, the posterior the LSTM context.
        php_params += Footprint::dense(f + od, ph)
            + Footprint::dense(f + 2 * lh, ph)
            + 2 * Footprint::dense(ph, choices);
        if c.php_linear {
            php_params += (f + od + f + 2 * lh) * choices;
        }
        // Per decision: inputs, hidden before and after the ReLU, logits, in p and q.
        php_acts += 2 * (f + od + 2 * lh + 2 * ph + 2 * choices);
        // The argument heads of p and q, when callees take arguments.
        let sizes = callee_arg_sizes(h, k);
        let (gp, ga) = arg_footprint(f + od, sizes.iter().copied());
        let (qp, qa) = arg_footprint(f + 2 * lh, sizes);
        php_params += gp + qp;
        php_acts += ga + qa;
        // The generator's value head, when callees are continuous actions.
        let width = callee_values(h, k)
            .iter()
            .flatten()
            .map(|c| c.dim as u64)
            .sum();
        let (vp, va) = crate::learn::continuous::value_footprint(f + od + ph, width, c.value_std);
        php_params += vp;
        php_acts += va;
    }
    let lin = lstm_input_dim(h.num_actions(), action_extra(h), od as usize) as u64;
    let lstm_params = 2 * Footprint::lstm(lin, lh);
    Footprint {
        params: php_params + lstm_params + enc_params,
        // Both directions: input, four gates, cell and hidden state; and every procedure's
        // decision at a step (a step's stack is at most that deep).
        per_step: 2 * (lin + 6 * lh) + php_acts + enc_acts,
        widest: if php_params >= lstm_params {
            "php_hidden"
        } else {
            "lstm_hidden"
        },
    }
}
