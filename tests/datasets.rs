//! Datasets against a real server (SQLite, and PostgreSQL on its run): a dataset given a hierarchy
//! refuses annotated uploads that do not replay through it. Deleting traces and datasets: the
//! counts follow, every dataset route forgets a deleted dataset, the policies made from it keep
//! serving and naming it, and nothing is deleted while a job on the data is queued.

mod common;

use std::time::Duration;

use common::{is_terminal, short_demos};
use hilt::domain::DecisionSpec;
use hilt::envs::bubblesort;
use hilt::store::jobs::JobStatus;
use hilt::wire::{Dataset, Job, Policy, Uploaded};
use serde_json::json;

#[tokio::test]
async fn a_deleted_trace_leaves_its_dataset_and_its_counts() {
    let s = common::start().await;
    let ds = s.bubblesort_dataset().await;
    let demos = short_demos(3, 11);
    let up: Uploaded = s.upload_ndjson(ds, &demos).await.parse();
    let gone = up.trace_ids[1];

    let a = s.delete(&format!("/v1/traces/{gone}")).await;
    assert_eq!(a.status, 204, "{}", String::from_utf8_lossy(&a.body));
    let d: Dataset = s.get(&format!("/v1/datasets/{ds}")).await.parse();
    assert_eq!(d.trace_count, 2);
    assert_eq!(d.step_count, up.steps - demos[1].len() as i64);
    let listed = s.get(&format!("/v1/datasets/{ds}/traces")).await.json();
    let ids: Vec<i64> = listed["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["id"].as_i64().unwrap())
        .collect();
    assert_eq!(ids, vec![up.trace_ids[0], up.trace_ids[2]]);

    // A second delete, and a trace that never was, are 404.
    s.delete(&format!("/v1/traces/{gone}")).await.problem(404);
    s.delete("/v1/traces/999999").await.problem(404);
    s.stop().await;
}

#[tokio::test]
async fn a_read_token_cannot_delete_a_trace_or_a_dataset() {
    let s = common::start().await;
    let ds = s.bubblesort_dataset().await;
    let up: Uploaded = s.upload_ndjson(ds, &short_demos(1, 3)).await.parse();
    let read = s
        .post("/v1/tokens", &json!({"scope": "read", "name": "r"}))
        .await
        .json()["token"]
        .as_str()
        .unwrap()
        .to_string();
    let del = |path: String| {
        let read = read.clone();
        let s = &s;
        async move {
            s.send(reqwest::Method::DELETE, &path, Some(&read), None, vec![])
                .await
        }
    };
    del(format!("/v1/traces/{}", up.trace_ids[0]))
        .await
        .problem(403);
    del(format!("/v1/datasets/{ds}")).await.problem(403);
    let d: Dataset = s.get(&format!("/v1/datasets/{ds}")).await.parse();
    assert_eq!(d.trace_count, 1);
    s.stop().await;
}

#[tokio::test]
async fn a_policy_trained_on_a_deleted_dataset_still_serves_and_names_it() {
    let s = common::start().await;
    let ds = s.bubblesort_dataset().await;
    let up: Uploaded = s.upload_ndjson(ds, &short_demos(2, 5)).await.parse();
    let job: Job = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": ds, "algorithm": "bc-mlp", "config": {"steps": 40}}),
        )
        .await
        .parse();
    let done = s
        .wait_job(job.id, Duration::from_secs(60), is_terminal)
        .await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    let policy = done.policy_id.unwrap();

    let a = s.delete(&format!("/v1/datasets/{ds}")).await;
    assert_eq!(a.status, 204, "{}", String::from_utf8_lossy(&a.body));

    // Every dataset route forgets it; its traces are gone with it.
    for path in [
        format!("/v1/datasets/{ds}"),
        format!("/v1/datasets/{ds}/traces"),
        format!("/v1/datasets/{ds}/traces.ndjson"),
    ] {
        s.get(&path).await.problem(404);
    }
    let listed = s.get("/v1/datasets").await.json();
    assert!(listed["items"].as_array().unwrap().is_empty(), "{listed}");
    s.delete(&format!("/v1/traces/{}", up.trace_ids[0]))
        .await
        .problem(404);
    s.delete(&format!("/v1/datasets/{ds}")).await.problem(404);
    s.upload_ndjson(ds, &short_demos(1, 1)).await.problem(404);
    let p = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": ds, "algorithm": "bc-mlp", "config": {"steps": 40}}),
        )
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/dataset_id", "{p}");

    // The policy and its job keep their provenance, and the policy still acts.
    let p: Policy = s.get(&format!("/v1/policies/{policy}")).await.parse();
    assert_eq!(p.dataset_id, ds);
    let j: Job = s.get(&format!("/v1/jobs/{}", job.id)).await.parse();
    assert_eq!(j.dataset_id, ds);
    let opened = s
        .post(
            &format!("/v1/policies/{policy}/sessions"),
            &json!({"task": [2.0]}),
        )
        .await;
    assert_eq!(
        opened.status,
        201,
        "{}",
        String::from_utf8_lossy(&opened.body)
    );
    s.stop().await;
}

