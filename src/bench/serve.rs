//! `hilt bench serve`: rollout step latency and throughput at several concurrency levels beside
//! a bare route (`GET /healthz`) of the same server under the same load, and the upload rate of
//! a 1,000-trace upload, on a built-in environment (`--env`). Everything runs on loopback, in this process, bounded in requests and
//! in time.

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use reqwest::Method;

use crate::config::Config;
use crate::domain::Schema;
use crate::envs::env_arg;
use crate::envs::Environment;
use crate::http::server;
use crate::store::jobs::JobStatus;
use crate::wire::{
    Client, CreateDataset, CreateJob, CreateSession, Step, StepAnswer, UploadTraces, Uploaded,
};

#[derive(Args, Debug)]
pub struct BenchServeArgs {
    /// The environment uploaded, trained on and stepped through (the sessions' environment
    /// runs in this process, fed the policy's actions).
    #[arg(long, default_value = "bubblesort", value_parser = env_arg())]
    pub env: &'static dyn Environment,
    /// Use this policy instead of training one (it must be in the store: --data-dir or
    /// --database-url; a policy of --env's schema).
    #[arg(long)]
    pub policy: Option<i64>,
    /// Serve this data directory (default: a fresh temporary one, removed afterwards).
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// Keep the server's data in this PostgreSQL database (`postgres://…`) instead of SQLite
    /// in the data directory; the upload measured adds a dataset to it.
    #[arg(long)]
    pub database_url: Option<String>,
    /// Concurrent sessions (and concurrent bare requests) to measure at.
    #[arg(long, value_delimiter = ',', default_value = "1,16,64")]
    pub concurrency: Vec<usize>,
    /// Most requests per measurement.
    #[arg(long, default_value_t = 20_000)]
    pub requests: usize,
    /// Most seconds per measurement.
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// Traces in the upload measured.
    #[arg(long, default_value_t = 1_000)]
    pub upload_traces: usize,
    /// Training traces of the small HVIL job trained when no --policy is given.
    #[arg(long, default_value_t = 400)]
    pub train_steps: usize,
}

/// What one load task measured: `(round trip µs, server µs)` per request, and its errors.
type Measured = (Vec<(f64, f64)>, usize);

/// Latency figures of one measurement.
#[derive(Debug, Clone)]
pub struct Figures {
    pub requests: usize,
    pub errors: usize,
    /// Round trip seen by the client.
    pub p50_us: f64,
    pub p99_us: f64,
    /// Time spent in the server (its `Server-Timing` header).
    pub server_p50_us: f64,
    pub server_p99_us: f64,
    pub per_second: f64,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        f64::NAN
    } else {
        sorted[((sorted.len() as f64 * q) as usize).min(sorted.len() - 1)]
    }
}

fn figures(mut lat: Vec<(f64, f64)>, errors: usize, elapsed: Duration) -> Figures {
    let mut round: Vec<f64> = lat.iter().map(|l| l.0).collect();
    lat.retain(|l| l.1.is_finite());
    let mut server: Vec<f64> = lat.iter().map(|l| l.1).collect();
    round.sort_by(f64::total_cmp);
    server.sort_by(f64::total_cmp);
    Figures {
        requests: round.len(),
        errors,
        p50_us: percentile(&round, 0.50),
        p99_us: percentile(&round, 0.99),
        server_p50_us: percentile(&server, 0.50),
        server_p99_us: percentile(&server, 0.99),
        per_second: round.len() as f64 / elapsed.as_secs_f64(),
    }
}

/// The `Server-Timing: app;dur=<ms>` of a response, in µs (NaN without one).
fn server_us(r: &reqwest::Response) -> f64 {
    r.headers()
        .get("server-timing")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("app;dur="))
        .and_then(|v| v.parse::<f64>().ok())
        .map_or(f64::NAN, |ms| ms * 1e3)
}

