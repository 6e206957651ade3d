//! `hilt bench workers`: the queue's throughput, in jobs per minute, with 1, 2, 4… `hilt worker`
//! processes training from it. Each measurement starts a `hilt serve --workers 0` (it only
//! serves) on a fresh store, uploads demonstrations of a built-in environment (`--env`), starts
//! the worker processes, queues the same jobs and times them from the first submit until the
//! last has succeeded, then checks that each job ran exactly once. The processes are real children of this one, the way
//! an operator runs them, so the figures include the store's cross-process claims and fencing.
//!
//! The store is SQLite in a temporary data directory, or, given `--database-url`, a fresh
//! PostgreSQL database created for the measurement and dropped after it.

use std::collections::HashSet;
use std::ffi::OsString;
use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use sqlx::Connection;

use crate::envs::env_arg;
use crate::envs::Environment;
use crate::store::jobs::JobStatus;
use crate::wire::{Client, CreateDataset, CreateJob, Job, Policy, UploadTraces};

#[derive(Args, Debug)]
pub struct BenchWorkersArgs {
    /// The environment whose teacher's demonstrations every job trains on.
    #[arg(long, default_value = "bubblesort", value_parser = env_arg())]
    pub env: &'static dyn Environment,
    /// Worker processes to measure with, one measurement (on a fresh store) per count.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4")]
    pub processes: Vec<usize>,
    /// Jobs queued per measurement (at most 500, one listing page of policies).
    #[arg(long, default_value_t = 12)]
    pub jobs: usize,
    /// Training traces per job (HVIL). On the default environment 2000 take about 3 s on an
    /// idle core at `hilt bench train`'s 700 traces/s, long enough that claiming a job costs
    /// little beside training it, short enough that the default bench ends within about 4
    /// minutes.
    #[arg(long, default_value_t = 2_000)]
    pub steps: usize,
    /// A PostgreSQL admin URL (postgres://user:pass@host/db): each measurement creates a
    /// fresh database on that server, runs the server and workers on it, and drops it.
    /// Without it, each measurement uses SQLite in a fresh temporary data directory.
    #[arg(long)]
    pub database_url: Option<String>,
}

/// Demonstrations every job trains on: as many as the README's 40-trace set.
const DEMOS: usize = 40;
/// How often the pending jobs are polled: the resolution of the timings.
const POLL: Duration = Duration::from_millis(100);
/// A measurement that takes longer than this has gone wrong (a worker stuck or dead).
const MEASUREMENT_LIMIT: Duration = Duration::from_secs(30 * 60);
/// How long a child may take to print its ready line (migrations included).
const START_LIMIT: Duration = Duration::from_secs(60);
/// How long a child gets to exit after SIGTERM before it is killed.
const STOP_GRACE: Duration = Duration::from_secs(15);

pub fn run(args: BenchWorkersArgs) -> Result<()> {
    ensure!(
        !args.processes.is_empty(),
        "--processes needs at least one count"
    );
    ensure!(
        args.processes.iter().all(|&p| p >= 1),
        "--processes counts must be at least 1"
    );
    ensure!(
        (1..=500).contains(&args.jobs),
        "--jobs must be between 1 and 500"
    );
    ensure!(args.steps >= 1, "--steps must be at least 1");
    let backend = Backend::new(args.database_url.as_deref())?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let measurements = rt.block_on(measure_all(&args, &backend))?;
    print_table(&args, &backend, &measurements);
    Ok(())
}

/// Where the measured queue lives.
enum Backend {
    Sqlite,
    /// The admin URL the fresh databases are created through.
    Postgres {
        admin_url: reqwest::Url,
    },
}

impl Backend {
    fn new(database_url: Option<&str>) -> Result<Backend> {
        let Some(text) = database_url else {
            return Ok(Backend::Sqlite);
        };
        let admin_url = reqwest::Url::parse(text).context("--database-url is not a URL")?;
        ensure!(
            matches!(admin_url.scheme(), "postgres" | "postgresql"),
            "--database-url must be a postgres:// URL (without it the bench uses SQLite)"
        );
        Ok(Backend::Postgres { admin_url })
    }

