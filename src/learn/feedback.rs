//! Feedback for interactive imitation (Le et al. 2018, "Hierarchical Imitation and
//! Reinforcement Learning"): a teacher's feedback on a learner's [`Rollout`], what it costs,
//! the strategies that ask for it (flat DAgger, hg-DAgger), how labels become training data
//! ([`LabelledRollout`]), and the views of a rollout the API shows.
//!
//! **What a label is.** The learner's decisions are taken by one procedure network each, from
//! `(observation, frame)` alone (see [`super::hvil`]). So a label is one recorded decision of
//! the learner's rollout — the observation it saw, the frame it was in — together with the
//! teacher's choice for that frame: exactly one `(s, g)` (root frame) or `(s, a)` (below the
//! root) pair of Le et al., for a hierarchy deeper than their two levels. Training adds
//! `−log p(label | observation, frame)` of the generator to the loss, as an annotated
//! demonstration does for its decisions (that is hierarchical behaviour cloning, h-BC); the
//! rollout's own actions are never trained on.
//!
//! **Cost, as Le et al. count it**: one unit per label (each labelled state) of its kind, and
//! one unit per inspection of its kind. The experiment's expert-cost axis is labels of every
//! kind; inspections are counted beside it (Le et al. treat inspection as the lazy, cheaper
//! feedback).

use std::collections::HashSet;

use serde::{Deserialize, Serialize};

use super::rollout::{DecisionRef, Expert, Rollout, RolloutStep};
use crate::domain::{FieldError, Hierarchy, Trace};
use crate::policy::executor::{CallStack, Choice, Decider, Frame, Guide, RecordedDecision};

/// A teacher's labelled choice for one recorded decision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Label {
    pub at: DecisionRef,
    pub choice: Choice,
}

/// The kinds of feedback, each counted separately.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeedbackKind {
    /// Pass/fail of the whole episode (`Inspect_FULL`).
    FullInspection,
    /// The teacher's choice at every decision of the episode (`Label_FULL`, flat DAgger).
    FullLabels,
    /// The teacher's choices at root decisions (`Label_HI`).
    HighLevelLabels,
    /// The teacher's choices at the decisions of one segment (`Label_LO`).
    LowLevelLabels,
    /// Whether one segment achieved its subgoal (`Inspect_LO`).
    LowLevelInspection,
}

impl FeedbackKind {
    pub const ALL: [FeedbackKind; 5] = [
        FeedbackKind::FullInspection,
        FeedbackKind::FullLabels,
        FeedbackKind::HighLevelLabels,
        FeedbackKind::LowLevelLabels,
        FeedbackKind::LowLevelInspection,
    ];
    pub fn name(&self) -> &'static str {
        match self {
            FeedbackKind::FullInspection => "full_inspection",
            FeedbackKind::FullLabels => "full_labels",
            FeedbackKind::HighLevelLabels => "high_level_labels",
            FeedbackKind::LowLevelLabels => "low_level_labels",
            FeedbackKind::LowLevelInspection => "low_level_inspection",
        }
    }
    pub fn from_name(name: &str) -> Option<FeedbackKind> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }
    pub fn is_inspection(&self) -> bool {
        matches!(
            self,
            FeedbackKind::FullInspection | FeedbackKind::LowLevelInspection
        )
    }
}

/// One piece of feedback on one rollout.
#[derive(Debug, Clone, PartialEq)]
pub enum Feedback {
    FullInspection { passed: bool },
    FullLabels { labels: Vec<Label> },
    HighLevelLabels { labels: Vec<Label> },
    LowLevelLabels { segment: usize, labels: Vec<Label> },
    LowLevelInspection { segment: usize, passed: bool },
}

impl Feedback {
    pub fn kind(&self) -> FeedbackKind {
        match self {
            Feedback::FullInspection { .. } => FeedbackKind::FullInspection,
            Feedback::FullLabels { .. } => FeedbackKind::FullLabels,
            Feedback::HighLevelLabels { .. } => FeedbackKind::HighLevelLabels,
            Feedback::LowLevelLabels { .. } => FeedbackKind::LowLevelLabels,
            Feedback::LowLevelInspection { .. } => FeedbackKind::LowLevelInspection,
        }
    }
    pub fn labels(&self) -> &[Label] {
        match self {
            Feedback::FullLabels { labels }
            | Feedback::HighLevelLabels { labels }
            | Feedback::LowLevelLabels { labels, .. } => labels,
            _ => &[],
        }
    }
    /// Expert cost: one per label, one per inspection.
    pub fn cost(&self) -> u64 {
        if self.kind().is_inspection() {
            1
        } else {
            self.labels().len() as u64
        }
    }

