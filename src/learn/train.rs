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
use super::interactive::LabelledRollout;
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
    /// Samples of the loss per trace that the restart objective averages (1: deterministic).
    fn objective_samples(&self) -> usize {
        1
    }
    /// The training objective over all `n` training traces, per trace (HVIL: the negative
    /// ELBO estimate; BC: the cross-entropy). Restarts are ranked by it.
    fn objective(&self, n: usize) -> Result<f64> {
        let mut rng = batch_rng(0x0B1E_C71E, 0, 0);
        let samples = self.objective_samples();
        let all: Vec<usize> = (0..n).collect();
        let mut total = 0.0;
        for _ in 0..samples {
            for chunk in all.chunks(8) {
                total += self.loss(chunk, &mut rng)?.report;
            }
        }
        Ok(total / (n * samples) as f64)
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
    /// Training items past the traces: the teacher's labels on one learner rollout each.
    labelled: Vec<Vec<hvil::LabelledDecision<'a>>>,
    /// The teacher's decisions of annotated traces.
    annotations: Vec<Option<Vec<Vec<Choice>>>>,
    baselines: std::sync::Mutex<hvil::ScoreBaselines>,
}

impl Learner for HvilLearner<'_> {
    fn params(&self) -> &Params {
        &self.params
    }
    fn loss(&self, batch: &[usize], rng: &mut rand::rngs::StdRng) -> Result<LossOut> {
        let n = self.traces.len();
        let (batch, rollouts): (Vec<usize>, Vec<usize>) = batch.iter().partition(|&&i| i < n);
        let labels: Vec<hvil::LabelledDecision> = rollouts
            .iter()
            .flat_map(|&i| self.labelled[i - n].iter().copied())
            .collect();
        let labelled = (!labels.is_empty())
            .then(|| hvil::labelled_loss(&self.model, &labels))
            .transpose()?;
        let labelled_report = labelled
            .as_ref()
            .map(|l| l.to_scalar::<f32>().map(f64::from))
            .transpose()?
            .unwrap_or(0.0);
        if batch.is_empty() {
            let loss = match labelled {
                Some(l) => l,
                None => Tensor::new(0f32, &candle_core::Device::Cpu)?,
            };
            return Ok(LossOut {
                loss,
                report: labelled_report,
                updates: Vec::new(),
            });
        }
        let batch = batch.as_slice();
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
        let loss = match labelled {
            Some(lab) => (l.loss + lab)?,
            None => l.loss,
        };
        Ok(LossOut {
            loss,
            report: l.kl_sum + labelled_report,
            updates,
        })
    }
    fn model_config(&self) -> serde_json::Value {
        serde_json::to_value(&self.model.cfg).expect("config serialises")
    }
    fn objective_samples(&self) -> usize {
        4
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

/// A flat behaviour-cloning model: a summed cross-entropy over whole traces.
trait BcModel: Sync {
    fn loss(&self, traces: &[&Trace]) -> candle_core::Result<Tensor>;
    fn config_json(&self) -> serde_json::Value;
}

impl BcModel for BcLstm {
    fn loss(&self, traces: &[&Trace]) -> candle_core::Result<Tensor> {
        BcLstm::loss(self, traces)
    }
    fn config_json(&self) -> serde_json::Value {
        serde_json::to_value(&self.cfg).expect("config serialises")
    }
}

impl BcModel for BcMlp {
    fn loss(&self, traces: &[&Trace]) -> candle_core::Result<Tensor> {
        BcMlp::loss(self, traces)
    }
    fn config_json(&self) -> serde_json::Value {
        serde_json::to_value(&self.cfg).expect("config serialises")
    }
}

/// Either baseline: the loss is deterministic, so the report is the loss itself.
struct BcLearner<'a, M> {
    model: M,
    params: Params,
    traces: Vec<&'a Trace>,
}

