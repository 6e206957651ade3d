//! Hardening, probed as an adversarial token-holder would, each probe against the release
//! binary (`hilt serve` as a child process on a real port, see `common/child.rs`): training
//! that cannot take serving down (a panic fails its job at once; the probe of a worker process
//! that dies is `crash.rs`'s last), every training parameter checked at submit, strict parsing
//! (one trace a line, nothing after a JSON body, objects where the spec says objects, short
//! echoes in errors), connection limits (header-read timeout, connection cap, problem+json on
//! the statuses hyper itself answers, 405 with `Allow`), revocation that holds (event streams
//! and sessions of a revoked token end within the bound; the bootstrap token's revocation
//! survives a restart; a short `HILT_ADMIN_TOKEN` refuses to start), and the smaller items
//! (sessions bound to their token, a session past its step limit is done, the history event
//! first, `max_traces: 0`, a locked database is 503 with `Retry-After`).

mod common;

use std::time::{Duration, Instant};

use common::child::Binary;
use common::{is_terminal, valid_trace, Http, ADMIN};
use hilt::envs::bubblesort;
use hilt::store::jobs::JobStatus;
use reqwest::Method;
use serde_json::{json, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// `hilt serve` with no training workers, and these flags.
fn serve(args: &[&str]) -> Binary {
    Binary::start(0, args, &[])
}

fn trace_json(seed: u64) -> String {
    valid_trace(seed).to_string()
}

/// A bc-mlp policy trained for a few steps on short demos: (dataset, policy).
async fn quick_policy(s: &Http) -> (i64, i64) {
    let ds = s.bubblesort_dataset().await;
    assert_eq!(
        s.upload_ndjson(ds, &common::short_demos(8, 1)).await.status,
        201
    );
    let a = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": ds, "algorithm": "bc-mlp", "config": {"steps": 20, "seed": 1}}),
        )
        .await;
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let id = a.json()["id"].as_i64().unwrap();
    let job = s.wait_job(id, Duration::from_secs(120), is_terminal).await;
    (ds, job.policy_id.expect("the job made a policy"))
}

/// Opens a session of `policy` with `token`; returns its id.
async fn open_session(s: &Http, policy: i64, token: &str) -> String {
    let task = bubblesort::Env::new(vec![2, 1]).task();
    let a = s
        .post_raw(
            &format!("/v1/policies/{policy}/sessions"),
            token,
            &json!({ "task": task }).to_string(),
        )
        .await;
    assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
    a.json()["id"].as_str().unwrap().to_string()
}

/// Sends raw bytes on a fresh connection and reads the whole answer (the server closes).
async fn raw(s: &Http, request: &[u8]) -> (u16, String, Vec<u8>) {
    let mut sock = tokio::net::TcpStream::connect(s.addr()).await.unwrap();
    let _ = sock.write_all(request).await;
    let mut out = Vec::new();
    let _ = tokio::time::timeout(Duration::from_secs(10), sock.read_to_end(&mut out)).await;
    let text = String::from_utf8_lossy(&out).to_string();
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    let status = head
        .split(' ')
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    (status, head.to_ascii_lowercase(), body.as_bytes().to_vec())
}

fn assert_problem(status: u16, head: &str, body: &[u8], want: u16) -> Value {
    assert_eq!(status, want, "{head}");
    assert!(
        head.contains("content-type: application/problem+json"),
        "{head}"
    );
    let p: Value = serde_json::from_slice(body).unwrap();
    assert_eq!(p["status"], want);
    assert!(p["detail"].as_str().is_some_and(|d| !d.is_empty()));
    p
}

// ---------------------------------------------------------------------------------------------
// Training cannot take serving down; every training parameter is checked at submit.

#[tokio::test]
async fn a_panic_in_training_fails_its_job_at_once_with_the_message_and_no_backtrace() {
    // Backtraces on in the server and its worker process: the job's error must hold none.
    let s = Binary::start(
        1,
        &[],
        &[("HILT_FAULT_PANIC_AT_STEP", "3"), ("RUST_BACKTRACE", "1")],
    );
    let ds = s.bubblesort_dataset().await;
    assert_eq!(
        s.upload_ndjson(ds, &common::short_demos(4, 1)).await.status,
        201
    );
    let a = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": ds, "algorithm": "bc-mlp", "config": {"steps": 20}}),
        )
        .await;
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let id = a.json()["id"].as_i64().unwrap();
    let started = Instant::now();
    let done = s.wait_job(id, Duration::from_secs(120), is_terminal).await;
    let took = started.elapsed();
    assert_eq!(done.status, JobStatus::Failed, "{done:?}");
    assert_eq!(done.attempt, 1, "failed at once, not retried: {done:?}");
    assert!(done.retry_at.is_none());
    let error = done.error.unwrap();
    // The first progress report at or past step 3.
    assert!(
        error.starts_with(
            "attempt 1: training panicked (not retried: it would panic again): \
             fault injection: training panics at step "
        ),
        "{error}"
    );
    assert!(
        !error.contains("backtrace") && !error.contains('\n'),
        "{error}"
    );
    // The panic unwound its training thread, not the worker process.
    assert_eq!(s.hilt.logged("worker process died"), 0);
    assert_eq!(s.get("/healthz").await.status, 200);
    eprintln!("a panic in training: the job failed on attempt 1 after {took:?}: {error}");
    s.stop();
}

