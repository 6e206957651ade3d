//! The one list of algorithms, and the [`Algorithm`] name that jobs, policies and the CLI
//! carry. Adding an algorithm is a module behind [`AlgorithmModule`] and one line in
//! [`ALGORITHMS`].
//!
//! It also holds the one validation of a training configuration, [`TrainConfig::validate`]:
//! the trainer and the HTTP API both call it.

use std::fmt;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use super::algorithm::AlgorithmModule;
use super::api::TrainConfig;
use super::baselines::{bc_lstm::BcLstmAlgorithm, bc_mlp::BcMlpAlgorithm};
use super::hvil::HvilAlgorithm;
use crate::domain::{FieldError, Schema};

/// At submit, the HTTP API checks labels as HVIL's learner does.
pub use super::algorithm::check_labelled;

/// Every algorithm, in the order error messages list them.
pub static ALGORITHMS: &[&dyn AlgorithmModule] = &[
    &HvilAlgorithm,
    &BcLstmAlgorithm::NEW,
    &BcMlpAlgorithm::NEW,
    &super::hgq::job::HgqAlgorithm,
];

/// A training method, by name (`"hvil"`, `"bc-lstm"`, `"bc-mlp"` in JSON and on the command
/// line).
#[derive(Clone, Copy)]
pub struct Algorithm(&'static dyn AlgorithmModule);

// The names of the three built-in algorithms, as the enum this type replaced spelled them.
#[allow(non_upper_case_globals)]
impl Algorithm {
    /// Variational inference of control programs (the HVIL paper): needs a hierarchy.
    pub const Hvil: Algorithm = Algorithm(&HvilAlgorithm);
    /// End-to-end recurrent baseline: 4-layer 64-unit LSTM with 64-unit MLPs in and out.
    pub const BcLstm: Algorithm = Algorithm(&BcLstmAlgorithm::NEW);
    /// Reactive baseline: an MLP from (task, observation) to the action.
    pub const BcMlp: Algorithm = Algorithm(&BcMlpAlgorithm::NEW);
}

impl Algorithm {
    /// The algorithm of this name.
    pub fn get(name: &str) -> Option<Algorithm> {
        ALGORITHMS
            .iter()
            .find(|a| a.name() == name)
            .map(|&a| Algorithm(a))
    }
    pub fn name(&self) -> &'static str {
        self.0.name()
    }
    pub fn needs_hierarchy(&self) -> bool {
        self.0.needs_hierarchy()
    }
    /// Whether it trains on a teacher's labels of learner rollouts.
    pub fn learns_labels(&self) -> bool {
        self.0.learns_labels()
    }
    pub(crate) fn module(&self) -> &'static dyn AlgorithmModule {
        self.0
    }
}

impl PartialEq for Algorithm {
    fn eq(&self, other: &Self) -> bool {
        self.name() == other.name()
    }
}

impl Eq for Algorithm {}

impl std::hash::Hash for Algorithm {
    fn hash<H: std::hash::Hasher>(&self, state: &mut H) {
        self.name().hash(state)
    }
}

impl fmt::Debug for Algorithm {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Algorithm({:?})", self.name())
    }
}

impl std::str::FromStr for Algorithm {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Algorithm::get(s).ok_or_else(|| {
            let names: Vec<&str> = ALGORITHMS.iter().map(|a| a.name()).collect();
            let expected = match names.split_last() {
                Some((last, [])) => last.to_string(),
                Some((last, rest)) => format!("{} or {last}", rest.join(", ")),
                None => String::new(),
            };
            format!("unknown algorithm {s:?} (expected {expected})")
        })
    }
}

impl Serialize for Algorithm {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for Algorithm {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        name.parse().map_err(serde::de::Error::custom)
    }
}

/// The lengths of a dataset's traces that bound a job's memory.
#[derive(Debug, Clone, Default)]
pub struct TraceLengths {
    /// The longest traces' steps, longest first (at least [`TrainConfig::OBJECTIVE_CHUNK`] of
    /// them when the dataset has that many).
    pub longest: Vec<u64>,
    /// Steps of all the traces the job loads.
    pub total: u64,
}

/// Why a job would not fit its worker's memory: a field of the configuration (relative
/// pointer) or the dataset itself (its traces are too long even one at a time).
#[derive(Debug, Clone, PartialEq)]
pub enum MemoryRefusal {
    Config(FieldError),
    Dataset(String),
}

