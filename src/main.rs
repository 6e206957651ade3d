use clap::Parser;

fn main() -> anyhow::Result<()> {
    // candle sizes its CPU thread pool from this variable and, when it is unset, re-reads
    // /proc/cpuinfo on every matmul. Training threads are managed by hilt itself.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: no other thread has started yet.
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    hilt::cli::run(hilt::cli::Cli::parse())
}
