//! Sampling HVIL's call stacks: a PHP set deciding greedily or from its masked softmax, and a
//! batch's stacks drawn from the posterior (or replayed from annotations), in plain Rust and
//! without gradient.

use rand::Rng;

use super::model::{CpuHvil, CpuPhp, HvilModel, Packed};
use crate::domain::{Callee, Hierarchy, ProcId, Trace};
use crate::learn::algorithm::CpuArgHead;
use crate::learn::conv::CpuConv;
use crate::learn::kernels;
use crate::policy::executor::{self, CallStack, Choice, Decider, Frame, Guide};

/// Picks decisions from a PHP set reading `[frame features ‖ input row]`: greedily, or by
/// sampling from the masked softmax.
pub struct PhpDecider<'a> {
    pub h: &'a Hierarchy,
    pub phps: &'a [CpuPhp],
    /// The current step's input row (`o_t` for the generator, `b_t` for the posterior).
    pub input: &'a [f32],
    /// `None`: greedy; `Some`: sample.
    pub rng: Option<&'a mut rand::rngs::StdRng>,
    /// Every decision taken, if recording.
    pub record: Option<&'a mut Vec<Recorded>>,
    /// The observed argument of the step's action (the posterior on a trace): the action
    /// callee the masks allow takes it. `None`: the argument is chosen.
    pub action_arg: Option<u32>,
    /// Image observations: `input` is the raw observation, which these encoders (one shared,
    /// or one per procedure) embed, once per step and encoder, before a PHP reads it.
    encoders: &'a [CpuConv],
    /// Per procedure, its encoder's index in `encoders`.
    encoder_of: &'a [usize],
    embedded: Vec<Option<Vec<f32>>>,
    scratch: Vec<f32>,
}

/// A decision as the loss needs it.
#[derive(Debug, Clone)]
pub struct Recorded {
    pub proc: ProcId,
    /// The frame had taken no step yet (τ = 0): the generator may not terminate.
    pub fresh: bool,
    pub features: Vec<f32>,
    pub choice: usize,
    pub mask_q: Vec<bool>,
    /// The chosen callee's argument, if it takes one.
    pub arg: Option<u32>,
    /// The posterior's mask over the argument head's output (every callee's slice; empty when
    /// no callee of the procedure takes an argument): see [`arg_mask`].
    pub arg_mask_q: Vec<bool>,
}

/// Which arguments the posterior may choose, slice by slice of `head`: an action callee the
/// choice mask allows takes the observed argument `action_arg` (when given); every other
/// argument is free (a procedure's argument is latent).
pub fn arg_mask(
    h: &Hierarchy,
    proc: ProcId,
    head: Option<&CpuArgHead>,
    mask: &[bool],
    action_arg: Option<u32>,
) -> Vec<bool> {
    let Some(head) = head else {
        return Vec::new();
    };
    let mut m = vec![true; head.slices.width()];
    let p = h.procedure(proc);
    if let Some(v) = action_arg {
        for (c, o, size) in head.slices.with_args() {
            if matches!(p.callees[c], Callee::Action(_)) && mask[1 + c] {
                m[o..o + size].iter_mut().for_each(|x| *x = false);
                m[o + v as usize] = true;
            }
        }
    }
    m
}

impl<'a> PhpDecider<'a> {
    pub fn new(h: &'a Hierarchy, phps: &'a [CpuPhp], input: &'a [f32]) -> Self {
        PhpDecider {
            h,
            phps,
            input,
            rng: None,
            record: None,
            action_arg: None,
            encoders: &[],
            encoder_of: &[],
            embedded: Vec::new(),
            scratch: Vec::new(),
        }
    }

    /// The generator deciding on observation `obs` (embedded first when it is an image).
    pub fn generator(h: &'a Hierarchy, cpu: &'a CpuHvil, obs: &'a [f32]) -> Self {
        PhpDecider {
            encoders: &cpu.generator_encoders,
            encoder_of: &cpu.encoder_of,
            embedded: vec![None; cpu.generator_encoders.len()],
            ..PhpDecider::new(h, &cpu.generator, obs)
        }
    }
}