impl TrainConfig {
    /// The largest learning rate (Adam's step size: past 1 a step moves every weight by about
    /// the rate, and training diverges).
    pub const MAX_LEARNING_RATE: f64 = 1.0;
    /// The training loop ranks restarts on its objective over all traces in chunks of this
    /// many (the activations of a chunk are alive at once, as a batch's are).
    pub const OBJECTIVE_CHUNK: usize = 8;
    /// Bytes a training process uses before it trains (runtime, threads, connections).
    pub const BASE_MEMORY: u64 = 128 << 20;
    /// Copies of the parameters a run holds besides the per-thread gradients: weights,
    /// gradient, Adam's two moments, the best model kept, a checkpoint being written.
    pub const PARAM_COPIES: u64 = 6;
    /// Bytes per activation float of a trace step, counted once per step of the batch and
    /// once per step of the objective's chunk: the value, its gradient and the temporaries of
    /// the passes. Measured on bc-lstm (peak RSS of its worker process, 10,000- and
    /// 20,000-step traces, batches of 1 and 4: 9.7 KB per batch step and 16.6 KB per step of
    /// the longest trace, for 1,803 floats per step), rounded up: see the README,
    /// "Reliability".
    pub const BYTES_PER_ACTIVATION: u64 = 8;
    /// Bytes per observation float of a loaded trace (stored packed and decoded).
    pub const BYTES_PER_TRACE_VALUE: u64 = 12;

    /// The estimate of the peak memory of training this configuration on traces of these
    /// lengths, refused past `limit` bytes; `Ok` holds the estimate.
    pub fn check_memory(
        &self,
        algorithm: Algorithm,
        schema: &crate::domain::Schema,
        hierarchy: Option<&crate::domain::Hierarchy>,
        lengths: &TraceLengths,
        limit: u64,
    ) -> Result<u64, MemoryRefusal> {
        let Some(sel) = &self.select else {
            return self.check_memory_of(
                self.model.as_ref(),
                0,
                algorithm,
                schema,
                hierarchy,
                lengths,
                limit,
            );
        };
        // A selection trains every candidate, one at a time, and scores each on one held-out
        // trace at a time with `samples` posterior samples side by side.
        let longest = lengths.longest.first().copied().unwrap_or(0);
        let scoring = sel.samples as u64 * longest;
        let mut need = 0;
        for (i, model) in sel.models(self.model.as_ref()).iter().enumerate() {
            let got = self
                .check_memory_of(
                    model.as_ref(),
                    scoring,
                    algorithm,
                    schema,
                    hierarchy,
                    lengths,
                    limit,
                )
                .map_err(|e| match e {
                    MemoryRefusal::Config(f) if !sel.candidates.is_empty() => {
                        let pointer = match f.pointer.strip_prefix("/model") {
                            Some(rest) => format!("/select/candidates/{i}{rest}"),
                            None => f.pointer,
                        };
                        MemoryRefusal::Config(FieldError::new(pointer, f.message))
                    }
                    e => e,
                })?;
            need = need.max(got);
        }
        Ok(need)
    }

    /// [`TrainConfig::check_memory`] of one model, with `extra_rows` trace steps alive at
    /// once besides the batch (a selection's scoring).
    #[allow(clippy::too_many_arguments)]
    fn check_memory_of(
        &self,
        model: Option<&serde_json::Value>,
        extra_rows: u64,
        algorithm: Algorithm,
        schema: &crate::domain::Schema,
        hierarchy: Option<&crate::domain::Hierarchy>,
        lengths: &TraceLengths,
        limit: u64,
    ) -> Result<u64, MemoryRefusal> {
        let f = algorithm
            .module()
            .footprint(model, schema, hierarchy)
            .map_err(|e| MemoryRefusal::Config(e.under("/model")))?;
        let longest = lengths.longest.first().copied().unwrap_or(0);
        // A batch draws with replacement: the longest trace may fill it. The objective's
        // chunk of the longest traces comes on top (measured: it is not freed before).
        let batch_rows = self.batch_size as u64 * longest;
        let chunk_rows: u64 = lengths
            .longest
            .iter()
            .take(Self::OBJECTIVE_CHUNK)
            .sum::<u64>()
            .max(extra_rows);
        let rows = batch_rows.saturating_add(chunk_rows);
        let params = 4 * f.params * (Self::PARAM_COPIES + self.threads as u64);
        let per_row = f.per_step * Self::BYTES_PER_ACTIVATION;
        let data = lengths.total
            * (schema.observation_dim() + schema.task_dim() + 2) as u64
            * Self::BYTES_PER_TRACE_VALUE;
        let fixed = Self::BASE_MEMORY + params + data;
        let need = fixed.saturating_add(rows.saturating_mul(per_row));
        if need <= limit {
            return Ok(need);
        }
        let mib = |b: u64| b.div_ceil(1 << 20);
        let what = format!(
            "training needs about {} MiB ({} MiB of parameters and optimizer state, {} MiB of              activations for {rows} trace steps at once, {} MiB of loaded traces), past the              worker memory limit of {} MiB",
            mib(need),
            mib(params),
            mib(rows.saturating_mul(per_row)),
            mib(data),
            mib(limit)
        );
        // What to change: the model when its parameters alone do not fit, else the batch
        // when a smaller one fits, else the traces are too long for this model.
        if Self::BASE_MEMORY + params + data > limit || per_row == 0 {
            return Err(MemoryRefusal::Config(FieldError::new(
                format!("/model/{}", f.widest),
                format!("{what}: use a smaller model"),
            )));
        }
        let fits = (limit - fixed) / per_row;
        if fits >= longest + chunk_rows && self.batch_size > 1 {
            let batch = ((fits - chunk_rows) / longest.max(1)).max(1);
            return Err(MemoryRefusal::Config(FieldError::new(
                "/batch_size",
                format!("{what}: at most {batch} fits"),
            )));
        }
        Err(MemoryRefusal::Dataset(format!(
            "{what}: its longest trace has {longest} steps; use a smaller model or shorter traces"
        )))
    }

