//! The training loop shared by every algorithm: batches drawn with replacement, Adam with
//! coupled weight decay, validation at intervals with the best model kept, early stopping,
//! checkpoints, progress and cooperative cancel.

use std::collections::HashMap;
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use candle_core::Tensor;
use rand::{Rng, SeedableRng};

use super::api::*;
use super::baselines::{BcLstm, BcLstmConfig, BcMlp, BcMlpConfig};
use super::hvil::{self, HvilConfig, HvilModel};
use super::kernels;
use super::params::{self, Adam, Params};
use super::trained::{evaluate, Policy};
use crate::domain::{Hierarchy, Schema, Trace};
use crate::policy::executor::Choice;

/// One algorithm's model and loss, as the loop sees it.
trait Learner: Sync {
    fn params(&self) -> &Params;
    /// Summed loss of the training traces `batch` (indices), and the reported figure
    /// (HVIL: Σ KL, the negative ELBO estimate; BC: Σ cross-entropy).
    fn loss(&self, batch: &[usize], rng: &mut rand::rngs::StdRng) -> Result<LossOut>;
    fn model_config(&self) -> serde_json::Value;
    /// Folds the per-trace statistics of a finished batch into the learner's running state.
    fn apply(&self, _updates: Vec<(usize, Vec<f32>)>) {}
    /// Running state beyond the weights, for checkpoints.
    fn state(&self) -> Result<HashMap<String, Tensor>> {
        Ok(HashMap::new())
    }
    fn load_state(&self, _tensors: &HashMap<String, Tensor>) -> Result<()> {
        Ok(())
    }
}

struct LossOut {
    loss: Tensor,
    report: f64,
    /// Per training trace, statistics to fold into the learner's state once the batch is done
    /// (so that every thread of a batch sees the same state).
    updates: Vec<(usize, Vec<f32>)>,
}

struct HvilLearner<'a> {
    model: HvilModel,
    params: Params,
    traces: Vec<&'a Trace>,
    /// The teacher's decisions of annotated traces.
    annotations: Vec<Option<Vec<Vec<Choice>>>>,
    baselines: std::sync::Mutex<hvil::ScoreBaselines>,
}

impl Learner for HvilLearner<'_> {
    fn params(&self) -> &Params {
        &self.params
    }
    fn loss(&self, batch: &[usize], rng: &mut rand::rngs::StdRng) -> Result<LossOut> {
        let cpu = self.model.to_cpu()?;
        let traces: Vec<&Trace> = batch.iter().map(|&i| self.traces[i]).collect();
        let ann: Vec<_> = batch.iter().map(|&i| self.annotations[i].clone()).collect();
        let packed = hvil::Packed::new(&traces, self.model.hierarchy.num_actions());
        let ctx = self.model.packed_context(&packed)?;
        let ctx_values = ctx.flatten_all()?.to_vec1::<f32>()?;
        let decisions =
            hvil::sample_batch(&self.model, &cpu, &traces, &packed, &ctx_values, rng, &ann)?;
        let baselines: Option<Vec<Option<Vec<f32>>>> = self.model.cfg.score_baseline.then(|| {
            let b = self.baselines.lock().expect("baselines");
            batch.iter().map(|&i| b.means[i].clone()).collect()
        });
        let l = hvil::batch_loss(
            &self.model,
            &packed,
            &ctx,
            &decisions,
            None,
            baselines.as_deref(),
        )?;
        let updates = if self.model.cfg.score_baseline {
            batch.iter().copied().zip(l.future_kl).collect()
        } else {
            Vec::new()
        };
        Ok(LossOut {
            loss: l.loss,
            report: l.kl_sum,
            updates,
        })
    }
    fn model_config(&self) -> serde_json::Value {
        serde_json::to_value(&self.model.cfg).expect("config serialises")
    }
    fn apply(&self, updates: Vec<(usize, Vec<f32>)>) {
        let mut b = self.baselines.lock().expect("baselines");
        for (i, f) in updates {
            b.update(i, &f);
        }
    }
    fn state(&self) -> Result<HashMap<String, Tensor>> {
        let b = self.baselines.lock().expect("baselines");
        let mut out = HashMap::new();
        for (i, m) in b.means.iter().enumerate() {
            if let Some(m) = m {
                out.insert(
                    format!("baseline.{i}"),
                    Tensor::new(m.as_slice(), &candle_core::Device::Cpu)?,
                );
            }
        }
        Ok(out)
    }
    fn load_state(&self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        let mut b = self.baselines.lock().expect("baselines");
        for (i, m) in b.means.iter_mut().enumerate() {
            *m = tensors
                .get(&format!("baseline.{i}"))
                .map(|t| t.to_vec1())
                .transpose()?;
        }
        Ok(())
    }
}

