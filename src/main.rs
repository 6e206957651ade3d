use clap::Parser;

fn main() -> anyhow::Result<()> {
    hilt::cli::run(hilt::cli::Cli::parse())
}