    fn name(&self) -> &'static str {
        match self {
            Backend::Sqlite => "sqlite",
            Backend::Postgres { .. } => "postgres",
        }
    }
}

/// What one measurement saw.
struct Measurement {
    processes: usize,
    seconds: f64,
    /// Jobs each worker process trained, in the order the processes started.
    jobs_per_process: Vec<usize>,
}

impl Measurement {
    fn jobs_per_minute(&self, jobs: usize) -> f64 {
        jobs as f64 * 60.0 / self.seconds
    }
}

async fn measure_all(args: &BenchWorkersArgs, backend: &Backend) -> Result<Vec<Measurement>> {
    eprintln!(
        "hilt bench workers: {} HVIL jobs of {} traces on {DEMOS} {} demos per measurement, \
         {} store, {} cores",
        args.jobs,
        args.steps,
        args.env.title(),
        backend.name(),
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    let mut measurements = Vec::new();
    for (index, &processes) in args.processes.iter().enumerate() {
        eprintln!("measuring with {processes} worker process(es) ...");
        let store = FreshStore::create(backend, index).await?;
        let measured = measure(args, &store, processes).await;
        // The children are gone by now (their guards dropped inside `measure`), so the
        // database has no client left and can be dropped, whatever the measurement's outcome.
        let removed = store.remove().await;
        let measurement =
            measured.with_context(|| format!("measuring with {processes} worker process(es)"))?;
        removed?;
        eprintln!(
            "  {:.1} s, jobs per process: {}",
            measurement.seconds,
            split(&measurement.jobs_per_process)
        );
        measurements.push(measurement);
    }
    Ok(measurements)
}

/// The store of one measurement: a temporary data directory (the SQLite database, the
/// children's logs) and, on PostgreSQL, a database of its own on the admin URL's server.
struct FreshStore {
    data_dir: TempDir,
    database: Option<FreshDatabase>,
}

/// A PostgreSQL database created for one measurement.
struct FreshDatabase {
    name: String,
    /// The admin URL with the database's name as its path: what the server and workers use.
    url: reqwest::Url,
    /// Where it is created and dropped from.
    admin_url: reqwest::Url,
}

impl FreshStore {
    async fn create(backend: &Backend, index: usize) -> Result<FreshStore> {
        let name = format!("hilt_bench_{}_{index}", std::process::id());
        let data_dir = TempDir::create(&std::env::temp_dir().join(name.replace('_', "-")))?;
        let Backend::Postgres { admin_url } = backend else {
            return Ok(FreshStore {
                data_dir,
                database: None,
            });
        };
        // The name is ours (letters, digits, underscores), so quoting it is enough.
        let mut admin = sqlx::PgConnection::connect(admin_url.as_str())
            .await
            .context("connecting to --database-url")?;
        sqlx::query(&format!(r#"DROP DATABASE IF EXISTS "{name}""#))
            .execute(&mut admin)
            .await?;
        sqlx::query(&format!(r#"CREATE DATABASE "{name}""#))
            .execute(&mut admin)
            .await
            .with_context(|| format!("creating the database {name}"))?;
        admin.close().await?;
        let url = database_url(admin_url, &name);
        Ok(FreshStore {
            data_dir,
            database: Some(FreshDatabase {
                name,
                url,
                admin_url: admin_url.clone(),
            }),
        })
    }

    /// The store flags of `hilt serve` and `hilt worker`.
    fn flags(&self) -> Vec<OsString> {
        let mut flags = vec!["--data-dir".into(), self.data_dir.path.clone().into()];
        if let Some(database) = &self.database {
            flags.extend(["--database-url".into(), database.url.as_str().into()]);
        }
        flags
    }

    async fn remove(self) -> Result<()> {
        if let Some(FreshDatabase {
            name, admin_url, ..
        }) = &self.database
        {
            let mut admin = sqlx::PgConnection::connect(admin_url.as_str()).await?;
            // FORCE: a client a killed child left half-closed must not keep the database.
            sqlx::query(&format!(r#"DROP DATABASE IF EXISTS "{name}" WITH (FORCE)"#))
                .execute(&mut admin)
                .await
                .with_context(|| format!("dropping the database {name}"))?;
            admin.close().await?;
        }
        Ok(())
    }
}

/// The admin URL pointing at database `name` instead: same server, credentials and
/// parameters (`sslmode`, …).
fn database_url(admin_url: &reqwest::Url, name: &str) -> reqwest::Url {
    let mut url = admin_url.clone();
    url.set_path(&format!("/{name}"));
    url
}

/// A directory removed when dropped.
struct TempDir {
    path: PathBuf,
}

impl TempDir {
    fn create(path: &Path) -> Result<TempDir> {
        // A directory left by a bench that was killed would hold an old queue.
        let _ = std::fs::remove_dir_all(path);
        std::fs::create_dir_all(path).with_context(|| format!("creating {}", path.display()))?;
        Ok(TempDir {
            path: path.to_path_buf(),
        })
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.path);
    }
}

/// One measurement: a serving-only server, `processes` workers, `args.jobs` jobs.
async fn measure(
    args: &BenchWorkersArgs,
    store: &FreshStore,
    processes: usize,
) -> Result<Measurement> {
    let (token, _, _) = crate::store::tokens::generate();
    let mut serve_args: Vec<OsString> = vec!["serve".into()];
    serve_args.extend(store.flags());
    serve_args.extend(["--workers", "0", "--addr", "127.0.0.1:0"].map(OsString::from));
    let (server, url) = HiltProcess::start(
        "server",
        &serve_args,
        &[("HILT_ADMIN_TOKEN", token.as_str())],
        &store.data_dir.path.join("serve.log"),
        "hilt listening on ",
    )
    .await?;
    let api = Client::new(&url, &token)?;
    let dataset = upload_demos(&api, args.env).await?;

    let mut workers = Vec::with_capacity(processes);
    for i in 0..processes {
        let mut worker_args: Vec<OsString> = vec!["worker".into()];
        worker_args.extend(store.flags());
        worker_args.extend(["--workers", "1"].map(OsString::from));
        let (worker, _) = HiltProcess::start(
            &format!("worker {}", i + 1),
            &worker_args,
            &[],
            &store.data_dir.path.join(format!("worker-{}.log", i + 1)),
            "hilt worker: ",
        )
        .await?;
        workers.push(worker);
    }

    let start = Instant::now();
    let mut jobs = Vec::with_capacity(args.jobs);
    for seed in 0..args.jobs {
        let job = api
            .create_job(&CreateJob {
                preset: Some(args.env.name().into()),
                config: Some(crate::learn::TrainConfig {
                    steps: args.steps,
                    seed: seed as u64,
                    ..Default::default()
                }),
                ..CreateJob::new(dataset, "hvil")
            })
            .await
            .context("queueing a job")?;
        jobs.push(job.id);
    }
    let finished = wait_all_succeeded(&api, &jobs, start).await?;
    let seconds = start.elapsed().as_secs_f64();

    let worker_pids: Vec<u32> = workers.iter().map(|w| w.child.id()).collect();
    let jobs_per_process = check_each_job_ran_once(&api, dataset, &finished, &worker_pids).await?;
    // Workers first, then the server, each SIGTERMed and waited for.
    drop(workers);
    drop(server);
    Ok(Measurement {
        processes,
        seconds,
        jobs_per_process,
    })
}

/// Creates a dataset of `env` and uploads its teacher's demonstrations, without their call
/// stacks (HVIL infers them); returns the dataset's id.
async fn upload_demos(api: &Client, env: &dyn Environment) -> Result<i64> {
    let id = api
        .create_dataset(&CreateDataset::preset("bench-workers", env.name()))
        .await
        .context("creating the dataset")?
        .id;
    let schema = env.schema();
    let traces: Vec<_> = env
        .generate(DEMOS, 1, 0.0)
        .iter()
        .map(|t| t.without_annotation().to_spec(&schema))
        .collect();
    api.upload_traces(id, &UploadTraces { traces })
        .await
        .context("uploading the demos")?;
    Ok(id)
}

/// Polls the jobs not yet finished until every one has succeeded; returns each job's final
/// state (with its attempts), in `jobs`' order. A job that fails or is cancelled ends the
/// measurement: its figures would not be the queue's throughput.
async fn wait_all_succeeded(api: &Client, jobs: &[i64], start: Instant) -> Result<Vec<Job>> {
    let mut finished: Vec<Option<Job>> = vec![None; jobs.len()];
    while finished.iter().any(Option::is_none) {
        for (slot, &id) in finished.iter_mut().zip(jobs) {
            if slot.is_some() {
                continue;
            }
            let job = api.job(id).await?;
            match job.status {
                JobStatus::Succeeded => *slot = Some(job),
                JobStatus::Failed | JobStatus::Cancelled => {
                    bail!("job {id} did not succeed: {}", serde_json::to_string(&job)?)
                }
                _ => {}
            }
        }
        if finished.iter().any(Option::is_none) {
            ensure!(
                start.elapsed() < MEASUREMENT_LIMIT,
                "{} of {} jobs still unfinished after {} s",
                finished.iter().filter(|j| j.is_none()).count(),
                jobs.len(),
                MEASUREMENT_LIMIT.as_secs()
            );
            tokio::time::sleep(POLL).await;
        }
    }
    Ok(finished.into_iter().flatten().collect())
}

/// Checks that every job succeeded at its first attempt, on one of our worker processes, and
/// yielded exactly one policy (a job trained twice, or by two processes at once, would show a
/// second attempt or a second policy). Returns the jobs each worker process trained.
async fn check_each_job_ran_once(
    api: &Client,
    dataset: i64,
    finished: &[Job],
    worker_pids: &[u32],
) -> Result<Vec<usize>> {
    let mut jobs_per_process = vec![0; worker_pids.len()];
    for job in finished {
        let id = job.id;
        let shown = || serde_json::to_string(job).unwrap_or_default();
        let attempts = job.attempts.as_deref().context("the job's attempts")?;
        ensure!(
            job.attempt == 1
                && attempts.len() == 1
                && attempts[0].outcome.as_deref() == Some("succeeded"),
            "job {id} took more than one attempt: {}",
            shown()
        );
        ensure!(
            job.policy_id.is_some(),
            "job {id} has no policy: {}",
            shown()
        );
        // Worker ids are `host:pid:index`.
        let pid = attempts[0]
            .worker_id
            .as_deref()
            .and_then(|w| w.rsplit(':').nth(1))
            .and_then(|p| p.parse::<u32>().ok());
        let process = pid
            .and_then(|pid| worker_pids.iter().position(|&p| p == pid))
            .with_context(|| {
                format!("job {id} was not trained by a worker process: {}", shown())
            })?;
        jobs_per_process[process] += 1;
    }
    let policies: crate::wire::Page<Policy> = api
        .get(&format!("/v1/datasets/{dataset}/policies?limit=500"))
        .await?;
    let policy_jobs: Vec<i64> = policies.items.iter().map(|p| p.job_id).collect();
    let distinct: HashSet<i64> = policy_jobs.iter().copied().collect();
    ensure!(
        policy_jobs.len() == finished.len() && distinct.len() == finished.len(),
        "{} jobs but {} policies from {} distinct jobs",
        finished.len(),
        policy_jobs.len(),
        distinct.len()
    );
    Ok(jobs_per_process)
}

fn split(jobs_per_process: &[usize]) -> String {
    jobs_per_process
        .iter()
        .map(usize::to_string)
        .collect::<Vec<_>>()
        .join("+")
}

fn print_table(args: &BenchWorkersArgs, backend: &Backend, measurements: &[Measurement]) {
    let one_process = measurements
        .iter()
        .find(|m| m.processes == 1)
        .map(|m| m.jobs_per_minute(args.jobs));
    println!(
        "{:<9} {:>9} {:>5} {:>8} {:>9} {:>9}  jobs per process",
        "backend", "processes", "jobs", "seconds", "jobs/min", "x 1 proc"
    );
    for m in measurements {
        let rate = m.jobs_per_minute(args.jobs);
        println!(
            "{:<9} {:>9} {:>5} {:>8.1} {:>9.1} {:>9}  {}",
            backend.name(),
            m.processes,
            args.jobs,
            m.seconds,
            rate,
            one_process.map_or("-".into(), |one| format!("{:.2}", rate / one)),
            split(&m.jobs_per_process)
        );
    }
    let wake = match backend {
        Backend::Sqlite => {
            "an idle worker polls the queue every 2 s, so a claim may wait up to 2 s"
        }
        Backend::Postgres { .. } => "idle workers are woken by NOTIFY when a job is queued",
    };
    println!(
        "seconds: from the first submit until the last job is seen succeeded (polled every {} ms); \
         {wake}",
        POLL.as_millis()
    );
}

/// A child `hilt` process, stopped when dropped (SIGTERM, then SIGKILL after a grace period),
/// so that no server or worker outlives the bench on any way out of a measurement.
struct HiltProcess {
    name: String,
    child: Child,
}

impl HiltProcess {
    /// Starts this executable with `args`, its log (stderr) in `log`, and waits for the stdout
    /// line starting with `ready`; returns the process and the rest of that line.
    async fn start(
        name: &str,
        args: &[OsString],
        env: &[(&str, &str)],
        log: &Path,
        ready: &'static str,
    ) -> Result<(HiltProcess, String)> {
        let exe = std::env::current_exe().context("locating the hilt executable")?;
        let mut command = Command::new(exe);
        command
            .args(args)
            // Training threads: one per process, so that the processes are what is counted.
            .env("RAYON_NUM_THREADS", "1")
            .env("NO_COLOR", "1")
            // The store is the one given in the flags, never one from this shell.
            .env_remove("HILT_DATABASE_URL")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(File::create(log).with_context(|| format!("creating {}", log.display()))?);
        if std::env::var_os("RUST_LOG").is_none() {
            command.env("RUST_LOG", "warn");
        }
        for (key, value) in env {
            command.env(key, value);
        }
        let child = command
            .spawn()
            .with_context(|| format!("starting the {name}"))?;
        // Guarded from here on: an early return stops the child.
        let mut process = HiltProcess {
            name: name.to_string(),
            child,
        };
        let stdout = process.child.stdout.take().context("the child's stdout")?;
        let (tx, rx) = tokio::sync::oneshot::channel();
        // Reads stdout to its end, so the child never blocks on a full pipe.
        std::thread::spawn(move || {
            let mut tx = Some(tx);
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if let Some(rest) = line.strip_prefix(ready) {
                    if let Some(tx) = tx.take() {
                        let _ = tx.send(rest.trim().to_string());
                    }
                }
            }
        });
        match tokio::time::timeout(START_LIMIT, rx).await {
            Ok(Ok(rest)) => Ok((process, rest)),
            Ok(Err(_)) => bail!("the {name} exited before it was ready:\n{}", tail(log)),
            Err(_) => bail!(
                "the {name} was not ready within {} s:\n{}",
                START_LIMIT.as_secs(),
                tail(log)
            ),
        }
    }
}

impl Drop for HiltProcess {
    fn drop(&mut self) {
        let pid = self.child.id().to_string();
        let _ = Command::new("kill").args(["-TERM", &pid]).status();
        let start = Instant::now();
        while start.elapsed() < STOP_GRACE {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        eprintln!(
            "the {} did not exit within {} s of SIGTERM: killing it",
            self.name,
            STOP_GRACE.as_secs()
        );
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The last lines of a child's log, for an error message.
fn tail(log: &Path) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(20)..].join("\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_measured_database_replaces_only_the_admin_urls_path() {
        let admin =
            reqwest::Url::parse("postgres://hilt:s3cret@db.local:5433/postgres?sslmode=require")
                .unwrap();
        assert_eq!(
            database_url(&admin, "hilt_bench_42_1").as_str(),
            "postgres://hilt:s3cret@db.local:5433/hilt_bench_42_1?sslmode=require"
        );
        let bare = reqwest::Url::parse("postgresql://localhost").unwrap();
        assert_eq!(
            database_url(&bare, "hilt_bench_42_0").as_str(),
            "postgresql://localhost/hilt_bench_42_0"
        );
    }

    #[test]
    fn only_postgres_urls_are_taken() {
        assert!(matches!(Backend::new(None), Ok(Backend::Sqlite)));
        assert!(matches!(
            Backend::new(Some("postgres://localhost/postgres")),
            Ok(Backend::Postgres { .. })
        ));
        assert!(Backend::new(Some("sqlite://hilt.sqlite")).is_err());
        assert!(Backend::new(Some("not a url")).is_err());
    }
}
