//! BubbleSort, exactly as the HVIL authors defined it (see `shared/DESIGN.md`).
//!
//! An array of `n ~ U{2..9}` digits and two 1-based pointers clamped to `[1, n]`. The teacher is
//! a hierarchical program run through the same call-stack executor as every learned policy, so
//! the annotation it writes is exactly the sequence of decisions that executor replays.

use rand::{Rng, SeedableRng};

use crate::domain::ActionId;
use crate::domain::{
    ActionSpec, Hierarchy, HierarchySpec, OrdinalSpec, ProcedureSpec, Schema, Trace,
};
use crate::learn::rollout::{DecisionRef, Episode, Expert, Rollout, Segment};
use crate::policy::executor::{CallStack, Choice, Event, Frame};

pub const ACTIONS: [&str; 5] = ["ptr1left", "ptr1right", "ptr2left", "ptr2right", "swap"];
pub const OBSERVATION_DIM: usize = 22;
pub const MIN_LEN: usize = 2;
pub const MAX_LEN: usize = 9;

/// The schema, which declares the task's invariance: the digits under the two pointers
/// matter only through their order (`bstep` swaps when `a[p1] > a[p2]`), so training adds
/// images of each demonstration with its digits relabelled in order (see
/// [`crate::learn::invariance`]).
pub fn schema() -> Schema {
    Schema::new(
        OBSERVATION_DIM,
        ACTIONS.iter().map(|a| ActionSpec::named(*a)).collect(),
        1,
    )
    .and_then(|s| {
        s.with_ordinal(OrdinalSpec {
            size: 10,
            blocks: vec![0, 11],
        })
    })
    .expect("the BubbleSort schema is valid")
}

