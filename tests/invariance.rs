//! An invariance a schema declares, against a real server (SQLite, and PostgreSQL on its run):
//! the `bubblesort` preset declares its digits ordinal, and a job on it trains on images of
//! its demos by default, or as many as it asks for; a job asking for images of a schema that
//! declares none is refused at submit, naming the field, as is a bad declaration.

mod common;

use std::time::Duration;

use common::{is_terminal, short_demos};
use hilt::envs::bubblesort;
use hilt::store::jobs::JobStatus;
use hilt::wire::{CreateDataset, Dataset, Job, Policy};
use serde_json::json;

/// Trains an `hvil` job of `config` on `dataset` to its end: the policy's metrics.
async fn trained_metrics(
    s: &common::TestServer,
    dataset: i64,
    config: serde_json::Value,
) -> serde_json::Value {
    let body = json!({"dataset_id": dataset, "algorithm": "hvil", "preset": "bubblesort",
                      "config": config});
    let a = s.post("/v1/jobs", &body).await;
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let job: Job = a.parse();
    let done = s
        .wait_job(job.id, Duration::from_secs(120), is_terminal)
        .await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    let p: Policy = s
        .get(&format!("/v1/policies/{}", done.policy_id.unwrap()))
        .await
        .parse();
    p.metrics
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_on_a_schema_that_declares_an_invariance_trains_on_images_of_its_demos() {
    let s = common::start().await;
    let ds = s.bubblesort_dataset().await;
    let d: Dataset = s.get(&format!("/v1/datasets/{ds}")).await.parse();
    assert_eq!(
        serde_json::to_value(d.schema.ordinal()).unwrap(),
        json!({"size": 10, "blocks": [0, 11]}),
        "{d:?}"
    );
    assert_eq!(d.preset.as_deref(), Some("bubblesort"));
    assert_eq!(s.upload_ndjson(ds, &short_demos(4, 5)).await.status, 201);
    let small = json!({"steps": 8, "model": {"php_hidden": 8, "posterior_samples": 1}});

    // By default nine images per demo; the demos alone are what `train_traces` counts.
    let m = trained_metrics(&s, ds, small.clone()).await;
    assert_eq!(
        (m["invariant_images"].as_u64(), m["train_traces"].as_u64()),
        (Some(9), Some(4)),
        "{m}"
    );
    // As many as the job asks for; none at 0, and then the metrics do not mention them.
    let mut three = small.clone();
    three["invariant_images"] = json!(3);
    assert_eq!(trained_metrics(&s, ds, three).await["invariant_images"], 3);
    let mut none = small;
    none["invariant_images"] = json!(0);
    assert!(trained_metrics(&s, ds, none)
        .await
        .get("invariant_images")
        .is_none());
    s.stop().await;
}

#[tokio::test]
async fn images_without_a_declared_invariance_and_bad_declarations_are_refused_naming_the_field() {
    let s = common::start().await;
    // BubbleSort's data without its declaration: the same preset, no images to draw.
    let spec = bubblesort::schema().without_ordinal().into();
    let a = s
        .post("/v1/datasets", &CreateDataset::schema("plain", spec))
        .await;
    assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
    let plain: Dataset = a.parse();
    assert_eq!(plain.preset.as_deref(), Some("bubblesort"));
    assert_eq!(
        s.upload_ndjson(plain.id, &short_demos(3, 6)).await.status,
        201
    );
    let job = |config: serde_json::Value| json!({"dataset_id": plain.id, "algorithm": "hvil", "preset": "bubblesort", "config": config});
    let p = s
        .post("/v1/jobs", &job(json!({"invariant_images": 2})))
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/config/invariant_images", "{p}");
    assert!(
        p["detail"]
            .as_str()
            .unwrap()
            .contains("declares no invariance"),
        "{p}"
    );
    let p = s
        .post("/v1/jobs", &job(json!({"invariant_images": 65})))
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/config/invariant_images", "{p}");
    // 0 is accepted (and is what it gets by default).
    let a = s
        .post("/v1/jobs", &job(json!({"invariant_images": 0, "steps": 1})))
        .await;
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));

    // On the preset, the most a job may ask for.
    let ds = s.bubblesort_dataset().await;
    assert_eq!(s.upload_ndjson(ds, &short_demos(2, 7)).await.status, 201);
    let most = json!({"dataset_id": ds, "algorithm": "hvil", "preset": "bubblesort",
                      "config": {"invariant_images": 64, "steps": 1}});
    assert_eq!(s.post("/v1/jobs", &most).await.status, 202);

    // A declaration whose blocks overlap, or run past the observation.
    for (ordinal, pointer) in [
        (json!({"size": 10, "blocks": [0, 5]}), "/ordinal/blocks/1"),
        (json!({"size": 10, "blocks": [15]}), "/ordinal/blocks/0"),
        (json!({"size": 1, "blocks": [0]}), "/ordinal/size"),
    ] {
        let body = json!({"name": "bad", "observation_dim": 22, "actions": ["a"],
                          "ordinal": ordinal});
        let p = s.post("/v1/datasets", &body).await.problem(422);
        assert_eq!(p["pointer"], pointer, "{ordinal}: {p}");
    }
    s.stop().await;
}
