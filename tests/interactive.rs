//! Interactive imitation over HTTP against a real server: rollouts over `/step`, the built-in
//! BubbleSort teacher's feedback on their recorded trajectories, aggregation in the dataset
//! and a warm-started retrain.

mod common;

use std::time::Duration;

use common::{is_terminal, start};
use hilt::envs::bubblesort::{self, Env, Judge};
use hilt::learn::feedback::{aggregate, choice_name, hg_dagger_feedback, Cost, Feedback, StepView};
use hilt::learn::rollout::Rollout;
use hilt::store::jobs::JobStatus;
use hilt::wire::Job;
use serde_json::{json, Value};

/// Trains an HVIL policy on a few short annotated demos; returns (dataset, policy).
async fn trained(s: &common::TestServer, extra: Value) -> (i64, i64, Job) {
    let ds = s.bubblesort_dataset().await;
    let demos: Vec<_> = [vec![2, 1], vec![3, 1, 2], vec![1, 2], vec![2, 3, 1]]
        .into_iter()
        .map(|v| bubblesort::demonstrate(Env::new(v)))
        .collect();
    assert_eq!(s.upload_ndjson(ds, &demos).await.status, 201);
    // The four demos alone (no images of them under the preset's invariance): a first
    // policy that still fails longer arrays, so that its rollouts draw feedback.
    let mut body = json!({"dataset_id": ds, "algorithm": "hvil", "preset": "bubblesort",
                          "config": {"steps": 600, "seed": 3, "invariant_images": 0}});
    for (k, v) in extra.as_object().unwrap() {
        body[k] = v.clone();
    }
    let a = s.post("/v1/jobs", &body).await;
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let id = a.json()["id"].as_i64().unwrap();
    let done = s.wait_job(id, Duration::from_secs(300), is_terminal).await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    (ds, done.policy_id.unwrap(), done)
}

/// Runs one episode over `/step` from `values`, stopping at the teacher's own length, and
/// finishes the session there (a no-op when the policy stopped by itself).
async fn roll_out(s: &common::TestServer, policy: i64, values: &[u8]) -> String {
    let mut env = Env::new(values.to_vec());
    let a = s
        .post(
            &format!("/v1/policies/{policy}/sessions"),
            &json!({"task": env.task()}),
        )
        .await;
    assert_eq!(a.status, 201);
    let id = a.json()["id"].as_str().unwrap().to_string();
    for _ in 0..bubblesort::trace_len(values) {
        let r = s
            .post(
                &format!("/v1/sessions/{id}/step"),
                &json!({"observation": env.observation()}),
            )
            .await
            .json();
        match r["action"].as_str() {
            Some(name) => env.act(bubblesort::ACTIONS.iter().position(|a| *a == name).unwrap()),
            None => break,
        }
    }
    let f = s
        .post(&format!("/v1/sessions/{id}/finish"), &json!({}))
        .await;
    assert_eq!(f.status, 200, "{}", String::from_utf8_lossy(&f.body));
    id
}

/// The session's recorded trajectory, read back into a rollout.
async fn trajectory(s: &common::TestServer, id: &str) -> (Rollout, Value) {
    let t = s.get(&format!("/v1/sessions/{id}/trajectory")).await;
    assert_eq!(t.status, 200, "{}", String::from_utf8_lossy(&t.body));
    let t = t.json();
    let steps: Vec<StepView> = serde_json::from_value(t["steps"].clone()).unwrap();
    let task = serde_json::from_value(t["task"].clone()).unwrap();
    let h = bubblesort::hierarchy();
    let r = Rollout::from_view(task, &steps, t["terminated"] == true, &h).unwrap();
    (r, t)
}

