//! Rollouts that survive: the real `hilt serve` binary as a child process, SIGKILLed between a
//! finished rollout and the teacher's feedback on it. The recorded trajectory is in the
//! database before the finishing answer, so the feedback lands on the restarted server (and
//! on a second server sharing the database) and trains a job; a session that had not finished
//! answers that its episode must restart.

#[path = "common/child.rs"]
mod child;

use std::time::Duration;

use child::{ndjson_lines, Hilt};
use hilt::envs::bubblesort::{self, Env, Judge};
use hilt::learn::feedback::{choice_name, dagger_feedback, Feedback, StepView};
use hilt::learn::rollout::Rollout;
use hilt::learn::TrainConfig;
use hilt::store::jobs::JobStatus;
use reqwest::StatusCode;
use serde_json::{json, Value};

/// A dataset of four short annotated demos and an HVIL policy trained on them.
async fn trained(h: &Hilt) -> (i64, i64) {
    let ds = h.dataset().await;
    let demos: Vec<_> = [vec![2, 1], vec![3, 1, 2], vec![1, 2], vec![2, 3, 1]]
        .into_iter()
        .map(|v| bubblesort::demonstrate(Env::new(v)))
        .collect();
    h.upload(ds, ndjson_lines(&demos).join("\n")).await.unwrap();
    let job = h
        .job(
            ds,
            TrainConfig {
                steps: 600,
                seed: 3,
                ..TrainConfig::default()
            },
        )
        .await;
    let done = h.wait_ended(job, Duration::from_secs(300)).await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    (ds, done.policy_id.unwrap())
}

async fn open(h: &Hilt, policy: i64, env: &Env) -> String {
    let (status, v) = h
        .post(
            &format!("/v1/policies/{policy}/sessions"),
            json!({"task": env.task()}),
        )
        .await;
    assert_eq!(status, 201, "{v}");
    v["id"].as_str().unwrap().to_string()
}

/// Steps session `id` on `env` for at most `steps` steps; returns the last answer's `done`.
async fn step(h: &Hilt, id: &str, env: &mut Env, steps: usize) -> bool {
    for _ in 0..steps {
        let (status, r) = h
            .post(
                &format!("/v1/sessions/{id}/step"),
                json!({"observation": env.observation()}),
            )
            .await;
        assert_eq!(status, 200, "{r}");
        match r["action"].as_str() {
            Some(name) if r["done"] != true => {
                env.act(bubblesort::ACTIONS.iter().position(|a| *a == name).unwrap())
            }
            _ => return true,
        }
    }
    false
}

/// The trajectory a server answers for session `id`, and as a rollout.
async fn trajectory(h: &Hilt, id: &str) -> (Value, Rollout) {
    let t = h.get(&format!("/v1/sessions/{id}/trajectory")).await;
    let steps: Vec<StepView> = serde_json::from_value(t["steps"].clone()).unwrap();
    let task = serde_json::from_value(t["task"].clone()).unwrap();
    let r = Rollout::from_view(
        task,
        &steps,
        t["terminated"] == true,
        &bubblesort::hierarchy(),
    )
    .unwrap();
    (t, r)
}