    /// Checks the feedback against the rollout it is about. Pointers: `/labels/{i}/…`,
    /// `/segment`.
    pub fn validate(&self, rollout: &Rollout, h: &Hierarchy) -> Result<(), FieldError> {
        let segments = rollout.segments();
        let segment = |s: usize| {
            segments.get(s).ok_or_else(|| {
                FieldError::new(
                    "/segment",
                    format!("the rollout has {} segments", segments.len()),
                )
            })
        };
        let allowed: Option<HashSet<DecisionRef>> = match self {
            Feedback::FullInspection { .. } => return Ok(()),
            Feedback::LowLevelInspection { segment: s, .. } => return segment(*s).map(|_| ()),
            Feedback::FullLabels { .. } => None,
            Feedback::HighLevelLabels { .. } => Some(rollout.high_level().into_iter().collect()),
            Feedback::LowLevelLabels { segment: s, .. } => {
                Some(segment(*s)?.decisions.iter().copied().collect())
            }
        };
        let labels = self.labels();
        if labels.is_empty() {
            return Err(FieldError::new("/labels", "give at least one label"));
        }
        let mut seen = HashSet::new();
        for (i, l) in labels.iter().enumerate() {
            let at = |f: &str| format!("/labels/{i}/{f}");
            let Some(d) = rollout.decision(l.at) else {
                return Err(FieldError::new(
                    at("decision"),
                    format!(
                        "the rollout has no decision {} at step {}",
                        l.at.decision, l.at.step
                    ),
                ));
            };
            if let Some(allowed) = &allowed {
                if !allowed.contains(&l.at) {
                    let what = match self {
                        Feedback::HighLevelLabels { .. } => "a root (high-level) decision",
                        _ => "a decision of the segment",
                    };
                    return Err(FieldError::new(at("decision"), format!("is not {what}")));
                }
            }
            if !seen.insert(l.at) {
                return Err(FieldError::new(at("decision"), "is labelled twice"));
            }
            check_choice(h, &d.frame, l.choice).map_err(|m| FieldError::new(at("choice"), m))?;
        }
        Ok(())
    }
}

/// Whether `choice` is one the generator may take in `frame` (a label it can learn).
pub fn check_choice(h: &Hierarchy, frame: &Frame, choice: Choice) -> Result<(), String> {
    let p = h.procedure(frame.proc);
    match choice {
        Choice::Terminate if frame.tau == 0 => Err(format!(
            "{:?} cannot return before it has taken a step",
            p.name
        )),
        Choice::Terminate => Ok(()),
        Choice::Call { callee, arg } => {
            let Some(&c) = p.callees.get(callee) else {
                return Err(format!("{:?} has no callee #{callee}", p.name));
            };
            let size = h.callee_arg_size(c);
            let ok = match arg {
                None => size == 0,
                Some(v) => v < size,
            };
            if ok {
                Ok(())
            } else {
                Err(format!(
                    "{:?} takes an argument in 0..{size}",
                    h.callee_name(c)
                ))
            }
        }
    }
}

/// A choice by name as a client writes it: `null` returns, `"name"` calls a callee.
pub fn parse_choice(
    h: &Hierarchy,
    frame: &Frame,
    name: Option<&str>,
    arg: Option<u32>,
) -> Result<Choice, String> {
    let Some(name) = name else {
        return Ok(Choice::Terminate);
    };
    let p = h.procedure(frame.proc);
    let callee = p
        .callees
        .iter()
        .position(|&c| h.callee_name(c) == name)
        .ok_or_else(|| format!("procedure {:?} cannot call {name:?}", p.name))?;
    if h.callee_value(p.callees[callee]).is_some() {
        return Err(format!(
            "{name:?} is a continuous action: a label carries no value, so labels cannot choose \
             it (upload a demonstration of the step instead)"
        ));
    }
    Ok(Choice::Call { callee, arg })
}

