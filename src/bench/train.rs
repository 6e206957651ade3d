//! `hilt bench train`: training throughput on a built-in environment (`--env`) at batch 4;
//! and, when the environment's observations are images (`--env maze`), the convolutional
//! policy network's training throughput in samples per second on one thread, on the teacher's
//! observations (`benches/conv_torch.py` is the same network in PyTorch,
//! `benches/conv_vs_torch.sh` runs the two back to back and prints the ratio).

use anyhow::{Context, Result};
use clap::Args;

use rand::{Rng, SeedableRng};

use crate::domain::{ObservationShape, Trace};
use crate::envs::env_arg;
use crate::envs::Environment;
use crate::learn::conv::{ConvConfig, ConvEncoder};
use crate::learn::lstm::Dense;
use crate::learn::{self, Algorithm, NoObserver, TrainConfig, TrainRequest, TrainResult};

#[derive(Args, Debug)]
pub struct BenchTrainArgs {
    /// The environment whose teacher's demonstrations are trained on.
    #[arg(long, default_value = "bubblesort", value_parser = env_arg())]
    pub env: &'static dyn Environment,
    #[arg(long, value_delimiter = ',', default_value = "hvil,bc-lstm")]
    pub algorithms: Vec<Algorithm>,
    /// Training traces per measurement (default 4,000; 100 where observations are images,
    /// whose traces cost far more).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Demonstrations to draw batches from.
    #[arg(long, default_value_t = 40)]
    pub demos: usize,
    /// Thread counts to measure (data-parallel over the batch), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub threads: Vec<usize>,
    /// Only the convolutional policy network's throughput (an environment with image
    /// observations), not the algorithms'.
    #[arg(long)]
    pub conv_only: bool,
    /// Batch size of the convolutional network's measurement.
    #[arg(long, default_value_t = 32)]
    pub conv_batch: usize,
    /// Training samples per convolutional measurement.
    #[arg(long, default_value_t = 6_400)]
    pub conv_samples: usize,
    /// A model setting as JSON (e.g. `{"posterior_samples": 4}`), measured beside the
    /// algorithm's default model in the same run, with the ratio of the two; repeatable.
    #[arg(long, value_parser = parse_json)]
    pub model: Vec<serde_json::Value>,
    /// Training settings as JSON over the defaults of every run (e.g. `{"batch_size": 8}`);
    /// `--steps`, the thread count and the seed still apply.
    #[arg(long, value_parser = parse_json)]
    pub config: Option<serde_json::Value>,
    /// Measurements of every (algorithm, model) pair, interleaved (A B A B …), so that a load
    /// that changes during the run falls on each alike.
    #[arg(long, default_value_t = 1)]
    pub rounds: usize,
    /// Train on the teacher's annotated demonstrations (h-BC), not on their actions alone.
    #[arg(long)]
    pub annotated: bool,
}

fn parse_json(s: &str) -> Result<serde_json::Value, String> {
    serde_json::from_str(s).map_err(|e| e.to_string())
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
    let demos: Vec<_> = if args.annotated {
        demos
    } else {
        demos.into_iter().map(|t| t.without_annotation()).collect()
    };
    let image = schema.observation_shape();
    anyhow::ensure!(
        image.is_some() || !args.conv_only,
        "--conv-only: {} has no image observations",
        env.name()
    );
    if let (Some(shape), true) = (image, args.conv_only) {
        return conv_policy_network(shape, schema.num_actions(), &demos, &args);
    }
    let traces = args
        .steps
        .unwrap_or(if image.is_some() { 100 } else { 4_000 });
    println!(
        "{}, {} {}demos ({:.0} steps and {:.0} call-stack decisions per trace), batch 4, {} traces per run",
        env.title(),
        args.demos,
        if args.annotated { "annotated " } else { "" },
        steps as f64 / args.demos as f64,
        decisions as f64 / args.demos as f64,
        traces
    );
    // On images, HVIL twice: its procedures sharing one generator encoder (the default), and
    // one encoder per procedure.
    let mut runs: Vec<(Algorithm, Option<serde_json::Value>, String)> = Vec::new();
    for &algorithm in &args.algorithms {
        match (algorithm == Algorithm::Hvil, image) {
            (true, Some(_)) => {
                runs.push((
                    algorithm,
                    None,
                    " (conv encoders, shared by the procedures)".to_string(),
                ));
                runs.push((
                    algorithm,
                    Some(serde_json::json!({"shared_encoder": false})),
                    " (conv encoders, one per procedure)".to_string(),
                ));
            }
            (_, Some(_)) => runs.push((algorithm, None, " (conv encoders)".to_string())),
            (_, None) => runs.push((algorithm, None, String::new())),
        }
        for m in &args.model {
            runs.push((algorithm, Some(m.clone()), format!(" (model {m})")));
        }
    }
    let base: TrainConfig = match &args.config {
        Some(v) => serde_json::from_value(v.clone()).context("--config")?,
        None => TrainConfig::default(),
    };
    for &threads in &args.threads {
        // The first run of each algorithm at this thread count (its default model), per round:
        // (traces/s, traces per CPU-second), for the ratios.
        let mut reference: std::collections::HashMap<(Algorithm, usize), (f64, f64)> =
            Default::default();
        for round in 0..args.rounds.max(1) {
            for (algorithm, model, label) in &runs {
                let algorithm = *algorithm;
                let config = TrainConfig {
                    steps: traces,
                    threads,
                    seed: 1,
                    model: model.clone(),
                    ..base.clone()
                };
                let cpu_start = cpu_seconds();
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
                let cpu = cpu_seconds() - cpu_start;
                let TrainResult::Finished { metrics, .. } = r else {
                    anyhow::bail!("cancelled")
                };
                let per_cpu = metrics.steps as f64 / cpu.max(1e-9);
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
                let rate = metrics.traces_per_second;
                let ratio = match reference.get(&(algorithm, round)) {
                    Some(&(r, c)) => format!(
                        "; ×{:.2} the first's traces/s, ×{:.2} per CPU-second",
                        rate / r,
                        per_cpu / c
                    ),
                    None => {
                        reference.insert((algorithm, round), (rate, per_cpu));
                        String::new()
                    }
                };
                println!(
                "{}{}{label}: {:.1} traces/s, {:.1} per CPU-second ({} thread{}, {:.2} µs per {unit}{ratio})",
                if args.rounds > 1 { format!("[round {}] ", round + 1) } else { String::new() },
                algorithm.name(),
                rate,
                per_cpu,
                threads,
                if threads == 1 { "" } else { "s" },
                1e6 / (rate * per_trace)
            );
            }
        }
    }
    if let Some(shape) = image {
        conv_policy_network(shape, schema.num_actions(), &demos, &args)?;
    }
    Ok(())
}

