//! A loaded, trained policy: rollouts step by step, and evaluation on traces.
//!
//! [`Policy`] is the one face of every algorithm's served model: it checks the caller's task
//! and observations against the schema (a [`FieldError`] names the offending value) and hands
//! the rest to the algorithm.

use anyhow::{Context, Result};
use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::algorithm::{ModelInput, ServedModel};
use super::api::{Evaluation, RolloutState, StepResult};
use super::params;
use super::registry::Algorithm;
use super::rollout::{Episode, Rollout, RolloutStep};
use crate::domain::{FieldError, Hierarchy, HierarchySpec, Schema, Trace};
use crate::policy::executor::RecordedDecision;

/// What a trained policy is built from: enough to rebuild its models exactly. Read back, the
/// model configuration is brought up to today's fields by its algorithm
/// ([`AlgorithmModule::upgrade_stored_model`](super::algorithm::AlgorithmModule)), so a policy
/// stored before a field existed loads as it was trained.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(from = "StoredPolicyConfig")]
pub struct PolicyConfig {
    pub algorithm: Algorithm,
    pub schema: Schema,
    /// The skeleton, for hierarchical policies.
    pub hierarchy: Option<HierarchySpec>,
    /// The model's own configuration (sizes), algorithm-specific.
    pub model: serde_json::Value,
}

/// [`PolicyConfig`] as stored, before its model configuration is upgraded.
#[derive(Deserialize)]
struct StoredPolicyConfig {
    algorithm: Algorithm,
    schema: Schema,
    hierarchy: Option<HierarchySpec>,
    model: serde_json::Value,
}

impl From<StoredPolicyConfig> for PolicyConfig {
    fn from(s: StoredPolicyConfig) -> Self {
        let mut model = s.model;
        s.algorithm.module().upgrade_stored_model(&mut model);
        PolicyConfig {
            algorithm: s.algorithm,
            schema: s.schema,
            hierarchy: s.hierarchy,
            model,
        }
    }
}

/// An immutable trained policy: `config.json` beside safetensors weights.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyArtifact {
    pub config: PolicyConfig,
    /// The weights in safetensors format.
    pub weights: Vec<u8>,
}

/// A trained policy ready for rollouts. Cheap to share between threads (`Send + Sync`).
pub struct Policy {
    config: PolicyConfig,
    model: Box<dyn ServedModel>,
}

/// Checks a vector of the caller's against its expected length and for finite values:
/// `pointer` names a wrong length, `pointer/i` a value that is not a finite number.
fn check_input(values: &[f32], want: usize, what: &str, dim: &str) -> Result<(), FieldError> {
    let pointer = format!("/{what}");
    if values.len() != want {
        return Err(FieldError::new(
            pointer,
            format!(
                "the {what} has {} values, the policy's {dim} is {want}",
                values.len()
            ),
        ));
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(FieldError::new(
            format!("{pointer}/{i}"),
            format!("{what} value {i} is not a finite number"),
        )),
        None => Ok(()),
    }
}

