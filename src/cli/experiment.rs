//! `hilt experiment bubblesort`: the HVIL paper's Figure 1 — exact match on held-out traces
//! against the number of demonstrations, for several algorithms and seeds.

use std::io::Write;
use std::path::PathBuf;
use std::sync::Mutex;

use anyhow::{Context, Result};
use clap::Args;

use crate::envs::{self, Environment};
use crate::learn::{
    self, Algorithm, NoObserver, StopReason, TrainConfig, TrainRequest, TrainResult,
};

#[derive(Args, Debug)]
pub struct ExperimentArgs {
    /// Numbers of training demonstrations, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "10,20,40,80")]
    pub demos: Vec<usize>,
    /// Seeds per (algorithm, demos) cell.
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// Train only these of the seeds (comma-separated, each below `--seeds`), e.g. to add a
    /// few pools to a grid; the others are left as they are in the CSV.
    #[arg(long, value_delimiter = ',')]
    pub only_seeds: Option<Vec<u64>>,
    #[arg(long, value_delimiter = ',', default_value = "hvil,bc-lstm")]
    pub algorithms: Vec<Algorithm>,
    /// Training traces per run (the paper: 50K).
    #[arg(long, default_value_t = 50_000)]
    pub steps: usize,
    /// Held-out test traces (the paper: 100).
    #[arg(long, default_value_t = 100)]
    pub test: usize,
    /// Fraction of the demos held out for validation and early stopping (0: the paper's protocol).
    #[arg(long, default_value_t = 0.0)]
    pub validation: f64,
    /// Runs trained at once (one core each).
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Train on the teacher's annotated demos (hierarchical behaviour cloning) instead of plain ones.
    #[arg(long)]
    pub annotated: bool,
    /// DART: the training demos are generated with this probability per step of a random
    /// executed action (the trace keeps the teacher's intended one; see the README).
    #[arg(long, default_value_t = 0.0)]
    pub dart_noise: f64,
    /// Models trained per run from different seeds; the one with the lowest training objective
    /// (or best validation) is kept. Steps count per restart.
    #[arg(long, default_value_t = 1)]
    pub restarts: usize,
    /// Model settings as JSON, passed to every run (e.g. `{"score_baseline": true}`).
    #[arg(long, value_parser = parse_json)]
    pub model: Option<serde_json::Value>,
    /// Training settings as JSON, over the defaults of every run (e.g. `{"lr_schedule": "cosine"}`);
    /// `--steps`, the seed, `--validation` and `--restarts` still apply.
    #[arg(long, value_parser = parse_json)]
    pub config: Option<serde_json::Value>,
    /// Then, for HVIL on unannotated demos: annotate the training demos with the trained
    /// posterior's most likely call stacks and train a fresh model on them (hierarchical
    /// behaviour cloning on the imputed stacks) for this many traces; the run's figures are
    /// that model's (0: off).
    #[arg(long, default_value_t = 0)]
    pub refit_imputed: usize,
    /// After each run, list where the policy first departs from the failed test traces.
    #[arg(long)]
    pub explain: bool,
    /// Keep the runs already in the CSV in OUT (named after the environment) and train only the
    /// missing ones (the CSV is rewritten after every run, so an interrupted grid resumes where
    /// it stopped).
    #[arg(long)]
    pub resume: bool,
    /// Train nothing: print the table and draw the plot from the runs already in the CSV.
    #[arg(long)]
    pub report_only: bool,
    /// Where the CSV and the plot go.
    #[arg(long, default_value = "results")]
    pub out: PathBuf,
}

/// The commonest first departures from the test traces: (stack, teacher's action, policy's).
fn explain(
    schema: &crate::domain::Schema,
    policy: &learn::Policy,
    test: &[crate::domain::Trace],
) -> Result<String> {
    let name = |a: Option<usize>| {
        a.map_or("terminate".to_string(), |a| {
            schema.action_name(a).to_string()
        })
    };
    let mut counts: std::collections::BTreeMap<String, usize> = Default::default();
    for t in test {
        if let Some(d) = learn::score_trace(policy, t)?.divergence {
            let key = format!(
                "  [{}] teacher {} / policy {}{}",
                d.stack.join(" > "),
                name(d.expected),
                name(d.got),
                d.error.map_or(String::new(), |e| format!(" ({e})"))
            );
            *counts.entry(key).or_default() += 1;
        }
    }
    let mut rows: Vec<_> = counts.into_iter().collect();
    rows.sort_by_key(|r| std::cmp::Reverse(r.1));
    Ok(rows
        .iter()
        .take(6)
        .map(|(k, n)| format!("{n:>4}× {k}"))
        .collect::<Vec<_>>()
        .join("\n"))
}

