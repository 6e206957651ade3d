//! What an algorithm is to the rest of the learning core: one module behind
//! [`AlgorithmModule`], listed once in the registry ([`super::ALGORITHMS`]).
//!
//! An algorithm checks its own model configuration (`config.model`), builds a [`Learner`] for
//! the shared training loop (parameters, a loss per batch, running state for checkpoints), and
//! loads a trained artifact into a [`ServedModel`] that starts, steps and checks rollouts.

use std::collections::HashMap;

use candle_core::{Device, Module, Tensor, D};
use candle_nn::VarBuilder;
use serde::{de::DeserializeOwned, Serialize};

use super::api::{RolloutState, StepResult};
use super::conv::ConvConfig;
use super::feedback::LabelledRollout;
use super::kernels;
use super::lstm::{CpuDense, Dense};
use super::params::Params;
use crate::domain::{FieldError, Hierarchy, HierarchySpec, Schema, Trace};
use crate::policy::executor::{Choice, RecordedDecision};

/// One training method: its name, its model configuration, its learner and its served model.
pub trait AlgorithmModule: Send + Sync + 'static {
    /// The name jobs, policies and the CLI carry (`"hvil"`).
    fn name(&self) -> &'static str;
    /// Whether it trains against a procedure hierarchy (a job must then give one).
    fn needs_hierarchy(&self) -> bool;
    /// Whether it trains on a teacher's labels of learner rollouts (interactive imitation).
    fn learns_labels(&self) -> bool {
        false
    }
    /// A stored policy's model configuration (its `config.model`, every size as it was
    /// trained), brought up to today's fields: a field added since takes the value that
    /// reproduces the stored weights, not today's default. Default: as stored.
    fn upgrade_stored_model(&self, _model: &mut serde_json::Value) {}
    /// Whether it trains on the experience (rewards) of recorded sessions, given with the
    /// labelled rollouts ([`LabelledRollout::rewards`]).
    fn learns_experience(&self) -> bool {
        false
    }
    /// What a job of this algorithm refuses at submit beyond its model: a training setting
    /// or a hierarchy it cannot train with. Pointers are relative to the job request
    /// (`/config/validation_split`, `/hierarchy`).
    fn check_job(
        &self,
        _validation_split: f64,
        _hierarchy: Option<&Hierarchy>,
    ) -> Result<(), FieldError> {
        Ok(())
    }
    /// Checks `config.model` (`None`: every size takes its default). Pointers are relative to
    /// the model object (`/php_hidden`).
    fn check_model(&self, model: Option<&serde_json::Value>) -> Result<(), FieldError>;
    /// The size of the model `config.model` (already checked) builds for this schema and
    /// hierarchy, for the memory check at submit.
    fn footprint(
        &self,
        model: Option<&serde_json::Value>,
        schema: &Schema,
        hierarchy: Option<&Hierarchy>,
    ) -> Result<Footprint, FieldError>;
    /// Whether its progress reports a KL (HVIL's negative ELBO); the others report only a loss.
    fn reports_kl(&self) -> bool {
        false
    }
    /// The model and loss of one training run (one restart), its weights drawn from
    /// `input.params`.
    fn learner<'a>(&self, input: LearnerInput<'a>) -> anyhow::Result<Box<dyn Learner + 'a>>;
    /// A trained artifact's model, ready to serve rollouts.
    fn load(&self, input: ModelInput<'_>) -> anyhow::Result<Box<dyn ServedModel>>;
}

/// What [`AlgorithmModule::learner`] builds from.
pub struct LearnerInput<'a> {
    pub schema: &'a Schema,
    /// Given when the algorithm [needs one](AlgorithmModule::needs_hierarchy).
    pub hierarchy: Option<&'a Hierarchy>,
    /// The training traces.
    pub traces: Vec<&'a Trace>,
    /// The teacher's labels on learner rollouts, trained beside the traces (empty unless the
    /// algorithm [learns them](AlgorithmModule::learns_labels)).
    pub labelled: &'a [LabelledRollout],
    /// `config.model`, already [checked](AlgorithmModule::check_model).
    pub model: Option<&'a serde_json::Value>,
    /// The seeded parameter store the model's weights are drawn from, and its builder.
    pub params: Params,
    pub vb: VarBuilder<'static>,
}

