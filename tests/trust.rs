//! Trust: bad input cannot hurt the service (property tests of trace parsing, malformed and
//! oversized HTTP bodies), people without the right token are kept out of every route class,
//! load and time limits answer 429/503, failing jobs are retried with backoff and then fail
//! with their reason, and the data directory is private.

mod common;

use std::time::{Duration, Instant};

use common::{is_terminal, start, start_with, valid_trace, TestServer, ADMIN};
use hilt::domain::{Trace, TraceSpec};
use hilt::envs::bubblesort;
use hilt::store::jobs as q;
use proptest::prelude::*;
use reqwest::Method;
use serde_json::{json, Value};

// ---------------------------------------------------------------------------------------------
// Property tests of trace parsing and validation.

/// Arbitrary JSON, nested a few levels, with huge and tiny numbers among the leaves.
fn arb_json() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::from),
        any::<i64>().prop_map(Value::from),
        any::<f64>()
            .prop_filter("JSON numbers are finite", |f| f.is_finite())
            .prop_map(Value::from),
        prop_oneof![Just(1e300), Just(-1e300), Just(3.5e38), Just(1e-320)].prop_map(Value::from),
        "[a-z_]{0,12}".prop_map(Value::from),
    ];
    leaf.prop_recursive(6, 64, 8, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..8).prop_map(Value::from),
            prop::collection::btree_map(
                prop_oneof![
                    Just("task".to_string()),
                    Just("steps".to_string()),
                    Just("observation".to_string()),
                    Just("action".to_string()),
                    Just("annotation".to_string()),
                    "[a-z]{1,8}"
                ],
                inner,
                0..6
            )
            .prop_map(|m| Value::Object(m.into_iter().collect())),
        ]
    })
}

