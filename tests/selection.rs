//! Model selection on held-out demonstrations (`config.select`), on a real server: refused at
//! submit where it cannot work, a sweep that names the chosen candidate and every run's
//! held-out figures on demos the runs did not train on, and a sweep killed mid-way that resumes
//! and ends as an uninterrupted one would.

mod common;

use std::time::Duration;

use common::child::{ndjson_lines, short_demos, Hilt};
use hilt::learn::{Selection, TrainConfig};
use hilt::store::jobs::JobStatus;
use serde_json::{json, Value};

/// Buttons a reactive policy presses: the observation is a one-hot of the button, all zeros
/// says stop.
const BUTTONS: usize = 6;

async fn buttons_dataset(s: &Hilt, demos: usize) -> i64 {
    let actions: Vec<String> = (0..BUTTONS).map(|b| format!("b{b}")).collect();
    let (status, v) = s
        .post(
            "/v1/datasets",
            json!({"name": "buttons", "observation_dim": BUTTONS, "actions": actions,
                   "task_dim": 1}),
        )
        .await;
    assert_eq!(status, 201, "{v}");
    let id = v["id"].as_i64().unwrap();
    let text: String = (0..demos)
        .map(|i| {
            let mut steps: Vec<Value> = (0..2 + i % 3)
                .map(|t| {
                    let b = (i * 5 + t * 7) % BUTTONS;
                    let mut o = vec![0.0; BUTTONS];
                    o[b] = 1.0;
                    json!({"observation": o, "action": format!("b{b}")})
                })
                .collect();
            steps.push(json!({"observation": vec![0.0; BUTTONS], "action": null}));
            json!({"task": [0.0], "steps": steps}).to_string() + "\n"
        })
        .collect();
    s.upload(id, text).await.unwrap();
    id
}

/// Submits a job; its status and body.
async fn submit(s: &Hilt, body: Value) -> (reqwest::StatusCode, Value) {
    s.post("/v1/jobs", body).await
}