/// What [`AlgorithmModule::load`] builds from: a trained policy's configuration and weights.
pub struct ModelInput<'a> {
    pub schema: &'a Schema,
    pub hierarchy: Option<&'a HierarchySpec>,
    /// The model configuration the learner reported ([`Learner::model_config`]).
    pub model: &'a serde_json::Value,
    /// The trained weights.
    pub vb: VarBuilder<'static>,
}

/// One algorithm's model and loss, as the training loop sees it.
pub trait Learner: Sync {
    fn params(&self) -> &Params;
    /// Summed loss of the training items `batch` (indices: the traces, then the labelled
    /// rollouts), and the reported figure (HVIL: Σ KL, the negative ELBO estimate; BC: Σ
    /// cross-entropy).
    fn loss(&self, batch: &[usize], rng: &mut rand::rngs::StdRng) -> anyhow::Result<LossOut>;
    /// The full model configuration (every size), stored with the policy.
    fn model_config(&self) -> serde_json::Value;
    /// Folds the per-trace statistics of a finished batch into the learner's running state.
    fn apply(&self, _updates: Vec<(usize, Vec<f32>)>) {}
    /// Running state beyond the weights, for checkpoints.
    fn state(&self) -> anyhow::Result<HashMap<String, Tensor>> {
        Ok(HashMap::new())
    }
    fn load_state(&self, _tensors: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        Ok(())
    }
    /// Samples of the loss per trace that the restart objective averages (1: deterministic).
    fn objective_samples(&self) -> usize {
        1
    }
    /// Per training item of `items`, an estimate of its log-likelihood `log p(actions |
    /// observations)` under the model, in nats: by default minus the loss's report (exact
    /// for a model whose loss is the cross-entropy); a latent-variable model estimates it
    /// from `samples` posterior samples. A model selection scores held-out demos with it.
    fn log_likelihood(
        &self,
        items: &[usize],
        _samples: usize,
        rng: &mut rand::rngs::StdRng,
    ) -> anyhow::Result<Vec<f64>> {
        items
            .iter()
            .map(|&i| Ok(-self.loss(&[i], rng)?.report))
            .collect()
    }
}

/// The loss of one batch.
pub struct LossOut {
    pub loss: Tensor,
    pub report: f64,
    /// Per training trace, statistics to fold into the learner's state once the batch is done
    /// (so that every thread of a batch sees the same state).
    pub updates: Vec<(usize, Vec<f32>)>,
}

/// A trained model serving rollouts. The caller has checked the task and observation lengths
/// and values against the policy's schema.
pub trait ServedModel: Send + Sync {
    /// The hierarchy of a hierarchical model.
    fn hierarchy(&self) -> Option<&Hierarchy> {
        None
    }
    /// A fresh rollout state for a task.
    fn start(&self, task: &[f32]) -> RolloutState;
    /// Checks that a state handed back by a client fits this model.
    fn check_state(&self, state: &RolloutState) -> anyhow::Result<()>;
    /// Feeds one observation and returns the greedy action; appends the call-stack decisions
    /// the step took to `record` when given (none for flat models). A continuous action's
    /// value is its Gaussian's (squashed) mean, or, with `noise`, a draw from it.
    fn step(
        &self,
        state: &mut RolloutState,
        observation: &[f32],
        record: Option<&mut Vec<RecordedDecision>>,
        noise: Option<&mut dyn rand::RngCore>,
    ) -> anyhow::Result<StepResult>;
    /// On annotated traces, for hierarchical models: the fraction of steps whose MAP
    /// posterior call stack equals the teacher's (`None`: not measured).
    fn structure_recovery(&self, _traces: &[Trace]) -> anyhow::Result<Option<f64>> {
        Ok(None)
    }
    /// For models with a posterior over call stacks: the trace's most likely call stack as an
    /// annotation, decided greedily by the posterior decision by decision (the stack
    /// [`Self::structure_recovery`] compares with the teacher's). `None`: the model has none.
    fn impute(&self, _trace: &Trace) -> anyhow::Result<Option<crate::domain::Annotation>> {
        Ok(None)
    }
}