/// The name of a choice of `frame`'s procedure (`None`: return).
pub fn choice_name<'h>(h: &'h Hierarchy, frame: &Frame, choice: Choice) -> Option<&'h str> {
    match choice {
        Choice::Terminate => None,
        Choice::Call { callee, .. } => Some(h.callee_name(h.procedure(frame.proc).callees[callee])),
    }
}

/// Expert cost so far, by kind.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Cost {
    pub full_inspections: u64,
    pub full_labels: u64,
    pub high_level_labels: u64,
    pub low_level_labels: u64,
    pub low_level_inspections: u64,
}

impl Cost {
    pub fn add(&mut self, kind: FeedbackKind, units: u64) {
        let slot = match kind {
            FeedbackKind::FullInspection => &mut self.full_inspections,
            FeedbackKind::FullLabels => &mut self.full_labels,
            FeedbackKind::HighLevelLabels => &mut self.high_level_labels,
            FeedbackKind::LowLevelLabels => &mut self.low_level_labels,
            FeedbackKind::LowLevelInspection => &mut self.low_level_inspections,
        };
        *slot += units;
    }
    pub fn add_feedback(&mut self, f: &Feedback) {
        self.add(f.kind(), f.cost());
    }
    /// Labels of every kind: the expert-cost axis.
    pub fn labels(&self) -> u64 {
        self.full_labels + self.high_level_labels + self.low_level_labels
    }
    pub fn inspections(&self) -> u64 {
        self.full_inspections + self.low_level_inspections
    }
}

/// The cost of an annotated teacher demonstration, counted as labels: its root decisions are
/// high-level labels, the others low-level ones (Le et al.'s `HierDemo`).
pub fn demonstration_cost(h: &Hierarchy, trace: &Trace) -> Result<Cost, FieldError> {
    let choices = crate::policy::replay_annotation(h, trace)?;
    struct Depths<'a> {
        choices: &'a [Choice],
        next: usize,
        root: u64,
        below: u64,
    }
    impl Decider for Depths<'_> {
        fn decide(&mut self, s: &CallStack, _: &Frame, _: &[bool]) -> anyhow::Result<Choice> {
            let c = self.choices[self.next];
            self.next += 1;
            if s.frames().len() == 1 {
                self.root += 1;
            } else {
                self.below += 1;
            }
            Ok(c)
        }
    }
    let mut stack = CallStack::new(h, trace.task(), trace.len());
    let mut cost = Cost::default();
    for (t, cs) in choices.iter().enumerate() {
        let mut d = Depths {
            choices: cs,
            next: 0,
            root: 0,
            below: 0,
        };
        stack
            .run_step(h, Guide::Observed(trace.action(t)), &mut d)
            .map_err(|e| FieldError::new(format!("/annotation/{t}"), e.to_string()))?;
        cost.high_level_labels += d.root;
        cost.low_level_labels += d.below;
    }
    Ok(cost)
}

/// A rollout with the teacher's labels on some of its decisions: training data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelledRollout {
    pub rollout: Rollout,
    pub labels: Vec<Label>,
    /// What the environment gave for the rollout's actions (hg-DAgger/Q's replay data, from a
    /// session's client): empty for feedback alone.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rewards: Vec<StepReward>,
}

/// The environment's answer to the action of one step of a recorded rollout: the reward, and
/// whether the episode ended there (its next observation is then the last one).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepReward {
    pub step: usize,
    pub reward: f32,
    pub terminal: bool,
}

impl LabelledRollout {
    /// `(observation, frame, teacher's choice)` per label.
    pub fn examples(&self) -> impl Iterator<Item = (&[f32], &Frame, Choice)> {
        self.labels.iter().filter_map(|l| {
            let d = self.rollout.decision(l.at)?;
            Some((
                self.rollout.steps[l.at.step].observation.as_slice(),
                &d.frame,
                l.choice,
            ))
        })
    }
}

fn label_all(expert: &dyn Expert, rollout: &Rollout, at: &[DecisionRef]) -> Vec<Label> {
    at.iter()
        .map(|&at| Label {
            at,
            choice: expert.label(rollout, at),
        })
        .collect()
}