/// One NDJSON trace of `steps` steps (the last one terminates) on the schema of
/// [`flat_dataset`]: one observation value, actions `left` and `right`.
fn long_trace(steps: usize) -> String {
    let steps: Vec<Value> = (0..steps)
        .map(|t| {
            let action = if t + 1 == steps {
                Value::Null
            } else {
                json!(["left", "right"][t % 2])
            };
            json!({"observation": [(t % 7) as f32], "action": action})
        })
        .collect();
    json!({"steps": steps}).to_string()
}

/// A dataset of a small schema of its own, holding `traces` (NDJSON lines).
async fn flat_dataset(s: &Http, traces: &[String]) -> i64 {
    let a = s
        .post(
            "/v1/datasets",
            &json!({"name": "flat", "observation_dim": 1, "actions": ["left", "right"]}),
        )
        .await;
    assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
    let ds = a.json()["id"].as_i64().unwrap();
    let up = s
        .upload(ds, "application/x-ndjson", traces.join("\n").into_bytes())
        .await;
    assert_eq!(up.status, 201, "{}", String::from_utf8_lossy(&up.body));
    ds
}

#[tokio::test]
async fn every_training_parameter_and_the_memory_a_job_needs_are_checked_at_submit() {
    let s = serve(&[]);
    let ds = s.bubblesort_dataset().await;
    assert_eq!(
        s.upload_ndjson(ds, &common::short_demos(4, 1)).await.status,
        201
    );
    let at = |algorithm: &str, config: Value| {
        let body = json!({"dataset_id": ds, "algorithm": algorithm, "preset": "bubblesort",
                          "config": config});
        let s = &s;
        async move { s.post("/v1/jobs", &body).await.problem(422) }
    };
    // Each probe of the hardening issue, and its pointer.
    let probes = [
        ("hvil", json!({"batch_size": 1025}), "/config/batch_size"),
        ("hvil", json!({"batch_size": 4096}), "/config/batch_size"),
        (
            "hvil",
            json!({"validation_split": 0.91}),
            "/config/validation_split",
        ),
        (
            "hvil",
            json!({"validation_split": 0.99}),
            "/config/validation_split",
        ),
        ("hvil", json!({"model": []}), "/config/model"),
        ("hvil", json!({"model": "big"}), "/config/model"),
        (
            "hvil",
            json!({"model": {"php_hiden": 8}}),
            "/config/model/php_hiden",
        ),
        (
            "hvil",
            json!({"model": {"php_hidden": -3}}),
            "/config/model/php_hidden",
        ),
        (
            "hvil",
            json!({"model": {"php_hidden": 100_000_000}}),
            "/config/model/php_hidden",
        ),
        (
            "hvil",
            json!({"model": {"lstm_hidden": 4097}}),
            "/config/model/lstm_hidden",
        ),
        (
            "bc-lstm",
            json!({"model": {"layers": 17}}),
            "/config/model/layers",
        ),
        (
            "bc-lstm",
            json!({"model": {"hidden": 1_000_000}}),
            "/config/model/hidden",
        ),
        (
            "bc-mlp",
            json!({"model": {"hidden": 5000}}),
            "/config/model/hidden",
        ),
        (
            "hvil",
            json!({"learning_rate": 1e300}),
            "/config/learning_rate",
        ),
        ("hvil", json!({"learning_rate": 0}), "/config/learning_rate"),
        (
            "hvil",
            json!({"learning_rate": -0.1}),
            "/config/learning_rate",
        ),
        (
            "hvil",
            json!({"learning_rate": 1.5}),
            "/config/learning_rate",
        ),
    ];
    for (algorithm, config, pointer) in probes {
        let p = at(algorithm, config.clone()).await;
        assert_eq!(p["pointer"], pointer, "{algorithm} {config}: {p}");
    }
    // Widths within their caps whose parameters do not fit the worker's memory limit.
    let p = at("bc-lstm", json!({"model": {"hidden": 4096, "layers": 16}})).await;
    assert_eq!(p["pointer"], "/config/model/hidden", "{p}");
    assert!(
        p["detail"]
            .as_str()
            .unwrap()
            .contains("worker memory limit"),
        "{p}"
    );

    // A default bc-lstm job on one trace of 100,000 steps needs gigabytes of activations.
    let long = flat_dataset(&s, &[long_trace(100_000)]).await;
    let job = |algorithm: &str, config: Value| json!({"dataset_id": long, "algorithm": algorithm, "config": config});
    let p = s
        .post("/v1/jobs", &job("bc-lstm", json!({"steps": 2})))
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/config/batch_size", "{p}");
    assert!(
        p["detail"].as_str().unwrap().contains("at most 1 fits"),
        "{p}"
    );
    // A wider model does not fit even one copy of the trace.
    let wide = json!({"steps": 2, "batch_size": 1, "model": {"hidden": 256}});
    let p = s.post("/v1/jobs", &job("bc-lstm", wide)).await.problem(422);
    assert_eq!(p["pointer"], "/dataset_id", "{p}");
    assert!(
        p["detail"].as_str().unwrap().contains("100000 steps"),
        "{p}"
    );
    // A smaller model fits the same trace.
    let small =
        json!({"steps": 2, "batch_size": 1, "model": {"hidden": 16, "layers": 1, "mlp": 16}});
    assert_eq!(s.post("/v1/jobs", &job("bc-lstm", small)).await.status, 202);
    s.stop();
}