    /// The one validation of a training configuration: the trainer's limits, then the
    /// algorithm's own model configuration. Pointers are relative to the configuration
    /// (`/batch_size`, `/model/php_hidden`).
    pub fn validate(&self, algorithm: Algorithm) -> Result<(), FieldError> {
        let bad = |field: &str, msg: String| Err(FieldError::new(format!("/{field}"), msg));
        let between = |lo: usize, hi: usize| format!("must be between {lo} and {hi}");
        if self.steps < 1 {
            return bad("steps", "must be at least 1".into());
        }
        if !(1..=TrainConfig::MAX_BATCH_SIZE).contains(&self.batch_size) {
            return bad("batch_size", between(1, TrainConfig::MAX_BATCH_SIZE));
        }
        if self.max_traces == Some(0) {
            return bad("max_traces", "must be at least 1".into());
        }
        if !(0.0..=TrainConfig::MAX_VALIDATION_SPLIT).contains(&self.validation_split) {
            return bad(
                "validation_split",
                format!(
                    "must be between 0 and {}",
                    TrainConfig::MAX_VALIDATION_SPLIT
                ),
            );
        }
        if self.eval_every < 1 {
            return bad("eval_every", "must be at least 1".into());
        }
        if self.checkpoint_every < 1 {
            return bad("checkpoint_every", "must be at least 1".into());
        }
        if !(self.learning_rate > 0.0 && self.learning_rate <= Self::MAX_LEARNING_RATE) {
            return bad(
                "learning_rate",
                format!(
                    "must be a positive number at most {}",
                    Self::MAX_LEARNING_RATE
                ),
            );
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return bad("weight_decay", "must be zero or positive".into());
        }
        if !(1..=TrainConfig::MAX_THREADS).contains(&self.threads) {
            return bad("threads", between(1, TrainConfig::MAX_THREADS));
        }
        if !(1..=TrainConfig::MAX_RESTARTS).contains(&self.restarts) {
            return bad("restarts", between(1, TrainConfig::MAX_RESTARTS));
        }
        if let Some(rounds) = &self.feedback_rounds {
            if rounds.is_empty() || rounds.len() > TrainConfig::MAX_FEEDBACK_ROUNDS {
                return bad(
                    "feedback_rounds",
                    format!(
                        "names 1 to {} rounds (omit it to train on every round)",
                        TrainConfig::MAX_FEEDBACK_ROUNDS
                    ),
                );
            }
            let mut seen = std::collections::HashSet::new();
            for (i, &r) in rounds.iter().enumerate() {
                if r < 0 {
                    return bad(
                        &format!("feedback_rounds/{i}"),
                        "must be zero or positive".into(),
                    );
                }
                if !seen.insert(r) {
                    return bad(
                        &format!("feedback_rounds/{i}"),
                        format!("round {r} is named twice"),
                    );
                }
            }
        }
        if let Some(r) = &self.relabel {
            r.check().map_err(|e| e.under("/relabel"))?;
        }
        if self
            .invariant_images
            .is_some_and(|k| k > super::invariance::MAX_PER_DEMO)
        {
            return bad(
                "invariant_images",
                between(0, super::invariance::MAX_PER_DEMO),
            );
        }
        algorithm
            .module()
            .check_model(self.model.as_ref())
            .map_err(|e| e.under("/model"))?;
        match &self.select {
            Some(sel) => self.check_select(sel, algorithm),
            None => Ok(()),
        }
    }

