//! `hilt bench train`: training throughput on a built-in environment (`--env`) at batch 4.

use anyhow::Result;
use clap::Args;

use crate::envs::env_arg;
use crate::envs::Environment;
use crate::learn::{self, Algorithm, NoObserver, TrainConfig, TrainRequest, TrainResult};

#[derive(Args, Debug)]
pub struct BenchTrainArgs {
    /// The environment whose teacher's demonstrations are trained on.
    #[arg(long, default_value = "bubblesort", value_parser = env_arg())]
    pub env: &'static dyn Environment,
    #[arg(long, value_delimiter = ',', default_value = "hvil,bc-lstm")]
    pub algorithms: Vec<Algorithm>,
    /// Training traces per measurement.
    #[arg(long, default_value_t = 4_000)]
    pub steps: usize,
    /// Demonstrations to draw batches from.
    #[arg(long, default_value_t = 40)]
    pub demos: usize,
    /// Thread counts to measure (data-parallel over the batch), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub threads: Vec<usize>,
}

pub fn run(args: BenchTrainArgs) -> Result<()> {
    let env = args.env;
    let schema = env.schema();
    let hierarchy = env.hierarchy();
    let demos = env.generate(args.demos, 77, 0.0);
    // Decisions per trace (the teacher's), and steps per trace, to express µs per decision.
    let decisions: usize = demos
        .iter()
        .map(|t| {
            t.annotation()
                .map_or(0, |a| a.steps.iter().map(Vec::len).sum())
        })
        .sum();
    let steps: usize = demos.iter().map(|t| t.len()).sum();
    let demos: Vec<_> = demos.into_iter().map(|t| t.without_annotation()).collect();
    println!(
        "{}, {} demos ({:.0} steps and {:.0} call-stack decisions per trace), batch 4, {} traces per run",
        env.title(),
        args.demos,
        steps as f64 / args.demos as f64,
        decisions as f64 / args.demos as f64,
        args.steps
    );
    for &threads in &args.threads {
        for &algorithm in &args.algorithms {
            let config = TrainConfig {
                steps: args.steps,
                threads,
                seed: 1,
                ..TrainConfig::default()
            };
            let r = learn::train(
                TrainRequest {
                    algorithm,
                    schema: &schema,
                    hierarchy: Some(&hierarchy),
                    traces: &demos,
                    config: &config,
                    resume: None,
                    labelled: &[],
                    warm_start: None,
                },
                &mut NoObserver,
            )?;
            let TrainResult::Finished { metrics, .. } = r else {
                anyhow::bail!("cancelled")
            };
            let per_trace = if algorithm == Algorithm::Hvil {
                decisions
            } else {
                steps
            } as f64
                / args.demos as f64;
            let unit = if algorithm == Algorithm::Hvil {
                "decision"
            } else {
                "step"
            };
            println!(
                "{}: {:.1} traces/s ({} thread{}, {:.2} µs per {unit})",
                algorithm.name(),
                metrics.traces_per_second,
                threads,
                if threads == 1 { "" } else { "s" },
                1e6 / (metrics.traces_per_second * per_trace)
            );
        }
    }
    Ok(())
}
