//! BubbleSort, exactly as the HVIL authors defined it (see `shared/DESIGN.md`).
//!
//! An array of `n ~ U{2..9}` digits and two 1-based pointers clamped to `[1, n]`. The teacher is
//! a hierarchical program run through the same call-stack executor as every learned policy, so
//! the annotation it writes is exactly the sequence of decisions that executor replays.

use rand::{Rng, SeedableRng};

use crate::domain::{
    ActionSpec, Annotation, Decision, Hierarchy, HierarchySpec, ProcedureSpec, Schema, StepSpec,
    Trace, TraceSpec,
};
use crate::policy::executor::{CallStack, Choice, Decider, Frame, Guide, StepOutcome};

pub const ACTIONS: [&str; 5] = ["ptr1left", "ptr1right", "ptr2left", "ptr2right", "swap"];
pub const OBSERVATION_DIM: usize = 22;
pub const MIN_LEN: usize = 2;
pub const MAX_LEN: usize = 9;

pub fn schema() -> Schema {
    Schema::new(
        OBSERVATION_DIM,
        ACTIONS
            .iter()
            .map(|a| ActionSpec {
                name: a.to_string(),
                arg_choices: 0,
            })
            .collect(),
        1,
    )
    .expect("the BubbleSort schema is valid")
}

/// The authors' 6-procedure, 4-level skeleton.
pub fn hierarchy_spec() -> HierarchySpec {
    let p = |name: &str, calls: &[&str], clocked: bool| ProcedureSpec {
        name: name.into(),
        calls: calls.iter().map(|c| c.to_string()).collect(),
        clocked,
        arg_size: 0,
    };
    HierarchySpec {
        root: "bubblesort".into(),
        procedures: vec![
            p("bubblesort", &["bubble", "resetptr"], true),
            p("bubble", &["ptr2right", "bstep"], false),
            p("resetptr", &["lshift"], false),
            p("bstep", &["swap", "rshift"], false),
            p("lshift", &["ptr1left", "ptr2left"], true),
            p("rshift", &["ptr1right", "ptr2right"], true),
        ],
    }
}

pub fn hierarchy() -> Hierarchy {
    Hierarchy::new(hierarchy_spec(), &schema()).expect("the BubbleSort hierarchy is valid")
}

/// Trace length in steps, the final termination included: `(n−1)(4n−3) + inversions + 1`.
pub fn trace_len(values: &[u8]) -> usize {
    let n = values.len();
    (n - 1) * (4 * n - 3) + inversions(values) + 1
}

pub fn inversions(values: &[u8]) -> usize {
    (0..values.len())
        .flat_map(|i| (i + 1..values.len()).map(move |j| (i, j)))
        .filter(|&(i, j)| values[i] > values[j])
        .count()
}

/// The environment state: the array and the two pointers (0-based here).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Env {
    pub values: Vec<u8>,
    pub p1: usize,
    pub p2: usize,
}

impl Env {
    pub fn new(values: Vec<u8>) -> Self {
        assert!(!values.is_empty() && values.iter().all(|&v| v < 10));
        Env {
            values,
            p1: 0,
            p2: 0,
        }
    }

    /// A random instance: `n ~ U{2..9}`, values `U{0..9}`.
    pub fn random(rng: &mut impl Rng) -> Self {
        let n = rng.random_range(MIN_LEN..=MAX_LEN);
        Env::new((0..n).map(|_| rng.random_range(0..10u8)).collect())
    }

    pub fn len(&self) -> usize {
        self.values.len()
    }
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }
    /// The task argument handed to the root: `[n]`.
    pub fn task(&self) -> Vec<f32> {
        vec![self.len() as f32]
    }
    fn at_end(&self, p: usize) -> bool {
        p == 0 || p + 1 == self.len()
    }
    pub fn both_at_ends(&self) -> bool {
        self.at_end(self.p1) && self.at_end(self.p2)
    }

    /// `onehot(a[p1]) ‖ end(p1) ‖ onehot(a[p2]) ‖ end(p2)`.
    pub fn observation(&self) -> [f32; OBSERVATION_DIM] {
        let mut o = [0.0; OBSERVATION_DIM];
        o[self.values[self.p1] as usize] = 1.0;
        o[10] = f32::from(u8::from(self.at_end(self.p1)));
        o[11 + self.values[self.p2] as usize] = 1.0;
        o[21] = f32::from(u8::from(self.at_end(self.p2)));
        o
    }

    /// Applies action `a` (an index into [`ACTIONS`]).
    pub fn act(&mut self, a: usize) {
        let last = self.len() - 1;
        match a {
            0 => self.p1 = self.p1.saturating_sub(1),
            1 => self.p1 = (self.p1 + 1).min(last),
            2 => self.p2 = self.p2.saturating_sub(1),
            3 => self.p2 = (self.p2 + 1).min(last),
            4 => self.values.swap(self.p1, self.p2),
            _ => panic!("BubbleSort has 5 actions, not {}", a + 1),
        }
    }

    pub fn is_sorted(&self) -> bool {
        self.values.windows(2).all(|w| w[0] <= w[1])
    }
}

/// The teacher's hierarchical program, one decision at a time.
struct Teacher<'a> {
    env: &'a Env,
    h: &'a Hierarchy,
    /// Decisions of the current step, for the annotation.
    decisions: Vec<Decision>,
}

