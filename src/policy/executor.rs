//! The call-stack executor: Algorithm 1 of the HVIL paper (appendix A).
//!
//! One implementation serves every use: rollouts of a trained policy (serving and evaluation,
//! with the generator's masks), sampling call stacks from the posterior during training (with
//! the posterior's masks, which force the observed action), and replaying a teacher's annotation.
//! What chooses each decision is a [`Decider`]; the executor applies the masks, keeps the stack
//! and bounds its depth and the decisions a step may take.

use serde::{Deserialize, Serialize};

use crate::domain::{ActionId, Callee, Hierarchy, ProcId};

/// One stack frame `(h, u, τ, h⁻, u⁻)`. Return values are empty in this version (no procedure
/// or action returns a value), so `u⁻` is not stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// The procedure `h`.
    pub proc: ProcId,
    /// Its argument `u`: the task for the root, a one-hot vector for a sub-procedure.
    pub arg: Vec<f32>,
    /// Steps it has taken so far (calls and actions), `τ`.
    pub tau: u32,
    /// The callee it called last (`h⁻`), as an index into its callees; `None` right after a push.
    pub last: Option<usize>,
}

/// A decision of the top procedure. As a model output, index 0 is termination and `1 + c`
/// is callee `c` (see [`Choice::index`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Choice {
    Terminate,
    Call { callee: usize, arg: Option<u32> },
}

impl Choice {
    /// Position of this choice among a procedure's outputs: 0 terminate, `1 + c` callee `c`.
    pub fn index(&self) -> usize {
        match self {
            Choice::Terminate => 0,
            Choice::Call { callee, .. } => 1 + callee,
        }
    }
    /// The choice at output position `index` (the inverse of [`Choice::index`]).
    pub fn from_index(index: usize, arg: Option<u32>) -> Choice {
        if index == 0 {
            Choice::Terminate
        } else {
            Choice::Call {
                callee: index - 1,
                arg,
            }
        }
    }
}

/// What one decision did to the stack.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// The top frame returned to its caller; the stack is not empty.
    Returned,
    /// The root returned: the episode is over.
    Finished,
    /// A sub-procedure was pushed.
    Pushed(ProcId),
    /// The top frame took an elementary action.
    Acted { action: ActionId, arg: Option<u32> },
}

/// How one step of a trace ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepOutcome {
    Act { action: ActionId, arg: Option<u32> },
    Finished,
}

impl StepOutcome {
    pub fn action(&self) -> Option<ActionId> {
        match self {
            StepOutcome::Act { action, .. } => Some(*action),
            StepOutcome::Finished => None,
        }
    }
}

/// Which masks apply to a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Guide {
    /// The generator's masks only (rollout): no termination at τ = 0.
    Free,
    /// The posterior's masks for a step whose action is known: `Some(a)` forces `a`, `None`
    /// is the final step (only terminations).
    Observed(Option<ActionId>),
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExecError {
    #[error("the episode is over: the call stack is empty")]
    Finished,
    #[error("decision {choice:?} is not allowed for procedure {proc:?} here")]
    Masked { proc: String, choice: Choice },
    #[error("argument {arg:?} does not fit callee {callee:?} (it takes {size} values)")]
    BadArgument {
        callee: String,
        arg: Option<u32>,
        size: u32,
    },
    #[error("a step took more than {0} decisions without an action")]
    TooManyDecisions(usize),
    #[error("the episode exceeded its limit of {0} steps")]
    TooManySteps(usize),
}

/// Chooses the top procedure's decisions, e.g. greedily from a trained generator.
pub trait Decider {
    /// Chooses a decision for `frame`, the top of `stack`, among the choices `mask` allows
    /// (`mask[choice.index()]`; at least one is allowed).
    fn decide(&mut self, stack: &CallStack, frame: &Frame, mask: &[bool])
        -> anyhow::Result<Choice>;
}

/// One decision as a rollout records it: the frame it was taken in and what was chosen.
/// `depth` 0 is the root (the high level, in Le et al.'s terms).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordedDecision {
    pub depth: usize,
    pub frame: Frame,
    pub choice: Choice,
}

/// Wraps a decider and records every decision it takes (what a teacher later labels).
pub struct Recording<'a, D> {
    pub inner: D,
    pub out: &'a mut Vec<RecordedDecision>,
}

