//! Flat behaviour-cloning baselines: the paper's end-to-end RNN ([`bc_lstm`], `bc-lstm`) and a
//! reactive MLP ([`bc_mlp`], `bc-mlp`). Both predict a softmax over the actions and termination
//! (index `A`) and, when actions take arguments, each such action's argument from its own
//! slice of an argument head (conditioned on the action); they train on a summed
//! cross-entropy over whole traces (`−log p(a_t) − log p(v_t | a_t)`). This module holds what
//! they share.

pub mod bc_lstm;
pub mod bc_mlp;

use anyhow::{ensure, Context};
use candle_core::{Device, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::algorithm::{
    arg_footprint, parse_model, AlgorithmModule, ArgHead, CpuArgHead, Footprint, Learner,
    LearnerInput, LossOut, ModelInput, ServedModel,
};
use super::api::MAX_ROLLOUT_STEPS;
use super::continuous::{value_footprint, CpuValueHead, ValueHead, ValueStd};
use super::kernels;
use super::params::Params;
use crate::domain::{ActionId, FieldError, Schema, Trace};

pub use bc_lstm::{BcLstm, BcLstmAlgorithm, BcLstmConfig, CpuBcLstm};
pub use bc_mlp::{BcMlp, BcMlpAlgorithm, BcMlpConfig, CpuBcMlp};

/// Target class of step `t`: its action, or `A` for termination.
pub(super) fn target(trace: &Trace, t: usize, num_actions: usize) -> u32 {
    trace.action(t).unwrap_or(num_actions) as u32
}

/// Sum over steps of `−log p(a_t)` from logits `rows × (A + 1)`.
pub(super) fn cross_entropy_sum(logits: &Tensor, targets: &[u32]) -> Result<Tensor> {
    let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    let idx = Tensor::from_slice(targets, (targets.len(), 1), &Device::Cpu)?;
    logp.gather(&idx, 1)?.sum_all()?.neg()
}

/// Greedy choice among actions and termination: `None` is termination.
pub fn greedy(logits: &[f32], num_actions: usize) -> Option<ActionId> {
    let mask = vec![true; logits.len()];
    let i = kernels::argmax_masked(logits, &mask);
    (i < num_actions).then_some(i)
}

/// The argument head of a flat model: over its last hidden layer (`input` wide), a slice per
/// action that takes an argument. `None` when no action does (no weights are drawn).
pub(super) fn arg_head(input: usize, schema: &Schema, vb: VarBuilder) -> Result<Option<ArgHead>> {
    let sizes: Vec<u32> = (0..schema.num_actions())
        .map(|a| schema.arg_choices(a))
        .collect();
    ArgHead::new(input, &sizes, vb.pp("args"))
}

/// `−Σ log p(v_t | a_t)` over the argument-taking steps of `traces`, packed row after row as
/// the models pack them; `hidden` is the head's input, one row per step.
pub(super) fn arg_nll(head: &ArgHead, hidden: &Tensor, traces: &[&Trace]) -> Result<Tensor> {
    let mut labels = Vec::new();
    let mut row = 0u32;
    for tr in traces {
        for t in 0..tr.len() {
            if let (Some(a), Some(v)) = (tr.action(t), tr.action_arg(t)) {
                labels.push((row, a, v));
            }
            row += 1;
        }
    }
    if labels.is_empty() {
        return Tensor::new(0f32, &Device::Cpu);
    }
    head.nll(hidden, &labels)
}

/// The greedy argument of `action` from the head's input row `hidden` (`None`: termination,
/// or an action without an argument).
pub(super) fn greedy_arg(
    head: Option<&CpuArgHead>,
    hidden: &[f32],
    action: Option<ActionId>,
) -> Option<u32> {
    head?.greedy(hidden, action?)
}

/// The value head of a flat model: over its last hidden layer (`input` wide), a Gaussian per
/// continuous action. `None` when no action is continuous (no weights are drawn).
pub(super) fn value_head(
    input: usize,
    schema: &Schema,
    std: ValueStd,
    vb: VarBuilder,
) -> Result<Option<ValueHead>> {
    let classes: Vec<_> = (0..schema.num_actions())
        .map(|a| schema.continuous(a))
        .collect();
    ValueHead::new(input, &classes, std, vb.pp("values"))
}

/// `−Σ log p(y_t | a_t)` over the continuous steps of `traces`, packed row after row as the
/// models pack them; `hidden` is the head's input, one row per step.
pub(super) fn value_nll(head: &ValueHead, hidden: &Tensor, traces: &[&Trace]) -> Result<Tensor> {
    let targets: Vec<_> = traces
        .iter()
        .flat_map(|tr| (0..tr.len()).map(|t| Some((tr.action(t)?, tr.action_value(t)?))))
        .collect();
    if targets.iter().all(Option::is_none) {
        return Tensor::new(0f32, &Device::Cpu);
    }
    head.nll_rows(hidden, &targets)?.sum_all()
}

/// The value of `action` from the head's input row `hidden`: its mean, or a draw with `noise`
/// (`None`: termination, or an action that is not continuous).
pub(super) fn value_of(
    head: Option<&CpuValueHead>,
    hidden: &[f32],
    action: Option<ActionId>,
    noise: Option<&mut dyn rand::RngCore>,
) -> Option<Vec<f32>> {
    head?.value(hidden, action?, noise)
}

/// The footprint of a flat model's value head over `input`-wide rows.
pub(super) fn value_head_footprint(input: u64, schema: &Schema, std: ValueStd) -> (u64, u64) {
    let width = (0..schema.num_actions())
        .map(|a| schema.value_dim(a) as u64)
        .sum();
    value_footprint(input, width, std)
}

/// The footprint of a flat model's argument head over `input`-wide rows.
pub(super) fn arg_head_footprint(input: u64, schema: &Schema) -> (u64, u64) {
    arg_footprint(
        input,
        (0..schema.num_actions()).map(|a| schema.arg_choices(a)),
    )
}

/// A flat model: a summed cross-entropy over whole traces.
pub(super) trait BcModel: Sync + Sized {
    /// The algorithm's name (`"bc-lstm"`).
    const NAME: &'static str;
    /// Its sizes, `config.model` of a job and the `model` of a policy's configuration.
    type Config: serde::Serialize + serde::de::DeserializeOwned + Default;
    /// Checks the sizes of a parsed configuration (pointers relative to the model object).
    fn check(cfg: &Self::Config) -> std::result::Result<(), FieldError>;
    /// What the model of `cfg` holds while it trains on `schema` (the memory estimate of a
    /// job, [`crate::learn::TrainConfig::check_memory`]).
    fn footprint(cfg: &Self::Config, schema: &Schema) -> Footprint;
    /// The model for `schema`'s task, observations and actions, its weights from `vb`.
    fn build(cfg: Self::Config, schema: &Schema, vb: VarBuilder) -> Result<Self>;
    fn loss(&self, traces: &[&Trace]) -> Result<Tensor>;
    fn config(&self) -> &Self::Config;
    /// The trained model, ready to serve rollouts of `schema`.
    fn serve(self, schema: &Schema) -> anyhow::Result<Box<dyn ServedModel>>;
}

/// Either baseline as an algorithm of the registry: `Flat::<BcLstm>::NEW` is `bc-lstm`. What
/// the two differ in is their [`BcModel`]; the rest (no hierarchy, the model config parsed and
/// checked, the shared learner, loading) is this one impl.
pub struct Flat<M>(std::marker::PhantomData<fn() -> M>);

impl<M> Flat<M> {
    pub const NEW: Flat<M> = Flat(std::marker::PhantomData);
}

impl<M: BcModel + 'static> AlgorithmModule for Flat<M> {
    fn name(&self) -> &'static str {
        M::NAME
    }
    fn needs_hierarchy(&self) -> bool {
        false
    }
    fn check_model(
        &self,
        model: Option<&serde_json::Value>,
    ) -> std::result::Result<(), FieldError> {
        M::check(&parse_model(model)?)
    }
    fn footprint(
        &self,
        model: Option<&serde_json::Value>,
        schema: &Schema,
        _: Option<&crate::domain::Hierarchy>,
    ) -> std::result::Result<Footprint, FieldError> {
        Ok(M::footprint(&parse_model(model)?, schema))
    }
    fn learner<'a>(&self, input: LearnerInput<'a>) -> anyhow::Result<Box<dyn Learner + 'a>> {
        learner::<M>(input)
    }
    fn load(&self, input: ModelInput<'_>) -> anyhow::Result<Box<dyn ServedModel>> {
        let schema = input.schema;
        load::<M>(input)?.serve(schema)
    }
}

