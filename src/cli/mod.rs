//! The `hilt` command line: one binary for the service, its client and the learning tools.

mod gen;

use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "hilt", version, about = "Hierarchical imitation learning: train and serve policies from demonstrations")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Generate demonstrations from a built-in teacher, as NDJSON (one trace a line).
    Gen(gen::GenArgs),
}

/// Runs the parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Gen(args) => gen::run(args),
    }
}