#[tokio::test]
async fn feedback_that_does_not_fit_a_later_jobs_hierarchy_refuses_that_job_at_submit() {
    let s = Binary::start(1, &[], &[]);
    let ds = s.bubblesort_dataset().await;
    assert_eq!(
        s.upload_ndjson(ds, &common::short_demos(4, 2)).await.status,
        201
    );
    let hvil = |extra: Value| {
        let mut body = json!({"dataset_id": ds, "algorithm": "hvil", "config": {"steps": 20}});
        body.as_object_mut()
            .unwrap()
            .extend(extra.as_object().unwrap().clone());
        body
    };
    let a = s
        .post("/v1/jobs", &hvil(json!({"preset": "bubblesort"})))
        .await;
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let job = s
        .wait_job(
            a.json()["id"].as_i64().unwrap(),
            Duration::from_secs(120),
            is_terminal,
        )
        .await;
    let policy = job.policy_id.expect("the job made a policy");
    // One step of a rollout, and the teacher's label of its second decision (the procedure
    // under the root: `bubble` or `resetptr`).
    let sid = open_session(&s, policy, ADMIN).await;
    let env = bubblesort::Env::new(vec![2, 1]);
    let step = s
        .post(
            &format!("/v1/sessions/{sid}/step"),
            &json!({"observation": env.observation()}),
        )
        .await
        .json();
    let choice = match step["stack"][1].as_str() {
        Some("bubble") => "bstep",
        Some("resetptr") => "lshift",
        other => panic!("the root calls a procedure: {other:?} in {step}"),
    };
    // Feedback is on finished rollouts: end this one where it stands.
    let f = s
        .post(&format!("/v1/sessions/{sid}/finish"), &json!({}))
        .await;
    assert_eq!(f.status, 200, "{}", String::from_utf8_lossy(&f.body));
    let feedback = json!({"dataset_id": ds, "round": 1, "kind": "full_labels",
                          "labels": [{"step": 0, "decision": 1, "choice": choice}]});
    let a = s
        .post(&format!("/v1/sessions/{sid}/feedback"), &feedback)
        .await;
    assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
    // A later job of a flat hierarchy (one procedure calling every action): the label of a
    // procedure it does not have cannot train it.
    let flat = json!({"hierarchy": {"root": "main", "procedures": [
        {"name": "main", "calls": bubblesort::ACTIONS}]}});
    let p = s.post("/v1/jobs", &hvil(flat)).await.problem(422);
    assert_eq!(p["pointer"], "/hierarchy", "{p}");
    assert!(
        p["detail"]
            .as_str()
            .unwrap()
            .contains("does not fit this hierarchy"),
        "{p}"
    );
    let listed = s.get("/v1/jobs").await.json();
    assert_eq!(
        listed["items"].as_array().unwrap().len(),
        1,
        "nothing queued"
    );
    s.stop();
}

// ---------------------------------------------------------------------------------------------
// Strict parsing.

#[tokio::test]
async fn an_ndjson_line_with_two_traces_or_trailing_garbage_is_refused_whole_naming_the_line() {
    let s = serve(&[]);
    let ds = s.bubblesort_dataset().await;
    let (t1, t2) = (trace_json(1), trace_json(2));
    for (second_line, what) in [
        (format!("{t1} {t2}"), "two traces on one line"),
        (format!("{t1} garbage"), "a trace and garbage"),
        (format!("{t1}{{}}"), "a trace and an empty object"),
    ] {
        let body = format!("{t1}\n{second_line}\n{t2}\n");
        let a = s
            .upload(ds, "application/x-ndjson", body.into_bytes())
            .await;
        let p = a.problem(400);
        assert_eq!(p["line"], 2, "{what}: {p}");
        assert_eq!(p["pointer"], "/traces/1", "{what}: {p}");
    }
    assert_eq!(s.trace_count(ds).await, 0, "nothing stored");
    // Sanity: the same traces one a line are taken.
    let ok = s
        .upload(
            ds,
            "application/x-ndjson",
            format!("{t1}\n{t2}\n").into_bytes(),
        )
        .await;
    assert_eq!(ok.status, 201);
    assert_eq!(ok.json()["inserted"], 2);
    s.stop();
}

