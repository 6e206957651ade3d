//! The interactive-imitation drivers `hilt experiment interactive` runs: rounds of rollouts, the
//! teacher's feedback as each method asks for it (h-BC, flat DAgger, hg-DAgger), aggregation
//! and warm retrains of an HVIL policy.

use anyhow::bail;
use serde::{Deserialize, Serialize};

use crate::domain::{Callee, Decision, Hierarchy, Schema, Trace};
use crate::learn::feedback::{
    aggregate, dagger_feedback, dagger_feedback_once_per_state, demonstration_cost,
    hg_dagger_feedback, Cost, Feedback, Label, LabelledRollout,
};
use crate::learn::rollout::{Expert, Rollout, Teaching};
use crate::learn::{
    self, Algorithm, NoObserver, Policy, PolicyArtifact, TrainConfig, TrainRequest, TrainResult,
};
use crate::policy::executor::Choice;

/// How a round spends the teacher's effort.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Hierarchical behaviour cloning: more annotated demonstrations each round.
    HBc,
    /// Flat DAgger: every decision of every rollout labelled.
    Dagger,
    /// Hierarchically guided DAgger (Le et al.'s Algorithm 2, as the paper writes it).
    HgDagger,
    /// hg-DAgger with the labelling rule of Le et al.'s code ([`authors_hg_dagger_feedback`]).
    HgDaggerAuthors,
}

impl Method {
    pub fn name(&self) -> &'static str {
        match self {
            Method::HBc => "h-bc",
            Method::Dagger => "dagger",
            Method::HgDagger => "hg-dagger",
            Method::HgDaggerAuthors => "hg-dagger-authors",
        }
    }
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        [
            Method::HBc,
            Method::Dagger,
            Method::HgDagger,
            Method::HgDaggerAuthors,
        ]
        .into_iter()
        .find(|m| m.name() == s)
        .ok_or_else(|| {
            format!("unknown method {s:?} (expected h-bc, dagger, hg-dagger or hg-dagger-authors)")
        })
    }
}

/// Feedback on one rollout of a policy in `h`, as a driver's method asks for it; flat DAgger
/// asks once per state when `once_per_state` ([`dagger_feedback_once_per_state`]).
pub fn feedback(
    method: Method,
    expert: &dyn Expert,
    rollout: &Rollout,
    h: &Hierarchy,
    once_per_state: bool,
) -> Vec<Feedback> {
    match method {
        Method::HBc => Vec::new(),
        Method::Dagger if once_per_state => dagger_feedback_once_per_state(expert, rollout, h),
        Method::Dagger => dagger_feedback(expert, rollout),
        Method::HgDagger => hg_dagger_feedback(expert, rollout),
        Method::HgDaggerAuthors => authors_hg_dagger_feedback(expert, rollout),
    }
}

/// hg-DAgger's feedback as Le et al.'s code gives it: nothing more than a full inspection if
/// the episode succeeded; else the high-level labels of every root decision (one per
/// distinct [location](Expert::location): a root decision where the learner has already
/// been told the way gets none, nor does its segment), a low-level
/// inspection of every segment whose subgoal agrees with the teacher's, and the low-level
/// labels of each of those that fails it (Algorithm 2 as written stops at the first
/// disagreement or the first failed segment), with their per-state condition inside a failed
/// segment: a low-level label only where the teacher's own subgoal is still the learner's, or
/// the subgoal is reached ([`Expert::pursues`]).
pub fn authors_hg_dagger_feedback(expert: &dyn Expert, rollout: &Rollout) -> Vec<Feedback> {
    let passed = expert.inspect_full(rollout);
    let mut out = vec![Feedback::FullInspection { passed }];
    if passed {
        return out;
    }
    let mut told = std::collections::HashSet::new();
    let high: Vec<Label> = rollout
        .high_level()
        .into_iter()
        .filter(|at| {
            expert
                .location(rollout, at.step)
                .is_none_or(|place| told.insert(place))
        })
        .map(|at| Label {
            at,
            choice: expert.label(rollout, at),
        })
        .collect();
    let mut low = Vec::new();
    for (i, seg) in rollout.segments().iter().enumerate() {
        // The learner's call (with its argument) is the teacher's.
        let called = rollout.decision(seg.root).map(|d| d.choice);
        let agrees = high
            .iter()
            .any(|l| l.at == seg.root && Some(l.choice) == called);
        if !agrees {
            continue;
        }
        let ok = expert.inspect_low(rollout, seg);
        low.push(Feedback::LowLevelInspection {
            segment: i,
            passed: ok,
        });
        if !ok && !seg.decisions.is_empty() {
            low.push(Feedback::LowLevelLabels {
                segment: i,
                labels: seg
                    .decisions
                    .iter()
                    .filter(|&&at| expert.pursues(rollout, seg, at))
                    .map(|&at| Label {
                        at,
                        choice: expert.label(rollout, at),
                    })
                    .collect(),
            });
        }
    }
    if !high.is_empty() {
        out.push(Feedback::HighLevelLabels { labels: high });
    }
    out.extend(low);
    out
}

