//! Goal-conditioned behaviour cloning with hindsight relabelling (issue 18 item 4): a schema
//! declares its goal dimensions, a job's `config.relabel` rewrites each demonstration's
//! commanded goal with one it reached, and the goal-conditioned policy that trains on it
//! reaches goals that plain BC on the same demonstrations cannot tell apart.

mod common;

use std::time::Duration;

use common::child::Hilt;
use hilt::domain::{Schema, Trace, TraceSpec};
use hilt::learn::relabel::{cuts, Relabel, RelabelStrategy};
use serde_json::{json, Value};

/// A line world: observation `[x, v, g]` (position, a velocity that is not part of the goal,
/// the commanded goal); `achieved` is `x`, `desired` is `g`.
fn line_schema(name: &str) -> Value {
    json!({"name": name, "observation_dim": 3, "actions": ["left", "right"],
           "goal": {"achieved": [0], "desired": [2]}})
}

async fn create(s: &Hilt, body: Value) -> i64 {
    let (status, v) = s.post("/v1/datasets", body).await;
    assert_eq!(status, 201, "{v}");
    v["id"].as_i64().unwrap()
}

async fn upload(s: &Hilt, dataset: i64, lines: &[Value]) {
    let body: String = lines.iter().map(|l| l.to_string() + "\n").collect();
    s.upload(dataset, body).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn goal_dimensions_and_the_relabel_option_are_refused_with_pointers() {
    let dir = tempfile::tempdir().unwrap();
    let s = Hilt::start(dir.path(), 0, &[]);
    let bad = [
        (json!({"achieved": [], "desired": []}), "/goal/achieved"),
        (json!({"achieved": [0, 1], "desired": [2]}), "/goal/desired"),
        (json!({"achieved": [0], "desired": [3]}), "/goal/desired/0"),
        (
            json!({"achieved": [0, 0], "desired": [1, 2]}),
            "/goal/achieved/1",
        ),
        (json!({"achieved": [0], "desired": [0]}), "/goal/desired/0"),
    ];
    for (goal, pointer) in bad {
        let (status, v) = s
            .post(
                "/v1/datasets",
                json!({"name": "bad", "observation_dim": 3, "actions": ["left"], "goal": goal}),
            )
            .await;
        assert_eq!(status, 422, "{goal}: {v}");
        assert_eq!(v["pointer"], pointer, "{goal}: {v}");
    }
    // The goal is given back with the schema.
    let (status, v) = s.post("/v1/datasets", line_schema("line")).await;
    assert_eq!(status, 201, "{v}");
    assert_eq!(v["goal"], json!({"achieved": [0], "desired": [2]}), "{v}");
    let with_goal = v["id"].as_i64().unwrap();
    let without = create(
        &s,
        json!({"name": "no-goal", "observation_dim": 3, "actions": ["left", "right"]}),
    )
    .await;
    let demo = json!({"steps": [
        {"observation": [0.0, 0.0, 1.0], "action": "right"},
        {"observation": [1.0, 0.0, 1.0], "action": null}]});
    upload(&s, with_goal, std::slice::from_ref(&demo)).await;
    upload(&s, without, &[demo]).await;

    let job = |ds: i64, relabel: Value| {
        json!({"dataset_id": ds, "algorithm": "bc-mlp",
               "config": {"steps": 4, "relabel": relabel}})
    };
    // A schema without goal dimensions cannot be relabelled: refused at submit.
    let (status, v) = s
        .post("/v1/jobs", job(without, json!({"strategy": "final"})))
        .await;
    assert_eq!(status, 422, "{v}");
    assert_eq!(v["pointer"], "/config/relabel", "{v}");
    assert!(
        v["detail"].as_str().unwrap().contains("goal"),
        "the refusal says why: {v}"
    );
    for (relabel, pointer) in [
        (json!({"strategy": "future", "k": 0}), "/config/relabel/k"),
        (json!({"strategy": "future", "k": 65}), "/config/relabel/k"),
        (json!({"strategy": "nearest"}), "/config/relabel/strategy"),
        (json!({"strategy": "final", "ratio": 1}), "/config/relabel"),
    ] {
        let (status, v) = s.post("/v1/jobs", job(with_goal, relabel.clone())).await;
        assert_eq!(status, 422, "{relabel}: {v}");
        assert!(
            v["pointer"].as_str().unwrap().starts_with(pointer),
            "{relabel}: {v}"
        );
    }
    let (status, v) = s
        .post(
            "/v1/jobs",
            job(with_goal, json!({"strategy": "future", "k": 2})),
        )
        .await;
    assert_eq!(status, 202, "{v}");
    assert_eq!(
        v["config"]["relabel"],
        json!({"strategy": "future", "k": 2, "keep_original": false}),
        "{v}"
    );
}

/// A hand-built demonstration: positions 0, 1, 3, 6 (velocity 9 each step), commanded goal
/// 10, never reached; the walk ends at 6.
fn hand_trace(schema: &Schema) -> Trace {
    let steps: Vec<Value> = [0.0f32, 1.0, 3.0, 6.0]
        .iter()
        .enumerate()
        .map(|(t, &x)| {
            let action = if t == 3 { Value::Null } else { json!("right") };
            json!({"observation": [x, 9.0, 10.0], "action": action})
        })
        .collect();
    let spec: TraceSpec = serde_json::from_value(json!({"steps": steps})).unwrap();
    Trace::parse(spec, schema).unwrap()
}

fn line_schema_value() -> Schema {
    let mut v = line_schema("x");
    v.as_object_mut().unwrap().remove("name");
    serde_json::from_value(v).unwrap()
}

/// `(length, desired goal of every step)` of each relabelled trace.
fn goals(traces: &[Trace]) -> Vec<(usize, Vec<f32>)> {
    traces
        .iter()
        .map(|t| (t.len(), (0..t.len()).map(|i| t.observation(i)[2]).collect()))
        .collect()
}

#[test]
fn relabelling_gives_each_prefix_the_goal_it_reached() {
    let schema = line_schema_value();
    let trace = hand_trace(&schema);
    let fin = Relabel {
        strategy: RelabelStrategy::Final,
        k: 4,
        keep_original: false,
    };
    // final: the whole walk, every step's goal the last position (6), the rest unchanged.
    let out = fin.apply(&schema, std::slice::from_ref(&trace), 0).unwrap();
    assert_eq!(goals(&out), vec![(4, vec![6.0; 4])]);
    assert_eq!(out[0].actions(), trace.actions());
    for t in 0..4 {
        assert_eq!(out[0].observation(t)[..2], trace.observation(t)[..2]);
    }

    // future with k = 3 on a walk of 3 actions: every cut 1, 2, 3; the prefix to cut j ends
    // (terminates) at step j, every step's goal the position reached there.
    let fut = Relabel {
        strategy: RelabelStrategy::Future,
        k: 3,
        keep_original: true,
    };
    let out = fut.apply(&schema, std::slice::from_ref(&trace), 5).unwrap();
    assert_eq!(
        goals(&out),
        vec![
            (4, vec![10.0; 4]), // the original, kept
            (4, vec![6.0; 4]),  // the final relabelling
            (2, vec![1.0; 2]),  // the prefix to step 1
            (3, vec![3.0; 3]),  // the prefix to step 2 (the cut at 3 is the final one)
        ]
    );
    assert_eq!(out[2].action(0), trace.action(0));
    assert_eq!(out[2].action(1), None, "the prefix terminates at its cut");
    assert_eq!(out[3].observation(2), &[3.0, 9.0, 3.0]);

    // With k below the walk's length the cuts are distinct, in 1..=T, and drawn from the
    // seed (the same seed, the same cuts).
    let c = cuts(50, 4, 9, 3);
    assert_eq!(c.len(), 4);
    assert!(
        c.windows(2).all(|w| w[0] < w[1]) && c[0] >= 1 && c[3] <= 50,
        "{c:?}"
    );
    assert_eq!(c, cuts(50, 4, 9, 3));
    assert_ne!(cuts(50, 4, 9, 3), cuts(50, 4, 9, 4));
    let fut = Relabel {
        strategy: RelabelStrategy::Future,
        k: 1,
        keep_original: false,
    };
    let out = fut.apply(&schema, std::slice::from_ref(&trace), 5).unwrap();
    assert!(out.len() == 1 || out.len() == 2, "{:?}", goals(&out));
}

/// A walk on the integers from 0 to `end` (one step a move), commanded `goal`, ending
/// (terminating) at `end`: observation `[x/3, 0, goal/3]`.
fn walk(end: i32, goal: i32) -> Value {
    let dir = end.signum();
    let mut steps = Vec::new();
    let mut x = 0;
    while x != end {
        steps.push(
            json!({"observation": [x as f32 / 3.0, 0.0, goal as f32 / 3.0],
                          "action": if dir > 0 { "right" } else { "left" }}),
        );
        x += dir;
    }
    steps.push(json!({"observation": [x as f32 / 3.0, 0.0, goal as f32 / 3.0], "action": null}));
    json!({"steps": steps})
}

async fn train(s: &Hilt, ds: i64, algorithm: &str, relabel: Option<Value>) -> i64 {
    let mut config = json!({"steps": 3000, "seed": 1, "batch_size": 8, "learning_rate": 0.01,
                            "model": {"hidden": 32}});
    if algorithm == "bc-lstm" {
        config["model"] = json!({"hidden": 32, "layers": 1, "mlp": 32});
    }
    if let Some(r) = relabel {
        config["relabel"] = r;
    }
    let (status, v) = s
        .post(
            "/v1/jobs",
            json!({"dataset_id": ds, "algorithm": algorithm, "config": config}),
        )
        .await;
    assert_eq!(status, 202, "{v}");
    let job = s
        .wait_ended(v["id"].as_i64().unwrap(), Duration::from_secs(600))
        .await;
    assert_eq!(job.status.as_str(), "succeeded", "{job:?}");
    job.policy_id.unwrap()
}

/// The demonstrator ignores its command: for every commanded goal in ±{1, 2, 3} it walks to
/// each of ±1, ±2 and (twice) ±3. Without relabelling the goal input says nothing about the
/// actions: at 0 half the walks go either way whatever the goal, and at ±1 and ±2 most walks
/// go on, so a plain policy (fit to the majority) stops only at ±3 and reaches at most the two
/// goals ±3 of the six held-out walks. Relabelled with the goal each walk reached, the goal
/// decides every action.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn relabelled_bc_reaches_goals_that_plain_bc_on_the_same_demos_cannot_tell_apart() {
    let dir = tempfile::tempdir().unwrap();
    let s = Hilt::start(dir.path(), 1, &[]);
    let ends = [-3, -3, -2, -1, 1, 2, 3, 3];
    let goals = [-3, -2, -1, 1, 2, 3];
    let demos: Vec<Value> = goals
        .iter()
        .flat_map(|&g| ends.iter().map(move |&e| walk(e, g)))
        .collect();
    let held_out: Vec<Value> = goals.iter().map(|&g| walk(g, g)).collect();
    let train_ds = create(&s, line_schema("line-demos")).await;
    let test_ds = create(&s, line_schema("line-test")).await;
    upload(&s, train_ds, &demos).await;
    upload(&s, test_ds, &held_out).await;

    for algorithm in ["bc-mlp", "bc-lstm"] {
        let mut exact = Vec::new();
        for relabel in [None, Some(json!({"strategy": "final"}))] {
            let policy = train(&s, train_ds, algorithm, relabel).await;
            let (status, e) = s
                .post(
                    &format!("/v1/policies/{policy}/evaluate"),
                    json!({"dataset_id": test_ds}),
                )
                .await;
            assert_eq!(status, 200, "{e}");
            eprintln!("{algorithm}: {e}");
            exact.push(e["exact_match"].as_f64().unwrap());
        }
        let (plain, relabelled) = (exact[0], exact[1]);
        assert!(
            relabelled == 1.0,
            "{algorithm}: relabelled reaches every held-out goal: {exact:?}"
        );
        assert!(
            plain <= 2.0 / 6.0 + 1e-9,
            "{algorithm}: plain BC cannot tell the goals apart: {exact:?}"
        );
    }
}
