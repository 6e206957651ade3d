//! What an operator sees: Prometheus metrics that move with the work, request ids in answers
//! and in the log, and a readiness probe that covers the database and the workers.

mod common;

use std::time::Duration;

use common::{child, is_terminal, short_demos, TestServer};
use reqwest::Method;
use serde_json::{json, Value};

async fn scrape(s: &TestServer) -> String {
    let a = s
        .send(Method::GET, "/metrics", None, None, Vec::new())
        .await;
    assert_eq!(a.status, 200);
    String::from_utf8(a.body).unwrap()
}

/// The value of the series `series` (name and labels exactly as exposed), if present.
fn value(metrics: &str, series: &str) -> Option<f64> {
    metrics.lines().find_map(|l| {
        l.strip_prefix(series)
            .and_then(|rest| rest.strip_prefix(' '))
            .map(|v| v.parse().unwrap())
    })
}

fn jobs_with(metrics: &str, status: &str) -> f64 {
    value(metrics, &format!("hilt_jobs{{status=\"{status}\"}}"))
        .unwrap_or_else(|| panic!("no hilt_jobs series for {status}: {metrics}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_follow_jobs_by_status_their_durations_training_speed_and_open_sessions() {
    let s = common::start().await;
    let dataset = s.bubblesort_dataset().await;
    assert_eq!(
        s.upload_ndjson(dataset, &short_demos(8, 1)).await.status,
        201
    );
    let m = scrape(&s).await;
    for status in ["queued", "running", "succeeded", "failed", "cancelled"] {
        assert_eq!(jobs_with(&m, status), 0.0);
    }
    assert!(!m.contains("hilt_job_duration_seconds_count"), "{m}");

    // A long job, watched while it trains, then cancelled.
    let long = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": dataset, "algorithm": "bc-mlp",
                    "config": {"steps": 50_000_000, "seed": 1}}),
        )
        .await
        .json()["id"]
        .as_i64()
        .unwrap();
    s.wait_job(long, Duration::from_secs(60), |j| j.progress.step > 0)
        .await;
    let m = scrape(&s).await;
    assert_eq!(jobs_with(&m, "running"), 1.0);
    let speed = value(
        &m,
        &format!("hilt_job_training_traces_per_second{{job=\"{long}\"}}"),
    )
    .unwrap_or_else(|| panic!("no training speed for job {long}: {m}"));
    assert!(speed > 0.0, "{m}");
    assert_eq!(
        s.post(&format!("/v1/jobs/{long}/cancel"), &json!({}))
            .await
            .status,
        202
    );
    s.wait_job(long, Duration::from_secs(60), is_terminal).await;
    let m = scrape(&s).await;
    assert_eq!(jobs_with(&m, "cancelled"), 1.0);
    assert_eq!(jobs_with(&m, "running"), 0.0);
    assert!(
        !m.contains(&format!(
            "hilt_job_training_traces_per_second{{job=\"{long}\"}}"
        )),
        "an ended job has no training speed: {m}"
    );
    assert_eq!(
        value(&m, "hilt_job_duration_seconds_count{status=\"cancelled\"}"),
        Some(1.0),
        "{m}"
    );

    // A short job that succeeds, and a session on its policy.
    let short = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": dataset, "algorithm": "bc-mlp",
                    "config": {"steps": 40, "seed": 1}}),
        )
        .await
        .json()["id"]
        .as_i64()
        .unwrap();
    let job = s
        .wait_job(short, Duration::from_secs(60), is_terminal)
        .await;
    assert_eq!(
        job.status,
        hilt::store::jobs::JobStatus::Succeeded,
        "{job:?}"
    );
    let m = scrape(&s).await;
    assert_eq!(jobs_with(&m, "succeeded"), 1.0);
    let count = value(&m, "hilt_job_duration_seconds_count{status=\"succeeded\"}");
    assert_eq!(count, Some(1.0), "{m}");
    let sum = value(&m, "hilt_job_duration_seconds_sum{status=\"succeeded\"}").unwrap();
    assert!(sum > 0.0 && sum < 60.0, "{m}");
    assert_eq!(
        value(
            &m,
            "hilt_job_duration_seconds_bucket{le=\"+Inf\",status=\"succeeded\"}"
        ),
        Some(1.0)
    );

    assert_eq!(value(&m, "hilt_sessions_open"), Some(0.0));
    let session = s
        .post(
            &format!("/v1/policies/{}/sessions", job.policy_id.unwrap()),
            &json!({"task": [2]}),
        )
        .await;
    assert_eq!(session.status, 201);
    let sid = session.json()["id"].as_str().unwrap().to_string();
    assert_eq!(value(&scrape(&s).await, "hilt_sessions_open"), Some(1.0));
    assert_eq!(s.delete(&format!("/v1/sessions/{sid}")).await.status, 204);
    let m = scrape(&s).await;
    assert_eq!(value(&m, "hilt_sessions_open"), Some(0.0));

    // Latency by route template, not by path.
    let polls = value(
        &m,
        "hilt_http_request_duration_seconds_count{route=\"/v1/jobs/{id}\",method=\"GET\"}",
    )
    .unwrap();
    assert!(polls >= 2.0, "{m}");
    assert!(!m.contains(&format!("route=\"/v1/sessions/{sid}\"")), "{m}");
    s.stop().await;
}