struct LstmLearner<'a> {
    model: BcLstm,
    params: Params,
    traces: Vec<&'a Trace>,
}

impl Learner for LstmLearner<'_> {
    fn params(&self) -> &Params {
        &self.params
    }
    fn loss(&self, batch: &[usize], _: &mut rand::rngs::StdRng) -> Result<LossOut> {
        let traces: Vec<&Trace> = batch.iter().map(|&i| self.traces[i]).collect();
        let loss = self.model.loss(&traces)?;
        let report = f64::from(loss.to_scalar::<f32>()?);
        Ok(LossOut {
            loss,
            report,
            updates: Vec::new(),
        })
    }
    fn model_config(&self) -> serde_json::Value {
        serde_json::to_value(&self.model.cfg).expect("config serialises")
    }
}

struct MlpLearner<'a> {
    model: BcMlp,
    params: Params,
    traces: Vec<&'a Trace>,
}

impl Learner for MlpLearner<'_> {
    fn params(&self) -> &Params {
        &self.params
    }
    fn loss(&self, batch: &[usize], _: &mut rand::rngs::StdRng) -> Result<LossOut> {
        let traces: Vec<&Trace> = batch.iter().map(|&i| self.traces[i]).collect();
        let loss = self.model.loss(&traces)?;
        let report = f64::from(loss.to_scalar::<f32>()?);
        Ok(LossOut {
            loss,
            report,
            updates: Vec::new(),
        })
    }
    fn model_config(&self) -> serde_json::Value {
        serde_json::to_value(&self.model.cfg).expect("config serialises")
    }
}

fn model_cfg<T: serde::de::DeserializeOwned + Default>(v: &Option<serde_json::Value>) -> Result<T> {
    match v {
        None => Ok(T::default()),
        Some(v) => serde_json::from_value(v.clone()).context("config.model"),
    }
}