impl Decider for PhpDecider<'_> {
    fn decide(&mut self, _: &CallStack, f: &Frame, mask: &[bool]) -> anyhow::Result<Choice> {
        self.scratch.clear();
        executor::push_frame_features(self.h, f, &mut self.scratch);
        let nf = self.scratch.len();
        let input = match self.encoders.len() {
            0 => self.input,
            n => {
                let e = if n == 1 { 0 } else { self.encoder_of[f.proc] };
                let input = self.input;
                self.embedded[e]
                    .get_or_insert_with(|| self.encoders[e].embed(input))
                    .as_slice()
            }
        };
        self.scratch.extend_from_slice(input);
        let phps = self.phps;
        let php = &phps[f.proc];
        let logits = php.logits(&self.scratch);
        let index = match self.rng.as_deref_mut() {
            None => kernels::argmax_masked(&logits, mask),
            Some(rng) => sample_masked(&logits, mask, rng),
        };
        let head = php.args.as_ref();
        let arg_mask_q = arg_mask(self.h, f.proc, head, mask, self.action_arg);
        // The chosen callee's argument, from its slice of the argument head.
        let arg = match (head, index.checked_sub(1)) {
            (Some(head), Some(c)) => head.slices.get(c).map(|(o, size)| {
                let y = head.logits(&self.scratch);
                let (y, m) = (&y[o..o + size], &arg_mask_q[o..o + size]);
                (match self.rng.as_deref_mut() {
                    None => kernels::argmax_masked(y, m),
                    Some(rng) => sample_masked(y, m, rng),
                }) as u32
            }),
            _ => None,
        };
        if let Some(rec) = self.record.as_deref_mut() {
            rec.push(Recorded {
                proc: f.proc,
                fresh: f.tau == 0,
                features: self.scratch[..nf].to_vec(),
                choice: index,
                mask_q: mask.to_vec(),
                arg,
                arg_mask_q,
            });
        }
        Ok(Choice::from_index(index, arg))
    }
}

/// Draws an index from `softmax(logits)` restricted to `mask`.
pub fn sample_masked(logits: &[f32], mask: &[bool], rng: &mut impl Rng) -> usize {
    let max = logits
        .iter()
        .zip(mask)
        .filter(|(_, &m)| m)
        .map(|(&l, _)| l)
        .fold(f32::NEG_INFINITY, f32::max);
    let weights: Vec<f32> = logits
        .iter()
        .zip(mask)
        .map(|(&l, &m)| if m { (l - max).exp() } else { 0.0 })
        .collect();
    let total: f32 = weights.iter().sum();
    let mut u = rng.random::<f32>() * total;
    let mut last = 0;
    for (i, &w) in weights.iter().enumerate() {
        if w > 0.0 {
            last = i;
            if u < w {
                return i;
            }
            u -= w;
        }
    }
    last
}

/// How a decision enters the loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DecisionKind {
    /// Sampled from `q`: analytic KL plus the score-function term.
    Sampled,
    /// Given by the teacher's annotation: `−log p(z) − log q(z)`.
    Annotated,
}

/// Every decision of a batch, in execution order per trace.
pub struct BatchDecisions {
    /// `(trace, row, kind, decision)`.
    pub decisions: Vec<(usize, usize, DecisionKind, Recorded)>,
}

