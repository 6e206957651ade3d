//! A task nobody tuned for, on a real server: the job's result says how well the policy fits
//! its own training demos, and warns when it underfits.

mod common;

use std::time::Duration;

use common::child::Hilt;
use serde_json::{json, Value};

/// A dataset of a two-button schema: `observation_dim` 2, actions `a` and `b`, task `[0]`.
async fn buttons(s: &Hilt) -> i64 {
    let (status, v) = s
        .post(
            "/v1/datasets",
            json!({"name": "buttons", "observation_dim": 2, "actions": ["a", "b"], "task_dim": 1}),
        )
        .await;
    assert_eq!(status, 201, "{v}");
    v["id"].as_i64().unwrap()
}

/// NDJSON of `traces`, each a list of `(observation, action)` steps, `None` ending it.
fn ndjson(traces: &[Vec<([f32; 2], Option<&str>)>]) -> String {
    traces
        .iter()
        .map(|steps| {
            let steps: Vec<Value> = steps
                .iter()
                .map(|(o, a)| json!({"observation": o, "action": a}))
                .collect();
            json!({"task": [0.0], "steps": steps}).to_string() + "\n"
        })
        .collect()
}

/// Trains bc-mlp with `hidden` units for `steps` traces; the finished job.
async fn train_mlp(s: &Hilt, dataset: i64, hidden: usize, steps: usize) -> Value {
    let (status, v) = s
        .post(
            "/v1/jobs",
            json!({"dataset_id": dataset, "algorithm": "bc-mlp",
                   "config": {"steps": steps, "seed": 1, "model": {"hidden": hidden}}}),
        )
        .await;
    assert_eq!(status, 202, "{v}");
    let id = v["id"].as_i64().unwrap();
    let job = s.wait_ended(id, Duration::from_secs(300)).await;
    assert_eq!(job.status.as_str(), "succeeded", "{job:?}");
    s.get(&format!("/v1/jobs/{id}")).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_policy_that_cannot_fit_its_demos_is_warned_and_one_that_fits_is_not() {
    let dir = tempfile::tempdir().unwrap();
    let s = Hilt::start(dir.path(), 1, &[]);

    // Reactive demos: the observation names the button to press, `[0, 0]` says stop.
    let reactive = buttons(&s).await;
    let demos: Vec<_> = (0..20)
        .map(|i| {
            let mut steps: Vec<([f32; 2], Option<&str>)> = (0..1 + i % 4)
                .map(|t| {
                    if (i + t) % 2 == 0 {
                        ([1.0, 0.0], Some("a"))
                    } else {
                        ([0.0, 1.0], Some("b"))
                    }
                })
                .collect();
            steps.push(([0.0, 0.0], None));
            steps
        })
        .collect();
    s.upload(reactive, ndjson(&demos)).await.unwrap();
    let fits = train_mlp(&s, reactive, 16, 3_000).await;
    let fit = &fits["training_fit"];
    assert_eq!(fit["traces"], 20, "{fits}");
    assert_eq!(fit["exact_match"], 1.0, "{fits}");
    assert_eq!(fit["underfits"], false, "{fits}");
    assert!(fit["warning"].is_null(), "{fits}");

    // Demos a reactive policy cannot fit: the same observation asks for `a`, then `b`, then
    // the end, so no MLP, however wide, reproduces one of them (and this one is one unit wide).
    let memory = buttons(&s).await;
    let same = [1.0, 1.0];
    let demos = vec![vec![(same, Some("a")), (same, Some("b")), (same, None)]; 10];
    s.upload(memory, ndjson(&demos)).await.unwrap();
    let underfits = train_mlp(&s, memory, 1, 500).await;
    let fit = &underfits["training_fit"];
    assert_eq!(fit["traces"], 10, "{underfits}");
    assert_eq!(fit["exact_match"], 0.0, "{underfits}");
    assert_eq!(fit["underfits"], true, "{underfits}");
    let warning = fit["warning"].as_str().unwrap();
    assert!(
        warning.starts_with("the policy underfits: it reproduces only 0% of 10"),
        "{warning}"
    );
    assert!(warning.contains("php_hidden"), "{warning}");
}

/// The README's "Your own task" walk-through, as written there.
const TIDY_DEMO: &str = r#"{"task":[1],"steps":[{"observation":[0,0],"action":"step"},{"observation":[1,0],"action":"step"},{"observation":[2,0],"action":"grab"},{"observation":[2,1],"action":"step"},{"observation":[1,1],"action":"put"},{"observation":[1,0],"action":null}],"annotation":[["move_one","walk","step"],["step"],[null,"grab"],["walk","step"],[null,"put"],[null,null]]}"#;

fn tidy_job(dataset: i64) -> Value {
    json!({"dataset_id": dataset, "algorithm": "hvil", "config": {"steps": 40},
           "hierarchy": {"root": "tidy", "procedures": [
               {"name": "tidy", "calls": ["move_one"]},
               {"name": "move_one", "calls": ["walk", "grab", "put"]},
               {"name": "walk", "calls": ["step"]}]}})
}

async fn tidy_dataset(s: &Hilt, name: &str) -> i64 {
    let (status, v) = s
        .post(
            "/v1/datasets",
            json!({"name": name, "observation_dim": 2, "actions": ["step", "grab", "put"],
                   "task_dim": 1}),
        )
        .await;
    assert_eq!(status, 201, "{v}");
    v["id"].as_i64().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_readmes_own_task_walk_through_trains_and_refuses_a_return_before_a_first_step() {
    let dir = tempfile::tempdir().unwrap();
    let s = Hilt::start(dir.path(), 1, &[]);

    let tidy = tidy_dataset(&s, "tidy").await;
    let ids = s.upload(tidy, format!("{TIDY_DEMO}\n")).await.unwrap();
    assert_eq!(ids.len(), 1);
    let plain = TIDY_DEMO
        .split(r#","annotation""#)
        .next()
        .unwrap()
        .to_string()
        + "}";
    assert_eq!(s.upload(tidy, format!("{plain}\n")).await.unwrap().len(), 1);
    let (status, v) = s.post("/v1/jobs", tidy_job(tidy)).await;
    assert_eq!(status, 202, "the three-level annotation replays: {v}");
    let id = v["id"].as_i64().unwrap();
    let job = s.wait_ended(id, Duration::from_secs(300)).await;
    assert_eq!(job.status.as_str(), "succeeded", "{job:?}");
    let fit = job.training_fit.expect("a succeeded job reports its fit");
    assert_eq!(fit.traces, 2);
    assert!(
        fit.underfits,
        "two demos and 40 traces are not learnt: {fit:?}"
    );
    assert!(fit.warning.unwrap().starts_with("the policy underfits"));

    // Roll it out: its first step goes down the three levels to an action.
    let policy = job.policy_id.unwrap();
    let (status, session) = s
        .post(
            &format!("/v1/policies/{policy}/sessions"),
            json!({"task": [1]}),
        )
        .await;
    assert_eq!(status, 201, "{session}");
    let sid = session["id"].as_str().unwrap();
    let (status, step) = s
        .post(
            &format!("/v1/sessions/{sid}/step"),
            json!({"observation": [0, 0]}),
        )
        .await;
    assert_eq!(status, 200, "{step}");
    assert_eq!(step["stack"][0], "tidy", "{step}");
    assert_eq!(step["done"], false, "{step}");

    // `walk` returning before its first step, at step 3.
    let bad = tidy_dataset(&s, "tidy-bad").await;
    let demo = TIDY_DEMO.replace(r#"["walk","step"]"#, r#"["walk",null,"step"]"#);
    // Refused when the job is created, or already at upload where the dataset knows its
    // hierarchy: either way with the place in the trace.
    let res = reqwest::Client::new()
        .post(format!("{}/v1/datasets/{bad}/traces", s.url))
        .bearer_auth(common::ADMIN)
        .header("content-type", "application/x-ndjson")
        .body(format!("{demo}\n"))
        .send()
        .await
        .unwrap();
    let (status, v) = if res.status() == 201 {
        s.post("/v1/jobs", tidy_job(bad)).await
    } else {
        let status = res.status();
        (
            status,
            serde_json::from_slice(&res.bytes().await.unwrap()).unwrap(),
        )
    };
    assert_eq!(status, 422, "{v}");
    assert!(v.to_string().contains("/annotation/3/1"), "{v}");
    assert!(
        v["detail"]
            .as_str()
            .unwrap()
            .contains(r#"decision Return of procedure "walk" is not allowed here"#),
        "{v}"
    );
}
