//! Learning: candle models (HVIL's generator and posterior PHPs, the flat baselines), their
//! losses, the training loop, evaluation, and the policy artifact that serving loads.
//!
//! The entry points are [`train`] (a blocking call: run it on a worker thread, never on the
//! async runtime), [`Policy::load`] and [`evaluate`].
//!
//! The modules, each importing only those above it in this list:
//! - [`kernels`], [`lstm`], [`params`]: numerics (fused LSTM, tiny MLPs, parameters, Adam).
//! - [`grid`], [`conv`]: the convolutional encoders of image observations.
//! - `api`: the plain types (training configuration, progress, checkpoints, rollout state).
//! - [`rollout`], [`feedback`]: a learner's rollouts, and a teacher's feedback on them.
//! - [`algorithm`]: the trait an algorithm implements ([`algorithm::AlgorithmModule`]).
//! - [`hvil`], [`baselines`]: the algorithms; [`hgq`]: hg-DAgger/Q's Q-learning pieces.
//! - `registry`: the one list of algorithms, the [`Algorithm`] name, and
//!   [`TrainConfig::validate`].
//! - `trained`: a loaded [`Policy`], rollouts and evaluation.
//! - `train`: the training loop and its checkpoints.
//!
//! A new algorithm is a module beside [`hvil`] implementing [`algorithm::AlgorithmModule`],
//! and one line in [`ALGORITHMS`].

pub mod algorithm;
mod api;
pub mod baselines;
pub mod continuous;
pub mod conv;
pub mod feedback;
pub mod grid;
pub mod hgq;
pub mod hvil;
pub mod invariance;
pub mod kernels;
pub mod lstm;
pub mod params;
mod registry;
pub mod relabel;
pub mod rollout;
mod train;
mod trained;

pub use api::*;
pub use registry::{check_labelled, Algorithm, MemoryRefusal, TraceLengths, ALGORITHMS};
pub(crate) use train::kept_training_split as training_split;
pub use train::{train, TrainRequest, TrainResult};
pub use trained::{
    evaluate, score_trace, Divergence, Policy, PolicyArtifact, PolicyConfig, TraceScore,
    VALUE_TOLERANCE,
};
