//! Does model selection on held-out demos (`config.select`) pick the candidate that does best
//! on the test traces? For each demo pool and each candidate model, one run with
//! `select: {candidates: [that one]}` (the same held-out demos for every candidate of a pool,
//! as one sweep would hold out), its held-out figures beside its exact match on fresh test
//! traces; then, per pool, the candidate the rule picks against the best on test.
//!
//! ```sh
//! cargo run --release --example select_rule -- bubblesort --pools 3 --demos 20 --steps 10000 \
//!   --candidates '[{"php_hidden":16},{"php_hidden":64,"posterior_samples":4}]' \
//!   --out results/s5-select/bubblesort.csv
//! ```
//!
//! Tasks: `bubblesort` and `maze` (their presets' generators, pools `10000 + p`, test seed
//! 1000003, as `hilt experiment` draws them) and `tidy`, the README's "Your own task" task
//! with a generator of its own here (below).

use std::io::Write;

use anyhow::{Context, Result};
use clap::Parser;
use hilt::domain::{Hierarchy, HierarchySpec, Schema, Trace, TraceSpec};
use hilt::learn::{self, Algorithm, NoObserver, TrainConfig, TrainRequest, TrainResult};
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

#[derive(Parser)]
struct Args {
    /// bubblesort, maze or tidy.
    task: String,
    #[arg(long, default_value_t = 3)]
    pools: u64,
    #[arg(long, default_value_t = 20)]
    demos: usize,
    #[arg(long, default_value_t = 100)]
    test: usize,
    #[arg(long, default_value_t = 10_000)]
    steps: usize,
    /// hvil (unannotated demos), h-bc (hvil on annotated demos), bc-lstm or bc-mlp.
    #[arg(long, default_value = "hvil")]
    algorithm: String,
    /// A JSON list of model configurations.
    #[arg(long)]
    candidates: String,
    /// Training settings over the defaults (JSON), e.g. the maze's learning rate.
    #[arg(long)]
    config: Option<String>,
    #[arg(long, default_value_t = 0.2)]
    holdout: f64,
    #[arg(long, default_value_t = 8)]
    samples: usize,
    /// Append the rows here (CSV).
    #[arg(long)]
    out: std::path::PathBuf,
}

/// Demos of a task: `count` of them, deterministic in the seed.
type Generator = dyn Fn(usize, u64) -> Vec<Trace>;

/// A run's candidate, held-out log-likelihood and exact match, and test exact match.
type Row = (usize, f64, f64, f64);

/// CPU seconds of this process so far.
fn cpu_seconds() -> f64 {
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 * 1e-6;
    t(u.ru_utime) + t(u.ru_stime)
}

fn main() -> Result<()> {
    let args = Args::parse();
    let candidates: Vec<Value> = serde_json::from_str(&args.candidates).context("--candidates")?;
    let (schema, hierarchy, generate): (Schema, Hierarchy, Box<Generator>) =
        match args.task.as_str() {
            "tidy" => (tidy::schema(), tidy::hierarchy(), Box::new(tidy::generate)),
            name => {
                let env = hilt::envs::get(name).context("unknown task")?;
                (
                    env.schema(),
                    env.hierarchy(),
                    Box::new(move |n, s| env.generate(n, s, 0.0)),
                )
            }
        };
    let annotated = args.algorithm == "h-bc";
    let algorithm: Algorithm = if annotated {
        "hvil"
    } else {
        args.algorithm.as_str()
    }
    .parse()
    .map_err(anyhow::Error::msg)?;
    let test = generate(args.test, 1_000_003);
    let base: TrainConfig = match &args.config {
        Some(c) => serde_json::from_str(c).context("--config")?,
        None => TrainConfig::default(),
    };
    let new = !args.out.exists();
    if let Some(dir) = args.out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let mut out = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&args.out)?;
    if new {
        writeln!(
            out,
            "task,algorithm,pool,demos,steps,candidate,model,heldout_ll,heldout_ll_per_step,\
             heldout_exact,heldout_per_step,test_exact,test_per_step,cpu_seconds"
        )?;
    }
    for pool in 0..args.pools {
        let demos: Vec<Trace> = generate(args.demos, 10_000 + pool)
            .into_iter()
            .map(|t| if annotated { t } else { t.without_annotation() })
            .collect();
        let mut rows: Vec<Row> = Vec::new();
        for (i, cand) in candidates.iter().enumerate() {
            let mut config = TrainConfig {
                steps: args.steps,
                seed: pool,
                ..base.clone()
            };
            config.select = Some(serde_json::from_value(json!({
                "holdout": args.holdout, "samples": args.samples, "candidates": [cand]
            }))?);
            let cpu = cpu_seconds();
            let result = learn::train(
                TrainRequest {
                    algorithm,
                    schema: &schema,
                    hierarchy: algorithm.needs_hierarchy().then_some(&hierarchy),
                    traces: &demos,
                    config: &config,
                    resume: None,
                    labelled: &[],
                    warm_start: None,
                },
                &mut NoObserver,
            )?;
            let TrainResult::Finished { policy, metrics } = result else {
                anyhow::bail!("cancelled")
            };
            let run = metrics.selection.context("a selection")?.runs[0].clone();
            let eval = learn::evaluate(&learn::Policy::load(&policy)?, &test)?;
            let cpu = cpu_seconds() - cpu;
            let line = format!(
                "{},{},{pool},{},{},{i},\"{}\",{:.4},{:.5},{:.3},{:.4},{:.3},{:.4},{cpu:.0}",
                args.task,
                args.algorithm,
                args.demos,
                args.steps,
                cand.to_string().replace('"', "'"),
                run.log_likelihood,
                run.log_likelihood_per_step,
                run.exact_match,
                run.per_step_accuracy,
                eval.exact_match,
                eval.per_step_accuracy,
            );
            println!("{line}");
            writeln!(out, "{line}")?;
            rows.push((i, run.log_likelihood, run.exact_match, eval.exact_match));
        }
        let by = |f: &dyn Fn(&Row) -> (f64, f64)| {
            rows.iter()
                .max_by(|a, b| f(a).partial_cmp(&f(b)).unwrap())
                .unwrap()
                .0
        };
        let pick_ll = by(&|r| (r.1, r.2));
        let pick_em = by(&|r| (r.2, r.1));
        let best = rows.iter().map(|r| r.3).fold(f64::NEG_INFINITY, f64::max);
        println!(
            "# pool {pool}: log-likelihood picks {pick_ll} (test {:.3}), exact match picks \
             {pick_em} (test {:.3}), best on test {best:.3}",
            rows[pick_ll].3, rows[pick_em].3
        );
    }
    Ok(())
}

