//! The plain types of the learning core, below every algorithm: a training configuration,
//! progress, checkpoints and their observer, and what a served policy steps through.

use serde::{Deserialize, Serialize};

use crate::domain::ActionId;

/// Longest rollout a session may take, in steps.
pub const MAX_ROLLOUT_STEPS: usize = crate::domain::MAX_TRACE_STEPS;

/// Training hyper-parameters. Every field has a default (the paper's where it gives one).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Training traces to see in all (the paper's "steps": 50K).
    pub steps: usize,
    /// Traces per batch, drawn with replacement (the paper: 4).
    pub batch_size: usize,
    pub seed: u64,
    /// Use at most this many traces of the dataset (the first ones).
    pub max_traces: Option<usize>,
    /// Fraction of the traces held out for validation (0 keeps all for training).
    pub validation_split: f64,
    /// Training traces between two validations.
    pub eval_every: usize,
    /// Validations without improvement before stopping early (0: never stop early on a
    /// plateau; a perfect validation score always stops).
    pub patience: usize,
    /// Training traces between two checkpoints.
    pub checkpoint_every: usize,
    pub learning_rate: f64,
    /// How the learning rate moves over each restart's `steps`: `constant` (the paper), or
    /// `cosine`, from `learning_rate` down to a twentieth of it at the last step.
    pub lr_schedule: LrSchedule,
    /// Coupled L2 weight decay, as in PyTorch's Adam (not AdamW).
    pub weight_decay: f64,
    /// Worker threads for one job (data-parallel over the batch).
    pub threads: usize,
    /// Models trained from different seeds, one after the other; the one with the best
    /// validation score (or, without validation, the lowest training objective; with
    /// `select`, the best figure on the held-out demos) is kept.
    /// `steps` counts per restart.
    pub restarts: usize,
    /// Model sizes, algorithm-specific (e.g. `{"php_hidden": 16, "lstm_hidden": 32}` for
    /// HVIL); omitted fields take the paper's values.
    pub model: Option<serde_json::Value>,
    /// Train on the teacher's feedback of these interactive rounds only (`None`: of every
    /// round); at most [`TrainConfig::MAX_FEEDBACK_ROUNDS`] distinct rounds, each >= 0.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub feedback_rounds: Option<Vec<i64>>,
    /// Hindsight goal relabelling of the demonstrations before training (goal-conditioned
    /// BC; the dataset's schema must declare its goal dimensions): see [`super::relabel`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub relabel: Option<super::relabel::Relabel>,
    /// Model selection on held-out demonstrations: hold out part of the training demos,
    /// train every candidate model (and every restart) on the rest, keep the one that
    /// explains the held-out demos best (see [`SelectConfig`]). `None`: no selection.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub select: Option<SelectConfig>,
    /// Images per demonstration under the invariance the dataset's schema declares
    /// (`ordinal`; see [`super::invariance`]), trained on beside the demonstrations (not
    /// beside validation or held-out ones). `None`: 9 when the schema declares one, as long
    /// as demos and images stay within 2,000 traces (fewer past that), else none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub invariant_images: Option<usize>,
}

impl TrainConfig {
    /// The largest batch the trainer takes.
    pub const MAX_BATCH_SIZE: usize = 1024;
    /// The largest fraction of the traces held out for validation.
    pub const MAX_VALIDATION_SPLIT: f64 = 0.9;
    /// The most threads one job trains on.
    pub const MAX_THREADS: usize = 64;
    /// The most restarts one job runs.
    pub const MAX_RESTARTS: usize = 16;
    /// The most rounds `feedback_rounds` names.
    pub const MAX_FEEDBACK_ROUNDS: usize = 1_000;
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            steps: 50_000,
            batch_size: 4,
            seed: 0,
            max_traces: None,
            validation_split: 0.0,
            eval_every: 2_000,
            patience: 0,
            checkpoint_every: 5_000,
            learning_rate: 1e-3,
            lr_schedule: LrSchedule::Constant,
            weight_decay: 1e-3,
            threads: 1,
            restarts: 1,
            model: None,
            feedback_rounds: None,
            relabel: None,
            select: None,
            invariant_images: None,
        }
    }
}