#[tokio::test]
async fn a_json_body_with_trailing_text_is_refused_on_every_json_route() {
    let s = serve(&[]);
    let ds = s.bubblesort_dataset().await;
    let t = trace_json(3);
    let routes: Vec<(String, String)> = vec![
        (
            "/v1/datasets".into(),
            json!({"name": "x", "preset": "bubblesort"}).to_string(),
        ),
        (
            format!("/v1/datasets/{ds}/traces"),
            format!("{{\"traces\": [{t}]}}"),
        ),
        (
            "/v1/tokens".into(),
            json!({"scope": "read", "name": "x"}).to_string(),
        ),
        (
            "/v1/jobs".into(),
            json!({"dataset_id": ds, "algorithm": "bc-mlp"}).to_string(),
        ),
        (
            "/v1/policies/1/sessions".into(),
            json!({"task": [3.0]}).to_string(),
        ),
        (
            "/v1/policies/1/act".into(),
            json!({"observation": [0.0]}).to_string(),
        ),
        (
            "/v1/policies/1/evaluate".into(),
            json!({"dataset_id": ds}).to_string(),
        ),
        (
            "/v1/sessions/abc/step".into(),
            json!({"observation": [0.0]}).to_string(),
        ),
        (
            "/v1/sessions/batch".into(),
            json!({"steps": []}).to_string(),
        ),
        (
            "/v1/sessions/abc/feedback".into(),
            json!({"dataset_id": ds, "round": 1, "kind": "full"}).to_string(),
        ),
    ];
    for (path, body) in &routes {
        for tail in [" x", " {}", "{}", " []", " 1", ","] {
            let a = s.post_raw(path, ADMIN, &format!("{body}{tail}")).await;
            let p = a.problem(400);
            assert!(
                p["detail"].as_str().unwrap().contains("trailing"),
                "{path} + {tail:?}: {p}"
            );
        }
        // Trailing whitespace is fine: the body is read up to its end.
        let a = s.post_raw(path, ADMIN, &format!("{body} \n\t ")).await;
        assert_ne!(
            a.status,
            400,
            "{path}: {}",
            String::from_utf8_lossy(&a.body)
        );
    }
    assert_eq!(
        s.trace_count(ds).await,
        1,
        "only the whitespace one went in"
    );
    s.stop();
}

#[tokio::test]
async fn a_json_array_where_the_spec_says_an_object_is_refused_at_its_pointer() {
    let s = serve(&[]);
    let ds = s.bubblesort_dataset().await;
    let spec = bubblesort::generate(1, 4)[0].to_spec(&bubblesort::schema());
    let v = serde_json::to_value(&spec).unwrap();
    // The trace in its sequence form: [task, steps, ...].
    let as_array = json!([v["task"], v["steps"]]);
    let a = s
        .upload(
            ds,
            "application/x-ndjson",
            format!("{as_array}\n").into_bytes(),
        )
        .await;
    let p = a.problem(422);
    assert_eq!(p["pointer"], "/traces/0", "{p}");
    assert_eq!(p["line"], 1);
    // A step given as an array, inside an otherwise good trace.
    let mut w = v.clone();
    w["steps"][2] = json!([w["steps"][2]["observation"], w["steps"][2]["action"]]);
    let a = s
        .upload(ds, "application/x-ndjson", format!("{w}\n").into_bytes())
        .await;
    assert_eq!(a.problem(422)["pointer"], "/traces/0/steps/2");
    // The JSON upload: a trace as an array, and the body itself as an array.
    let a = s
        .upload(
            ds,
            "application/json",
            json!({ "traces": [as_array] }).to_string().into_bytes(),
        )
        .await;
    assert_eq!(a.problem(422)["pointer"], "/traces/0");
    let a = s
        .upload(
            ds,
            "application/json",
            json!([[v]]).to_string().into_bytes(),
        )
        .await;
    assert_eq!(a.problem(422)["pointer"], "");
    assert_eq!(s.trace_count(ds).await, 0, "nothing stored");
    // Bodies of other routes as arrays, and a batch item as an array.
    for (path, body) in [
        ("/v1/datasets", json!(["x", "bubblesort"])),
        ("/v1/tokens", json!(["read", "x"])),
        ("/v1/sessions/abc/step", json!([[0.0]])),
        ("/v1/policies/1/act", json!([null, null, [0.0]])),
        ("/v1/policies/1/evaluate", json!([ds])),
        ("/v1/jobs", json!([ds, "bc-mlp"])),
    ] {
        let a = s.post_raw(path, ADMIN, &body.to_string()).await;
        assert_eq!(a.problem(422)["pointer"], "", "{path}");
    }
    let a = s
        .post_raw(
            "/v1/sessions/batch",
            ADMIN,
            &json!({"steps": [["abc", [0.0]]]}).to_string(),
        )
        .await;
    assert_eq!(a.problem(422)["pointer"], "/steps/0");
    let a = s
        .post_raw(
            "/v1/datasets",
            ADMIN,
            &json!({"name": "x", "observation_dim": 2, "actions": ["a"], "hierarchy": []})
                .to_string(),
        )
        .await;
    assert_eq!(a.status, 422, "{}", String::from_utf8_lossy(&a.body));
    let listed = s.get("/v1/datasets").await.json();
    assert_eq!(
        listed["items"].as_array().unwrap().len(),
        1,
        "no dataset made"
    );
    s.stop();
}