#[tokio::test]
async fn nothing_is_deleted_while_a_job_on_the_dataset_is_queued() {
    // No worker: the job stays queued.
    let s = common::start_with(|c| c.workers = 0).await;
    let ds = s.bubblesort_dataset().await;
    let up: Uploaded = s.upload_ndjson(ds, &short_demos(2, 7)).await.parse();
    let job: Job = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": ds, "algorithm": "bc-mlp", "config": {"steps": 40}}),
        )
        .await
        .parse();
    assert_eq!(job.status, JobStatus::Queued);

    let p = s.delete(&format!("/v1/datasets/{ds}")).await.problem(409);
    assert!(p["detail"].as_str().unwrap().contains("cancel"), "{p}");
    s.delete(&format!("/v1/traces/{}", up.trace_ids[0]))
        .await
        .problem(409);
    let d: Dataset = s.get(&format!("/v1/datasets/{ds}")).await.parse();
    assert_eq!(d.trace_count, 2);

    // Once the job is cancelled, both deletes go through.
    let c = s
        .post(&format!("/v1/jobs/{}/cancel", job.id), &json!({}))
        .await;
    assert!(
        c.status.is_success(),
        "{}",
        String::from_utf8_lossy(&c.body)
    );
    s.wait_job(job.id, Duration::from_secs(10), is_terminal)
        .await;
    assert_eq!(
        s.delete(&format!("/v1/traces/{}", up.trace_ids[0]))
            .await
            .status,
        204
    );
    assert_eq!(s.delete(&format!("/v1/datasets/{ds}")).await.status, 204);
    s.stop().await;
}

#[tokio::test]
async fn a_dataset_with_a_hierarchy_refuses_an_upload_whose_annotation_does_not_replay() {
    let s = common::start().await;
    let schema = bubblesort::schema();
    // A hierarchy that does not fit the schema is refused, and no dataset is made.
    let p = s
        .post(
            "/v1/datasets",
            &json!({"name": "d", "preset": "bubblesort", "hierarchy": "maze"}),
        )
        .await
        .problem(422);
    assert!(
        p["pointer"].as_str().unwrap().starts_with("/hierarchy"),
        "{p}"
    );
    assert!(s.get("/v1/datasets").await.json()["items"]
        .as_array()
        .unwrap()
        .is_empty());

    let made = s
        .post(
            "/v1/datasets",
            &json!({"name": "d", "preset": "bubblesort", "hierarchy": "bubblesort"}),
        )
        .await;
    assert_eq!(made.status, 201, "{}", String::from_utf8_lossy(&made.body));
    let d: Dataset = made.parse();
    assert_eq!(d.hierarchy, Some(bubblesort::hierarchy_spec()));
    let read: Dataset = s.get(&format!("/v1/datasets/{}", d.id)).await.parse();
    assert_eq!(read.hierarchy, d.hierarchy);

    // Annotated demonstrations of the teacher replay: they go in.
    let good = bubblesort::generate(2, 4);
    assert_eq!(s.upload_ndjson(d.id, &good).await.status, 201);

    // One whose root calls what it cannot refuses the whole upload, naming step and decision.
    let mut bad = bubblesort::generate(1, 5)[0].to_spec(&schema);
    let ann = bad.annotation.as_mut().unwrap();
    let first = ann[0].iter().position(Option::is_some).unwrap();
    ann[0][first] = Some(DecisionSpec::Call("no_such_procedure".into()));
    let mut body = Vec::new();
    for spec in [good[0].to_spec(&schema), bad] {
        serde_json::to_writer(&mut body, &spec).unwrap();
        body.push(b'\n');
    }
    let p = s
        .send(
            reqwest::Method::POST,
            &format!("/v1/datasets/{}/traces", d.id),
            Some(common::ADMIN),
            Some("application/x-ndjson"),
            body.clone(),
        )
        .await
        .problem(422);
    assert_eq!(
        p["pointer"],
        format!("/traces/1/annotation/0/{first}"),
        "{p}"
    );
    assert!(
        p["detail"]
            .as_str()
            .unwrap()
            .contains(&format!("step 0, decision {first}")),
        "{p}"
    );
    let after: Dataset = s.get(&format!("/v1/datasets/{}", d.id)).await.parse();
    assert_eq!(
        after.trace_count, 2,
        "nothing of the refused upload is stored"
    );

    // A dataset without a hierarchy takes the same upload (a job then judges it).
    let plain = s.bubblesort_dataset().await;
    let a = s
        .send(
            reqwest::Method::POST,
            &format!("/v1/datasets/{plain}/traces"),
            Some(common::ADMIN),
            Some("application/x-ndjson"),
            body,
        )
        .await;
    assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
    s.stop().await;
}