/// `config.select`: model selection on held-out demonstrations (the design is in the
/// training loop's `select` module).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SelectConfig {
    /// Fraction of the training demos held out to score the candidates (at least one demo,
    /// and at least one left to train on).
    pub holdout: f64,
    /// What ranks the candidates on the held-out demos.
    pub by: SelectBy,
    /// Model configurations to choose from, each merged over `config.model` (a field of the
    /// candidate replaces the same field there); empty: the configured model only, and the
    /// selection ranks its restarts.
    pub candidates: Vec<serde_json::Value>,
    /// Posterior samples per held-out trace of HVIL's importance-sampled `log p(x)`
    /// (ignored by the baselines, whose likelihood is exact).
    pub samples: usize,
    /// Retrain the chosen model on all the training demos (the held-out ones included) from
    /// its seed, instead of keeping the run that was scored.
    pub refit: bool,
    /// Where a refit starts: afresh from the chosen run's seed, or from the chosen run's
    /// weights (it then continues the scored run on all the demos, in the optimum the
    /// selection chose).
    pub refit_from: RefitFrom,
}

/// Where a selection's refit starts ([`SelectConfig::refit_from`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RefitFrom {
    /// A fresh model from the chosen run's seed.
    #[default]
    Seed,
    /// The chosen run's trained weights.
    Chosen,
}

impl SelectConfig {
    /// The most candidates one job trains.
    pub const MAX_CANDIDATES: usize = 8;
    /// The most runs (candidates × restarts) one job trains.
    pub const MAX_RUNS: usize = 16;
    /// The largest fraction of the demos held out.
    pub const MAX_HOLDOUT: f64 = 0.5;

    /// The model of every candidate, each merged over `base` (`config.model`); the configured
    /// model alone when there are no candidates.
    pub fn models(&self, base: Option<&serde_json::Value>) -> Vec<Option<serde_json::Value>> {
        if self.candidates.is_empty() {
            return vec![base.cloned()];
        }
        self.candidates
            .iter()
            .map(|c| match (base, c) {
                (Some(serde_json::Value::Object(b)), serde_json::Value::Object(c)) => {
                    let mut m = b.clone();
                    m.extend(c.clone());
                    Some(serde_json::Value::Object(m))
                }
                _ => Some(c.clone()),
            })
            .collect()
    }

    /// How many of `n` training demos are held out: `holdout · n` rounded, at least 1 and at
    /// most `n − 1`; `None` when `n < 2` (nothing can be both held out and trained on).
    pub fn holdout_size(&self, n: usize) -> Option<usize> {
        (n >= 2).then(|| ((self.holdout * n as f64).round() as usize).clamp(1, n - 1))
    }
}

impl Default for SelectConfig {
    fn default() -> Self {
        SelectConfig {
            holdout: 0.2,
            by: SelectBy::LogLikelihood,
            candidates: Vec::new(),
            samples: 8,
            refit: false,
            refit_from: RefitFrom::Seed,
        }
    }
}

/// What ranks candidates on held-out demos ([`SelectConfig::by`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SelectBy {
    /// The mean held-out log-likelihood per demo (HVIL: importance-sampled with the
    /// posterior; the baselines: exact).
    #[default]
    LogLikelihood,
    /// The held-out exact-match rate, ties broken by the log-likelihood.
    ExactMatch,
}

/// The sizes of the parts of `n` traces that [`TrainConfig::validation_split`] splits:
/// `(training, validation)`.
pub fn validation_sizes(validation_split: f64, n: usize) -> (usize, usize) {
    let n_val = if validation_split > 0.0 && n >= 2 {
        ((validation_split * n as f64).round() as usize).clamp(1, n - 1)
    } else {
        0
    };
    (n - n_val, n_val)
}

/// What a model selection did ([`TrainConfig::select`]): every run's held-out figures and
/// the choice.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Selection {
    pub by: SelectBy,
    /// Demos held out to score the runs.
    pub holdout_traces: usize,
    /// Which: their positions among the job's traces (0-based, in upload order).
    pub held_out: Vec<usize>,
    /// Demos each run trained on.
    pub train_traces: usize,
    /// Index in `runs` of the chosen run.
    pub chosen: usize,
    /// Whether the kept policy was retrained on all the demos (`config.select.refit`).
    pub refit: bool,
    /// Every candidate × restart, in the order they ran.
    pub runs: Vec<SelectionRun>,
}