/// A command-line argument read as JSON (`--model`, `--config`, …).
/// `--config JSON` of an experiment: training settings over the defaults.
pub(super) fn base_config(config: Option<&serde_json::Value>) -> Result<TrainConfig> {
    match config {
        Some(v) => serde_json::from_value(v.clone()).context("--config"),
        None => Ok(TrainConfig::default()),
    }
}

pub(super) fn parse_json(s: &str) -> Result<serde_json::Value, String> {
    serde_json::from_str(s).map_err(|e| e.to_string())
}

#[derive(Debug, Clone)]
struct Run {
    algorithm: Algorithm,
    demos: usize,
    seed: u64,
    exact_match: f64,
    per_step_accuracy: f64,
    structure_recovery: Option<f64>,
    stop: StopReason,
    steps: usize,
    seconds: f64,
}

/// `--only-seeds`: each of them below `--seeds`.
pub fn check_only_seeds(only: Option<&[u64]>, seeds: u64) -> Result<()> {
    if let Some(bad) = only.into_iter().flatten().find(|&&s| s >= seeds) {
        anyhow::bail!(
            "--only-seeds {bad}: the seeds are 0 to {} (--seeds {seeds})",
            seeds.saturating_sub(1)
        );
    }
    Ok(())
}

/// `hilt experiment bubblesort`: the experiment on the environment the command names.
pub fn run(args: ExperimentArgs) -> Result<()> {
    let env = envs::get("bubblesort").context("no environment \"bubblesort\" in the registry")?;
    run_on(env, args)
}

