//! `hilt gen ENV`: annotated teacher demonstrations of a built-in environment, as NDJSON.

use std::io::Write;

use anyhow::Context;
use clap::Args;

use crate::envs::{env_arg, Environment};

#[derive(Args, Debug)]
pub struct GenArgs {
    /// The environment whose teacher demonstrates.
    #[arg(value_parser = env_arg())]
    pub env: &'static dyn Environment,
    /// Number of traces.
    #[arg(long, default_value_t = 100)]
    pub traces: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Another hierarchy of the environment's task, its annotations in that hierarchy (the
    /// maze: `go`, the root calling `go(direction)` and `stay`).
    #[arg(long)]
    pub hierarchy: Option<String>,
    /// Leave out the teacher's call-stack annotation (plain observation/action demos).
    #[arg(long)]
    pub no_annotation: bool,
    /// DART: with this probability per step the environment executes a random action instead
    /// of the teacher's; the trace records the teacher's intended action (see the README).
    #[arg(long, default_value_t = 0.0, value_parser = parse_probability)]
    pub dart_noise: f64,
    /// Write here instead of standard output.
    #[arg(long, short)]
    pub output: Option<std::path::PathBuf>,
}

pub fn run(mut args: GenArgs) -> anyhow::Result<()> {
    if let Some(name) = &args.hierarchy {
        args.env = args
            .env
            .variant(name)
            .with_context(|| format!("{} has no hierarchy named {name:?}", args.env.name()))?;
    }
    let schema = args.env.schema();
    let out: Box<dyn Write> = match &args.output {
        Some(path) => Box::new(
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
        ),
        None => Box::new(std::io::stdout().lock()),
    };
    let mut out = std::io::BufWriter::new(out);
    match write_traces(&args, &schema, &mut out) {
        // The reader went away (`hilt gen bubblesort | head`): what it wanted, it has.
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => r.context("writing the traces"),
    }
}

/// One trace a line, then a flush.
fn write_traces(
    args: &GenArgs,
    schema: &crate::domain::Schema,
    out: &mut impl Write,
) -> std::io::Result<()> {
    for trace in args.env.generate(args.traces, args.seed, args.dart_noise) {
        let trace = if args.no_annotation {
            trace.without_annotation()
        } else {
            trace
        };
        serde_json::to_writer(&mut *out, &trace.to_spec(schema))?;
        out.write_all(b"\n")?;
    }
    out.flush()
}

fn parse_probability(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(p) if (0.0..=1.0).contains(&p) => Ok(p),
        _ => Err(format!("{s:?} is not a probability in [0, 1]")),
    }
}