pub fn run(args: BenchServeArgs) -> Result<()> {
    anyhow::ensure!(
        args.policy.is_none() || args.data_dir.is_some() || args.database_url.is_some(),
        "--policy needs the store it is in: --data-dir or --database-url"
    );
    let (dir, temporary) = match &args.data_dir {
        Some(d) => (d.clone(), false),
        None => {
            let mut r = [0u8; 6];
            rand::RngCore::fill_bytes(&mut rand::rng(), &mut r);
            let name: String = r.iter().map(|b| format!("{b:02x}")).collect();
            (
                std::env::temp_dir().join(format!("hilt-bench-{name}")),
                true,
            )
        }
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let result = rt.block_on(bench(&args, dir.clone()));
    drop(rt);
    if temporary {
        let _ = std::fs::remove_dir_all(&dir);
    }
    result
}

async fn bench(args: &BenchServeArgs, dir: PathBuf) -> Result<()> {
    let (token, _, _) = crate::store::tokens::generate();
    let mut config = Config::for_data_dir(&dir);
    config.database = crate::store::Location::new(&dir, args.database_url.as_deref())?;
    config.admin_token = Some(token.clone());
    // An existing data dir may hold queued jobs of its own: leave them alone.
    config.workers = usize::from(args.policy.is_none());
    let server = server::start(config).await?;
    let client = Arc::new(Client::with_http(
        reqwest::Client::builder()
            .tcp_nodelay(true)
            .pool_max_idle_per_host(256)
            .build()?,
        &server.url(),
        &token,
    )?);
    println!(
        "hilt bench serve: server on {} (loopback, in this process, {} cores), store {}",
        server.addr,
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1),
        server.state.db.describe()
    );

    // Upload.
    let env = args.env;
    let schema = env.schema();
    let traces = env.generate(args.upload_traces, 1, 0.0);
    let steps: usize = traces.iter().map(|t| t.len()).sum();
    let body = serde_json::to_vec(&UploadTraces {
        traces: traces.iter().map(|t| t.to_spec(&schema)).collect(),
    })?;
    let mut rates = Vec::new();
    let mut first_dataset = None;
    for _ in 0..3 {
        let ds = client
            .create_dataset(&CreateDataset::preset("bench", env.name()))
            .await?;
        first_dataset.get_or_insert(ds.id);
        let start = Instant::now();
        let answer: Uploaded = client
            .upload(ds.id, "application/json", body.clone())
            .await
            .context("upload failed")?;
        let secs = start.elapsed().as_secs_f64();
        anyhow::ensure!(
            answer.inserted == args.upload_traces,
            "upload inserted {} traces of {}",
            answer.inserted,
            args.upload_traces
        );
        rates.push(steps as f64 / secs);
    }
    rates.sort_by(f64::total_cmp);
    println!(
        "upload: {} traces, {} steps, {:.1} MB JSON in one request: median {:.0} steps/s, best {:.0} steps/s (target >= 100000)",
        args.upload_traces,
        steps,
        body.len() as f64 / 1e6,
        rates[rates.len() / 2],
        rates[rates.len() - 1]
    );

    let policy_id = match args.policy {
        Some(p) => p,
        None => {
            train_policy(
                &client,
                env,
                first_dataset.expect("a dataset"),
                args.train_steps,
            )
            .await?
        }
    };
    // Load it once before measuring, in a session of its own.
    let task = env.episodes(u64::MAX).next().context("no episode")?.task();
    client
        .open_session(
            policy_id,
            &CreateSession {
                task,
                ..Default::default()
            },
        )
        .await
        .with_context(|| format!("policy {policy_id}"))?;

    let decode = decode_step_body(env);
    println!(
        "step body: {} floats; the server decodes it (strictly, as every body; median of {} \
         in this thread) as JSON numbers ({} bytes) in {:.1} µs, in the compact form \
         (observation_f32, {} bytes) in {:.1} µs",
        decode.floats, DECODES, decode.json.0, decode.json.1, decode.compact.0, decode.compact.1
    );
    println!(
        "{:>5} {:<24} {:>8} {:>6} {:>10} {:>10} {:>10} {:>10} {:>8} {:>7}",
        "conc",
        "route",
        "requests",
        "errors",
        "p50 µs",
        "p99 µs",
        "srv p50",
        "srv p99",
        "req/s",
        "x bare"
    );
    for &c in &args.concurrency {
        let bare = measure_bare(&client, c, args.requests, args.seconds).await;
        let step = measure_steps(
            &client,
            env,
            &schema,
            policy_id,
            c,
            args.requests,
            args.seconds,
        )
        .await;
        let row = |name: &str, f: &Figures, ratio: Option<f64>| {
            println!(
                "{:>5} {:<24} {:>8} {:>6} {:>10.0} {:>10.0} {:>10.0} {:>10.0} {:>8.0} {:>7}",
                c,
                name,
                f.requests,
                f.errors,
                f.p50_us,
                f.p99_us,
                f.server_p50_us,
                f.server_p99_us,
                f.per_second,
                ratio.map(|r| format!("{r:.2}")).unwrap_or_default()
            )
        };
        row("GET /healthz (bare)", &bare, None);
        row(
            "POST /v1/sessions/…/step",
            &step,
            Some(step.per_second / bare.per_second),
        );
    }
    println!(
        "p50/p99: round trip at the client; srv: time inside the server (Server-Timing), without \
         the client's and the kernel's share of the 2 cores"
    );
    println!("targets: step p50 <= 200 µs, p99 <= 1000 µs, throughput >= 0.70 x bare");
    server.shutdown().await
}