#[tokio::test]
async fn every_answer_carries_the_clients_request_id_or_one_the_server_made() {
    let s = common::start().await;
    let with = |id: &'static str, path: &'static str| {
        let req = s
            .http
            .get(format!("{}{path}", s.url))
            .header("x-request-id", id);
        async move { req.send().await.unwrap() }
    };
    let echoed = with("client-42.a:b_c", "/healthz").await;
    assert_eq!(echoed.headers()["x-request-id"], "client-42.a:b_c");
    // Refused and unrouted requests carry it too.
    let refused = with("refused-1", "/v1/datasets").await;
    assert_eq!(refused.status(), 401);
    assert_eq!(refused.headers()["x-request-id"], "refused-1");
    assert_eq!(
        with("nowhere-1", "/no/such/route").await.headers()["x-request-id"],
        "nowhere-1"
    );

    let made = |res: &reqwest::Response| {
        let id = res.headers()["x-request-id"].to_str().unwrap().to_string();
        assert_eq!(id.len(), 32, "{id}");
        assert!(id.bytes().all(|b| b.is_ascii_hexdigit()), "{id}");
        id
    };
    let a = made(
        &s.http
            .get(format!("{}/healthz", s.url))
            .send()
            .await
            .unwrap(),
    );
    let b = made(
        &s.http
            .get(format!("{}/healthz", s.url))
            .send()
            .await
            .unwrap(),
    );
    assert_ne!(a, b);
    // An id with odd characters or too long is replaced, not echoed into logs and answers.
    made(&with("two words", "/healthz").await);
    made(&with(Box::leak("x".repeat(129).into_boxed_str()), "/healthz").await);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_request_log_names_each_request_by_its_id_without_tokens_or_paths() {
    let dir = tempfile::tempdir().unwrap();
    let hilt = child::Hilt::start(dir.path(), 1, &[("HILT_LOG_FORMAT", "json")]);
    let dataset = hilt.dataset().await;
    let res = hilt
        .http
        .get(format!("{}/v1/datasets/{dataset}", hilt.url))
        .bearer_auth(child::ADMIN)
        .header("x-request-id", "log-check-1")
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    let secret_session = "0123456789abcdef-not-a-session";
    let gone = hilt
        .http
        .delete(format!("{}/v1/sessions/{secret_session}", hilt.url))
        .bearer_auth(child::ADMIN)
        .header("x-request-id", "log-check-2")
        .send()
        .await
        .unwrap();
    assert_eq!(gone.status(), 404);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (_, log) = hilt.terminate_keep_log();

    let line = |id: &str| -> Value {
        let found = log
            .iter()
            .find(|l| l.contains(id) && l.contains("answered"))
            .unwrap_or_else(|| panic!("no log line for {id}: {log:#?}"));
        serde_json::from_str(found).unwrap_or_else(|e| panic!("not JSON ({e}): {found}"))
    };
    let one = line("log-check-1");
    assert_eq!(one["fields"]["status"], 200, "{one}");
    assert!(one["fields"]["latency_ms"].as_f64().unwrap() >= 0.0);
    assert_eq!(one["span"]["request_id"], "log-check-1", "{one}");
    assert_eq!(one["span"]["method"], "GET");
    assert_eq!(one["span"]["route"], "/v1/datasets/{id}");
    let two = line("log-check-2");
    assert_eq!(two["fields"]["status"], 404);
    assert_eq!(two["span"]["route"], "/v1/sessions/{id}");

    let all = log.join("\n");
    assert!(!all.contains(child::ADMIN), "the token was logged");
    assert!(!all.contains(secret_session), "a session id was logged");
}

#[tokio::test]
async fn readyz_reports_the_database_and_the_workers() {
    let s = common::start_with(|c| c.workers = 2).await;
    let a = s.send(Method::GET, "/readyz", None, None, Vec::new()).await;
    assert_eq!(a.status, 200);
    assert_eq!(
        a.json(),
        json!({"status": "ready", "database": "ok", "workers": {"configured": 2, "alive": 2}})
    );
    s.stop().await;

    // A server that runs no workers (an API-only process) is ready on its database alone.
    let s = common::start_with(|c| c.workers = 0).await;
    let a = s.send(Method::GET, "/readyz", None, None, Vec::new()).await;
    assert_eq!(a.status, 200);
    assert_eq!(a.json()["workers"], json!({"configured": 0, "alive": 0}));
    s.stop().await;
}
