//! Continuous elementary actions (issue 18) against a real server: schemas and traces that
//! carry values are validated with pointers, stored and given back exactly.

mod common;

use std::time::Duration;

use common::child::Hilt;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

/// The reach schema: `observation_dim` floats, a bounded 1-D `move` and a discrete `stop`.
fn reach_schema(name: &str, observation_dim: usize) -> Value {
    json!({"name": name, "observation_dim": observation_dim, "task_dim": 0, "actions": [
        {"name": "move", "continuous": {"dim": 1, "low": [-1.0], "high": [1.0]}}, "stop"]})
}

async fn create(s: &Hilt, body: Value) -> i64 {
    let (status, v) = s.post("/v1/datasets", body).await;
    assert_eq!(status, 201, "{v}");
    v["id"].as_i64().unwrap()
}

/// Uploads NDJSON; the status and the answer.
async fn upload(s: &Hilt, dataset: i64, lines: &[Value]) -> (u16, Value) {
    let body: String = lines.iter().map(|l| l.to_string() + "\n").collect();
    let res = s
        .http
        .post(format!("{}/v1/datasets/{dataset}/traces", s.url))
        .bearer_auth(common::child::ADMIN)
        .header("content-type", "application/x-ndjson")
        .body(body)
        .send()
        .await
        .unwrap();
    let status = res.status().as_u16();
    (status, res.json().await.unwrap_or(Value::Null))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn continuous_schemas_and_values_are_checked_with_pointers_and_stored_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let s = Hilt::start(dir.path(), 0, &[]);

    // Schemas: each refusal names its field.
    let bad = [
        (json!({"dim": 0}), "/actions/0/continuous/dim"),
        (
            json!({"dim": 2, "low": [-1, -1]}),
            "/actions/0/continuous/high",
        ),
        (
            json!({"dim": 2, "low": [-1], "high": [1, 1]}),
            "/actions/0/continuous/low",
        ),
        (
            json!({"dim": 1, "low": [1], "high": [1]}),
            "/actions/0/continuous/high/0",
        ),
        (
            json!({"dim": 1, "low": [-1e39], "high": [1]}),
            "/actions/0/continuous/low/0",
        ),
    ];
    for (spec, pointer) in bad {
        let (status, v) = s
            .post(
                "/v1/datasets",
                json!({"name": "bad", "observation_dim": 1,
                       "actions": [{"name": "move", "continuous": spec}]}),
            )
            .await;
        assert_eq!(status, 422, "{spec}: {v}");
        assert_eq!(v["pointer"], pointer, "{spec}: {v}");
    }
    let (status, v) = s
        .post(
            "/v1/datasets",
            json!({"name": "bad", "observation_dim": 1, "actions": [
                {"name": "move", "arg_choices": 2, "continuous": {"dim": 1}}]}),
        )
        .await;
    assert_eq!(
        (status.as_u16(), &v["pointer"]),
        (422, &json!("/actions/0/continuous"))
    );

    // The schema is given back as it was declared.
    let ds = create(&s, reach_schema("reach", 1)).await;
    let got = s.get(&format!("/v1/datasets/{ds}")).await;
    assert_eq!(got["actions"], reach_schema("reach", 1)["actions"], "{got}");

    // Traces: a value exactly for the continuous steps, of its dim, finite, within bounds.
    let step = |x: f32, v: Value| json!({"observation": [x], "action": "move", "value": v});
    let end = json!({"observation": [0.0], "action": null});
    let good = json!({"steps": [step(0.5, json!([-0.5])), step(0.0, json!([1.0])),
                                {"observation": [0.0], "action": "stop"}, end]});
    let refusals = [
        (
            json!({"observation": [0.5], "action": "move"}),
            "/traces/1/steps/0/value",
        ),
        (step(0.5, json!([0.1, 0.2])), "/traces/1/steps/0/value"),
        (step(0.5, json!([1.5])), "/traces/1/steps/0/value/0"),
        (step(0.5, json!([1e39])), "/traces/1/steps/0/value/0"),
        (
            json!({"observation": [0.5], "action": "stop", "value": [0.1]}),
            "/traces/1/steps/0/value",
        ),
    ];
    for (bad_step, pointer) in refusals {
        let bad = json!({"steps": [bad_step, end]});
        let (status, v) = upload(&s, ds, &[good.clone(), bad]).await;
        assert_eq!(status, 422, "{v}");
        assert_eq!(v["pointer"], pointer, "{v}");
    }
    assert_eq!(s.get(&format!("/v1/datasets/{ds}")).await["trace_count"], 0);

    // An annotated trace names the continuous action as any other.
    let annotated = json!({"steps": [step(0.5, json!([-0.5])), {"observation": [0.0], "action": "stop"}, end],
                           "annotation": [["go", "move"], [null, "stop"], [null]]});
    let (status, v) = upload(&s, ds, &[good.clone(), annotated.clone()]).await;
    assert_eq!(status, 201, "{v}");
    let text = s
        .http
        .get(format!("{}/v1/datasets/{ds}/traces.ndjson", s.url))
        .bearer_auth(common::child::ADMIN)
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let back: Vec<Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(back[0]["steps"], good["steps"], "{text}");
    assert_eq!(back[1]["steps"], annotated["steps"], "{text}");
    assert_eq!(back[1]["annotation"], annotated["annotation"], "{text}");
}