/// Parses JSON as the upload does: into a TraceSpec (with the failing path), then validates.
fn parse(value: &Value) -> Result<Trace, String> {
    let spec: TraceSpec = serde_path_to_error::deserialize(value).map_err(|e| {
        let pointer = hilt::http::error::pointer_of(e.path());
        assert!(
            pointer.is_empty() || pointer.starts_with('/'),
            "a decode error names a JSON pointer: {pointer:?}"
        );
        pointer
    })?;
    Trace::parse(spec, &bubblesort::schema()).map_err(|e| {
        assert!(
            e.pointer.starts_with('/'),
            "a validation error names a JSON pointer: {e:?}"
        );
        e.pointer
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_json_never_panics_the_trace_parser_and_every_error_names_where(v in arb_json()) {
        let _ = parse(&v);
        // Wrapped as a trace, too, so that validation (not only decoding) is reached.
        let _ = parse(&json!({"task": [3.0], "steps": [{"observation": v, "action": null}]}));
    }

    #[test]
    fn a_wrong_observation_length_is_reported_at_its_step(
        seed in 0u64..1000, step_pick in any::<prop::sample::Index>(), len in 0usize..64,
    ) {
        prop_assume!(len != 22);
        let mut v = valid_trace(seed);
        let steps = v["steps"].as_array().unwrap().len();
        let k = step_pick.index(steps);
        v["steps"][k]["observation"] = json!(vec![0.0; len]);
        prop_assert_eq!(parse(&v).unwrap_err(), format!("/steps/{k}/observation"));
    }

    #[test]
    fn a_number_out_of_f32_range_is_reported_at_its_observation(
        seed in 0u64..1000, step_pick in any::<prop::sample::Index>(), at in 0usize..22,
        huge in prop_oneof![Just(1e39), Just(-1e300), Just(f64::MAX)],
    ) {
        let mut v = valid_trace(seed);
        let steps = v["steps"].as_array().unwrap().len();
        let k = step_pick.index(steps);
        v["steps"][k]["observation"][at] = json!(huge);
        let pointer = parse(&v).unwrap_err();
        prop_assert!(pointer.starts_with(&format!("/steps/{k}/observation")), "{}", pointer);
    }

    #[test]
    fn an_unknown_action_or_an_early_termination_is_reported_at_its_step(
        seed in 0u64..1000, step_pick in any::<prop::sample::Index>(), name in "[a-z]{1,10}",
    ) {
        prop_assume!(bubblesort::schema().action_id(&name).is_none());
        let mut v = valid_trace(seed);
        let steps = v["steps"].as_array().unwrap().len();
        let k = step_pick.index(steps - 1);
        let mut unknown = v.clone();
        unknown["steps"][k]["action"] = json!(name);
        prop_assert_eq!(parse(&unknown).unwrap_err(), format!("/steps/{k}/action"));
        v["steps"][k]["action"] = Value::Null;
        prop_assert_eq!(parse(&v).unwrap_err(), format!("/steps/{k}/action"));
    }

    #[test]
    fn an_unknown_field_anywhere_in_a_trace_is_refused(
        seed in 0u64..1000, field in "[a-z]{1,10}", in_step in any::<bool>(),
    ) {
        prop_assume!(!["task", "steps", "annotation", "observation", "action", "arg"]
            .contains(&field.as_str()));
        let mut v = valid_trace(seed);
        if in_step {
            v["steps"][0][&field] = json!(1);
        } else {
            v[&field] = json!(1);
        }
        prop_assert!(parse(&v).is_err());
    }

    #[test]
    fn a_valid_trace_round_trips_through_json(seed in 0u64..10_000) {
        let v = valid_trace(seed);
        let t = parse(&v).unwrap();
        prop_assert_eq!(serde_json::to_value(t.to_spec(&bubblesort::schema())).unwrap(), v);
    }
}

// ---------------------------------------------------------------------------------------------
// Bad input over HTTP.

fn ndjson(values: &[Value]) -> Vec<u8> {
    let mut out = Vec::new();
    for v in values {
        serde_json::to_writer(&mut out, v).unwrap();
        out.push(b'\n');
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ndjson_with_one_broken_line_is_refused_whole_naming_the_line_and_trace() {
    let s = start().await;
    let ds = s.bubblesort_dataset().await;
    let mut cases = 0;
    for seed in 0..40u64 {
        let traces: Vec<Value> = (0..5).map(|i| valid_trace(seed * 10 + i)).collect();
        let k = (seed % 5) as usize;
        let mut lines: Vec<Vec<u8>> = traces
            .iter()
            .map(|t| serde_json::to_vec(t).unwrap())
            .collect();
        // Break line k: cut it short, or put garbage in it.
        let cut = 1 + (seed as usize * 37) % (lines[k].len() - 1);
        match seed % 3 {
            0 => lines[k].truncate(cut),
            1 => lines[k]
                .splice(cut..cut, b"\x00}{".iter().copied())
                .for_each(drop),
            _ => lines[k] = b"[[[[[[[[[[1]]]]]]]]]]".to_vec(),
        }
        let body = lines.join(&b'\n');
        let a = s.upload(ds, "application/x-ndjson", body).await;
        let status = a.status.as_u16();
        assert!(status == 400 || status == 422, "{a:?}");
        let p = a.problem(status);
        assert_eq!(p["line"], k + 1, "{p}");
        assert!(
            p["pointer"]
                .as_str()
                .is_some_and(|ptr| ptr.starts_with(&format!("/traces/{k}"))),
            "{p}"
        );
        cases += 1;
    }
    assert_eq!(
        s.trace_count(ds).await,
        0,
        "nothing of a refused upload is kept"
    );
    eprintln!("bad input: {cases} broken NDJSON uploads refused whole");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deeply_nested_and_malformed_json_bodies_are_400s_not_crashes() {
    let s = start().await;
    let ds = s.bubblesort_dataset().await;
    let deep = |n: usize| format!("{}1{}", "[".repeat(n), "]".repeat(n)).into_bytes();
    let deep_traces = format!(
        r#"{{"traces":{}}}"#,
        String::from_utf8(deep(100_000)).unwrap()
    );
    for (ct, body) in [
        ("application/json", deep(100_000)),
        ("application/json", deep_traces.into_bytes()),
        ("application/x-ndjson", deep(100_000)),
        ("application/json", b"{\"traces\": [".to_vec()),
        ("application/json", b"\xff\xfe\x00".to_vec()),
        ("application/json", b"".to_vec()),
        (
            "application/json",
            br#"{"traces": [], "extra": 1}"#.to_vec(),
        ),
    ] {
        let a = s.upload(ds, ct, body).await;
        assert!(a.status.is_client_error(), "{a:?}");
        a.problem(a.status.as_u16());
    }
    for body in [
        deep(100_000),
        b"{\"name\": \"x\", ".to_vec(),
        b"null".to_vec(),
    ] {
        let a = s
            .send(
                Method::POST,
                "/v1/datasets",
                Some(ADMIN),
                Some("application/json"),
                body,
            )
            .await;
        assert!(a.status.is_client_error(), "{a:?}");
        a.problem(a.status.as_u16());
    }
    // The server is still fine.
    assert_eq!(s.get("/readyz").await.status, 200);
    s.stop().await;
}

/// Sends an oversized body until its answer is read, and checks it is a 413 problem. The server
/// answers before reading the body and closes the connection, so the client may meet the reset
/// before the answer (a race in the TCP stacks, not in the server): a transport error is tried
/// again, a wrong answer is not.
async fn refused_as_too_large(
    s: &TestServer,
    path: &str,
    content_type: &str,
    body: impl Fn() -> reqwest::Body,
) {
    for _ in 0..20 {
        let sent = s
            .http
            .post(format!("{}{path}", s.url))
            .bearer_auth(ADMIN)
            .header("content-type", content_type)
            .body(body())
            .send()
            .await;
        let Ok(res) = sent else { continue };
        let status = res.status();
        let media = res.headers()["content-type"].to_str().unwrap().to_string();
        let Ok(bytes) = res.bytes().await else {
            continue;
        };
        assert_eq!(status, 413, "{}", String::from_utf8_lossy(&bytes));
        assert_eq!(media, "application/problem+json");
        let p: Value = serde_json::from_slice(&bytes).unwrap();
        assert_eq!(p["status"], 413);
        return;
    }
    panic!("no answer to an oversized POST {path} could be read in 20 tries");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_bodies_are_413_and_wrong_content_types_are_415() {
    let s = start_with(|c| {
        c.max_upload_bytes = 64 * 1024;
        c.max_json_bytes = 4 * 1024;
    })
    .await;
    let ds = s.bubblesort_dataset().await;
    let big = ndjson(&(0..40).map(valid_trace).collect::<Vec<_>>());
    assert!(big.len() > 64 * 1024);
    // With a Content-Length…
    let traces_path = format!("/v1/datasets/{ds}/traces");
    refused_as_too_large(&s, &traces_path, "application/x-ndjson", || {
        reqwest::Body::from(big.clone())
    })
    .await;
    // …and streamed without one.
    refused_as_too_large(&s, &traces_path, "application/x-ndjson", || {
        let chunks: Vec<Result<Vec<u8>, std::io::Error>> =
            big.chunks(4096).map(|c| Ok(c.to_vec())).collect();
        reqwest::Body::wrap_stream(futures::stream::iter(chunks))
    })
    .await;
    // A JSON body of another route past its own, smaller limit.
    let name = "x".repeat(8 * 1024);
    let dataset = serde_json::to_vec(&json!({"name": name, "preset": "bubblesort"})).unwrap();
    refused_as_too_large(&s, "/v1/datasets", "application/json", || {
        reqwest::Body::from(dataset.clone())
    })
    .await;
    // Wrong content types.
    let one = ndjson(&[valid_trace(1)]);
    for ct in [
        "text/plain",
        "application/xml",
        "multipart/form-data; boundary=x",
    ] {
        s.upload(ds, ct, one.clone()).await.problem(415);
    }
    s.send(
        Method::POST,
        "/v1/datasets",
        Some(ADMIN),
        Some("text/plain"),
        b"{}".to_vec(),
    )
    .await
    .problem(415);
    s.send(
        Method::POST,
        "/v1/datasets",
        Some(ADMIN),
        None,
        b"{}".to_vec(),
    )
    .await
    .problem(415);
    assert_eq!(s.trace_count(ds).await, 0);
    // Within the limits the same upload goes in.
    assert_eq!(s.upload(ds, "application/x-ndjson", one).await.status, 201);
    s.stop().await;
}

// ---------------------------------------------------------------------------------------------
// Authentication and scopes, for every route the server serves.

/// A concrete path for a route pattern (ids of things that exist where it matters).
fn concrete(path: &str) -> String {
    path.replace("{id}", "1")
        .replace("{module}", &format!("{}.js", hilt::envs::names()[0]))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_protected_route_answers_401_without_a_valid_token_and_403_below_its_scope() {
    use hilt::store::tokens::Scope;
    let s = start().await;
    let ds = s.bubblesort_dataset().await;
    assert_eq!(ds, 1);
    let read = s.token("read").await.0;
    let write = s.token("write").await.0;
    let (mut unauthorized, mut forbidden) = (0, 0);
    let mut classes = std::collections::BTreeSet::new();
    for (method, pattern) in hilt::http::served_routes() {
        let path = concrete(pattern);
        let Some(needed) = hilt::http::required_scope(&method, pattern) else {
            let a = s.send(method.clone(), &path, None, None, Vec::new()).await;
            assert_eq!(a.status, 200, "{method} {pattern} is public");
            classes.insert("public".to_string());
            continue;
        };
        classes.insert(needed.to_string());
        let body = || b"{}".to_vec();
        for bad in [
            None,
            Some("hilt_nosuchid_secret"),
            Some("not-the-admin-token"),
        ] {
            let a = s
                .send(method.clone(), &path, bad, Some("application/json"), body())
                .await;
            a.problem(401);
            assert!(
                a.headers.contains_key("www-authenticate"),
                "{method} {pattern}"
            );
            unauthorized += 1;
        }
        // A malformed Authorization header.
        let res = s
            .http
            .request(method.clone(), format!("{}{path}", s.url))
            .header("authorization", format!("Basic {ADMIN}"))
            .send()
            .await
            .unwrap();
        assert_eq!(res.status(), 401, "{method} {pattern}");
        for (tok, scope) in [(&read, Scope::Read), (&write, Scope::Write)] {
            if scope >= needed {
                continue;
            }
            let a = s
                .send(
                    method.clone(),
                    &path,
                    Some(tok),
                    Some("application/json"),
                    body(),
                )
                .await;
            let p = a.problem(403);
            assert_eq!(p["required_scope"], json!(needed), "{method} {pattern}");
            forbidden += 1;
        }
    }
    assert_eq!(
        classes.into_iter().collect::<Vec<_>>(),
        ["admin", "public", "read", "write"],
        "every route class was tried"
    );
    assert!(unauthorized > 0 && forbidden > 0);
    eprintln!("security: {unauthorized} requests answered 401, {forbidden} answered 403");
    s.stop().await;
}

// ---------------------------------------------------------------------------------------------
// Load and time limits.

/// The answer to come, and the sender that feeds the body (dropping it ends the body).
type Stalled = (
    tokio::task::JoinHandle<reqwest::Result<reqwest::Response>>,
    tokio::sync::mpsc::Sender<Result<Vec<u8>, std::io::Error>>,
);

/// An upload whose body never ends until the sender is dropped.
fn stalled_upload(s: &TestServer, ds: i64) -> Stalled {
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let req = s
        .http
        .post(format!("{}/v1/datasets/{ds}/traces", s.url))
        .bearer_auth(ADMIN)
        .header("content-type", "application/x-ndjson")
        .body(reqwest::Body::wrap_stream(futures::stream::unfold(
            rx,
            |mut rx| async move { rx.recv().await.map(|chunk| (chunk, rx)) },
        )));
    (tokio::spawn(req.send()), tx)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn past_the_in_flight_limit_requests_get_429_with_retry_after_and_health_still_answers() {
    let s = start_with(|c| c.max_in_flight = 2).await;
    let ds = s.bubblesort_dataset().await;
    // Two uploads whose bodies never end take both permits (one after the other, so that
    // neither is itself refused).
    let (a, tx_a) = stalled_upload(&s, ds);
    tx_a.send(Ok(b"\n".to_vec())).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (b, tx_b) = stalled_upload(&s, ds);
    tx_b.send(Ok(b"\n".to_vec())).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(
        !a.is_finished() && !b.is_finished(),
        "the uploads are in flight"
    );
    let refused = s.get("/v1/datasets").await;
    refused.problem(429);
    assert_eq!(refused.headers["retry-after"], "1");
    assert_eq!(s.get("/v1/jobs").await.status, 429);
    assert_eq!(s.get("/healthz").await.status, 200);
    assert_eq!(s.get("/metrics").await.status, 200);
    drop((tx_a, tx_b));
    for h in [a, b] {
        let res = h.await.unwrap().unwrap();
        // Blank lines only: no traces, which is a 422.
        assert!(res.status().is_client_error());
    }
    assert_eq!(s.get("/v1/datasets").await.status, 200);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_that_stalls_past_the_time_limit_is_answered_503_and_frees_its_slot() {
    let s = start_with(|c| {
        c.request_timeout = Duration::from_secs(1);
        c.max_in_flight = 1;
    })
    .await;
    let ds = s.bubblesort_dataset().await;
    let (h, tx) = stalled_upload(&s, ds);
    tx.send(Ok(b"\n".to_vec())).await.unwrap();
    let started = Instant::now();
    let res = h.await.unwrap().unwrap();
    assert_eq!(res.status(), 503);
    assert!(started.elapsed() >= Duration::from_millis(900));
    assert!(started.elapsed() < Duration::from_secs(10));
    drop(tx);
    assert_eq!(s.get("/v1/datasets").await.status, 200);
    s.stop().await;
}

// ---------------------------------------------------------------------------------------------
// Retries.

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_whose_worker_died_is_retried_after_the_backoff_and_a_corrupt_checkpoint_fails_it_at_once(
) {
    let s = start_with(|c| {
        c.max_attempts = 3;
        c.retry_backoff = Duration::from_millis(300);
    })
    .await;
    let ds = s.bubblesort_dataset().await;
    assert_eq!(
        s.upload_ndjson(ds, &common::short_demos(3, 4)).await.status,
        201
    );
    // A job whose first worker died after writing a corrupt checkpoint: every attempt that
    // resumes from it fails.
    let db = s.open_db().await;
    let mut tx = db.write().await.unwrap();
    let config = serde_json::to_string(&hilt::learn::TrainConfig {
        steps: 50,
        ..Default::default()
    })
    .unwrap();
    let hierarchy = serde_json::to_string(&bubblesort::hierarchy_spec()).unwrap();
    let job = q::insert(
        &mut *tx,
        &q::NewJob {
            dataset_id: ds,
            algorithm: "hvil",
            hierarchy_json: Some(&hierarchy),
            config_json: &config,
            max_attempts: 3,
            warm_start_policy_id: None,
        },
    )
    .await
    .unwrap();
    let claimed = q::claim(&mut *tx, db.backend, "dead-worker", 200)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(claimed.id, job.id);
    assert!(
        q::save_checkpoint(&mut *tx, job.id, 1, 20, b"not a checkpoint")
            .await
            .unwrap()
    );
    tx.commit().await.unwrap();

    let done = s
        .wait_job(job.id, Duration::from_secs(60), is_terminal)
        .await;
    eprintln!("{done:?}");
    assert_eq!(done.status, q::JobStatus::Failed, "{done:?}");
    // The dead worker's attempt is retried after the backoff; a checkpoint that cannot be read
    // fails every resume alike, so the attempt that reads it fails the job at once, with the
    // reason (deterministic failures are not retried).
    let error = done.error.as_deref().unwrap();
    assert!(error.starts_with("attempt 2: "), "{error}");
    assert!(error.contains("checkpoint"), "{error}");
    let attempts = done.attempts.as_deref().unwrap();
    let outcomes: Vec<&str> = attempts
        .iter()
        .map(|a| a.outcome.as_deref().unwrap())
        .collect();
    assert_eq!(outcomes, ["retried", "failed"]);
    assert!(attempts[0]
        .error
        .as_deref()
        .unwrap()
        .contains("lease expired"));
    assert_eq!(attempts[1].resumed_from_step, Some(20));
    // The retry waited the backoff: 300 ms after the first failure.
    let rows = q::attempts(&db.reader, job.id).await.unwrap();
    let gap = |i: usize| rows[i + 1].started_at - rows[i].ended_at.unwrap();
    assert!(gap(0) >= 300, "{rows:?}");
    assert!(done.policy_id.is_none());
    db.close().await;
    s.stop().await;
}

// ---------------------------------------------------------------------------------------------
// Files at rest.

#[cfg(unix)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_data_dir_is_private_and_the_generated_admin_token_file_is_owner_only() {
    use std::os::unix::fs::PermissionsExt;
    let parent = tempfile::tempdir().unwrap();
    let dir = parent.path().join("data");
    let mut config = hilt::config::Config::for_data_dir(&dir);
    // On the PostgreSQL run the directory holds no database, yet it is made all the same.
    config.database = common::pg::location(&dir);
    config.admin_token = None;
    let server = hilt::http::server::start(config).await.unwrap();
    let mode = |p: &std::path::Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode(&dir), 0o700);
    assert_eq!(mode(&dir.join("admin-token")), 0o600);
    if common::pg::server().is_some() {
        assert!(!dir.join(hilt::store::DB_FILE).exists());
        server.shutdown().await.unwrap();
        return;
    }
    assert_eq!(mode(&dir.join(hilt::store::DB_FILE)), 0o600);
    let token = std::fs::read_to_string(dir.join("admin-token")).unwrap();
    // The file holds the token itself; the database holds only its hash.
    let db = std::fs::read(dir.join(hilt::store::DB_FILE)).unwrap();
    let wal = std::fs::read(dir.join(format!("{}-wal", hilt::store::DB_FILE))).unwrap_or_default();
    let secret = token.trim().rsplit('_').next().unwrap().as_bytes();
    for bytes in [&db, &wal] {
        assert!(
            !bytes.windows(secret.len()).any(|w| w == secret),
            "the token's secret is stored in clear"
        );
    }
    server.shutdown().await.unwrap();
}
