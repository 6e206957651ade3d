//! Model selection on held-out demonstrations (`config.select`): which model size, and which
//! restart, to keep, decided on demos the runs did not train on.
//!
//! # Design
//!
//! A job with `config.select` holds out a part of its training demos (`holdout`, a fraction,
//! drawn deterministically from the job's seed, disjoint from the training and the validation
//! parts), trains every run — each candidate model of `candidates` (merged over
//! `config.model`) times each of `restarts` seeds — on the rest, one after the other, scores
//! each run on the held-out demos, and keeps the best. With `refit` the chosen model is then
//! trained once more, from its seed, on all the training demos.
//!
//! - **One option, not `php_hidden: "auto"`.** The same mechanism serves a capacity choice
//!   (issue 13: a width that fits a task nobody tuned for) and the choice between restarts
//!   (issue 16: a poor optimum on one demo pool). Explicit candidates keep every model field
//!   typed and checked at submit as it is today (an `"auto"` would make one field two types),
//!   work for every algorithm's fields alike (`php_hidden`, `lstm_hidden`, `hidden`, …), and
//!   let a user say what they can afford; the README gives the small sweep to start from.
//! - **Ranked by the held-out log-likelihood** (`by: "log_likelihood"`, the default): per demo
//!   `log p(actions | observations)` — for HVIL the importance-sampled estimate `log (1/K) Σ_k
//!   p(x, z_k) / q(z_k | x)` with `K = samples` call stacks drawn from the trained posterior
//!   (a lower bound in expectation that tightens with `K`, [`super::super::hvil::log_mean_exp`]),
//!   for the baselines their exact cross-entropy. It is a continuous figure: on 4 held-out demos
//!   the exact match takes 5 values and ties between candidates are the rule, where the
//!   likelihood still orders them. `by: "exact_match"` ranks by the held-out exact match, ties
//!   broken by the likelihood. Both are reported for every run.
//! - **Restarts by the held-out figure**: with `select`, restarts are ranked by it instead of
//!   the training objective (the ELBO), which a larger or luckier model can lower by fitting the
//!   training demos and not the task.
//! - **Keep or refit** (`refit`, default `false`): the kept run is the one whose held-out
//!   figures the job reports; a refit gains the held-out demos but re-rolls the optimisation
//!   (another run from the same seed on other data lands in its own optimum, the very spread
//!   restarts fight), so its figures are not those the choice was made on. `refit_from:
//!   "chosen"` starts the refit from the chosen run's weights instead: it continues the scored
//!   run on all the demos and stays in the optimum that was chosen (issue 16: on BubbleSort
//!   two hierarchies fit 20 demos alike and generalise differently, and a fresh start can
//!   land in either).
//! - Refused at submit when the job's demos cannot be split (fewer than two left after
//!   `validation_split`), with the pointer `/config/select/holdout`.
//! - Checkpoints: a run index (candidate-major, restart-minor, then the refit) and the figures
//!   of the finished runs go into every checkpoint, so a job killed mid-sweep resumes in the
//!   run it was in and reports the earlier runs' figures.

use anyhow::Result;

use super::{batch_rng, build, restart_seed, TrainRequest};
use crate::domain::Trace;
use crate::learn::api::{SelectBy, SelectConfig, SelectionRun, TrainConfig};
use crate::learn::params;
use crate::learn::trained::{score_trace, Policy, PolicyArtifact, PolicyConfig};

/// One run of a selection's sweep: which candidate, which restart, its model and seed.
#[derive(Debug, Clone)]
pub(super) struct Run {
    pub(super) candidate: usize,
    pub(super) restart: usize,
    pub(super) model: Option<serde_json::Value>,
    pub(super) seed: u64,
}

/// The sweep's runs, candidate-major: every candidate's restarts one after the other.
pub(super) fn runs(c: &TrainConfig, sel: &SelectConfig) -> Vec<Run> {
    let mut out = Vec::new();
    for (candidate, model) in sel.models(c.model.as_ref()).into_iter().enumerate() {
        for restart in 0..c.restarts {
            out.push(Run {
                candidate,
                restart,
                model: model.clone(),
                seed: restart_seed(c.seed, restart),
            });
        }
    }
    out
}

/// Splits the training demos `train` into the part the runs train on and the held-out part,
/// deterministically from `seed`; both keep the order of `train`. `None` when there are too
/// few to split (refused at submit by [`TrainConfig::check_traces`]).
pub(super) fn holdout<'a>(
    train: &[&'a Trace],
    sel: &SelectConfig,
    seed: u64,
) -> Option<(Vec<&'a Trace>, Vec<&'a Trace>)> {
    let n_hold = sel.holdout_size(train.len())?;
    let mut order: Vec<usize> = (0..train.len()).collect();
    let mut rng = batch_rng(seed, u64::MAX, 11);
    for i in (1..order.len()).rev() {
        use rand::Rng;
        order.swap(i, rng.random_range(0..=i));
    }
    let mut held = vec![false; train.len()];
    for &i in &order[order.len() - n_hold..] {
        held[i] = true;
    }
    let (h, t): (Vec<_>, Vec<_>) = train.iter().zip(&held).partition(|(_, &h)| h);
    Some((
        t.into_iter().map(|(&tr, _)| tr).collect(),
        h.into_iter().map(|(&tr, _)| tr).collect(),
    ))
}

