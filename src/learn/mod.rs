//! Learning: candle models (HVIL's generator and posterior PHPs, the flat baselines), their
//! losses, the training loop, evaluation, and the policy artifact that serving loads.
//!
//! The entry points are [`train`] (a blocking call: run it on a worker thread, never on the
//! async runtime), [`Policy::load`] and [`evaluate`].

mod api;
pub mod baselines;
pub mod hvil;
pub mod interactive;
pub mod kernels;
pub mod lstm;
pub mod params;
#[cfg(test)]
mod reproducible;
mod train;
mod trained;

pub use api::*;
pub use train::train;
pub use trained::{evaluate, score_trace, Divergence, Policy, TraceScore, MAX_ROLLOUT_STEPS};
