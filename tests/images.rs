//! Image observations end to end: a schema with an observation shape, models that embed it
//! through the convolutional encoder (a small fit on a synthetic task), and the HTTP round trip
//! (create, upload, train, session steps) against a real server.

mod common;

use std::time::{Duration, Instant};

use hilt::domain::{Schema, Trace, TraceSpec};
use hilt::learn::{self, Algorithm, NoObserver, TrainConfig, TrainRequest, TrainResult};
use hilt::store::jobs::JobStatus;
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

const SIDE: usize = 12;
const ACTIONS: [&str; 4] = ["q0", "q1", "q2", "q3"];

/// A `[1, 12, 12]` image with one bright pixel, and the quadrant it is in (row-major:
/// top-left, top-right, bottom-left, bottom-right).
fn bright_pixel(rng: &mut impl Rng) -> (Vec<f32>, usize) {
    let (y, x) = (rng.random_range(0..SIDE), rng.random_range(0..SIDE));
    let mut img = vec![0.0f32; SIDE * SIDE];
    img[y * SIDE + x] = 1.0;
    (
        img,
        2 * usize::from(y >= SIDE / 2) + usize::from(x >= SIDE / 2),
    )
}

/// One trace: the image, its quadrant's action, then termination on a blank image; annotated
/// (`main` calls `top` or `bottom`, which takes the action) when `annotated`.
fn trace_json(rng: &mut impl Rng, annotated: bool) -> Value {
    let (img, q) = bright_pixel(rng);
    let mut t = json!({"steps": [
        {"observation": img, "action": ACTIONS[q]},
        {"observation": vec![0.0f32; SIDE * SIDE], "action": null}
    ]});
    if annotated {
        let half = if q < 2 { "top" } else { "bottom" };
        t["annotation"] = json!([[half, ACTIONS[q]], [null, null]]);
    }
    t
}

fn schema_json() -> Value {
    json!({"observation_shape": [1, SIDE, SIDE], "actions": ACTIONS})
}

fn hierarchy_json() -> Value {
    json!({"root": "main", "procedures": [
        {"name": "main", "calls": ["top", "bottom"]},
        {"name": "top", "calls": ["q0", "q1"], "clocked": true},
        {"name": "bottom", "calls": ["q2", "q3"], "clocked": true}
    ]})
}

fn traces(schema: &Schema, count: usize, seed: u64) -> Vec<Trace> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    (0..count)
        .map(|_| {
            let spec: TraceSpec = serde_json::from_value(trace_json(&mut rng, false)).unwrap();
            Trace::parse(spec, schema).unwrap()
        })
        .collect()
}

