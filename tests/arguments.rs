//! Callee arguments, as in parametrized hierarchical procedures: a procedure `go(k)` whose latent
//! argument decides which action it repeats, learned by HVIL from unannotated demos (and from
//! annotated ones, supervised); flat baselines that answer an action's argument; and a step
//! answered with its `arg` over HTTP.

mod common;

use std::time::Duration;

use hilt::domain::{Hierarchy, HierarchySpec, Schema, StepSpec, Trace, TraceSpec};
use hilt::learn::{self, Algorithm, NoObserver, Policy, TrainConfig, TrainRequest, TrainResult};
use hilt::store::jobs::JobStatus;
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

/// The `go` task: actions `wait`, `l`, `r`; observations `[cue for 0, cue for 1, 1]`.
fn go_schema() -> Schema {
    serde_json::from_value(json!({"observation_dim": 3, "actions": ["wait", "l", "r"]})).unwrap()
}

/// `top{go}` (clocked), `go(k){wait, l, r}` (clocked), `go` taking `arg_size` values.
fn go_hierarchy(schema: &Schema, arg_size: u32) -> Hierarchy {
    let spec: HierarchySpec = serde_json::from_value(json!({
        "root": "top",
        "procedures": [
            {"name": "top", "calls": ["go"], "clocked": true},
            {"name": "go", "calls": ["wait", "l", "r"], "clocked": true, "arg_size": arg_size}
        ]
    }))
    .unwrap();
    Hierarchy::new(spec, schema).unwrap()
}

/// The teacher: for each `k` of `ks`, the root calls `go(k)` on the step whose observation
/// cues `k`; `go(k)` waits, then takes `l` (k = 0) or `r` (k = 1) twice on blank observations
/// and returns. Only the argument tells `go` which, the cue being gone when it acts.
fn go_demo(ks: &[u32]) -> Trace {
    let schema = go_schema();
    let blank = vec![0.0, 0.0, 1.0];
    let mut steps = Vec::new();
    let mut annotation = Vec::new();
    for (i, &k) in ks.iter().enumerate() {
        let mut cue = vec![0.0, 0.0, 1.0];
        cue[k as usize] = 1.0;
        let act = ["l", "r"][k as usize];
        let step = |obs: &Vec<f32>, a: &str| StepSpec {
            observation: obs.clone(),
            action: Some(a.into()),
            arg: None,
            value: None,
        };
        steps.extend([step(&cue, "wait"), step(&blank, act), step(&blank, act)]);
        let mut first = if i == 0 { vec![] } else { vec![json!(null)] };
        first.extend([json!(["go", k]), json!("wait")]);
        annotation.extend([json!(first), json!([act]), json!([act])]);
    }
    steps.push(StepSpec {
        observation: blank,
        action: None,
        arg: None,
        value: None,
    });
    annotation.push(json!([null, null]));
    let spec = TraceSpec {
        task: vec![],
        steps,
        annotation: Some(serde_json::from_value(json!(annotation)).unwrap()),
    };
    Trace::parse(spec, &schema).unwrap()
}

/// Every demo of `segments` segments (the test set).
fn all_go_demos(segments: u32) -> Vec<Trace> {
    (0..1u32 << segments)
        .map(|bits| go_demo(&(0..segments).map(|i| (bits >> i) & 1).collect::<Vec<_>>()))
        .collect()
}

fn train_policy(
    algorithm: Algorithm,
    schema: &Schema,
    hierarchy: Option<&Hierarchy>,
    traces: &[Trace],
    config: &TrainConfig,
) -> Policy {
    let req = TrainRequest {
        algorithm,
        schema,
        hierarchy,
        traces,
        config,
        resume: None,
        labelled: &[],
        warm_start: None,
    };
    match learn::train(req, &mut NoObserver).unwrap() {
        TrainResult::Finished { policy, .. } => Policy::load(&policy).unwrap(),
        TrainResult::Cancelled { .. } => panic!("cancelled"),
    }
}

fn go_config(seed: u64) -> TrainConfig {
    TrainConfig {
        steps: 20_000,
        seed,
        model: Some(json!({"php_hidden": 32, "lstm_hidden": 32})),
        ..TrainConfig::default()
    }
}

fn go_training_demos(segments: u32, annotated: bool) -> Vec<Trace> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    (0..24)
        .map(|_| {
            let ks: Vec<u32> = (0..segments).map(|_| rng.random_range(0..2)).collect();
            let t = go_demo(&ks);
            if annotated {
                t
            } else {
                t.without_annotation()
            }
        })
        .collect()
}

#[test]
fn a_latent_procedure_argument_is_inferred_from_unannotated_demos() {
    let schema = go_schema();
    let demos = go_training_demos(1, false);
    let h = go_hierarchy(&schema, 2);
    let p = train_policy(Algorithm::Hvil, &schema, Some(&h), &demos, &go_config(2));
    let e = learn::evaluate(&p, &all_go_demos(1)).unwrap();
    assert_eq!(e.exact_match, 1.0, "{e:?}");
    // The posterior's imputed call stacks of the unannotated demos, latent arguments
    // included, replay through the hierarchy as an uploaded annotation would.
    for t in &demos {
        let a = p
            .impute(t)
            .unwrap()
            .expect("an HVIL policy has a posterior");
        hilt::policy::replay_annotation(&h, &t.with_annotation(a)).unwrap();
    }
    // The control: without the argument, `go` cannot know which action to take after its
    // wait (its observation and frame are the same for both), so at most one of the two
    // demos (the one it guesses) is matched.
    let h0 = go_hierarchy(&schema, 0);
    let p0 = train_policy(Algorithm::Hvil, &schema, Some(&h0), &demos, &go_config(2));
    // (Its demos unannotated: the teacher's annotations call `go` with an argument.)
    let plain: Vec<Trace> = all_go_demos(1)
        .iter()
        .map(Trace::without_annotation)
        .collect();
    let e0 = learn::evaluate(&p0, &plain).unwrap();
    assert!(e0.exact_match <= 0.5, "{e0:?}");
}