/// `tidy`: fetch `n` boxes one by one (task `[n]`), box `k` lying `k + 1` steps from home;
/// walk out, grab, walk back, put. Observation `[position / 5, holding, at the box, at
/// home]`. The root must count the boxes (its clock against the task), `move_one` sequences
/// walk–grab–walk–put from its last call and `holding`, `walk` stops where the observation
/// says.
mod tidy {
    use super::*;

    pub fn schema() -> Schema {
        let a = hilt::domain::ActionSpec::named;
        Schema::new(4, vec![a("step"), a("grab"), a("put")], 1).unwrap()
    }

    pub fn hierarchy_spec() -> HierarchySpec {
        serde_json::from_value(json!({"root": "tidy", "procedures": [
            {"name": "tidy", "calls": ["move_one"], "clocked": true},
            {"name": "move_one", "calls": ["walk", "grab", "put"]},
            {"name": "walk", "calls": ["step"]}
        ]}))
        .unwrap()
    }

    pub fn hierarchy() -> Hierarchy {
        Hierarchy::new(hierarchy_spec(), &schema()).unwrap()
    }

    /// `count` annotated demos, `n` from 1 to 4 boxes, deterministic in `seed`.
    pub fn generate(count: usize, seed: u64) -> Vec<Trace> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        (0..count).map(|_| demo(rng.random_range(1..=4))).collect()
    }

    fn demo(n: usize) -> Trace {
        let mut steps = Vec::new();
        let mut annotation: Vec<Value> = Vec::new();
        let obs = |pos: usize, holding: bool, target: usize| {
            json!([
                pos as f32 / 5.0,
                f32::from(u8::from(holding)),
                f32::from(u8::from(pos == target)),
                f32::from(u8::from(pos == 0))
            ])
        };
        let mut step = |o: Value, action: Option<&str>, decisions: Value| {
            steps.push(json!({"observation": o, "action": action}));
            annotation.push(decisions);
        };
        for k in 0..n {
            let d = k + 1;
            for p in 0..d {
                let dec = match (k, p) {
                    (0, 0) => json!(["move_one", "walk", "step"]),
                    (_, 0) => json!([null, "move_one", "walk", "step"]),
                    _ => json!(["step"]),
                };
                step(obs(p, false, d), Some("step"), dec);
            }
            step(obs(d, false, d), Some("grab"), json!([null, "grab"]));
            for p in (1..=d).rev() {
                let dec = if p == d {
                    json!(["walk", "step"])
                } else {
                    json!(["step"])
                };
                step(obs(p, true, d), Some("step"), dec);
            }
            step(obs(0, true, d), Some("put"), json!([null, "put"]));
        }
        step(obs(0, false, usize::MAX), None, json!([null, null]));
        let spec: TraceSpec = serde_json::from_value(json!({
            "task": [n as f32], "steps": steps, "annotation": annotation
        }))
        .unwrap();
        let t = Trace::parse(spec, &schema()).unwrap();
        hilt::policy::replay_annotation(&hierarchy(), &t).expect("the teacher's stack replays");
        t
    }
}
