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
