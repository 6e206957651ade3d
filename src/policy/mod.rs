//! Executing hierarchical policies: the call-stack executor (Algorithm 1) and what drives it.

pub mod executor;

use crate::domain::{Decision, FieldError, Hierarchy, Trace};
use executor::{CallStack, Choice, Decider, Frame, Guide, StepOutcome};

/// A choice of `frame`'s procedure as an annotation's decision (the callee by name).
pub fn decision_of(h: &Hierarchy, frame: &Frame, choice: Choice) -> Decision {
    match choice {
        Choice::Terminate => Decision::Return,
        Choice::Call { callee, arg } => Decision::Call {
            name: h
                .callee_name(h.procedure(frame.proc).callees[callee])
                .to_string(),
            arg,
        },
    }
}

/// Replays a trace's annotation through the executor and returns its decisions as choices,
/// one list per step. Fails, naming the decision, if the annotation does not fit the
/// hierarchy or the trace (a call the procedure cannot make, a wrong action, a stack that
/// does not empty at the end).
pub fn replay_annotation(h: &Hierarchy, trace: &Trace) -> Result<Vec<Vec<Choice>>, FieldError> {
    let ann = trace
        .annotation()
        .ok_or_else(|| FieldError::new("/annotation", "the trace has no annotation"))?;
    struct Replay<'a> {
        h: &'a Hierarchy,
        decisions: &'a [Decision],
        next: usize,
        t: usize,
        chosen: Vec<Choice>,
    }
    impl Decider for Replay<'_> {
        fn decide(&mut self, _: &CallStack, f: &Frame, mask: &[bool]) -> anyhow::Result<Choice> {
            let i = self.next;
            let Some(d) = self.decisions.get(i) else {
                anyhow::bail!(FieldError::new(
                    format!("/annotation/{}", self.t),
                    "the step's decisions end before it takes its action",
                ));
            };
            let p = self.h.procedure(f.proc);
            let choice = match d {
                Decision::Return => Choice::Terminate,
                Decision::Call { name, arg } => {
                    let c = p
                        .callees
                        .iter()
                        .position(|&c| self.h.callee_name(c) == name)
                        .ok_or_else(|| {
                            FieldError::new(
                                format!("/annotation/{}/{i}", self.t),
                                format!("procedure {:?} cannot call {name:?}", p.name),
                            )
                        })?;
                    Choice::Call {
                        callee: c,
                        arg: *arg,
                    }
                }
            };
            if !mask[choice.index()] {
                anyhow::bail!(FieldError::new(
                    format!("/annotation/{}/{i}", self.t),
                    format!(
                        "decision {d:?} of procedure {:?} is not allowed here",
                        p.name
                    ),
                ));
            }
            self.next += 1;
            self.chosen.push(choice);
            Ok(choice)
        }
    }
    let mut stack = CallStack::new(h, trace.task(), trace.len());
    let mut out = Vec::with_capacity(trace.len());
    for t in 0..trace.len() {
        let decisions = &ann.steps[t];
        let mut replay = Replay {
            h,
            decisions,
            next: 0,
            t,
            chosen: Vec::new(),
        };
        let outcome = stack
            .run_step(h, Guide::Observed(trace.action(t)), &mut replay)
            .map_err(|e| match e.downcast::<FieldError>() {
                Ok(fe) => fe,
                Err(e) => FieldError::new(format!("/annotation/{t}"), e.to_string()),
            })?;
        if replay.next != decisions.len() {
            return Err(FieldError::new(
                format!("/annotation/{t}/{}", replay.next),
                "decisions continue after the step's action",
            ));
        }
        let expected = trace.action(t);
        if outcome.action() != expected || (expected.is_none() && !stack.is_finished()) {
            return Err(FieldError::new(
                format!("/annotation/{t}"),
                "the decisions do not lead to the step's action",
            ));
        }
        if let StepOutcome::Act { arg, .. } = outcome {
            if arg != trace.action_arg(t) {
                return Err(FieldError::new(
                    format!("/annotation/{t}"),
                    "the decisions give the action another argument",
                ));
            }
        }
        out.push(replay.chosen);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::bubblesort;

    #[test]
    fn teacher_annotations_replay_and_force_the_observed_actions() {
        let h = bubblesort::hierarchy();
        for trace in bubblesort::generate(20, 11) {
            let choices = replay_annotation(&h, &trace).unwrap();
            assert_eq!(choices.len(), trace.len());
            assert!(choices
                .iter()
                .all(|c| c.len() <= h.max_decisions_per_step()));
        }
    }

    #[test]
    fn an_annotation_that_calls_the_wrong_procedure_is_rejected() {
        let h = bubblesort::hierarchy();
        let trace = bubblesort::generate(1, 5).pop().unwrap();
        let mut spec = trace.to_spec(&bubblesort::schema());
        let ann = spec.annotation.as_mut().unwrap();
        ann[0][0] = Some(crate::domain::DecisionSpec::Call("resetptr".into()));
        let bad = Trace::parse(spec, &bubblesort::schema()).unwrap();
        let e = replay_annotation(&h, &bad).unwrap_err();
        assert!(e.pointer.starts_with("/annotation/0"), "{e}");
    }

    #[test]
    fn a_handed_in_stack_whose_procedure_argument_is_not_one_hot_is_refused() {
        let schema: crate::domain::Schema = serde_json::from_value::<crate::domain::SchemaSpec>(
            serde_json::json!({"observation_dim": 1, "actions": ["a", "b"]}),
        )
        .unwrap()
        .try_into()
        .unwrap();
        let h = Hierarchy::new(
            serde_json::from_value(serde_json::json!({"root": "main", "procedures": [
                {"name": "main", "calls": ["go"]},
                {"name": "go", "calls": ["a", "b"], "arg_size": 3},
            ]}))
            .unwrap(),
            &schema,
        )
        .unwrap();
        let mut stack = CallStack::new(&h, &[], 10);
        let call = Choice::Call {
            callee: 0,
            arg: Some(2),
        };
        stack.apply(&h, call).unwrap();
        stack.validate(&h).unwrap();
        let json = serde_json::to_value(&stack).unwrap();
        assert_eq!(json["frames"][1]["arg"], serde_json::json!([0.0, 0.0, 1.0]));
        for bad in [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 1.0],
            [0.0, 0.5, 0.5],
            [0.0, 2.0, 0.0],
        ] {
            let mut tampered = json.clone();
            tampered["frames"][1]["arg"] = serde_json::json!(bad);
            let stack: CallStack = serde_json::from_value(tampered).unwrap();
            let e = stack.validate(&h).unwrap_err().to_string();
            assert!(
                e.contains("must be one-hot over its 3 values"),
                "{bad:?}: {e}"
            );
        }
    }

    #[test]
    fn posterior_masks_force_the_observed_action_and_keep_the_root_running() {
        let h = bubblesort::hierarchy();
        let stack = CallStack::new(&h, &[3.0], 100);
        let mut mask = Vec::new();
        // At the root with τ = 0, observing ptr2right: only "bubble" reaches it.
        stack.mask(&h, Guide::Observed(Some(3)), &mut mask);
        assert_eq!(mask, vec![false, true, false]);
        // Observing ptr1left: only resetptr reaches it.
        stack.mask(&h, Guide::Observed(Some(0)), &mut mask);
        assert_eq!(mask, vec![false, false, true]);
        // The generator may call either, but not return at τ = 0.
        stack.mask(&h, Guide::Free, &mut mask);
        assert_eq!(mask, vec![false, true, true]);
        // At the final step only termination.
        stack.mask(&h, Guide::Observed(None), &mut mask);
        assert_eq!(mask, vec![true, false, false]);
    }
}
