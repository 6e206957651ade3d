//! A loaded, trained policy: rollouts step by step, and evaluation on traces.

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use candle_nn::VarBuilder;

use super::api::*;
use super::baselines::{self, BcLstm, BcLstmConfig, BcMlp, BcMlpConfig, CpuBcLstm, CpuBcMlp};
use super::hvil::{self, CpuHvil, HvilConfig, HvilModel, PhpDecider};
use super::params;
use crate::domain::{Hierarchy, Trace};
use crate::policy::executor::{
    CallStack, Choice, Decider, Frame, Guide, RecordedDecision, Recording, StepOutcome,
};

/// Longest rollout a session may take, in steps.
pub const MAX_ROLLOUT_STEPS: usize = crate::domain::MAX_TRACE_STEPS;

enum Model {
    Hvil { hierarchy: Hierarchy, cpu: CpuHvil },
    Lstm { cpu: CpuBcLstm },
    Mlp { cpu: CpuBcMlp },
}

/// A trained policy ready for rollouts. Cheap to share between threads (`Send + Sync`).
pub struct Policy {
    config: PolicyConfig,
    model: Model,
}

impl Policy {
    /// Rebuilds the policy's models from its artifact.
    pub fn load(artifact: &PolicyArtifact) -> Result<Policy> {
        let (tensors, _) =
            params::from_safetensors(&artifact.weights).context("reading the weights")?;
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
        let cfg = &artifact.config;
        let schema = &cfg.schema;
        let model = match cfg.algorithm {
            Algorithm::Hvil => {
                let spec = cfg
                    .hierarchy
                    .clone()
                    .context("an HVIL policy needs its hierarchy")?;
                let hierarchy =
                    Hierarchy::new(spec, schema).map_err(|e| anyhow::anyhow!("hierarchy: {e}"))?;
                let mc: HvilConfig = serde_json::from_value(cfg.model.clone())?;
                let m = HvilModel::new(mc, hierarchy.clone(), schema.observation_dim(), vb)?;
                Model::Hvil {
                    cpu: m.to_cpu()?,
                    hierarchy,
                }
            }
            Algorithm::BcLstm => {
                let mc: BcLstmConfig = serde_json::from_value(cfg.model.clone())?;
                let m = BcLstm::new(
                    mc,
                    schema.task_dim(),
                    schema.observation_dim(),
                    schema.num_actions(),
                    vb,
                )?;
                Model::Lstm { cpu: m.to_cpu()? }
            }
            Algorithm::BcMlp => {
                let mc: BcMlpConfig = serde_json::from_value(cfg.model.clone())?;
                let m = BcMlp::new(
                    mc,
                    schema.task_dim(),
                    schema.observation_dim(),
                    schema.num_actions(),
                    vb,
                )?;
                Model::Mlp { cpu: m.to_cpu()? }
            }
        };
        Ok(Policy {
            config: artifact.config.clone(),
            model,
        })
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.config
    }

    /// The hierarchy of a hierarchical policy.
    pub fn hierarchy(&self) -> Option<&Hierarchy> {
        match &self.model {
            Model::Hvil { hierarchy, .. } => Some(hierarchy),
            _ => None,
        }
    }

    /// A fresh rollout state for a task.
    pub fn start(&self, task: &[f32]) -> Result<RolloutState> {
        let want = self.config.schema.task_dim();
        if task.len() != want {
            bail!(
                "the task has {} values, the policy's task_dim is {want}",
                task.len()
            );
        }
        if let Some(i) = task.iter().position(|v| !v.is_finite()) {
            bail!("task value {i} is not a finite number");
        }
        Ok(match &self.model {
            Model::Hvil { hierarchy, .. } => RolloutState::Stack {
                stack: CallStack::new(hierarchy, task, MAX_ROLLOUT_STEPS),
            },
            Model::Lstm { cpu } => RolloutState::Recurrent {
                task: task.to_vec(),
                h: vec![0.0; cpu.state_size()],
                c: vec![0.0; cpu.state_size()],
                prev_action: None,
                steps: 0,
                done: false,
            },
            Model::Mlp { .. } => RolloutState::Reactive {
                task: task.to_vec(),
                steps: 0,
                done: false,
            },
        })
    }