/// Samples call stacks for the batch from the posterior (annotated traces replay their
/// annotation instead). No gradient: plain Rust on `cpu`'s weights, reading the posterior
/// context `ctx` (`rows × 2H`, the values of [`HvilModel::packed_context`]).
pub fn sample_batch(
    model: &HvilModel,
    cpu: &CpuHvil,
    traces: &[&Trace],
    packed: &Packed,
    ctx: &[f32],
    rng: &mut rand::rngs::StdRng,
    annotations: &[Option<Vec<Vec<Choice>>>],
) -> anyhow::Result<BatchDecisions> {
    let h = &model.hierarchy;
    let cw = 2 * model.cfg.lstm_hidden;
    let mut decisions = Vec::new();
    for (i, trace) in traces.iter().enumerate() {
        let seq = packed.seqs[i];
        let mut stack = CallStack::new(h, trace.task(), trace.len());
        for t in 0..trace.len() {
            let row = seq.start + t;
            let mut rec = Vec::new();
            let guide = Guide::Observed(trace.action(t));
            let kind = match &annotations[i] {
                None => {
                    let mut d = PhpDecider::new(h, &cpu.posterior, &ctx[row * cw..(row + 1) * cw]);
                    d.rng = Some(rng);
                    d.record = Some(&mut rec);
                    d.action_arg = trace.action_arg(t);
                    stack.run_step(h, guide, &mut d)?;
                    DecisionKind::Sampled
                }
                Some(choices) => {
                    let mut d = Replayed {
                        h,
                        phps: &cpu.posterior,
                        action_arg: trace.action_arg(t),
                        choices: &choices[t],
                        next: 0,
                        record: &mut rec,
                    };
                    stack.run_step(h, guide, &mut d)?;
                    DecisionKind::Annotated
                }
            };
            decisions.extend(rec.into_iter().map(|r| (i, row, kind, r)));
        }
    }
    Ok(BatchDecisions { decisions })
}

/// The step's next annotated choice (`next` counts those taken).
fn next_annotated(choices: &[Choice], next: &mut usize) -> anyhow::Result<Choice> {
    let c = *choices
        .get(*next)
        .ok_or_else(|| anyhow::anyhow!("annotation ran out of decisions"))?;
    *next += 1;
    Ok(c)
}

/// Replays known choices, recording them like sampled ones.
struct Replayed<'a> {
    h: &'a Hierarchy,
    /// The posterior's PHPs (for the shape of their argument heads).
    phps: &'a [CpuPhp],
    action_arg: Option<u32>,
    choices: &'a [Choice],
    next: usize,
    record: &'a mut Vec<Recorded>,
}

impl Decider for Replayed<'_> {
    fn decide(&mut self, _: &CallStack, f: &Frame, mask: &[bool]) -> anyhow::Result<Choice> {
        let c = next_annotated(self.choices, &mut self.next)?;
        let mut features = Vec::new();
        executor::push_frame_features(self.h, f, &mut features);
        self.record.push(Recorded {
            proc: f.proc,
            fresh: f.tau == 0,
            features,
            choice: c.index(),
            mask_q: mask.to_vec(),
            arg: match c {
                Choice::Call { arg, .. } => arg,
                Choice::Terminate => None,
            },
            arg_mask_q: arg_mask(
                self.h,
                f.proc,
                self.phps[f.proc].args.as_ref(),
                mask,
                self.action_arg,
            ),
        });
        Ok(c)
    }
}

/// The teacher's decisions of an annotated trace with the frames they were taken in: per
/// decision its time step, frame and choice (the labels a generator-only loss reads, see
/// [`HvilConfig::train_posterior`](super::HvilConfig::train_posterior)). `choices` is the
/// trace's replayed annotation ([`crate::policy::replay_annotation`]).
pub fn annotated_frames(
    h: &Hierarchy,
    trace: &Trace,
    choices: &[Vec<Choice>],
) -> anyhow::Result<Vec<(usize, Frame, Choice)>> {
    struct Frames<'a> {
        t: usize,
        choices: &'a [Choice],
        next: usize,
        out: &'a mut Vec<(usize, Frame, Choice)>,
    }
    impl Decider for Frames<'_> {
        fn decide(&mut self, _: &CallStack, f: &Frame, _: &[bool]) -> anyhow::Result<Choice> {
            let c = next_annotated(self.choices, &mut self.next)?;
            self.out.push((self.t, f.clone(), c));
            Ok(c)
        }
    }
    let mut out = Vec::new();
    let mut stack = CallStack::new(h, trace.task(), trace.len());
    for (t, step) in choices.iter().enumerate().take(trace.len()) {
        let mut d = Frames {
            t,
            choices: step,
            next: 0,
            out: &mut out,
        };
        stack.run_step(h, Guide::Observed(trace.action(t)), &mut d)?;
    }
    Ok(out)
}