impl<D: Decider> Decider for Recording<'_, D> {
    fn decide(
        &mut self,
        stack: &CallStack,
        frame: &Frame,
        mask: &[bool],
    ) -> anyhow::Result<Choice> {
        let choice = self.inner.decide(stack, frame, mask)?;
        self.out.push(RecordedDecision {
            depth: stack.frames().len().saturating_sub(1),
            frame: frame.clone(),
            choice,
        });
        Ok(choice)
    }
}

/// The call stack of one episode, with its step count.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CallStack {
    frames: Vec<Frame>,
    /// Steps (elementary actions) taken so far.
    steps: usize,
    /// Most steps the episode may take before it is cut off.
    max_steps: usize,
}

impl CallStack {
    /// A stack holding the root frame with the task as its argument.
    pub fn new(h: &Hierarchy, task: &[f32], max_steps: usize) -> Self {
        debug_assert_eq!(task.len(), h.procedure(h.root()).arg_dim);
        CallStack {
            frames: vec![Frame {
                proc: h.root(),
                arg: task.to_vec(),
                tau: 0,
                last: None,
            }],
            steps: 0,
            max_steps,
        }
    }

    pub fn frames(&self) -> &[Frame] {
        &self.frames
    }
    pub fn top(&self) -> Option<&Frame> {
        self.frames.last()
    }
    pub fn is_finished(&self) -> bool {
        self.frames.is_empty()
    }
    pub fn steps(&self) -> usize {
        self.steps
    }
    /// Procedure names from the root down to the top.
    pub fn names(&self, h: &Hierarchy) -> Vec<String> {
        self.frames
            .iter()
            .map(|f| h.procedure(f.proc).name.clone())
            .collect()
    }

    /// Checks that a stack handed in from outside (a client's opaque state) fits `h`.
    pub fn validate(&self, h: &Hierarchy) -> anyhow::Result<()> {
        let n = h.procedures().len();
        for (i, f) in self.frames.iter().enumerate() {
            anyhow::ensure!(f.proc < n, "frame {i}: no procedure #{}", f.proc);
            let p = h.procedure(f.proc);
            anyhow::ensure!(
                f.arg.len() == p.arg_dim,
                "frame {i}: argument of the wrong size"
            );
            anyhow::ensure!(
                f.arg.iter().all(|v| v.is_finite()),
                "frame {i}: non-finite argument"
            );
            // A called procedure's argument is what a call pushes: one-hot over its
            // `arg_size` values (the root's is the task, any finite vector).
            if i > 0 && !f.arg.is_empty() {
                let ones = f.arg.iter().filter(|&&v| v == 1.0).count();
                anyhow::ensure!(
                    ones == 1 && f.arg.iter().all(|&v| v == 0.0 || v == 1.0),
                    "frame {i}: the argument of {:?} must be one-hot over its {} values",
                    p.name,
                    f.arg.len()
                );
            }
            anyhow::ensure!(
                f.last.is_none_or(|c| c < p.callees.len()),
                "frame {i}: bad last callee"
            );
            anyhow::ensure!(
                (f.tau == 0) == f.last.is_none(),
                "frame {i}: step counter and last callee disagree"
            );
            if i == 0 {
                anyhow::ensure!(f.proc == h.root(), "the first frame must be the root");
            } else {
                let caller = &self.frames[i - 1];
                let called = caller.last.map(|c| h.procedure(caller.proc).callees[c]);
                anyhow::ensure!(
                    called == Some(Callee::Proc(f.proc)),
                    "frame {i} was not called by the frame below it"
                );
            }
        }
        anyhow::ensure!(self.steps <= self.max_steps, "step count beyond its limit");
        Ok(())
    }

    /// Writes into `mask` (one entry per choice) which decisions the top frame may take.
    pub fn mask(&self, h: &Hierarchy, guide: Guide, mask: &mut Vec<bool>) {
        let frame = self.top().expect("mask of an empty stack");
        let p = h.procedure(frame.proc);
        mask.clear();
        mask.resize(p.num_choices(), true);
        // Both generator and posterior: a procedure cannot return before taking a step.
        mask[0] = frame.tau > 0;
        match guide {
            Guide::Free => {}
            Guide::Observed(None) => {
                // Final step: everything returns. (A frame can only exist here with τ > 0.)
                mask.iter_mut().for_each(|m| *m = false);
                mask[0] = true;
            }
            Guide::Observed(Some(a)) => {
                // The root never terminates mid-trace.
                if self.frames.len() == 1 {
                    mask[0] = false;
                }
                for (c, callee) in p.callees.iter().enumerate() {
                    mask[1 + c] = match callee {
                        Callee::Action(b) => *b == a,
                        Callee::Proc(_) => p.callee_reaches(c, a),
                    };
                }
            }
        }
    }

