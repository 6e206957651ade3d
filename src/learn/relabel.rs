//! Hindsight goal relabelling (goal-conditioned behaviour cloning): a demonstration that
//! reached a state is a demonstration of reaching it, whatever goal it was commanded.
//!
//! The schema names the goal as observation dimensions ([`GoalSpec`]): `achieved` (where the
//! agent is in goal space) and `desired` (the commanded goal, fed with every observation, so
//! a served policy is conditioned on the session's goal as it is). A job's `config.relabel`
//! rewrites its demonstrations before training:
//!
//! - `final`: each demonstration with its `desired` dimensions, at every step, set to the
//!   `achieved` value of its last observation (the goal it ended at);
//! - `future`: besides, `k` prefixes of each demonstration `o_0 … o_T`: for a cut `j` drawn
//!   from `1..=T` (distinct cuts, seeded), the steps `0..j` with the termination at `o_j`,
//!   every `desired` set to the `achieved` value of `o_j`: the goal the prefix reached.
//!
//! `keep_original` also keeps each demonstration as it was (its commanded goal). The
//! annotation (call stacks) of a whole demonstration is kept; a cut prefix is trained
//! unannotated (its open frames would need closing at the cut).

use anyhow::{Context, Result};
use rand::{seq::index, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::domain::{FieldError, GoalSpec, Schema, Trace};

/// `config.relabel` of a training job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Relabel {
    pub strategy: RelabelStrategy,
    /// `future`: relabelled prefixes per demonstration (at most its length; default 4).
    #[serde(default = "default_k")]
    pub k: usize,
    /// Keep each demonstration with its commanded goal as well (default false).
    #[serde(default)]
    pub keep_original: bool,
}

fn default_k() -> usize {
    4
}

/// Which reached goals a demonstration is relabelled with (see the module's documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RelabelStrategy {
    Final,
    Future,
}

impl Relabel {
    /// The most prefixes per demonstration.
    pub const MAX_K: usize = 64;

    /// Checks the option itself (pointers relative to it); whether the dataset declares a
    /// goal is checked at submit against its schema ([`Relabel::check_schema`]).
    pub fn check(&self) -> Result<(), FieldError> {
        if !(1..=Self::MAX_K).contains(&self.k) {
            return Err(FieldError::new(
                "/k",
                format!("must be between 1 and {}", Self::MAX_K),
            ));
        }
        Ok(())
    }

    /// The schema's goal, or an error (pointer relative to the option) saying why relabelling
    /// cannot run on it.
    pub fn check_schema<'a>(&self, schema: &'a Schema) -> Result<&'a GoalSpec, FieldError> {
        schema.goal().ok_or_else(|| {
            FieldError::new(
                "",
                "relabelling needs goal dimensions, and the dataset's schema declares none: \
                 create the dataset with \"goal\": {\"achieved\": [...], \"desired\": [...]} \
                 (observation dimensions)",
            )
        })
    }

    /// The relabelled training set of `traces` (each one's outputs in order: the original if
    /// kept, the `final` relabelling, then the `future` prefixes by cut). Deterministic in
    /// `seed`.
    pub fn apply(&self, schema: &Schema, traces: &[Trace], seed: u64) -> Result<Vec<Trace>> {
        let goal = self
            .check_schema(schema)
            .map_err(|e| anyhow::anyhow!("{}", e.message))?;
        let mut out = Vec::new();
        for (i, trace) in traces.iter().enumerate() {
            if self.keep_original {
                out.push(trace.clone());
            }
            let last = trace.len() - 1;
            out.push(relabelled(schema, goal, trace, last)?);
            if self.strategy == RelabelStrategy::Future {
                for j in cuts(last, self.k, seed, i as u64) {
                    if j != last {
                        out.push(relabelled(schema, goal, trace, j)?);
                    }
                }
            }
        }
        Ok(out)
    }
}

/// Distinct cuts in `1..=last`, `min(k, last)` of them, ascending; drawn from `seed` and the
/// demonstration's index.
pub fn cuts(last: usize, k: usize, seed: u64, trace: u64) -> Vec<usize> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(
        seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ trace.wrapping_add(0x5E_ED0F_C075),
    );
    let mut v: Vec<usize> = index::sample(&mut rng, last, k.min(last))
        .into_iter()
        .map(|c| c + 1)
        .collect();
    v.sort_unstable();
    v
}

/// The prefix of `trace` ending (terminating) at step `end`, every observation's `desired`
/// dimensions set to the `achieved` ones of observation `end`. `end` = the last step keeps
/// the whole demonstration and its annotation.
pub fn relabelled(schema: &Schema, goal: &GoalSpec, trace: &Trace, end: usize) -> Result<Trace> {
    let reached: Vec<f32> = goal
        .achieved
        .iter()
        .map(|&d| trace.observation(end)[d])
        .collect();
    let mut spec = trace.to_spec(schema);
    if end + 1 < spec.steps.len() {
        spec.steps.truncate(end + 1);
        let stop = &mut spec.steps[end];
        stop.action = None;
        stop.arg = None;
        stop.value = None;
        spec.annotation = None;
    }
    for step in &mut spec.steps {
        for (&d, &g) in goal.desired.iter().zip(&reached) {
            step.observation[d] = g;
        }
    }
    Trace::parse(spec, schema)
        .map_err(|e| anyhow::anyhow!("{}: {}", e.pointer, e.message))
        .context("relabelling a demonstration")
}
