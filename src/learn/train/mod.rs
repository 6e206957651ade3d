//! The training loop shared by every algorithm: batches drawn with replacement, Adam with
//! coupled weight decay, validation at intervals with the best model kept, early stopping,
//! restarts, checkpoints ([`checkpoint`]), progress and cooperative cancel. The algorithm
//! comes in as a [`Learner`] its module builds.

mod checkpoint;
mod select;

use std::collections::HashMap;
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use candle_core::Tensor;
use rand::{Rng, SeedableRng};

use super::algorithm::{Learner, LearnerInput};
use super::api::*;
use super::feedback::LabelledRollout;
use super::invariance;
use super::kernels;
use super::params::{self, Adam, Params};
use super::registry::Algorithm;
use super::trained::{evaluate, Policy, PolicyArtifact, PolicyConfig};
use crate::domain::{Hierarchy, Schema, Trace};
use checkpoint::{read_checkpoint, save_checkpoint, Candidate, LoopState};

/// Everything a training run needs.
pub struct TrainRequest<'a> {
    pub algorithm: Algorithm,
    pub schema: &'a Schema,
    /// Required by an algorithm that needs one (HVIL); ignored by the flat baselines.
    pub hierarchy: Option<&'a Hierarchy>,
    pub traces: &'a [Trace],
    pub config: &'a TrainConfig,
    /// Resume from this checkpoint instead of starting at step 0.
    pub resume: Option<&'a Checkpoint>,
    /// The teacher's labels on learner rollouts (interactive imitation), trained beside the
    /// traces; only for an algorithm that learns labels (HVIL).
    pub labelled: &'a [LabelledRollout],
    /// Initialise the weights from this policy (a DAgger round retrains its predecessor); its
    /// model sizes replace `config.model`.
    pub warm_start: Option<&'a PolicyArtifact>,
}

/// How a training run ended.
// Returned once per run: the size difference of the variants costs nothing.
#[allow(clippy::large_enum_variant)]
pub enum TrainResult {
    Finished {
        policy: PolicyArtifact,
        metrics: TrainMetrics,
    },
    Cancelled {
        step: usize,
    },
}

/// The training objective of `learner` over all `n` training items, per item (HVIL: the
/// negative ELBO estimate; BC: the cross-entropy). Restarts are ranked by it.
fn objective(learner: &dyn Learner, n: usize) -> Result<f64> {
    let mut rng = batch_rng(0x0B1E_C71E, 0, 0);
    let samples = learner.objective_samples();
    let all: Vec<usize> = (0..n).collect();
    let mut total = 0.0;
    for _ in 0..samples {
        for chunk in all.chunks(8) {
            total += learner.loss(chunk, &mut rng)?.report;
        }
    }
    Ok(total / (n * samples) as f64)
}

/// The learner of one restart, built by the algorithm's module from weights drawn from
/// `config.seed`.
fn build<'a>(
    algorithm: Algorithm,
    schema: &'a Schema,
    hierarchy: Option<&'a Hierarchy>,
    traces: Vec<&'a Trace>,
    labelled: &'a [LabelledRollout],
    config: &'a TrainConfig,
) -> Result<Box<dyn Learner + 'a>> {
    let (params, vb) = Params::seeded(config.seed);
    algorithm.module().learner(LearnerInput {
        schema,
        hierarchy,
        traces,
        labelled,
        model: config.model.as_ref(),
        params,
        vb,
    })
}