#[tokio::test]
async fn a_50_mb_bad_action_name_comes_back_as_a_short_echo() {
    let s = serve(&[]);
    let ds = s.bubblesort_dataset().await;
    let mut v: Value = serde_json::from_str(&trace_json(5)).unwrap();
    let huge = "x".repeat(50 * 1024 * 1024);
    v["steps"][0]["action"] = json!(huge);
    let body = format!("{v}\n").into_bytes();
    let sent = body.len();
    let a = s.upload(ds, "application/x-ndjson", body).await;
    let p = a.problem(422);
    assert_eq!(p["pointer"], "/traces/0/steps/0/action", "{p}");
    let detail = p["detail"].as_str().unwrap();
    assert!(detail.contains('…'), "{detail}");
    assert!(
        a.body.len() < 4096,
        "the error is {} bytes for {sent} sent",
        a.body.len()
    );
    eprintln!(
        "echo: {sent} bytes sent, {} bytes of error back",
        a.body.len()
    );
    // An unknown field of a huge name (serde's own message) is cut the same way.
    let mut w: Value = serde_json::from_str(&trace_json(6)).unwrap();
    w[&"y".repeat(1_000_000)] = json!(1);
    let a = s
        .upload(ds, "application/x-ndjson", format!("{w}\n").into_bytes())
        .await;
    assert_eq!(a.status, 422);
    assert!(a.body.len() < 4096, "{} bytes", a.body.len());
    s.stop();
}

// ---------------------------------------------------------------------------------------------
// Connection limits.

/// Sets the open-file limit of process `pid` (as `ulimit -n` would have at its start).
fn limit_descriptors(pid: u32, n: u64) {
    let limit = libc::rlimit {
        rlim_cur: n as libc::rlim_t,
        rlim_max: n as libc::rlim_t,
    };
    // SAFETY: prlimit reads the struct it is given; the old limit is not asked for.
    let r = unsafe {
        libc::prlimit(
            pid as libc::pid_t,
            libc::RLIMIT_NOFILE,
            &limit,
            std::ptr::null_mut(),
        )
    };
    assert_eq!(r, 0, "{}", std::io::Error::last_os_error());
}

#[tokio::test]
async fn three_hundred_half_open_sockets_under_a_low_descriptor_limit_are_closed_and_healthz_answers(
) {
    // The probe: 300 sockets that never finish their request heads, on a server
    // limited to 256 descriptors. The connection cap keeps it below that limit (the rest
    // wait in the listen backlog) and the header-read timeout closes each stalled one.
    let s = serve(&[
        "--header-read-timeout-secs",
        "1",
        "--max-connections",
        "128",
    ]);
    limit_descriptors(s.hilt.pid(), 256);
    let mut socks = Vec::new();
    for _ in 0..250 {
        let mut sock = tokio::net::TcpStream::connect(s.addr()).await.unwrap();
        sock.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ")
            .await
            .unwrap();
        socks.push(sock);
    }
    // And some that send nothing at all.
    for _ in 0..50 {
        socks.push(tokio::net::TcpStream::connect(s.addr()).await.unwrap());
    }
    let started = Instant::now();
    // A health check on a new connection, behind the 300 in the backlog: served once the
    // timeout has freed slots.
    let health = s.get("/healthz").await;
    let healthy_after = started.elapsed();
    assert_eq!(health.status, 200);
    assert!(healthy_after < Duration::from_secs(5), "{healthy_after:?}");
    let mut closed = 0;
    for mut sock in socks {
        let mut buf = [0u8; 64];
        match tokio::time::timeout(Duration::from_secs(10), sock.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => closed += 1,
            Ok(Ok(n)) => panic!(
                "a stalled socket got an answer: {:?}",
                String::from_utf8_lossy(&buf[..n])
            ),
            Err(_) => {}
        }
    }
    let took = started.elapsed();
    assert_eq!(closed, 300, "every stalled socket was closed");
    assert!(took < Duration::from_secs(6), "{took:?}");
    assert_eq!(
        s.hilt.logged("accept error"),
        0,
        "it never ran out of descriptors"
    );
    eprintln!(
        "header timeout: 300 stalled sockets (cap 128, 256 descriptors) closed within \
         {took:?} (timeout 1 s); /healthz answered after {healthy_after:?}"
    );
    s.stop();
}