/// One run of a selection and its figures on the held-out demos.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SelectionRun {
    /// Index in `config.select.candidates` (0 when there are none).
    pub candidate: usize,
    pub restart: usize,
    /// The full model configuration the run trained.
    pub model: serde_json::Value,
    /// Mean held-out log-likelihood per demo, in nats (HVIL: the importance-sampled estimate
    /// of `log p(actions | observations)` with `samples` posterior samples; higher is better).
    pub log_likelihood: f64,
    /// The same, per held-out step.
    pub log_likelihood_per_step: f64,
    /// Fraction of the held-out demos the run reproduces exactly.
    pub exact_match: f64,
    pub per_step_accuracy: f64,
    /// Validation exact match of the run's kept model, when there is a validation split.
    pub validation_exact_match: Option<f64>,
}

/// The learning rate over a training run (see [`TrainConfig::lr_schedule`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    #[default]
    Constant,
    Cosine,
}

impl LrSchedule {
    /// What the cosine schedule ends at, as a fraction of the configured rate.
    pub const COSINE_FLOOR: f64 = 0.05;

    /// The factor on the configured rate after `done` of `total` training traces.
    pub fn factor(self, done: usize, total: usize) -> f64 {
        match self {
            LrSchedule::Constant => 1.0,
            LrSchedule::Cosine => {
                let x = (done as f64 / total.max(1) as f64).clamp(0.0, 1.0);
                let f = Self::COSINE_FLOOR;
                f + (1.0 - f) * 0.5 * (1.0 + (std::f64::consts::PI * x).cos())
            }
        }
    }
}

/// Live metrics of a running job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// Training traces seen so far.
    pub step: usize,
    pub total_steps: usize,
    /// Surrogate loss per trace of the last batch (for HVIL not a metric: watch `kl`).
    pub loss: f64,
    /// HVIL: the KL (negative ELBO) per trace of the last batch; absent for an algorithm
    /// without one (the baselines: their `loss` is the cross-entropy).
    #[serde(default)]
    pub kl: Option<f64>,
    /// Exact-match rate on the validation split at the last validation.
    pub validation_exact_match: Option<f64>,
    pub best_validation_exact_match: Option<f64>,
    pub traces_per_second: f64,
    pub eta_seconds: f64,
    /// Set on a finished job's last report only: how well the kept policy reproduces its own
    /// training demos (see [`TrainingFit`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training_fit: Option<TrainingFit>,
    /// Set on a finished job's last report only, when it selected a model
    /// ([`TrainConfig::select`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selection: Option<Selection>,
}

/// How well a trained policy reproduces its own training demos (a bounded sample of them),
/// with a warning when it underfits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingFit {
    /// Training traces evaluated (the first [`TrainingFit::MAX_TRACES`] of the training split).
    pub traces: usize,
    pub exact_match: f64,
    pub per_step_accuracy: f64,
    /// True when `exact_match` is below [`TrainingFit::UNDERFIT_BELOW`].
    pub underfits: bool,
    /// What underfitting means and what to try; absent when the policy fits.
    pub warning: Option<String>,
}

impl TrainingFit {
    /// The most training traces evaluated after a job (evaluation is a rollout per trace).
    pub const MAX_TRACES: usize = 200;
    /// A policy that reproduces fewer of its own training demos than this underfits.
    pub const UNDERFIT_BELOW: f64 = 0.9;

    /// The fit of a policy evaluated on `traces` of its training demos.
    pub fn new(traces: usize, exact_match: f64, per_step_accuracy: f64) -> TrainingFit {
        let underfits = exact_match < Self::UNDERFIT_BELOW;
        let warning = underfits.then(|| {
            format!(
                "the policy underfits: it reproduces only {:.0}% of {traces} of its own training \
                 demos exactly (below {:.0}%); try a larger model (config.model: php_hidden \
                 for hvil, lstm_hidden or hidden for the baselines), more steps, or restarts",
                exact_match * 100.0,
                Self::UNDERFIT_BELOW * 100.0
            )
        });
        TrainingFit {
            traces,
            exact_match,
            per_step_accuracy,
            underfits,
            warning,
        }
    }
}

/// What an observer tells the training loop after each report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    Continue,
    /// Stop now (cooperative cancel): `train` returns [`TrainResult::Cancelled`].
    Cancel,
    /// Checkpoint now through [`TrainObserver::checkpoint`], then stop as for `Cancel` (a
    /// graceful shutdown: the resumed run loses no work).
    Suspend,
}

