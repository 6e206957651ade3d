//! The interactive-imitation drivers `hilt experiment interactive` runs: rounds of rollouts, the
//! teacher's feedback as each method asks for it (h-BC, flat DAgger, hg-DAgger), aggregation
//! and warm retrains of an HVIL policy.

use anyhow::bail;
use serde::{Deserialize, Serialize};

use crate::domain::{Hierarchy, Schema, Trace};
use crate::learn::feedback::{
    aggregate, dagger_feedback, demonstration_cost, hg_dagger_feedback, Cost, Feedback,
    LabelledRollout,
};
use crate::learn::rollout::{Expert, Rollout, Teaching};
use crate::learn::{
    self, Algorithm, NoObserver, Policy, PolicyArtifact, TrainConfig, TrainRequest, TrainResult,
};

/// How a round spends the teacher's effort.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Hierarchical behaviour cloning: more annotated demonstrations each round.
    HBc,
    /// Flat DAgger: every decision of every rollout labelled.
    Dagger,
    /// Hierarchically guided DAgger (Le et al.'s Algorithm 2).
    HgDagger,
}

impl Method {
    pub fn name(&self) -> &'static str {
        match self {
            Method::HBc => "h-bc",
            Method::Dagger => "dagger",
            Method::HgDagger => "hg-dagger",
        }
    }
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        [Method::HBc, Method::Dagger, Method::HgDagger]
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| format!("unknown method {s:?} (expected h-bc, dagger or hg-dagger)"))
    }
}

/// Feedback on one rollout, as a driver's method asks for it.
pub fn feedback(method: Method, expert: &dyn Expert, rollout: &Rollout) -> Vec<Feedback> {
    match method {
        Method::HBc => Vec::new(),
        Method::Dagger => dagger_feedback(expert, rollout),
        Method::HgDagger => hg_dagger_feedback(expert, rollout),
    }
}

/// Whether a rollout needed no correction: it passed the full inspection (hg-DAgger), or
/// every label the teacher gave agrees with the learner's choice (flat DAgger).
pub fn clean(method: Method, rollout: &Rollout, feedback: &[Feedback]) -> bool {
    match method {
        Method::HgDagger => matches!(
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
    pub policy: PolicyArtifact,
    /// Rounds run after the initial behaviour cloning.
    pub rounds: usize,
}

/// What one round did.
#[derive(Debug, Clone, PartialEq)]
pub struct RoundReport {
    pub rollouts: usize,
    /// Rollouts that passed the full inspection (hg-DAgger), or that the teacher's labels
    /// found nothing to correct (flat DAgger).
    pub passed: usize,
    pub labels: u64,
}

fn train_hvil(
    schema: &Schema,
    h: &Hierarchy,
    demos: &[Trace],
    labelled: &[LabelledRollout],
    config: &TrainConfig,
    warm: Option<&PolicyArtifact>,
) -> anyhow::Result<PolicyArtifact> {
    let req = TrainRequest {
        algorithm: Algorithm::Hvil,
        schema,
        hierarchy: Some(h),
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
        let demos: Vec<Trace> = (0..demos).map(|_| teaching.demonstrate()).collect();
        let mut cost = Cost::default();
        for d in &demos {
            let c = demonstration_cost(h, d).map_err(|e| anyhow::anyhow!("{e}"))?;
            cost.high_level_labels += c.high_level_labels;
            cost.low_level_labels += c.low_level_labels;
        }
        let policy = train_hvil(schema, h, &demos, &[], config, None)?;
        Ok(Interactive {
            method,
            demos,
            labelled: Vec::new(),
            cost,
            policy,
            rounds: 0,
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
        let mut passed = 0;
        if self.method == Method::HBc {
            for _ in 0..episodes {
                let d = teaching.demonstrate();
                let c = demonstration_cost(h, &d).map_err(|e| anyhow::anyhow!("{e}"))?;
                self.cost.high_level_labels += c.high_level_labels;
                self.cost.low_level_labels += c.low_level_labels;
                self.demos.push(d);
            }
        } else {
            let policy = Policy::load(&self.policy)?;
            for _ in 0..episodes {
                let (mut env, expert, horizon) = teaching.instance();
                let r = policy.rollout(env.as_mut(), horizon)?;
                let fb = feedback(self.method, expert.as_ref(), &r);
                for f in &fb {
                    self.cost.add_feedback(f);
                }
                passed += usize::from(clean(self.method, &r, &fb));
                self.labelled.extend(aggregate(&r, &fb));
            }
        }
        self.policy = train_hvil(
            schema,
            h,
            &self.demos,
            &self.labelled,
            config,
            Some(&self.policy),
        )?;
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
        let first = train_hvil(&schema, &h, &demos, &[], &cfg, None).unwrap();
        // A retrain that can barely move keeps the warm weights, not a fresh seed's.
        let still = TrainConfig {
            steps: 1,
            learning_rate: 1e-12,
            seed: 77,
            ..TrainConfig::default()
        };
        let again = train_hvil(&schema, &h, &demos, &[], &still, Some(&first)).unwrap();
        let fresh = train_hvil(&schema, &h, &demos, &[], &still, None).unwrap();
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
        train_hvil(&schema, &h, &[], &data, &cfg, Some(&first)).unwrap();
    }
}
