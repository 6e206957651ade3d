//! A loaded, trained policy: rollouts step by step, and evaluation on traces.

use anyhow::Result;

use super::api::*;
use crate::domain::Trace;

/// A trained policy ready for rollouts. Cheap to share between threads (`Send + Sync`).
pub struct Policy {
    config: PolicyConfig,
}

impl Policy {
    /// Rebuilds the policy's models from its artifact.
    pub fn load(artifact: &PolicyArtifact) -> Result<Policy> {
        let _ = artifact;
        anyhow::bail!("policy loading is not implemented yet")
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.config
    }

    /// A fresh rollout state for a task.
    pub fn start(&self, task: &[f32]) -> Result<RolloutState> {
        let _ = task;
        anyhow::bail!("rollouts are not implemented yet")
    }

    /// Feeds one observation and returns the policy's action (greedy).
    pub fn step(&self, state: &mut RolloutState, observation: &[f32]) -> Result<StepResult> {
        let _ = (state, observation);
        anyhow::bail!("rollouts are not implemented yet")
    }
}

/// Exact match, per-step accuracy and (for hierarchical policies on annotated traces)
/// structure recovery of `policy` on `traces`.
pub fn evaluate(policy: &Policy, traces: &[Trace]) -> Result<Evaluation> {
    let _ = (policy, traces);
    anyhow::bail!("evaluation is not implemented yet")
}

/// Trains a policy. Blocking and CPU-bound: run it on its own thread.
pub fn train(req: TrainRequest<'_>, observer: &mut dyn TrainObserver) -> Result<TrainResult> {
    let _ = (req, observer);
    anyhow::bail!("training is not implemented yet")
}