impl Policy {
    /// Rebuilds the policy's models from its artifact.
    pub fn load(artifact: &PolicyArtifact) -> Result<Policy> {
        let (tensors, _) =
            params::from_safetensors(&artifact.weights).context("reading the weights")?;
        let cfg = &artifact.config;
        let model = cfg.algorithm.module().load(ModelInput {
            schema: &cfg.schema,
            hierarchy: cfg.hierarchy.as_ref(),
            model: &cfg.model,
            vb: VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu),
        })?;
        Ok(Policy {
            config: cfg.clone(),
            model,
        })
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.config
    }

    /// The hierarchy of a hierarchical policy.
    pub fn hierarchy(&self) -> Option<&Hierarchy> {
        self.model.hierarchy()
    }

    /// The posterior's most likely call stack of `trace` as an annotation
    /// ([`ServedModel::impute`]); `None` for a model without a posterior.
    pub fn impute(&self, trace: &Trace) -> Result<Option<crate::domain::Annotation>> {
        self.model.impute(trace)
    }

    /// A fresh rollout state for a task. A task of the wrong length or with a non-finite value
    /// is a [`FieldError`] at `/task` or `/task/{i}`.
    pub fn start(&self, task: &[f32]) -> Result<RolloutState> {
        check_input(task, self.config.schema.task_dim(), "task", "task_dim")?;
        Ok(self.model.start(task))
    }

    /// Checks that a state handed back by a client fits this policy.
    pub fn check_state(&self, state: &RolloutState) -> Result<()> {
        self.model.check_state(state)
    }

    /// Feeds one observation and returns the policy's greedy action. An observation of the
    /// wrong length or with a non-finite value is a [`FieldError`] at `/observation` or
    /// `/observation/{i}`; every other failure (the episode is over, a state of another kind
    /// of policy, the step limit) is a plain error.
    pub fn step(&self, state: &mut RolloutState, observation: &[f32]) -> Result<StepResult> {
        self.step_inner(state, observation, None, None)
    }

    /// As [`Policy::step`], and appends the call-stack decisions the step took to `record`
    /// (none for flat policies): what a teacher labels in interactive imitation.
    pub fn step_recorded(
        &self,
        state: &mut RolloutState,
        observation: &[f32],
        record: &mut Vec<RecordedDecision>,
    ) -> Result<StepResult> {
        self.step_inner(state, observation, Some(record), None)
    }

    /// As [`Policy::step_recorded`]; with `noise`, a continuous action's value is drawn from
    /// the policy's Gaussian instead of being its mean.
    pub fn step_sampled(
        &self,
        state: &mut RolloutState,
        observation: &[f32],
        record: &mut Vec<RecordedDecision>,
        noise: Option<&mut dyn rand::RngCore>,
    ) -> Result<StepResult> {
        self.step_inner(state, observation, Some(record), noise)
    }

    fn step_inner(
        &self,
        state: &mut RolloutState,
        observation: &[f32],
        record: Option<&mut Vec<RecordedDecision>>,
        noise: Option<&mut dyn rand::RngCore>,
    ) -> Result<StepResult> {
        let want = self.config.schema.observation_dim();
        check_input(observation, want, "observation", "observation_dim")?;
        self.model.step(state, observation, record, noise)
    }

    /// Runs the policy greedily on `env` for at most `horizon` steps, recording every
    /// decision. A rollout the policy cannot continue (a limit of the executor) ends there,
    /// not terminated.
    pub fn rollout(&self, env: &mut dyn Episode, horizon: usize) -> Result<Rollout> {
        let task = env.task();
        let mut state = self.start(&task)?;
        let mut steps = Vec::new();
        let mut terminated = false;
        while steps.len() < horizon {
            let observation = env.observation();
            let mut decisions = Vec::new();
            let Ok(r) = self.step_recorded(&mut state, &observation, &mut decisions) else {
                break;
            };
            steps.push(RolloutStep {
                observation,
                action: r.action,
                decisions,
                value: r.value.clone(),
            });
            match r.action {
                Some(a) => env.act(a, r.arg),
                None => {
                    terminated = true;
                    break;
                }
            }
        }
        Ok(Rollout {
            task,
            steps,
            terminated,
        })
    }
}

fn stack_names(policy: &Policy, state: &RolloutState) -> Vec<String> {
    match (state, policy.hierarchy()) {
        (RolloutState::Stack { stack }, Some(h)) => stack.names(h),
        _ => Vec::new(),
    }
}

fn is_done(state: &RolloutState) -> bool {
    match state {
        RolloutState::Stack { stack } => stack.is_finished(),
        RolloutState::Recurrent { done, .. }
        | RolloutState::Reactive { done, .. }
        | RolloutState::Options { done, .. } => *done,
    }
}

/// Per-trace result of running a policy on a trace's observations.
pub struct TraceScore {
    pub exact: bool,
    pub correct_steps: usize,
    /// The first step at which the policy left the trace, if it did.
    pub divergence: Option<Divergence>,
    /// At each step where the policy took the trace's continuous action: the mean squared
    /// error of its value.
    pub value_errors: Vec<f64>,
}

/// Where a rollout first departed from a trace: what the teacher did, what the policy did,
/// and the policy's call stack as it acted (before any returns).
#[derive(Debug, Clone, PartialEq)]
pub struct Divergence {
    pub step: usize,
    pub expected: Option<crate::domain::ActionId>,
    /// `None` with `error` unset: the policy terminated.
    pub got: Option<crate::domain::ActionId>,
    pub stack: Vec<String>,
    /// Set when the rollout broke a limit instead of acting.
    pub error: Option<String>,
}

