//! The `hilt` client subcommands, run as the real binary against a real server: upload, train,
//! watch, list, roll out, and the way they report a refused request.

mod common;

use std::process::Output;

use common::{short_demos, ADMIN};
use hilt::envs::bubblesort;

/// Runs `hilt ARGS` against `url` with the admin token, off the async runtime.
async fn hilt(url: &str, token: &str, args: &[&str]) -> Output {
    let args: Vec<String> = args.iter().map(|a| a.to_string()).collect();
    let (url, token) = (url.to_string(), token.to_string());
    tokio::task::spawn_blocking(move || {
        std::process::Command::new(env!("CARGO_BIN_EXE_hilt"))
            .args(&args)
            .env("HILT_SERVER", url)
            .env("HILT_TOKEN", token)
            .env_remove("RUST_BACKTRACE")
            .output()
            .expect("the hilt binary runs")
    })
    .await
    .unwrap()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}
fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The number after `prefix` in `text`, e.g. `number_after("job 3 queued", "job ")` = 3.
fn number_after(text: &str, prefix: &str) -> i64 {
    let at = text
        .find(prefix)
        .unwrap_or_else(|| panic!("{prefix:?} not in {text:?}"))
        + prefix.len();
    text[at..]
        .chars()
        .take_while(|c| c.is_ascii_digit())
        .collect::<String>()
        .parse()
        .unwrap_or_else(|_| panic!("no number after {prefix:?} in {text:?}"))
}