fn run_on(env: &dyn Environment, args: ExperimentArgs) -> Result<()> {
    check_only_seeds(args.only_seeds.as_deref(), args.seeds)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let schema = env.schema();
    let hierarchy = env.hierarchy();
    // One fixed test set; per seed one pool of demos, so that 20 demos contain the 10.
    let test = env.generate(args.test, 1_000_003, 0.0);
    let max_demos = args.demos.iter().copied().max().unwrap_or(0);
    let annotated: Vec<_> = (0..args.seeds)
        .map(|s| env.generate(max_demos, 10_000 + s, args.dart_noise))
        .collect();
    let pools: Vec<Vec<_>> = annotated
        .iter()
        .map(|pool| {
            if args.annotated {
                pool.clone()
            } else {
                pool.iter().map(|t| t.without_annotation()).collect()
            }
        })
        .collect();
    let csv = args.out.join(format!("{}.csv", env.name()));
    let svg = args.out.join(format!("{}.svg", env.name()));
    let earlier = if (args.resume || args.report_only) && csv.exists() {
        read_csv(&csv)?
    } else {
        Vec::new()
    };
    let mut cells = Vec::new();
    for &algorithm in &args.algorithms {
        for &demos in &args.demos {
            for seed in 0..args.seeds {
                let done = earlier
                    .iter()
                    .any(|r| r.algorithm == algorithm && r.demos == demos && r.seed == seed);
                let wanted = args.only_seeds.as_ref().is_none_or(|o| o.contains(&seed));
                if !done && wanted && !args.report_only {
                    cells.push((algorithm, demos, seed));
                }
            }
        }
    }
    if !earlier.is_empty() {
        println!("{} runs read from {}", earlier.len(), csv.display());
    }
    let total = cells.len();
    if total == 0 {
        println!("every run is already in {}", csv.display());
    }
    if total > 0 {
        println!(
            "{total} runs: {} × demos {:?} × {} seeds, {} traces each, {} at once",
            args.algorithms
                .iter()
                .map(|a| a.name())
                .collect::<Vec<_>>()
                .join(","),
            args.demos,
            args.seeds,
            args.steps,
            args.jobs
        );
    }
    let base = base_config(args.config.as_ref())?;
    let queue = Mutex::new(cells.into_iter());
    // Runs kept from the CSV, so the counter shows this invocation's progress.
    let resumed = earlier.len();
    let results = Mutex::new(earlier);
    std::thread::scope(|s| {
        for _ in 0..args.jobs.max(1) {
            s.spawn(|| loop {
                let Some((algorithm, demos, seed)) = queue.lock().expect("queue").next() else {
                    break;
                };
                let config = TrainConfig {
                    steps: args.steps,
                    seed,
                    validation_split: args.validation,
                    patience: if args.validation > 0.0 { 5 } else { 0 },
                    model: args.model.clone(),
                    restarts: args.restarts,
                    ..base.clone()
                };
                let traces = &pools[seed as usize][..demos];
                // One training run to its end: the loaded policy and its metrics.
                let fit = |traces: &[crate::domain::Trace], config: &TrainConfig| {
                    let req = TrainRequest {
                        algorithm,
                        schema: &schema,
                        hierarchy: Some(&hierarchy),
                        traces,
                        config,
                        resume: None,
                        labelled: &[],
                        warm_start: None,
                    };
                    match learn::train(req, &mut NoObserver)? {
                        TrainResult::Finished { policy, metrics } => {
                            Ok((learn::Policy::load(&policy)?, metrics))
                        }
                        TrainResult::Cancelled { .. } => anyhow::bail!("cancelled"),
                    }
                };
                let outcome = fit(traces, &config).and_then(|(p, metrics)| {
                    let (p, metrics) = if args.refit_imputed > 0 {
                        let first = learn::evaluate(&p, &test)?;
                        let imputed = traces
                            .iter()
                            .map(|t| {
                                let a = p.impute(t)?.context("the policy has no posterior")?;
                                Ok(t.with_annotation(a))
                            })
                            .collect::<Result<Vec<_>>>()?;
                        let truth = &annotated[seed as usize][..demos];
                        let same = imputed
                            .iter()
                            .zip(truth)
                            .filter(|(a, b)| a.annotation() == b.annotation())
                            .count();
                        // Where the first imputed annotation that is not the teacher's departs.
                        let departs = imputed.iter().zip(truth).find_map(|(a, b)| {
                            let (a, b) = (a.annotation()?, b.annotation()?);
                            let t = (0..a.steps.len()).find(|&t| a.steps.get(t) != b.steps.get(t))?;
                            Some(format!(
                                "; the first departs at step {t} of {}: imputed {:?}, teacher {:?}",
                                a.steps.len(),
                                a.steps[t],
                                b.steps.get(t)
                            ))
                        });
                        println!(
                            "  {} demos={demos} seed={seed}: before the refit exact match {:.2}; imputed stacks equal the teacher's on {same} of {demos} demos{}",
                            algorithm.name(),
                            first.exact_match,
                            departs.unwrap_or_default()
                        );
                        let refit = TrainConfig {
                            steps: args.refit_imputed,
                            ..config.clone()
                        };
                        let (p, m) = fit(&imputed, &refit)?;
                        let metrics = learn::TrainMetrics {
                            steps: metrics.steps + m.steps,
                            seconds: metrics.seconds + m.seconds,
                            ..m
                        };
                        (p, metrics)
                    } else {
                        (p, metrics)
                    };
                    let why = if args.explain { explain(&schema, &p, &test)? } else { String::new() };
                    Ok((learn::evaluate(&p, &test)?, metrics, why))
                });
                match outcome {
                    Ok((eval, metrics, why)) => {
                        let run = Run {
                            algorithm,
                            demos,
                            seed,
                            exact_match: eval.exact_match,
                            per_step_accuracy: eval.per_step_accuracy,
                            structure_recovery: eval.structure_recovery,
                            stop: metrics.stop_reason,
                            steps: metrics.steps,
                            seconds: metrics.seconds,
                        };
                        let mut r = results.lock().expect("results");
                        r.push(run.clone());
                        if let Err(e) = write_csv(&csv, &r) {
                            eprintln!("writing {}: {e:#}", csv.display());
                        }
                        println!(
                            "[{}/{total}] {} demos={} seed={}: exact match {:.2}, per-step {:.3}{}, {} traces in {:.0}s{}",
                            r.len() - resumed,
                            algorithm.name(),
                            demos,
                            seed,
                            run.exact_match,
                            run.per_step_accuracy,
                            run.structure_recovery.map_or(String::new(), |s| format!(", structure {s:.2}")),
                            run.steps,
                            run.seconds,
                            if run.stop == StopReason::Completed { String::new() } else { format!(" (stopped early: {:?})", run.stop) }
                        );
                        if let Some(sel) = &metrics.selection {
                            for s in &sel.runs {
                                println!(
                                    "  restart {}{}: held-out log-likelihood {:.2} per demo, exact match {:.2}",
                                    s.restart,
                                    if s.candidate > 0 { format!(" of candidate {}", s.candidate) } else { String::new() },
                                    s.log_likelihood,
                                    s.exact_match
                                );
                            }
                            println!("  chosen: run {}{}", sel.chosen, if sel.refit { ", refitted on every demo" } else { "" });
                        }
                        if !why.is_empty() {
                            println!("{why}");
                        }
                    }
                    Err(e) => eprintln!("{} demos={demos} seed={seed} failed: {e:#}", algorithm.name()),
                }
            });
        }
    });
    let mut runs = results.into_inner().expect("results");
    runs.sort_by_key(|r| (r.algorithm.name(), r.demos, r.seed));
    if !args.report_only {
        write_csv(&csv, &runs)?;
    }
    let summary = summarize(&runs, &args.algorithms, &args.demos);
    println!(
        "\nexact match on {} held-out traces (mean [min, max] over seeds)",
        args.test
    );
    print!("{:>6}", "demos");
    for a in &args.algorithms {
        print!("  {:>24}", a.name());
    }
    println!();
    for &d in &args.demos {
        print!("{d:>6}");
        for a in &args.algorithms {
            match summary.iter().find(|s| s.0 == *a && s.1 == d) {
                Some((_, _, mean, min, max, early, n)) => {
                    let cell = format!(
                        "{mean:.3} [{min:.2}, {max:.2}]{}{}",
                        if *early > 0 {
                            format!(" {early}↓")
                        } else {
                            String::new()
                        },
                        if *n as u64 != args.seeds {
                            format!(" n={n}")
                        } else {
                            String::new()
                        }
                    );
                    print!("  {cell:>24}")
                }
                None => print!("  {:>24}", "-"),
            }
        }
        println!();
    }
    if summary.iter().any(|s| s.5 > 0) {
        println!("(N↓: N runs of the cell stopped early on validation)");
    }
    if summary.iter().any(|s| s.6 as u64 != args.seeds) {
        println!("(n=N: the cell has N runs, not {})", args.seeds);
    }
    plot(env, &svg, &summary, &args.algorithms)?;
    if args.report_only {
        println!("\nwrote {}", svg.display());
    } else {
        println!("\nwrote {} and {}", csv.display(), svg.display());
    }
    Ok(())
}

