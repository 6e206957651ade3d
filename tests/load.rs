//! A bounded load test on loopback against the real `hilt` binary: 256 rollout sessions
//! stepping at once while traces are uploaded and a training job runs. Bounded in time
//! (`HILT_LOAD_SECS`, 60 s unless set; CI sets 10) and in count (at most `MAX_STEPS` steps).

#[path = "common/child.rs"]
mod child;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use child::{ndjson_lines, short_demos, Api, Hilt, ADMIN};
use hilt::envs::bubblesort;
use hilt::learn::TrainConfig;
use hilt::store::jobs::JobStatus;
use hilt::wire::{CreateSession, Step};
use serde_json::{json, Value};

const SESSIONS: usize = 256;
const MAX_STEPS: u64 = 20_000_000;
/// The server's session cap and idle expiry in this test.
const SESSION_CAP: usize = 300;
const IDLE_SECS: u64 = 3;

fn load_secs() -> u64 {
    std::env::var("HILT_LOAD_SECS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(60)
}

/// What one session task saw.
#[derive(Default)]
struct Tally {
    latencies_us: Vec<u32>,
    errors: Vec<String>,
    episodes: u64,
}

async fn post(api: &Api, path: &str, body: &impl serde::Serialize) -> Result<(u16, Value), String> {
    let res = api
        .http
        .post(format!("{}{path}", api.url))
        .bearer_auth(ADMIN)
        .json(body)
        .send()
        .await
        .map_err(|e| e.to_string())?;
    let status = res.status().as_u16();
    let bytes = res.bytes().await.map_err(|e| e.to_string())?;
    Ok((
        status,
        serde_json::from_slice(&bytes).unwrap_or(Value::Null),
    ))
}

/// Rolls episodes out until `stop`: create a session, step it along a teacher trace, delete it.
async fn session_loop(
    api: Api,
    policy: i64,
    episodes: Arc<Vec<hilt::domain::Trace>>,
    first: usize,
    stop: Arc<AtomicBool>,
    steps: Arc<AtomicU64>,
) -> Tally {
    let mut tally = Tally::default();
    let client = api.client();
    let mut e = first;
    while !stop.load(Ordering::Relaxed) {
        let trace = &episodes[e % episodes.len()];
        e += 1;
        let task = trace.task().to_vec();
        let id = match client
            .open_session(
                policy,
                &CreateSession {
                    task,
                    ..Default::default()
                },
            )
            .await
        {
            Ok(session) => session.id,
            Err(err) => {
                tally.errors.push(format!("create: {err:#}"));
                continue;
            }
        };
        for t in 0..trace.len() {
            if stop.load(Ordering::Relaxed) || steps.fetch_add(1, Ordering::Relaxed) >= MAX_STEPS {
                stop.store(true, Ordering::Relaxed);
                break;
            }
            let start = Instant::now();
            let observation = trace.observation(t).to_vec();
            let r = client.step(&id, &Step::new(observation)).await;
            tally
                .latencies_us
                .push(start.elapsed().as_micros().min(u32::MAX as u128) as u32);
            match r {
                Ok(answer) if answer.done => break,
                Ok(_) => {}
                Err(err) => {
                    tally.errors.push(format!("step: {err:#}"));
                    break;
                }
            }
        }
        match client.close_session(&id).await {
            Ok(()) => tally.episodes += 1,
            Err(err) => tally.errors.push(format!("delete: {err:#}")),
        }
    }
    tally
}

fn percentile(sorted: &[u32], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i] as f64 / 1000.0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_step_without_errors_beside_uploads_and_training_and_memory_stays_bounded() {
    let secs = load_secs();
    let dir = tempfile::tempdir().unwrap();
    let cap = SESSION_CAP.to_string();
    let idle = IDLE_SECS.to_string();
    let h = Hilt::start_with(
        dir.path(),
        1,
        &["--max-sessions", &cap, "--session-idle-secs", &idle],
        &[],
    );
    let ds = h.dataset().await;
    let demos = short_demos(40, 1);
    h.upload(ds, ndjson_lines(&demos).join("\n")).await.unwrap();
    let trained = h
        .job(
            ds,
            TrainConfig {
                steps: 2000,
                seed: 3,
                validation_split: 0.0,
                ..TrainConfig::default()
            },
        )
        .await;
    let trained = h.wait_ended(trained, Duration::from_secs(300)).await;
    assert_eq!(trained.status, JobStatus::Succeeded, "{trained:?}");
    let policy = trained.policy_id.unwrap();

    // A training job that runs through the whole load.
    let training = h
        .job(
            ds,
            TrainConfig {
                steps: 100_000_000,
                seed: 4,
                checkpoint_every: 20_000,
                ..TrainConfig::default()
            },
        )
        .await;
    h.wait_job(training, Duration::from_secs(60), |j| {
        j.status == JobStatus::Running
    })
    .await;

    let stop = Arc::new(AtomicBool::new(false));
    let steps = Arc::new(AtomicU64::new(0));
    let episodes = Arc::new(short_demos(64, 9));

    // Resident memory of the server, sampled.
    let rss: Arc<Mutex<Vec<u64>>> = Arc::default();
    let sampler = {
        let (rss, stop, pid) = (rss.clone(), stop.clone(), h.pid());
        tokio::spawn(async move {
            while !stop.load(Ordering::Relaxed) {
                let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
                let kb: u64 = status
                    .lines()
                    .find_map(|l| l.strip_prefix("VmRSS:"))
                    .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
                    .unwrap();
                rss.lock().unwrap().push(kb * 1024);
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        })
    };
    // Uploads beside the rollouts.
    let uploader = {
        let (api, stop) = (h.api.clone(), stop.clone());
        let upload_ds = h.dataset().await;
        tokio::spawn(async move {
            let (mut ok, mut failed, mut round) = (0u64, 0u64, 0u64);
            while !stop.load(Ordering::Relaxed) {
                let lines = ndjson_lines(&short_demos(100, 100 + round)).join("\n");
                round += 1;
                match api.upload(upload_ds, lines).await {
                    Ok(ids) if ids.len() == 100 => ok += 1,
                    _ => failed += 1,
                }
            }
            (ok, failed)
        })
    };

    let started = Instant::now();
    let tasks: Vec<_> = (0..SESSIONS)
        .map(|i| {
            tokio::spawn(session_loop(
                h.api.clone(),
                policy,
                episodes.clone(),
                i,
                stop.clone(),
                steps.clone(),
            ))
        })
        .collect();
    tokio::time::sleep(Duration::from_secs(secs)).await;
    stop.store(true, Ordering::Relaxed);
    let mut latencies = Vec::new();
    let mut errors = Vec::new();
    let mut rolled = 0;
    for t in tasks {
        let tally = t.await.unwrap();
        latencies.extend(tally.latencies_us);
        errors.extend(tally.errors);
        rolled += tally.episodes;
    }
    let elapsed = started.elapsed().as_secs_f64();
    let (uploads_ok, uploads_failed) = uploader.await.unwrap();
    sampler.await.unwrap();

    assert!(
        errors.is_empty(),
        "{} errors, e.g. {:?}",
        errors.len(),
        &errors[..errors.len().min(5)]
    );
    assert_eq!(uploads_failed, 0);
    assert!(uploads_ok > 0 && rolled > 0);
    let job = h.get(&format!("/v1/jobs/{training}")).await;
    assert_eq!(
        job["status"], "running",
        "the training job ran throughout: {job}"
    );
    let trained_steps = job["progress"]["step"].as_i64().unwrap();
    assert!(trained_steps > 0);

    latencies.sort_unstable();
    let rss = rss.lock().unwrap().clone();
    let peak = *rss.iter().max().unwrap();
    let quarter = rss[rss.len() / 4];
    let last = *rss.last().unwrap();
    let mb = |b: u64| b as f64 / (1024.0 * 1024.0);
    eprintln!(
        "load: {SESSIONS} sessions for {elapsed:.1} s: {} steps ({:.0}/s), {rolled} episodes, \
         0 errors; step latency p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms; {uploads_ok} uploads \
         of 100 traces beside; training job at step {trained_steps}; server RSS at 1/4 {:.0} MB, \
         peak {:.0} MB, end {:.0} MB",
        latencies.len(),
        latencies.len() as f64 / elapsed,
        percentile(&latencies, 0.5),
        percentile(&latencies, 0.99),
        percentile(&latencies, 1.0),
        mb(quarter),
        mb(peak),
        mb(last),
    );
    assert!(peak < 1024 * 1024 * 1024, "peak RSS {:.0} MB", mb(peak));
    assert!(
        last < quarter + 256 * 1024 * 1024,
        "RSS grew from {:.0} MB to {:.0} MB",
        mb(quarter),
        mb(last)
    );

    // At the session cap a new session is refused with 429 and Retry-After…
    let mut open = Vec::new();
    for _ in 0..SESSION_CAP {
        let (status, v) = post(
            &h.api,
            &format!("/v1/policies/{policy}/sessions"),
            &CreateSession {
                task: vec![2.0],
                ..Default::default()
            },
        )
        .await
        .unwrap();
        assert_eq!(status, 201, "{v}");
        open.push(v["id"].as_str().unwrap().to_string());
    }
    let res = h
        .http
        .post(format!("{}/v1/policies/{policy}/sessions", h.url))
        .bearer_auth(ADMIN)
        .json(&json!({"task": [2.0]}))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 429);
    assert!(res.headers().contains_key("retry-after"));
    assert_eq!(res.headers()["content-type"], "application/problem+json");
    // …and once they sit idle past the expiry they are closed and room is made.
    tokio::time::sleep(Duration::from_secs(IDLE_SECS + 2)).await;
    let res = h
        .http
        .get(format!("{}/v1/sessions/{}", h.url, open[0]))
        .bearer_auth(ADMIN)
        .send()
        .await
        .unwrap();
    // Its rollout state is gone: its episode must restart.
    assert_eq!(res.status(), 410, "an idle session expired");
    let (status, _) = post(
        &h.api,
        &format!("/v1/policies/{policy}/sessions"),
        &json!({"task": [2.0]}),
    )
    .await
    .unwrap();
    assert_eq!(status, 201);

    let (status, _) = h
        .post(&format!("/v1/jobs/{training}/cancel"), json!({}))
        .await;
    assert_eq!(status, 202);
    let cancelled = h.wait_ended(training, Duration::from_secs(60)).await;
    assert_eq!(cancelled.status, JobStatus::Cancelled);

    // Nothing secret or private reached the log: no token, no trace content.
    let (_, took) = h.terminate_keep_log();
    let log = took.join("\n");
    assert!(!log.contains(ADMIN), "the admin token is in the log");
    let sample =
        serde_json::to_string(&demos[0].to_spec(&bubblesort::schema()).steps[0].observation)
            .unwrap();
    assert!(!log.contains(&sample), "trace content is in the log");
    assert!(
        !log.contains("\"observation\""),
        "trace content is in the log"
    );
}
