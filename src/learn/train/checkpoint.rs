//! Checkpoints of the training loop: the weights, the optimizer's moments, the learner's running
//! state, the loop's own state and the best model of the earlier restarts, in one safetensors
//! blob; and reading one back to resume exactly where it was taken.

use std::collections::HashMap;

use anyhow::{Context, Result};
use candle_core::Tensor;

use crate::learn::algorithm::Learner;
use crate::learn::api::{Checkpoint, SelectionRun};
use crate::learn::params::{self, Adam};

/// Where the loop of one restart stands; all of it goes into checkpoints.
#[derive(Default)]
pub(super) struct LoopState {
    pub(super) step: usize,
    pub(super) batches: u64,
    pub(super) best: Option<HashMap<String, Tensor>>,
    pub(super) best_score: Option<f64>,
    pub(super) best_step: usize,
    pub(super) last_validation: Option<f64>,
    pub(super) stale_validations: usize,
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

/// A checkpoint of restart (or selection run) `restart` where its loop stands (`st`), with the
/// kept model of the earlier runs (`chosen`) and a selection's figures of them (`runs`).
pub(super) fn save_checkpoint(
    restart: usize,
    st: &LoopState,
    learner: &dyn Learner,
    adam: &Adam,
    chosen: Option<&Candidate>,
    runs: &[SelectionRun],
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
        meta.insert("cand_run".into(), ch.run.to_string());
        meta.insert("cand_model".into(), ch.model.to_string());
        meta.insert(
            "cand_heldout".into(),
            ch.heldout
                .map_or(String::new(), |(a, b)| format!("{a},{b}")),
        );
    }
    if !runs.is_empty() {
        meta.insert("selection_runs".into(), runs_to_text(runs));
    }
    Ok(Checkpoint {
        step: restart * steps_per_restart + st.step,
        bytes: params::to_safetensors(&tensors, Some(meta))?,
    })
}

/// The figures of a selection's finished runs as text: JSON, with every figure a string
/// in Rust's shortest round-trip form (a JSON number may read back a unit in the last place
/// off, and a resumed run must rank and report exactly what an uninterrupted one does).
fn runs_to_text(runs: &[SelectionRun]) -> String {
    let rows: Vec<serde_json::Value> = runs
        .iter()
        .map(|r| {
            serde_json::json!({
                "candidate": r.candidate,
                "restart": r.restart,
                "model": r.model,
                "figures": [
                    r.log_likelihood.to_string(),
                    r.log_likelihood_per_step.to_string(),
                    r.exact_match.to_string(),
                    r.per_step_accuracy.to_string(),
                    opt_str(r.validation_exact_match),
                ],
            })
        })
        .collect();
    serde_json::Value::Array(rows).to_string()
}

fn runs_from_text(text: &str) -> Result<Vec<SelectionRun>> {
    #[derive(serde::Deserialize)]
    struct Row {
        candidate: usize,
        restart: usize,
        model: serde_json::Value,
        figures: [String; 5],
    }
    let rows: Vec<Row> = serde_json::from_str(text)?;
    rows.into_iter()
        .map(|r| {
            let [ll, lls, em, psa, val] = r.figures;
            Ok(SelectionRun {
                candidate: r.candidate,
                restart: r.restart,
                model: r.model,
                log_likelihood: ll.parse()?,
                log_likelihood_per_step: lls.parse()?,
                exact_match: em.parse()?,
                per_step_accuracy: psa.parse()?,
                validation_exact_match: if val.is_empty() {
                    None
                } else {
                    Some(val.parse()?)
                },
            })
        })
        .collect()
}

/// The tensors named `prefix…`, with the prefix removed.
fn with_prefix(tensors: &HashMap<String, Tensor>, prefix: &str) -> HashMap<String, Tensor> {
    tensors
        .iter()
        .filter_map(|(k, v)| k.strip_prefix(prefix).map(|n| (n.to_string(), v.clone())))
        .collect()
}

/// A checkpoint read back: where to resume and what the earlier restarts left.
pub(super) struct SavedRun {
    pub(super) restart: usize,
    pub(super) candidate: Option<Candidate>,
    /// A selection's figures of the runs finished before it.
    pub(super) runs: Vec<SelectionRun>,
    tensors: HashMap<String, Tensor>,
    meta: HashMap<String, String>,
}

/// Reads a checkpoint back (what [`save_checkpoint`] wrote).
pub(super) fn read_checkpoint(ckpt: &Checkpoint) -> Result<SavedRun> {
    let (tensors, meta) =
        params::from_safetensors(&ckpt.bytes).context("reading the checkpoint")?;
    let strip = |prefix: &str| with_prefix(&tensors, prefix);
    let get = |k: &str| {
        meta.get(k)
            .with_context(|| format!("the checkpoint lacks {k}"))
    };
    let restart = get("restart")?.parse()?;
    // Written since selections exist; a checkpoint of an earlier version has none.
    let json = |k: &str| {
        meta.get(k)
            .map(|v| serde_json::from_str::<serde_json::Value>(v))
    };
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
            run: meta.get("cand_run").map_or(Ok(0), |v| v.parse())?,
            model: json("cand_model").transpose()?.unwrap_or_default(),
            heldout: match meta.get("cand_heldout").map(|v| v.split_once(',')) {
                Some(Some((a, b))) => Some((a.parse()?, b.parse()?)),
                _ => None,
            },
        })
    };
    let runs = match meta.get("selection_runs") {
        Some(v) => runs_from_text(v).context("the checkpoint's selection runs")?,
        None => Vec::new(),
    };
    Ok(SavedRun {
        restart,
        candidate,
        runs,
        tensors,
        meta,
    })
}

impl SavedRun {
    pub(super) fn state_step(&self) -> usize {
        self.meta
            .get("step")
            .and_then(|s| s.parse().ok())
            .unwrap_or(0)
    }

    /// Loads the weights, optimizer and learner state, and returns the loop state.
    pub(super) fn restore(self, learner: &dyn Learner, adam: &mut Adam) -> Result<LoopState> {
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

/// The kept model of a finished restart.
pub(super) struct Candidate {
    pub(super) tensors: HashMap<String, Tensor>,
    /// Training objective per trace (lower is better).
    pub(super) objective: f64,
    pub(super) validation: Option<f64>,
    pub(super) best_step: usize,
    /// The run it came from (a restart, or a selection's run).
    pub(super) run: usize,
    /// Its full model configuration.
    pub(super) model: serde_json::Value,
    /// A selection's ranking key on the held-out demos (higher is better).
    pub(super) heldout: Option<(f64, f64)>,
}

impl Candidate {
    /// Whether `self` beats `other`: a better held-out figure in a selection; else better
    /// validation if there is one, else a lower objective.
    pub(super) fn beats(&self, other: &Candidate) -> bool {
        if let (Some(a), Some(b)) = (self.heldout, other.heldout) {
            return a > b;
        }
        match (self.validation, other.validation) {
            (Some(a), Some(b)) if a != b => a > b,
            _ => self.objective < other.objective,
        }
    }
}