#[test]
fn a_conv_model_learns_which_quadrant_a_bright_pixel_is_in() {
    let schema: Schema = serde_json::from_value(schema_json()).unwrap();
    assert_eq!(schema.observation_dim(), SIDE * SIDE);
    let train = traces(&schema, 400, 1);
    let test = traces(&schema, 200, 2);
    let start = Instant::now();
    let config = TrainConfig {
        steps: 3_000,
        seed: 1,
        batch_size: 8,
        // One block keeps a 5×5 map of where the pixel is (the authors' two blocks pool a
        // 12×12 image down to one cell).
        model: Some(json!({"conv": {"blocks": [16], "dense": 64}})),
        ..TrainConfig::default()
    };
    let r = learn::train(
        TrainRequest {
            algorithm: Algorithm::BcMlp,
            schema: &schema,
            hierarchy: None,
            traces: &train,
            config: &config,
            resume: None,
            labelled: &[],
            warm_start: None,
        },
        &mut NoObserver,
    )
    .unwrap();
    let TrainResult::Finished { policy, .. } = r else {
        panic!("cancelled")
    };
    let secs = start.elapsed().as_secs_f64();
    let policy = learn::Policy::load(&policy).unwrap();
    let eval = learn::evaluate(&policy, &test).unwrap();
    assert!(
        eval.exact_match >= 0.95,
        "held-out exact match {} after {secs:.1}s",
        eval.exact_match
    );
    assert!(secs < 60.0, "the fit took {secs:.1}s");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_image_dataset_uploads_trains_and_steps_over_http() {
    let s = common::start().await;
    let mut body = schema_json();
    body["name"] = json!("quadrants");
    let a = s.post("/v1/datasets", &body).await;
    assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
    let ds = a.json();
    assert_eq!(ds["observation_dim"], SIDE * SIDE);
    assert_eq!(ds["observation_shape"], json!([1, SIDE, SIDE]));
    let id = ds["id"].as_i64().unwrap();
    assert_eq!(s.get(&format!("/v1/datasets/{id}")).await.json(), ds);

    // A shape that does not hold observation_dim values is refused at its pointer.
    let mut bad = body.clone();
    bad["observation_dim"] = json!(SIDE * SIDE + 1);
    let p = s.post("/v1/datasets", &bad).await.problem(422);
    assert_eq!(p["pointer"], "/observation_shape");
    bad = body.clone();
    bad["observation_shape"] = json!([1, 0, SIDE]);
    let p = s.post("/v1/datasets", &bad).await.problem(422);
    assert_eq!(p["pointer"], "/observation_shape/1");

    // An image of the wrong length is refused, and nothing of that upload goes in.
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let good: Vec<Value> = (0..24).map(|_| trace_json(&mut rng, true)).collect();
    let mut wrong = good[..3].to_vec();
    wrong[2]["steps"][1]["observation"] = json!(vec![0.0f32; SIDE * SIDE - 1]);
    let path = format!("/v1/datasets/{id}/traces");
    let p = s.post(&path, &json!({"traces": wrong})).await.problem(422);
    assert_eq!(p["pointer"], "/traces/2/steps/1/observation");
    assert!(p["detail"].as_str().unwrap().contains("[1, 12, 12]"), "{p}");
    assert_eq!(
        s.get(&format!("/v1/datasets/{id}")).await.json()["trace_count"],
        0
    );
    let a = s.post(&path, &json!({"traces": good})).await;
    assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));

    // A conv configuration is checked when the job is submitted.
    let job = |model: Value| {
        json!({"dataset_id": id, "algorithm": "hvil", "hierarchy": hierarchy_json(),
               "config": {"steps": 200, "seed": 2, "model": model}})
    };
    let p = s
        .post("/v1/jobs", &job(json!({"conv": {"kernel": 2}})))
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/config/model/conv/kernel");
    let window = json!({"conv": {"blocks": [], "dense": 8}, "crop": {"size": 5, "channel": 0}});
    let mut nested = window.clone();
    nested["conv"]["beside"] = window.clone();
    let p = s
        .post("/v1/jobs", &job(json!({"conv": {"beside": nested}})))
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/config/model/conv/beside/conv/beside");
    // The policy reads a window around the bright pixel beside the stack (`conv.beside`).
    let small = json!({"php_hidden": 16, "conv": {"blocks": [8], "dense": 32, "beside": window}});
    let a = s.post("/v1/jobs", &job(small)).await;
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let job_id = a.json()["id"].as_i64().unwrap();
    let done = s
        .wait_job(job_id, Duration::from_secs(300), common::is_terminal)
        .await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    let policy = done.policy_id.unwrap();

    // Rollouts over /step take the images as JSON floats.
    let a = s
        .post(
            &format!("/v1/policies/{policy}/sessions"),
            &json!({"task": []}),
        )
        .await;
    assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
    let session = a.json()["id"].as_str().unwrap().to_string();
    let (img, _) = bright_pixel(&mut rng);
    let step = format!("/v1/sessions/{session}/step");
    let a = s.post(&step, &json!({"observation": img})).await;
    assert_eq!(a.status, 200, "{}", String::from_utf8_lossy(&a.body));
    let r = a.json();
    let stack = r["stack"].as_array().unwrap();
    assert_eq!(stack[0], "main", "{r}");
    if let Some(action) = r["action"].as_str() {
        assert!(ACTIONS.contains(&action), "{r}");
    }
    let p = s
        .post(&step, &json!({"observation": vec![0.0f32; 3]}))
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/observation");

    // The same image in the compact form (base64 of little-endian f32) gets the same answer
    // in a session of its own; a compact form that is not one is refused at its field.
    let a = s
        .post(
            &format!("/v1/policies/{policy}/sessions"),
            &json!({"task": []}),
        )
        .await;
    let compact_session = a.json()["id"].as_str().unwrap().to_string();
    let compact_step = format!("/v1/sessions/{compact_session}/step");
    let encoded = hilt::wire::sessions::encode_f32(&img);
    assert_eq!(hilt::wire::sessions::decode_f32(&encoded).unwrap(), img);
    for bad in [
        json!({"observation_f32": "not base64!"}),
        json!({"observation_f32": "AAAA"}),
        json!({"observation_f32": hilt::wire::sessions::encode_f32(&[0.0; 3])}),
        json!({"observation_f32": hilt::wire::sessions::encode_f32(&[f32::NAN])}),
        json!({"observation_f32": encoded, "observation": img}),
    ] {
        let p = s.post(&compact_step, &bad).await.problem(422);
        assert_eq!(p["pointer"], "/observation_f32", "{bad}: {p}");
    }
    let a = s
        .post(&compact_step, &json!({"observation_f32": encoded}))
        .await;
    assert_eq!(a.status, 200, "{}", String::from_utf8_lossy(&a.body));
    assert_eq!(a.json(), r);
    s.stop().await;
}
