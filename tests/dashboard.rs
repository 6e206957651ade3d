//! The dashboard at `/`, used as a newcomer would: in Debian's headless Chromium, driven by
//! chromedriver over the W3C WebDriver protocol, against a real server on port 0.
//!
//! `HILT_SCREENSHOT=docs/dashboard.png cargo test --release --test dashboard` also saves the
//! page as the README shows it.

mod common;

use std::io::Write;
use std::net::TcpListener;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use base64::Engine;
use common::{start, TestServer, ADMIN};
use hilt::envs::bubblesort::{self, Env};
use hilt::learn::TrainConfig;
use hilt::wire::{CreateDataset, CreateJob, Dataset, Job};
use rand::Rng;
use reqwest::Method;
use serde_json::{json, Value};

const CHROMIUM: &str = "/usr/bin/chromium";
const CHROMEDRIVER: &str = "/usr/bin/chromedriver";
/// The W3C WebDriver key of an element reference.
const ELEMENT: &str = "element-6066-11e4-a52e-4f735466cecf";

/// One Chromium session driven through chromedriver.
struct Browser {
    http: reqwest::Client,
    /// `http://127.0.0.1:{port}/session/{id}`.
    session: String,
    driver: Child,
    _profile: tempfile::TempDir,
}

impl Browser {
    async fn launch() -> Browser {
        for bin in [CHROMIUM, CHROMEDRIVER] {
            assert!(
                Path::new(bin).exists(),
                "{bin} is missing: the dashboard test needs Debian's Chromium and its driver \
                 (apt-get install -y chromium chromium-driver; .ci/run installs them)"
            );
        }
        let port = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let driver = Command::new(CHROMEDRIVER)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver starts");
        let http = reqwest::Client::new();
        let base = format!("http://127.0.0.1:{port}");
        let started = Instant::now();
        loop {
            let ready = match http.get(format!("{base}/status")).send().await {
                Ok(r) => r.json::<Value>().await.ok(),
                Err(_) => None,
            };
            if ready.is_some_and(|v| v["value"]["ready"] == true) {
                break;
            }
            assert!(
                started.elapsed() < Duration::from_secs(20),
                "chromedriver did not get ready"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let profile = tempfile::tempdir().unwrap();
        // Root (CI) needs --no-sandbox; a fresh profile keeps runs apart.
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {
                "binary": CHROMIUM,
                "args": [
                    "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                    "--hide-scrollbars", "--force-device-scale-factor=1",
                    format!("--user-data-dir={}", profile.path().display()),
                ],
            },
        }}});
        let res: Value = http
            .post(format!("{base}/session"))
            .json(&caps)
            .send()
            .await
            .expect("chromedriver answers")
            .json()
            .await
            .unwrap();
        let id = res["value"]["sessionId"]
            .as_str()
            .unwrap_or_else(|| panic!("no browser session: {res}"));
        Browser {
            http,
            session: format!("{base}/session/{id}"),
            driver,
            _profile: profile,
        }
    }

    /// One WebDriver command; returns its `value`, panics on a WebDriver error.
    async fn cmd(&self, method: Method, path: &str, body: Option<Value>) -> Value {
        let mut req = self
            .http
            .request(method.clone(), format!("{}{path}", self.session));
        if let Some(b) = body {
            req = req.json(&b);
        }
        let res = req.send().await.expect("chromedriver answers");
        let status = res.status();
        let v: Value = res.json().await.unwrap();
        assert!(status.is_success(), "{method} {path}: {status} {v}");
        v["value"].clone()
    }

    async fn goto(&self, url: &str) {
        self.cmd(Method::POST, "/url", Some(json!({ "url": url })))
            .await;
    }

    async fn resize(&self, width: u32, height: u32) {
        self.cmd(
            Method::POST,
            "/window/rect",
            Some(json!({"width": width, "height": height})),
        )
        .await;
    }

    async fn find(&self, css: &str) -> String {
        let v = self
            .cmd(
                Method::POST,
                "/element",
                Some(json!({"using": "css selector", "value": css})),
            )
            .await;
        v[ELEMENT].as_str().unwrap().to_string()
    }

    async fn click(&self, css: &str) {
        let el = self.find(css).await;
        self.cmd(
            Method::POST,
            &format!("/element/{el}/click"),
            Some(json!({})),
        )
        .await;
    }

    /// Clears a text field and types `text` into it, key by key.
    async fn type_into(&self, css: &str, text: &str) {
        let el = self.find(css).await;
        self.cmd(
            Method::POST,
            &format!("/element/{el}/clear"),
            Some(json!({})),
        )
        .await;
        self.cmd(
            Method::POST,
            &format!("/element/{el}/value"),
            Some(json!({ "text": text })),
        )
        .await;
    }

    /// Runs `script` (a function body) in the page and returns what it returns.
    async fn eval(&self, script: &str) -> Value {
        self.cmd(
            Method::POST,
            "/execute/sync",
            Some(json!({"script": script, "args": []})),
        )
        .await
    }

    /// Waits until `script` returns something truthy (not false, null, 0 or ""); returns it.
    async fn wait_for(&self, what: &str, script: &str, limit: Duration) -> Value {
        let started = Instant::now();
        loop {
            let v = self.eval(script).await;
            let truthy = !(v.is_null()
                || v == json!(false)
                || v == json!(0)
                || v == json!("")
                || v == json!([]));
            if truthy {
                return v;
            }
            assert!(
                started.elapsed() < limit,
                "the page never showed {what}; it shows: {}",
                self.eval("return document.body.innerText").await
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    async fn screenshot(&self) -> Vec<u8> {
        let b64 = self.cmd(Method::GET, "/screenshot", None).await;
        base64::engine::general_purpose::STANDARD
            .decode(b64.as_str().unwrap())
            .unwrap()
    }
}

impl Drop for Browser {
    // A failed assertion skips quit(): still close the browser (killing chromedriver alone
    // would leave Chromium running), with a plain blocking request since drop cannot await.
    fn drop(&mut self) {
        use std::io::{Read, Write};
        let rest = self.session.trim_start_matches("http://");
        if let Some((host, path)) = rest.split_once('/') {
            if let Ok(mut tcp) = std::net::TcpStream::connect(host) {
                let _ = tcp.set_read_timeout(Some(Duration::from_secs(10)));
                let _ = write!(
                    tcp,
                    "DELETE /{path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n"
                );
                let _ = tcp.read_to_end(&mut Vec::new());
            }
        }
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

/// Short arrays a policy fits exactly in a few seconds of training; the viewer replays the first.
const SHORT: [&[u8]; 8] = [
    &[3, 1, 2],
    &[2, 1],
    &[1, 3, 2],
    &[0, 0],
    &[9, 4],
    &[5, 7, 1],
    &[2, 2, 1],
    &[8, 3, 6],
];

/// A BubbleSort dataset named `name` holding the teacher's demonstrations on `arrays`.
async fn dataset(s: &TestServer, name: &str, arrays: &[Vec<u8>]) -> i64 {
    let a = s
        .post("/v1/datasets", &CreateDataset::preset(name, "bubblesort"))
        .await;
    assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
    let ds = a.parse::<Dataset>().id;
    let demos: Vec<_> = arrays
        .iter()
        .map(|a| bubblesort::demonstrate(Env::new(a.clone())).without_annotation())
        .collect();
    let a = s.upload_ndjson(ds, &demos).await;
    assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
    ds
}

async fn queue_hvil(s: &TestServer, ds: i64, config: Value) -> i64 {
    let config: TrainConfig = serde_json::from_value(config).expect("a training config");
    let job = CreateJob {
        preset: Some("bubblesort".into()),
        config: Some(config),
        ..CreateJob::new(ds, "hvil")
    };
    let a = s.post("/v1/jobs", &job).await;
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    a.parse::<Job>().id
}

/// `(status, points)` of job `id` as the page shows them.
async fn curve(b: &Browser, id: i64) -> (String, u64) {
    let v = b
        .eval(&format!(
            "const row = document.querySelector('#jobs tr[data-job-id=\"{id}\"]');
             const box = document.getElementById('curves');
             return [row ? row.dataset.status : '',
                     box.dataset.jobId === '{id}'
                         ? Number(document.getElementById('chart-loss').dataset.points) : 0];"
        ))
        .await;
    (v[0].as_str().unwrap().to_string(), v[1].as_u64().unwrap())
}

/// Whether Chromium and chromedriver are installed. Without them the browser test is skipped
/// with a loud line on stderr (the README's `cargo test --release` passes on a fresh machine),
/// unless `HILT_REQUIRE_BROWSER=1` (set by `.ci/run` once it has installed them) makes it fail.
fn browser_installed() -> bool {
    let missing: Vec<&str> = [CHROMIUM, CHROMEDRIVER]
        .into_iter()
        .filter(|bin| !Path::new(bin).exists())
        .collect();
    if missing.is_empty() {
        return true;
    }
    assert!(
        std::env::var("HILT_REQUIRE_BROWSER").as_deref() != Ok("1"),
        "HILT_REQUIRE_BROWSER=1 but {} is missing: the dashboard test needs Debian's Chromium \
         and its driver (apt-get install -y chromium chromium-driver; .ci/run installs them)",
        missing.join(" and ")
    );
    // Straight to stderr: the test harness captures `eprintln!` of a passing test.
    let _ = writeln!(
        std::io::stderr(),
        "SKIPPED: tests/dashboard.rs needs {CHROMIUM} and {CHROMEDRIVER} \
         (apt-get install chromium chromium-driver); {} is missing",
        missing.join(" and ")
    );
    false
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_newcomer_signs_in_watches_a_job_curve_grow_and_replays_a_rollout_step_by_step() {
    if !browser_installed() {
        return;
    }
    let s = start().await;
    // Arrays of 2 to 5 values: a job on them trains long enough to watch, and learns visibly.
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(1);
    let full: Vec<Vec<u8>> = (0..32)
        .map(|_| {
            let n = rng.random_range(2..=5);
            (0..n).map(|_| rng.random_range(0..10u8)).collect()
        })
        .collect();
    let ds = dataset(&s, "bubblesort-n2to5", &full).await;
    let short: Vec<Vec<u8>> = SHORT.iter().map(|a| a.to_vec()).collect();
    let ds_short = dataset(&s, "short-arrays", &short).await;
    let b = Browser::launch().await;
    b.resize(1440, 1400).await;
    b.goto(&s.url).await;

    // The page asks for a token; a wrong one is refused and asked for again.
    b.wait_for(
        "the token dialog",
        "return document.getElementById('login').open",
        Duration::from_secs(10),
    )
    .await;
    b.type_into("#token", "not-a-token").await;
    b.click("#login-submit").await;
    let refused = b
        .wait_for(
            "the refusal",
            "const e = document.getElementById('login-error'); return !e.hidden && e.textContent",
            Duration::from_secs(10),
        )
        .await;
    assert!(refused.as_str().unwrap().contains("refused"), "{refused}");
    assert_eq!(
        b.eval("return document.getElementById('login').open").await,
        true
    );
    b.type_into("#token", ADMIN).await;
    b.click("#login-submit").await;

    // The dataset and its counts.
    let traces = b
        .wait_for(
            "the dataset's trace count",
            &format!(
                "const td = document.querySelector('#datasets tr[data-dataset-id=\"{ds}\"] td.traces');
                 return td && td.textContent"
            ),
            Duration::from_secs(10),
        )
        .await;
    assert_eq!(traces, json!(full.len().to_string()));
    assert_eq!(
        b.eval("return document.getElementById('login').open").await,
        false
    );
    let steps: usize = full.iter().map(|a| bubblesort::trace_len(a)).sum();
    let shown = b
        .eval(&format!(
            "return document.querySelector('#datasets tr[data-dataset-id=\"{ds}\"]').innerText"
        ))
        .await;
    let steps = steps
        .to_string()
        .as_bytes()
        .rchunks(3)
        .rev()
        .map(|c| std::str::from_utf8(c).unwrap())
        .collect::<Vec<_>>()
        .join(",");
    assert!(
        shown.as_str().unwrap().contains(&steps),
        "{shown} lacks {steps}"
    );

    // Training jobs started through the API: the first one's curve grows in the page while
    // it runs; the second (queued behind it) makes the policy the viewer rolls out.
    let job = queue_hvil(
        &s,
        ds,
        json!({"steps": 12000, "seed": 1, "validation_split": 0.25, "eval_every": 250}),
    )
    .await;
    let job_short = queue_hvil(&s, ds_short, json!({"steps": 4000, "seed": 1})).await;
    b.wait_for(
        "the job",
        &format!("return !!document.querySelector('#jobs tr[data-job-id=\"{job}\"]')"),
        Duration::from_secs(10),
    )
    .await;
    b.click(&format!("#jobs tr[data-job-id=\"{job}\"]")).await;
    let mut samples = Vec::new();
    let started = Instant::now();
    loop {
        let (status, points) = curve(&b, job).await;
        samples.push((status.clone(), points));
        if matches!(status.as_str(), "succeeded" | "failed" | "cancelled") {
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(300),
            "the job did not end: {samples:?}"
        );
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    assert_eq!(samples.last().unwrap().0, "succeeded", "{samples:?}");
    let running: Vec<u64> = samples
        .iter()
        .filter(|(s, _)| s == "running")
        .map(|&(_, p)| p)
        .collect();
    assert!(
        running.windows(2).all(|w| w[0] <= w[1])
            && running.iter().filter(|&&p| p > 0).count() >= 3
            && running.last() > running.iter().find(|&&p| p > 0),
        "the curve did not grow while the job ran: {samples:?}"
    );
    // The stream replays the reports made before it opened: the curve starts at the start.
    let first = b
        .eval("return Number(document.getElementById('chart-loss').dataset.firstStep)")
        .await;
    assert!(
        first.as_u64().unwrap() <= 40,
        "the curve starts at step {first}"
    );
    let val_points = b
        .eval("return Number(document.getElementById('chart-val').dataset.points)")
        .await;
    assert!(val_points.as_u64().unwrap() >= 5, "{val_points}");

    // Its policy, with its metrics.
    let policy = s.get(&format!("/v1/jobs/{job}")).await.json()["policy_id"]
        .as_i64()
        .unwrap();
    let row = b
        .wait_for(
            "the policy",
            &format!(
                "const tr = document.querySelector('#policies tr[data-policy-id=\"{policy}\"]');
                 return tr && tr.innerText"
            ),
            Duration::from_secs(10),
        )
        .await;
    let m = s.get(&format!("/v1/policies/{policy}")).await.json()["metrics"].clone();
    let em = match m["validation_exact_match"].as_f64().unwrap() {
        1.0 => "100%".to_string(),
        x => format!("{:.1}%", 100.0 * x),
    };
    assert!(row.as_str().unwrap().contains("hvil"), "{row}");
    assert!(row.as_str().unwrap().contains(&em), "{row} lacks {em}");

    // The token stays for the browser session: a reload asks for nothing, and the curve that
    // was drawn live is still there.
    b.cmd(Method::POST, "/refresh", Some(json!({}))).await;
    b.wait_for(
        "the datasets after a reload",
        &format!("return !!document.querySelector('#datasets tr[data-dataset-id=\"{ds}\"]')"),
        Duration::from_secs(10),
    )
    .await;
    assert_eq!(
        b.eval("return document.getElementById('login').open").await,
        false
    );
    b.click(&format!("#jobs tr[data-job-id=\"{job}\"]")).await;
    let (_, points) = curve(&b, job).await;
    assert!(points >= *running.last().unwrap(), "{points}");

    // The rollout viewer runs BubbleSort in the page against a session of a policy that fits
    // its demonstrations.
    let short_policy = s
        .wait_job(job_short, Duration::from_secs(300), common::is_terminal)
        .await
        .policy_id
        .unwrap_or_else(|| panic!("job {job_short} made no policy"));
    let option = format!("#rollout-policy option[value=\"{short_policy}\"]");
    b.wait_for(
        "the policy in the viewer",
        &format!("return !!document.querySelector('{option}')"),
        Duration::from_secs(10),
    )
    .await;
    b.click(&option).await;
    b.type_into("#rollout-instance", "3 1 2").await;
    b.click("#rollout-new").await;
    b.wait_for(
        "the first step",
        "return document.getElementById('rollout').dataset.steps === '1'",
        Duration::from_secs(10),
    )
    .await;
    b.click("#rw-speed option[value=\"0\"]").await;
    b.click("#rw-play").await;
    let state = b
        .wait_for(
            "the end of the episode",
            "const r = document.getElementById('rollout').dataset;
             return r.state === 'done' || r.state === 'error' ? r.state : ''",
            Duration::from_secs(30),
        )
        .await;
    let message = b
        .eval("return document.getElementById('rollout-message').textContent")
        .await;
    assert_eq!(state, "done", "{message}");
    let r = b
        .eval("return Object.assign({}, document.getElementById('rollout').dataset)")
        .await;
    // The policy fits its demonstrations: the teacher's episode, to the step, ending sorted.
    assert_eq!(
        r["steps"],
        json!(bubblesort::trace_len(&[3, 1, 2]).to_string()),
        "{r}"
    );
    assert_eq!(r["solved"], "true", "{r}");
    let cells = b
        .eval("return [...document.querySelectorAll('#array .cell')].map(c => c.dataset.value)")
        .await;
    assert_eq!(cells, json!(["1", "2", "3"]));
    // The recorded episode replays back and forth; each step shows the stack, root at the bottom.
    b.click("#rw-reset").await;
    assert_eq!(
        b.eval("return document.getElementById('rollout').dataset.position")
            .await,
        "0"
    );
    let first = b
        .eval(
            "return [document.getElementById('fact-action').textContent,
                     [...document.querySelectorAll('#stack li[data-procedure]')]
                         .map(li => li.dataset.procedure)]",
        )
        .await;
    assert_eq!(first[0], "ptr2right", "the teacher's first action: {first}");
    assert_eq!(
        first[1].as_array().unwrap().last().unwrap(),
        "bubblesort",
        "{first}"
    );
    b.click("#rw-step").await;
    b.click("#rw-step").await;
    b.click("#rw-back").await;
    let r = b
        .eval("return Object.assign({}, document.getElementById('rollout').dataset)")
        .await;
    assert_eq!(
        (r["position"].clone(), r["state"].clone()),
        (json!("1"), json!("done"))
    );

    // Everything the page loaded came from the server itself.
    let loaded = b
        .eval("return performance.getEntriesByType('resource').map(e => e.name)")
        .await;
    let loaded = loaded.as_array().unwrap();
    assert!(!loaded.is_empty());
    for url in loaded {
        assert!(url.as_str().unwrap().starts_with(&s.url), "{url}");
    }

    // The picture in the README: the policy's first swap, three procedures deep; the whole page.
    b.click("#timeline .chip[title*=\"swap\"]").await;
    let height = b
        .eval("return document.documentElement.scrollHeight")
        .await
        .as_u64()
        .unwrap();
    b.resize(1440, height as u32 + 140).await;
    let png = b.screenshot().await;
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    if let Ok(path) = std::env::var("HILT_SCREENSHOT") {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(path);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, &png).unwrap();
        eprintln!("saved {}", path.display());
    }
    drop(b); // closes the browser
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_is_served_without_a_token_under_a_strict_content_security_policy() {
    let s = start().await;
    let page = s.send(Method::GET, "/", None, None, Vec::new()).await;
    assert_eq!(page.status, 200);
    assert_eq!(page.content_type, "text/html; charset=utf-8");
    let csp = page.headers["content-security-policy"].to_str().unwrap();
    for directive in [
        "default-src 'none'",
        "script-src 'self'",
        "connect-src 'self'",
    ] {
        assert!(csp.contains(directive), "{csp}");
    }
    assert_eq!(page.headers["x-content-type-options"], "nosniff");
    let html = String::from_utf8(page.body).unwrap();
    for (path, content_type) in [
        ("/dashboard/app.js", "text/javascript; charset=utf-8"),
        ("/dashboard/style.css", "text/css; charset=utf-8"),
        ("/dashboard/favicon.svg", "image/svg+xml"),
    ] {
        assert!(html.contains(path), "the page does not load {path}");
        let a = s.send(Method::GET, path, None, None, Vec::new()).await;
        assert_eq!(
            (a.status.as_u16(), a.content_type.as_str()),
            (200, content_type)
        );
        // Revalidated on every load, so an upgraded binary's assets show at once.
        assert_eq!(a.headers["cache-control"], "no-cache");
        let etag = a.headers["etag"].to_str().unwrap().to_string();
        let again = s
            .http
            .get(format!("{}{path}", s.url))
            .header("if-none-match", &etag)
            .send()
            .await
            .unwrap();
        assert_eq!(again.status(), 304, "{path}");
    }
    // The API behind it still wants a token.
    s.send(Method::GET, "/v1/datasets", None, None, Vec::new())
        .await
        .problem(401);
    s.stop().await;
}