#[test]
fn annotated_procedure_arguments_are_supervised_and_recovered() {
    let schema = go_schema();
    let demos = go_training_demos(2, true);
    let h = go_hierarchy(&schema, 2);
    let config = TrainConfig {
        steps: 2_000,
        ..go_config(2)
    };
    let p = train_policy(Algorithm::Hvil, &schema, Some(&h), &demos, &config);
    let e = learn::evaluate(&p, &all_go_demos(2)).unwrap();
    assert_eq!(e.exact_match, 1.0, "{e:?}");
    // The posterior's MAP call stacks, arguments included, are the teacher's.
    assert_eq!(e.structure_recovery, Some(1.0), "{e:?}");
    // And imputed as annotations, they are the teacher's, decision by decision.
    for t in all_go_demos(2) {
        let a = p.impute(&t.without_annotation()).unwrap();
        assert_eq!(a.as_ref(), t.annotation());
    }
    // The served step names the stack it acts in.
    let mut state = p.start(&[]).unwrap();
    let r = p.step(&mut state, &[0.0, 1.0, 1.0]).unwrap();
    assert_eq!(
        (r.action, r.stack),
        (Some(0), vec!["top".into(), "go".into()])
    );
    let r = p.step(&mut state, &[0.0, 0.0, 1.0]).unwrap();
    assert_eq!(r.action, Some(2), "go(1) repeats r");
}

/// The `put` task: the observation one-hot cues a digit of 3 (the fourth value marks the
/// end), the action `put` takes that digit as its argument.
fn put_schema() -> Schema {
    serde_json::from_value(json!({
        "observation_dim": 4,
        "actions": ["skip", {"name": "put", "arg_choices": 3}]
    }))
    .unwrap()
}

fn put_trace_json(digits: &[u32]) -> Value {
    let mut steps: Vec<Value> = digits
        .iter()
        .map(|&d| {
            let mut o = vec![0.0; 4];
            o[d as usize] = 1.0;
            json!({"observation": o, "action": "put", "arg": d})
        })
        .collect();
    steps.push(json!({"observation": [0.0, 0.0, 0.0, 1.0], "action": null}));
    json!({"task": [], "steps": steps})
}

fn put_demos() -> Vec<Trace> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(4);
    (0..12)
        .map(|_| {
            let digits: Vec<u32> = (0..3).map(|_| rng.random_range(0..3)).collect();
            Trace::parse(
                serde_json::from_value(put_trace_json(&digits)).unwrap(),
                &put_schema(),
            )
            .unwrap()
        })
        .collect()
}

#[test]
fn the_flat_baselines_answer_an_actions_argument() {
    let schema = put_schema();
    let demos = put_demos();
    for algorithm in [Algorithm::BcMlp, Algorithm::BcLstm] {
        let config = TrainConfig {
            steps: 4_000,
            seed: 5,
            ..TrainConfig::default()
        };
        let p = train_policy(algorithm, &schema, None, &demos, &config);
        // Exact match counts an argument only when it is the demo's.
        let e = learn::evaluate(&p, &demos).unwrap();
        assert_eq!(e.exact_match, 1.0, "{algorithm:?}: {e:?}");
        let mut state = p.start(&[]).unwrap();
        let r = p.step(&mut state, &[0.0, 0.0, 1.0, 0.0]).unwrap();
        assert_eq!((r.action, r.arg), (Some(1), Some(2)), "{algorithm:?}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_step_answers_the_actions_argument_over_http() {
    let s = common::start().await;
    let a = s
        .post(
            "/v1/datasets",
            &json!({"name": "put", "observation_dim": 4,
                    "actions": ["skip", {"name": "put", "arg_choices": 3}]}),
        )
        .await;
    assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
    let ds = a.json()["id"].as_i64().unwrap();
    let traces: Vec<Value> = [[0, 1, 2], [2, 2, 0], [1, 0, 1], [2, 1, 0]]
        .iter()
        .map(|d| put_trace_json(d))
        .collect();
    let a = s
        .post(
            &format!("/v1/datasets/{ds}/traces"),
            &json!({"traces": traces}),
        )
        .await;
    assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
    let a = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": ds, "algorithm": "bc-mlp",
                    "config": {"steps": 1500, "seed": 3}}),
        )
        .await;
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let job = a.json()["id"].as_i64().unwrap();
    let done = s
        .wait_job(job, Duration::from_secs(300), common::is_terminal)
        .await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    let policy = done.policy_id.unwrap();
    let a = s
        .post(
            &format!("/v1/policies/{policy}/sessions"),
            &json!({"task": []}),
        )
        .await;
    assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
    let sid = a.json()["id"].as_str().unwrap().to_string();
    for (obs, action, arg) in [
        (json!([0.0, 1.0, 0.0, 0.0]), json!("put"), json!(1)),
        (json!([0.0, 0.0, 1.0, 0.0]), json!("put"), json!(2)),
        (json!([0.0, 0.0, 0.0, 1.0]), Value::Null, Value::Null),
    ] {
        let r = s
            .post(
                &format!("/v1/sessions/{sid}/step"),
                &json!({"observation": obs}),
            )
            .await;
        assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
        let r = r.json();
        assert_eq!(r["action"], action, "{r}");
        assert_eq!(r.get("arg").cloned().unwrap_or(Value::Null), arg, "{r}");
    }
    s.stop().await;
}