/// Expert cost counted as Le et al. count it: one high-level label per subgoal the teacher
/// names (a call of a procedure), one low-level label per primitive action it names (a call of
/// an action). A termination is free: the subgoals' termination predicates `β_g` are part of
/// the hierarchy the teacher hands over (their code trains its termination networks on them),
/// and a flat policy's only termination is the goal.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LabelCount {
    pub high_level: u64,
    pub low_level: u64,
}

impl LabelCount {
    pub fn total(&self) -> u64 {
        self.high_level + self.low_level
    }

    fn add_callee(&mut self, callee: Callee) {
        match callee {
            Callee::Proc(_) => self.high_level += 1,
            Callee::Action(_) => self.low_level += 1,
        }
    }

    /// Adds the decisions of an annotated demonstration (`HierDemo`).
    pub fn add_demonstration(&mut self, h: &Hierarchy, trace: &Trace) {
        for step in trace.annotation().map_or(&[][..], |a| &a.steps[..]) {
            for d in step {
                if let Decision::Call { name, .. } = d {
                    if h.proc_id(name).is_some() {
                        self.high_level += 1;
                    } else {
                        self.low_level += 1;
                    }
                }
            }
        }
    }

    /// Adds the labels of `feedback` on `rollout`.
    pub fn add_labels(&mut self, h: &Hierarchy, rollout: &Rollout, feedback: &[Feedback]) {
        for l in feedback.iter().flat_map(|f| f.labels()) {
            if let (Choice::Call { callee, .. }, Some(d)) = (l.choice, rollout.decision(l.at)) {
                self.add_callee(h.procedure(d.frame.proc).callees[callee]);
            }
        }
    }
}

/// Whether a rollout needed no correction: it passed the full inspection (hg-DAgger), or
/// every label the teacher gave agrees with the learner's choice (flat DAgger).
pub fn clean(method: Method, rollout: &Rollout, feedback: &[Feedback]) -> bool {
    match method {
        Method::HgDagger | Method::HgDaggerAuthors => matches!(
            feedback.first(),
            Some(Feedback::FullInspection { passed: true })
        ),
        _ => feedback.iter().all(|f| {
            f.labels()
                .iter()
                .all(|l| rollout.decision(l.at).is_some_and(|d| d.choice == l.choice))
        }),
    }
}

/// An interactive learner between rounds: the aggregated data, the cost so far, the policy.
#[derive(Clone)]
pub struct Interactive {
    pub method: Method,
    pub demos: Vec<Trace>,
    pub labelled: Vec<LabelledRollout>,
    pub cost: Cost,
    /// The labels of `cost` counted as Le et al. count them.
    pub counted: LabelCount,
    pub policy: PolicyArtifact,
    /// Rounds run after the initial behaviour cloning.
    pub rounds: usize,
    /// What every retrain sees of the aggregate (e.g. the maze's symmetric copies of it);
    /// `None`: the aggregate as it is.
    pub augment: Option<Augment>,
    /// Whether a round whose rollouts added nothing to the aggregate (every one passed)
    /// still retrains; Le et al.'s code does not. `true` unless set.
    pub retrain_unchanged: bool,
    /// Flat DAgger asks the teacher once per state of a rollout
    /// ([`dagger_feedback_once_per_state`]) rather than at every decision, as Le et al.'s
    /// code does. `false` unless set.
    pub once_per_state: bool,
}

/// Maps the aggregate (demonstrations, labelled rollouts) to the training set of a retrain.
pub type Augment =
    fn(&Schema, &Hierarchy, &[Trace], &[LabelledRollout]) -> (Vec<Trace>, Vec<LabelledRollout>);

/// What one round did.
#[derive(Debug, Clone, PartialEq)]
pub struct RoundReport {
    pub rollouts: usize,
    /// Rollouts that passed the full inspection (hg-DAgger), or that the teacher's labels
    /// found nothing to correct (flat DAgger).
    pub passed: usize,
    pub labels: u64,
}