/// (algorithm, demos, mean, min, max, runs stopped early, runs).
type Cell = (Algorithm, usize, f64, f64, f64, usize, usize);

fn summarize(runs: &[Run], algorithms: &[Algorithm], demos: &[usize]) -> Vec<Cell> {
    let mut out = Vec::new();
    for &a in algorithms {
        for &d in demos {
            let xs: Vec<&Run> = runs
                .iter()
                .filter(|r| r.algorithm == a && r.demos == d)
                .collect();
            if xs.is_empty() {
                continue;
            }
            let v: Vec<f64> = xs.iter().map(|r| r.exact_match).collect();
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            let min = v.iter().copied().fold(f64::INFINITY, f64::min);
            let max = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let early = xs
                .iter()
                .filter(|r| r.stop != StopReason::Completed)
                .count();
            out.push((a, d, mean, min, max, early, xs.len()));
        }
    }
    out
}

fn read_csv(path: &std::path::Path) -> Result<Vec<Run>> {
    let text = std::fs::read_to_string(path)?;
    let mut runs = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let bad = || anyhow::anyhow!("{}:{}: not a run row", path.display(), i + 1);
        if f.len() != 9 {
            return Err(bad());
        }
        let num = |k: usize| f[k].parse::<f64>().map_err(|_| bad());
        runs.push(Run {
            algorithm: f[0].parse().map_err(|_| bad())?,
            demos: f[1].parse().map_err(|_| bad())?,
            seed: f[2].parse().map_err(|_| bad())?,
            exact_match: num(3)?,
            per_step_accuracy: num(4)?,
            structure_recovery: if f[5].is_empty() { None } else { Some(num(5)?) },
            stop: match f[6] {
                "Completed" => StopReason::Completed,
                "PerfectValidation" => StopReason::PerfectValidation,
                "Plateau" => StopReason::Plateau,
                _ => return Err(bad()),
            },
            steps: f[7].parse().map_err(|_| bad())?,
            seconds: num(8)?,
        });
    }
    Ok(runs)
}