#[tokio::test]
async fn past_the_connection_cap_new_connections_wait_and_are_served_once_slots_free() {
    let s = serve(&["--max-connections", "16", "--header-read-timeout-secs", "2"]);
    let mut stalled = Vec::new();
    for _ in 0..16 {
        let mut sock = tokio::net::TcpStream::connect(s.addr()).await.unwrap();
        sock.write_all(b"GET /healthz HTTP/1.1\r\n").await.unwrap();
        stalled.push(sock);
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let started = Instant::now();
    // A fresh connection of reqwest's pool.
    let a = s.get("/healthz").await;
    let waited = started.elapsed();
    assert_eq!(a.status, 200);
    assert!(
        waited >= Duration::from_millis(1000),
        "it waited for a slot: {waited:?}"
    );
    assert!(waited < Duration::from_secs(6), "{waited:?}");
    eprintln!("connection cap 16: a 17th connection served after {waited:?}");
    drop(stalled);
    s.stop();
}

#[tokio::test]
async fn the_statuses_hyper_answers_itself_are_problem_json() {
    let s = serve(&[]);
    let long_uri = format!("GET /{} HTTP/1.1\r\nHost: x\r\n\r\n", "a".repeat(70_000));
    let (status, head, body) = raw(&s, long_uri.as_bytes()).await;
    assert_problem(status, &head, &body, 414);
    let big = format!(
        "GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: {}\r\n\r\n",
        "b".repeat(420_000)
    );
    let (status, head, body) = raw(&s, big.as_bytes()).await;
    assert_problem(status, &head, &body, 431);
    let (status, head, body) = raw(&s, b"GET /healthz HTTP/1.1\r\nBad Header\r\n\r\n").await;
    assert_problem(status, &head, &body, 400);
    // The application's own answers are untouched.
    let (status, head, _) = raw(
        &s,
        b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
    )
    .await;
    assert_eq!(status, 200, "{head}");
    s.stop();
}

#[tokio::test]
async fn an_unsupported_method_is_405_with_allow_whatever_the_tokens_scope() {
    let s = serve(&[]);
    let (read, _) = s.token("read").await;
    for (method, path, allow) in [
        (Method::DELETE, "/v1/datasets", "GET, HEAD, POST"),
        (Method::PUT, "/v1/jobs/1", "GET, HEAD"),
        (Method::PATCH, "/v1/tokens", "GET, HEAD, POST"),
        (Method::POST, "/healthz", "GET, HEAD"),
        (Method::GET, "/v1/sessions/batch", "POST"),
    ] {
        for tok in [Some(read.as_str()), Some(ADMIN), None] {
            let a = s
                .send(
                    method.clone(),
                    path,
                    tok,
                    Some("application/json"),
                    b"{}".to_vec(),
                )
                .await;
            a.problem(405);
            assert_eq!(a.headers["allow"], allow, "{method} {path}");
        }
    }
    s.stop();
}

// ---------------------------------------------------------------------------------------------
// Revocation.

/// Reads SSE events (name, data) from a response until `until` names one, or `limit` passes.
async fn read_events(
    res: reqwest::Response,
    limit: Duration,
    until: &str,
) -> Vec<(String, String, Instant)> {
    use eventsource_stream::Eventsource;
    use futures::StreamExt;
    let mut stream = res.bytes_stream().eventsource();
    let mut out = Vec::new();
    let deadline = Instant::now() + limit;
    while let Ok(Some(Ok(ev))) = tokio::time::timeout(
        deadline.saturating_duration_since(Instant::now()),
        stream.next(),
    )
    .await
    {
        let end = ev.event == until;
        out.push((ev.event, ev.data, Instant::now()));
        if end {
            break;
        }
    }
    out
}

#[tokio::test]
async fn an_event_stream_ends_within_the_revocation_bound_once_its_token_is_revoked() {
    let bound = Duration::from_secs(3);
    let s = serve(&["--revocation-secs", "3"]);
    let ds = s.bubblesort_dataset().await;
    assert_eq!(
        s.upload_ndjson(ds, &common::short_demos(2, 1)).await.status,
        201
    );
    let job = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": ds, "algorithm": "bc-mlp"}),
        )
        .await
        .json()["id"]
        .as_i64()
        .unwrap();
    let (read, read_id) = s.token("read").await;
    let res = s
        .http
        .get(format!("{}/v1/jobs/{job}/events", s.url))
        .bearer_auth(&read)
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    let events = tokio::spawn(read_events(res, Duration::from_secs(30), "error"));
    tokio::time::sleep(Duration::from_millis(1500)).await;
    // Revoked in the database, as another server of a shared database would: this server
    // learns of it only from there.
    let db = s.open_db().await;
    assert!(hilt::store::tokens::revoke(&db.writer, &read_id)
        .await
        .unwrap());
    let revoked = Instant::now();
    let events = events.await.unwrap();
    let names: Vec<&str> = events.iter().map(|e| e.0.as_str()).collect();
    assert_eq!(names.first(), Some(&"history"), "{names:?}");
    let (name, data, at) = events.last().unwrap();
    assert_eq!(name, "error", "{names:?}");
    assert!(data.contains("revoked"), "{data}");
    let took = at.duration_since(revoked);
    assert!(took <= bound + Duration::from_millis(500), "{took:?}");
    eprintln!("revocation: the stream ended {took:?} after the revocation (bound {bound:?})");
    s.stop();
}

/// The server's `hilt_sessions_open` gauge.
async fn sessions_open(s: &Http) -> u64 {
    let text = String::from_utf8(s.get("/metrics").await.body).unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix("hilt_sessions_open "))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("no hilt_sessions_open in /metrics: {text}"))
}

