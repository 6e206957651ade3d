//! A trained HVIL policy serving rollouts: the generator's PHPs deciding greedily on the call
//! stack, and the posterior's structure recovery on annotated traces.

use anyhow::{bail, Context, Result};

use super::model::{CpuHvil, HvilConfig, HvilModel, Packed};
use super::sampling::PhpDecider;
use crate::domain::{Annotation, Decision, Hierarchy, Trace};
use crate::learn::algorithm::{ModelInput, ServedModel};
use crate::learn::api::{RolloutState, StepResult, MAX_ROLLOUT_STEPS};
use crate::policy::executor::{
    CallStack, Choice, Decider, Frame, Guide, RecordedDecision, Recording, StepOutcome,
};

pub(super) struct ServedHvil {
    hierarchy: Hierarchy,
    cpu: CpuHvil,
}

impl ServedHvil {
    pub(super) fn load(input: ModelInput<'_>) -> Result<ServedHvil> {
        let spec = input
            .hierarchy
            .cloned()
            .context("an HVIL policy needs its hierarchy")?;
        let hierarchy =
            Hierarchy::new(spec, input.schema).map_err(|e| anyhow::anyhow!("hierarchy: {e}"))?;
        let mc: HvilConfig = serde_json::from_value(input.model.clone())?;
        let m = HvilModel::for_schema(mc, hierarchy.clone(), input.schema, input.vb)?;
        Ok(ServedHvil {
            cpu: m.to_cpu()?,
            hierarchy,
        })
    }
}

impl ServedHvil {
    /// Runs the posterior's most likely call stack through `trace`'s actions, deciding greedily
    /// decision by decision; after each action step `t`, calls `each(t, stack, decisions of
    /// the step)`. Returns the stack before the final (termination) step.
    fn posterior_map(
        &self,
        trace: &Trace,
        mut each: impl FnMut(usize, &CallStack, &[RecordedDecision]) -> Result<()>,
    ) -> Result<CallStack> {
        let (h, cpu) = (&self.hierarchy, &self.cpu);
        let packed = Packed::new(&[trace], h);
        let ctx = cpu.context(&packed.lstm_inputs, &packed.seqs);
        let cw = ctx.len() / trace.len();
        let mut stack = CallStack::new(h, trace.task(), trace.len());
        let mut decided = Vec::new();
        for t in 0..trace.len() - 1 {
            let mut d = PhpDecider::new(h, &cpu.posterior, &ctx[t * cw..(t + 1) * cw]);
            d.action_arg = trace.action_arg(t);
            decided.clear();
            let mut rec = Recording {
                inner: d,
                out: &mut decided,
            };
            stack.run_step(h, Guide::Observed(trace.action(t)), &mut rec)?;
            each(t, &stack, &decided)?;
        }
        Ok(stack)
    }

    /// The value of the continuous action `choice` took in `frame` on `observation`.
    fn value(
        &self,
        frame: &Frame,
        choice: &Choice,
        observation: &[f32],
        noise: Option<&mut dyn rand::RngCore>,
    ) -> Result<Vec<f32>> {
        let mut x = Vec::new();
        crate::policy::executor::push_frame_features(&self.hierarchy, frame, &mut x);
        match self.cpu.generator_encoders.len() {
            0 => x.extend_from_slice(observation),
            1 => x.extend(self.cpu.generator_encoders[0].embed(observation)),
            _ => x.extend(
                self.cpu.generator_encoders[self.cpu.encoder_of[frame.proc]].embed(observation),
            ),
        }
        let Choice::Call { callee, .. } = *choice else {
            bail!("a termination takes no value");
        };
        self.cpu.generator[frame.proc]
            .value(&x, callee, noise)
            .context("the procedure has no value head for its continuous callee")
    }
}

impl ServedModel for ServedHvil {
    fn hierarchy(&self) -> Option<&Hierarchy> {
        Some(&self.hierarchy)
    }

    fn start(&self, task: &[f32]) -> RolloutState {
        RolloutState::Stack {
            stack: CallStack::new(&self.hierarchy, task, MAX_ROLLOUT_STEPS),
        }
    }

    fn check_state(&self, state: &RolloutState) -> Result<()> {
        match state {
            RolloutState::Stack { stack } => stack.validate(&self.hierarchy),
            _ => bail!("the state is of another kind of policy"),
        }
    }

    fn step(
        &self,
        state: &mut RolloutState,
        observation: &[f32],
        record: Option<&mut Vec<RecordedDecision>>,
        noise: Option<&mut dyn rand::RngCore>,
    ) -> Result<StepResult> {
        let RolloutState::Stack { stack } = state else {
            bail!("the state is of another kind of policy");
        };
        let h = &self.hierarchy;
        if stack.is_finished() {
            bail!("the episode is over: the policy has terminated");
        }
        let d = PhpDecider::generator(h, &self.cpu, observation);
        // The decisions are recorded in any case: a continuous action's value is drawn in the
        // frame that took it, as it was before the action.
        let mut own = Vec::new();
        let out = record.unwrap_or(&mut own);
        let from = out.len();
        let outcome = stack.run_step(
            h,
            Guide::Free,
            &mut Recording {
                inner: d,
                out: &mut *out,
            },
        )?;
        let (action, arg) = match outcome {
            StepOutcome::Act { action, arg } => (Some(action), arg),
            StepOutcome::Finished => (None, None),
        };
        let value = match (action, out[from..].last()) {
            (Some(a), Some(last)) if h.action_value(a).is_some() => {
                Some(self.value(&last.frame, &last.choice, observation, noise)?)
            }
            _ => None,
        };
        Ok(StepResult {
            action,
            arg,
            value,
            done: stack.is_finished(),
            stack: stack.names(h),
        })
    }

    /// Fraction of action steps of the annotated traces at which the posterior's MAP call
    /// stack equals the teacher's, frame by frame; `None` if no trace is annotated.
    fn structure_recovery(&self, traces: &[Trace]) -> Result<Option<f64>> {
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
        let h = &self.hierarchy;
        let (mut same, mut total) = (0usize, 0usize);
        for trace in traces.iter().filter(|t| t.annotation().is_some()) {
            let choices =
                crate::policy::replay_annotation(h, trace).map_err(|e| anyhow::anyhow!("{e}"))?;
            let mut teacher = CallStack::new(h, trace.task(), trace.len());
            self.posterior_map(trace, |t, map, _| {
                teacher.run_step(
                    h,
                    Guide::Observed(trace.action(t)),
                    &mut Fixed(&choices[t], 0),
                )?;
                total += 1;
                // Whole frames: the procedures, their arguments, step counts and last callees.
                // (Procedures and arguments alone would count a procedure that returns and is
                // called again the same as one that goes on: in BubbleSort, `bstep` looping
                // over `rshift` instead of returning to `bubble` after each comparison.)
                same += usize::from(teacher.frames() == map.frames());
                Ok(())
            })?;
        }
        Ok((total > 0).then(|| same as f64 / total as f64))
    }

    fn impute(&self, trace: &Trace) -> Result<Option<Annotation>> {
        let h = &self.hierarchy;
        let mut steps = Vec::with_capacity(trace.len());
        let map = self.posterior_map(trace, |_, _, decided| {
            steps.push(
                decided
                    .iter()
                    .map(|r| crate::policy::decision_of(h, &r.frame, r.choice))
                    .collect(),
            );
            Ok(())
        })?;
        // The final step: every frame still open returns (the posterior's only choice there).
        steps.push(vec![Decision::Return; map.frames().len()]);
        Ok(Some(Annotation { steps }))
    }
}
