//! Training jobs and rollouts against a real server on port 0: the whole path from upload to
//! a rolled-out episode, validation at creation, cancel, SSE, leases and fencing.

mod common;

use std::time::Duration;

use common::{is_terminal, start, start_with, ADMIN};
use futures::StreamExt;
use hilt::envs::bubblesort::{self, Env};
use hilt::store::jobs as q;
use hilt::store::jobs::JobStatus;
use hilt::wire::Job;
use reqwest::Method;
use serde_json::{json, Value};

/// The values of `short_demos(count, seed)`'s arrays, drawn the same way.
fn short_arrays(count: usize, seed: u64) -> Vec<Vec<u8>> {
    use rand::Rng;
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(seed);
    (0..count)
        .map(|_| {
            let n = rng.random_range(2..=3);
            (0..n).map(|_| rng.random_range(0..10u8)).collect()
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_uploaded_dataset_trains_an_hvil_policy_that_rolls_out_the_teachers_episodes_over_step()
{
    let s = start().await;
    let ds = s.bubblesort_dataset().await;
    let demos = common::short_demos(4, 4);
    assert_eq!(s.upload_ndjson(ds, &demos).await.status, 201);

    let a = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": ds, "algorithm": "hvil", "preset": "bubblesort",
                    "config": {"steps": 3000, "seed": 1, "checkpoint_every": 1000}}),
        )
        .await;
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let job: Job = a.parse();
    assert_eq!(job.status, JobStatus::Queued);
    assert_eq!(job.progress.total_steps, 3000);
    let id = job.id;

    // Progress shows while it runs.
    let running = s
        .wait_job(id, Duration::from_secs(60), |j| {
            is_terminal(j) || (j.status == JobStatus::Running && j.progress.step > 0)
        })
        .await;
    if running.status == JobStatus::Running {
        assert_eq!(running.progress.total_steps, 3000);
        assert!(running.progress.kl.unwrap().is_finite());
        assert!(running.progress.eta_seconds.is_some());
        assert_eq!(running.attempt, 1);
    }
    let done = s.wait_job(id, Duration::from_secs(300), is_terminal).await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    assert_eq!(done.progress.step, 3000);
    let policy_id = done.policy_id.unwrap();

    // Policy metadata, weights and config.
    let p = s.get(&format!("/v1/policies/{policy_id}")).await.json();
    assert_eq!(p["algorithm"], "hvil");
    assert_eq!(p["dataset_id"], ds);
    assert_eq!(p["job_id"], id);
    assert_eq!(p["train_config"]["steps"], 3000);
    assert_eq!(p["metrics"]["steps"], 3000);
    assert!(p["created_at"].as_str().unwrap().ends_with('Z'));
    let w = s.get(&format!("/v1/policies/{policy_id}/weights")).await;
    assert_eq!(w.status, 200);
    assert_eq!(w.body.len() as i64, p["weights_bytes"].as_i64().unwrap());
    let header_len = u64::from_le_bytes(w.body[..8].try_into().unwrap()) as usize;
    let header: Value = serde_json::from_slice(&w.body[8..8 + header_len]).unwrap();
    assert!(
        header.as_object().unwrap().len() > 1,
        "safetensors with tensors in it"
    );
    let cfg = s
        .get(&format!("/v1/policies/{policy_id}/config.json"))
        .await
        .json();
    assert_eq!(cfg["algorithm"], "hvil");
    assert_eq!(cfg["hierarchy"]["root"], "bubblesort");
    let listed = s.get(&format!("/v1/datasets/{ds}/policies")).await.json();
    assert_eq!(listed["items"][0]["id"], policy_id);
    let checkpoints: i64 =
        sqlx::query_scalar("SELECT count(*) FROM job_checkpoints WHERE job_id = $1")
            .bind(id)
            .fetch_one(&s.server.state.db.reader)
            .await
            .unwrap();
    assert_eq!(checkpoints, 1, "the latest checkpoint is kept");

    // Evaluate on the dataset and on traces in the request.
    let e = s
        .post(
            &format!("/v1/policies/{policy_id}/evaluate"),
            &json!({"dataset_id": ds}),
        )
        .await
        .json();
    assert_eq!(e["traces"], 4);
    assert_eq!(e["exact_match"], 1.0, "{e}");
    let schema = bubblesort::schema();
    let e = s
        .post(
            &format!("/v1/policies/{policy_id}/evaluate"),
            &json!({"traces": [demos[0].to_spec(&schema)]}),
        )
        .await
        .json();
    assert_eq!(e["traces"], 1);
    let mut bad = demos[0].to_spec(&schema);
    bad.steps[1].observation.truncate(3);
    let p = s
        .post(
            &format!("/v1/policies/{policy_id}/evaluate"),
            &json!({"traces": [bad]}),
        )
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/traces/0/steps/1/observation");

    // Roll out each teacher's episode in the environment over /step.
    for (values, demo) in short_arrays(4, 4).into_iter().zip(&demos) {
        let mut env = Env::new(values);
        let a = s
            .post(
                &format!("/v1/policies/{policy_id}/sessions"),
                &json!({"task": env.task()}),
            )
            .await;
        assert_eq!(a.status, 201);
        let sid = a.json()["id"].as_str().unwrap().to_string();
        for t in 0..demo.len() {
            let r = s
                .post(
                    &format!("/v1/sessions/{sid}/step"),
                    &json!({"observation": env.observation().to_vec()}),
                )
                .await;
            assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
            let r = r.json();
            let teacher = demo.action(t).map(|a| bubblesort::ACTIONS[a]);
            assert_eq!(r["action"].as_str(), teacher, "step {t}");
            assert_eq!(r["done"], t + 1 == demo.len());
            if let Some(a) = demo.action(t) {
                assert_eq!(r["stack"][0], "bubblesort");
                env.act(a);
            }
        }
        assert!(env.is_sorted());
        let after = s
            .post(
                &format!("/v1/sessions/{sid}/step"),
                &json!({"observation": env.observation().to_vec()}),
            )
            .await;
        after.problem(409);
        assert_eq!(
            s.get(&format!("/v1/sessions/{sid}")).await.json()["steps"],
            demo.len()
        );
        assert_eq!(s.delete(&format!("/v1/sessions/{sid}")).await.status, 204);
        s.delete(&format!("/v1/sessions/{sid}")).await.problem(404);
    }

    // The stateless route plays the same episode with the state in the client's hands.
    let demo = &demos[1];
    let values = short_arrays(4, 4).swap_remove(1);
    let mut env = Env::new(values);
    let mut state: Option<String> = None;
    for t in 0..demo.len() {
        let body = match &state {
            None => json!({"task": env.task(), "observation": env.observation().to_vec()}),
            Some(st) => json!({"state": st, "observation": env.observation().to_vec()}),
        };
        let r = s
            .post(&format!("/v1/policies/{policy_id}/act"), &body)
            .await
            .json();
        assert_eq!(
            r["action"].as_str(),
            demo.action(t).map(|a| bubblesort::ACTIONS[a])
        );
        if let Some(a) = demo.action(t) {
            env.act(a);
        }
        state = Some(r["state"].as_str().unwrap().to_string());
    }
    let mut forged = state.clone().unwrap();
    forged.insert(2, 'x');
    let p = s
        .post(
            &format!("/v1/policies/{policy_id}/act"),
            &json!({"state": forged, "observation": env.observation().to_vec()}),
        )
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/state");

    // A batch step moves several sessions at once; a bad item fails alone.
    let mut envs: Vec<Env> = short_arrays(4, 4).into_iter().map(Env::new).collect();
    let mut sids = Vec::new();
    for env in &envs {
        let a = s
            .post(
                &format!("/v1/policies/{policy_id}/sessions"),
                &json!({"task": env.task()}),
            )
            .await;
        sids.push(a.json()["id"].as_str().unwrap().to_string());
    }
    let mut items: Vec<Value> = sids
        .iter()
        .zip(&envs)
        .map(|(sid, env)| json!({"session_id": sid, "observation": env.observation().to_vec()}))
        .collect();
    items.push(json!({"session_id": sids[0], "observation": [1.0]}));
    let r = s
        .post("/v1/sessions/batch", &json!({"steps": items}))
        .await
        .json();
    let results = r["results"].as_array().unwrap();
    assert_eq!(results.len(), 5);
    for (i, demo) in demos.iter().enumerate() {
        assert_eq!(results[i]["ok"], true);
        assert_eq!(
            results[i]["result"]["action"].as_str(),
            demo.action(0).map(|a| bubblesort::ACTIONS[a])
        );
        envs[i].act(demo.action(0).unwrap());
    }
    assert_eq!(results[4]["ok"], false);
    assert_eq!(results[4]["error"]["pointer"], "/steps/4/observation");

    // Bad rollout input is a 4xx, never a 500.
    let p = s
        .post(
            &format!("/v1/sessions/{}/step", sids[1]),
            &json!({"observation": [0.0, 1.0]}),
        )
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/observation");
    let p = s
        .post(
            &format!("/v1/policies/{policy_id}/sessions"),
            &json!({"task": [1.0, 2.0]}),
        )
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/task");
    s.post("/v1/sessions/nope/step", &json!({"observation": []}))
        .await
        .problem(404);
    s.post("/v1/policies/999/sessions", &json!({"task": [3.0]}))
        .await
        .problem(404);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_is_validated_before_it_is_queued_naming_the_field() {
    let s = start_with(|c| c.workers = 0).await;
    let empty = s.bubblesort_dataset().await;
    let ds = s.bubblesort_dataset().await;
    // Annotated teacher demos.
    assert_eq!(
        s.upload_ndjson(ds, &bubblesort::generate(3, 2))
            .await
            .status,
        201
    );

    let server = s;
    let s = &server;
    let job = |body: Value| async move { s.post("/v1/jobs", &body).await };
    let p = job(json!({"dataset_id": ds, "algorithm": "gpt", "preset": "bubblesort"}))
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/algorithm");
    let p = job(json!({"dataset_id": ds, "algorithm": "hvil", "preset": "bubblesort", "config": {"stpes": 5}})).await.problem(422);
    assert_eq!(p["pointer"], "/config/stpes");
    let p = job(json!({"dataset_id": ds, "algorithm": "hvil", "preset": "bubblesort", "config": {"steps": "many"}})).await.problem(422);
    assert_eq!(p["pointer"], "/config/steps");
    let p = job(json!({"dataset_id": ds, "algorithm": "hvil", "preset": "bubblesort", "config": {"batch_size": 0}})).await.problem(422);
    assert_eq!(p["pointer"], "/config/batch_size");
    let p = job(json!({"dataset_id": 999, "algorithm": "hvil", "preset": "bubblesort"}))
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/dataset_id");
    job(json!({"dataset_id": empty, "algorithm": "hvil", "preset": "bubblesort"}))
        .await
        .problem(409);
    let p = job(json!({"dataset_id": ds, "algorithm": "hvil"}))
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/hierarchy");
    let p = job(
        json!({"dataset_id": ds, "algorithm": "hvil", "preset": "bubblesort",
                       "hierarchy": {"root": "x", "procedures": []}}),
    )
    .await
    .problem(422);
    assert_eq!(p["pointer"], "/preset");
    let mut spec = serde_json::to_value(bubblesort::hierarchy_spec()).unwrap();
    spec["procedures"][1]["calls"][0] = json!("teleport");
    let p = job(json!({"dataset_id": ds, "algorithm": "hvil", "hierarchy": spec}))
        .await
        .problem(422);
    assert!(
        p["pointer"]
            .as_str()
            .unwrap()
            .starts_with("/hierarchy/procedures/1"),
        "{p}"
    );

    // A flat skeleton is valid for the schema but cannot replay the teacher's annotations.
    let flat = json!({"root": "main", "procedures": [
        {"name": "main", "calls": bubblesort::ACTIONS, "clocked": true}]});
    let p = job(json!({"dataset_id": ds, "algorithm": "hvil", "hierarchy": flat}))
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/hierarchy");
    assert!(
        p["trace_pointer"]
            .as_str()
            .unwrap()
            .starts_with("/annotation/"),
        "{p}"
    );
    assert!(p["trace_id"].is_i64());
    // Every annotated trace is named, not just the first.
    let named = p["traces"].as_array().unwrap();
    assert_eq!(named.len() as i64, annotated_count(s, ds).await, "{p}");
    assert_eq!(named[0]["trace_id"], p["trace_id"]);

    // The flat baselines need no hierarchy; defaults fill the config.
    let a = job(json!({"dataset_id": ds, "algorithm": "bc-mlp"})).await;
    assert_eq!(a.status, 202);
    let j = a.json();
    assert_eq!(j["config"]["batch_size"], 4);
    assert_eq!(j["config"]["steps"], 50000);
    assert!(j["hierarchy"].is_null());
    let list = s
        .get(&format!("/v1/jobs?dataset_id={ds}&status=queued"))
        .await
        .json();
    assert_eq!(list["items"].as_array().unwrap().len(), 1);
    s.get("/v1/jobs?status=sleeping").await.problem(400);
    server.stop().await;
}

/// Reads SSE events until one named `name` arrives; returns its data.
async fn next_event(
    stream: &mut (impl futures::Stream<Item = reqwest::Result<bytes::Bytes>> + Unpin),
    buf: &mut String,
    name: &str,
) -> Value {
    loop {
        while let Some(end) = buf.find("\n\n") {
            let block: String = buf.drain(..end + 2).collect();
            let mut event = "message";
            let mut data = String::new();
            for line in block.lines() {
                if let Some(e) = line.strip_prefix("event:") {
                    event = e.trim();
                } else if let Some(d) = line.strip_prefix("data:") {
                    data.push_str(d.trim_start());
                }
            }
            if event == name {
                return serde_json::from_str(&data).unwrap();
            }
        }
        let chunk = tokio::time::timeout(Duration::from_secs(60), stream.next())
            .await
            .expect("an event in time")
            .expect("the stream goes on")
            .unwrap();
        buf.push_str(std::str::from_utf8(&chunk).unwrap());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_stops_a_running_job_at_its_next_step_and_a_queued_one_at_once() {
    let s = start().await;
    let ds = s.bubblesort_dataset().await;
    assert_eq!(
        s.upload_ndjson(ds, &common::short_demos(3, 1)).await.status,
        201
    );
    let long = json!({"dataset_id": ds, "algorithm": "hvil", "preset": "bubblesort", "config": {"steps": 10_000_000}});
    let a = s.post("/v1/jobs", &long).await.json()["id"]
        .as_i64()
        .unwrap();
    let b = s.post("/v1/jobs", &long).await.json()["id"]
        .as_i64()
        .unwrap();

    // Follow job a over SSE.
    let res = s
        .http
        .get(format!("{}/v1/jobs/{a}/events", s.url))
        .bearer_auth(ADMIN)
        .send()
        .await
        .unwrap();
    assert_eq!(res.headers()["content-type"], "text/event-stream");
    let mut stream = res.bytes_stream();
    let mut buf = String::new();
    let first = next_event(&mut stream, &mut buf, "status").await;
    assert!(first["status"] == "queued" || first["status"] == "running");
    let progress = next_event(&mut stream, &mut buf, "progress").await;
    assert!(progress["step"].as_u64().unwrap() > 0);
    assert_eq!(progress["total_steps"], 10_000_000);

    // b waits behind a on the single worker: cancelled at once.
    let cb = s.post(&format!("/v1/jobs/{b}/cancel"), &json!({})).await;
    assert_eq!(cb.status, 200);
    assert_eq!(cb.json()["status"], "cancelled");

    let ca = s.post(&format!("/v1/jobs/{a}/cancel"), &json!({})).await;
    assert_eq!(ca.status, 202);
    assert_eq!(ca.json()["cancel_requested"], true);
    let end = next_event(&mut stream, &mut buf, "end").await;
    assert_eq!(end["status"], "cancelled");
    assert!(end["progress"]["step"].as_u64().unwrap() < 10_000_000);
    let j = s.wait_job(a, Duration::from_secs(30), is_terminal).await;
    assert_eq!(j.status, JobStatus::Cancelled);
    assert!(j.policy_id.is_none());
    let p = s
        .post(&format!("/v1/jobs/{a}/cancel"), &json!({}))
        .await
        .problem(409);
    assert_eq!(p["job_status"], "cancelled");
    s.post("/v1/jobs/4242/cancel", &json!({}))
        .await
        .problem(404);
    s.stop().await;
}

/// Puts a job in the queue and claims it at once for a worker that will never come back,
/// in one write transaction (so the server's own worker cannot get to it first).
async fn claim_for_a_dead_worker(
    db: &hilt::store::Db,
    dataset: i64,
    max_attempts: i64,
) -> q::JobRow {
    let mut tx = db.write().await.unwrap();
    let config = json!({"steps": 50, "seed": 1}).to_string();
    let config: hilt::learn::TrainConfig = serde_json::from_str(&config).unwrap();
    let config = serde_json::to_string(&config).unwrap();
    let hierarchy = serde_json::to_string(&bubblesort::hierarchy_spec()).unwrap();
    q::insert(
        &mut *tx,
        &q::NewJob {
            dataset_id: dataset,
            algorithm: "hvil",
            hierarchy_json: Some(&hierarchy),
            config_json: &config,
            max_attempts,
            warm_start_policy_id: None,
        },
    )
    .await
    .unwrap();
    let claimed = q::claim(&mut *tx, db.backend, "dead-worker", 300)
        .await
        .unwrap()
        .unwrap();
    tx.commit().await.unwrap();
    assert_eq!(claimed.attempt, 1);
    claimed
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_whose_worker_died_is_claimed_again_after_its_lease_and_the_old_attempt_is_fenced_off(
) {
    let s = start().await;
    let ds = s.bubblesort_dataset().await;
    assert_eq!(
        s.upload_ndjson(ds, &common::short_demos(3, 2)).await.status,
        201
    );
    let db = s.open_db().await;
    let job = claim_for_a_dead_worker(&db, ds, 3).await;

    let done = s
        .wait_job(job.id, Duration::from_secs(60), is_terminal)
        .await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    assert_eq!(done.attempt, 2);
    // The dead worker's writes, fenced by attempt 1, change nothing.
    assert_eq!(
        q::heartbeat(&db.writer, job.id, 1, 30_000, None)
            .await
            .unwrap(),
        None
    );
    assert!(!q::save_checkpoint(&db.writer, job.id, 1, 10, b"stale")
        .await
        .unwrap());
    assert!(!q::finish(
        &db.writer,
        job.id,
        1,
        q::JobStatus::Failed,
        Some("stale"),
        None,
        None
    )
    .await
    .unwrap());
    let again = s.get(&format!("/v1/jobs/{}", job.id)).await.json();
    assert_eq!(again["status"], "succeeded");
    assert!(again["error"].is_null());
    db.close().await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_that_loses_its_lease_on_its_last_attempt_fails_with_the_reason_recorded() {
    let s = start().await;
    let ds = s.bubblesort_dataset().await;
    assert_eq!(
        s.upload_ndjson(ds, &common::short_demos(2, 3)).await.status,
        201
    );
    let db = s.open_db().await;
    let job = claim_for_a_dead_worker(&db, ds, 1).await;
    let done = s
        .wait_job(job.id, Duration::from_secs(30), is_terminal)
        .await;
    assert_eq!(done.status, JobStatus::Failed);
    assert!(
        done.error.as_deref().unwrap().contains("lease expired"),
        "{done:?}"
    );
    assert_eq!(done.attempt, 1);
    db.close().await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_are_capped_and_idle_ones_expire() {
    let s = start_with(|c| {
        c.max_sessions = 2;
        c.session_idle = Duration::from_millis(600);
    })
    .await;
    let ds = s.bubblesort_dataset().await;
    assert_eq!(
        s.upload_ndjson(ds, &common::short_demos(2, 5)).await.status,
        201
    );
    let a = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": ds, "algorithm": "bc-mlp", "config": {"steps": 40}}),
        )
        .await
        .parse::<Job>();
    let done = s.wait_job(a.id, Duration::from_secs(60), is_terminal).await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    let policy = done.policy_id.unwrap();
    let server = s;
    let s = &server;
    let open = |task: f32| async move {
        s.post(
            &format!("/v1/policies/{policy}/sessions"),
            &json!({"task": [task]}),
        )
        .await
    };
    assert_eq!(open(2.0).await.status, 201);
    assert_eq!(open(3.0).await.status, 201);
    let full = open(4.0).await;
    full.problem(429);
    assert!(full.headers.contains_key("retry-after"));
    tokio::time::sleep(Duration::from_millis(1200)).await;
    assert_eq!(open(5.0).await.status, 201, "idle sessions were closed");
    let m = String::from_utf8(
        s.send(Method::GET, "/metrics", None, None, Vec::new())
            .await
            .body,
    )
    .unwrap();
    assert!(m.contains("hilt_sessions_expired_total 2"), "{m}");
    server.stop().await;
}

/// The queue alone, without a server: many claimers at once (on PostgreSQL, each on its own
/// connection, racing through `FOR UPDATE SKIP LOCKED`; on SQLite, queued on the one writer).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_claimers_take_every_queued_job_exactly_once() {
    const JOBS: usize = 120;
    const CLAIMERS: usize = 6;
    let dir = tempfile::tempdir().unwrap();
    let db = hilt::store::Db::connect(&common::pg::location(dir.path()), CLAIMERS as u32)
        .await
        .unwrap();
    let ds = hilt::store::datasets::insert(&db.writer, "queue", &bubblesort::schema())
        .await
        .unwrap();
    for _ in 0..JOBS {
        q::insert(
            &db.writer,
            &q::NewJob {
                dataset_id: ds.id,
                algorithm: "bc-mlp",
                hierarchy_json: None,
                config_json: "{}",
                max_attempts: 3,
                warm_start_policy_id: None,
            },
        )
        .await
        .unwrap();
    }
    let claimers: Vec<_> = (0..CLAIMERS)
        .map(|c| {
            let db = db.clone();
            tokio::spawn(async move {
                let mut mine = Vec::new();
                loop {
                    let mut tx = db.write().await.unwrap();
                    let job = q::claim(&mut *tx, db.backend, &format!("claimer-{c}"), 60_000)
                        .await
                        .unwrap();
                    tx.commit().await.unwrap();
                    match job {
                        Some(j) => mine.push((j.id, j.attempt)),
                        None => return mine,
                    }
                }
            })
        })
        .collect();
    let mut all = Vec::new();
    for c in claimers {
        all.extend(c.await.unwrap());
    }
    assert_eq!(all.len(), JOBS, "every job claimed once, none twice");
    assert!(all.iter().all(|&(_, attempt)| attempt == 1), "{all:?}");
    let mut ids: Vec<i64> = all.iter().map(|&(id, _)| id).collect();
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids.len(), JOBS, "no job handed out twice");
    let running = q::count_by_status(&db.reader).await.unwrap();
    assert_eq!(running, vec![("running".to_string(), JOBS as i64)]);
    db.close().await;
}

/// How many annotated traces a dataset holds.
async fn annotated_count(s: &common::TestServer, ds: i64) -> i64 {
    s.get(&format!("/v1/datasets/{ds}")).await.json()["annotated_count"]
        .as_i64()
        .unwrap()
}