impl Decider for Teacher<'_> {
    fn decide(&mut self, _stack: &CallStack, f: &Frame, _mask: &[bool]) -> anyhow::Result<Choice> {
        let env = self.env;
        let name = self.h.procedure(f.proc).name.as_str();
        let call = |callee: usize| Choice::Call { callee, arg: None };
        let choice = match name {
            // Alternate bubble, resetptr until the counter reaches 2n − 2.
            "bubblesort" => {
                if f.tau as usize >= 2 * env.len() - 2 {
                    Choice::Terminate
                } else {
                    call(f.tau as usize % 2)
                }
            }
            // ptr2right, then bstep until both pointers are at an end (at least once).
            "bubble" => match f.tau {
                0 => call(0),
                1 => call(1),
                _ if env.both_at_ends() => Choice::Terminate,
                _ => call(1),
            },
            // lshift until both pointers are at an end (at least once).
            "resetptr" => {
                if f.tau >= 1 && env.both_at_ends() {
                    Choice::Terminate
                } else {
                    call(0)
                }
            }
            // swap if out of order, then rshift, then return.
            "bstep" => match f.last {
                None if env.values[env.p1] > env.values[env.p2] => call(0),
                None | Some(0) => call(1),
                Some(_) => Choice::Terminate,
            },
            // Move p1, then p2, then return.
            "lshift" | "rshift" => match f.tau {
                0 => call(0),
                1 => call(1),
                _ => Choice::Terminate,
            },
            other => anyhow::bail!("the BubbleSort teacher has no procedure {other:?}"),
        };
        self.decisions.push(match choice {
            Choice::Terminate => Decision::Return,
            Choice::Call { callee, arg } => Decision::Call {
                name: self
                    .h
                    .callee_name(self.h.procedure(f.proc).callees[callee])
                    .to_string(),
                arg,
            },
        });
        Ok(choice)
    }
}

/// Runs the teacher on `env` and returns its annotated demonstration.
pub fn demonstrate(mut env: Env) -> Trace {
    let h = hierarchy();
    let schema = schema();
    let mut stack = CallStack::new(&h, &env.task(), usize::MAX);
    let mut steps = Vec::new();
    let mut annotation = Vec::new();
    let task = env.task();
    loop {
        let observation = env.observation().to_vec();
        let mut teacher = Teacher {
            env: &env,
            h: &h,
            decisions: Vec::new(),
        };
        let outcome = stack
            .run_step(&h, Guide::Free, &mut teacher)
            .expect("the teacher's program respects the hierarchy");
        annotation.push(teacher.decisions);
        match outcome {
            StepOutcome::Act { action, .. } => {
                steps.push(StepSpec {
                    observation,
                    action: Some(ACTIONS[action].to_string()),
                    arg: None,
                });
                env.act(action);
            }
            StepOutcome::Finished => {
                steps.push(StepSpec {
                    observation,
                    action: None,
                    arg: None,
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
    Trace::parse(spec, &schema).expect("the teacher's traces are valid")
}

/// `count` annotated teacher demonstrations on random instances drawn from `seed`.
pub fn generate(count: usize, seed: u64) -> Vec<Trace> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    (0..count)
        .map(|_| demonstrate(Env::random(&mut rng)))
        .collect()
}

/// The array the teacher ends with when it sorts `values`.
#[cfg(test)]
fn run_teacher_to_end(values: Vec<u8>) -> (Trace, Env) {
    let trace = demonstrate(Env::new(values.clone()));
    let mut env = Env::new(values);
    for &a in trace.actions() {
        env.act(a);
    }
    (trace, env)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn teacher_traces_have_the_papers_length_and_end_sorted() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for _ in 0..300 {
            let env = Env::random(&mut rng);
            let values = env.values.clone();
            let (trace, end) = run_teacher_to_end(values.clone());
            assert_eq!(trace.len(), trace_len(&values), "values {values:?}");
            assert!(end.is_sorted(), "{values:?} → {:?}", end.values);
        }
    }

    #[test]
    fn the_longest_traces_are_265_to_301_steps() {
        assert_eq!(trace_len(&[0; 9]), 265);
        assert_eq!(trace_len(&[9, 8, 7, 6, 5, 4, 3, 2, 1]), 301);
        assert_eq!(
            run_teacher_to_end(vec![9, 8, 7, 6, 5, 4, 3, 2, 1]).0.len(),
            301
        );
    }

    #[test]
    fn observations_show_values_and_end_flags() {
        let mut env = Env::new(vec![3, 1, 2]);
        let o = env.observation();
        assert_eq!((o[3], o[10], o[14], o[21]), (1.0, 1.0, 1.0, 1.0));
        env.act(3);
        let o = env.observation();
        assert_eq!((o[11 + 1], o[21]), (1.0, 0.0));
    }

    #[test]
    fn the_annotation_replays_through_the_executor() {
        let trace = generate(1, 3).pop().unwrap();
        let ann = trace.annotation().unwrap();
        assert_eq!(ann.steps.len(), trace.len());
        assert!(ann
            .steps
            .last()
            .unwrap()
            .iter()
            .all(|d| *d == Decision::Return));
        assert_eq!(
            ann.steps.last().unwrap().len(),
            3,
            "lshift, resetptr and the root return"
        );
    }
}