/// Parses a model configuration (`None`: the defaults), refusing a field the configuration
/// does not have or a value of the wrong type. Pointers are relative to the model object.
pub fn parse_model<T: Serialize + DeserializeOwned + Default>(
    model: Option<&serde_json::Value>,
) -> Result<T, FieldError> {
    let Some(model) = model else {
        return Ok(T::default());
    };
    let Some(fields) = model.as_object() else {
        return Err(FieldError::new("", "must be an object"));
    };
    let known = serde_json::to_value(T::default()).expect("a model configuration serialises");
    if let Some(k) = fields.keys().find(|k| known.get(k.as_str()).is_none()) {
        let names: Vec<&str> = known
            .as_object()
            .map(|o| o.keys().map(String::as_str).collect())
            .unwrap_or_default();
        return Err(FieldError::new(
            format!("/{}", k.replace('~', "~0").replace('/', "~1")),
            format!("unknown field (expected one of {})", names.join(", ")),
        ));
    }
    serde_path_to_error::deserialize(model)
        .map_err(|e| FieldError::new(crate::domain::pointer_of(e.path()), e.inner().to_string()))
}

/// What a model holds while it trains, for the memory estimate of a job
/// ([`crate::learn::TrainConfig::check_memory`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Footprint {
    /// Parameters (f32 each).
    pub params: u64,
    /// Floats of activations kept per trace step of a batch for the backward pass.
    pub per_step: u64,
    /// The model field the parameters grow with most (`"php_hidden"`), for the error pointer.
    pub widest: &'static str,
}

impl Footprint {
    /// Parameters of a dense layer `i → o`: weights and bias.
    pub fn dense(i: u64, o: u64) -> u64 {
        i * o + o
    }
    /// Parameters of an LSTM layer `i → h`: four gates over input and state.
    pub fn lstm(i: u64, h: u64) -> u64 {
        4 * h * (i + h + 1)
    }
    /// What observations cost before the model proper: `(encoder parameters, encoder
    /// activations per step, observation width downstream)` for `encoders` convolutional
    /// encoders of `conv` when the schema's observations are images, else nothing and the
    /// flat vector's width.
    pub fn observations(conv: &ConvConfig, schema: &Schema, encoders: u64) -> (u64, u64, u64) {
        match schema.observation_shape() {
            Some(shape) => {
                let (params, acts, width) = conv.footprint(shape);
                (encoders * params, encoders * acts, width)
            }
            None => (0, 0, schema.observation_dim() as u64),
        }
    }
}

/// Whether the teacher's labels of a dataset fit a job's hierarchy and schema: feedback given
/// on a policy of another hierarchy names procedures and callees this one does not have, or
/// arguments its callees do not take. HVIL's learner makes this test, and the HTTP API makes
/// it at submit. `Err` holds the index of the first labelled rollout that does not fit.
pub fn check_labelled(
    hierarchy: &Hierarchy,
    schema: &Schema,
    labelled: &[LabelledRollout],
) -> Result<(), usize> {
    let od = schema.observation_dim();
    for (i, l) in labelled.iter().enumerate() {
        for (obs, frame, choice) in l.examples() {
            let fits = frame.proc < hierarchy.procedures().len() && {
                let p = hierarchy.procedure(frame.proc);
                frame.arg.len() == p.arg_dim
                    && frame.last.is_none_or(|c| c < p.callees.len())
                    && choice.index() < p.num_choices()
                    && obs.len() == od
                    && match choice {
                        Choice::Terminate => true,
                        Choice::Call { callee, arg } => {
                            let size = hierarchy.callee_arg_size(p.callees[callee]);
                            arg.map_or(size == 0, |v| v < size)
                        }
                    }
            };
            if !fits {
                return Err(i);
            }
        }
    }
    Ok(())
}