impl<M: BcModel> Learner for BcLearner<'_, M> {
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
        self.model.config_json()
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
    labelled: &'a [LabelledRollout],
    config: &TrainConfig,
) -> Result<Box<dyn Learner + 'a>> {
    ensure!(
        labelled.is_empty() || algorithm == Algorithm::Hvil,
        "labelled rollouts train hierarchical (hvil) policies only: a label is a decision of \
         the learner's call stack"
    );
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
            let labelled: Vec<Vec<hvil::LabelledDecision>> =
                labelled.iter().map(|l| l.examples().collect()).collect();
            // Labels recorded under another hierarchy would index past this model's networks.
            let h = &model.hierarchy;
            for (i, examples) in labelled.iter().enumerate() {
                for (obs, frame, choice) in examples {
                    let fits = frame.proc < h.procedures().len() && {
                        let p = h.procedure(frame.proc);
                        frame.arg.len() == p.arg_dim
                            && frame.last.is_none_or(|c| c < p.callees.len())
                            && choice.index() < p.num_choices()
                            && obs.len() == od
                    };
                    ensure!(
                        fits,
                        "labelled rollout {i} does not fit the job's hierarchy and schema"
                    );
                }
            }
            Box::new(HvilLearner {
                model,
                params,
                traces,
                labelled,
                annotations,
                baselines,
            })
        }
        Algorithm::BcLstm => {
            let model = BcLstm::new(model_cfg::<BcLstmConfig>(&config.model)?, td, od, na, vb)?;
            Box::new(BcLearner {
                model,
                params,
                traces,
            })
        }
        Algorithm::BcMlp => {
            let model = BcMlp::new(model_cfg::<BcMlpConfig>(&config.model)?, td, od, na, vb)?;
            Box::new(BcLearner {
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

/// Where the loop of one restart stands; all of it goes into checkpoints.
#[derive(Default)]
struct LoopState {
    step: usize,
    batches: u64,
    best: Option<HashMap<String, Tensor>>,
    best_score: Option<f64>,
    best_step: usize,
    last_validation: Option<f64>,
    stale_validations: usize,
}

const META_KEYS: [&str; 8] = [
    "step",
    "batches",
    "adam_t",
    "best_score",
    "best_step",
    "last_validation",
    "stale_validations",
    "restart",
];

fn opt_str(v: Option<f64>) -> String {
    v.map_or(String::new(), |v| v.to_string())
}

fn save_checkpoint(
    restart: usize,
    st: &LoopState,
    learner: &dyn Learner,
    adam: &Adam,
    chosen: Option<&Candidate>,
    steps_per_restart: usize,
) -> Result<Checkpoint> {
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
    let values = [
        st.step.to_string(),
        st.batches.to_string(),
        adam.t.to_string(),
        opt_str(st.best_score),
        st.best_step.to_string(),
        opt_str(st.last_validation),
        st.stale_validations.to_string(),
        restart.to_string(),
    ];
    let mut meta: HashMap<String, String> = META_KEYS
        .iter()
        .map(|k| k.to_string())
        .zip(values)
        .collect();
    if let Some(ch) = chosen {
        tensors.extend(
            ch.tensors
                .iter()
                .map(|(k, v)| (format!("cand.{k}"), v.clone())),
        );
        meta.insert("cand_objective".into(), ch.objective.to_string());
        meta.insert("cand_validation".into(), opt_str(ch.validation));
        meta.insert("cand_best_step".into(), ch.best_step.to_string());
    }
    Ok(Checkpoint {
        step: restart * steps_per_restart + st.step,
        bytes: params::to_safetensors(&tensors, Some(meta))?,
    })
}

/// The tensors named `prefix…`, with the prefix removed.
fn with_prefix(tensors: &HashMap<String, Tensor>, prefix: &str) -> HashMap<String, Tensor> {
    tensors
        .iter()
        .filter_map(|(k, v)| k.strip_prefix(prefix).map(|n| (n.to_string(), v.clone())))
        .collect()
}

/// A checkpoint read back: where to resume and what the earlier restarts left.
struct SavedRun {
    restart: usize,
    candidate: Option<Candidate>,
    tensors: HashMap<String, Tensor>,
    meta: HashMap<String, String>,
}

fn read_checkpoint(ckpt: &Checkpoint) -> Result<SavedRun> {
    let (tensors, meta) =
        params::from_safetensors(&ckpt.bytes).context("reading the checkpoint")?;
    let strip = |prefix: &str| with_prefix(&tensors, prefix);
    let get = |k: &str| {
        meta.get(k)
            .with_context(|| format!("the checkpoint lacks {k}"))
    };
    let restart = get("restart")?.parse()?;
    let cand = strip("cand.");
    let candidate = if cand.is_empty() {
        None
    } else {
        let v = get("cand_validation")?;
        Some(Candidate {
            tensors: cand,
            objective: get("cand_objective")?.parse()?,
            validation: if v.is_empty() { None } else { Some(v.parse()?) },
            best_step: get("cand_best_step")?.parse()?,
        })
    };
    Ok(SavedRun {
        restart,
        candidate,
        tensors,
        meta,
    })
}

impl SavedRun {
    fn state_step(&self) -> usize {
        self.meta
            .get("step")
            .and_then(|s| s.parse().ok())
            .unwrap_or(0)
    }

    /// Loads the weights, optimizer and learner state, and returns the loop state.
    fn restore(self, learner: &dyn Learner, adam: &mut Adam) -> Result<LoopState> {
        let strip = |prefix: &str| with_prefix(&self.tensors, prefix);
        let get = |k: &str| {
            self.meta
                .get(k)
                .with_context(|| format!("the checkpoint lacks {k}"))
        };
        let opt = |k: &str| -> Result<Option<f64>> {
            let v = get(k)?;
            Ok(if v.is_empty() { None } else { Some(v.parse()?) })
        };
        learner.params().load(&strip("param."))?;
        learner.load_state(&strip("learner."))?;
        adam.load_state(&self.tensors, get("adam_t")?.parse()?)?;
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
fn split<'a>(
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

/// The seed of restart `r` (restart 0 uses the configured seed itself).
fn restart_seed(seed: u64, r: usize) -> u64 {
    seed.wrapping_add((r as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// The kept model of a finished restart.
struct Candidate {
    tensors: HashMap<String, Tensor>,
    /// Training objective per trace (lower is better).
    objective: f64,
    validation: Option<f64>,
    best_step: usize,
}

impl Candidate {
    /// Whether `self` beats `other`: better validation if there is one, else a lower objective.
    fn beats(&self, other: &Candidate) -> bool {
        match (self.validation, other.validation) {
            (Some(a), Some(b)) if a != b => a > b,
            _ => self.objective < other.objective,
        }
    }
}

/// Trains a policy. Blocking and CPU-bound: run it on its own thread.
///
/// With `config.restarts > 1` it trains that many models from different seeds, one after the
/// other, and keeps the one with the best validation score, or, without a validation split,
/// the lowest training objective (the negative ELBO for HVIL): latent-structure models have
/// local optima, and the objective on the training demos alone tells them apart.
pub fn train(req: TrainRequest<'_>, observer: &mut dyn TrainObserver) -> Result<TrainResult> {
    kernels::flush_denormals();
    let c = req.config;
    check_config(c)?;
    let (train_set, validation) = split(req.traces, c, !req.labelled.is_empty())?;
    // Labelled rollouts always train: validation is on demonstrations only.
    let n_train = train_set.len() + req.labelled.len();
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
    let total_steps = c.steps * c.restarts;
    let mut resume = match req.resume {
        Some(ckpt) => Some(read_checkpoint(ckpt)?),
        None => None,
    };
    let first = resume.as_ref().map_or(0, |r| r.restart);
    let mut chosen: Option<Candidate> = resume.as_mut().and_then(|r| r.candidate.take());
    let started = Instant::now();
    let start_step = first * c.steps + resume.as_ref().map_or(0, |r| r.state_step());
    let mut stop = StopReason::Completed;
    let (mut loss, mut kl) = (f64::NAN, f64::NAN);
    let mut steps_done = 0;
    let mut model_config = serde_json::Value::Null;
    for r in first..c.restarts {
        let cfg = TrainConfig {
            seed: restart_seed(c.seed, r),
            ..c.clone()
        };
        let learner = build(
            req.algorithm,
            req.schema,
            req.hierarchy,
            train_set.clone(),
            req.labelled,
            &cfg,
        )?;
        if let Some(w) = &warm {
            learner
                .params()
                .load(w)
                .context("warm_start: the policy's weights do not fit the model")?;
        }
        model_config = learner.model_config();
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
                kl,
                validation_exact_match: st.last_validation,
                best_validation_exact_match: best_validation,
                traces_per_second: rate,
                eta_seconds: (total_steps - global) as f64 / rate.max(1e-9),
            };
            match observer.progress(&progress) {
                Control::Continue => {}
                Control::Cancel => return Ok(TrainResult::Cancelled { step: global }),
                Control::Suspend => {
                    let ckpt =
                        save_checkpoint(r, &st, learner.as_ref(), &adam, chosen.as_ref(), c.steps)?;
                    observer.checkpoint(&ckpt)?;
                    return Ok(TrainResult::Cancelled { step: global });
                }
            }
            if stop != StopReason::Completed {
                break;
            }
            if crossed(c.checkpoint_every) && st.step < c.steps {
                let ckpt =
                    save_checkpoint(r, &st, learner.as_ref(), &adam, chosen.as_ref(), c.steps)?;
                observer.checkpoint(&ckpt)?;
            }
        }
        steps_done = offset + st.step;
        let candidate = Candidate {
            objective: if c.restarts > 1 {
                learner.objective(n_train)?
            } else {
                0.0
            },
            validation: st.best_score,
            best_step: if st.best.is_some() {
                st.best_step
            } else {
                offset + st.step
            },
            tensors: st.best.take().unwrap_or_else(|| learner.params().tensors()),
        };
        if chosen.as_ref().is_none_or(|ch| candidate.beats(ch)) {
            chosen = Some(candidate);
        }
        if stop == StopReason::PerfectValidation {
            break;
        }
        if stop == StopReason::Plateau && r + 1 < c.restarts {
            stop = StopReason::Completed;
        }
    }
    let chosen = chosen.context("no restart ran")?;
    let seconds = started.elapsed().as_secs_f64();
    Ok(TrainResult::Finished {
        policy: PolicyArtifact {
            config: PolicyConfig {
                algorithm: req.algorithm,
                schema: req.schema.clone(),
                hierarchy: req.hierarchy.map(|h| h.spec().clone()),
                model: model_config,
            },
            weights: params::to_safetensors(&chosen.tensors, None)?,
        },
        metrics: TrainMetrics {
            steps: steps_done,
            stop_reason: stop,
            train_traces: n_train,
            validation_traces: validation.len(),
            validation_exact_match: chosen.validation,
            best_step: chosen.best_step,
            final_loss: loss,
            final_kl: kl,
            seconds,
            traces_per_second: (steps_done - start_step) as f64 / seconds.max(1e-9),
        },
    })
}