/// Submits a job that must be refused with 422 at `pointer`.
async fn refused_at(s: &Hilt, body: Value, pointer: &str) {
    let (status, v) = submit(s, body).await;
    assert_eq!(status, 422, "{v}");
    assert_eq!(v["errors"][0]["pointer"], pointer, "{v}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_selection_is_refused_at_submit_where_it_cannot_hold_demos_out_or_passes_a_limit() {
    let dir = tempfile::tempdir().unwrap();
    let s = Hilt::start(dir.path(), 1, &[]);
    let one = buttons_dataset(&s, 1).await;
    let five = buttons_dataset(&s, 5).await;
    let job =
        |ds: i64, config: Value| json!({"dataset_id": ds, "algorithm": "bc-mlp", "config": config});

    // One demo: nothing to hold out and train on.
    let (status, v) = submit(&s, job(one, json!({"select": {}}))).await;
    assert_eq!(status, 422, "{v}");
    assert_eq!(v["errors"][0]["pointer"], "/config/select/holdout", "{v}");
    assert!(
        v["detail"].as_str().unwrap().contains("trains on 1 demo"),
        "{v}"
    );
    // Five, of which the validation split takes four.
    refused_at(
        &s,
        job(five, json!({"validation_split": 0.8, "select": {}})),
        "/config/select/holdout",
    )
    .await;
    // max_traces leaves one.
    refused_at(
        &s,
        job(five, json!({"max_traces": 1, "select": {}})),
        "/config/select/holdout",
    )
    .await;
    for holdout in [0.0, 0.6, -0.1] {
        refused_at(
            &s,
            job(five, json!({"select": {"holdout": holdout}})),
            "/config/select/holdout",
        )
        .await;
    }
    for samples in [0, 17] {
        refused_at(
            &s,
            job(five, json!({"select": {"samples": samples}})),
            "/config/select/samples",
        )
        .await;
    }
    refused_at(
        &s,
        job(five, json!({"select": {"candidates": [16]}})),
        "/config/select/candidates/0",
    )
    .await;
    refused_at(
        &s,
        job(
            five,
            json!({"select": {"candidates": [{"hidden": 8}, {"hidden": 0}]}}),
        ),
        "/config/select/candidates/1/hidden",
    )
    .await;
    refused_at(
        &s,
        job(
            five,
            json!({"select": {"candidates": [{"hidden": 8}, {"php_hidden": 8}]}}),
        ),
        "/config/select/candidates/1/php_hidden",
    )
    .await;
    let nine: Vec<Value> = (1..=9).map(|h| json!({"hidden": h})).collect();
    refused_at(
        &s,
        job(five, json!({"select": {"candidates": nine}})),
        "/config/select/candidates",
    )
    .await;
    refused_at(
        &s,
        job(
            five,
            json!({"restarts": 9, "select": {"candidates": [{"hidden": 4}, {"hidden": 8}]}}),
        ),
        "/config/select/candidates",
    )
    .await;
    for bad in [json!({"by": "elbo"}), json!({"holdut": 0.2})] {
        let (status, v) = submit(&s, job(five, json!({ "select": bad }))).await;
        assert_eq!(status, 422, "{bad}: {v}");
    }
    // A refit's starting point without a refit.
    refused_at(
        &s,
        job(five, json!({"select": {"refit_from": "chosen"}})),
        "/config/select/refit_from",
    )
    .await;
    // A warm start brings its own model.
    let (status, v) = submit(
        &s,
        json!({"dataset_id": five, "algorithm": "bc-mlp", "config": {"select": {}},
               "warm_start": {"policy_id": 1}}),
    )
    .await;
    assert_eq!(status, 422, "{v}");
    assert_eq!(v["errors"][0]["pointer"], "/config/select", "{v}");
    // Two demos are enough: one held out, one to train on.
    let (status, v) = submit(
        &s,
        job(five, json!({"steps": 8, "max_traces": 2, "select": {}})),
    )
    .await;
    assert_eq!(status, 202, "{v}");
}

/// Trains a bc-mlp selection on `dataset`; the succeeded job.
async fn select_job(s: &Hilt, dataset: i64, select: Value) -> hilt::wire::Job {
    let (status, v) = submit(
        s,
        json!({"dataset_id": dataset, "algorithm": "bc-mlp",
               "config": {"steps": 3000, "seed": 5, "select": select}}),
    )
    .await;
    assert_eq!(status, 202, "{v}");
    let id = v["id"].as_i64().unwrap();
    let job = s.wait_ended(id, Duration::from_secs(300)).await;
    assert_eq!(job.status, JobStatus::Succeeded, "{job:?}");
    job
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sweep_names_the_chosen_candidate_and_its_figures_on_demos_it_did_not_train_on() {
    let dir = tempfile::tempdir().unwrap();
    let s = Hilt::start(dir.path(), 1, &[]);
    let n = 20;
    let ds = buttons_dataset(&s, n).await;
    // One hidden unit cannot tell six buttons and the end apart; sixteen can.
    let select = json!({"holdout": 0.25, "candidates": [{"hidden": 1}, {"hidden": 16}]});
    let job = select_job(&s, ds, select.clone()).await;
    let sel: Selection = job.selection.clone().expect("a selection is reported");
    assert_eq!(sel.holdout_traces, 5, "{sel:?}");
    assert_eq!(sel.train_traces, 15, "{sel:?}");
    assert!(!sel.refit);
    assert_eq!(sel.runs.len(), 2, "{sel:?}");
    let (narrow, wide) = (&sel.runs[0], &sel.runs[1]);
    assert_eq!((narrow.candidate, wide.candidate), (0, 1));
    assert_eq!(narrow.model["hidden"], 1, "the run's full model: {sel:?}");
    assert_eq!(wide.model["hidden"], 16, "{sel:?}");
    assert_eq!(
        sel.chosen, 1,
        "the wide candidate explains the held-out demos: {sel:?}"
    );
    assert!(wide.log_likelihood > narrow.log_likelihood, "{sel:?}");
    assert_eq!(wide.exact_match, 1.0, "{sel:?}");
    assert!(wide.log_likelihood <= 0.0 && wide.log_likelihood_per_step <= 0.0);
    // A demo has 3 to 5 steps: the per-step figure is a third to a fifth of the per-demo one.
    assert!(wide.log_likelihood_per_step >= wide.log_likelihood / 3.0 - 1e-9);
    assert!(wide.log_likelihood_per_step <= wide.log_likelihood / 5.0 + 1e-9);
    // The held-out demos are distinct demos of the job, and the kept policy's fit is on the
    // other fifteen: what it trained on.
    let mut held = sel.held_out.clone();
    held.sort();
    held.dedup();
    assert_eq!(held.len(), 5, "{sel:?}");
    assert!(held.iter().all(|&i| i < n), "{sel:?}");
    let fit = job.training_fit.as_ref().unwrap();
    assert_eq!(fit.traces, 15, "{fit:?}");
    let policy: Value = s
        .get(&format!("/v1/policies/{}", job.policy_id.unwrap()))
        .await;
    assert_eq!(
        policy["metrics"]["selection"]["chosen"], 1,
        "the policy keeps the report: {policy}"
    );

    // Refitted: the same demos held out (the same seed), the winner then trained on all 20.
    let refit = select_job(
        &s,
        ds,
        json!({"holdout": 0.25, "refit": true, "candidates": [{"hidden": 1}, {"hidden": 16}]}),
    )
    .await;
    let rs = refit.selection.clone().unwrap();
    assert!(rs.refit);
    assert_eq!(
        rs.held_out, sel.held_out,
        "the seed decides the held-out demos"
    );
    assert_eq!(rs.runs, sel.runs, "the sweep is the same runs");
    assert_eq!(rs.chosen, 1);
    assert_eq!(refit.training_fit.as_ref().unwrap().traces, n);
    assert_eq!(refit.progress.total_steps, 3 * 3000);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sweep_killed_in_its_second_run_resumes_there_and_ends_as_an_uninterrupted_one() {
    let config: TrainConfig = serde_json::from_value(json!({
        "steps": 1200, "seed": 3, "checkpoint_every": 400,
        "select": {"holdout": 0.25, "samples": 4,
                   "candidates": [{"php_hidden": 8}, {"php_hidden": 16}]}
    }))
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let first = Hilt::start(dir.path(), 1, &[]);
    let ds = first.dataset().await;
    first
        .upload(ds, ndjson_lines(&short_demos(12, 8)).join("\n"))
        .await
        .unwrap();
    let job = first.job(ds, config.clone()).await;
    first
        .wait_job(job, Duration::from_secs(300), |j| {
            j.checkpoint_step.is_some_and(|s| s > 1200)
        })
        .await;
    first.kill();

    let second = Hilt::start(dir.path(), 2, &[]);
    let reference = second.job(ds, config).await;
    let done = second.wait_ended(job, Duration::from_secs(600)).await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    let from = done
        .resumed_from_step
        .expect("it resumed from its checkpoint");
    assert!((1600..2400).contains(&from), "in the second run: {from}");
    let reference = second.wait_ended(reference, Duration::from_secs(600)).await;
    assert_eq!(reference.status, JobStatus::Succeeded, "{reference:?}");
    assert!(reference.resumed_from_step.is_none());
    let (got, want) = (done.selection.unwrap(), reference.selection.unwrap());
    assert_eq!(got.runs.len(), 2);
    assert_eq!(
        got, want,
        "the first run's figures survive the kill and the second run's are the same"
    );
    assert_eq!(
        second.weights(done.policy_id.unwrap()).await,
        second.weights(reference.policy_id.unwrap()).await,
        "the kept model is the same, bit for bit"
    );
    eprintln!(
        "selection/resume: killed past step 1200 of 2400, resumed from {from}; chosen run {} \
         of 2 (held-out log-likelihood {:.3} vs {:.3})",
        got.chosen, got.runs[0].log_likelihood, got.runs[1].log_likelihood
    );
    second.kill();
}