/// The categorical arguments of a softmax's classes (a procedure's callees, a flat model's
/// actions): one linear layer from the network's row to every class's argument logits side by
/// side. Class `c` owns its own slice of the output, so the argument is conditioned on the
/// class chosen. Built only when some class takes an argument, so that a model without
/// arguments draws no weights for it.
#[derive(Debug, Clone)]
pub struct ArgHead {
    dense: Dense,
    slices: ArgSlices,
}

/// Where each class's argument logits sit in an [`ArgHead`]'s output: `(offset, size)`, size 0
/// for a class without an argument.
#[derive(Debug, Clone, PartialEq)]
pub struct ArgSlices(Vec<(usize, usize)>);

impl ArgSlices {
    pub fn new(sizes: &[u32]) -> ArgSlices {
        let mut off = 0;
        ArgSlices(
            sizes
                .iter()
                .map(|&s| {
                    let at = (off, s as usize);
                    off += s as usize;
                    at
                })
                .collect(),
        )
    }
    /// Total width: the sum of the argument sizes.
    pub fn width(&self) -> usize {
        self.0.last().map_or(0, |&(o, s)| o + s)
    }
    /// `(offset, size)` of class `c`'s argument; `None` if it takes none.
    pub fn get(&self, c: usize) -> Option<(usize, usize)> {
        self.0.get(c).copied().filter(|&(_, s)| s > 0)
    }
    /// The classes that take an argument, with their slices.
    pub fn with_args(&self) -> impl Iterator<Item = (usize, usize, usize)> + '_ {
        self.0
            .iter()
            .enumerate()
            .filter(|(_, &(_, s))| s > 0)
            .map(|(c, &(o, s))| (c, o, s))
    }
}

impl ArgHead {
    /// The head over `input`-wide rows for classes taking `sizes` values (0: none); `None`
    /// (and no weights drawn) when no class takes an argument.
    pub fn new(input: usize, sizes: &[u32], vb: VarBuilder) -> candle_core::Result<Option<Self>> {
        let slices = ArgSlices::new(sizes);
        if slices.width() == 0 {
            return Ok(None);
        }
        Ok(Some(ArgHead {
            dense: Dense::new(input, slices.width(), vb)?,
            slices,
        }))
    }
    pub fn slices(&self) -> &ArgSlices {
        &self.slices
    }
    /// `x`: `n × input` → argument logits `n × width` (every class's slice, unnormalised).
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.dense.forward(x)
    }
    /// `logits` (`n × width`) normalised slice by slice: `log p(v | c)` at `offset(c) + v`.
    pub fn log_probs(&self, logits: &Tensor) -> candle_core::Result<Tensor> {
        let parts = self
            .slices
            .with_args()
            .map(|(_, o, s)| candle_nn::ops::log_softmax(&logits.narrow(1, o, s)?, D::Minus1))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Tensor::cat(&parts, 1)
    }
    /// `−Σ log p(v_r | c_r)` over `labels` `(row of x, class, argument)` (every class taking an
    /// argument).
    pub fn nll(&self, x: &Tensor, labels: &[(u32, usize, u32)]) -> candle_core::Result<Tensor> {
        let dev = Device::Cpu;
        let rows: Vec<u32> = labels.iter().map(|l| l.0).collect();
        let idx: Vec<u32> = labels
            .iter()
            .map(|&(_, c, v)| {
                let (o, _) = self.slices.get(c).expect("a class with an argument");
                (o as u32) + v
            })
            .collect();
        let n = labels.len();
        let x = x.index_select(&Tensor::from_vec(rows, n, &dev)?, 0)?;
        let logp = self.log_probs(&self.forward(&x)?)?;
        logp.gather(&Tensor::from_vec(idx, (n, 1), &dev)?, 1)?
            .sum_all()?
            .neg()
    }
    pub fn to_cpu(&self) -> candle_core::Result<CpuArgHead> {
        Ok(CpuArgHead {
            dense: self.dense.to_cpu()?,
            slices: self.slices.clone(),
        })
    }
}