/// Flat DAgger's feedback: the teacher labels every decision of the rollout (`Label_FULL`),
/// whatever its outcome.
pub fn dagger_feedback(expert: &dyn Expert, rollout: &Rollout) -> Vec<Feedback> {
    let all: Vec<DecisionRef> = rollout.decisions().map(|(r, _)| r).collect();
    full_labels(expert, rollout, &all)
}

/// The teacher's labels of the decisions `at` as one [`Feedback::FullLabels`] (none if `at` is
/// empty).
fn full_labels(expert: &dyn Expert, rollout: &Rollout, at: &[DecisionRef]) -> Vec<Feedback> {
    if at.is_empty() {
        return Vec::new();
    }
    vec![Feedback::FullLabels {
        labels: label_all(expert, rollout, at),
    }]
}

/// Flat DAgger's feedback asked once per state: [`dagger_feedback`], except that a decision
/// whose procedure reads exactly what an earlier decision of the same rollout read (the same
/// observation and the same frame features under `h`, as
/// [`push_frame_features`](crate::policy::executor::push_frame_features) gives them) is not
/// labelled again. The teacher's answer there is the one it gave already: asking again costs
/// a label and adds a copy of it to the aggregate. A learner stuck in one state (the maze's
/// agent in a wall, pushing against it for the rest of the episode) would otherwise fill the
/// aggregate with copies of that one state, and its training with them.
pub fn dagger_feedback_once_per_state(
    expert: &dyn Expert,
    rollout: &Rollout,
    h: &Hierarchy,
) -> Vec<Feedback> {
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
    let mut seen = HashSet::new();
    let mut features = Vec::new();
    let first: Vec<DecisionRef> = rollout
        .decisions()
        .filter(|(at, d)| {
            features.clear();
            crate::policy::executor::push_frame_features(h, &d.frame, &mut features);
            let observation = &rollout.steps[at.step].observation;
            seen.insert((d.frame.proc, bits(&features), bits(observation)))
        })
        .map(|(at, _)| at)
        .collect();
    full_labels(expert, rollout, &first)
}

/// hg-DAgger's feedback on one rollout (Algorithm 2, lines 13–19): nothing more than a full
/// inspection if the episode succeeded; else the high-level labels, then, segment by segment
/// while the learner's subgoal agrees with the teacher's, a low-level inspection, and the
/// low-level labels of the first segment that fails it.
pub fn hg_dagger_feedback(expert: &dyn Expert, rollout: &Rollout) -> Vec<Feedback> {
    let passed = expert.inspect_full(rollout);
    let mut out = vec![Feedback::FullInspection { passed }];
    if passed {
        return out;
    }
    let high = label_all(expert, rollout, &rollout.high_level());
    let segments = rollout.segments();
    let mut low = Vec::new();
    for label in &high {
        let learner = rollout
            .decision(label.at)
            .expect("a recorded decision")
            .choice;
        if learner != label.choice {
            break;
        }
        let Some((i, seg)) = segments
            .iter()
            .enumerate()
            .find(|(_, s)| s.root == label.at)
        else {
            // The root terminated as the teacher would: nothing below it to check.
            break;
        };
        let ok = expert.inspect_low(rollout, seg);
        low.push(Feedback::LowLevelInspection {
            segment: i,
            passed: ok,
        });
        if !ok {
            if !seg.decisions.is_empty() {
                low.push(Feedback::LowLevelLabels {
                    segment: i,
                    labels: label_all(expert, rollout, &seg.decisions),
                });
            }
            break;
        }
    }
    if !high.is_empty() {
        out.push(Feedback::HighLevelLabels { labels: high });
    }
    out.extend(low);
    out
}

/// The labelled data a set of feedback on one rollout adds to the aggregate.
pub fn aggregate(rollout: &Rollout, feedback: &[Feedback]) -> Option<LabelledRollout> {
    let labels: Vec<Label> = feedback.iter().flat_map(|f| f.labels()).copied().collect();
    (!labels.is_empty()).then(|| LabelledRollout {
        rewards: Vec::new(),
        rollout: rollout.clone(),
        labels,
    })
}

/// One decision of a rollout as the API shows it: names instead of indices.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecisionView {
    /// 0: the root (a high-level decision).
    pub depth: usize,
    pub procedure: String,
    pub arg: Vec<f32>,
    pub tau: u32,
    /// The callee the frame called last (`null`: none yet).
    pub last: Option<String>,
    /// What it chose: a callee's name, `null` to return.
    pub choice: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub choice_arg: Option<u32>,
}

