//! The service's configuration, read once at start (flags, with `HILT_*` environment variables
//! as fallbacks, every one a clap field here) and shared read-only from then on.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::Args;

use crate::store::Location;

/// Where the data lives; shared by `hilt serve` and `hilt worker`.
#[derive(Args, Debug, Clone)]
pub struct StoreArgs {
    /// Directory holding the SQLite database (unless --database-url is given), the generated
    /// admin token and the session key.
    #[arg(
        long,
        env = "HILT_DATA_DIR",
        default_value = "./hilt-data",
        global = true
    )]
    pub data_dir: PathBuf,
    /// A PostgreSQL database (`postgres://user@host:5432/db`) to use as the shared store and
    /// job queue instead of the SQLite file: any number of `hilt serve` and `hilt worker`
    /// processes, on any machines, can share it.
    #[arg(long, env = "HILT_DATABASE_URL", global = true)]
    pub database_url: Option<String>,
}

impl StoreArgs {
    /// The database these flags name.
    pub fn location(&self) -> anyhow::Result<Location> {
        Location::new(&self.data_dir, self.database_url.as_deref())
    }
}

/// How training jobs run; shared by `hilt serve` and `hilt worker`, so that every process
/// claiming from one queue can be given the same leases and retries.
#[derive(Args, Debug, Clone)]
pub struct JobArgs {
    /// Training jobs run at once (each on its own thread); 0 with `serve`: a server that
    /// only serves, leaving training to `hilt worker` processes.
    #[arg(long, env = "HILT_WORKERS", default_value_t = 1)]
    pub workers: usize,
    /// Seconds a job's lease lasts without a heartbeat.
    #[arg(long, env = "HILT_LEASE_SECS", default_value_t = 30)]
    pub lease_secs: u64,
    /// Milliseconds an idle worker waits before looking at the queue again. A job queued in
    /// the same process wakes it at once, and on PostgreSQL so does one queued anywhere
    /// (LISTEN/NOTIFY), so this is only the fallback there.
    #[arg(long, env = "HILT_POLL_MS", default_value_t = 2_000)]
    pub poll_ms: u64,
    /// Failed attempts (lost lease or training error) after which a job fails for good.
    #[arg(long, env = "HILT_MAX_ATTEMPTS", default_value_t = 3)]
    pub max_attempts: u32,
    /// Milliseconds a failed job waits before its first retry; doubled at every further
    /// failure, at most five minutes.
    #[arg(long, env = "HILT_RETRY_BACKOFF_MS", default_value_t = 2_000)]
    pub retry_backoff_ms: u64,
    /// Memory limit of a training process, in MiB (its data segment: `RLIMIT_DATA`), 0 for
    /// none. `hilt worker` applies it to itself, `hilt serve` to each worker process it
    /// supervises; a job is refused at submit when its estimated peak memory exceeds it.
    #[arg(long, env = "HILT_WORKER_MEMORY_MB", default_value_t = DEFAULT_WORKER_MEMORY_MB)]
    pub worker_memory_mb: u64,
    /// Fault injection for the crash tests: hold every checkpoint's write transaction open
    /// this many milliseconds before committing.
    #[arg(long, env = "HILT_FAULT_CHECKPOINT_PAUSE_MS", hide = true)]
    pub fault_checkpoint_pause_ms: Option<u64>,
    /// Fault injection for the hardening tests: training panics at its first progress report
    /// at or past this step.
    #[arg(long, env = "HILT_FAULT_PANIC_AT_STEP", hide = true)]
    pub fault_panic_at_step: Option<usize>,
}

/// The default memory limit of a training process, in MiB.
pub const DEFAULT_WORKER_MEMORY_MB: u64 = 4096;

/// `hilt worker` flags: a process that only trains, claiming jobs from the queue that a
/// `hilt serve` on the same data directory fills.
#[derive(Args, Debug, Clone)]
pub struct WorkerArgs {
    #[command(flatten)]
    pub store: StoreArgs,
    #[command(flatten)]
    pub jobs: JobArgs,
}

