//! Continuous actions in HVIL's loss: the observed value of a step's continuous action is
//! data, so wherever a decision may take that action its log-likelihood joins the action's.
//!
//! A decision of procedure `k` at a step whose action `a_t` is continuous, with `c` the callee
//! that is `a_t`: the one-step KL gains `q(c) · (−log p(y_t | c))` (the posterior is held to
//! the observed value, as to an observed argument, so only the generator's density appears),
//! and when the decision is `c` itself its `log p(z)` gains `log p(y_t | c)`, the term an
//! annotated decision (h-BC) trains. `p(y | c)` is the generator's squashed Gaussian
//! ([`crate::learn::continuous`]).

use candle_core::{Device, Result, Tensor};

use super::model::{HvilModel, Packed};
use crate::domain::Callee;

/// The value terms of one procedure's decisions (`n` each, in the group's order).
pub(super) struct ValueTerms {
    pub kl: Tensor,
    pub logp_z: Tensor,
}

/// The value terms of procedure `k`'s decisions at packed `rows`, with their `choices`, its
/// generator input `xp` and posterior log-probabilities `logq` (`n × choices`). `None` when
/// none of them is at a step taking a continuous action the procedure calls.
pub(super) fn value_terms(
    model: &HvilModel,
    k: usize,
    rows: &[u32],
    choices: &[u32],
    packed: &Packed,
    xp: &Tensor,
    logq: &Tensor,
) -> Result<Option<ValueTerms>> {
    let php = &model.generator[k];
    let Some(head) = &php.values else {
        return Ok(None);
    };
    let callees = &model.hierarchy.procedure(k).callees;
    let targets: Vec<Option<(usize, &[f32])>> = rows
        .iter()
        .map(|&row| {
            let (a, y) = packed.actions[row as usize].as_ref()?;
            let c = callees.iter().position(|&c| c == Callee::Action(*a))?;
            head.layout().get(c)?;
            Some((c, y.as_deref()?))
        })
        .collect();
    if targets.iter().all(Option::is_none) {
        return Ok(None);
    }
    let n = rows.len();
    let dev = Device::Cpu;
    let nll = head.nll_rows(&php.value_input(xp)?, &targets)?;
    let column: Vec<u32> = targets
        .iter()
        .map(|t| t.map_or(0, |(c, _)| 1 + c as u32))
        .collect();
    let chosen: Vec<f32> = targets
        .iter()
        .zip(choices)
        .map(|(t, &z)| match t {
            Some((c, _)) if z == 1 + *c as u32 => 1.0,
            _ => 0.0,
        })
        .collect();
    let q_c = logq
        .gather(&Tensor::from_vec(column, (n, 1), &dev)?, 1)?
        .squeeze(1)?
        .exp()?;
    Ok(Some(ValueTerms {
        kl: (q_c * &nll)?,
        logp_z: (nll * Tensor::from_vec(chosen, n, &dev)?)?.neg()?,
    }))
}
