//! Crash tests: the real `hilt` binary as a child process on a temporary data directory,
//! killed with SIGKILL (or stopped with SIGTERM) at chosen points, then started again on the
//! same directory. What was acknowledged must be there; jobs must resume from their checkpoint
//! and finish exactly once.

#[path = "common/child.rs"]
mod child;

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use child::{ndjson_lines, short_demos, Acked, Hilt, ADMIN};
use hilt::learn::TrainConfig;
use hilt::store::jobs::JobStatus;
use hilt::wire::Job;

/// The job config of the crash tests: long enough to be killed mid-way, several checkpoints.
/// The demos alone (`invariant_images` 0): with the images the BubbleSort schema declares, a
/// job reaches a perfect validation score at its first evaluation and stops there, before
/// the kills these tests time.
fn crash_job_config() -> TrainConfig {
    TrainConfig {
        steps: 6000,
        seed: 11,
        checkpoint_every: 1000,
        batch_size: 4,
        validation_split: 0.25,
        eval_every: 2000,
        invariant_images: Some(0),
        ..TrainConfig::default()
    }
}

/// A dataset of short demos on a running server.
async fn dataset_with_demos(h: &Hilt) -> i64 {
    let ds = h.dataset().await;
    h.upload(ds, ndjson_lines(&short_demos(12, 5)).join("\n"))
        .await
        .expect("the upload is answered");
    ds
}

/// Reads the job row straight from the database of a stopped server.
async fn job_row(dir: &Path, id: i64) -> hilt::store::jobs::JobRow {
    let db = hilt::store::Db::connect(&child::pg::location(dir), 1)
        .await
        .unwrap();
    let row = hilt::store::jobs::get(&db.reader, id)
        .await
        .unwrap()
        .unwrap();
    db.close().await;
    row
}