/// `hilt serve` flags; every one can also be set through the environment variable shown.
#[derive(Args, Debug, Clone)]
pub struct ServeArgs {
    #[command(flatten)]
    pub store: StoreArgs,
    #[command(flatten)]
    pub jobs: JobArgs,
    /// Address to listen on.
    #[arg(long, env = "HILT_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,
    /// Largest trace upload, in bytes.
    #[arg(long, env = "HILT_MAX_UPLOAD_BYTES", default_value_t = 256 * 1024 * 1024)]
    pub max_upload_bytes: usize,
    /// Largest JSON body of any other request, in bytes.
    #[arg(long, env = "HILT_MAX_JSON_BYTES", default_value_t = 16 * 1024 * 1024)]
    pub max_json_bytes: usize,
    /// Most rollout sessions open at once.
    #[arg(long, env = "HILT_MAX_SESSIONS", default_value_t = 10_000)]
    pub max_sessions: usize,
    /// A session unused for this many seconds is closed.
    #[arg(long, env = "HILT_SESSION_IDLE_SECS", default_value_t = 900)]
    pub session_idle_secs: u64,
    /// A finished session (its trajectory kept for the teacher's feedback) is closed this many
    /// seconds after its last step (never sooner than an idle one).
    #[arg(long, env = "HILT_SESSION_FINISHED_SECS", default_value_t = 3_600)]
    pub session_finished_secs: u64,
    /// Seconds a graceful shutdown (SIGTERM, Ctrl-C) waits for in-flight requests and
    /// streams before closing them.
    #[arg(long, env = "HILT_SHUTDOWN_TIMEOUT_SECS", default_value_t = 15)]
    pub shutdown_timeout_secs: u64,
    /// Seconds a request may take (reading its body included) before it is answered 503.
    #[arg(long, env = "HILT_REQUEST_TIMEOUT_SECS", default_value_t = 300)]
    pub request_timeout_secs: u64,
    /// Requests handled at once; past it a request is answered 429 with Retry-After
    /// (health, metrics and the spec are exempt).
    #[arg(long, env = "HILT_MAX_IN_FLIGHT", default_value_t = 1024)]
    pub max_in_flight: usize,
    /// Connections open at once; past it new ones wait in the listen backlog until one
    /// closes. Keep it below the open-file limit (`ulimit -n`) less about 64.
    #[arg(long, env = "HILT_MAX_CONNECTIONS", default_value_t = 900)]
    pub max_connections: usize,
    /// Seconds a connection has to send a request's line and headers (also how long an idle
    /// keep-alive connection stays open); past it the connection is closed.
    #[arg(long, env = "HILT_HEADER_READ_TIMEOUT_SECS", default_value_t = 30)]
    pub header_read_timeout_secs: u64,
    /// Seconds within which a revoked token stops working everywhere: its requests, its
    /// open event streams and its open sessions.
    #[arg(long, env = "HILT_REVOCATION_SECS", default_value_t = 30)]
    pub revocation_secs: u64,
    /// Train on tasks of this process instead of in supervised `hilt worker` child
    /// processes (then a job that exhausts memory takes the server down with it).
    #[arg(long, env = "HILT_IN_PROCESS_WORKERS")]
    pub in_process_workers: bool,
    /// Milliseconds a request waits for a database lock another writer holds (SQLite's busy
    /// timeout, PostgreSQL's `lock_timeout`) before it is answered 503 with `Retry-After`.
    /// Training workers wait longer (10 s on SQLite, without end on PostgreSQL).
    #[arg(long, env = "HILT_DB_LOCK_WAIT_MS", default_value_t = 2_000)]
    pub db_lock_wait_ms: u64,
    /// The bootstrap admin token (at least 32 characters); unset, hilt makes one and writes
    /// it to `<data-dir>/admin-token`. Prefer the environment variable: a flag's value shows
    /// in `ps`.
    #[arg(long, env = "HILT_ADMIN_TOKEN", hide_env_values = true)]
    pub admin_token: Option<String>,
    /// Fault injection for the crash tests: the memory limit, in MiB, given to supervised
    /// worker processes instead of --worker-memory-mb (the submit check keeps that one), so
    /// that a job that passed it can exhaust its child.
    #[arg(long, env = "HILT_FAULT_WORKER_MEMORY_MB", hide = true)]
    pub fault_worker_memory_mb: Option<u64>,
}

