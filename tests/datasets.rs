//! Datasets against a real server (SQLite, and PostgreSQL on its run): a dataset given a hierarchy
//! refuses annotated uploads that do not replay through it. Deleting traces and datasets: the
//! counts follow, every dataset route forgets a deleted dataset, the policies made from it keep
//! serving and naming it, and nothing is deleted while a job on the data is queued. A job on a
//! dataset with a hierarchy inherits it. A job and a delete racing each other: one of them
//! wins whole (concurrent requests against the real server, many rounds).

mod common;

use std::time::Duration;

use common::child::http::Answer;
use common::{is_terminal, short_demos};
use hilt::domain::DecisionSpec;
use hilt::envs::bubblesort;
use hilt::store::jobs::JobStatus;
use hilt::wire::{CreateDataset, Dataset, DatasetHierarchy, Job, Policy, Uploaded};
use serde_json::{json, Value};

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
            &CreateDataset::preset("d", "bubblesort")
                .with_hierarchy(DatasetHierarchy::Preset("bubblesort".into())),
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

/// A BubbleSort dataset whose annotated uploads replay through the preset's hierarchy.
async fn dataset_with_hierarchy(s: &common::TestServer, hierarchy: DatasetHierarchy) -> Dataset {
    let made = s
        .post(
            "/v1/datasets",
            &CreateDataset::preset("d", "bubblesort").with_hierarchy(hierarchy),
        )
        .await;
    assert_eq!(made.status, 201, "{}", String::from_utf8_lossy(&made.body));
    made.parse()
}

#[tokio::test]
async fn a_job_on_a_dataset_with_a_hierarchy_inherits_it_when_it_gives_none() {
    let s = common::start_with(|c| c.workers = 0).await;
    let spec = bubblesort::hierarchy_spec();
    // Given as an object through the wire type, read back as given.
    let d = dataset_with_hierarchy(&s, DatasetHierarchy::Spec(spec.clone())).await;
    assert_eq!(d.hierarchy.as_ref(), Some(&spec));
    assert_eq!(
        s.upload_ndjson(d.id, &bubblesort::generate(2, 8))
            .await
            .status,
        201
    );

    let job: Job = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": d.id, "algorithm": "hvil", "config": {"steps": 40}}),
        )
        .await
        .parse();
    assert_eq!(job.hierarchy.as_ref(), Some(&spec), "{job:?}");
    let read: Job = s.get(&format!("/v1/jobs/{}", job.id)).await.parse();
    assert_eq!(read.hierarchy.as_ref(), Some(&spec));

    // A flat algorithm has no use for one and is given none.
    let flat: Job = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": d.id, "algorithm": "bc-mlp", "config": {"steps": 40}}),
        )
        .await
        .parse();
    assert_eq!(flat.hierarchy, None);

    // A job's own hierarchy is checked against the annotated traces like any: the maze's
    // does not even fit the schema, and one that cannot replay them names every trace.
    let maze = hilt::envs::get("maze").unwrap().hierarchy_spec();
    let p = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": d.id, "algorithm": "hvil", "hierarchy": maze}),
        )
        .await
        .problem(422);
    assert!(
        p["pointer"].as_str().unwrap().starts_with("/hierarchy"),
        "{p}"
    );
    // The same skeleton with `bstep` renamed: the annotations call a procedure it lacks.
    let renamed: Value = serde_json::from_str(
        &serde_json::to_string(&spec)
            .unwrap()
            .replace("\"bstep\"", "\"step\""),
    )
    .unwrap();
    let p = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": d.id, "algorithm": "hvil", "hierarchy": renamed}),
        )
        .await
        .problem(422);
    assert_eq!(p["traces"].as_array().map(Vec::len), Some(2), "{p}");

    // Without a hierarchy anywhere, HVIL is refused with the ways to give one.
    let plain = s.bubblesort_dataset().await;
    assert_eq!(s.upload_ndjson(plain, &short_demos(1, 2)).await.status, 201);
    let p = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": plain, "algorithm": "hvil"}),
        )
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/hierarchy");
    assert!(p["detail"].as_str().unwrap().contains("inherit"), "{p}");
    s.stop().await;
}

/// Cancels the job a race's accepted answer queued (so that the next round starts clean).
async fn cancel_queued(s: &common::TestServer, job: &Answer) {
    let id = job.parse::<Job>().id;
    let c = s.post(&format!("/v1/jobs/{id}/cancel"), &json!({})).await;
    assert_eq!(c.status, 200, "{}", String::from_utf8_lossy(&c.body));
}

