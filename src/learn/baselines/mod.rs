//! Flat behaviour-cloning baselines: the paper's end-to-end RNN ([`bc_lstm`], `bc-lstm`) and a
//! reactive MLP ([`bc_mlp`], `bc-mlp`). Both predict a softmax over the actions and termination
//! (index `A`) and train on a summed cross-entropy over whole traces; this module holds what
//! they share.

pub mod bc_lstm;
pub mod bc_mlp;

use anyhow::{ensure, Context};
use candle_core::{Device, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::algorithm::{parse_model, Learner, LearnerInput, LossOut, ModelInput};
use super::kernels;
use super::params::Params;
use crate::domain::{ActionId, Schema, Trace};

pub use bc_lstm::{BcLstm, BcLstmConfig, CpuBcLstm};
pub use bc_mlp::{BcMlp, BcMlpConfig, CpuBcMlp};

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

/// A flat model: a summed cross-entropy over whole traces.
pub(super) trait BcModel: Sync + Sized {
    /// Its sizes, `config.model` of a job and the `model` of a policy's configuration.
    type Config: serde::Serialize + serde::de::DeserializeOwned + Default;
    /// The model for `schema`'s task, observations and actions, its weights from `vb`.
    fn build(cfg: Self::Config, schema: &Schema, vb: VarBuilder) -> Result<Self>;
    fn loss(&self, traces: &[&Trace]) -> Result<Tensor>;
    fn config(&self) -> &Self::Config;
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