/// A deterministic RNG per batch, so that a resumed run draws what the original would have.
fn batch_rng(seed: u64, batch: u64, part: u64) -> rand::rngs::StdRng {
    // SplitMix64 over the three numbers.
    let mut z = seed
        .wrapping_add(batch.wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .wrapping_add(part.wrapping_mul(0xD1B5_4A32_D192_ED03));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    rand::rngs::StdRng::seed_from_u64(z ^ (z >> 31))
}

type Grads = Vec<Option<Vec<f32>>>;

/// Summed gradients of a batch, its loss and report figure, and the learner's updates.
struct BatchGrads {
    grads: Grads,
    loss: f64,
    report: f64,
    updates: Vec<(usize, Vec<f32>)>,
}

/// Gradients of the summed loss of `batch`, split over `threads` threads.
fn gradients(
    learner: &dyn Learner,
    adam: &Adam,
    batch: &[usize],
    threads: usize,
    seed: u64,
    batch_no: u64,
) -> Result<BatchGrads> {
    let run = |part: &[usize], k: u64| -> Result<BatchGrads> {
        let _denormals = kernels::flush_denormals();
        let mut rng = batch_rng(seed, batch_no, k);
        let out = learner.loss(part, &mut rng)?;
        let loss = f64::from(out.loss.to_scalar::<f32>()?);
        let grads = out.loss.backward()?;
        Ok(BatchGrads {
            grads: adam.collect(&grads)?,
            loss,
            report: out.report,
            updates: out.updates,
        })
    };
    let threads = threads.clamp(1, batch.len());
    if threads == 1 {
        return run(batch, 0);
    }
    let chunk = batch.len().div_ceil(threads);
    let parts: Vec<Result<BatchGrads>> = std::thread::scope(|s| {
        let handles: Vec<_> = batch
            .chunks(chunk)
            .enumerate()
            .map(|(k, part)| s.spawn(move || run(part, k as u64)))
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a training thread panicked"))
            .collect()
    });
    let mut iter = parts.into_iter();
    let mut total = iter.next().expect("at least one part")?;
    for part in iter {
        let part = part?;
        total.loss += part.loss;
        total.report += part.report;
        total.updates.extend(part.updates);
        for (acc, g) in total.grads.iter_mut().zip(part.grads) {
            match (acc.as_mut(), g) {
                (Some(a), Some(g)) => a.iter_mut().zip(g).for_each(|(x, y)| *x += y),
                (None, Some(g)) => *acc = Some(g),
                (_, None) => {}
            }
        }
    }
    Ok(total)
}

/// Splits the traces into training and validation sets, deterministically from the seed.
pub(crate) fn split<'a>(
    traces: &'a [Trace],
    c: &TrainConfig,
    has_labels: bool,
) -> Result<(Vec<&'a Trace>, Vec<Trace>)> {
    let take = c.max_traces.unwrap_or(usize::MAX).min(traces.len());
    let mut all: Vec<&Trace> = traces[..take].iter().collect();
    if all.is_empty() {
        if has_labels {
            return Ok((all, Vec::new()));
        }
        bail!("there are no traces to train on");
    }
    let (_, n_val) = crate::learn::api::validation_sizes(c.validation_split, all.len());
    let mut rng = batch_rng(c.seed, u64::MAX, 7);
    for i in (1..all.len()).rev() {
        all.swap(i, rng.random_range(0..=i));
    }
    let val = all
        .split_off(all.len() - n_val)
        .into_iter()
        .cloned()
        .collect();
    Ok((all, val))
}