    /// `config.select`'s own limits, and every candidate's model as the algorithm checks it.
    fn check_select(
        &self,
        sel: &super::api::SelectConfig,
        algorithm: Algorithm,
    ) -> Result<(), FieldError> {
        use super::api::SelectConfig;
        let bad = |field: &str, msg: String| Err(FieldError::new(format!("/select/{field}"), msg));
        if !(sel.holdout > 0.0 && sel.holdout <= SelectConfig::MAX_HOLDOUT) {
            return bad(
                "holdout",
                format!(
                    "must be above 0 and at most {} (a fraction of the training demos)",
                    SelectConfig::MAX_HOLDOUT
                ),
            );
        }
        if sel.refit_from == super::api::RefitFrom::Chosen && !sel.refit {
            return bad(
                "refit_from",
                "applies only to a refit: set refit to true, or leave refit_from out".into(),
            );
        }
        let max_samples = super::hvil::MAX_POSTERIOR_SAMPLES;
        if !(1..=max_samples).contains(&sel.samples) {
            return bad("samples", format!("must be between 1 and {max_samples}"));
        }
        if sel.candidates.len() > SelectConfig::MAX_CANDIDATES {
            return bad(
                "candidates",
                format!("names at most {} candidates", SelectConfig::MAX_CANDIDATES),
            );
        }
        for (i, c) in sel.candidates.iter().enumerate() {
            if !c.is_object() {
                return bad(
                    &format!("candidates/{i}"),
                    "must be an object of model fields (merged over config.model)".into(),
                );
            }
        }
        for (i, m) in sel.models(self.model.as_ref()).iter().enumerate() {
            algorithm
                .module()
                .check_model(m.as_ref())
                .map_err(|e| e.under(&format!("/select/candidates/{i}")))?;
        }
        let runs = sel.candidates.len().max(1) * self.restarts;
        if runs > SelectConfig::MAX_RUNS {
            return bad(
                "candidates",
                format!(
                    "{} candidates × {} restarts make {runs} runs, past the limit of {}",
                    sel.candidates.len().max(1),
                    self.restarts,
                    SelectConfig::MAX_RUNS
                ),
            );
        }
        Ok(())
    }

    /// What [`TrainConfig::validate`] cannot check without the dataset: that a selection has
    /// demos to hold out, given the `n_traces` the dataset has. Pointers as `validate`'s.
    /// The demos a job on a dataset of `n_traces` traces trains on, before any split: the
    /// first `max_traces`.
    fn demos_of(&self, n_traces: usize) -> usize {
        self.max_traces.map_or(n_traces, |m| m.min(n_traces))
    }

    /// `invariant_images` against the dataset's schema and its `n_traces` traces: images
    /// need an invariance the schema declares, and must keep the training set within
    /// [`super::invariance::MAX_TRACES`] traces.
    pub fn check_images(&self, schema: &Schema, n_traces: usize) -> Result<(), FieldError> {
        use super::invariance::MAX_TRACES;
        let Some(k) = self.invariant_images.filter(|&k| k > 0) else {
            return Ok(());
        };
        let bad = |msg: String| Err(FieldError::new("/invariant_images", msg));
        if schema.ordinal().is_none() {
            return bad(
                "the dataset's schema declares no invariance to draw images under (its \
                 `ordinal` blocks): leave invariant_images out or at 0"
                    .into(),
            );
        }
        let n = self.demos_of(n_traces);
        if n.saturating_mul(k + 1) > MAX_TRACES {
            return bad(format!(
                "{n} demos with {k} images each make {} traces, more than the {MAX_TRACES} a \
                 job trains on: ask for fewer images, or set max_traces",
                n.saturating_mul(k + 1)
            ));
        }
        Ok(())
    }