/// The authors' 6-procedure, 4-level skeleton.
pub fn hierarchy_spec() -> HierarchySpec {
    let p = |name: &str, calls: &[&str], clocked: bool| ProcedureSpec {
        name: name.into(),
        calls: calls.iter().map(|c| c.to_string()).collect(),
        clocked,
        sees_last_call: true,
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

/// The teacher's decision for frame `f` in state `env`. Reactive on `(env, frame)`, so it can
/// answer for any frame of any stack — the learner's too, which is how it labels rollouts.
pub fn teacher_choice(env: &Env, h: &Hierarchy, f: &Frame) -> anyhow::Result<Choice> {
    let name = h.procedure(f.proc).name.as_str();
    let call = |callee: usize| Choice::Call { callee, arg: None };
    Ok(match name {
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
    })
}

/// Runs the teacher on `env` and returns its annotated demonstration.
pub fn demonstrate(env: Env) -> Trace {
    demonstrate_noisy(env, 0.0, &mut rand::rngs::StdRng::seed_from_u64(0))
}

/// The teacher's demonstration on `env` with DART noise `noise` (see [`super::demo::record`]).
pub fn demonstrate_noisy(mut env: Env, noise: f64, rng: &mut impl Rng) -> Trace {
    let h = hierarchy();
    super::demo::record(&mut env, &h, &schema(), usize::MAX, noise, rng, |env, f| {
        teacher_choice(env, &h, f)
    })
}

/// `count` annotated teacher demonstrations on random instances drawn from `seed`.
pub fn generate(count: usize, seed: u64) -> Vec<Trace> {
    generate_noisy(count, seed, 0.0)
}

/// As [`generate`], with DART noise `noise` (see [`demonstrate_noisy`]). The instances are
/// the same as [`generate`]'s for the same seed; the noise has its own stream.
pub fn generate_noisy(count: usize, seed: u64, noise: f64) -> Vec<Trace> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut noise_rng = rand::rngs::StdRng::seed_from_u64(seed ^ 0xDA27_DA27);
    (0..count)
        .map(|_| demonstrate_noisy(Env::random(&mut rng), noise, &mut noise_rng))
        .collect()
}

impl Episode for Env {
    fn task(&self) -> Vec<f32> {
        Env::task(self)
    }
    fn observation(&self) -> Vec<f32> {
        Env::observation(self).to_vec()
    }
    fn act(&mut self, action: ActionId, _arg: Option<u32>) {
        Env::act(self, action)
    }
}

/// The built-in teacher as a judge of a learner's rollout on instance `start`.
///
/// - `label`: [`teacher_choice`] for the learner's frame, in the state the learner was in.
/// - `inspect_full`: the learner terminated by itself and the array is sorted.
/// - `inspect_low` for subgoal `g` (`bubble` or `resetptr`): control came back to the root, and
///   the segment ended in exactly the state (array and both pointers) the teacher's own `g`
///   reaches from the segment's first state. For `bubble`: the pass carried the largest value
///   not yet in place to its place and left both pointers at the end; for `resetptr`: both
///   pointers back at the start, the array untouched.
pub struct Judge {
    pub start: Env,
    h: Hierarchy,
}

impl Judge {
    pub fn new(start: Env) -> Judge {
        Judge {
            start,
            h: hierarchy(),
        }
    }

    /// The state before each step, and after the last.
    fn states(&self, rollout: &Rollout) -> Vec<Env> {
        let mut env = self.start.clone();
        let mut out = vec![env.clone()];
        for s in &rollout.steps {
            if let Some(a) = s.action {
                env.act(a);
            }
            out.push(env.clone());
        }
        out
    }

    /// Where the teacher's own run of root callee `callee` from `env` ends.
    fn teacher_subgoal(&self, mut env: Env, callee: usize) -> Option<Env> {
        let h = &self.h;
        let mut stack = CallStack::new(h, &env.task(), usize::MAX);
        stack.apply(h, Choice::Call { callee, arg: None }).ok()?;
        // Generous: a pass over 9 values takes 34 steps.
        for _ in 0..10_000 {
            if stack.frames().len() == 1 {
                return Some(env);
            }
            let top = stack.top()?.clone();
            let choice = teacher_choice(&env, h, &top).ok()?;
            if let Event::Acted { action, .. } = stack.apply(h, choice).ok()? {
                env.act(action);
            }
        }
        None
    }
}

impl Expert for Judge {
    fn label(&self, rollout: &Rollout, at: DecisionRef) -> Choice {
        let env = &self.states(rollout)[at.step];
        let frame = &rollout.steps[at.step].decisions[at.decision].frame;
        teacher_choice(env, &self.h, frame).expect("a BubbleSort frame")
    }
    fn inspect_full(&self, rollout: &Rollout) -> bool {
        rollout.terminated && self.states(rollout).last().is_some_and(Env::is_sorted)
    }
    fn inspect_low(&self, rollout: &Rollout, segment: &Segment) -> bool {
        let Some(end) = segment.returned_at else {
            return false;
        };
        let states = self.states(rollout);
        let start = states[segment.root.step].clone();
        self.teacher_subgoal(start, segment.callee).as_ref() == Some(&states[end])
    }
}

/// Random instances with the built-in teacher, for the interactive drivers.
#[derive(Clone)]
pub struct Teaching {
    rng: rand::rngs::StdRng,
}

impl Teaching {
    pub fn new(seed: u64) -> Teaching {
        Teaching {
            rng: rand::rngs::StdRng::seed_from_u64(seed),
        }
    }
}

impl crate::learn::rollout::Teaching for Teaching {
    fn instance(&mut self) -> (Box<dyn Episode>, Box<dyn Expert>, usize) {
        let env = Env::random(&mut self.rng);
        // A rollout longer than the teacher's own cannot be right: cut it there.
        let horizon = trace_len(&env.values);
        (Box::new(env.clone()), Box::new(Judge::new(env)), horizon)
    }
    fn demonstrate(&mut self) -> Trace {
        demonstrate(Env::random(&mut self.rng))
    }
}

/// BubbleSort in the registry ([`crate::envs::get`]`("bubblesort")`).
pub struct BubbleSort;

impl super::Environment for BubbleSort {
    fn name(&self) -> &'static str {
        "bubblesort"
    }
    fn title(&self) -> &'static str {
        "BubbleSort"
    }
    fn goal_reached(&self) -> &'static str {
        "sorted"
    }
    fn schema(&self) -> Schema {
        schema()
    }
    fn hierarchy_spec(&self) -> HierarchySpec {
        hierarchy_spec()
    }
    fn hierarchy(&self) -> Hierarchy {
        hierarchy()
    }
    fn generate(&self, count: usize, seed: u64, noise: f64) -> Vec<Trace> {
        generate_noisy(count, seed, noise)
    }
    fn teaching(&self, seed: u64) -> Box<dyn crate::learn::rollout::Teaching> {
        Box::new(Teaching::new(seed))
    }
    fn instances(&self, count: usize, seed: u64) -> Vec<super::Instance> {
        // The instance stream of `generate_noisy`.
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        (0..count)
            .map(|_| {
                let env = Env::random(&mut rng);
                super::Instance {
                    episode: Box::new(env.clone()),
                    demonstration: demonstrate(env.clone()),
                    judge: Box::new(Judge::new(env)),
                }
            })
            .collect()
    }
    fn episodes(&self, seed: u64) -> super::Episodes<'_> {
        // The instance stream of `instances`, without its demonstrations and judges.
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        Box::new(std::iter::repeat_with(move || {
            Box::new(Env::random(&mut rng)) as Box<dyn Episode + Send>
        }))
    }
    fn dashboard_module(&self) -> Option<&'static str> {
        Some(include_str!("bubblesort.js"))
    }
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
pub(crate) mod tests {
    use super::*;
    use crate::domain::Decision;
    use crate::policy::executor::{Decider, Guide, StepOutcome};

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
    fn a_demonstration_with_its_digits_relabelled_is_the_teachers_demonstration_of_the_relabelled_array(
    ) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let mut moved = 0;
        for _ in 0..200 {
            let env = Env::random(&mut rng);
            let trace = demonstrate(env.clone());
            let image =
                crate::learn::invariance::relabel(&trace, schema().ordinal().unwrap(), &mut rng);
            // Read the relabelling off the observations: between them the pointers see every
            // element, so each value's image is where its one-hot went.
            let mut map = [None; 10];
            for (o, i) in trace
                .observations()
                .chunks_exact(OBSERVATION_DIM)
                .zip(image.observations().chunks_exact(OBSERVATION_DIM))
            {
                let digit = |o: &[f32]| o.iter().position(|&x| x == 1.0).unwrap();
                map[digit(&o[..10])] = Some(digit(&i[..10]) as u8);
                map[digit(&o[11..21])] = Some(digit(&i[11..21]) as u8);
            }
            let values: Vec<u8> = env
                .values
                .iter()
                .map(|&v| map[v as usize].unwrap())
                .collect();
            for (i, j) in (0..values.len()).flat_map(|i| (0..values.len()).map(move |j| (i, j))) {
                assert_eq!(values[i].cmp(&values[j]), env.values[i].cmp(&env.values[j]));
            }
            moved += usize::from(values != env.values);
            assert_eq!(image, demonstrate(Env::new(values)), "{:?}", env.values);
        }
        assert!(moved > 150, "only {moved} of 200 arrays were relabelled");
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