/// Full labels (the teacher's choice at every decision) as the API takes them.
fn full_labels(f: &Feedback, r: &Rollout, dataset: i64) -> Value {
    let h = bubblesort::hierarchy();
    let labels: Vec<Value> = f
        .labels()
        .iter()
        .map(|l| {
            json!({"step": l.at.step, "decision": l.at.decision,
                   "choice": choice_name(&h, &r.decision(l.at).unwrap().frame, l.choice)})
        })
        .collect();
    json!({"dataset_id": dataset, "round": 1, "kind": "full_labels", "labels": labels})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_finished_rollout_survives_a_sigkill_and_its_feedback_trains_a_job() {
    let dir = tempfile::tempdir().unwrap();
    let h = Hilt::start(dir.path(), 1, &[]);
    let (ds, policy) = trained(&h).await;

    // One rollout to its end: the policy stops by itself, or the client cuts it at the
    // teacher's length and finishes it.
    let values = [5u8, 3, 4, 1];
    let mut env = Env::new(values.to_vec());
    let finished = open(&h, policy, &env).await;
    if !step(&h, &finished, &mut env, bubblesort::trace_len(&values)).await {
        let (status, t) = h
            .post(&format!("/v1/sessions/{finished}/finish"), json!({}))
            .await;
        assert_eq!(status, 200, "{t}");
        assert_eq!(t["done"], true);
        assert_eq!(t["terminated"], false, "cut, not terminated: {t}");
    }
    let (before, _) = trajectory(&h, &finished).await;
    assert_eq!(before["done"], true);
    // Another one, a few steps in, unfinished.
    let mut env2 = Env::new(vec![2, 1]);
    let running = open(&h, policy, &env2).await;
    assert!(!step(&h, &running, &mut env2, 1).await);
    h.kill();

    let h = Hilt::start(dir.path(), 1, &[]);
    // The unfinished session answers that its episode must restart, never a silent state.
    let (status, p) = h
        .post(
            &format!("/v1/sessions/{running}/step"),
            json!({"observation": env2.observation()}),
        )
        .await;
    assert_eq!(status, StatusCode::GONE, "{p}");
    assert_eq!(p["type"], "urn:hilt:problem:episode-must-restart");
    assert!(
        p["detail"].as_str().unwrap().contains("must restart"),
        "{p}"
    );
    let (status, p) = h
        .post(
            &format!("/v1/sessions/{running}/feedback"),
            json!({"dataset_id": ds, "kind": "full_inspection", "passed": true}),
        )
        .await;
    assert_eq!(status, StatusCode::CONFLICT, "{p}");
    // A session that never existed is still not found.
    let (status, _) = h
        .post(
            "/v1/sessions/0123456789abcdef0123456789abcdef/step",
            json!({"observation": env2.observation()}),
        )
        .await;
    assert_eq!(status, StatusCode::NOT_FOUND);

    // The finished one's trajectory is the one the killed server recorded.
    let (after, rollout) = trajectory(&h, &finished).await;
    assert_eq!(after, before);
    let judge = Judge::new(Env::new(values.to_vec()));
    let labels = dagger_feedback(&judge, &rollout);
    assert_eq!(labels.len(), 1);
    let (status, stored) = h
        .post(
            &format!("/v1/sessions/{finished}/feedback"),
            full_labels(&labels[0], &rollout, ds),
        )
        .await;
    assert_eq!(status, 201, "{stored}");
    assert_eq!(stored["cost"], labels[0].cost());
    // Stepping the finished session is refused as finished, not lost.
    let (status, _) = h
        .post(
            &format!("/v1/sessions/{finished}/step"),
            json!({"observation": env.observation()}),
        )
        .await;
    assert_eq!(status, StatusCode::CONFLICT);

    // A job on the dataset trains on the demos and the labelled rollout.
    let (status, v) = h
        .post(
            "/v1/jobs",
            json!({"dataset_id": ds, "algorithm": "hvil", "preset": "bubblesort",
                   "config": {"steps": 200, "seed": 4}, "warm_start": {"policy_id": policy}}),
        )
        .await;
    assert_eq!(status, 202, "{v}");
    let done = h
        .wait_ended(v["id"].as_i64().unwrap(), Duration::from_secs(300))
        .await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    let p = h
        .get(&format!("/v1/policies/{}", done.policy_id.unwrap()))
        .await;
    assert_eq!(
        p["metrics"]["train_traces"], 5,
        "the 4 demos and the labelled rollout: {p}"
    );
    h.kill();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rollout_finished_on_one_server_takes_feedback_on_another_sharing_the_database() {
    let dir = tempfile::tempdir().unwrap();
    let a = Hilt::start(dir.path(), 1, &[]);
    let (ds, policy) = trained(&a).await;
    let b = Hilt::start(dir.path(), 0, &[]);

    let mut env = Env::new(vec![3, 1, 2]);
    let id = open(&a, policy, &env).await;
    assert!(!step(&a, &id, &mut env, 2).await);
    // Server B does not hold A's running session: its episode cannot go on there.
    let (status, p) = b
        .post(
            &format!("/v1/sessions/{id}/step"),
            json!({"observation": env.observation()}),
        )
        .await;
    assert_eq!(status, StatusCode::GONE, "{p}");
    // Nor does it take feedback on it while unfinished.
    let inspection =
        json!({"dataset_id": ds, "round": 2, "kind": "full_inspection", "passed": false});
    let (status, _) = b
        .post(&format!("/v1/sessions/{id}/feedback"), &inspection)
        .await;
    assert_eq!(status, StatusCode::CONFLICT);

    let (status, _) = a
        .post(&format!("/v1/sessions/{id}/finish"), json!({}))
        .await;
    assert_eq!(status, 200);
    let (status, stored) = b
        .post(&format!("/v1/sessions/{id}/feedback"), &inspection)
        .await;
    assert_eq!(status, 201, "{stored}");
    assert_eq!(stored["policy_id"], policy);
    let summary = a.get(&format!("/v1/datasets/{ds}/feedback")).await;
    assert_eq!(summary["count"]["full_inspection"], 1);
    // Ids drawn on both servers never collide (the database refuses a second one).
    let mut ids = std::collections::HashSet::new();
    for server in [&a, &b, &a, &b] {
        assert!(ids.insert(open(server, policy, &env).await));
    }
    b.kill();
    a.kill();
}