    pub fn check_traces(&self, n_traces: usize) -> Result<(), FieldError> {
        let Some(sel) = &self.select else {
            return Ok(());
        };
        let n = self.demos_of(n_traces);
        let (train, _) = super::api::validation_sizes(self.validation_split, n);
        if sel.holdout_size(train).is_none() {
            return Err(FieldError::new(
                "/select/holdout",
                format!(
                    "the job trains on {train} demo(s) (of {n}, after validation_split): a \
                     selection needs at least 2, one held out and one to train on; upload \
                     more demos, or leave config.select out"
                ),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn algorithms_keep_their_names_in_json_and_list_the_registry_when_unknown() {
        for a in [Algorithm::Hvil, Algorithm::BcLstm, Algorithm::BcMlp] {
            let v = serde_json::to_value(a).unwrap();
            assert_eq!(v, json!(a.name()));
            assert_eq!(serde_json::from_value::<Algorithm>(v).unwrap(), a);
            assert_eq!(a.name().parse::<Algorithm>().unwrap(), a);
        }
        assert_eq!(
            "bc-gru".parse::<Algorithm>().unwrap_err(),
            "unknown algorithm \"bc-gru\" (expected hvil, bc-lstm, bc-mlp or hg-dagger-q)"
        );
        assert!(Algorithm::Hvil.needs_hierarchy() && !Algorithm::BcMlp.needs_hierarchy());
    }

    #[test]
    fn a_config_is_refused_at_the_field_past_its_limit() {
        let at = |c: TrainConfig, a: Algorithm| c.validate(a).unwrap_err().pointer;
        let base = TrainConfig::default;
        assert!(base().validate(Algorithm::Hvil).is_ok());
        let edge = TrainConfig {
            batch_size: 1024,
            validation_split: 0.9,
            threads: 64,
            restarts: 16,
            weight_decay: 0.0,
            ..base()
        };
        assert!(edge.validate(Algorithm::BcMlp).is_ok());
        let c = |f: fn(&mut TrainConfig)| {
            let mut c = base();
            f(&mut c);
            c
        };
        let hvil = Algorithm::Hvil;
        assert_eq!(at(c(|c| c.batch_size = 1025), hvil), "/batch_size");
        assert_eq!(
            at(c(|c| c.validation_split = 0.95), hvil),
            "/validation_split"
        );
        assert_eq!(at(c(|c| c.steps = 0), hvil), "/steps");
        assert_eq!(at(c(|c| c.threads = 65), hvil), "/threads");
        assert_eq!(at(c(|c| c.restarts = 0), hvil), "/restarts");
        assert_eq!(at(c(|c| c.max_traces = Some(0)), hvil), "/max_traces");
        for lr in [f64::NAN, f64::INFINITY, 0.0, -1e-3, 1.5, 1e300] {
            let config = TrainConfig {
                learning_rate: lr,
                ..base()
            };
            assert_eq!(at(config, hvil), "/learning_rate", "{lr}");
        }
        let model = |m| TrainConfig {
            model: Some(m),
            ..base()
        };
        assert_eq!(
            at(model(json!({"php_hidden": -1})), hvil),
            "/model/php_hidden"
        );
        assert_eq!(
            at(model(json!({"php_hidden": 0})), hvil),
            "/model/php_hidden"
        );
        assert_eq!(at(model(json!({"layers": 2})), hvil), "/model/layers");
        assert_eq!(
            at(model(json!({"layers": "2"})), Algorithm::BcLstm),
            "/model/layers"
        );
        assert!(model(json!({"layers": 2}))
            .validate(Algorithm::BcLstm)
            .is_ok());
    }

    #[test]
    fn images_need_a_declared_invariance_and_must_keep_the_job_within_its_trace_limit() {
        use crate::domain::{ActionSpec, OrdinalSpec};
        let plain = Schema::new(4, vec![ActionSpec::named("a")], 0).unwrap();
        let ordinal = plain
            .clone()
            .with_ordinal(OrdinalSpec {
                size: 4,
                blocks: vec![0],
            })
            .unwrap();
        let images = |k: Option<usize>, max_traces: Option<usize>| TrainConfig {
            invariant_images: k,
            max_traces,
            ..TrainConfig::default()
        };
        for k in [None, Some(0)] {
            assert!(images(k, None).check_images(&plain, 10).is_ok());
        }
        let e = images(Some(1), None).check_images(&plain, 10).unwrap_err();
        assert_eq!(e.pointer, "/invariant_images");
        assert!(
            e.message.contains("declares no invariance"),
            "{}",
            e.message
        );
        assert!(images(Some(64), None).check_images(&ordinal, 1_538).is_ok());
        let e = images(Some(64), None)
            .check_images(&ordinal, 1_539)
            .unwrap_err();
        assert!(e.message.contains("100035 traces"), "{}", e.message);
        assert!(images(Some(64), Some(1_000))
            .check_images(&ordinal, 1_539)
            .is_ok());
        let e = images(Some(65), None)
            .validate(Algorithm::Hvil)
            .unwrap_err();
        assert_eq!(e.pointer, "/invariant_images");
    }
}
