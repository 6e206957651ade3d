//! Recording a teacher's annotated demonstration: the teacher's program run through the
//! call-stack executor, one step at a time, with DART noise on the executed actions. Every
//! environment supplies only its teacher (a choice per frame in a state).

use rand::Rng;

use crate::domain::{Annotation, Decision, Hierarchy, Schema, StepSpec, Trace, TraceSpec};
use crate::learn::rollout::Episode;
use crate::policy::executor::{CallStack, Choice, Decider, Frame, Guide, StepOutcome};

/// The teacher as a decider, recording its decisions of a step for the annotation.
struct Recorder<'a, E, T> {
    env: &'a E,
    h: &'a Hierarchy,
    teacher: &'a mut T,
    decisions: Vec<Decision>,
}

impl<E, T> Decider for Recorder<'_, E, T>
where
    T: FnMut(&E, &Frame) -> anyhow::Result<Choice>,
{
    fn decide(&mut self, _: &CallStack, f: &Frame, _: &[bool]) -> anyhow::Result<Choice> {
        let choice = (self.teacher)(self.env, f)?;
        self.decisions
            .push(crate::policy::decision_of(self.h, f, choice));
        Ok(choice)
    }
}

/// The annotated demonstration of `teacher` (its choice for a frame in a state) on `env`,
/// through hierarchy `h` of `schema`.
///
/// DART (Laskey et al. 2017): at each step, with probability `noise`, the environment executes
/// a uniformly random action instead of the teacher's. The trace records the teacher's
/// *intended* action and decisions; the next observation is the one the *executed* action led
/// to. So the trace stays valid (its annotation replays through the executor, which never
/// looks at the environment) and a learner sees the states after a slip, each with the
/// teacher's action from there. A demonstration still running after `horizon` actions is cut
/// off there: every open frame returns (`usize::MAX`: never).
pub fn record<E: Episode>(
    env: &mut E,
    h: &Hierarchy,
    schema: &Schema,
    horizon: usize,
    noise: f64,
    rng: &mut impl Rng,
    mut teacher: impl FnMut(&E, &Frame) -> anyhow::Result<Choice>,
) -> Trace {
    let task = env.task();
    let mut stack = CallStack::new(h, &task, horizon);
    let mut steps = Vec::new();
    let mut annotation = Vec::new();
    loop {
        let observation = env.observation();
        if steps.len() == horizon {
            annotation.push(vec![Decision::Return; stack.frames().len()]);
            steps.push(StepSpec {
                observation,
                action: None,
                arg: None,
                value: None,
            });
            break;
        }
        let mut recorder = Recorder {
            env: &*env,
            h,
            teacher: &mut teacher,
            decisions: Vec::new(),
        };
        let outcome = stack
            .run_step(h, Guide::Free, &mut recorder)
            .expect("the teacher's program respects the hierarchy");
        annotation.push(recorder.decisions);
        match outcome {
            StepOutcome::Act { action, .. } => {
                steps.push(StepSpec {
                    observation,
                    action: Some(schema.action_name(action).to_string()),
                    arg: None,
                    value: None,
                });
                let executed = if noise > 0.0 && rng.random_bool(noise.min(1.0)) {
                    rng.random_range(0..schema.actions().len())
                } else {
                    action
                };
                env.act(executed, None);
            }
            StepOutcome::Finished => {
                steps.push(StepSpec {
                    observation,
                    action: None,
                    arg: None,
                    value: None,
                });
                break;
            }
        }
    }
    let spec = TraceSpec {
        task,
        steps,
        annotation: Some(Annotation { steps: annotation }.to_spec()),
    };
    Trace::parse(spec, schema).expect("the teacher's traces are valid")
}
