//! Training in separate processes: a `hilt serve --workers 0` that only serves, and `hilt
//! worker` processes claiming jobs from the same queue: the data directory's SQLite file (WAL
//! mode takes writers from several processes), or PostgreSQL on the suite's PostgreSQL run.
//! Leases and fencing keep each job on one worker.

#[path = "common/child.rs"]
mod child;

use std::time::Duration;

use child::{ndjson_lines, pg, short_demos, Hilt, Worker};
use futures::StreamExt;
use hilt::learn::TrainConfig;
use hilt::store::jobs::JobStatus;
use hilt::wire::JobEvent;

/// An HVIL job's config: `steps` traces from `seed`, the rest defaults.
fn config(steps: usize, seed: u64) -> TrainConfig {
    TrainConfig {
        steps,
        seed,
        ..TrainConfig::default()
    }
}

/// A server that trains nothing, with a dataset of short demos.
async fn serving_only(dir: &std::path::Path) -> (Hilt, i64) {
    let server = Hilt::start(dir, 0, &[]);
    let ds = server.dataset().await;
    server
        .upload(ds, ndjson_lines(&short_demos(8, 3)).join("\n"))
        .await
        .expect("the upload is answered");
    (server, ds)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_worker_processes_share_the_queue_and_run_each_job_exactly_once() {
    let dir = tempfile::tempdir().unwrap();
    let (server, ds) = serving_only(dir.path()).await;
    let jobs: Vec<i64> = {
        let mut ids = Vec::new();
        for seed in 0..4 {
            ids.push(server.job(ds, config(400, seed)).await);
        }
        ids
    };
    tokio::time::sleep(Duration::from_millis(500)).await;
    for &id in &jobs {
        let j = server.get_job(id).await;
        assert_eq!(
            j.status,
            JobStatus::Queued,
            "a --workers 0 server trains nothing: {j:?}"
        );
    }

    let a = Worker::start(dir.path(), 1);
    let b = Worker::start(dir.path(), 1);
    for &id in &jobs {
        let done = server.wait_ended(id, Duration::from_secs(300)).await;
        assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
        let attempts = done.attempts.as_deref().unwrap();
        assert_eq!(attempts.len(), 1, "one attempt: {done:?}");
    }
    let policies = server.policies_of(ds).await;
    assert_eq!(
        policies.len(),
        jobs.len(),
        "one policy per job: {policies:?}"
    );
    for &id in &jobs {
        assert_eq!(
            policies.iter().filter(|p| p.job_id == id).count(),
            1,
            "job {id}"
        );
    }
    let (claimed_a, claimed_b) = (a.logged("job claimed"), b.logged("job claimed"));
    assert_eq!(claimed_a + claimed_b, jobs.len(), "each job claimed once");
    assert!(
        claimed_a >= 1 && claimed_b >= 1,
        "both processes trained: {claimed_a}, {claimed_b}"
    );
    eprintln!(
        "workers: {} jobs, {claimed_a} on worker A, {claimed_b} on worker B",
        jobs.len()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_whose_worker_process_is_killed_resumes_on_another_from_its_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let (server, ds) = serving_only(dir.path()).await;
    let job = server
        .job(
            ds,
            TrainConfig {
                checkpoint_every: 1000,
                ..config(4000, 7)
            },
        )
        .await;
    let first = Worker::start(dir.path(), 1);
    let at_kill = server
        .wait_job(job, Duration::from_secs(300), |j| {
            j.checkpoint_step.is_some_and(|s| s >= 1000)
        })
        .await;
    let second = Worker::start(dir.path(), 1);
    first.kill();
    let checkpoint = at_kill.checkpoint_step.unwrap();

    let done = server.wait_ended(job, Duration::from_secs(600)).await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    let resumed = done.resumed_from_step.expect("resumed");
    assert!(
        resumed >= checkpoint,
        "resumed from {resumed}, checkpoint {checkpoint} before the kill"
    );
    let attempts = done.attempts.as_deref().unwrap();
    assert_eq!(attempts.len(), 2, "{done:?}");
    assert_eq!(attempts[0].outcome.as_deref(), Some("retried"), "{done:?}");
    assert_eq!(
        attempts[1].outcome.as_deref(),
        Some("succeeded"),
        "{done:?}"
    );
    assert_eq!(second.logged("job claimed"), 1);
    assert_eq!(server.policies_of(ds).await.len(), 1, "exactly one policy");
    eprintln!(
        "workers: worker A killed after checkpoint {checkpoint}; worker B resumed from {resumed}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_streams_the_whole_curve_of_a_job_a_worker_process_trained() {
    let dir = tempfile::tempdir().unwrap();
    let (server, ds) = serving_only(dir.path()).await;
    let job = server
        .job(
            ds,
            // The demos alone: with the preset's images the validation is perfect early
            // and the job stops before the curve's end this test reads.
            TrainConfig {
                validation_split: 0.25,
                eval_every: 200,
                invariant_images: Some(0),
                ..config(1200, 2)
            },
        )
        .await;
    let _worker = Worker::start(dir.path(), 1);
    let done = server.wait_ended(job, Duration::from_secs(300)).await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");

    // The job ended in another process: its curve comes from the database.
    let events: Vec<JobEvent> = server
        .client()
        .job_events(job)
        .await
        .unwrap()
        .map(|e| e.unwrap())
        .collect()
        .await;
    let Some(JobEvent::History(points)) = events.first() else {
        panic!("a history event first: {events:?}");
    };
    let steps: Vec<usize> = points.iter().map(|p| p.step).collect();
    assert!(steps[0] <= 8, "from the first report: {steps:?}");
    assert_eq!(*steps.last().unwrap(), 1200, "to the last: {steps:?}");
    assert!(steps.windows(2).all(|w| w[0] < w[1]), "by step: {steps:?}");
    let validations = points
        .iter()
        .filter(|p| p.validation_exact_match.is_some())
        .count();
    assert!(validations >= 1, "validation figures: {points:?}");
    assert!(
        matches!(events.last(), Some(JobEvent::End(_))),
        "the end last: {events:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn on_postgres_a_job_queued_by_the_server_wakes_an_idle_worker_process_at_once() {
    if pg::server().is_none() {
        eprintln!("PostgreSQL only (HILT_TEST_POSTGRES): LISTEN/NOTIFY; SQLite workers poll");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (server, ds) = serving_only(dir.path()).await;
    // A worker that would not look at the queue again for ten minutes on its own.
    let worker = Worker::start_with(dir.path(), 1, &["--poll-ms", "600000"]);
    // Past its first look at the (empty) queue: it is waiting now.
    tokio::time::sleep(Duration::from_secs(1)).await;
    let id = server.job(ds, config(200, 1)).await;
    let done = server.wait_ended(id, Duration::from_secs(120)).await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    assert_eq!(worker.logged("job claimed"), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_deterministic_training_failure_fails_the_job_on_its_first_attempt_without_a_backtrace() {
    // Backtraces on in every process this test starts: the job's error must still hold none.
    std::env::set_var("RUST_BACKTRACE", "1");
    let dir = tempfile::tempdir().unwrap();
    let server = Hilt::start(dir.path(), 0, &[]);
    // BubbleSort's schema without its preset: the dataset knows no hierarchy, so annotations
    // are checked only against the hierarchy of a job.
    let schema = serde_json::to_value(hilt::envs::bubblesort::schema()).unwrap();
    let mut create = serde_json::json!({"name": "no hierarchy"});
    create
        .as_object_mut()
        .unwrap()
        .extend(schema.as_object().unwrap().clone());
    let (status, v) = server.post("/v1/datasets", create).await;
    assert_eq!(status, 201, "{v}");
    let ds = v["id"].as_i64().unwrap();
    server
        .upload(ds, ndjson_lines(&short_demos(6, 3)).join("\n"))
        .await
        .unwrap();
    let job = server.job(ds, config(400, 1)).await;

    // After the job was accepted: a demo whose annotation has the root take every action
    // itself, which BubbleSort's hierarchy cannot replay. Every attempt would fail on it.
    let demo = &short_demos(1, 9)[0];
    let mut line: serde_json::Value =
        serde_json::from_str(&ndjson_lines(std::slice::from_ref(demo))[0]).unwrap();
    let steps = line["steps"].as_array().unwrap().clone();
    let annotation: Vec<serde_json::Value> = steps
        .iter()
        .map(|s| match s["action"].as_str() {
            Some(a) => serde_json::json!([a]),
            None => serde_json::json!([null]),
        })
        .collect();
    line["annotation"] = serde_json::Value::Array(annotation);
    server.upload(ds, line.to_string()).await.unwrap();

    let _worker = Worker::start(dir.path(), 1);
    let done = server.wait_ended(job, Duration::from_secs(120)).await;
    assert_eq!(done.status, JobStatus::Failed, "{done:?}");
    assert_eq!(done.attempt, 1, "failed at once, not retried: {done:?}");
    assert!(done.retry_at.is_none());
    let error = done.error.unwrap();
    assert!(
        error.starts_with("attempt 1: training failed (not retried"),
        "{error}"
    );
    assert!(error.contains("trace"), "{error}");
    assert!(
        !error.contains("backtrace") && !error.contains("\n"),
        "no backtrace in a job's error: {error}"
    );
    eprintln!("deterministic failure: {} bytes: {error}", error.len());
}
