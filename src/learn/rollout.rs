//! A learner's rollout as the interactive drivers and serving record it: its steps with their
//! call-stack decisions, the segments the root delegated, and the environment and teacher
//! traits a rollout runs against (an [`Episode`] to act in, an [`Expert`] to judge it, a
//! [`Teaching`] source of both).
//!
//! Running a trained policy on an episode is [`super::Policy::rollout`]: this module sits below
//! the policy and the trainer, so that the feedback types built on it are training data.

use serde::{Deserialize, Serialize};

use crate::domain::{ActionId, Trace};
use crate::policy::executor::{Choice, RecordedDecision};

/// One step of a learner's rollout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutStep {
    pub observation: Vec<f32>,
    /// The action taken; `None` when the policy terminated at this step.
    pub action: Option<ActionId>,
    /// The call-stack decisions of the step, the action's last.
    pub decisions: Vec<RecordedDecision>,
    /// The value of a continuous action.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value: Option<Vec<f32>>,
}

/// A learner's finished (or cut-off) episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rollout {
    pub task: Vec<f32>,
    pub steps: Vec<RolloutStep>,
    /// The policy terminated by itself (rather than being cut off at the horizon or failing).
    pub terminated: bool,
}

/// A decision of a rollout: step `step`, its `decision`-th decision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct DecisionRef {
    pub step: usize,
    pub decision: usize,
}

/// What the root delegated to one sub-procedure: Le et al.'s `(s_h, g_h, τ_h)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// The root decision that called the subgoal.
    pub root: DecisionRef,
    /// The callee of the root that was called (the subgoal `g_h`).
    pub callee: usize,
    /// Every decision below the root until control came back to it.
    pub decisions: Vec<DecisionRef>,
    /// The step at which control was back at the root (the step of the next root decision);
    /// `None` when the episode ended inside the subgoal.
    pub returned_at: Option<usize>,
}

impl Rollout {
    pub fn len(&self) -> usize {
        self.steps.len()
    }
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    pub fn decision(&self, at: DecisionRef) -> Option<&RecordedDecision> {
        self.steps.get(at.step)?.decisions.get(at.decision)
    }

    /// Every decision in execution order.
    pub fn decisions(&self) -> impl Iterator<Item = (DecisionRef, &RecordedDecision)> {
        self.steps.iter().enumerate().flat_map(|(step, s)| {
            s.decisions
                .iter()
                .enumerate()
                .map(move |(decision, d)| (DecisionRef { step, decision }, d))
        })
    }

    /// The root's decisions (the high-level trajectory).
    pub fn high_level(&self) -> Vec<DecisionRef> {
        self.decisions()
            .filter(|(_, d)| d.depth == 0)
            .map(|(r, _)| r)
            .collect()
    }

    /// The segments, in order: one per root decision that called a sub-procedure.
    pub fn segments(&self) -> Vec<Segment> {
        let mut out: Vec<Segment> = Vec::new();
        let mut open = false;
        for (r, d) in self.decisions() {
            if d.depth == 0 {
                if open {
                    out.last_mut().expect("open segment").returned_at = Some(r.step);
                }
                open = false;
                if let Choice::Call { callee, .. } = d.choice {
                    out.push(Segment {
                        root: r,
                        callee,
                        decisions: Vec::new(),
                        returned_at: None,
                    });
                    open = true;
                }
            } else if let Some(seg) = out.last_mut().filter(|_| open) {
                seg.decisions.push(r);
            }
        }
        out
    }
}

/// An environment instance a learner acts in.
pub trait Episode {
    fn task(&self) -> Vec<f32>;
    fn observation(&self) -> Vec<f32>;
    fn act(&mut self, action: ActionId, arg: Option<u32>);
}

/// A teacher that can judge and label a learner's rollout on its own instance.
pub trait Expert {
    /// The teacher's choice for the frame of decision `at`, in the state the learner was in.
    fn label(&self, rollout: &Rollout, at: DecisionRef) -> Choice;
    /// `Inspect_FULL`: did the episode achieve the task?
    fn inspect_full(&self, rollout: &Rollout) -> bool;
    /// `Inspect_LO`: did the segment achieve its subgoal?
    fn inspect_low(&self, rollout: &Rollout, segment: &Segment) -> bool;
    /// Le et al.'s within-segment rule: whether the teacher, at decision `at` inside
    /// `segment`, would itself pursue the segment's subgoal (or the subgoal is reached
    /// there). Their hg-DAgger labels a wrong segment's low-level states only where this
    /// holds: elsewhere the teacher's action (toward the final goal) is not the subgoal's.
    /// The default: everywhere.
    fn pursues(&self, _rollout: &Rollout, _segment: &Segment, _at: DecisionRef) -> bool {
        true
    }
    /// Where the learner was before step `step`'s action, as Le et al.'s hg-DAgger tells
    /// states apart: it labels the high level once per distinct location of a rollout (a
    /// learner going round in circles is told the way once per place). `None`, the default:
    /// every decision is a place of its own.
    fn location(&self, _rollout: &Rollout, _step: usize) -> Option<u64> {
        None
    }
}

/// Where instances and the teacher come from, for the drivers.
pub trait Teaching {
    /// A fresh instance, the teacher judging rollouts on it, and the rollout horizon.
    fn instance(&mut self) -> (Box<dyn Episode>, Box<dyn Expert>, usize);
    /// An annotated teacher demonstration on a fresh instance (`HierDemo`).
    fn demonstrate(&mut self) -> Trace;
}
