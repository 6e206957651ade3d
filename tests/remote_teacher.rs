//! `hilt hg-dagger` against a real `hilt serve`, the teacher a separate process speaking the
//! teacher protocol (JSON lines): the built-in `hilt teacher bubblesort`, so that the test
//! needs no Python. One full round: rollouts over sessions, the teacher's feedback stored in
//! the dataset at the cost the server counts, and a warm retrain from the rolled-out policy.

#[path = "common/child.rs"]
mod child;

use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use child::{ndjson_lines, Hilt, ADMIN};
use hilt::envs::bubblesort;
use hilt::learn::feedback::demonstration_cost;
use hilt::learn::TrainConfig;
use hilt::store::jobs::JobStatus;
use hilt::wire::{Alias, AliasHistory, FeedbackSummary, Job, Policy};
use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_hilt");
/// The teaching stream of `hilt experiment interactive`'s seed 0.
const TEACHING_SEED: u64 = 20_000;
const DEMOS: usize = 6;

/// A server with a dataset of `DEMOS` annotated demonstrations (the first instances of the
/// teaching stream) and an HVIL policy trained on them: (server, dataset, policy).
async fn trained(dir: &Path) -> (Hilt, i64, i64) {
    let hilt = Hilt::start(dir, 1, &[]);
    let ds = hilt.dataset().await;
    let demos = bubblesort::generate(DEMOS, TEACHING_SEED);
    hilt.upload(ds, ndjson_lines(&demos).join("\n"))
        .await
        .unwrap();
    let config = TrainConfig {
        steps: 300,
        seed: 0,
        ..TrainConfig::default()
    };
    let job = hilt.job(ds, config).await;
    let done = hilt.wait_ended(job, Duration::from_secs(300)).await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    let policy = done.policy_id.unwrap();
    (hilt, ds, policy)
}

/// The moves of dataset `ds`'s alias `production`, newest first: (from, to).
async fn production_moves(hilt: &Hilt, ds: i64) -> Vec<(Option<i64>, i64)> {
    let history: AliasHistory = serde_json::from_value(
        hilt.get(&format!("/v1/datasets/{ds}/aliases/production/history"))
            .await,
    )
    .unwrap();
    assert_eq!(
        (history.dataset_id, history.name.as_str()),
        (ds, "production")
    );
    history
        .moves
        .iter()
        .map(|m| (m.from_policy_id, m.to_policy_id))
        .collect()
}