/// Opaque resumable state: weights, optimizer moments, RNG and the best model so far.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    /// Training traces seen when it was taken.
    pub step: usize,
    pub bytes: Vec<u8>,
}

/// Receives progress and checkpoints from a running [`train`].
pub trait TrainObserver {
    /// Called after every batch; return [`Control::Cancel`] to stop.
    fn progress(&mut self, progress: &Progress) -> Control;
    /// Called every `checkpoint_every` traces; an error aborts training.
    fn checkpoint(&mut self, checkpoint: &Checkpoint) -> anyhow::Result<()>;
}

/// An observer that ignores everything (for tests and the CLI).
pub struct NoObserver;

impl TrainObserver for NoObserver {
    fn progress(&mut self, _: &Progress) -> Control {
        Control::Continue
    }
    fn checkpoint(&mut self, _: &Checkpoint) -> anyhow::Result<()> {
        Ok(())
    }
}

/// Why training ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// All `steps` traces were seen.
    Completed,
    /// Validation exact match reached 1.0.
    PerfectValidation,
    /// Validation did not improve for `patience` validations.
    Plateau,
}

/// Summary figures of a finished run, stored with the policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainMetrics {
    pub steps: usize,
    pub stop_reason: StopReason,
    pub train_traces: usize,
    pub validation_traces: usize,
    /// Validation exact match of the kept (best) model, when there is a validation split.
    pub validation_exact_match: Option<f64>,
    /// Step at which the kept model was saved.
    pub best_step: usize,
    pub final_loss: f64,
    /// HVIL's KL of the last batch; absent for the baselines.
    #[serde(default)]
    pub final_kl: Option<f64>,
    pub seconds: f64,
    pub traces_per_second: f64,
    /// What the model selection did, when the run selected one ([`TrainConfig::select`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selection: Option<Selection>,
    /// Images per training demo it trained on beside them, under the invariance the schema
    /// declares ([`TrainConfig::invariant_images`]); not counted in `train_traces`.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub invariant_images: usize,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// The memory of one rollout, serialisable so that a stateless API can hand it to the client.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum RolloutState {
    /// A hierarchical policy's call stack.
    Stack {
        stack: crate::policy::executor::CallStack,
    },
    /// A recurrent policy's LSTM state and its previous action.
    Recurrent {
        task: Vec<f32>,
        h: Vec<f32>,
        c: Vec<f32>,
        prev_action: Option<ActionId>,
        steps: usize,
        done: bool,
    },
    /// A reactive policy only remembers the task.
    Reactive {
        task: Vec<f32>,
        steps: usize,
        done: bool,
    },
    /// An hg-DAgger/Q policy: the option in force (an index into the root's callees), the
    /// root's and the option's step counts, the option's last action (an index into its
    /// callees), and the session's exploration (`epsilon`, 0: greedy).
    Options {
        task: Vec<f32>,
        option: Option<usize>,
        calls: u32,
        option_steps: u32,
        last_action: Option<usize>,
        steps: usize,
        done: bool,
        #[serde(default)]
        epsilon: f64,
    },
}

/// The policy's answer to one observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepResult {
    /// The action taken, `None` for termination.
    pub action: Option<ActionId>,
    pub arg: Option<u32>,
    /// The value of a continuous action.
    pub value: Option<Vec<f32>>,
    /// True once the policy has terminated.
    pub done: bool,
    /// The call stack after the step (procedure names, root first); empty for flat policies.
    pub stack: Vec<String>,
}

/// Quality of a policy on a set of traces.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub traces: usize,
    /// Fraction of traces the policy reproduces exactly, termination included.
    pub exact_match: f64,
    /// Fraction of steps whose action the policy predicts, running on the trace's observations.
    pub per_step_accuracy: f64,
    /// On annotated traces, hierarchical policies only: fraction of steps whose MAP posterior
    /// call stack equals the teacher's.
    pub structure_recovery: Option<f64>,
    /// Continuous actions: the mean squared error of the policy's values (per component, at
    /// the steps where it took the trace's continuous action, running on the trace's
    /// observations); absent when no such step was reached. A step counts as matching (for
    /// exact match and accuracy) only when each component is within
    /// [`crate::learn::VALUE_TOLERANCE`] of the trace's value.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value_mse: Option<f64>,
}