/// An [`ArgHead`]'s weights as plain vectors.
#[derive(Debug, Clone)]
pub struct CpuArgHead {
    dense: CpuDense,
    pub slices: ArgSlices,
}

impl CpuArgHead {
    /// Argument logits of every class for one row.
    pub fn logits(&self, x: &[f32]) -> Vec<f32> {
        let mut y = vec![0.0; self.dense.out_dim()];
        self.dense.apply(x, &mut y);
        y
    }
    /// The most likely argument of class `c` on row `x` (`None`: it takes none).
    pub fn greedy(&self, x: &[f32], c: usize) -> Option<u32> {
        let (o, s) = self.slices.get(c)?;
        let y = self.logits(x);
        Some(kernels::argmax_masked(&y[o..o + s], &vec![true; s]) as u32)
    }
}

/// Footprint of an argument head over `input`-wide rows for classes of `sizes`: parameters
/// and activations per decision (logits and their log-probabilities).
pub fn arg_footprint(input: u64, sizes: impl IntoIterator<Item = u32>) -> (u64, u64) {
    let width: u64 = sizes.into_iter().map(u64::from).sum();
    if width == 0 {
        return (0, 0);
    }
    (Footprint::dense(input, width), 2 * width)
}

/// The widest layer a model may have.
pub const MAX_WIDTH: usize = 4096;
/// The most stacked layers a model may have.
pub const MAX_LAYERS: usize = 16;

/// Refuses a size above its limit (`sizes`: field name, value and limit).
pub fn at_most(sizes: &[(&str, usize, usize)]) -> Result<(), FieldError> {
    match sizes.iter().find(|(_, v, max)| v > max) {
        Some((name, _, max)) => Err(FieldError::new(
            format!("/{name}"),
            format!("must be at most {max}"),
        )),
        None => Ok(()),
    }
}

/// Refuses a size below 1 (`sizes`: field name and value).
pub fn at_least_one(sizes: &[(&str, usize)]) -> Result<(), FieldError> {
    match sizes.iter().find(|(_, v)| *v == 0) {
        Some((name, _)) => Err(FieldError::new(format!("/{name}"), "must be at least 1")),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;
    use serde_json::json;

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default, deny_unknown_fields)]
    struct Sizes {
        hidden: usize,
        layers: usize,
    }

    impl Default for Sizes {
        fn default() -> Self {
            Sizes {
                hidden: 16,
                layers: 2,
            }
        }
    }

    #[test]
    fn a_model_configuration_names_the_field_it_refuses() {
        let at = |v: serde_json::Value| parse_model::<Sizes>(Some(&v)).unwrap_err().pointer;
        assert_eq!(at(json!({"hidden": -1})), "/hidden");
        assert_eq!(at(json!({"hidden": "16"})), "/hidden");
        assert_eq!(at(json!({"hiden": 16})), "/hiden");
        assert_eq!(at(json!([16])), "");
        let c: Sizes = parse_model(Some(&json!({"layers": 8}))).unwrap();
        assert_eq!(
            c,
            Sizes {
                hidden: 16,
                layers: 8
            }
        );
        assert_eq!(parse_model::<Sizes>(None).unwrap(), Sizes::default());
        let e = at_least_one(&[("hidden", 3), ("layers", 0)]).unwrap_err();
        assert_eq!(e.pointer, "/layers");
        let e = at_most(&[("hidden", 3, 4), ("layers", 5, 4)]).unwrap_err();
        assert_eq!(
            (e.pointer.as_str(), e.message.as_str()),
            ("/layers", "must be at most 4")
        );
    }
}