/// Runs the policy greedily with its own memory on the trace's observations.
pub fn score_trace(policy: &Policy, trace: &Trace) -> Result<TraceScore> {
    let mut state = policy.start(trace.task())?;
    let mut correct = 0;
    let mut divergence = None;
    let mut value_errors = Vec::new();
    for t in 0..trace.len() {
        if is_done(&state) {
            break;
        }
        let before = stack_names(policy, &state);
        match policy.step(&mut state, trace.observation(t)) {
            Ok(r) if r.action == trace.action(t) && r.arg == trace.action_arg(t) => {
                match (r.action, r.value.as_deref(), trace.action_value(t)) {
                    (Some(a), Some(got), Some(want)) => {
                        let spec = policy.config.schema.continuous(a).expect("continuous");
                        let (sq, ok) = value_error(spec, got, want);
                        value_errors.push(sq);
                        if !ok {
                            divergence.get_or_insert(Divergence {
                                step: t,
                                expected: trace.action(t),
                                got: r.action,
                                stack: r.stack,
                                error: None,
                            });
                            continue;
                        }
                    }
                    (_, None, None) => {}
                    _ => anyhow::bail!("the policy's value does not fit the trace's action"),
                }
                correct += 1
            }
            Ok(r) => {
                divergence.get_or_insert(Divergence {
                    step: t,
                    expected: trace.action(t),
                    got: r.action,
                    stack: if r.action.is_some() { r.stack } else { before },
                    error: None,
                });
            }
            // A rollout that breaks a limit has failed this trace from here on.
            Err(e) => {
                divergence.get_or_insert(Divergence {
                    step: t,
                    expected: trace.action(t),
                    got: None,
                    stack: before,
                    error: Some(e.to_string()),
                });
                break;
            }
        }
    }
    if divergence.is_none() && correct < trace.len() {
        // The policy terminated early.
        divergence = Some(Divergence {
            step: correct,
            expected: trace.action(correct),
            got: None,
            stack: Vec::new(),
            error: None,
        });
    }
    Ok(TraceScore {
        exact: correct == trace.len() && divergence.is_none(),
        correct_steps: correct,
        divergence,
        value_errors,
    })
}

/// How far a continuous action's value may be from the demonstrated one, per component, for
/// the step to count as matching: this fraction of the half-width of the component's bounds,
/// or this absolute difference for an unbounded component.
pub const VALUE_TOLERANCE: f32 = 0.1;

/// The mean squared error of `got` against `want` over the components, and whether every
/// component is within [`VALUE_TOLERANCE`].
fn value_error(spec: &crate::domain::ContinuousSpec, got: &[f32], want: &[f32]) -> (f64, bool) {
    let mut sq = 0.0;
    let mut ok = true;
    for (k, (&g, &w)) in got.iter().zip(want).enumerate() {
        let d = g - w;
        sq += f64::from(d * d);
        let tol = spec.bounds(k).map_or(VALUE_TOLERANCE, |(lo, hi)| {
            VALUE_TOLERANCE * (hi - lo) / 2.0
        });
        ok &= d.abs() <= tol;
    }
    (sq / got.len().max(1) as f64, ok)
}