/// One step of a rollout as the API shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepView {
    pub observation: Vec<f32>,
    /// The action taken, `null` when the policy terminated.
    pub action: Option<String>,
    /// The call stack (procedure names, root first) when the step's action was taken.
    pub stack: Vec<String>,
    pub decisions: Vec<DecisionView>,
    /// The value of a continuous action, as the step answered it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value: Option<Vec<f32>>,
}

impl Rollout {
    /// The steps as the API shows them (`h`: the policy's hierarchy; flat policies record no
    /// decisions).
    pub fn view(&self, h: Option<&Hierarchy>, schema: &crate::domain::Schema) -> Vec<StepView> {
        let mut stack: Vec<String> = Vec::new();
        self.steps
            .iter()
            .map(|s| {
                let decisions = s
                    .decisions
                    .iter()
                    .filter_map(|d| {
                        let h = h?;
                        let p = h.procedure(d.frame.proc);
                        stack.truncate(d.depth);
                        stack.push(p.name.clone());
                        Some(DecisionView {
                            depth: d.depth,
                            procedure: p.name.clone(),
                            arg: d.frame.arg.clone(),
                            tau: d.frame.tau,
                            last: d
                                .frame
                                .last
                                .map(|c| h.callee_name(p.callees[c]).to_string()),
                            choice: choice_name(h, &d.frame, d.choice).map(str::to_string),
                            choice_arg: match d.choice {
                                Choice::Call { arg, .. } => arg,
                                Choice::Terminate => None,
                            },
                        })
                    })
                    .collect();
                StepView {
                    observation: s.observation.clone(),
                    action: s.action.map(|a| schema.action_name(a).to_string()),
                    stack: if s.action.is_some() {
                        stack.clone()
                    } else {
                        Vec::new()
                    },
                    decisions,
                    value: s.value.clone(),
                }
            })
            .collect()
    }

    /// A rollout back from its view (what a client-side teacher reads). Pointers:
    /// `/steps/{t}/decisions/{i}/…`.
    pub fn from_view(
        task: Vec<f32>,
        steps: &[StepView],
        terminated: bool,
        h: &Hierarchy,
    ) -> Result<Rollout, FieldError> {
        let mut out = Vec::with_capacity(steps.len());
        for (t, s) in steps.iter().enumerate() {
            let at = |i: usize, f: &str| format!("/steps/{t}/decisions/{i}/{f}");
            let mut decisions = Vec::with_capacity(s.decisions.len());
            for (i, d) in s.decisions.iter().enumerate() {
                let proc = h.proc_id(&d.procedure).ok_or_else(|| {
                    FieldError::new(
                        at(i, "procedure"),
                        format!("no procedure {:?}", d.procedure),
                    )
                })?;
                let p = h.procedure(proc);
                let index = |name: &str, f: &str| {
                    p.callees
                        .iter()
                        .position(|&c| h.callee_name(c) == name)
                        .ok_or_else(|| {
                            FieldError::new(at(i, f), format!("{:?} cannot call {name:?}", p.name))
                        })
                };
                let frame = Frame {
                    proc,
                    arg: d.arg.clone(),
                    tau: d.tau,
                    last: d.last.as_deref().map(|n| index(n, "last")).transpose()?,
                };
                let choice = match &d.choice {
                    None => Choice::Terminate,
                    Some(n) => Choice::Call {
                        callee: index(n, "choice")?,
                        arg: d.choice_arg,
                    },
                };
                decisions.push(RecordedDecision {
                    depth: d.depth,
                    frame,
                    choice,
                });
            }
            let action = match &s.action {
                None => None,
                Some(n) => Some(
                    (0..h.num_actions())
                        .find(|&a| h.action_name(a) == n)
                        .ok_or_else(|| {
                            FieldError::new(
                                format!("/steps/{t}/action"),
                                format!("no action {n:?}"),
                            )
                        })?,
                ),
            };
            out.push(RolloutStep {
                observation: s.observation.clone(),
                action,
                decisions,
                value: None,
            });
        }
        Ok(Rollout {
            task,
            steps: out,
            terminated,
        })
    }
}