/// The seed of restart `r` (restart 0 uses the configured seed itself).
fn restart_seed(seed: u64, r: usize) -> u64 {
    seed.wrapping_add((r as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// Trains a policy. Blocking and CPU-bound: run it on its own thread.
///
/// With `config.restarts > 1` it trains that many models from different seeds, one after the
/// other, and keeps the one with the best validation score, or, without a validation split,
/// the lowest training objective (the negative ELBO for HVIL): latent-structure models have
/// local optima, and the objective on the training demos alone tells them apart.
///
/// With `config.select` it holds out part of the training demos, trains every candidate
/// model × restart on the rest, and keeps the run that explains the held-out demos best
/// (see [`select`]); the result's metrics report every run's held-out figures.
pub fn train(req: TrainRequest<'_>, observer: &mut dyn TrainObserver) -> Result<TrainResult> {
    let _denormals = kernels::flush_denormals();
    let c = req.config;
    c.validate(req.algorithm)
        .map_err(|e| anyhow::anyhow!("config{}: {}", e.pointer.replace('/', "."), e.message))?;
    let (train_set, validation) = split(req.traces, c, !req.labelled.is_empty())?;
    ensure!(
        req.warm_start.is_none() || c.select.is_none(),
        "config.select: a warm-started job trains its policy's model, it has none to select"
    );
    let model_override;
    let c = match req.warm_start {
        Some(ws) => {
            ensure!(
                ws.config.algorithm == req.algorithm,
                "warm_start: the policy was trained with {}, not {}",
                ws.config.algorithm.name(),
                req.algorithm.name()
            );
            ensure!(
                ws.config.schema == *req.schema
                    && ws.config.hierarchy.as_ref() == req.hierarchy.map(|h| h.spec()),
                "warm_start: the policy's schema or hierarchy differs from the dataset's"
            );
            // The warm policy's sizes win: its weights must fit the model.
            model_override = TrainConfig {
                model: Some(ws.config.model.clone()),
                ..c.clone()
            };
            &model_override
        }
        None => c,
    };
    let warm = match req.warm_start {
        Some(ws) => Some(
            params::from_safetensors(&ws.weights)
                .context("warm_start weights")?
                .0,
        ),
        None => None,
    };
    let reports_kl = req.algorithm.module().reports_kl();
    // A selection's sweep (candidates × restarts), then its refit; else the restarts.
    let select = c.select.as_ref();
    let sweep: Vec<select::Run> = match select {
        Some(sel) => select::runs(c, sel),
        None => (0..c.restarts)
            .map(|r| select::Run {
                candidate: 0,
                restart: r,
                model: c.model.clone(),
                seed: restart_seed(c.seed, r),
            })
            .collect(),
    };
    let refit = select.is_some_and(|s| s.refit);
    let n_runs = sweep.len() + usize::from(refit);
    let (sweep_train, held) = match select {
        Some(sel) => select::holdout(&train_set, sel, c.seed).context(
            "config.select: too few demos to hold any out (at least 2 must remain after the \
             validation split)",
        )?,
        None => (train_set.clone(), Vec::new()),
    };
    // Images under the schema's invariance train beside the demos they are images of, never
    // beside validation or held-out demos. A demo's images depend on its content only, so
    // the sweep's demos (a selection's, less the held-out ones) get the images they have in
    // the refit's set. Fewer per demo if they would pass the most traces a job trains on (a
    // dataset grown since the job was accepted).
    let per_demo = invariance::per_demo(req.schema, c.invariant_images, train_set.len())
        .min((invariance::MAX_TRACES / train_set.len().max(1)).saturating_sub(1));
    let images = invariance::images(req.schema, &train_set, per_demo, c.seed);
    let sweep_own_images = match select {
        Some(_) => invariance::images(req.schema, &sweep_train, per_demo, c.seed),
        None => Vec::new(),
    };
    let train_images: Vec<&Trace> = train_set.iter().copied().chain(&images).collect();
    let sweep_images: Vec<&Trace> = match select {
        Some(_) => sweep_train
            .iter()
            .copied()
            .chain(&sweep_own_images)
            .collect(),
        None => train_images.clone(),
    };
    let total_steps = c.steps * n_runs;
    let mut resume = match req.resume {
        Some(ckpt) => Some(read_checkpoint(ckpt)?),
        None => None,
    };
    let first = resume.as_ref().map_or(0, |r| r.restart);
    ensure!(
        first < n_runs,
        "the checkpoint is of run {first}, past this job's {n_runs}"
    );
    let mut chosen: Option<Candidate> = resume.as_mut().and_then(|r| r.candidate.take());
    let mut reports: Vec<crate::learn::api::SelectionRun> = resume
        .as_mut()
        .map(|r| std::mem::take(&mut r.runs))
        .unwrap_or_default();
    let started = Instant::now();
    let start_step = first * c.steps + resume.as_ref().map_or(0, |r| r.state_step());
    let mut stop = StopReason::Completed;
    let (mut loss, mut kl) = (f64::NAN, f64::NAN);
    let mut steps_done = 0;
    // The model of the last run: every restart's without a selection (a checkpoint written
    // before selections existed does not name its kept model's).
    let mut last_model = serde_json::Value::Null;
    for r in first..n_runs {
        let is_refit = r == sweep.len();
        // The refit trains the chosen run's model on every training demo, from its seed or
        // from its weights (`refit_from`).
        let (run, traces) = if is_refit {
            let ch = chosen.as_ref().context("no run to refit")?;
            let mut run = sweep[ch.run].clone();
            run.model = (!ch.model.is_null()).then(|| ch.model.clone());
            (run, train_images.clone())
        } else {
            (sweep[r].clone(), sweep_images.clone())
        };
        let n_train = traces.len() + req.labelled.len();
        let cfg = TrainConfig {
            seed: run.seed,
            model: run.model.clone(),
            ..c.clone()
        };
        let learner = build(
            req.algorithm,
            req.schema,
            req.hierarchy,
            traces,
            req.labelled,
            &cfg,
        )?;
        if let Some(w) = &warm {
            learner
                .params()
                .load(w)
                .context("warm_start: the policy's weights do not fit the model")?;
        }
        if is_refit && select.is_some_and(|s| s.refit_from == RefitFrom::Chosen) {
            let ch = chosen.as_ref().context("no run to refit")?;
            learner
                .params()
                .load(&ch.tensors)
                .context("refit_from: the chosen run's weights do not fit its model")?;
        }
        last_model = learner.model_config();
        let mut adam = Adam::new(learner.params(), c.learning_rate, c.weight_decay);
        let mut st = match resume.take() {
            Some(saved) => saved.restore(learner.as_ref(), &mut adam)?,
            None => LoopState::default(),
        };
        let artifact = |tensors: &HashMap<String, Tensor>| -> Result<PolicyArtifact> {
            Ok(PolicyArtifact {
                config: PolicyConfig {
                    algorithm: req.algorithm,
                    schema: req.schema.clone(),
                    hierarchy: req.hierarchy.map(|h| h.spec().clone()),
                    model: learner.model_config(),
                },
                weights: params::to_safetensors(tensors, None)?,
            })
        };
        let offset = r * c.steps;
        while st.step < c.steps {
            let b = c.batch_size.min(c.steps - st.step);
            adam.lr = c.learning_rate * c.lr_schedule.factor(st.step, c.steps);
            let mut rng = batch_rng(cfg.seed, st.batches, u64::MAX);
            let batch: Vec<usize> = (0..b).map(|_| rng.random_range(0..n_train)).collect();
            let g = gradients(
                learner.as_ref(),
                &adam,
                &batch,
                c.threads,
                cfg.seed,
                st.batches,
            )?;
            ensure!(
                g.loss.is_finite(),
                "the loss diverged (not finite) at step {}",
                st.step
            );
            adam.step_with(&g.grads)?;
            learner.apply(g.updates);
            let before = st.step;
            st.step += b;
            st.batches += 1;
            (loss, kl) = (g.loss / b as f64, g.report / b as f64);

            let crossed = |every: usize| before / every != st.step / every || st.step == c.steps;
            if !validation.is_empty() && crossed(c.eval_every) {
                let now = learner.params().tensors();
                let policy = Policy::load(&artifact(&now)?)?;
                let score = evaluate(&policy, &validation)?.exact_match;
                st.last_validation = Some(score);
                if st.best_score.is_none_or(|b| score > b) {
                    st.best_score = Some(score);
                    st.best = Some(now);
                    st.best_step = offset + st.step;
                    st.stale_validations = 0;
                } else {
                    st.stale_validations += 1;
                }
                if score >= 1.0 {
                    stop = StopReason::PerfectValidation;
                } else if c.patience > 0 && st.stale_validations >= c.patience {
                    stop = StopReason::Plateau;
                }
            }
            let global = offset + st.step;
            let elapsed = started.elapsed().as_secs_f64().max(1e-9);
            let rate = (global - start_step) as f64 / elapsed;
            let best_validation = match (&chosen, st.best_score) {
                (Some(ch), Some(s)) => Some(ch.validation.unwrap_or(0.0).max(s)),
                (Some(ch), None) => ch.validation,
                (None, s) => s,
            };
            let progress = Progress {
                step: global,
                total_steps,
                loss,
                kl: reports_kl.then_some(kl),
                validation_exact_match: st.last_validation,
                best_validation_exact_match: best_validation,
                traces_per_second: rate,
                eta_seconds: (total_steps - global) as f64 / rate.max(1e-9),
                training_fit: None,
                selection: None,
            };
            let ckpt = |st: &LoopState| {
                save_checkpoint(
                    r,
                    st,
                    learner.as_ref(),
                    &adam,
                    chosen.as_ref(),
                    &reports,
                    c.steps,
                )
            };
            match observer.progress(&progress) {
                Control::Continue => {}
                Control::Cancel => return Ok(TrainResult::Cancelled { step: global }),
                Control::Suspend => {
                    observer.checkpoint(&ckpt(&st)?)?;
                    return Ok(TrainResult::Cancelled { step: global });
                }
            }
            if stop != StopReason::Completed {
                break;
            }
            if crossed(c.checkpoint_every) && st.step < c.steps {
                observer.checkpoint(&ckpt(&st)?)?;
            }
        }
        steps_done = offset + st.step;
        let tensors = st.best.take().unwrap_or_else(|| learner.params().tensors());
        let heldout = match select {
            Some(sel) if !is_refit => {
                let m = learner.model_config();
                let h = select::score(&req, c, sel, Some(&m), &tensors, &held)?;
                reports.push(h.report(&run, m, st.best_score));
                Some(h.key(sel.by))
            }
            _ => None,
        };
        let candidate = Candidate {
            objective: if select.is_none() && c.restarts > 1 {
                objective(learner.as_ref(), n_train)?
            } else {
                0.0
            },
            validation: st.best_score,
            best_step: if st.best_score.is_some() {
                st.best_step
            } else {
                offset + st.step
            },
            tensors,
            run: if is_refit {
                chosen.as_ref().map_or(r, |ch| ch.run)
            } else {
                r
            },
            model: learner.model_config(),
            heldout,
        };
        if is_refit || chosen.as_ref().is_none_or(|ch| candidate.beats(ch)) {
            chosen = Some(candidate);
        }
        // A perfect validation ends the restarts; a selection still scores every candidate.
        if stop == StopReason::PerfectValidation && select.is_none() {
            break;
        }
        if stop != StopReason::Completed && r + 1 < n_runs {
            stop = StopReason::Completed;
        }
    }
    let mut chosen = chosen.context("no restart ran")?;
    if chosen.model.is_null() {
        chosen.model = last_model;
    }
    let selection = select.map(|sel| crate::learn::api::Selection {
        by: sel.by,
        holdout_traces: held.len(),
        held_out: held
            .iter()
            .filter_map(|&h| req.traces.iter().position(|t| std::ptr::eq(t, h)))
            .collect(),
        train_traces: sweep_train.len(),
        chosen: chosen.run,
        refit,
        runs: reports,
    });
    let seconds = started.elapsed().as_secs_f64();
    Ok(TrainResult::Finished {
        policy: PolicyArtifact {
            config: PolicyConfig {
                algorithm: req.algorithm,
                schema: req.schema.clone(),
                hierarchy: req.hierarchy.map(|h| h.spec().clone()),
                model: chosen.model.clone(),
            },
            weights: params::to_safetensors(&chosen.tensors, None)?,
        },
        metrics: TrainMetrics {
            steps: steps_done,
            stop_reason: stop,
            train_traces: if refit || select.is_none() {
                train_set.len() + req.labelled.len()
            } else {
                sweep_train.len() + req.labelled.len()
            },
            validation_traces: validation.len(),
            validation_exact_match: chosen.validation,
            best_step: chosen.best_step,
            final_loss: loss,
            final_kl: reports_kl.then_some(kl),
            seconds,
            traces_per_second: (steps_done - start_step) as f64 / seconds.max(1e-9),
            selection,
            invariant_images: per_demo,
        },
    })
}

/// The training demos of the policy a job keeps, as [`train`] drew them: the training split,
/// less a selection's held-out demos unless the chosen model was refitted on them.
pub(crate) fn kept_training_split<'a>(
    traces: &'a [Trace],
    c: &TrainConfig,
    has_labels: bool,
) -> Result<Vec<&'a Trace>> {
    let (train, _) = split(traces, c, has_labels)?;
    Ok(match &c.select {
        Some(sel) if !sel.refit => select::holdout(&train, sel, c.seed).map_or(train, |(t, _)| t),
        _ => train,
    })
}