    /// Checks that a state handed back by a client fits this policy.
    pub fn check_state(&self, state: &RolloutState) -> Result<()> {
        match (&self.model, state) {
            (Model::Hvil { hierarchy, .. }, RolloutState::Stack { stack }) => {
                stack.validate(hierarchy)
            }
            (
                Model::Lstm { cpu },
                RolloutState::Recurrent {
                    task,
                    h,
                    c,
                    prev_action,
                    ..
                },
            ) => {
                let n = cpu.state_size();
                if h.len() != n || c.len() != n {
                    bail!("the recurrent state must have {n} values in h and c");
                }
                if task.len() != self.config.schema.task_dim() {
                    bail!("the state's task has the wrong length");
                }
                if prev_action.is_some_and(|a| a >= self.config.schema.num_actions()) {
                    bail!("the state's previous action is out of range");
                }
                if h.iter().chain(c).chain(task).any(|v| !v.is_finite()) {
                    bail!("the state holds non-finite numbers");
                }
                Ok(())
            }
            (Model::Mlp { .. }, RolloutState::Reactive { task, .. }) => {
                if task.len() != self.config.schema.task_dim()
                    || task.iter().any(|v| !v.is_finite())
                {
                    bail!("the state's task does not fit the policy");
                }
                Ok(())
            }
            _ => bail!("the state is of another kind of policy"),
        }
    }

    /// Feeds one observation and returns the policy's greedy action.
    pub fn step(&self, state: &mut RolloutState, observation: &[f32]) -> Result<StepResult> {
        self.step_inner(state, observation, None)
    }

    /// As [`Policy::step`], and appends the call-stack decisions the step took to `record`
    /// (none for flat policies): what a teacher labels in interactive imitation.
    pub fn step_recorded(
        &self,
        state: &mut RolloutState,
        observation: &[f32],
        record: &mut Vec<RecordedDecision>,
    ) -> Result<StepResult> {
        self.step_inner(state, observation, Some(record))
    }

    fn step_inner(
        &self,
        state: &mut RolloutState,
        observation: &[f32],
        record: Option<&mut Vec<RecordedDecision>>,
    ) -> Result<StepResult> {
        let want = self.config.schema.observation_dim();
        if observation.len() != want {
            bail!(
                "the observation has {} values, the policy's observation_dim is {want}",
                observation.len()
            );
        }
        if let Some(i) = observation.iter().position(|v| !v.is_finite()) {
            bail!("observation value {i} is not a finite number");
        }
        match (&self.model, state) {
            (Model::Hvil { hierarchy, cpu }, RolloutState::Stack { stack }) => {
                if stack.is_finished() {
                    bail!("the episode is over: the policy has terminated");
                }
                let d = PhpDecider::new(hierarchy, &cpu.generator, observation);
                let outcome = match record {
                    None => stack.run_step(hierarchy, Guide::Free, &mut { d })?,
                    Some(out) => {
                        stack.run_step(hierarchy, Guide::Free, &mut Recording { inner: d, out })?
                    }
                };
                let (action, arg) = match outcome {
                    StepOutcome::Act { action, arg } => (Some(action), arg),
                    StepOutcome::Finished => (None, None),
                };
                Ok(StepResult {
                    action,
                    arg,
                    done: stack.is_finished(),
                    stack: stack.names(hierarchy),
                })
            }
            (
                Model::Lstm { cpu },
                RolloutState::Recurrent {
                    task,
                    h,
                    c,
                    prev_action,
                    steps,
                    done,
                },
            ) => {
                if *done {
                    bail!("the episode is over: the policy has terminated");
                }
                if *steps >= MAX_ROLLOUT_STEPS {
                    bail!("the episode exceeded its limit of {MAX_ROLLOUT_STEPS} steps");
                }
                let logits = cpu.step(task, observation, *prev_action, h, c);
                let action = baselines::greedy(&logits, self.config.schema.num_actions());
                *prev_action = action;
                *steps += 1;
                *done = action.is_none();
                Ok(StepResult {
                    action,
                    arg: None,
                    done: *done,
                    stack: Vec::new(),
                })
            }
            (Model::Mlp { cpu }, RolloutState::Reactive { task, steps, done }) => {
                if *done {
                    bail!("the episode is over: the policy has terminated");
                }
                if *steps >= MAX_ROLLOUT_STEPS {
                    bail!("the episode exceeded its limit of {MAX_ROLLOUT_STEPS} steps");
                }
                let logits = cpu.logits(task, observation);
                let action = baselines::greedy(&logits, self.config.schema.num_actions());
                *steps += 1;
                *done = action.is_none();
                Ok(StepResult {
                    action,
                    arg: None,
                    done: *done,
                    stack: Vec::new(),
                })
            }
            _ => bail!("the state is of another kind of policy"),
        }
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
        RolloutState::Recurrent { done, .. } | RolloutState::Reactive { done, .. } => *done,
    }
}

