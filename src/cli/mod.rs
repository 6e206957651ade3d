//! The `hilt` command line: one binary for the service, its client and the learning tools.

mod client;
mod driver;
mod experiment;
mod experiment_maze;
mod gen;
mod hgq;
mod interactive;
mod remote;
mod serve;
mod token;
mod worker;

use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(
    name = "hilt",
    version,
    about = "Hierarchical imitation learning: train and serve policies from demonstrations"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Generate demonstrations from a built-in teacher, as NDJSON (one trace a line).
    Gen(gen::GenArgs),
    /// Benchmarks of learning: exact match on a built-in environment's held-out traces.
    #[command(subcommand)]
    Experiment(Experiment),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(Bench),
    /// Run the HTTP service: datasets, training jobs, policies and rollouts on SQLite.
    Serve(crate::config::ServeArgs),
    /// Train only: claim jobs from the queue of a data directory a `hilt serve` fills
    /// (several worker processes can share it; run the server with `--workers 0` to keep
    /// training off it).
    Worker(crate::config::WorkerArgs),
    /// Make, list and revoke API tokens.
    Token(token::TokenArgs),
    /// Upload NDJSON traces to a dataset (or --create one first).
    Upload(client::UploadArgs),
    /// Queue a training job (--watch to follow it).
    Train(client::TrainArgs),
    /// Follow or list training jobs.
    #[command(subcommand)]
    Jobs(client::JobsCommand),
    /// List trained policies.
    Policies(client::PoliciesArgs),
    /// Roll a policy out over the session API on a local environment and score it against
    /// the teacher.
    Rollout(client::RolloutArgs),
    /// Flat DAgger rounds against the server, the teacher a program speaking JSON lines.
    Dagger(remote::RemoteArgs),
    /// Hierarchically guided DAgger rounds against the server, the teacher a program
    /// speaking JSON lines.
    HgDagger(remote::RemoteArgs),
    /// Hierarchical behaviour cloning rounds against the server: more demonstrations from
    /// the teacher program each round.
    HBc(remote::RemoteArgs),
    /// A built-in environment's teacher answering the teacher protocol on stdin/stdout.
    Teacher(remote::builtin::TeacherArgs),
}

#[derive(Subcommand, Debug)]
pub enum Experiment {
    /// Reproduce the HVIL paper's Figure 1: exact match against the number of demos.
    Bubblesort(experiment::ExperimentArgs),
    /// Interactive imitation: exact match against expert cost for h-BC, DAgger and hg-DAgger.
    Interactive(interactive::InteractiveArgs),
    /// Le et al.'s maze: success on held-out maps against expert cost, flat and hierarchical.
    Maze(Box<experiment_maze::MazeArgs>),
}

#[derive(Subcommand, Debug)]
pub enum Bench {
    /// Training throughput of each algorithm on a built-in environment at batch 4.
    Train(crate::bench::train::BenchTrainArgs),
    /// Rollout step latency and throughput at 1, 16 and 64 sessions, beside a bare route,
    /// and the upload rate of 1,000 traces, on a server on loopback.
    Serve(crate::bench::serve::BenchServeArgs),
    /// Queue throughput in jobs per minute with 1, 2 and 4 `hilt worker` processes sharing
    /// one store (SQLite, or PostgreSQL with --database-url), beside a serving-only server.
    Workers(crate::bench::workers::BenchWorkersArgs),
}

/// Runs the parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Gen(args) => gen::run(args),
        Command::Experiment(Experiment::Bubblesort(args)) => experiment::run(args),
        Command::Experiment(Experiment::Interactive(args)) => interactive::run(args),
        Command::Experiment(Experiment::Maze(args)) => experiment_maze::run(*args),
        Command::Bench(Bench::Train(args)) => crate::bench::train::run(args),
        Command::Bench(Bench::Serve(args)) => crate::bench::serve::run(args),
        Command::Bench(Bench::Workers(args)) => crate::bench::workers::run(args),
        Command::Serve(args) => serve::run(args),
        Command::Worker(args) => worker::run(args),
        Command::Token(args) => token::run(args),
        Command::Upload(args) => client::exit_on_error(client::commands::upload(args)),
        Command::Train(args) => client::exit_on_error(client::commands::train(args)),
        Command::Jobs(command) => client::exit_on_error(client::commands::jobs(command)),
        Command::Policies(args) => client::exit_on_error(client::commands::policies(args)),
        Command::Rollout(args) => client::exit_on_error(client::rollout::run(args)),
        Command::Dagger(args) => client::exit_on_error(remote::run(driver::Method::Dagger, args)),
        Command::HgDagger(args) => {
            client::exit_on_error(remote::run(driver::Method::HgDagger, args))
        }
        Command::HBc(args) => client::exit_on_error(remote::run(driver::Method::HBc, args)),
        Command::Teacher(args) => remote::builtin::run(args),
    }
}