/// The shortest `HILT_ADMIN_TOKEN` taken (it guards every admin route).
pub const MIN_ADMIN_TOKEN_CHARS: usize = 32;

/// `HILT_ADMIN_TOKEN`, unless it is shorter than [`MIN_ADMIN_TOKEN_CHARS`].
pub fn check_admin_token(token: &str) -> anyhow::Result<()> {
    let n = token.chars().count();
    anyhow::ensure!(
        n >= MIN_ADMIN_TOKEN_CHARS,
        "HILT_ADMIN_TOKEN has {n} characters: it must have at least {MIN_ADMIN_TOKEN_CHARS} \
         (e.g. `openssl rand -hex 32`), or leave it unset and hilt makes one"
    );
    Ok(())
}

/// The configuration in force, derived once from [`ServeArgs`].
#[derive(Debug, Clone)]
pub struct Config {
    pub data_dir: PathBuf,
    /// The database: the SQLite file in `data_dir`, or PostgreSQL.
    pub database: Location,
    pub addr: SocketAddr,
    pub workers: usize,
    pub max_upload_bytes: usize,
    pub max_json_bytes: usize,
    pub max_sessions: usize,
    pub session_idle: Duration,
    /// How long a finished session waits for feedback.
    pub session_finished: Duration,
    pub lease: Duration,
    /// How long an idle worker waits before polling the queue again.
    pub poll: Duration,
    /// How often a running job renews its lease and records its progress.
    pub heartbeat: Duration,
    pub max_attempts: u32,
    /// First retry delay of a failed job (doubled per failure, capped at five minutes).
    pub retry_backoff: Duration,
    pub shutdown_timeout: Duration,
    pub request_timeout: Duration,
    pub max_in_flight: usize,
    /// Connections open at once.
    pub max_connections: usize,
    /// Time a connection has to send a request head (and an idle keep-alive one stays).
    pub header_read_timeout: Duration,
    /// Bound on how long a revoked token keeps working (requests, streams, sessions).
    pub revocation: Duration,
    /// How long a request waits for a database lock before it is answered 503.
    pub db_lock_wait: Duration,
    /// Fault injection for the crash tests (`HILT_FAULT_CHECKPOINT_PAUSE_MS`): hold every
    /// checkpoint's write transaction open this long before committing.
    pub fault_checkpoint_pause: Option<Duration>,
    /// Fault injection for the hardening tests (`HILT_FAULT_PANIC_AT_STEP`): training panics
    /// at its first progress report at or past this step.
    pub fault_panic_at_step: Option<usize>,
    /// Memory limit of a training process in bytes (`None`: unlimited); submitted jobs must
    /// fit it.
    pub worker_memory: Option<u64>,
    /// The `hilt` executable whose `hilt worker` child processes run the `workers` training
    /// slots, supervised by this process; `None`: training runs on tasks of this process.
    pub worker_program: Option<PathBuf>,
    /// Fault injection for the crash tests (`HILT_FAULT_WORKER_MEMORY_MB`): the memory limit
    /// given to supervised worker processes instead of `worker_memory` (the submit check
    /// keeps `worker_memory`), so that a job that passed it can exhaust its child.
    pub fault_child_memory: Option<u64>,
    /// Policies kept loaded in memory.
    pub policy_cache: usize,
    /// The bootstrap admin token, from `HILT_ADMIN_TOKEN`.
    pub admin_token: Option<String>,
}