    use crate::learn::feedback::{dagger_feedback, hg_dagger_feedback, Feedback};
    use crate::learn::rollout::RolloutStep;
    use crate::policy::executor::Recording;

    /// The teacher, or a teacher whose `bstep` never swaps, as a decider.
    struct Acting<'a> {
        env: &'a Env,
        h: &'a Hierarchy,
        never_swap: bool,
    }
    impl Decider for Acting<'_> {
        fn decide(&mut self, _: &CallStack, f: &Frame, _: &[bool]) -> anyhow::Result<Choice> {
            let c = teacher_choice(self.env, self.h, f)?;
            let swap = Choice::Call {
                callee: 0,
                arg: None,
            };
            Ok(
                if self.never_swap && self.h.procedure(f.proc).name == "bstep" && c == swap {
                    Choice::Call {
                        callee: 1,
                        arg: None,
                    }
                } else {
                    c
                },
            )
        }
    }

    /// A learner's rollout, with the teacher (or its buggy twin) as the learner.
    pub(crate) fn rollout_of(values: &[u8], never_swap: bool) -> Rollout {
        let h = hierarchy();
        let mut env = Env::new(values.to_vec());
        let mut stack = CallStack::new(&h, &env.task(), 1_000);
        let mut steps = Vec::new();
        loop {
            let observation = env.observation().to_vec();
            let mut decisions = Vec::new();
            let inner = Acting {
                env: &env,
                h: &h,
                never_swap,
            };
            let outcome = stack
                .run_step(
                    &h,
                    Guide::Free,
                    &mut Recording {
                        inner,
                        out: &mut decisions,
                    },
                )
                .unwrap();
            steps.push(RolloutStep {
                observation,
                action: outcome.action(),
                decisions,
                value: None,
            });
            match outcome {
                StepOutcome::Act { action, .. } => env.act(action),
                StepOutcome::Finished => break,
            }
        }
        Rollout {
            task: vec![values.len() as f32],
            steps,
            terminated: true,
        }
    }

    #[test]
    fn the_teachers_own_rollout_passes_every_inspection_and_every_label_agrees() {
        let values = [4, 2, 7, 1];
        let r = rollout_of(&values, false);
        let judge = Judge::new(Env::new(values.to_vec()));
        assert_eq!(
            hg_dagger_feedback(&judge, &r),
            vec![Feedback::FullInspection { passed: true }]
        );
        assert_eq!(r.segments().len(), 2 * values.len() - 2);
        assert!(r.segments().iter().all(|s| judge.inspect_low(&r, s)));
        let fb = dagger_feedback(&judge, &r);
        assert_eq!(fb[0].cost() as usize, r.decisions().count());
        assert!(fb[0]
            .labels()
            .iter()
            .all(|l| r.decision(l.at).unwrap().choice == l.choice));
    }

    #[test]
    fn a_bstep_that_never_swaps_fails_its_first_pass_and_gets_low_level_labels_there() {
        let values = [3, 1, 2];
        let h = hierarchy();
        let r = rollout_of(&values, true);
        let judge = Judge::new(Env::new(values.to_vec()));
        let fb = hg_dagger_feedback(&judge, &r);
        assert_eq!(fb[0], Feedback::FullInspection { passed: false });
        // The root only counts passes, so every high-level label agrees with the learner...
        let Feedback::HighLevelLabels { labels } = &fb[1] else {
            panic!("{fb:?}")
        };
        assert_eq!(labels.len(), 2 * values.len() - 1);
        assert!(labels
            .iter()
            .all(|l| r.decision(l.at).unwrap().choice == l.choice));
        // ...and the first bubble pass, which should have swapped 3 and 1, fails inspection.
        assert_eq!(
            fb[2],
            Feedback::LowLevelInspection {
                segment: 0,
                passed: false
            }
        );
        let Feedback::LowLevelLabels { segment: 0, labels } = &fb[3] else {
            panic!("{fb:?}")
        };
        let corrections: Vec<_> = labels
            .iter()
            .filter(|l| r.decision(l.at).unwrap().choice != l.choice)
            .map(|l| {
                let d = r.decision(l.at).unwrap();
                crate::learn::feedback::choice_name(&h, &d.frame, l.choice)
            })
            .collect();
        assert_eq!(corrections, vec![Some("swap")]);
        assert_eq!(fb.len(), 4, "labelling stops at the first failed segment");
    }

    #[test]
    fn feedback_that_labels_the_wrong_decisions_is_rejected_with_a_pointer() {
        let h = hierarchy();
        let r = rollout_of(&[2, 1], false);
        let judge = Judge::new(Env::new(vec![2, 1]));
        let below_root = r.decisions().find(|(_, d)| d.depth > 0).unwrap().0;
        let bad = Feedback::HighLevelLabels {
            labels: vec![crate::learn::feedback::Label {
                at: below_root,
                choice: judge.label(&r, below_root),
            }],
        };
        assert_eq!(
            bad.validate(&r, &h).unwrap_err().pointer,
            "/labels/0/decision"
        );
        let fb = Feedback::LowLevelInspection {
            segment: 99,
            passed: true,
        };
        assert_eq!(fb.validate(&r, &h).unwrap_err().pointer, "/segment");
        for f in dagger_feedback(&judge, &r) {
            f.validate(&r, &h).unwrap();
        }
    }

    #[test]
    fn dart_traces_keep_the_teachers_intended_actions_and_replay() {
        let h = hierarchy();
        assert_eq!(generate_noisy(5, 3, 0.0), generate(5, 3));
        let noisy = generate_noisy(30, 3, 0.3);
        let clean = generate(30, 3);
        let mut differ = 0;
        for (n, c) in noisy.iter().zip(&clean) {
            crate::policy::replay_annotation(&h, n).unwrap();
            differ += usize::from(n.observations() != c.observations());
        }
        assert!(differ > 20, "only {differ} of 30 traces saw a slip");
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