/// Checks the end of a job that was interrupted once: succeeded on attempt 2 after attempt 1
/// ended as `first_outcome`, resumed from `from_step`, one policy.
async fn assert_finished_once_from(
    h: &Hilt,
    dataset: i64,
    done: &Job,
    first_outcome: &str,
    from_step: i64,
) -> i64 {
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    assert_eq!(done.resumed_from_step, Some(from_step), "{done:?}");
    let attempts = done.attempts.as_deref().unwrap();
    assert_eq!(attempts.len(), 2, "{done:?}");
    assert_eq!(
        attempts[0].outcome.as_deref(),
        Some(first_outcome),
        "{done:?}"
    );
    assert!(attempts[0].resumed_from_step.is_none(), "{done:?}");
    assert_eq!(
        attempts[1].outcome.as_deref(),
        Some("succeeded"),
        "{done:?}"
    );
    assert_eq!(attempts[1].resumed_from_step, Some(from_step), "{done:?}");
    assert_eq!(done.progress.step, done.progress.total_steps);
    let policy = done.policy_id.expect("a policy");
    let of_job: Vec<_> = h
        .policies_of(dataset)
        .await
        .into_iter()
        .filter(|p| p.job_id == done.id)
        .collect();
    assert_eq!(of_job.len(), 1, "exactly one policy: {of_job:?}");
    assert_eq!(of_job[0].id, policy);
    policy
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_training_job_killed_after_a_checkpoint_resumes_from_it_and_ends_as_an_uninterrupted_run_would(
) {
    let dir = tempfile::tempdir().unwrap();
    let first = Hilt::start(dir.path(), 1, &[]);
    let ds = dataset_with_demos(&first).await;
    let job = first.job(ds, crash_job_config()).await;
    first
        .wait_job(job, Duration::from_secs(300), |j| {
            j.checkpoint_step.is_some_and(|s| s >= 1000)
        })
        .await;
    first.kill();

    let at_kill = job_row(dir.path(), job).await;
    assert_eq!(at_kill.status, hilt::store::jobs::JobStatus::Running);
    let checkpoint = at_kill.checkpoint_step.expect("a checkpoint was saved");
    assert!((1000..6000).contains(&checkpoint), "{checkpoint}");

    // Two workers: the same job again, never interrupted, trains beside the rescued one.
    let second = Hilt::start(dir.path(), 2, &[]);
    let reference = second.job(ds, crash_job_config()).await;
    let done = second.wait_ended(job, Duration::from_secs(600)).await;
    let policy = assert_finished_once_from(&second, ds, &done, "retried", checkpoint).await;
    assert!(
        done.attempts.as_ref().unwrap()[0]
            .error
            .as_deref()
            .unwrap()
            .contains("lease expired"),
        "{done:?}"
    );
    assert_eq!(done.failed_attempts, 1);
    let reference = second.wait_ended(reference, Duration::from_secs(600)).await;
    assert_eq!(reference.status, JobStatus::Succeeded, "{reference:?}");
    assert!(reference.resumed_from_step.is_none());
    let reference_policy = reference.policy_id.unwrap();
    assert_eq!(
        second.weights(policy).await,
        second.weights(reference_policy).await,
        "the resumed run's weights equal the uninterrupted run's, bit for bit"
    );
    assert_eq!(second.policies_of(ds).await.len(), 2);
    eprintln!(
        "crash/training: SIGKILL at checkpoint {checkpoint}; attempt 2 resumed from step \
         {checkpoint}; one policy, weights identical to the uninterrupted run"
    );
    second.kill();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_kill_in_the_middle_of_a_checkpoint_write_loses_only_that_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    // Every checkpoint's write transaction is held open for 1.5 s before it commits.
    let first = Hilt::start(dir.path(), 1, &[("HILT_FAULT_CHECKPOINT_PAUSE_MS", "1500")]);
    let ds = dataset_with_demos(&first).await;
    let job = first.job(ds, crash_job_config()).await;
    let start = Instant::now();
    // Kill while the second checkpoint is written but not committed.
    while first.logged("checkpoint write paused before commit") < 2 {
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "no second checkpoint: {:#?}",
            first.log.lock().unwrap()
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    first.kill();

    let at_kill = job_row(dir.path(), job).await;
    assert_eq!(
        at_kill.checkpoint_step,
        Some(1000),
        "the first checkpoint stands, the half-written second is gone"
    );
    let second = Hilt::start(dir.path(), 1, &[]);
    let done = second.wait_ended(job, Duration::from_secs(600)).await;
    assert_finished_once_from(&second, ds, &done, "retried", 1000).await;
    eprintln!("crash/mid-checkpoint: SIGKILL inside the step-2000 checkpoint transaction; resumed from step 1000");
    second.kill();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_hands_a_running_job_back_with_its_lease_released_and_the_next_start_resumes_it() {
    let dir = tempfile::tempdir().unwrap();
    let first = Hilt::start(dir.path(), 1, &[]);
    let ds = dataset_with_demos(&first).await;
    let job = first.job(ds, crash_job_config()).await;
    first
        .wait_job(job, Duration::from_secs(300), |j| {
            j.checkpoint_step.is_some_and(|s| s >= 1000)
        })
        .await;
    let (status, took) = first.terminate();
    assert!(status.success(), "a graceful exit: {status:?}");
    assert!(took < Duration::from_secs(10), "shutdown took {took:?}");

    let handed_back = job_row(dir.path(), job).await;
    assert_eq!(handed_back.status, hilt::store::jobs::JobStatus::Queued);
    assert_eq!(handed_back.lease_expires_at, None, "the lease is released");
    assert_eq!(handed_back.failed_attempts, 0, "a shutdown is no failure");
    let checkpoint = handed_back.checkpoint_step.unwrap();

    let second = Hilt::start(dir.path(), 1, &[]);
    let done = second.wait_ended(job, Duration::from_secs(600)).await;
    assert_finished_once_from(&second, ds, &done, "released", checkpoint).await;
    assert_eq!(done.failed_attempts, 0);
    eprintln!(
        "crash/sigterm: graceful exit in {took:?}; lease released; resumed from step {checkpoint}"
    );
    second.kill();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_upload_acknowledged_before_a_kill_is_present_and_intact_after_restart() {
    const UPLOADERS: usize = 4;
    const BATCH: usize = 25;
    let dir = tempfile::tempdir().unwrap();
    let first = Hilt::start(dir.path(), 1, &[]);
    let ds = first.dataset().await;

    // Acknowledged uploads: (trace ids, the NDJSON lines sent).
    let acked: Arc<Mutex<Vec<Acked>>> = Arc::default();
    let stop = Arc::new(AtomicBool::new(false));
    let broken = Arc::new(AtomicUsize::new(0));
    let mut tasks = Vec::new();
    for u in 0..UPLOADERS {
        let (h, acked, stop, broken) = (
            first.api.clone(),
            acked.clone(),
            stop.clone(),
            broken.clone(),
        );
        tasks.push(tokio::spawn(async move {
            for round in 0..10_000u64 {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                let lines = ndjson_lines(&short_demos(BATCH, 1000 * u as u64 + round));
                match h.upload(ds, lines.join("\n")).await {
                    Ok(ids) => acked.lock().unwrap().push((ids, lines)),
                    Err(_) => {
                        broken.fetch_add(1, Ordering::Relaxed);
                        break;
                    }
                }
            }
        }));
    }
    // Kill once a good number of uploads are in, with more in flight.
    let start = Instant::now();
    while acked.lock().unwrap().len() < 40 {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "uploads too slow"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    // SIGKILL with uploads in flight.
    first.kill();
    stop.store(true, Ordering::Relaxed);
    for t in tasks {
        t.await.unwrap();
    }
    let acked = acked.lock().unwrap().clone();
    assert!(
        broken.load(Ordering::Relaxed) >= 1,
        "the kill cut uploads short"
    );

    let second = Hilt::start(dir.path(), 1, &[]);
    // Every stored trace: ids from the listing, text from the download, both in id order.
    let mut ids = Vec::new();
    let mut cursor = String::new();
    loop {
        let page = second
            .get(&format!("/v1/datasets/{ds}/traces?limit=500{cursor}"))
            .await;
        ids.extend(
            page["items"]
                .as_array()
                .unwrap()
                .iter()
                .map(|t| t["id"].as_i64().unwrap()),
        );
        match page["next_cursor"].as_str() {
            Some(c) => cursor = format!("&cursor={c}"),
            None => break,
        }
    }
    let res = second
        .http
        .get(format!("{}/v1/datasets/{ds}/traces.ndjson", second.url))
        .bearer_auth(ADMIN)
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    let text = res.text().await.unwrap();
    let stored: Vec<&str> = text.lines().collect();
    assert_eq!(stored.len(), ids.len());
    let by_id: std::collections::HashMap<i64, &str> =
        ids.iter().copied().zip(stored.iter().copied()).collect();

    let mut checked = 0;
    for (trace_ids, sent) in &acked {
        assert_eq!(trace_ids.len(), sent.len());
        for (id, line) in trace_ids.iter().zip(sent) {
            let got = by_id
                .get(id)
                .unwrap_or_else(|| panic!("acknowledged trace {id} is missing"));
            assert_eq!(got, line, "trace {id} came back changed");
            checked += 1;
        }
    }
    assert!(checked >= 40 * BATCH);
    // An upload the kill cut short is all there or not at all.
    let extra = ids.len() - checked;
    assert!(
        extra % BATCH == 0 && extra / BATCH <= UPLOADERS,
        "{extra} traces beyond the acknowledged ones"
    );
    let dataset = second.get(&format!("/v1/datasets/{ds}")).await;
    assert_eq!(dataset["trace_count"], ids.len());
    eprintln!(
        "crash/uploads: {} acknowledged uploads, {checked} acknowledged traces checked intact, \
         {extra} unacknowledged traces committed",
        acked.len()
    );
    second.kill();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_lets_an_in_flight_upload_finish_and_closes_a_stalled_one_at_the_shutdown_timeout()
{
    let dir = tempfile::tempdir().unwrap();
    let h = Hilt::start(dir.path(), 1, &[]);
    let ds = h.dataset().await;
    let lines = ndjson_lines(&short_demos(30, 77));
    let streamed = |api: &child::Api| {
        let (tx, rx) = tokio::sync::mpsc::channel::<Result<Vec<u8>, std::io::Error>>(4);
        let req = api
            .http
            .post(format!("{}/v1/datasets/{ds}/traces", api.url))
            .bearer_auth(ADMIN)
            .header("content-type", "application/x-ndjson")
            .body(reqwest::Body::wrap_stream(futures::stream::unfold(
                rx,
                |mut rx| async move { rx.recv().await.map(|chunk| (chunk, rx)) },
            )));
        (tokio::spawn(req.send()), tx)
    };
    // One upload is half sent, another will never finish.
    let (finishing, tx) = streamed(&h.api);
    let (stalled, stalled_tx) = streamed(&h.api);
    let half = lines.len() / 2;
    tx.send(Ok(format!("{}\n", lines[..half].join("\n")).into_bytes()))
        .await
        .unwrap();
    stalled_tx.send(Ok(b"\n".to_vec())).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;

    let pid = h.pid().to_string();
    let killer = std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap();
    assert!(killer.success());
    let signalled = Instant::now();
    tokio::time::sleep(Duration::from_millis(300)).await;
    // New connections are refused, the in-flight upload is still taken in whole.
    let fresh = reqwest::Client::new();
    assert!(fresh
        .get(format!("{}/healthz", h.url))
        .send()
        .await
        .is_err());
    tx.send(Ok(lines[half..].join("\n").into_bytes()))
        .await
        .unwrap();
    drop(tx);
    let res = finishing.await.unwrap().unwrap();
    assert_eq!(res.status(), 201);
    let body: hilt::wire::Uploaded = res.json().await.unwrap();
    assert_eq!(body.inserted, 30);
    // The stalled one is cut at the 5 s shutdown timeout and the process exits.
    let (status, _log) = h.terminate_keep_log();
    let took = signalled.elapsed();
    assert!(status.success(), "{status:?}");
    assert!(
        took >= Duration::from_secs(4) && took < Duration::from_secs(15),
        "{took:?}"
    );
    let cut = stalled.await.unwrap();
    assert!(
        cut.as_ref().map_or(true, |r| !r.status().is_success()),
        "{cut:?}"
    );
    drop(stalled_tx);
    eprintln!("crash/sigterm-drain: in-flight upload finished (201, 30 traces); stalled one closed; exit after {took:?}");

    let again = Hilt::start(dir.path(), 1, &[]);
    let dataset = again.get(&format!("/v1/datasets/{ds}")).await;
    assert_eq!(dataset["trace_count"], 30);
    again.kill();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_killed_twice_resumes_each_time_from_its_latest_checkpoint_and_finishes_once() {
    let dir = tempfile::tempdir().unwrap();
    let first = Hilt::start(dir.path(), 1, &[]);
    let ds = dataset_with_demos(&first).await;
    let job = first.job(ds, crash_job_config()).await;
    first
        .wait_job(job, Duration::from_secs(300), |j| {
            j.checkpoint_step.is_some_and(|s| s >= 1000)
        })
        .await;
    first.kill();
    let c1 = job_row(dir.path(), job).await.checkpoint_step.unwrap();

    // The second process resumes from c1, checkpoints further, and is killed too.
    let second = Hilt::start(dir.path(), 1, &[]);
    second
        .wait_job(job, Duration::from_secs(300), |j| {
            j.attempt == 2 && j.checkpoint_step.is_some_and(|s| s >= c1 + 2000)
        })
        .await;
    second.kill();
    let c2 = job_row(dir.path(), job).await.checkpoint_step.unwrap();
    assert!(c2 > c1);

    let third = Hilt::start(dir.path(), 1, &[]);
    let done = third.wait_ended(job, Duration::from_secs(600)).await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    let attempts = done.attempts.as_deref().unwrap();
    let outcomes: Vec<_> = attempts.iter().map(|a| a.outcome.as_deref()).collect();
    assert_eq!(
        outcomes,
        [Some("retried"), Some("retried"), Some("succeeded")]
    );
    let resumed: Vec<_> = attempts.iter().map(|a| a.resumed_from_step).collect();
    assert_eq!(resumed, [None, Some(c1), Some(c2)]);
    assert_eq!(done.failed_attempts, 2);
    let of_job = third
        .policies_of(ds)
        .await
        .into_iter()
        .filter(|p| p.job_id == job)
        .count();
    assert_eq!(of_job, 1);
    eprintln!("crash/twice: SIGKILL at checkpoints {c1} and {c2}; resumed from {c1}, then {c2}; one policy");
    third.kill();
}

/// A dataset of a small schema of its own (one observation value, actions `left` and
/// `right`) holding `traces`, each of the given steps (the last one terminates).
async fn flat_dataset(h: &Hilt, traces: &[usize]) -> i64 {
    let (status, v) = h
        .post(
            "/v1/datasets",
            serde_json::json!({"name": "flat", "observation_dim": 1, "actions": ["left", "right"]}),
        )
        .await;
    assert_eq!(status, 201, "{v}");
    let ds = v["id"].as_i64().unwrap();
    let lines: Vec<String> = traces
        .iter()
        .map(|&steps| {
            let steps: Vec<serde_json::Value> = (0..steps)
                .map(|t| {
                    let action = (t + 1 < steps).then_some(["left", "right"][t % 2]);
                    serde_json::json!({"observation": [(t % 7) as f32], "action": action})
                })
                .collect();
            serde_json::json!({"steps": steps}).to_string()
        })
        .collect();
    h.upload(ds, lines.join("\n")).await.unwrap();
    ds
}

/// Worker processes' memory limit in the probe below: enough to train a small job, not the
/// activations of a bc-lstm batch on a long trace (which the submit check, against the
/// default limit of 4 GiB, lets through).
const LOW_CHILD_MEMORY_MB: &str = "300";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_that_exhausts_its_worker_process_fails_with_the_reason_and_the_server_serves_throughout(
) {
    let dir = tempfile::tempdir().unwrap();
    let h = Hilt::start(
        dir.path(),
        1,
        &[("HILT_FAULT_WORKER_MEMORY_MB", LOW_CHILD_MEMORY_MB)],
    );
    let post = |path: String, body: serde_json::Value| {
        let h = &h;
        async move { h.post(&path, body).await }
    };
    // A small policy, and a session of it open throughout.
    let small = flat_dataset(&h, &[20, 30, 40]).await;
    let (status, v) = post(
        "/v1/jobs".into(),
        serde_json::json!({"dataset_id": small, "algorithm": "bc-mlp", "config": {"steps": 40}}),
    )
    .await;
    assert_eq!(status, 202, "{v}");
    let trained = h
        .wait_ended(v["id"].as_i64().unwrap(), Duration::from_secs(120))
        .await;
    assert_eq!(trained.status, JobStatus::Succeeded, "{trained:?}");
    assert!(trained.progress.loss.is_some());
    assert_eq!(trained.progress.kl, None, "bc-mlp has a loss, no KL");
    let policy = trained.policy_id.unwrap();
    let open = || async {
        let (status, v) = post(
            format!("/v1/policies/{policy}/sessions"),
            serde_json::json!({"task": []}),
        )
        .await;
        assert_eq!(status, 201, "{v}");
        v["id"].as_str().unwrap().to_string()
    };
    let mut session = open().await;
    let worker_pid = || {
        let out = std::process::Command::new("pgrep")
            .args(["-P", &h.pid().to_string()])
            .output()
            .unwrap();
        String::from_utf8_lossy(&out.stdout).trim().to_string()
    };
    let first_child = worker_pid();
    assert!(!first_child.is_empty(), "the server runs a worker process");

    // A bc-lstm batch of four copies of a 30,000-step trace: past the child's limit.
    let long = flat_dataset(&h, &[30_000]).await;
    let (status, v) = post(
        "/v1/jobs".into(),
        serde_json::json!({"dataset_id": long, "algorithm": "bc-lstm", "config": {"steps": 8}}),
    )
    .await;
    assert_eq!(status, 202, "{v}");
    let hog = v["id"].as_i64().unwrap();

    let start = Instant::now();
    let (mut steps, mut health) = (0, 0);
    let failed = loop {
        // The server answers and the session steps while worker processes die.
        let res = h
            .http
            .get(format!("{}/healthz", h.url))
            .send()
            .await
            .unwrap();
        assert_eq!(res.status(), 200);
        health += 1;
        let (status, v) = post(
            format!("/v1/sessions/{session}/step"),
            serde_json::json!({"observation": [1.0]}),
        )
        .await;
        assert_eq!(status, 200, "{v}");
        steps += 1;
        if v["done"] == true {
            session = open().await;
        }
        let j = h.get_job(hog).await;
        if j.status.is_terminal() {
            break j;
        }
        assert!(
            start.elapsed() < Duration::from_secs(180),
            "the job did not end: {j:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(failed.status, JobStatus::Failed, "{failed:?}");
    assert_eq!(failed.attempt, 3, "every attempt was made: {failed:?}");
    assert_eq!(failed.failed_attempts, 3);
    let error = failed.error.clone().unwrap();
    assert!(
        error.starts_with("attempt 3: worker process died: killed by signal"),
        "{error}"
    );
    assert!(
        error.contains(&format!("worker memory limit {LOW_CHILD_MEMORY_MB} MiB")),
        "{error}"
    );
    // The same server process, a new worker process, ready for the next job.
    assert!(h.child.id() > 0);
    // Restarted after a delay that doubles while children die young (0.5, 1, 2 s).
    let restarted = Instant::now();
    loop {
        let now = worker_pid();
        if !now.is_empty() && now != first_child {
            break;
        }
        assert!(
            restarted.elapsed() < Duration::from_secs(15),
            "the worker process was not restarted"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let ready = h.get("/readyz").await;
    assert_eq!(ready["workers"]["alive"], 1, "{ready}");
    let (status, v) = post(
        format!("/v1/sessions/{session}/step"),
        serde_json::json!({"observation": [1.0]}),
    )
    .await;
    assert!(status == 200 || status == 409, "{v}");
    eprintln!(
        "crash probe: the job failed after {:.1} s and 3 worker processes died; meanwhile \
         {health} /healthz and {steps} session steps answered: {error}",
        start.elapsed().as_secs_f64()
    );
}