/// A race round that ended other than one side winning whole.
fn unexpected(round: u64, job: &Answer, del: &Answer) -> ! {
    panic!(
        "round {round}: job {} {}, delete {} {}",
        job.status,
        String::from_utf8_lossy(&job.body),
        del.status,
        String::from_utf8_lossy(&del.body)
    )
}

/// Counts of how the rounds of a race ended, for the test's log.
#[derive(Debug, Default)]
struct Outcomes {
    job_won: usize,
    delete_won: usize,
    /// The delete went in while the job was being checked: the job was refused for it.
    refused_mid_check: usize,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_and_a_delete_of_its_dataset_sent_together_never_both_succeed() {
    // No worker: an accepted job stays queued, so a delete after it must be refused.
    let s = common::start_with(|c| c.workers = 0).await;
    let demos = bubblesort::generate(30, 21);
    let mut seen = Outcomes::default();
    for round in 0..24u64 {
        let ds = s.bubblesort_dataset().await;
        assert_eq!(s.upload_ndjson(ds, &demos).await.status, 201);
        let job = json!({"dataset_id": ds, "algorithm": "hvil", "preset": "bubblesort"});
        let (job, del) = tokio::join!(s.post("/v1/jobs", &job), async {
            // Staggered over the rounds, so the delete lands at every point of the submit.
            tokio::time::sleep(Duration::from_micros(1500 * (round % 8))).await;
            s.delete(&format!("/v1/datasets/{ds}")).await
        });
        match (job.status.as_u16(), del.status.as_u16()) {
            (202, 409) => {
                seen.job_won += 1;
                // The queued job's data is all there.
                let d: Dataset = s.get(&format!("/v1/datasets/{ds}")).await.parse();
                assert_eq!(d.trace_count, demos.len() as i64);
                cancel_queued(&s, &job).await;
            }
            (422, 204) => {
                seen.delete_won += 1;
                assert_eq!(job.problem(422)["pointer"], "/dataset_id");
                let listed = s.get(&format!("/v1/jobs?dataset_id={ds}")).await.json();
                assert!(listed["items"].as_array().unwrap().is_empty(), "{listed}");
            }
            _ => unexpected(round, &job, &del),
        }
    }
    eprintln!("{seen:?}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_and_a_delete_of_a_trace_it_was_checked_against_never_both_succeed() {
    let s = common::start_with(|c| c.workers = 0).await;
    let schema = bubblesort::schema();
    let good = bubblesort::generate(30, 22);
    // After them, a trace whose annotation the hierarchy cannot replay: a job on the first 30
    // traces is accepted, but once one of those is deleted the window takes this one in, so a
    // job checked before the delete must not be queued after it.
    let mut bad = bubblesort::generate(1, 23)[0].to_spec(&schema);
    let ann = bad.annotation.as_mut().unwrap();
    let first = ann[0].iter().position(Option::is_some).unwrap();
    ann[0][first] = Some(DecisionSpec::Call("no_such_procedure".into()));
    let mut seen = Outcomes::default();
    for round in 0..24u64 {
        let ds = s.bubblesort_dataset().await;
        let up: Uploaded = s.upload_ndjson(ds, &good).await.parse();
        let mut body = serde_json::to_vec(&bad).unwrap();
        body.push(b'\n');
        assert_eq!(s.upload(ds, "application/x-ndjson", body).await.status, 201);
        let job = json!({"dataset_id": ds, "algorithm": "hvil", "preset": "bubblesort",
                         "config": {"max_traces": good.len()}});
        let victim = up.trace_ids[(round as usize) % good.len()];
        let (job, del) = tokio::join!(s.post("/v1/jobs", &job), async {
            tokio::time::sleep(Duration::from_micros(1500 * (round % 8))).await;
            s.delete(&format!("/v1/traces/{victim}")).await
        });
        match (job.status.as_u16(), del.status.as_u16()) {
            (202, 409) => {
                seen.job_won += 1;
                assert_eq!(s.trace_count(ds).await, good.len() as i64 + 1);
                cancel_queued(&s, &job).await;
            }
            // Checked after the delete (the bad trace is in its window now), or while it ran.
            (422 | 409, 204) => {
                seen.delete_won += 1;
                let p = job.problem(job.status.as_u16());
                if job.status.as_u16() == 422 {
                    assert_eq!(p["pointer"], "/hierarchy", "{p}");
                } else {
                    seen.refused_mid_check += 1;
                    assert!(p["detail"].as_str().unwrap().contains("deleted"), "{p}");
                }
                assert_eq!(s.trace_count(ds).await, good.len() as i64);
            }
            _ => unexpected(round, &job, &del),
        }
    }
    eprintln!("{seen:?}");
    s.stop().await;
}