fn build<'a>(
    algorithm: Algorithm,
    schema: &Schema,
    hierarchy: Option<&Hierarchy>,
    traces: Vec<&'a Trace>,
    config: &TrainConfig,
) -> Result<Box<dyn Learner + 'a>> {
    let (params, vb) = Params::seeded(config.seed);
    let (td, od, na) = (
        schema.task_dim(),
        schema.observation_dim(),
        schema.num_actions(),
    );
    Ok(match algorithm {
        Algorithm::Hvil => {
            let h = hierarchy.context("HVIL needs a hierarchy")?.clone();
            let annotations = traces
                .iter()
                .enumerate()
                .map(|(i, t)| {
                    t.annotation()
                        .map(|_| crate::policy::replay_annotation(&h, t))
                        .transpose()
                        .map_err(|e| anyhow::anyhow!("trace {i}: {e}"))
                })
                .collect::<Result<_>>()?;
            let model = HvilModel::new(model_cfg::<HvilConfig>(&config.model)?, h, od, vb)?;
            let baselines = std::sync::Mutex::new(hvil::ScoreBaselines::new(traces.len()));
            Box::new(HvilLearner {
                model,
                params,
                traces,
                annotations,
                baselines,
            })
        }
        Algorithm::BcLstm => {
            let model = BcLstm::new(model_cfg::<BcLstmConfig>(&config.model)?, td, od, na, vb)?;
            Box::new(LstmLearner {
                model,
                params,
                traces,
            })
        }
        Algorithm::BcMlp => {
            let model = BcMlp::new(model_cfg::<BcMlpConfig>(&config.model)?, td, od, na, vb)?;
            Box::new(MlpLearner {
                model,
                params,
                traces,
            })
        }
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
        kernels::flush_denormals();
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

/// Where the loop stands; all of it goes into checkpoints.
struct LoopState {
    step: usize,
    batches: u64,
    best: Option<HashMap<String, Tensor>>,
    best_score: Option<f64>,
    best_step: usize,
    last_validation: Option<f64>,
    stale_validations: usize,
}

const META_KEYS: [&str; 7] = [
    "step",
    "batches",
    "adam_t",
    "best_score",
    "best_step",
    "last_validation",
    "stale_validations",
];

fn save_checkpoint(st: &LoopState, learner: &dyn Learner, adam: &Adam) -> Result<Checkpoint> {
    let mut tensors: HashMap<String, Tensor> = learner
        .params()
        .tensors()
        .into_iter()
        .map(|(k, v)| (format!("param.{k}"), v))
        .collect();
    tensors.extend(adam.state()?);
    let state = learner.state()?;
    tensors.extend(state.into_iter().map(|(k, v)| (format!("learner.{k}"), v)));
    if let Some(best) = &st.best {
        tensors.extend(best.iter().map(|(k, v)| (format!("best.{k}"), v.clone())));
    }
    let opt = |v: Option<f64>| v.map_or(String::new(), |v| v.to_string());
    let values = [
        st.step.to_string(),
        st.batches.to_string(),
        adam.t.to_string(),
        opt(st.best_score),
        st.best_step.to_string(),
        opt(st.last_validation),
        st.stale_validations.to_string(),
    ];
    let meta = META_KEYS
        .iter()
        .map(|k| k.to_string())
        .zip(values)
        .collect();
    Ok(Checkpoint {
        step: st.step,
        bytes: params::to_safetensors(&tensors, Some(meta))?,
    })
}

fn load_checkpoint(ckpt: &Checkpoint, learner: &dyn Learner, adam: &mut Adam) -> Result<LoopState> {
    let (tensors, meta) =
        params::from_safetensors(&ckpt.bytes).context("reading the checkpoint")?;
    let get = |k: &str| {
        meta.get(k)
            .with_context(|| format!("the checkpoint lacks {k}"))
    };
    let opt = |k: &str| -> Result<Option<f64>> {
        let v = get(k)?;
        Ok(if v.is_empty() { None } else { Some(v.parse()?) })
    };
    let strip = |prefix: &str| -> HashMap<String, Tensor> {
        tensors
            .iter()
            .filter_map(|(k, v)| k.strip_prefix(prefix).map(|n| (n.to_string(), v.clone())))
            .collect()
    };
    learner.params().load(&strip("param."))?;
    learner.load_state(&strip("learner."))?;
    adam.load_state(&tensors, get("adam_t")?.parse()?)?;
    let best = strip("best.");
    Ok(LoopState {
        step: get("step")?.parse()?,
        batches: get("batches")?.parse()?,
        best: (!best.is_empty()).then_some(best),
        best_score: opt("best_score")?,
        best_step: get("best_step")?.parse()?,
        last_validation: opt("last_validation")?,
        stale_validations: get("stale_validations")?.parse()?,
    })
}

fn check_config(c: &TrainConfig) -> Result<()> {
    ensure!(c.steps >= 1, "config.steps must be at least 1");
    ensure!(
        (1..=1024).contains(&c.batch_size),
        "config.batch_size must be between 1 and 1024"
    );
    ensure!(
        (0.0..=0.9).contains(&c.validation_split),
        "config.validation_split must be between 0 and 0.9"
    );
    ensure!(c.eval_every >= 1, "config.eval_every must be at least 1");
    ensure!(
        c.checkpoint_every >= 1,
        "config.checkpoint_every must be at least 1"
    );
    ensure!(
        c.learning_rate > 0.0 && c.learning_rate.is_finite(),
        "config.learning_rate must be positive"
    );
    ensure!(
        c.weight_decay >= 0.0 && c.weight_decay.is_finite(),
        "config.weight_decay must be non-negative"
    );
    ensure!(
        (1..=64).contains(&c.threads),
        "config.threads must be between 1 and 64"
    );
    Ok(())
}

/// Splits the traces into training and validation sets, deterministically from the seed.
fn split<'a>(traces: &'a [Trace], c: &TrainConfig) -> Result<(Vec<&'a Trace>, Vec<Trace>)> {
    let take = c.max_traces.unwrap_or(usize::MAX).min(traces.len());
    let mut all: Vec<&Trace> = traces[..take].iter().collect();
    if all.is_empty() {
        bail!("there are no traces to train on");
    }
    let mut n_val = (c.validation_split * all.len() as f64).round() as usize;
    if c.validation_split > 0.0 && all.len() >= 2 {
        n_val = n_val.clamp(1, all.len() - 1);
    } else {
        n_val = 0;
    }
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

/// Trains a policy. Blocking and CPU-bound: run it on its own thread.
pub fn train(req: TrainRequest<'_>, observer: &mut dyn TrainObserver) -> Result<TrainResult> {
    kernels::flush_denormals();
    let c = req.config;
    check_config(c)?;
    let (train_set, validation) = split(req.traces, c)?;
    let n_train = train_set.len();
    let learner = build(req.algorithm, req.schema, req.hierarchy, train_set, c)?;
    let mut adam = Adam::new(learner.params(), c.learning_rate, c.weight_decay);
    let mut st = match req.resume {
        Some(ckpt) => load_checkpoint(ckpt, learner.as_ref(), &mut adam)?,
        None => LoopState {
            step: 0,
            batches: 0,
            best: None,
            best_score: None,
            best_step: 0,
            last_validation: None,
            stale_validations: 0,
        },
    };
    let config_of = |model: serde_json::Value| PolicyConfig {
        algorithm: req.algorithm,
        schema: req.schema.clone(),
        hierarchy: req.hierarchy.map(|h| h.spec().clone()),
        model,
    };
    let artifact = |tensors: &HashMap<String, Tensor>| -> Result<PolicyArtifact> {
        Ok(PolicyArtifact {
            config: config_of(learner.model_config()),
            weights: params::to_safetensors(tensors, None)?,
        })
    };
    let started = Instant::now();
    let start_step = st.step;
    let (mut loss, mut kl) = (f64::NAN, f64::NAN);
    let mut stop = StopReason::Completed;
    while st.step < c.steps {
        let b = c.batch_size.min(c.steps - st.step);
        let mut rng = batch_rng(c.seed, st.batches, u64::MAX);
        let batch: Vec<usize> = (0..b).map(|_| rng.random_range(0..n_train)).collect();
        let g = gradients(
            learner.as_ref(),
            &adam,
            &batch,
            c.threads,
            c.seed,
            st.batches,
        )?;
        let (l, k) = (g.loss, g.report);
        ensure!(
            l.is_finite(),
            "the loss diverged (not finite) at step {}",
            st.step
        );
        adam.step_with(&g.grads)?;
        learner.apply(g.updates);
        let before = st.step;
        st.step += b;
        st.batches += 1;
        (loss, kl) = (l / b as f64, k / b as f64);

        let crossed = |every: usize| before / every != st.step / every || st.step == c.steps;
        if !validation.is_empty() && crossed(c.eval_every) {
            let now = learner.params().tensors();
            let policy = Policy::load(&artifact(&now)?)?;
            let score = evaluate(&policy, &validation)?.exact_match;
            st.last_validation = Some(score);
            if st.best_score.is_none_or(|b| score > b) {
                st.best_score = Some(score);
                st.best = Some(now);
                st.best_step = st.step;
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
        let elapsed = started.elapsed().as_secs_f64().max(1e-9);
        let rate = (st.step - start_step) as f64 / elapsed;
        let progress = Progress {
            step: st.step,
            total_steps: c.steps,
            loss,
            kl,
            validation_exact_match: st.last_validation,
            best_validation_exact_match: st.best_score,
            traces_per_second: rate,
            eta_seconds: (c.steps - st.step) as f64 / rate.max(1e-9),
        };
        if observer.progress(&progress) == Control::Cancel {
            return Ok(TrainResult::Cancelled { step: st.step });
        }
        if stop != StopReason::Completed {
            break;
        }
        if crossed(c.checkpoint_every) && st.step < c.steps {
            observer.checkpoint(&save_checkpoint(&st, learner.as_ref(), &adam)?)?;
        }
    }
    let seconds = started.elapsed().as_secs_f64();
    let kept = match &st.best {
        Some(best) => best.clone(),
        None => {
            st.best_step = st.step;
            learner.params().tensors()
        }
    };
    Ok(TrainResult::Finished {
        policy: artifact(&kept)?,
        metrics: TrainMetrics {
            steps: st.step,
            stop_reason: stop,
            train_traces: n_train,
            validation_traces: validation.len(),
            validation_exact_match: st.best_score,
            best_step: st.best_step,
            final_loss: loss,
            final_kl: kl,
            seconds,
            traces_per_second: (st.step - start_step) as f64 / seconds.max(1e-9),
        },
    })
}