/// The policy network on the demonstrations' observations, labelled with their actions
/// (termination steps left out).
fn conv_policy_network(
    shape: ObservationShape,
    num_actions: usize,
    demos: &[Trace],
    args: &BenchTrainArgs,
) -> Result<()> {
    let (mut images, mut labels) = (Vec::new(), Vec::new());
    for t in demos {
        for i in 0..t.len() {
            if let Some(a) = t.action(i) {
                images.extend_from_slice(t.observation(i));
                labels.push(a as u32);
            }
        }
    }
    conv_throughput(shape, num_actions, &images, &labels, args)
}

/// Trains the policy network (the convolutional encoder, then a dense softmax over the
/// actions, Adam 5e-4, the authors' setup) on batches of `images` and prints samples per
/// second, one thread.
fn conv_throughput(
    shape: ObservationShape,
    num_actions: usize,
    images: &[f32],
    labels: &[u32],
    args: &BenchTrainArgs,
) -> Result<()> {
    use candle_core::{Device, Module, Tensor, D};
    let len: usize = shape.iter().product();
    let n = labels.len();
    anyhow::ensure!(n > 0, "no observations to train on");
    let cfg = ConvConfig::default();
    let (params, vb) = learn::params::Params::seeded(1);
    let encoder = ConvEncoder::new(&cfg, shape, vb.pp("encoder"))?;
    let head = Dense::new(encoder.out_dim(), num_actions, vb.pp("head"))?;
    let mut adam = learn::params::Adam::new(&params, 5e-4, 0.0);
    let batch = args.conv_batch.max(1);
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let mut step = |adam: &mut learn::params::Adam| -> Result<f32> {
        let idx: Vec<usize> = (0..batch).map(|_| rng.random_range(0..n)).collect();
        let x: Vec<f32> = idx
            .iter()
            .flat_map(|&i| images[i * len..(i + 1) * len].iter().copied())
            .collect();
        let y: Vec<u32> = idx.iter().map(|&i| labels[i]).collect();
        let x = Tensor::from_vec(x, (batch, len), &Device::Cpu)?;
        let logits = head.forward(&encoder.forward(&x)?)?;
        let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
        let y = Tensor::from_vec(y, (batch, 1), &Device::Cpu)?;
        let loss = (logp.gather(&y, 1)?.sum_all()?.neg()? / batch as f64)?;
        let grads = loss.backward()?;
        adam.step_with(&adam.collect(&grads)?)?;
        Ok(loss.to_scalar::<f32>()?)
    };
    for _ in 0..3 {
        step(&mut adam)?;
    }
    let steps = args.conv_samples.div_ceil(batch);
    let (start, cpu_start) = (std::time::Instant::now(), cpu_seconds());
    let mut last = 0.0;
    for _ in 0..steps {
        last = step(&mut adam)?;
    }
    let secs = start.elapsed().as_secs_f64();
    let cpu = cpu_seconds() - cpu_start;
    println!(
        "conv policy network {shape:?} → {num_actions} ({} parameters): {:.0} samples/s, \
         {:.0} per CPU-second (batch {batch}, {} threads, {} samples; loss {last:.3})",
        params.count(),
        (steps * batch) as f64 / secs,
        (steps * batch) as f64 / cpu,
        candle_core::utils::get_num_threads(),
        steps * batch,
    );
    Ok(())
}

/// CPU time of this process so far: on a shared machine, a rate per CPU-second moves less with
/// the load than one per second (`benches/conv_torch.py` prints both too).
fn cpu_seconds() -> f64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `t` is a valid timespec for the call to fill.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut t) };
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}