fn write_csv(path: &std::path::Path, runs: &[Run]) -> Result<()> {
    let mut runs = runs.to_vec();
    runs.sort_by_key(|r| (r.algorithm.name(), r.demos, r.seed));
    // Written aside and renamed, so that an interrupted grid never leaves half a file.
    let tmp = path.with_extension("csv.tmp");
    let mut f = std::io::BufWriter::new(std::fs::File::create(&tmp)?);
    writeln!(f, "algorithm,demos,seed,exact_match,per_step_accuracy,structure_recovery,stop_reason,steps,seconds")?;
    for r in runs {
        writeln!(
            f,
            "{},{},{},{:.4},{:.4},{},{:?},{},{:.1}",
            r.algorithm.name(),
            r.demos,
            r.seed,
            r.exact_match,
            r.per_step_accuracy,
            r.structure_recovery
                .map_or(String::new(), |s| format!("{s:.4}")),
            r.stop,
            r.steps,
            r.seconds
        )?;
    }
    f.flush()?;
    drop(f);
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// Line colours of the experiment plots, one per algorithm or method.
pub(crate) const PALETTE: [plotters::style::RGBColor; 6] = [
    plotters::style::RGBColor(31, 119, 180),
    plotters::style::RGBColor(214, 39, 40),
    plotters::style::RGBColor(44, 160, 44),
    plotters::style::RGBColor(148, 103, 189),
    plotters::style::RGBColor(255, 127, 14),
    plotters::style::RGBColor(23, 190, 207),
];

/// The axes every experiment plot shares: exact match (0–1) against `x` from 0 to `max_x`,
/// on a white 720×480 SVG.
pub(crate) fn exact_match_chart<'a, 'b>(
    root: &'a plotters::prelude::DrawingArea<
        plotters::prelude::SVGBackend<'b>,
        plotters::coord::Shift,
    >,
    caption: &str,
    max_x: f64,
    x_desc: &str,
    y_desc: &str,
) -> Result<
    plotters::prelude::ChartContext<
        'a,
        plotters::prelude::SVGBackend<'b>,
        plotters::prelude::Cartesian2d<
            plotters::coord::types::RangedCoordf64,
            plotters::coord::types::RangedCoordf64,
        >,
    >,
> {
    use plotters::prelude::*;
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(root)
        .caption(caption, ("sans-serif", 20))
        .margin(16)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0f64..max_x * 1.05, 0f64..1.02)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_desc(y_desc)
        .draw()?;
    Ok(chart)
}

/// One method of a plot against expert cost: its mean over seeds as a labelled line, each
/// seed's run as a faint dot (the interactive and maze experiments draw the same figure).
pub(crate) fn draw_mean_and_seeds(
    chart: &mut plotters::prelude::ChartContext<
        '_,
        plotters::prelude::SVGBackend<'_>,
        plotters::prelude::Cartesian2d<
            plotters::coord::types::RangedCoordf64,
            plotters::coord::types::RangedCoordf64,
        >,
    >,
    name: &str,
    color: plotters::style::RGBColor,
    means: Vec<(f64, f64)>,
    seeds: Vec<(f64, f64)>,
) -> Result<()> {
    use plotters::prelude::*;
    chart
        .draw_series(LineSeries::new(means, color.stroke_width(2)))?
        .label(name)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
    chart.draw_series(
        seeds
            .into_iter()
            .map(|p| Circle::new(p, 3, color.mix(0.5).filled())),
    )?;
    Ok(())
}

fn plot(
    env: &dyn Environment,
    path: &std::path::Path,
    summary: &[Cell],
    algorithms: &[Algorithm],
) -> Result<()> {
    use plotters::prelude::*;
    let max_d = summary.iter().map(|s| s.1).max().unwrap_or(10) as f64;
    let root = SVGBackend::new(path, (720, 480)).into_drawing_area();
    let mut chart = exact_match_chart(
        &root,
        &format!("{}: exact match on held-out traces", env.title()),
        max_d,
        "training demonstrations",
        "exact-match rate (mean over seeds; bars: min–max)",
    )?;
    for (i, a) in algorithms.iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        let pts: Vec<&Cell> = summary.iter().filter(|s| s.0 == *a).collect();
        chart
            .draw_series(LineSeries::new(
                pts.iter().map(|s| (s.1 as f64, s.2)),
                color.stroke_width(2),
            ))?
            .label(a.name())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        chart.draw_series(
            pts.iter()
                .map(|s| Circle::new((s.1 as f64, s.2), 4, color.filled())),
        )?;
        chart.draw_series(pts.iter().map(|s| {
            PathElement::new(
                vec![(s.1 as f64, s.3), (s.1 as f64, s.4)],
                color.stroke_width(1),
            )
        }))?;
    }
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE)
        .draw()?;
    root.present()?;
    Ok(())
}
