//! `hilt bench workers`, small, on SQLite: the real binary starts its own server and worker
//! processes, prints one row per process count, and leaves no process or directory behind.

use std::process::{Command, Stdio};

#[test]
fn bench_workers_measures_each_process_count_and_cleans_up() {
    let child = Command::new(env!("CARGO_BIN_EXE_hilt"))
        .args(["bench", "workers", "--processes", "1,2", "--jobs", "2"])
        .args(["--steps", "40"])
        .env_remove("HILT_DATABASE_URL")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let bench_pid = child.id();
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "stdout:\n{stdout}\nstderr:\n{stderr}");

    let rows: Vec<Vec<&str>> = stdout
        .lines()
        .filter(|l| l.starts_with("sqlite"))
        .map(|l| l.split_whitespace().collect())
        .collect();
    assert_eq!(rows.len(), 2, "one row per process count:\n{stdout}");
    for (row, processes) in rows.iter().zip([1usize, 2]) {
        // backend, processes, jobs, seconds, jobs/min, x 1 proc, jobs per process
        assert_eq!(row.len(), 7, "{row:?}");
        assert_eq!(row[1], processes.to_string(), "{row:?}");
        assert_eq!(row[2], "2", "{row:?}");
        let seconds: f64 = row[3].parse().unwrap();
        let per_minute: f64 = row[4].parse().unwrap();
        assert!(seconds > 0.0 && per_minute > 0.0, "{row:?}");
        let split: Vec<usize> = row[6].split('+').map(|n| n.parse().unwrap()).collect();
        assert_eq!(
            split.len(),
            processes,
            "a count per worker process: {row:?}"
        );
        assert_eq!(split.iter().sum::<usize>(), 2, "each job once: {row:?}");
    }
    assert_eq!(rows[0][5], "1.00", "the 1-process row is the reference");

    // The measurements' data directories, and every process started on them, are gone.
    for index in 0..2 {
        let dir = std::env::temp_dir().join(format!("hilt-bench-{bench_pid}-{index}"));
        assert!(!dir.exists(), "{} is left behind", dir.display());
    }
    let marker = format!("hilt-bench-{bench_pid}-");
    let left: Vec<String> = std::fs::read_dir("/proc")
        .unwrap()
        .filter_map(|e| std::fs::read(e.ok()?.path().join("cmdline")).ok())
        .map(|c| String::from_utf8_lossy(&c).replace('\0', " "))
        .filter(|c| c.contains(&marker))
        .collect();
    assert!(left.is_empty(), "processes left behind: {left:?}");
}