/// A run's figures on the held-out demos.
pub(super) struct HeldOut {
    pub(super) log_likelihood: f64,
    pub(super) log_likelihood_per_step: f64,
    pub(super) exact_match: f64,
    pub(super) per_step_accuracy: f64,
}

impl HeldOut {
    /// The key runs are ranked by (higher is better), as [`SelectConfig::by`] says.
    pub(super) fn key(&self, by: SelectBy) -> (f64, f64) {
        match by {
            SelectBy::LogLikelihood => (self.log_likelihood, self.exact_match),
            SelectBy::ExactMatch => (self.exact_match, self.log_likelihood),
        }
    }

    pub(super) fn report(
        &self,
        run: &Run,
        model: serde_json::Value,
        validation: Option<f64>,
    ) -> SelectionRun {
        SelectionRun {
            candidate: run.candidate,
            restart: run.restart,
            model,
            log_likelihood: self.log_likelihood,
            log_likelihood_per_step: self.log_likelihood_per_step,
            exact_match: self.exact_match,
            per_step_accuracy: self.per_step_accuracy,
            validation_exact_match: validation,
        }
    }
}

/// The mean held-out log-likelihood per demo and per step of per-demo estimates `ll` of
/// demos `lengths` steps long.
pub(super) fn mean_log_likelihood(ll: &[f64], lengths: &[usize]) -> (f64, f64) {
    let total: f64 = ll.iter().sum();
    let steps: usize = lengths.iter().sum();
    (total / ll.len().max(1) as f64, total / steps.max(1) as f64)
}

