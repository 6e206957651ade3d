//! `hilt experiment interactive`: exact match on held-out traces of a built-in environment
//! (`--env`) against the teacher's cumulative cost, for hierarchical behaviour cloning (more
//! demonstrations), flat DAgger and hierarchically guided DAgger, all from the same initial
//! annotated demos.

use std::io::Write;
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;

use super::driver::{Interactive, Method};
use crate::domain::Trace;
use crate::envs::env_arg;
use crate::envs::Environment;
use crate::learn::{self, TrainConfig};

/// The seed of the held-out test traces and their instances: the test set of the Figure 1
/// experiment (`experiment.rs`), so that the two are comparable.
const TEST_SEED: u64 = 1_000_003;

#[derive(Args, Debug)]
pub struct InteractiveArgs {
    /// The environment whose teacher demonstrates, labels and inspects.
    #[arg(long, default_value = "bubblesort", value_parser = env_arg())]
    pub env: &'static dyn Environment,
    /// Seeds (each: its own initial demos, instances and training seed).
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// Initial annotated teacher demonstrations, shared by every method of a seed.
    #[arg(long, default_value_t = 10)]
    pub initial_demos: usize,
    /// Rounds after the initial behaviour cloning.
    #[arg(long, default_value_t = 4)]
    pub rounds: usize,
    /// Rollouts (DAgger, hg-DAgger) or new demonstrations (h-BC) per round.
    #[arg(long, default_value_t = 5)]
    pub episodes: usize,
    /// Training traces of the initial behaviour cloning.
    #[arg(long, default_value_t = 4_000)]
    pub initial_steps: usize,
    /// Training items (traces or labelled rollouts) of each round's warm retrain.
    #[arg(long, default_value_t = 1_500)]
    pub round_steps: usize,
    #[arg(long, value_delimiter = ',', default_value = "h-bc,dagger,hg-dagger")]
    pub methods: Vec<Method>,
    /// Held-out test traces.
    #[arg(long, default_value_t = 100)]
    pub test: usize,
    /// Runs at once (one core each).
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Model settings as JSON, over the algorithm's defaults for every run. The README's
    /// figures were measured with the paper's HVIL model, hilt's default before session 8:
    /// `{"php_hidden": 16, "posterior_samples": 1}`.
    #[arg(long, value_parser = super::experiment::parse_json)]
    pub model: Option<serde_json::Value>,
    /// Training settings as JSON, over the defaults of every fit (e.g. `{"invariant_images":
    /// 0}`: the README's figures were measured before BubbleSort's schema declared its
    /// invariance, so without images); the steps and the seed still apply.
    #[arg(long, value_parser = super::experiment::parse_json)]
    pub config: Option<serde_json::Value>,
    /// Where `interactive.csv` and `interactive.svg` go.
    #[arg(long, default_value = "results/interactive")]
    pub out: PathBuf,
}

#[derive(Debug, Clone)]
struct Row {
    method: Method,
    seed: u64,
    round: usize,
    cost: learn::feedback::Cost,
    demos: usize,
    labelled: usize,
    rollouts_passed: usize,
    exact_match: f64,
    per_step_accuracy: f64,
    /// Fraction of the test instances on which the policy's own rollout reaches the goal
    /// (full inspection).
    success: f64,
    seconds: f64,
}

/// Exact match and per-step accuracy on the test traces, and task success (the full
/// inspection hg-DAgger asks for: the policy's own rollout, up to the environment's episode
/// limit, achieves the task) on their instances.
fn evaluate(state: &Interactive, env: &dyn Environment, test: &[Trace]) -> Result<(f64, f64, f64)> {
    let policy = learn::Policy::load(&state.policy)?;
    let e = learn::evaluate(&policy, test)?;
    // Fresh instances each time: a rollout consumes its episode.
    let instances = env.instances(test.len(), TEST_SEED);
    let n = instances.len().max(1);
    let mut solved = 0;
    for instance in instances {
        solved += usize::from(env.success(&policy, instance)?);
    }
    Ok((e.exact_match, e.per_step_accuracy, solved as f64 / n as f64))
}