/// The reach teacher: observation `[x, g]`; while `|g − x| ≥ 0.1` it moves with velocity
/// `tanh(3(g − x))` (`x += v/2`), then stops. Annotated with the hierarchy of [`reach_job`]:
/// the root calls `go` (which moves until it returns) and then `stop`.
fn reach_demo(rng: &mut StdRng) -> Value {
    let g: f32 = rng.random_range(-1.0..1.0);
    let mut x: f32 = loop {
        let x = rng.random_range(-1.0..1.0);
        if (x - g).abs() >= 0.3 {
            break x;
        }
    };
    let (mut steps, mut annotation) = (Vec::new(), Vec::new());
    while (g - x).abs() >= 0.1 {
        let v = (3.0 * (g - x)).tanh();
        steps.push(json!({"observation": [x, g], "action": "move", "value": [v]}));
        annotation.push(if annotation.is_empty() {
            json!(["go", "move"])
        } else {
            json!(["move"])
        });
        x += v / 2.0;
    }
    steps.push(json!({"observation": [x, g], "action": "stop"}));
    annotation.push(json!([null, "stop"]));
    steps.push(json!({"observation": [x, g], "action": null}));
    annotation.push(json!([null]));
    json!({"steps": steps, "annotation": annotation})
}

fn without_annotation(demo: &Value) -> Value {
    json!({"steps": demo["steps"]})
}