/// Scores the weights `tensors` of a run of model `model` on the held-out demos: the
/// log-likelihood estimate (the same draws for every run: the RNG depends on the job's seed
/// only), and exact match and per-step accuracy of the greedy policy.
pub(super) fn score(
    req: &TrainRequest<'_>,
    c: &TrainConfig,
    sel: &SelectConfig,
    model: Option<&serde_json::Value>,
    tensors: &std::collections::HashMap<String, candle_core::Tensor>,
    held: &[&Trace],
) -> Result<HeldOut> {
    let cfg = TrainConfig {
        model: model.cloned(),
        ..c.clone()
    };
    let learner = build(
        req.algorithm,
        req.schema,
        req.hierarchy,
        held.to_vec(),
        &[],
        &cfg,
    )?;
    learner.params().load(tensors)?;
    let mut rng = batch_rng(c.seed, u64::MAX, 13);
    let items: Vec<usize> = (0..held.len()).collect();
    let ll = learner.log_likelihood(&items, sel.samples, &mut rng)?;
    let lengths: Vec<usize> = held.iter().map(|t| t.len()).collect();
    let (log_likelihood, log_likelihood_per_step) = mean_log_likelihood(&ll, &lengths);
    let policy = Policy::load(&PolicyArtifact {
        config: PolicyConfig {
            algorithm: req.algorithm,
            schema: req.schema.clone(),
            hierarchy: req.hierarchy.map(|h| h.spec().clone()),
            model: learner.model_config(),
        },
        weights: params::to_safetensors(tensors, None)?,
    })?;
    let (mut exact, mut correct) = (0, 0);
    for t in held {
        let s = score_trace(&policy, t)?;
        exact += usize::from(s.exact);
        correct += s.correct_steps;
    }
    Ok(HeldOut {
        log_likelihood,
        log_likelihood_per_step,
        exact_match: exact as f64 / held.len().max(1) as f64,
        per_step_accuracy: correct as f64 / lengths.iter().sum::<usize>().max(1) as f64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mean_held_out_log_likelihood_is_per_demo_and_per_step_by_hand() {
        // Two demos of 3 and 5 steps, log-likelihoods −2 and −6: −4 per demo, −1 per step.
        let (per_demo, per_step) = mean_log_likelihood(&[-2.0, -6.0], &[3, 5]);
        assert_eq!((per_demo, per_step), (-4.0, -1.0));
    }

    #[test]
    fn the_held_out_demos_are_disjoint_from_the_training_ones_and_drawn_from_the_seed() {
        use crate::envs::bubblesort;
        let demos: Vec<Trace> = (0..10u8)
            .map(|i| {
                bubblesort::demonstrate(bubblesort::Env::new(vec![i % 3, 2, 1]))
                    .without_annotation()
            })
            .collect();
        let refs: Vec<&Trace> = demos.iter().collect();
        let sel = SelectConfig {
            holdout: 0.3,
            ..SelectConfig::default()
        };
        let pos = |ts: &[&Trace]| -> Vec<usize> {
            ts.iter()
                .map(|&t| refs.iter().position(|&r| std::ptr::eq(r, t)).unwrap())
                .collect()
        };
        let (train, held) = holdout(&refs, &sel, 3).unwrap();
        let (tp, hp) = (pos(&train), pos(&held));
        assert_eq!(hp.len(), 3);
        assert_eq!(tp.len(), 7);
        assert!(hp.iter().all(|h| !tp.contains(h)), "{tp:?} {hp:?}");
        let mut all: Vec<usize> = tp.iter().chain(&hp).copied().collect();
        all.sort();
        assert_eq!(all, (0..10).collect::<Vec<_>>());
        // Both keep the demos' order; the same seed holds out the same demos, others others.
        assert!(tp.windows(2).all(|w| w[0] < w[1]) && hp.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(pos(&holdout(&refs, &sel, 3).unwrap().1), hp);
        let others: Vec<Vec<usize>> = (4..8)
            .map(|s| pos(&holdout(&refs, &sel, s).unwrap().1))
            .collect();
        assert!(others.iter().any(|o| *o != hp), "{others:?}");
        assert!(holdout(&refs[..1], &sel, 3).is_none());
    }

    #[test]
    fn a_refit_from_the_chosen_run_starts_where_that_run_ended_and_one_from_its_seed_afresh() {
        use crate::envs::bubblesort;
        use crate::learn::api::{Checkpoint, Control, Progress, RefitFrom, TrainObserver};
        use crate::learn::{Algorithm, TrainResult};
        /// The loss of every batch, by step.
        struct Losses(Vec<(usize, f64)>);
        impl TrainObserver for Losses {
            fn progress(&mut self, p: &Progress) -> Control {
                self.0.push((p.step, p.loss));
                Control::Continue
            }
            fn checkpoint(&mut self, _: &Checkpoint) -> Result<()> {
                Ok(())
            }
        }
        let demos: Vec<Trace> = (0..10u8)
            .map(|i| bubblesort::demonstrate(bubblesort::Env::new(vec![i % 4, 3, 1, 2])))
            .collect();
        let schema = bubblesort::schema();
        let steps = 2000;
        let losses = |from: RefitFrom| {
            let config = TrainConfig {
                steps,
                seed: 2,
                select: Some(SelectConfig {
                    refit: true,
                    refit_from: from,
                    ..SelectConfig::default()
                }),
                ..TrainConfig::default()
            };
            let mut seen = Losses(Vec::new());
            let req = TrainRequest {
                algorithm: Algorithm::BcMlp,
                schema: &schema,
                hierarchy: None,
                traces: &demos,
                config: &config,
                resume: None,
                labelled: &[],
                warm_start: None,
            };
            let r = crate::learn::train(req, &mut seen).unwrap();
            assert!(matches!(r, TrainResult::Finished { .. }));
            seen.0
        };
        let (chosen, seed) = (losses(RefitFrom::Chosen), losses(RefitFrom::Seed));
        // The sweep (one run) is the same in both; the refit is the second run.
        let sweep = |l: &[(usize, f64)]| {
            l.iter()
                .filter(|r| r.0 <= steps)
                .copied()
                .collect::<Vec<_>>()
        };
        assert_eq!(sweep(&chosen), sweep(&seed));
        let (began, ended) = (sweep(&chosen)[0].1, sweep(&chosen).last().unwrap().1);
        let first_refit = |l: &[(usize, f64)]| l.iter().find(|r| r.0 > steps).unwrap().1;
        let (c, s) = (first_refit(&chosen), first_refit(&seed));
        // From the chosen weights the refit's first batch is nearer where the sweep ended than
        // where it began; from the seed it starts untrained again, as the sweep did.
        let middle = (began + ended) / 2.0;
        assert!(
            c < middle,
            "from chosen: {c}; the sweep went from {began} to {ended}"
        );
        assert!(
            s > middle,
            "from the seed: {s}; the sweep went from {began} to {ended}"
        );
    }

    #[test]
    fn the_holdout_is_sized_as_configured_and_never_empties_either_side() {
        let sel = |h| SelectConfig {
            holdout: h,
            ..SelectConfig::default()
        };
        assert_eq!(sel(0.2).holdout_size(20), Some(4));
        assert_eq!(sel(0.2).holdout_size(2), Some(1));
        assert_eq!(sel(0.01).holdout_size(5), Some(1));
        assert_eq!(sel(0.5).holdout_size(3), Some(2));
        assert_eq!(sel(0.2).holdout_size(1), None);
        assert_eq!(sel(0.2).holdout_size(0), None);
    }
}