fn write_demos(dir: &std::path::Path, count: usize, seed: u64) -> std::path::PathBuf {
    let schema = bubblesort::schema();
    let path = dir.join(format!("demos-{seed}.ndjson"));
    let mut body = String::new();
    for t in short_demos(count, seed) {
        body.push_str(&serde_json::to_string(&t.to_spec(&schema)).unwrap());
        body.push('\n');
    }
    std::fs::write(&path, body).unwrap();
    path
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_cli_uploads_trains_watches_lists_policies_and_rolls_out() {
    let s = common::start().await;
    let demos = write_demos(s.dir.path(), 12, 1);
    let demos = demos.to_str().unwrap();

    let up = hilt(
        &s.url,
        ADMIN,
        &[
            "upload",
            "--create",
            "demo",
            "--preset",
            "bubblesort",
            demos,
        ],
    )
    .await;
    assert!(up.status.success(), "{}", stderr(&up));
    let out = stdout(&up);
    let dataset = number_after(&out, "created dataset ");
    let ds = s.get(&format!("/v1/datasets/{dataset}")).await.json();
    assert_eq!(ds["trace_count"], 12);
    let steps = ds["step_count"].as_i64().unwrap();
    assert!(
        out.contains(&format!(
            "uploaded 12 traces ({steps} steps) to dataset {dataset}"
        )),
        "{out}"
    );

    // Not a terminal: plain lines as the job goes, the last one the outcome.
    let train = hilt(
        &s.url,
        ADMIN,
        &[
            "train",
            "--dataset",
            &dataset.to_string(),
            "--algorithm",
            "hvil",
            "--preset",
            "bubblesort",
            "--steps",
            "2000",
            "--seed",
            "3",
            "--watch",
        ],
    )
    .await;
    let out = stdout(&train);
    assert!(train.status.success(), "{out}\n{}", stderr(&train));
    let job = number_after(&out, "job ");
    assert!(
        out.contains(&format!(
            "job {job} queued: hvil on dataset {dataset}, 2000 steps"
        )),
        "{out}"
    );
    assert!(out.contains(&format!("job {job} running: step ")), "{out}");
    assert!(out.contains("ELBO "), "HVIL progress shows the ELBO: {out}");
    let last = out.lines().last().unwrap();
    assert!(
        last.starts_with(&format!("job {job} succeeded: policy ")),
        "{out}"
    );
    let policy = number_after(last, "policy ");
    let stored = s.get(&format!("/v1/jobs/{job}")).await.json();
    assert_eq!(stored["policy_id"], policy);

    // Watching a job that has ended prints its outcome at once.
    let watch = hilt(&s.url, ADMIN, &["jobs", "watch", &job.to_string()]).await;
    assert!(watch.status.success(), "{}", stderr(&watch));
    assert_eq!(stdout(&watch).trim(), last);

    let jobs = hilt(&s.url, ADMIN, &["jobs", "list"]).await;
    let row = stdout(&jobs)
        .lines()
        .find(|l| l.split_whitespace().next() == Some(&job.to_string()))
        .map(str::to_owned)
        .unwrap_or_else(|| panic!("no row for job {job}: {}", stdout(&jobs)));
    let cells: Vec<&str> = row.split_whitespace().collect();
    assert_eq!(
        cells[1..5],
        ["succeeded", "hvil", &dataset.to_string(), "2000/2000"]
    );
    assert_eq!(cells[5], policy.to_string());

    let policies = hilt(
        &s.url,
        ADMIN,
        &["policies", "--dataset", &dataset.to_string()],
    )
    .await;
    let out = stdout(&policies);
    let rows: Vec<&str> = out.lines().skip(1).collect();
    assert_eq!(rows.len(), 1, "{out}");
    let cells: Vec<&str> = rows[0].split_whitespace().collect();
    assert_eq!(
        cells[..5],
        [
            &policy.to_string(),
            "hvil",
            &dataset.to_string(),
            &job.to_string(),
            "2000"
        ]
    );

    let rollout = hilt(
        &s.url,
        ADMIN,
        &[
            "rollout",
            "--policy",
            &policy.to_string(),
            "--episodes",
            "6",
            "--seed",
            "5",
        ],
    )
    .await;
    let out = stdout(&rollout);
    assert!(rollout.status.success(), "{out}\n{}", stderr(&rollout));
    assert!(
        out.contains(&format!(
            "policy {policy} on 6 BubbleSort episodes (seed 5): exact match "
        )),
        "{out}"
    );
    // The steps it reports are the steps the server answered, and every session was closed.
    let steps = number_after(&out, "steps: policy ");
    let teacher = number_after(&out, ", teacher ");
    assert!(steps > 0 && teacher > 0, "{out}");
    let metrics = String::from_utf8(s.get("/metrics").await.body).unwrap();
    assert!(
        metrics.contains(&format!("hilt_rollout_steps_total {steps}\n")),
        "{out}\n{metrics}"
    );
    assert!(metrics.contains("hilt_sessions_open 0\n"), "{metrics}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_refused_request_prints_the_problem_and_exits_non_zero() {
    let s = common::start().await;
    let demos = write_demos(s.dir.path(), 2, 2);
    let demos = demos.to_str().unwrap();

    let missing = hilt(&s.url, ADMIN, &["upload", "--dataset", "999", demos]).await;
    assert_eq!(missing.status.code(), Some(1));
    assert_eq!(
        stderr(&missing).trim(),
        "error: 404 Not Found: no dataset 999"
    );

    let dataset = s.bubblesort_dataset().await;
    let bad = s.dir.path().join("bad.ndjson");
    std::fs::write(
        &bad,
        "{\"task\":[2],\"steps\":[{\"observation\":[1,2],\"action\":\"swap\"},\
         {\"observation\":[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0],\"action\":null}]}\n",
    )
    .unwrap();
    let refused = hilt(
        &s.url,
        ADMIN,
        &[
            "upload",
            "--dataset",
            &dataset.to_string(),
            bad.to_str().unwrap(),
        ],
    )
    .await;
    assert_eq!(refused.status.code(), Some(1));
    let err = stderr(&refused);
    assert!(
        err.starts_with("error: 422 Unprocessable Entity: "),
        "{err}"
    );
    assert!(err.contains("(at /traces/0/steps/0/observation)"), "{err}");
    assert!(err.contains("(line 1)"), "{err}");
    assert_eq!(
        s.get(&format!("/v1/datasets/{dataset}")).await.json()["trace_count"],
        0
    );

    let unauthorized = hilt(&s.url, "not-a-token", &["policies"]).await;
    assert_eq!(unauthorized.status.code(), Some(1));
    assert!(
        stderr(&unauthorized).starts_with("error: 401 Unauthorized"),
        "{}",
        stderr(&unauthorized)
    );

    let nowhere = hilt("http://127.0.0.1:9", ADMIN, &["jobs", "list"]).await;
    assert_eq!(nowhere.status.code(), Some(1));
    assert!(
        stderr(&nowhere).contains("cannot reach the server at http://127.0.0.1:9"),
        "{}",
        stderr(&nowhere)
    );
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn watching_a_cancelled_job_exits_non_zero() {
    let s = common::start_with(|c| c.workers = 0).await;
    let dataset = s.bubblesort_dataset().await;
    assert_eq!(
        s.upload_ndjson(dataset, &short_demos(2, 4)).await.status,
        201
    );
    let train = hilt(
        &s.url,
        ADMIN,
        &[
            "train",
            "--dataset",
            &dataset.to_string(),
            "--preset",
            "bubblesort",
        ],
    )
    .await;
    let job = number_after(&stdout(&train), "job ");
    // No worker: the job stays queued, and cancelling a queued job ends it at once.
    assert_eq!(
        s.post(&format!("/v1/jobs/{job}/cancel"), &serde_json::json!({}))
            .await
            .status,
        200
    );
    let watch = hilt(&s.url, ADMIN, &["jobs", "watch", &job.to_string()]).await;
    assert_eq!(watch.status.code(), Some(1), "{}", stdout(&watch));
    assert_eq!(stderr(&watch).trim(), format!("error: job {job} cancelled"));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_hilt_token_the_cli_reads_the_admin_token_from_the_data_dir() {
    let s = common::start_with(|c| c.admin_token = None).await;
    let token = std::fs::read_to_string(s.dir.path().join("admin-token")).unwrap();
    let created = s
        .send(
            reqwest::Method::POST,
            "/v1/datasets",
            Some(token.trim()),
            Some("application/json"),
            br#"{"name":"d","preset":"bubblesort"}"#.to_vec(),
        )
        .await;
    assert_eq!(created.status, 201);
    let dataset = created.json()["id"].as_i64().unwrap();
    let (url, dir) = (s.url.clone(), s.dir.path().to_path_buf());
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new(env!("CARGO_BIN_EXE_hilt"))
            .args(["jobs", "list", "--dataset", &dataset.to_string()])
            .arg("--data-dir")
            .arg(&dir)
            .env("HILT_SERVER", url)
            .env_remove("HILT_TOKEN")
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        stdout(&out).starts_with("   id  status"),
        "{}",
        stdout(&out)
    );
    s.stop().await;
}

fn write_traces(path: &std::path::Path, specs: &[hilt::domain::TraceSpec]) {
    let mut body = String::new();
    for spec in specs {
        body.push_str(&serde_json::to_string(spec).unwrap());
        body.push('\n');
    }
    std::fs::write(path, body).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn upload_create_takes_a_hierarchy_that_refuses_bad_annotations_and_train_inherits_it() {
    // No worker: the job stays queued; what it inherited is in its answer.
    let s = common::start_with(|c| c.workers = 0).await;
    let schema = bubblesort::schema();
    let spec = bubblesort::hierarchy_spec();
    let dir = s.dir.path();
    let hierarchy = dir.join("hierarchy.json");
    std::fs::write(&hierarchy, serde_json::to_string(&spec).unwrap()).unwrap();
    let good = dir.join("good.ndjson");
    let demos: Vec<_> = bubblesort::generate(3, 6)
        .iter()
        .map(|t| t.to_spec(&schema))
        .collect();
    write_traces(&good, &demos);

    let up = hilt(
        &s.url,
        ADMIN,
        &[
            "upload",
            "--create",
            "own",
            "--preset",
            "bubblesort",
            "--hierarchy",
            hierarchy.to_str().unwrap(),
            good.to_str().unwrap(),
        ],
    )
    .await;
    assert!(up.status.success(), "{}", stderr(&up));
    let dataset = number_after(&stdout(&up), "created dataset ");
    let ds: hilt::wire::Dataset = s.get(&format!("/v1/datasets/{dataset}")).await.parse();
    assert_eq!(ds.hierarchy.as_ref(), Some(&spec));
    assert_eq!(ds.trace_count, 3);

    // `hilt train` without --preset or --hierarchy: HVIL trains on the dataset's.
    let train = hilt(
        &s.url,
        ADMIN,
        &["train", "--dataset", &dataset.to_string(), "--steps", "40"],
    )
    .await;
    assert!(train.status.success(), "{}", stderr(&train));
    let job = number_after(&stdout(&train), "job ");
    let stored: hilt::wire::Job = s.get(&format!("/v1/jobs/{job}")).await.parse();
    assert_eq!(stored.hierarchy.as_ref(), Some(&spec));

    // The preset's hierarchy by name; an annotation that does not replay refuses the upload.
    let mut bad = demos[0].clone();
    let ann = bad.annotation.as_mut().unwrap();
    let first = ann[0].iter().position(Option::is_some).unwrap();
    ann[0][first] = Some(hilt::domain::DecisionSpec::Call("bstep".into()));
    let bad_file = dir.join("bad.ndjson");
    write_traces(&bad_file, &[bad]);
    let refused = hilt(
        &s.url,
        ADMIN,
        &[
            "upload",
            "--create",
            "named",
            "--preset",
            "bubblesort",
            "--hierarchy-preset",
            "bubblesort",
            bad_file.to_str().unwrap(),
        ],
    )
    .await;
    assert_eq!(refused.status.code(), Some(1), "{}", stdout(&refused));
    let err = stderr(&refused);
    assert!(
        err.contains(&format!("(at /traces/0/annotation/0/{first})")),
        "{err}"
    );
    let named = number_after(&stdout(&refused), "created dataset ");
    let ds: hilt::wire::Dataset = s.get(&format!("/v1/datasets/{named}")).await.parse();
    assert_eq!((ds.hierarchy.as_ref(), ds.trace_count), (Some(&spec), 0));
    s.stop().await;
}

#[test]
fn gen_into_a_pipe_closed_early_exits_quietly() {
    use std::io::BufRead;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_hilt"))
        .args(["gen", "bubblesort", "--traces", "2000"])
        .env("RUST_BACKTRACE", "1")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("the hilt binary runs");
    // `hilt gen bubblesort | head -1`: one line read, then the pipe closed.
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert!(line.starts_with("{\"task\":"), "{line}");
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{:?}", out.status);
    assert_eq!(String::from_utf8_lossy(&out.stderr), "");
}