/// Exact match, per-step accuracy and (for hierarchical policies on annotated traces)
/// structure recovery of `policy` on `traces`.
pub fn evaluate(policy: &Policy, traces: &[Trace]) -> Result<Evaluation> {
    let mut exact = 0;
    let mut correct = 0;
    let mut steps = 0;
    let mut value_errors = Vec::new();
    for trace in traces {
        let s = score_trace(policy, trace)?;
        exact += usize::from(s.exact);
        correct += s.correct_steps;
        steps += trace.len();
        value_errors.extend(s.value_errors);
    }
    let structure_recovery = policy.model.structure_recovery(traces)?;
    let n = traces.len().max(1) as f64;
    Ok(Evaluation {
        traces: traces.len(),
        exact_match: exact as f64 / n,
        per_step_accuracy: correct as f64 / steps.max(1) as f64,
        structure_recovery,
        value_mse: (!value_errors.is_empty())
            .then(|| value_errors.iter().sum::<f64>() / value_errors.len() as f64),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::bubblesort;
    use crate::learn::{train, NoObserver, TrainConfig, TrainRequest, TrainResult};

    fn policy(algorithm: Algorithm) -> Policy {
        Policy::load(&artifact(algorithm, None)).unwrap()
    }

    fn artifact(algorithm: Algorithm, model: Option<serde_json::Value>) -> PolicyArtifact {
        let schema = bubblesort::schema();
        let h = bubblesort::hierarchy();
        let traces = bubblesort::generate(2, 1);
        let config = TrainConfig {
            steps: 2,
            model,
            ..TrainConfig::default()
        };
        let req = TrainRequest {
            algorithm,
            schema: &schema,
            hierarchy: Some(&h),
            traces: &traces,
            config: &config,
            resume: None,
            labelled: &[],
            warm_start: None,
        };
        match train(req, &mut NoObserver).unwrap() {
            TrainResult::Finished { policy, .. } => policy,
            TrainResult::Cancelled { .. } => panic!("cancelled"),
        }
    }

    #[test]
    fn an_hvil_policy_stored_before_the_linear_path_existed_loads_without_one() {
        let paper =
            serde_json::json!({"php_hidden": 16, "posterior_samples": 1, "php_linear": false});
        let a = artifact(Algorithm::Hvil, Some(paper));
        // Its config as a policy of session 7 stored it: every field but `php_linear`.
        let mut stored = serde_json::to_value(&a.config).unwrap();
        stored["model"]
            .as_object_mut()
            .unwrap()
            .remove("php_linear");
        let config: PolicyConfig = serde_json::from_value(stored).unwrap();
        assert_eq!(config.model["php_linear"], false);
        let old = PolicyArtifact {
            config,
            weights: a.weights.clone(),
        };
        let test = bubblesort::generate(3, 5);
        let (then, now) = (Policy::load(&a).unwrap(), Policy::load(&old).unwrap());
        assert_eq!(
            crate::learn::evaluate(&then, &test).unwrap(),
            crate::learn::evaluate(&now, &test).unwrap()
        );
        // Today's policies store the field and read back as they were written.
        let model = serde_json::json!({"php_hidden": 8, "php_linear": true});
        let today = artifact(Algorithm::Hvil, Some(model));
        assert_eq!(today.config.model["php_linear"], true);
        let text = serde_json::to_string(&today.config).unwrap();
        assert_eq!(
            serde_json::from_str::<PolicyConfig>(&text).unwrap(),
            today.config
        );
    }

    fn pointer(e: anyhow::Error) -> Option<String> {
        e.downcast::<FieldError>().ok().map(|f| f.pointer)
    }

    #[test]
    fn bad_tasks_and_observations_are_field_errors_and_other_step_failures_are_not() {
        for algorithm in [Algorithm::Hvil, Algorithm::BcLstm, Algorithm::BcMlp] {
            let p = policy(algorithm);
            let (td, od) = (
                p.config().schema.task_dim(),
                p.config().schema.observation_dim(),
            );
            let at = |e| pointer(e).unwrap_or_else(|| panic!("{algorithm:?}: not a FieldError"));
            assert_eq!(at(p.start(&vec![1.0; td + 1]).unwrap_err()), "/task");
            let mut task = vec![1.0; td];
            task[0] = f32::NAN;
            assert_eq!(at(p.start(&task).unwrap_err()), "/task/0");
            let mut state = p.start(&vec![3.0; td]).unwrap();
            assert_eq!(at(p.step(&mut state, &[0.0]).unwrap_err()), "/observation");
            let mut obs = vec![0.0; od];
            obs[3] = f32::INFINITY;
            assert_eq!(at(p.step(&mut state, &obs).unwrap_err()), "/observation/3");
            // A state of another kind of policy is the caller's state, not a field of the step.
            let other = match state {
                RolloutState::Reactive { .. } => policy(Algorithm::BcLstm),
                _ => policy(Algorithm::BcMlp),
            };
            let mut foreign = other.start(&vec![3.0; td]).unwrap();
            let e = p.step(&mut foreign, &vec![0.0; od]).unwrap_err();
            assert!(pointer(e).is_none(), "{algorithm:?}");
        }
    }
}