/// One piece of feedback as the API takes it.
fn feedback_json(f: &Feedback, r: &Rollout, dataset: i64, round: i64) -> Value {
    let h = bubblesort::hierarchy();
    let mut body = json!({"dataset_id": dataset, "round": round, "kind": f.kind().name()});
    match f {
        Feedback::FullInspection { passed } => body["passed"] = json!(passed),
        Feedback::LowLevelInspection { segment, passed } => {
            body["passed"] = json!(passed);
            body["segment"] = json!(segment);
        }
        Feedback::LowLevelLabels { segment, .. } => body["segment"] = json!(segment),
        _ => {}
    }
    if !f.labels().is_empty() {
        body["labels"] = f
            .labels()
            .iter()
            .map(|l| {
                let frame = &r.decision(l.at).unwrap().frame;
                json!({"step": l.at.step, "decision": l.at.decision,
                       "choice": choice_name(&h, frame, l.choice)})
            })
            .collect();
    }
    body
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_hg_dagger_round_runs_over_http_and_warm_retrains_a_new_policy() {
    let s = start().await;
    let (ds, first, _) = trained(&s, json!({})).await;

    // Round 1: roll out, let the built-in teacher judge each trajectory, send its feedback.
    let episodes: [&[u8]; 3] = [&[3, 1, 2], &[5, 3, 4, 1], &[7, 2, 9, 4, 1]];
    let mut cost = Cost::default();
    let (mut labelled, mut pieces) = (0, 0);
    for values in episodes {
        let id = roll_out(&s, first, values).await;
        let (rollout, t) = trajectory(&s, &id).await;
        assert_eq!(t["policy_id"], first);
        assert_eq!(
            t["segments"].as_array().unwrap().len(),
            rollout.segments().len()
        );
        // Every step shows its observation, action and call stack.
        assert!(t["steps"]
            .as_array()
            .unwrap()
            .iter()
            .all(|st| st["stack"][0] == "bubblesort" || st["action"].is_null()));
        let judge = Judge::new(Env::new(values.to_vec()));
        let feedback = hg_dagger_feedback(&judge, &rollout);
        // A session's labelled feedback trains as one labelled rollout, as the in-process
        // drivers aggregate it, however many requests carried it.
        labelled += usize::from(aggregate(&rollout, &feedback).is_some());
        for f in feedback {
            let a = s
                .post(
                    &format!("/v1/sessions/{id}/feedback"),
                    &feedback_json(&f, &rollout, ds, 1),
                )
                .await;
            assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
            let stored = a.json();
            assert_eq!(stored["kind"], f.kind().name());
            assert_eq!(stored["cost"], f.cost());
            assert_eq!(stored["round"], 1);
            assert_eq!(stored["session_id"], id);
            cost.add_feedback(&f);
            pieces += usize::from(!f.labels().is_empty());
        }
    }
    assert!(
        pieces > labelled,
        "some session had high- and low-level labels, posted apart: {pieces} pieces"
    );
    assert!(
        labelled > 0,
        "a policy from 4 short demos should fail a longer array"
    );

    // The dataset counts the expert's cost by kind.
    let summary = s.get(&format!("/v1/datasets/{ds}/feedback")).await.json();
    assert_eq!(summary["cost"]["full_inspection"], cost.full_inspections);
    assert_eq!(summary["cost"]["high_level_labels"], cost.high_level_labels);
    assert_eq!(summary["cost"]["low_level_labels"], cost.low_level_labels);
    assert_eq!(
        summary["cost"]["low_level_inspection"],
        cost.low_level_inspections
    );
    assert_eq!(summary["labels"], cost.labels());
    assert_eq!(summary["inspections"], cost.inspections());
    assert_eq!(summary["rounds"][0]["round"], 1);
    assert_eq!(summary["count"]["full_inspection"], episodes.len());

    // Aggregate and retrain from the first policy's weights.
    let a = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": ds, "algorithm": "hvil", "preset": "bubblesort",
                    "config": {"steps": 300, "seed": 4},
                    "warm_start": {"policy_id": first}}),
        )
        .await;
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let job: Job = a.parse();
    assert_eq!(job.warm_start.map(|w| w.policy_id), Some(first));
    let done = s
        .wait_job(job.id, Duration::from_secs(300), is_terminal)
        .await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    let second = done.policy_id.unwrap();
    assert_ne!(second, first);
    let p = s.get(&format!("/v1/policies/{second}")).await.json();
    assert_eq!(
        p["metrics"]["train_traces"],
        4 + labelled,
        "the demos and one labelled rollout per session with labels trained: {p}"
    );
    // The new policy rolls out.
    let id = roll_out(&s, second, &[2, 1]).await;
    assert_eq!(trajectory(&s, &id).await.1["policy_id"], second);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn feedback_and_warm_starts_are_validated_naming_the_field() {
    let s = start().await;
    let (ds, policy, _) = trained(&s, json!({})).await;
    let id = roll_out(&s, policy, &[3, 1, 2]).await;
    let (rollout, _) = trajectory(&s, &id).await;
    let post = |body: Value| {
        let s = &s;
        let id = id.clone();
        async move { s.post(&format!("/v1/sessions/{id}/feedback"), &body).await }
    };
    let cases = [
        (json!({"dataset_id": ds, "kind": "praise"}), "/kind"),
        (
            json!({"dataset_id": ds, "kind": "full_inspection"}),
            "/passed",
        ),
        (
            json!({"dataset_id": ds, "kind": "full_inspection", "passed": true, "round": -1}),
            "/round",
        ),
        (
            json!({"dataset_id": 999, "kind": "full_inspection", "passed": true}),
            "/dataset_id",
        ),
        (
            json!({"dataset_id": ds, "kind": "low_level_inspection", "passed": true, "segment": 99}),
            "/segment",
        ),
        (
            json!({"dataset_id": ds, "kind": "high_level_labels", "labels": []}),
            "/labels",
        ),
        (
            json!({"dataset_id": ds, "kind": "high_level_labels",
                   "labels": [{"step": 9999, "decision": 0, "choice": "bubble"}]}),
            "/labels/0/decision",
        ),
        (
            json!({"dataset_id": ds, "kind": "high_level_labels",
                   "labels": [{"step": 0, "decision": 0, "choice": "swap"}]}),
            "/labels/0/choice",
        ),
    ];
    for (body, pointer) in cases {
        let p = post(body.clone()).await.problem(422);
        assert_eq!(p["pointer"], pointer, "{body} → {p}");
    }
    // A label on a decision below the root is not a high-level label.
    let below = rollout.decisions().find(|(_, d)| d.depth > 0).unwrap().0;
    let p = post(json!({"dataset_id": ds, "kind": "high_level_labels",
                        "labels": [{"step": below.step, "decision": below.decision, "choice": null}]}))
    .await
    .problem(422);
    assert_eq!(p["pointer"], "/labels/0/decision");
    // Nothing was stored by the refused feedback.
    let summary = s.get(&format!("/v1/datasets/{ds}/feedback")).await.json();
    assert_eq!(summary["labels"], 0);
    assert_eq!(summary["inspections"], 0);
    assert_eq!(
        s.post(
            "/v1/sessions/nope/feedback",
            &json!({"dataset_id": ds, "kind": "full_inspection", "passed": true})
        )
        .await
        .problem(404)["status"],
        404
    );

    // A warm start names an existing policy of the same algorithm.
    let job = |ws: Value, algorithm: &str| {
        json!({"dataset_id": ds, "algorithm": algorithm, "preset": "bubblesort",
               "config": {"steps": 10}, "warm_start": ws})
    };
    for (body, pointer) in [
        (
            job(json!({"policy_id": 999}), "hvil"),
            "/warm_start/policy_id",
        ),
        (
            job(json!({"policy_id": policy}), "bc-lstm"),
            "/warm_start/policy_id",
        ),
        (job(json!({"id": policy}), "hvil"), "/warm_start"),
    ] {
        let p = s.post("/v1/jobs", &body).await.problem(422);
        assert!(
            p["pointer"].as_str().unwrap().starts_with(pointer),
            "{body} → {p}"
        );
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_finished_session_outlives_its_idle_timeout_for_feedback_while_an_idle_one_expires() {
    let s = common::start_with(|c| c.session_idle = Duration::from_secs(1)).await;
    let (ds, policy, _) = trained(&s, json!({})).await;
    let finished = roll_out(&s, policy, &[2, 1]).await;
    let (rollout, t) = trajectory(&s, &finished).await;
    assert_eq!(t["done"], true, "the policy sorts [2, 1]: {t}");
    assert!(rollout.terminated);
    let idle = s
        .post(
            &format!("/v1/policies/{policy}/sessions"),
            &json!({"task": [2.0]}),
        )
        .await
        .json()["id"]
        .as_str()
        .unwrap()
        .to_string();
    tokio::time::sleep(Duration::from_secs(3)).await;
    // The idle one's rollout state is gone: its episode must restart.
    let p = s.get(&format!("/v1/sessions/{idle}")).await.problem(410);
    assert_eq!(p["type"], "urn:hilt:problem:episode-must-restart");
    assert_eq!(p["title"], "Episode must restart", "{p}");
    assert_eq!(s.get(&format!("/v1/sessions/{finished}")).await.status, 200);
    let a = s
        .post(
            &format!("/v1/sessions/{finished}/feedback"),
            &json!({"dataset_id": ds, "kind": "full_inspection", "passed": true}),
        )
        .await;
    assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn feedback_on_an_unfinished_session_is_refused_and_identical_feedback_is_stored_once() {
    let s = start().await;
    let (ds, policy, _) = trained(&s, json!({})).await;
    let env = Env::new(vec![3, 1, 2]);
    let a = s
        .post(
            &format!("/v1/policies/{policy}/sessions"),
            &json!({"task": env.task()}),
        )
        .await;
    let id = a.json()["id"].as_str().unwrap().to_string();
    let step = s
        .post(
            &format!("/v1/sessions/{id}/step"),
            &json!({"observation": env.observation()}),
        )
        .await;
    assert_eq!(step.status, 200);
    let inspection =
        json!({"dataset_id": ds, "round": 2, "kind": "full_inspection", "passed": false});
    let p = s
        .post(&format!("/v1/sessions/{id}/feedback"), &inspection)
        .await
        .problem(409);
    assert!(
        p["detail"].as_str().unwrap().contains("has not finished"),
        "{p}"
    );
    let summary = s.get(&format!("/v1/datasets/{ds}/feedback")).await.json();
    assert_eq!(summary["inspections"], 0, "nothing stored");

    let f = s
        .post(&format!("/v1/sessions/{id}/finish"), &json!({}))
        .await;
    assert_eq!(f.status, 200);
    assert_eq!(f.json()["steps"].as_array().unwrap().len(), 1);
    let first = s
        .post(&format!("/v1/sessions/{id}/feedback"), &inspection)
        .await;
    assert_eq!(first.status, 201);
    // The same again, with `round` spelt the same and a field left to its default: the
    // stored one is answered, 200, and nothing is added.
    let again = s
        .post(&format!("/v1/sessions/{id}/feedback"), &inspection)
        .await;
    assert_eq!(again.status, 200);
    assert_eq!(again.json(), first.json());
    let other = s
        .post(
            &format!("/v1/sessions/{id}/feedback"),
            &json!({"dataset_id": ds, "round": 3, "kind": "full_inspection", "passed": false}),
        )
        .await;
    assert_eq!(other.status, 201);
    assert_ne!(other.json()["id"], first.json()["id"]);
    let summary = s.get(&format!("/v1/datasets/{ds}/feedback")).await.json();
    assert_eq!(summary["count"]["full_inspection"], 2);
    assert_eq!(summary["inspections"], 2);
    // Once finished, the session takes no more steps.
    let step = s
        .post(
            &format!("/v1/sessions/{id}/step"),
            &json!({"observation": env.observation()}),
        )
        .await;
    step.problem(409);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_trains_on_the_feedback_of_the_chosen_rounds_only() {
    let s = start().await;
    let (ds, policy, _) = trained(&s, json!({})).await;
    // Full labels on one rollout in each of rounds 1, 2 and 3.
    for (round, values) in [(1, &[3u8, 1, 2][..]), (2, &[2, 1]), (3, &[2, 3, 1])] {
        let id = roll_out(&s, policy, values).await;
        let (rollout, _) = trajectory(&s, &id).await;
        let judge = Judge::new(Env::new(values.to_vec()));
        let labels = hilt::learn::feedback::dagger_feedback(&judge, &rollout);
        let a = s
            .post(
                &format!("/v1/sessions/{id}/feedback"),
                &feedback_json(&labels[0], &rollout, ds, round),
            )
            .await;
        assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
    }
    let job = |rounds: Value| {
        json!({"dataset_id": ds, "algorithm": "hvil", "preset": "bubblesort",
               "config": {"steps": 100, "seed": 4, "feedback_rounds": rounds}})
    };
    for (rounds, pointer) in [
        (json!([]), "/config/feedback_rounds"),
        (json!([1, -2]), "/config/feedback_rounds/1"),
        (json!([2, 2]), "/config/feedback_rounds/1"),
    ] {
        let p = s.post("/v1/jobs", &job(rounds.clone())).await.problem(422);
        assert_eq!(p["pointer"], pointer, "{rounds} → {p}");
    }
    let a = s.post("/v1/jobs", &job(json!([1, 3]))).await;
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let id = a.json()["id"].as_i64().unwrap();
    let done = s.wait_job(id, Duration::from_secs(300), is_terminal).await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    let p = s
        .get(&format!("/v1/policies/{}", done.policy_id.unwrap()))
        .await
        .json();
    assert_eq!(
        p["metrics"]["train_traces"], 6,
        "the 4 demos and the labelled rollouts of rounds 1 and 3: {p}"
    );
    assert_eq!(p["train_config"]["feedback_rounds"], json!([1, 3]));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_finished_by_a_batch_step_is_in_the_database_when_the_answer_arrives() {
    let s = start().await;
    let (_, policy, _) = trained(&s, json!({})).await;
    let mut env = Env::new(vec![2, 1]);
    let id = s
        .post(
            &format!("/v1/policies/{policy}/sessions"),
            &json!({"task": env.task()}),
        )
        .await
        .json()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let db = s.open_db().await;
    let mut steps = 0;
    loop {
        let a = s
            .post(
                "/v1/sessions/batch",
                &json!({"steps": [{"session_id": id, "observation": env.observation()}]}),
            )
            .await
            .json();
        let r = &a["results"][0]["result"];
        steps += 1;
        let row = hilt::store::rollouts::get(&db.reader, &id)
            .await
            .unwrap()
            .unwrap();
        if r["done"] == true {
            let finished = row.finished.expect("stored before the answer");
            assert_eq!(finished.steps, steps);
            assert!(finished.terminated);
            break;
        }
        assert!(row.finished.is_none());
        assert!(steps < 100, "the policy sorts [2, 1]");
        env.act(
            bubblesort::ACTIONS
                .iter()
                .position(|a| r["action"] == *a)
                .unwrap(),
        );
    }
    db.close().await;
    s.stop().await;
}
