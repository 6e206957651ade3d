//! The OpenAPI spec's limits of a training config are the trainer's: against a real server,
//! every extreme value the spec accepts trains a job to `succeeded`, and a value just past each
//! limit is answered 422 at its field. The limits are read from the spec the server serves, so
//! the two cannot drift apart.

mod common;

use std::time::Duration;

use common::{is_terminal, start};
use hilt::store::jobs::JobStatus;
use serde_json::{json, Map, Value};

/// A number just past `limit`: one below a minimum, one above a maximum (for integers), or the
/// nearest float beyond it.
fn past(limit: f64, integer: bool, upward: bool) -> Value {
    match (integer, upward) {
        (true, true) => json!(limit as i64 + 1),
        (true, false) => json!(limit as i64 - 1),
        (false, true) => json!(next_float(limit, true)),
        (false, false) => json!(next_float(limit, false)),
    }
}

/// The float next to `x`, up or down.
fn next_float(x: f64, up: bool) -> f64 {
    if x == 0.0 {
        let tiny = f64::from_bits(1);
        return if up { tiny } else { -tiny };
    }
    let bits = x.to_bits();
    f64::from_bits(if (x > 0.0) == up { bits + 1 } else { bits - 1 })
}

/// The spec's `TrainConfig` properties.
fn train_config_properties() -> Map<String, Value> {
    let spec: Value = serde_json::from_slice(&hilt::http::health::openapi_json().unwrap()).unwrap();
    spec["components"]["schemas"]["TrainConfig"]["properties"]
        .as_object()
        .expect("TrainConfig has properties")
        .clone()
}

/// A small config with `field` set to `value`, quick to train.
fn config(field: &str, value: Value) -> Value {
    let mut c = json!({"steps": 8, "seed": 1});
    // A full batch of the largest size: as many steps as the batch holds.
    if field == "batch_size" && value.as_i64() > Some(8) {
        c["steps"] = value.clone();
    }
    c[field] = value;
    c
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_specs_extreme_training_values_train_and_values_past_them_are_refused_at_the_field() {
    let s = start().await;
    let ds = s.bubblesort_dataset().await;
    assert_eq!(
        s.upload_ndjson(ds, &common::short_demos(6, 2)).await.status,
        201
    );
    let job = |config: Value| json!({"dataset_id": ds, "algorithm": "bc-mlp", "config": config});

    let mut accepted = Vec::new();
    let mut refused = Vec::new();
    for (field, p) in train_config_properties() {
        let integer = match &p["type"] {
            Value::String(t) => t == "integer",
            Value::Array(ts) => ts.iter().any(|t| t == "integer"),
            _ => false,
        };
        let limit = |k: &str| p.get(k).and_then(Value::as_f64);
        let as_value = |v: f64| if integer { json!(v as i64) } else { json!(v) };
        if let Some(min) = limit("minimum") {
            accepted.push((field.clone(), as_value(min)));
            refused.push((field.clone(), past(min, integer, false)));
        }
        if let Some(max) = limit("maximum") {
            accepted.push((field.clone(), as_value(max)));
            refused.push((field.clone(), past(max, integer, true)));
        }
        if let Some(min) = limit("exclusiveMinimum") {
            refused.push((field.clone(), as_value(min)));
        }
        if let Some(max) = limit("exclusiveMaximum") {
            refused.push((field.clone(), as_value(max)));
        }
    }
    let fields: Vec<&str> = accepted.iter().map(|(f, _)| f.as_str()).collect();
    for f in [
        "batch_size",
        "validation_split",
        "threads",
        "restarts",
        "steps",
    ] {
        assert!(
            fields.contains(&f),
            "the spec gives {f} no limit: {fields:?}"
        );
    }

    for (field, value) in &refused {
        let a = s.post("/v1/jobs", &job(config(field, value.clone()))).await;
        let p = a.problem(422);
        assert_eq!(
            p["pointer"],
            format!("/config/{field}"),
            "{field} = {value}"
        );
    }
    // The algorithm's model configuration is checked at creation too.
    let p = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": ds, "algorithm": "hvil", "preset": "bubblesort",
                    "config": {"steps": 8, "model": {"php_hidden": -1}}}),
        )
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/config/model/php_hidden");

    let mut ids = Vec::new();
    for (field, value) in &accepted {
        let a = s.post("/v1/jobs", &job(config(field, value.clone()))).await;
        assert_eq!(
            a.status,
            202,
            "{field} = {value}: {}",
            String::from_utf8_lossy(&a.body)
        );
        ids.push((field, value, a.json()["id"].as_i64().unwrap()));
    }
    for (field, value, id) in ids {
        let done = s.wait_job(id, Duration::from_secs(60), is_terminal).await;
        assert_eq!(
            done.status,
            JobStatus::Succeeded,
            "{field} = {value}: {done:?}"
        );
    }
    s.stop().await;
}