    /// Applies one decision of the top frame (Algorithm 1's loop body).
    pub fn apply(&mut self, h: &Hierarchy, choice: Choice) -> Result<Event, ExecError> {
        let frame = self.frames.last_mut().ok_or(ExecError::Finished)?;
        let p = h.procedure(frame.proc);
        match choice {
            Choice::Terminate => {
                self.frames.pop();
                Ok(if self.frames.is_empty() {
                    Event::Finished
                } else {
                    Event::Returned
                })
            }
            Choice::Call { callee, arg } => {
                let Some(&c) = p.callees.get(callee) else {
                    return Err(ExecError::Masked {
                        proc: p.name.clone(),
                        choice,
                    });
                };
                let size = h.callee_arg_size(c);
                let arg_ok = match arg {
                    None => size == 0,
                    Some(v) => v < size,
                };
                if !arg_ok {
                    return Err(ExecError::BadArgument {
                        callee: h.callee_name(c).to_string(),
                        arg,
                        size,
                    });
                }
                frame.tau += 1;
                frame.last = Some(callee);
                match c {
                    Callee::Action(action) => {
                        if self.steps >= self.max_steps {
                            return Err(ExecError::TooManySteps(self.max_steps));
                        }
                        self.steps += 1;
                        Ok(Event::Acted { action, arg })
                    }
                    Callee::Proc(q) => {
                        let mut arg_vec = vec![0.0; size as usize];
                        if let Some(v) = arg {
                            arg_vec[v as usize] = 1.0;
                        }
                        self.frames.push(Frame {
                            proc: q,
                            arg: arg_vec,
                            tau: 0,
                            last: None,
                        });
                        Ok(Event::Pushed(q))
                    }
                }
            }
        }
    }

    /// Runs decisions until the step's action is taken or the episode ends. Every decision
    /// is checked against the masks of `guide`.
    pub fn run_step(
        &mut self,
        h: &Hierarchy,
        guide: Guide,
        decider: &mut dyn Decider,
    ) -> anyhow::Result<StepOutcome> {
        let mut mask = Vec::new();
        for _ in 0..h.max_decisions_per_step() {
            let Some(frame) = self.top() else {
                return Err(ExecError::Finished.into());
            };
            self.mask(h, guide, &mut mask);
            let choice = decider.decide(self, frame, &mask)?;
            if !mask.get(choice.index()).copied().unwrap_or(false) {
                return Err(ExecError::Masked {
                    proc: h.procedure(frame.proc).name.clone(),
                    choice,
                }
                .into());
            }
            match self.apply(h, choice)? {
                Event::Acted { action, arg } => return Ok(StepOutcome::Act { action, arg }),
                Event::Finished => return Ok(StepOutcome::Finished),
                Event::Returned | Event::Pushed(_) => {}
            }
        }
        Err(ExecError::TooManyDecisions(h.max_decisions_per_step()).into())
    }
}

/// Number of features a procedure's network reads from its frame (before the observation or
/// posterior context): the argument, τ if clocked, and the one-hot last callee (with "none")
/// if it sees its last call.
pub fn frame_feature_dim(h: &Hierarchy, proc: ProcId) -> usize {
    let p = h.procedure(proc);
    let last = if p.sees_last_call {
        1 + p.callees.len()
    } else {
        0
    };
    p.arg_dim + usize::from(p.clocked) + last
}

/// Appends the frame features of `frame` (see [`frame_feature_dim`]) to `out`.
/// τ is the raw step count as a float, as in the authors' code.
pub fn push_frame_features(h: &Hierarchy, frame: &Frame, out: &mut Vec<f32>) {
    let p = h.procedure(frame.proc);
    out.extend_from_slice(&frame.arg);
    if p.clocked {
        out.push(frame.tau as f32);
    }
    if p.sees_last_call {
        let start = out.len();
        out.resize(start + 1 + p.callees.len(), 0.0);
        out[start + frame.last.map_or(0, |c| 1 + c)] = 1.0;
    }
}
