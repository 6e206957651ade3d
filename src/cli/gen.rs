use std::io::Write;

use anyhow::Context;
use clap::{Args, ValueEnum};

use crate::envs::bubblesort;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Env {
    Bubblesort,
}

#[derive(Args, Debug)]
pub struct GenArgs {
    /// The environment whose teacher demonstrates.
    pub env: Env,
    /// Number of traces.
    #[arg(long, default_value_t = 100)]
    pub traces: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Leave out the teacher's call-stack annotation (plain observation/action demos).
    #[arg(long)]
    pub no_annotation: bool,
    /// Write here instead of standard output.
    #[arg(long, short)]
    pub output: Option<std::path::PathBuf>,
}

pub fn run(args: GenArgs) -> anyhow::Result<()> {
    let Env::Bubblesort = args.env;
    let schema = bubblesort::schema();
    let out: Box<dyn Write> = match &args.output {
        Some(path) => Box::new(
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
        ),
        None => Box::new(std::io::stdout().lock()),
    };
    let mut out = std::io::BufWriter::new(out);
    for trace in bubblesort::generate(args.traces, args.seed) {
        let trace = if args.no_annotation {
            trace.without_annotation()
        } else {
            trace
        };
        serde_json::to_writer(&mut out, &trace.to_spec(&schema))?;
        out.write_all(b"\n")?;
    }
    out.flush()?;
    Ok(())
}