/// Per-trace result of running a policy on a trace's observations.
pub struct TraceScore {
    pub exact: bool,
    pub correct_steps: usize,
    /// The first step at which the policy left the trace, if it did.
    pub divergence: Option<Divergence>,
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
    for t in 0..trace.len() {
        if is_done(&state) {
            break;
        }
        let before = stack_names(policy, &state);
        match policy.step(&mut state, trace.observation(t)) {
            Ok(r) if r.action == trace.action(t) && r.arg == trace.action_arg(t) => correct += 1,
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
        exact: correct == trace.len(),
        correct_steps: correct,
        divergence,
    })
}

/// Exact match, per-step accuracy and (for hierarchical policies on annotated traces)
/// structure recovery of `policy` on `traces`.
pub fn evaluate(policy: &Policy, traces: &[Trace]) -> Result<Evaluation> {
    let mut exact = 0;
    let mut correct = 0;
    let mut steps = 0;
    for trace in traces {
        let s = score_trace(policy, trace)?;
        exact += usize::from(s.exact);
        correct += s.correct_steps;
        steps += trace.len();
    }
    let structure_recovery = match &policy.model {
        Model::Hvil { hierarchy, cpu } => structure_recovery(hierarchy, cpu, traces)?,
        _ => None,
    };
    let n = traces.len().max(1) as f64;
    Ok(Evaluation {
        traces: traces.len(),
        exact_match: exact as f64 / n,
        per_step_accuracy: correct as f64 / steps.max(1) as f64,
        structure_recovery,
    })
}

/// Fraction of action steps of the annotated traces at which the posterior's MAP call stack
/// equals the teacher's; `None` if no trace is annotated.
fn structure_recovery(h: &Hierarchy, cpu: &CpuHvil, traces: &[Trace]) -> Result<Option<f64>> {
    struct Fixed<'a>(&'a [Choice], usize);
    impl Decider for Fixed<'_> {
        fn decide(&mut self, _: &CallStack, _: &Frame, _: &[bool]) -> Result<Choice> {
            self.1 += 1;
            self.0
                .get(self.1 - 1)
                .copied()
                .context("annotation ran out of decisions")
        }
    }
    let (mut same, mut total) = (0usize, 0usize);
    for trace in traces.iter().filter(|t| t.annotation().is_some()) {
        let choices =
            crate::policy::replay_annotation(h, trace).map_err(|e| anyhow::anyhow!("{e}"))?;
        let packed = hvil::Packed::new(&[trace], h.num_actions());
        let ctx = cpu.context(&packed.lstm_inputs, &packed.seqs);
        let cw = ctx.len() / trace.len();
        let mut teacher = CallStack::new(h, trace.task(), trace.len());
        let mut map = CallStack::new(h, trace.task(), trace.len());
        for t in 0..trace.len() - 1 {
            let guide = Guide::Observed(trace.action(t));
            teacher.run_step(h, guide, &mut Fixed(&choices[t], 0))?;
            let mut d = PhpDecider::new(h, &cpu.posterior, &ctx[t * cw..(t + 1) * cw]);
            map.run_step(h, guide, &mut d)?;
            total += 1;
            let procs = |s: &CallStack| s.frames().iter().map(|f| f.proc).collect::<Vec<_>>();
            same += usize::from(procs(&teacher) == procs(&map));
        }
    }
    Ok((total > 0).then(|| same as f64 / total as f64))
}