pub fn run(args: InteractiveArgs) -> Result<()> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let env = args.env;
    let schema = env.schema();
    let h = env.hierarchy();
    let test = env.generate(args.test, TEST_SEED, 0.0);
    let base = super::experiment::base_config(args.config.as_ref())?;
    let config = |seed: u64, steps: usize| TrainConfig {
        steps,
        seed,
        model: args.model.clone(),
        ..base.clone()
    };
    let csv = args.out.join("interactive.csv");
    let rows: Mutex<Vec<Row>> = Mutex::new(Vec::new());
    let save = |rows: &Mutex<Vec<Row>>| -> Result<()> {
        let mut r = rows.lock().unwrap().clone();
        r.sort_by_key(|r| (r.method.name(), r.seed, r.round));
        write_csv(&csv, &r)
    };

    // The initial h-BC per seed, shared by every method (Algorithm 2, line 2).
    let initial: Vec<(Interactive, f64)> =
        parallel((0..args.seeds).collect(), args.jobs, |seed| -> Result<_> {
            let started = Instant::now();
            let mut teaching = env.teaching(teaching_seed(seed));
            let state = Interactive::start(
                Method::HBc,
                &schema,
                &h,
                &mut *teaching,
                args.initial_demos,
                &config(seed, args.initial_steps),
            )?;
            let (em, acc, _) = evaluate(&state, env, &test)?;
            eprintln!(
                "seed {seed}: initial h-BC on {} demos: exact match {em:.2} ({:.0} s)",
                args.initial_demos,
                started.elapsed().as_secs_f64()
            );
            Ok((state, acc))
        })?;

    let tasks: Vec<(u64, Method)> = (0..args.seeds)
        .flat_map(|s| args.methods.iter().map(move |&m| (s, m)))
        .collect();
    parallel(tasks, args.jobs, |(seed, method)| -> Result<()> {
        let started = Instant::now();
        let (state, _) = &initial[seed as usize];
        let mut state = state.clone();
        // The teacher's stream where the initial h-BC left it: the same seed, past the
        // initial demonstrations.
        let mut teaching = env.teaching(teaching_seed(seed));
        for _ in 0..args.initial_demos {
            teaching.demonstrate();
        }
        state.method = method;
        let mut passed = 0;
        for round in 0..=args.rounds {
            if round > 0 {
                let r = state.round(
                    &schema,
                    &h,
                    &mut *teaching,
                    args.episodes,
                    &config(seed * 1_000 + round as u64, args.round_steps),
                )?;
                passed = r.passed;
            }
            let (exact_match, per_step_accuracy, success) = evaluate(&state, env, &test)?;
            eprintln!(
                "{} seed {seed} round {round}: {} labels, {} inspections → exact match {exact_match:.2}",
                method.name(),
                state.cost.labels(),
                state.cost.inspections()
            );
            rows.lock().unwrap().push(Row {
                method,
                seed,
                round,
                cost: state.cost,
                demos: state.demos.len(),
                labelled: state.labelled.len(),
                rollouts_passed: passed,
                exact_match,
                per_step_accuracy,
                success,
                seconds: started.elapsed().as_secs_f64(),
            });
            save(&rows)?;
        }
        Ok(())
    })?;
    let rows = rows.into_inner().unwrap();
    print_table(env, &rows, &args.methods, args.rounds);
    plot(env, &args.out.join("interactive.svg"), &rows, &args.methods)?;
    eprintln!("wrote {} and interactive.svg", csv.display());
    Ok(())
}

/// The seed of the teacher's instance stream for experiment seed `seed`.
fn teaching_seed(seed: u64) -> u64 {
    20_000 + seed
}

/// Runs `f` over `items` on `jobs` threads; the results in item order.
pub(super) fn parallel<I: Send, T: Send>(
    items: Vec<I>,
    jobs: usize,
    f: impl Fn(I) -> Result<T> + Sync,
) -> Result<Vec<T>> {
    let n = items.len();
    let queue = Mutex::new(items.into_iter().enumerate().collect::<Vec<_>>());
    let out: Mutex<Vec<Option<T>>> = Mutex::new((0..n).map(|_| None).collect());
    std::thread::scope(|s| -> Result<()> {
        let handles: Vec<_> = (0..jobs.max(1))
            .map(|_| {
                s.spawn(|| -> Result<()> {
                    loop {
                        let next = {
                            let mut q = queue.lock().unwrap();
                            if q.is_empty() {
                                None
                            } else {
                                Some(q.remove(0))
                            }
                        };
                        let Some((i, item)) = next else {
                            return Ok(());
                        };
                        let r = f(item)?;
                        out.lock().unwrap()[i] = Some(r);
                    }
                })
            })
            .collect();
        for h in handles {
            h.join().expect("an experiment thread panicked")?;
        }
        Ok(())
    })?;
    Ok(out
        .into_inner()
        .unwrap()
        .into_iter()
        .map(|r| r.expect("every item ran"))
        .collect())
}