/// HVIL on the aggregate, through `augment` when given, warm from `warm` if given.
fn train_hvil(
    augment: Option<Augment>,
    schema: &Schema,
    h: &Hierarchy,
    demos: &[Trace],
    labelled: &[LabelledRollout],
    config: &TrainConfig,
    warm: Option<&PolicyArtifact>,
) -> anyhow::Result<PolicyArtifact> {
    let copies;
    let (demos, labelled) = match augment {
        None => (demos, labelled),
        Some(f) => {
            copies = f(schema, h, demos, labelled);
            (&copies.0[..], &copies.1[..])
        }
    };
    fit(
        Algorithm::Hvil,
        schema,
        Some(h),
        demos,
        labelled,
        config,
        warm,
    )
}

/// Trains `algorithm` on `demos` and the labels of `labelled`, warm from `warm` if given.
pub fn fit(
    algorithm: Algorithm,
    schema: &Schema,
    h: Option<&Hierarchy>,
    demos: &[Trace],
    labelled: &[LabelledRollout],
    config: &TrainConfig,
    warm: Option<&PolicyArtifact>,
) -> anyhow::Result<PolicyArtifact> {
    let req = TrainRequest {
        algorithm,
        schema,
        hierarchy: h,
        traces: demos,
        config,
        resume: None,
        labelled,
        warm_start: warm,
    };
    match learn::train(req, &mut NoObserver)? {
        TrainResult::Finished { policy, .. } => Ok(policy),
        TrainResult::Cancelled { .. } => bail!("training was cancelled"),
    }
}

impl Interactive {
    /// Hierarchical behaviour cloning on `demos` annotated teacher demonstrations (Algorithm 2,
    /// line 2), their labels counted as cost.
    pub fn start(
        method: Method,
        schema: &Schema,
        h: &Hierarchy,
        teaching: &mut dyn Teaching,
        demos: usize,
        config: &TrainConfig,
    ) -> anyhow::Result<Interactive> {
        Self::start_augmented(method, schema, h, teaching, demos, config, None)
    }

    /// [`Interactive::start`], every retrain of this learner through `augment`.
    pub fn start_augmented(
        method: Method,
        schema: &Schema,
        h: &Hierarchy,
        teaching: &mut dyn Teaching,
        demos: usize,
        config: &TrainConfig,
        augment: Option<Augment>,
    ) -> anyhow::Result<Interactive> {
        let demos: Vec<Trace> = (0..demos).map(|_| teaching.demonstrate()).collect();
        let mut cost = Cost::default();
        let mut counted = LabelCount::default();
        for d in &demos {
            let c = demonstration_cost(h, d).map_err(|e| anyhow::anyhow!("{e}"))?;
            cost.high_level_labels += c.high_level_labels;
            cost.low_level_labels += c.low_level_labels;
            counted.add_demonstration(h, d);
        }
        let policy = train_hvil(augment, schema, h, &demos, &[], config, None)?;
        Ok(Interactive {
            method,
            demos,
            labelled: Vec::new(),
            cost,
            counted,
            policy,
            rounds: 0,
            augment,
            retrain_unchanged: true,
            once_per_state: false,
        })
    }