fn hilt_cli(server: &str, args: &[&str]) -> Output {
    Command::new(BIN)
        .args(args)
        .args(["--server", server])
        .env("HILT_TOKEN", ADMIN)
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("the hilt binary runs")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_remote_hg_dagger_round_stores_the_teachers_feedback_at_the_servers_cost_retrains_and_moves_the_alias(
) {
    let dir = tempfile::tempdir().unwrap();
    let (hilt, ds, p0) = trained(dir.path()).await;
    let out = dir.path().join("rounds.jsonl");
    let teacher = format!("{BIN} teacher bubblesort --seed {TEACHING_SEED} --skip {DEMOS}");
    let (ds_s, p0_s) = (ds.to_string(), p0.to_string());
    let run = hilt_cli(
        &hilt.url,
        &[
            "hg-dagger",
            "--teacher",
            &teacher,
            "--dataset",
            &ds_s,
            "--policy",
            &p0_s,
            "--rounds",
            "1",
            "--episodes",
            "3",
            "--round-steps",
            "200",
            "--evaluate",
            &ds_s,
            "--out",
            out.to_str().unwrap(),
            "--alias",
            "production",
        ],
    );
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "hilt hg-dagger failed: {stderr}");
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(stdout.contains("| hg-dagger | 1 |"), "{stdout}");

    let rows: Vec<Value> = std::fs::read_to_string(&out)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), 2, "the start and one round: {rows:?}");
    let (start, round) = (&rows[0], &rows[1]);

    // The start: the dataset's cost is its demonstrations' (HierDemo).
    let h = bubblesort::hierarchy();
    let demo_labels: u64 = bubblesort::generate(DEMOS, TEACHING_SEED)
        .iter()
        .map(|t| demonstration_cost(&h, t).unwrap().labels())
        .sum();
    assert_eq!(start["round"], 0);
    assert_eq!(start["policy_id"], p0);
    assert_eq!(start["labels"], demo_labels);
    assert_eq!(start["inspections"], 0);

    // The round's feedback is in the dataset, costed as the client counted it.
    let summary: FeedbackSummary =
        serde_json::from_value(hilt.get(&format!("/v1/datasets/{ds}/feedback")).await).unwrap();
    assert_eq!(summary.rounds.len(), 1, "{summary:?}");
    assert_eq!(summary.rounds[0].round, 1);
    let counted = |kind: &str| round["round_cost"][kind].as_i64().unwrap();
    let kinds = [
        ("full_inspection", "full_inspections"),
        ("full_labels", "full_labels"),
        ("high_level_labels", "high_level_labels"),
        ("low_level_labels", "low_level_labels"),
        ("low_level_inspection", "low_level_inspections"),
    ];
    for (kind, slot) in kinds {
        assert_eq!(summary.rounds[0].cost[kind], counted(slot), "{kind}");
        assert_eq!(round["server_round_cost"][slot], round["round_cost"][slot]);
    }
    // One full inspection per rollout, and nothing flat DAgger would ask for.
    assert_eq!(summary.count["full_inspection"], 3);
    assert_eq!(summary.cost["full_labels"], 0);
    assert_eq!(round["rollouts"], 3);
    assert_eq!(
        round["labels"].as_u64().unwrap(),
        demo_labels + summary.labels as u64
    );
    assert_eq!(round["inspections"].as_i64().unwrap(), summary.inspections);
    // A policy trained on 6 demos for 300 items fails somewhere: the teacher labelled.
    assert!(summary.labels > 0, "{summary:?}");

    // The retrain: a new policy, warm-started from the one rolled out, on the same dataset.
    let p1 = round["policy_id"].as_i64().unwrap();
    assert_ne!(p1, p0);
    let policy: Policy =
        serde_json::from_value(hilt.get(&format!("/v1/policies/{p1}")).await).unwrap();
    assert_eq!(policy.dataset_id, ds);
    assert_eq!(Some(policy.job_id), round["job_id"].as_i64());
    let job: Job =
        serde_json::from_value(hilt.get(&format!("/v1/jobs/{}", policy.job_id)).await).unwrap();
    assert_eq!(job.warm_start.map(|w| w.policy_id), Some(p0));
    assert_eq!(job.config.steps, 200);
    assert_eq!(job.config.seed, 1, "round 1 of seed 0: 1000·0 + 1");
    let em = round["exact_match"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&em), "{em}");

    // p0 is a policy of the dataset: the alias pointed at it for the rollouts, then moved to
    // the retrained policy, and its history records both moves, newest first.
    let alias: Alias = serde_json::from_value(
        hilt.get(&format!("/v1/datasets/{ds}/aliases/production"))
            .await,
    )
    .unwrap();
    assert_eq!((alias.policy_id, alias.previous_policy_id), (p1, Some(p0)));
    assert_eq!(alias.moves, 2);
    assert_eq!(
        production_moves(&hilt, ds).await,
        vec![(Some(p0), p1), (None, p0)]
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_teacher_that_cannot_answer_stops_the_round_with_its_reason_and_nothing_is_stored() {
    let dir = tempfile::tempdir().unwrap();
    let (hilt, ds, p0) = trained(dir.path()).await;
    let (ds_s, p0_s) = (ds.to_string(), p0.to_string());
    let run = hilt_cli(
        &hilt.url,
        &[
            "hg-dagger",
            "--teacher",
            r#"read request; echo '{"error": "out of instances"}'"#,
            "--dataset",
            &ds_s,
            "--policy",
            &p0_s,
        ],
    );
    assert_eq!(run.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("the teacher could not answer reset: out of instances"),
        "{stderr}"
    );
    let summary: FeedbackSummary =
        serde_json::from_value(hilt.get(&format!("/v1/datasets/{ds}/feedback")).await).unwrap();
    assert_eq!((summary.labels, summary.inspections), (0, 0));
    assert_eq!(hilt.policies_of(ds).await.len(), 1, "no retrain");
}

/// Runs `hilt METHOD` for one round of 3 episodes with the built-in teacher (the instances
/// after the initial demos) and the `extra` arguments; the rows it wrote.
fn one_round(
    hilt: &Hilt,
    dir: &Path,
    method: &str,
    ds: i64,
    p0: i64,
    extra: &[&str],
) -> Vec<Value> {
    let out = dir.join(format!("{method}.jsonl"));
    let teacher = format!("{BIN} teacher bubblesort --seed {TEACHING_SEED} --skip {DEMOS}");
    let (ds_s, p0_s) = (ds.to_string(), p0.to_string());
    let run = hilt_cli(
        &hilt.url,
        &[
            method,
            "--teacher",
            &teacher,
            "--dataset",
            &ds_s,
            "--policy",
            &p0_s,
            "--episodes",
            "3",
            "--round-steps",
            "100",
            "--out",
            out.to_str().unwrap(),
        ]
        .iter()
        .chain(extra)
        .copied()
        .collect::<Vec<_>>(),
    );
    assert!(
        run.status.success(),
        "hilt {method} failed: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    std::fs::read_to_string(&out)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_remote_dagger_round_posts_one_full_labelling_a_rollout_and_h_bc_uploads_the_teachers_demos(
) {
    let dir = tempfile::tempdir().unwrap();
    let (hilt, ds, p0) = trained(dir.path()).await;

    let rows = one_round(&hilt, dir.path(), "dagger", ds, p0, &[]);
    let round = &rows[1];
    let summary: FeedbackSummary =
        serde_json::from_value(hilt.get(&format!("/v1/datasets/{ds}/feedback")).await).unwrap();
    // One full labelling per rollout, nothing else, costed alike on both sides.
    assert_eq!(summary.count["full_labels"], 3, "{summary:?}");
    assert_eq!(summary.inspections, 0);
    assert!(summary.labels > 0);
    assert_eq!(round["round_cost"]["full_labels"], summary.labels);
    assert_eq!(round["round_cost"], round["server_round_cost"]);

    // h-BC on a dataset of its own: the next three instances' demonstrations, uploaded and
    // counted as their decisions.
    let hbc = hilt.dataset().await;
    let demos = bubblesort::generate(DEMOS, TEACHING_SEED);
    hilt.upload(hbc, ndjson_lines(&demos).join("\n"))
        .await
        .unwrap();
    let rows = one_round(
        &hilt,
        dir.path(),
        "h-bc",
        hbc,
        p0,
        &["--alias", "production"],
    );
    let h = bubblesort::hierarchy();
    let next = &bubblesort::generate(DEMOS + 3, TEACHING_SEED)[DEMOS..];
    let labels: u64 = next
        .iter()
        .map(|t| demonstration_cost(&h, t).unwrap().labels())
        .sum();
    assert_eq!(rows[1]["demos"], 3);
    assert_eq!(
        rows[1]["labels"].as_u64().unwrap(),
        rows[0]["labels"].as_u64().unwrap() + labels
    );
    let traces: Value = hilt.get(&format!("/v1/datasets/{hbc}")).await;
    assert_eq!(traces["trace_count"], (DEMOS + 3) as i64);
    let policies = hilt.policies_of(hbc).await;
    assert_eq!(
        policies.len(),
        1,
        "the round's retrain, on the h-BC dataset"
    );
    assert_eq!(Some(policies[0].id), rows[1]["policy_id"].as_i64());
    // p0 was trained on the other dataset, so the alias starts at the round's retrain.
    assert_eq!(
        production_moves(&hilt, hbc).await,
        vec![(None, policies[0].id)]
    );
}