/// Trains `algorithm` on dataset `ds`; the policy id.
async fn train(s: &Hilt, ds: i64, algorithm: &str, model: Value, steps: usize) -> i64 {
    let mut body = json!({"dataset_id": ds, "algorithm": algorithm,
                          "config": {"steps": steps, "seed": 1, "batch_size": 8, "learning_rate": 0.01,
                                     "model": model}});
    if algorithm == "hvil" {
        body["hierarchy"] = json!({"root": "reach", "procedures": [
            {"name": "reach", "calls": ["go", "stop"], "clocked": true},
            {"name": "go", "calls": ["move"]}]});
    }
    let (status, v) = s.post("/v1/jobs", body).await;
    assert_eq!(status, 202, "{v}");
    let id = v["id"].as_i64().unwrap();
    let job = s.wait_ended(id, Duration::from_secs(600)).await;
    assert_eq!(job.status.as_str(), "succeeded", "{job:?}");
    job.policy_id.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_algorithm_fits_a_continuous_reach_task_and_serves_its_values() {
    let dir = tempfile::tempdir().unwrap();
    let s = Hilt::start(dir.path(), 1, &[]);
    let mut rng = StdRng::seed_from_u64(7);
    let demos: Vec<Value> = (0..60).map(|_| reach_demo(&mut rng)).collect();
    let held_out: Vec<Value> = (0..30).map(|_| reach_demo(&mut rng)).collect();
    let annotated = create(&s, reach_schema("reach-annotated", 2)).await;
    let plain = create(&s, reach_schema("reach", 2)).await;
    let test = create(&s, reach_schema("reach-test", 2)).await;
    let bare: Vec<Value> = demos.iter().map(without_annotation).collect();
    for (ds, traces) in [(annotated, &demos), (plain, &bare), (test, &held_out)] {
        let (status, v) = upload(&s, ds, traces).await;
        assert_eq!(status, 201, "{v}");
    }

    let runs = [
        ("hvil", plain, json!({}), 3000),
        ("h-bc", annotated, json!({}), 2000),
        ("bc-mlp", plain, json!({"hidden": 32}), 3000),
        (
            "bc-lstm",
            plain,
            json!({"hidden": 32, "layers": 1, "mlp": 32}),
            3000,
        ),
    ];
    let mut policies = Vec::new();
    for (name, ds, model, steps) in runs {
        let algorithm = if name == "h-bc" { "hvil" } else { name };
        let policy = train(&s, ds, algorithm, model, steps).await;
        let (status, e) = s
            .post(
                &format!("/v1/policies/{policy}/evaluate"),
                json!({"dataset_id": test}),
            )
            .await;
        assert_eq!(status, 200, "{e}");
        eprintln!("{name}: {e}");
        let mse = e["value_mse"].as_f64().unwrap();
        assert!(mse < 0.01, "{name}: {e}");
        // The reactive bc-mlp sees the same observation at `stop` and at the termination
        // after it, so it cannot reproduce a whole trace; the others remember.
        let (figure, at_least) = match name {
            "bc-mlp" => ("per_step_accuracy", 0.5),
            _ => ("exact_match", 0.5),
        };
        assert!(e[figure].as_f64().unwrap() >= at_least, "{name}: {e}");
        policies.push((name, policy));
    }

    // A session answers the move's value, the mean unless it was opened with `sample`.
    let (_, hvil) = policies[0];
    let g = 0.5f32;
    let obs = json!({"observation": [-0.5, g]});
    let (status, created) = s
        .post(&format!("/v1/policies/{hvil}/sessions"), json!({}))
        .await;
    assert_eq!(status, 201, "{created}");
    let (status, a) = s
        .post(
            &format!("/v1/sessions/{}/step", created["id"].as_str().unwrap()),
            &obs,
        )
        .await;
    assert_eq!(status, 200, "{a}");
    assert_eq!(a["action"], "move", "{a}");
    let mean = a["value"][0].as_f64().unwrap() as f32;
    assert!((mean - 3f32.tanh()).abs() < 0.1, "{a}");
    let mut draws = Vec::new();
    for _ in 0..5 {
        let (_, created) = s
            .post(
                &format!("/v1/policies/{hvil}/sessions"),
                json!({"sample": true}),
            )
            .await;
        let (_, a) = s
            .post(
                &format!("/v1/sessions/{}/step", created["id"].as_str().unwrap()),
                &obs,
            )
            .await;
        assert_eq!(a["action"], "move", "{a}");
        draws.push(a["value"][0].as_f64().unwrap() as f32);
    }
    assert!(draws.iter().all(|v| (-1.0..=1.0).contains(v)), "{draws:?}");
    // The session's trajectory keeps each step's value.
    let id = created["id"].as_str().unwrap();
    let t = s.get(&format!("/v1/sessions/{id}/trajectory")).await;
    assert_eq!(t["steps"][0]["action"], "move", "{t}");
    assert_eq!(
        t["steps"][0]["value"][0].as_f64().unwrap() as f32,
        mean,
        "{t}"
    );
    assert!(
        draws.iter().any(|v| (v - mean).abs() > 1e-4),
        "{draws:?} vs {mean}"
    );

    // The batch step and the stateless act answer the mean too.
    let (_, created) = s
        .post(&format!("/v1/policies/{hvil}/sessions"), json!({}))
        .await;
    let id = created["id"].as_str().unwrap();
    let (status, b) = s
        .post(
            "/v1/sessions/batch",
            json!({"steps": [{"session_id": id, "observation": [-0.5, g]}]}),
        )
        .await;
    assert_eq!(status, 200, "{b}");
    assert_eq!(
        b["results"][0]["result"]["value"][0].as_f64().unwrap() as f32,
        mean,
        "{b}"
    );
    let (bc_mlp_name, bc_mlp) = policies[2];
    let (status, a) = s
        .post(
            &format!("/v1/policies/{bc_mlp}/act"),
            json!({"task": [], "observation": [-0.5, g]}),
        )
        .await;
    assert_eq!(status, 200, "{bc_mlp_name}: {a}");
    assert_eq!(a["action"], "move", "{a}");
    assert!(
        (a["value"][0].as_f64().unwrap() as f32 - 3f32.tanh()).abs() < 0.1,
        "{a}"
    );
}