fn write_csv(path: &std::path::Path, rows: &[Row]) -> Result<()> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(
        f,
        "method,seed,round,labels,high_level_labels,low_level_labels,full_labels,\
         full_inspections,low_level_inspections,demos,labelled_rollouts,rollouts_passed,\
         exact_match,per_step_accuracy,success,seconds"
    )?;
    for r in rows {
        let c = &r.cost;
        writeln!(
            f,
            "{},{},{},{},{},{},{},{},{},{},{},{},{:.4},{:.4},{:.4},{:.1}",
            r.method.name(),
            r.seed,
            r.round,
            c.labels(),
            c.high_level_labels,
            c.low_level_labels,
            c.full_labels,
            c.full_inspections,
            c.low_level_inspections,
            r.demos,
            r.labelled,
            r.rollouts_passed,
            r.exact_match,
            r.per_step_accuracy,
            r.success,
            r.seconds
        )?;
    }
    f.flush()?;
    Ok(())
}

/// Per method and round: mean labels, mean inspections, exact match mean [min, max].
struct Cell {
    method: Method,
    round: usize,
    labels: f64,
    inspections: f64,
    mean: f64,
    min: f64,
    max: f64,
    success: f64,
    seeds: usize,
}

fn summarize(rows: &[Row], methods: &[Method], rounds: usize) -> Vec<Cell> {
    let mut out = Vec::new();
    for &m in methods {
        for round in 0..=rounds {
            let rs: Vec<&Row> = rows
                .iter()
                .filter(|r| r.method == m && r.round == round)
                .collect();
            if rs.is_empty() {
                continue;
            }
            let n = rs.len() as f64;
            let em = rs.iter().map(|r| r.exact_match);
            out.push(Cell {
                method: m,
                round,
                labels: rs.iter().map(|r| r.cost.labels() as f64).sum::<f64>() / n,
                inspections: rs.iter().map(|r| r.cost.inspections() as f64).sum::<f64>() / n,
                mean: em.clone().sum::<f64>() / n,
                min: em.clone().fold(f64::INFINITY, f64::min),
                max: em.fold(f64::NEG_INFINITY, f64::max),
                success: rs.iter().map(|r| r.success).sum::<f64>() / n,
                seeds: rs.len(),
            });
        }
    }
    out
}

fn print_table(env: &dyn Environment, rows: &[Row], methods: &[Method], rounds: usize) {
    println!(
        "| method | round | labels (mean) | inspections (mean) | exact match (mean [min, max]) | {} (mean) |",
        env.goal_reached()
    );
    println!("|---|---:|---:|---:|---|---:|");
    for c in summarize(rows, methods, rounds) {
        println!(
            "| {} | {} | {:.0} | {:.0} | {:.3} [{:.2}, {:.2}]{} | {:.3} |",
            c.method.name(),
            c.round,
            c.labels,
            c.inspections,
            c.mean,
            c.min,
            c.max,
            if c.seeds < 3 {
                format!(" ({} seeds)", c.seeds)
            } else {
                String::new()
            },
            c.success
        );
    }
}

fn plot(
    env: &dyn Environment,
    path: &std::path::Path,
    rows: &[Row],
    methods: &[Method],
) -> Result<()> {
    use plotters::prelude::*;
    let rounds = rows.iter().map(|r| r.round).max().unwrap_or(0);
    let summary = summarize(rows, methods, rounds);
    let max_x = rows
        .iter()
        .map(|r| r.cost.labels() as f64)
        .fold(1.0, f64::max);
    let root = SVGBackend::new(path, (720, 480)).into_drawing_area();
    let mut chart = super::experiment::exact_match_chart(
        &root,
        &format!("{}: exact match against expert cost", env.title()),
        max_x,
        "expert cost: labels (one per labelled decision)",
        "exact-match rate (line: mean over seeds; dots: seeds)",
    )?;
    for (i, m) in methods.iter().enumerate() {
        let color = super::experiment::PALETTE[i % super::experiment::PALETTE.len()];
        super::experiment::draw_mean_and_seeds(
            &mut chart,
            m.name(),
            color,
            summary
                .iter()
                .filter(|c| c.method == *m)
                .map(|c| (c.labels, c.mean))
                .collect(),
            rows.iter()
                .filter(|r| r.method == *m)
                .map(|r| (r.cost.labels() as f64, r.exact_match))
                .collect(),
        )?;
    }
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE)
        .position(SeriesLabelPosition::LowerRight)
        .draw()?;
    root.present()?;
    Ok(())
}