#[tokio::test]
async fn sessions_are_bound_to_their_token_and_closed_within_the_bound_once_it_is_revoked() {
    let bound = Duration::from_secs(3);
    let s = Binary::start(1, &["--revocation-secs", "3"], &[]);
    let (_, policy) = quick_policy(&s).await;
    let (read_a, id_a) = s.token("read").await;
    let (read_b, _) = s.token("read").await;
    let (write, _) = s.token("write").await;
    let sid = open_session(&s, policy, &read_a).await;
    let obs = bubblesort::Env::new(vec![2, 1]).observation();
    let step = json!({ "observation": obs }).to_string();
    let step_path = format!("/v1/sessions/{sid}/step");
    assert_eq!(s.post_raw(&step_path, &read_a, &step).await.status, 200);
    // Another token, even an admin one, does not find it.
    for other in [read_b.as_str(), ADMIN] {
        s.post_raw(&step_path, other, &step).await.problem(404);
        let a = s
            .send(
                Method::GET,
                &format!("/v1/sessions/{sid}"),
                Some(other),
                None,
                vec![],
            )
            .await;
        a.problem(404);
        let a = s
            .send(
                Method::DELETE,
                &format!("/v1/sessions/{sid}"),
                Some(other),
                None,
                vec![],
            )
            .await;
        a.problem(404);
        let batch = json!({"steps": [{"session_id": sid, "observation": obs}]}).to_string();
        let a = s.post_raw("/v1/sessions/batch", other, &batch).await;
        assert_eq!(a.json()["results"][0]["error"]["status"], 404);
    }
    // A teacher (write scope) may read its trajectory; another read token may not.
    let a = s
        .send(
            Method::GET,
            &format!("/v1/sessions/{sid}/trajectory"),
            Some(&write),
            None,
            vec![],
        )
        .await;
    assert_eq!(a.status, 200);
    let a = s
        .send(
            Method::GET,
            &format!("/v1/sessions/{sid}/trajectory"),
            Some(&read_b),
            None,
            vec![],
        )
        .await;
    a.problem(404);
    // Revoked in the database (as another server would): the session is closed within the
    // bound, before the token's own requests could tell (the server's gauge of open sessions
    // says when).
    assert_eq!(sessions_open(&s).await, 1);
    let db = s.open_db().await;
    assert!(hilt::store::tokens::revoke(&db.writer, &id_a)
        .await
        .unwrap());
    let revoked = Instant::now();
    loop {
        if sessions_open(&s).await == 0 {
            break;
        }
        assert!(
            revoked.elapsed() < bound + Duration::from_millis(500),
            "still open"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let took = revoked.elapsed();
    eprintln!("revocation: the session closed {took:?} after the revocation (bound {bound:?})");
    s.post_raw(&step_path, &read_a, &step).await.problem(401);
    s.stop();
}

#[tokio::test]
async fn revoking_the_bootstrap_token_holds_across_a_restart_until_a_new_value_is_set() {
    let dir = tempfile::tempdir().unwrap();
    let admin = "a-bootstrap-token-of-more-than-32-characters";
    let start =
        |token: &str| common::child::Hilt::start(dir.path(), 0, &[("HILT_ADMIN_TOKEN", token)]);
    let status = |h: &common::child::Hilt, token: &str| {
        let req = h
            .http
            .get(format!("{}/v1/tokens", h.url))
            .bearer_auth(token);
        async move { req.send().await.unwrap().status() }
    };
    let h = start(admin);
    assert_eq!(status(&h, admin).await, 200);
    let res = h
        .http
        .delete(format!("{}/v1/tokens/bootstrap", h.url))
        .bearer_auth(admin)
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 204);
    assert_eq!(status(&h, admin).await, 401);
    assert!(h.terminate().0.success());

    let h = start(admin);
    assert_eq!(
        h.logged("admin token: HILT_ADMIN_TOKEN was revoked and stays revoked"),
        1
    );
    assert_eq!(
        status(&h, admin).await,
        401,
        "still revoked after a restart"
    );
    assert!(h.terminate().0.success());

    let fresh = "a-new-bootstrap-token-of-more-than-32-characters";
    let h = start(fresh);
    assert_eq!(h.logged("admin token: the one in HILT_ADMIN_TOKEN"), 1);
    assert_eq!(status(&h, fresh).await, 200);
    assert_eq!(status(&h, admin).await, 401);
    assert!(h.terminate().0.success());
}

#[test]
fn a_short_admin_token_refuses_to_start_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_hilt"))
        .args(["serve", "--addr", "127.0.0.1:0", "--data-dir"])
        .arg(dir.path())
        .env("HILT_ADMIN_TOKEN", "abc")
        .env_remove("HILT_DATABASE_URL")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("HILT_ADMIN_TOKEN has 3 characters: it must have at least 32"),
        "{err}"
    );
}

// ---------------------------------------------------------------------------------------------
// The smaller items.

#[tokio::test]
async fn the_event_stream_of_a_queued_or_cancelled_job_starts_with_its_history() {
    let s = serve(&[]);
    let ds = s.bubblesort_dataset().await;
    assert_eq!(
        s.upload_ndjson(ds, &common::short_demos(2, 1)).await.status,
        201
    );
    let job = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": ds, "algorithm": "bc-mlp"}),
        )
        .await
        .json()["id"]
        .as_i64()
        .unwrap();
    let open = || async {
        s.http
            .get(format!("{}/v1/jobs/{job}/events", s.url))
            .bearer_auth(ADMIN)
            .send()
            .await
            .unwrap()
    };
    let queued = read_events(open().await, Duration::from_secs(3), "status").await;
    let names: Vec<&str> = queued.iter().map(|e| e.0.as_str()).collect();
    assert_eq!(names, ["history", "status"]);
    assert_eq!(queued[0].1, "[]");
    assert_eq!(
        s.post(&format!("/v1/jobs/{job}/cancel"), &json!({}))
            .await
            .status,
        200
    );
    let cancelled = read_events(open().await, Duration::from_secs(5), "end").await;
    let names: Vec<&str> = cancelled.iter().map(|e| e.0.as_str()).collect();
    assert_eq!(names, ["history", "end"]);
    s.stop();
}