impl Config {
    pub fn from_args(args: ServeArgs) -> anyhow::Result<Config> {
        anyhow::ensure!(args.max_sessions >= 1, "--max-sessions must be at least 1");
        anyhow::ensure!(
            args.max_in_flight >= 1,
            "--max-in-flight must be at least 1"
        );
        anyhow::ensure!(
            args.request_timeout_secs >= 1,
            "--request-timeout-secs must be at least 1"
        );
        anyhow::ensure!(
            args.max_connections >= 1,
            "--max-connections must be at least 1"
        );
        anyhow::ensure!(
            args.header_read_timeout_secs >= 1,
            "--header-read-timeout-secs must be at least 1"
        );
        anyhow::ensure!(
            args.revocation_secs >= 1,
            "--revocation-secs must be at least 1"
        );
        let admin_token = args.admin_token.filter(|t| !t.is_empty());
        if let Some(t) = &admin_token {
            check_admin_token(t)?;
        }
        Ok(Config {
            addr: args.addr,
            max_upload_bytes: args.max_upload_bytes,
            max_json_bytes: args.max_json_bytes,
            max_sessions: args.max_sessions,
            session_idle: Duration::from_secs(args.session_idle_secs.max(1)),
            session_finished: Duration::from_secs(args.session_finished_secs),
            shutdown_timeout: Duration::from_secs(args.shutdown_timeout_secs),
            request_timeout: Duration::from_secs(args.request_timeout_secs),
            max_in_flight: args.max_in_flight,
            max_connections: args.max_connections,
            header_read_timeout: Duration::from_secs(args.header_read_timeout_secs),
            revocation: Duration::from_secs(args.revocation_secs),
            db_lock_wait: Duration::from_millis(args.db_lock_wait_ms),
            admin_token,
            worker_program: if args.in_process_workers || args.jobs.workers == 0 {
                None
            } else {
                Some(std::env::current_exe().context("locating the hilt executable")?)
            },
            fault_child_memory: args
                .fault_worker_memory_mb
                .filter(|mb| *mb > 0)
                .map(|mb| mb.saturating_mul(1 << 20)),
            ..Config::for_jobs(args.store, args.jobs)?
        })
    }

    /// The configuration of a process that trains: the store and the job settings from
    /// flags, the HTTP settings at their defaults (a `hilt worker` serves nothing).
    pub fn for_jobs(store: StoreArgs, jobs: JobArgs) -> anyhow::Result<Config> {
        anyhow::ensure!(jobs.lease_secs >= 2, "--lease-secs must be at least 2");
        anyhow::ensure!(jobs.max_attempts >= 1, "--max-attempts must be at least 1");
        let lease = Duration::from_secs(jobs.lease_secs);
        Ok(Config {
            workers: jobs.workers,
            heartbeat: (lease / 5).clamp(Duration::from_millis(200), Duration::from_secs(1)),
            lease,
            max_attempts: jobs.max_attempts,
            poll: Duration::from_millis(jobs.poll_ms.max(10)),
            retry_backoff: Duration::from_millis(jobs.retry_backoff_ms),
            worker_memory: (jobs.worker_memory_mb > 0)
                .then(|| jobs.worker_memory_mb.saturating_mul(1 << 20)),
            fault_checkpoint_pause: jobs
                .fault_checkpoint_pause_ms
                .filter(|ms| *ms > 0)
                .map(Duration::from_millis),
            fault_panic_at_step: jobs.fault_panic_at_step,
            database: store.location()?,
            ..Config::for_data_dir(store.data_dir)
        })
    }

    /// A configuration for tests and benchmarks: a data dir, port 0, defaults otherwise.
    pub fn for_data_dir(data_dir: impl Into<PathBuf>) -> Config {
        let data_dir = data_dir.into();
        Config {
            database: Location::DataDir(data_dir.clone()),
            data_dir,
            addr: SocketAddr::from(([127, 0, 0, 1], 0)),
            workers: 1,
            max_upload_bytes: 256 * 1024 * 1024,
            max_json_bytes: 16 * 1024 * 1024,
            max_sessions: 10_000,
            session_idle: Duration::from_secs(900),
            session_finished: Duration::from_secs(3_600),
            lease: Duration::from_secs(30),
            heartbeat: Duration::from_secs(1),
            poll: Duration::from_secs(2),
            max_attempts: 3,
            retry_backoff: Duration::from_millis(200),
            shutdown_timeout: Duration::from_secs(15),
            request_timeout: Duration::from_secs(300),
            max_in_flight: 1024,
            max_connections: 900,
            header_read_timeout: Duration::from_secs(30),
            revocation: Duration::from_secs(30),
            db_lock_wait: Duration::from_secs(2),
            fault_checkpoint_pause: None,
            fault_panic_at_step: None,
            worker_memory: Some(DEFAULT_WORKER_MEMORY_MB << 20),
            worker_program: None,
            fault_child_memory: None,
            policy_cache: 32,
            admin_token: None,
        }
    }
}