    /// One round: `episodes` rollouts (or, for h-BC, demonstrations), the teacher's feedback,
    /// aggregation, and a warm retrain on everything aggregated so far.
    pub fn round(
        &mut self,
        schema: &Schema,
        h: &Hierarchy,
        teaching: &mut dyn Teaching,
        episodes: usize,
        config: &TrainConfig,
    ) -> anyhow::Result<RoundReport> {
        let before = self.cost.labels();
        let aggregated = (self.demos.len(), self.labelled.len());
        let mut passed = 0;
        if self.method == Method::HBc {
            for _ in 0..episodes {
                let d = teaching.demonstrate();
                let c = demonstration_cost(h, &d).map_err(|e| anyhow::anyhow!("{e}"))?;
                self.cost.high_level_labels += c.high_level_labels;
                self.cost.low_level_labels += c.low_level_labels;
                self.counted.add_demonstration(h, &d);
                self.demos.push(d);
            }
        } else {
            let policy = Policy::load(&self.policy)?;
            for _ in 0..episodes {
                let (mut env, expert, horizon) = teaching.instance();
                let r = policy.rollout(env.as_mut(), horizon)?;
                let fb = feedback(self.method, expert.as_ref(), &r, h, self.once_per_state);
                for f in &fb {
                    self.cost.add_feedback(f);
                }
                self.counted.add_labels(h, &r, &fb);
                passed += usize::from(clean(self.method, &r, &fb));
                self.labelled.extend(aggregate(&r, &fb));
            }
        }
        if self.retrain_unchanged || aggregated != (self.demos.len(), self.labelled.len()) {
            self.policy = train_hvil(
                self.augment,
                schema,
                h,
                &self.demos,
                &self.labelled,
                config,
                Some(&self.policy),
            )?;
        }
        self.rounds += 1;
        Ok(RoundReport {
            rollouts: episodes,
            passed,
            labels: self.cost.labels() - before,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::bubblesort;
    use crate::learn::params;

    #[test]
    fn a_warm_start_begins_from_the_given_policy_and_labels_alone_can_train() {
        let schema = bubblesort::schema();
        let h = bubblesort::hierarchy();
        let demos = bubblesort::generate(3, 1);
        let cfg = TrainConfig {
            steps: 40,
            ..TrainConfig::default()
        };
        let first = train_hvil(None, &schema, &h, &demos, &[], &cfg, None).unwrap();
        // A retrain that can barely move keeps the warm weights, not a fresh seed's.
        let still = TrainConfig {
            steps: 1,
            learning_rate: 1e-12,
            seed: 77,
            ..TrainConfig::default()
        };
        let again = train_hvil(None, &schema, &h, &demos, &[], &still, Some(&first)).unwrap();
        let fresh = train_hvil(None, &schema, &h, &demos, &[], &still, None).unwrap();
        let diff = |a: &crate::learn::PolicyArtifact, b: &crate::learn::PolicyArtifact| {
            let (ta, _) = params::from_safetensors(&a.weights).unwrap();
            let (tb, _) = params::from_safetensors(&b.weights).unwrap();
            ta.iter()
                .map(|(k, t)| {
                    let d = (t - &tb[k]).unwrap().abs().unwrap();
                    d.flatten_all()
                        .unwrap()
                        .max(0)
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap()
                })
                .fold(0f32, f32::max)
        };
        assert!(diff(&first, &again) < 1e-6, "{}", diff(&first, &again));
        assert!(diff(&first, &fresh) > 1e-3);

        // Labels on a rollout, without any trace, are a training set of their own.
        let policy = Policy::load(&first).unwrap();
        let mut env = bubblesort::Env::new(vec![3, 1, 2]);
        let judge = bubblesort::Judge::new(env.clone());
        let r = policy.rollout(&mut env, 40).unwrap();
        let fb = dagger_feedback(&judge, &r);
        let data: Vec<LabelledRollout> = aggregate(&r, &fb).into_iter().collect();
        assert_eq!(data[0].examples().count() as u64, fb[0].cost());
        train_hvil(None, &schema, &h, &[], &data, &cfg, Some(&first)).unwrap();
    }

    #[test]
    fn a_round_whose_rollouts_all_pass_retrains_only_if_asked_to() {
        use crate::learn::rollout::{Episode, Segment};
        /// BubbleSort's teacher, except that every rollout passes its full inspection.
        struct Lenient(bubblesort::Teaching);
        struct Pass(Box<dyn Expert>);
        impl Expert for Pass {
            fn label(&self, r: &Rollout, at: crate::learn::rollout::DecisionRef) -> Choice {
                self.0.label(r, at)
            }
            fn inspect_full(&self, _: &Rollout) -> bool {
                true
            }
            fn inspect_low(&self, r: &Rollout, s: &Segment) -> bool {
                self.0.inspect_low(r, s)
            }
        }
        impl Teaching for Lenient {
            fn instance(&mut self) -> (Box<dyn Episode>, Box<dyn Expert>, usize) {
                let (env, expert, horizon) = self.0.instance();
                (env, Box::new(Pass(expert)), horizon)
            }
            fn demonstrate(&mut self) -> Trace {
                self.0.demonstrate()
            }
        }
        let schema = bubblesort::schema();
        let h = bubblesort::hierarchy();
        let cfg = TrainConfig {
            steps: 20,
            ..TrainConfig::default()
        };
        let mut teaching = Lenient(bubblesort::Teaching::new(3));
        let first =
            Interactive::start(Method::HgDagger, &schema, &h, &mut teaching, 3, &cfg).unwrap();
        let mut kept = first.clone();
        kept.retrain_unchanged = false;
        let r = kept.round(&schema, &h, &mut teaching, 2, &cfg).unwrap();
        assert_eq!((r.passed, r.labels), (2, 0));
        assert_eq!(kept.policy.weights, first.policy.weights);
        assert!(kept.labelled.is_empty());
        let mut retrained = first.clone();
        retrained
            .round(&schema, &h, &mut teaching, 2, &cfg)
            .unwrap();
        assert_ne!(retrained.policy.weights, first.policy.weights);
    }

    #[test]
    fn the_authors_rule_tells_a_learner_the_way_once_per_place_it_decides_in() {
        use crate::envs::maze;
        use std::sync::Arc;
        let map = Arc::new(maze::Map::draw(maze::TEST_SEED, 3));
        let plan = Arc::new(maze::Plan::new(&map));
        let judge = maze::Judge::new(map.clone(), plan);
        // A learner whose options take one step west and return: it walks into the west wall
        // and stays there, its root deciding again after every step.
        let west = 2;
        let r = maze::tests::rollout_of(&map, |_, f| {
            if f.proc != 0 && f.tau > 0 {
                Choice::Terminate
            } else {
                Choice::Call {
                    callee: west,
                    arg: None,
                }
            }
        });
        let decisions = r.high_level();
        let places: std::collections::HashSet<u64> = decisions
            .iter()
            .map(|at| judge.location(&r, at.step).unwrap())
            .collect();
        assert!(places.len() < 5 && decisions.len() > 50, "{places:?}");
        let fb = authors_hg_dagger_feedback(&judge, &r);
        let Some(Feedback::HighLevelLabels { labels }) = fb.get(1) else {
            panic!("{fb:?}")
        };
        // One label per place, at the first decision taken there.
        assert_eq!(labels.len(), places.len());
        assert_eq!(labels[0].at, decisions[0]);
        for f in &fb {
            f.validate(&r, &maze::hierarchy()).unwrap();
        }
    }

    #[test]
    fn the_authors_rule_labels_every_failed_segment_of_a_right_subgoal_and_counts_labels_as_le_et_al(
    ) {
        let values = [3, 1, 2];
        let h = bubblesort::hierarchy();
        // The teacher as a learner, except that its `bstep` never swaps.
        let r = bubblesort::tests::rollout_of(&values, true);
        let judge = bubblesort::Judge::new(bubblesort::Env::new(values.to_vec()));
        let failed = |fb: &[Feedback]| -> Vec<usize> {
            fb.iter()
                .filter_map(|f| match f {
                    Feedback::LowLevelLabels { segment, .. } => Some(*segment),
                    _ => None,
                })
                .collect()
        };
        // Algorithm 2 as written stops at the first failed pass; the authors' rule labels
        // every bubble pass (none swaps, each fails), never a resetptr (each passes).
        let written = hg_dagger_feedback(&judge, &r);
        let authors = authors_hg_dagger_feedback(&judge, &r);
        assert_eq!(failed(&written), vec![0]);
        assert_eq!(failed(&authors), vec![0, 2]);
        assert_eq!(authors[0], Feedback::FullInspection { passed: false });
        for f in &authors {
            f.validate(&r, &h).unwrap();
        }
        // Counted as Le et al.: a call of a procedure is a high-level label, a call of an
        // action a low-level one, a termination is free.
        let mut counted = LabelCount::default();
        counted.add_labels(&h, &r, &authors);
        let (mut procs, mut actions) = (0, 0);
        for l in authors.iter().flat_map(|f| f.labels()) {
            let d = r.decision(l.at).unwrap();
            if let Choice::Call { callee, .. } = l.choice {
                match h.procedure(d.frame.proc).callees[callee] {
                    Callee::Proc(_) => procs += 1,
                    Callee::Action(_) => actions += 1,
                }
            }
        }
        assert_eq!((counted.high_level, counted.low_level), (procs, actions));
        assert!(counted.total() < authors.iter().map(|f| f.cost()).sum::<u64>());
        // A demonstration: its calls, not its returns.
        let demo = bubblesort::demonstrate(bubblesort::Env::new(values.to_vec()));
        let mut d = LabelCount::default();
        d.add_demonstration(&h, &demo);
        assert_eq!(d.low_level as usize, demo.actions().len());
        let c = demonstration_cost(&h, &demo).unwrap();
        assert!(d.total() < c.labels());
    }
}