#[tokio::test]
async fn evaluate_with_max_traces_0_points_at_max_traces() {
    let s = serve(&[]);
    let ds = s.bubblesort_dataset().await;
    let a = s
        .post(
            "/v1/policies/1/evaluate",
            &json!({"dataset_id": ds, "max_traces": 0}),
        )
        .await;
    assert_eq!(a.problem(422)["pointer"], "/max_traces");
    s.stop();
}

#[tokio::test]
async fn a_session_past_its_step_limit_reports_done() {
    let s = Binary::start(1, &[], &[]);
    let (_, policy) = quick_policy(&s).await;
    let sid = open_session(&s, policy, ADMIN).await;
    // An observation the policy keeps acting on (never its end action) until the limit.
    let obs = bubblesort::Env::new(vec![3, 1, 2]).observation();
    let item = json!({ "session_id": sid, "observation": obs });
    let batch = json!({ "steps": vec![item; 1024] }).to_string();
    let limit = hilt::learn::MAX_ROLLOUT_STEPS;
    let mut steps = 0usize;
    let mut refused = None;
    while steps <= limit && refused.is_none() {
        let a = s.post_raw("/v1/sessions/batch", ADMIN, &batch).await;
        assert_eq!(a.status, 200);
        for r in a.json()["results"].as_array().unwrap() {
            if r["ok"] == true {
                steps += 1;
                if r["result"]["done"] == true {
                    refused = Some(json!({"done by the policy": steps}));
                    break;
                }
            } else {
                refused = Some(r["error"].clone());
                break;
            }
        }
    }
    let refused = refused.expect("the session stopped");
    if refused.get("done by the policy").is_some() {
        eprintln!("the policy ended its episode itself after {steps} steps: {refused}");
    } else {
        assert_eq!(steps, limit, "{refused}");
        assert_eq!(refused["status"], 409, "{refused}");
    }
    let info = s.get(&format!("/v1/sessions/{sid}")).await.json();
    assert_eq!(info["done"], true, "{info}");
    let a = s
        .post_raw(
            &format!("/v1/sessions/{sid}/step"),
            ADMIN,
            &json!({ "observation": obs }).to_string(),
        )
        .await;
    assert!(a.problem(409)["detail"]
        .as_str()
        .unwrap()
        .contains("terminated"));
    s.stop();
}

#[tokio::test]
async fn a_locked_database_is_answered_503_with_retry_after() {
    // The default bound on a request's wait for a lock (--db-lock-wait-ms, 2 s).
    let s = serve(&[]);
    let hold = if let Some(url) = common::pg::database_url(s.dir.path()) {
        // PostgreSQL: the server's request connections wait for a lock at most their
        // lock_timeout (the same --db-lock-wait-ms).
        let pool = sqlx::postgres::PgPoolOptions::new()
            .max_connections(1)
            .connect(&url)
            .await
            .unwrap();
        let mut tx = pool.begin().await.unwrap();
        sqlx::query("LOCK TABLE datasets IN ACCESS EXCLUSIVE MODE")
            .execute(&mut *tx)
            .await
            .unwrap();
        Box::new((tx, pool)) as Box<dyn std::any::Any + Send>
    } else {
        // SQLite: another process's write transaction holds the file past the request
        // connections' busy timeout.
        let path = s.dir.path().join(hilt::store::DB_FILE);
        assert!(path.exists(), "{path:?}");
        let pool = sqlx::sqlite::SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(sqlx::sqlite::SqliteConnectOptions::new().filename(&path))
            .await
            .unwrap();
        let mut conn = pool.acquire().await.unwrap();
        sqlx::query("BEGIN EXCLUSIVE")
            .execute(&mut *conn)
            .await
            .unwrap();
        Box::new((conn, pool)) as Box<dyn std::any::Any + Send>
    };
    let started = Instant::now();
    let a = s
        .post(
            "/v1/datasets",
            &json!({"name": "locked", "preset": "bubblesort"}),
        )
        .await;
    let took = started.elapsed();
    a.problem(503);
    assert_eq!(a.headers["retry-after"], "1");
    assert!(took >= Duration::from_millis(1900), "it waited: {took:?}");
    assert!(took < Duration::from_millis(3500), "{took:?}");
    eprintln!("a locked database: 503 with Retry-After after {took:?} (lock wait 2 s)");
    drop(hold);
    assert_eq!(
        s.post(
            "/v1/datasets",
            &json!({"name": "free", "preset": "bubblesort"})
        )
        .await
        .status,
        201
    );
    s.stop();
}

#[test]
fn a_sigterm_the_moment_the_server_answers_shuts_it_down_cleanly() {
    // The signal handlers are registered before the server starts answering: a supervisor
    // that stops a server as soon as it is up (here: as soon as it prints that it listens)
    // gets a clean exit, not death by the signal's default action (seen once in a CI
    // rehearsal under load: killed by the SIGTERM, 24 ms after it).
    for _ in 0..5 {
        serve(&[]).stop();
    }
}