/// Decodes timed by [`decode_step_body`].
const DECODES: usize = 2_000;

/// What decoding one step's body costs the server, as JSON numbers and in the compact form:
/// (bytes, median µs) each.
struct Decode {
    floats: usize,
    json: (usize, f64),
    compact: (usize, f64),
}

/// The step body of an episode's first observation, decoded [`DECODES`] times the way the
/// server decodes it ([`crate::http::error::parse_json`], strict, then the observation out of
/// either form): its share of the step's time inside the server says what the compact form
/// saves (the maze's 867 floats against BubbleSort's 22).
fn decode_step_body(env: &dyn Environment) -> Decode {
    let observation = env
        .episodes(0)
        .next()
        .map(|e| e.observation())
        .unwrap_or_default();
    let time = |step: &Step| {
        let body = serde_json::to_vec(step).expect("a step serialises");
        let mut times: Vec<f64> = (0..DECODES)
            .map(|_| {
                let t = Instant::now();
                let step: Step = crate::http::error::parse_json(std::hint::black_box(&body))
                    .expect("the server's own body decodes");
                let values = step.observation().expect("the server's own observation");
                std::hint::black_box(values.len());
                t.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        times.sort_by(f64::total_cmp);
        (body.len(), percentile(&times, 0.5))
    };
    Decode {
        floats: observation.len(),
        json: time(&Step::new(observation.clone())),
        compact: time(&Step::compact(&observation)),
    }
}

async fn train_policy(
    client: &Client,
    env: &dyn Environment,
    dataset_id: i64,
    steps: usize,
) -> Result<i64> {
    let job = client
        .create_job(&CreateJob {
            preset: Some(env.name().into()),
            config: Some(crate::learn::TrainConfig {
                steps,
                max_traces: Some(40),
                seed: 1,
                ..Default::default()
            }),
            ..CreateJob::new(dataset_id, "hvil")
        })
        .await
        .context("job not created")?;
    let id = job.id;
    let start = Instant::now();
    println!("training a small HVIL policy for the rollouts (job {id}, {steps} traces) ...");
    loop {
        let j = client.job(id).await?;
        match j.status {
            JobStatus::Succeeded => {
                println!("  trained in {:.1} s", start.elapsed().as_secs_f64());
                return j.policy_id.context("policy id");
            }
            JobStatus::Failed | JobStatus::Cancelled => bail!(
                "the training job ended {}: {}",
                j.status.as_str(),
                j.error.unwrap_or_default()
            ),
            _ if start.elapsed() > Duration::from_secs(600) => {
                bail!("training took over 10 minutes")
            }
            _ => tokio::time::sleep(Duration::from_millis(200)).await,
        }
    }
}

/// `c` tasks request `GET /healthz` until `max` requests or `seconds` are done.
async fn measure_bare(client: &Arc<Client>, c: usize, max: usize, seconds: f64) -> Figures {
    let issued = Arc::new(AtomicUsize::new(0));
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    let start = Instant::now();
    let tasks: Vec<_> = (0..c)
        .map(|_| {
            let client = client.clone();
            let issued = issued.clone();
            tokio::spawn(async move {
                let (mut lat, mut errors) = (Vec::new(), 0usize);
                while issued.fetch_add(1, Ordering::Relaxed) < max && Instant::now() < deadline {
                    let t = Instant::now();
                    let ok = match client.request(Method::GET, "/healthz").send().await {
                        Ok(r) if r.status().is_success() => {
                            let server = server_us(&r);
                            r.bytes().await.ok().map(|_| server)
                        }
                        _ => None,
                    };
                    match ok {
                        Some(server) => lat.push((t.elapsed().as_secs_f64() * 1e6, server)),
                        None => errors += 1,
                    }
                }
                (lat, errors)
            })
        })
        .collect();
    collect(tasks, start).await
}

async fn collect(tasks: Vec<tokio::task::JoinHandle<Measured>>, start: Instant) -> Figures {
    let mut all = Vec::new();
    let mut errors = 0;
    for t in tasks {
        if let Ok((lat, e)) = t.await {
            all.extend(lat);
            errors += e;
        }
    }
    figures(all, errors, start.elapsed())
}

/// `c` sessions step through episodes of `env` (the environment runs here, fed the policy's
/// actions; load task `i` draws its episodes from `env.episodes(i)`) until `max` steps or
/// `seconds` are done. Only the step requests are timed.
async fn measure_steps(
    client: &Arc<Client>,
    env: &'static dyn Environment,
    schema: &Schema,
    policy: i64,
    c: usize,
    max: usize,
    seconds: f64,
) -> Figures {
    let issued = Arc::new(AtomicUsize::new(0));
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    let start = Instant::now();
    let tasks: Vec<_> = (0..c)
        .map(|worker| {
            let client = client.clone();
            let issued = issued.clone();
            let schema = schema.clone();
            tokio::spawn(async move {
                let (mut lat, mut errors) = (Vec::new(), 0usize);
                let mut episodes = env.episodes(worker as u64);
                'episodes: while Instant::now() < deadline && issued.load(Ordering::Relaxed) < max {
                    let Some(mut episode) = episodes.next() else {
                        break;
                    };
                    let task = episode.task();
                    let Ok(session) = client
                        .open_session(
                            policy,
                            &CreateSession {
                                task,
                                ..Default::default()
                            },
                        )
                        .await
                    else {
                        errors += 1;
                        continue;
                    };
                    let sid = session.id;
                    let path = format!("/v1/sessions/{sid}/step");
                    for _ in 0..400 {
                        if issued.fetch_add(1, Ordering::Relaxed) >= max
                            || Instant::now() >= deadline
                        {
                            break;
                        }
                        let body = Step::new(episode.observation());
                        let t = Instant::now();
                        let res = client.request(Method::POST, &path).json(&body).send().await;
                        let answer = match res {
                            Ok(r) if r.status().is_success() => {
                                let server = server_us(&r);
                                r.json::<StepAnswer>().await.ok().map(|a| (a, server))
                            }
                            _ => None,
                        };
                        let Some((answer, server)) = answer else {
                            errors += 1;
                            break;
                        };
                        lat.push((t.elapsed().as_secs_f64() * 1e6, server));
                        if answer.done {
                            break;
                        }
                        match answer.action.and_then(|a| schema.action_id(&a)) {
                            Some(a) => episode.act(a, answer.arg),
                            None => break,
                        }
                    }
                    let _ = client.close_session(&sid).await;
                    if Instant::now() >= deadline {
                        break 'episodes;
                    }
                }
                (lat, errors)
            })
        })
        .collect();
    collect(tasks, start).await
}