/// What a flat model's step checks first: the episode is not over, nor past its step limit.
pub(super) fn check_step(done: bool, steps: usize) -> anyhow::Result<()> {
    ensure!(!done, "the episode is over: the policy has terminated");
    ensure!(
        steps < MAX_ROLLOUT_STEPS,
        "the episode exceeded its limit of {MAX_ROLLOUT_STEPS} steps"
    );
    Ok(())
}

/// Either baseline's learner: no labelled rollouts, the model built from `config.model`.
pub(super) fn learner<'a, M: BcModel + 'a>(
    input: LearnerInput<'a>,
) -> anyhow::Result<Box<dyn Learner + 'a>> {
    refuse_labels(&input)?;
    let cfg: M::Config = parse_model(input.model).context("config.model")?;
    let model = M::build(cfg, input.schema, input.vb)?;
    Ok(Box::new(BcLearner {
        model,
        params: input.params,
        traces: input.traces,
    }))
}

/// Either baseline's trained model, rebuilt from its policy's configuration and weights.
pub(super) fn load<M: BcModel>(input: ModelInput<'_>) -> anyhow::Result<M> {
    let cfg: M::Config = serde_json::from_value(input.model.clone())?;
    Ok(M::build(cfg, input.schema, input.vb)?)
}

/// Refuses labelled rollouts: a label is a decision of a learner's call stack, which a flat
/// model does not have.
pub(super) fn refuse_labels(input: &LearnerInput<'_>) -> anyhow::Result<()> {
    ensure!(
        input.labelled.is_empty(),
        "labelled rollouts train hierarchical (hvil) policies only: a label is a decision of \
         the learner's call stack"
    );
    Ok(())
}

/// Either baseline as the training loop sees it: the loss is deterministic, so the report is
/// the loss itself.
pub(super) struct BcLearner<'a, M> {
    pub(super) model: M,
    pub(super) params: Params,
    pub(super) traces: Vec<&'a Trace>,
}

impl<M: BcModel> Learner for BcLearner<'_, M> {
    fn params(&self) -> &Params {
        &self.params
    }
    fn loss(&self, batch: &[usize], _: &mut rand::rngs::StdRng) -> anyhow::Result<LossOut> {
        let traces: Vec<&Trace> = batch.iter().map(|&i| self.traces[i]).collect();
        let loss = self.model.loss(&traces)?;
        let report = f64::from(loss.to_scalar::<f32>()?);
        Ok(LossOut {
            loss,
            report,
            updates: Vec::new(),
        })
    }
    fn model_config(&self) -> serde_json::Value {
        serde_json::to_value(self.model.config()).expect("config serialises")
    }
}
