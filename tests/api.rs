//! The HTTP API against a real server on port 0: datasets, uploads, errors, auth, the spec.

mod common;

use std::collections::BTreeSet;

use common::{start, start_with, ADMIN};
use hilt::envs::bubblesort;
use reqwest::Method;
use serde_json::{json, Value};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dataset_is_created_listed_with_cursors_and_counted() {
    let s = start().await;
    let a = s
        .post(
            "/v1/datasets",
            &json!({"name": "toy", "observation_dim": 3, "actions": ["a", {"name": "b", "arg_choices": 2}], "task_dim": 1}),
        )
        .await;
    assert_eq!(a.status, 201);
    let id = a.json()["id"].as_i64().unwrap();
    assert_eq!(a.headers["location"], format!("/v1/datasets/{id}").as_str());
    let d = a.json();
    assert_eq!(d["observation_dim"], 3);
    assert_eq!(d["actions"][1]["arg_choices"], 2);
    assert_eq!(d["trace_count"], 0);
    for i in 0..4 {
        s.post(
            "/v1/datasets",
            &json!({"name": format!("more {i}"), "preset": "bubblesort"}),
        )
        .await;
    }
    // Walk all five with pages of two.
    let mut seen = Vec::new();
    let mut cursor: Option<String> = None;
    loop {
        let q = match &cursor {
            Some(c) => format!("/v1/datasets?limit=2&cursor={c}"),
            None => "/v1/datasets?limit=2".into(),
        };
        let page = s.get(&q).await.json();
        let items = page["items"].as_array().unwrap();
        assert!(items.len() <= 2);
        seen.extend(items.iter().map(|d| d["id"].as_i64().unwrap()));
        match page["next_cursor"].as_str() {
            Some(c) => cursor = Some(c.to_string()),
            None => break,
        }
    }
    assert_eq!(seen.len(), 5);
    assert!(seen.windows(2).all(|w| w[0] < w[1]));
    s.get("/v1/datasets?limit=0").await.problem(400);
    s.get("/v1/datasets?cursor=abc").await.problem(400);
    s.get("/v1/datasets/999").await.problem(404);
    s.get("/v1/datasets/abc").await.problem(404);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_thousand_traces_upload_in_one_json_request_and_download_byte_for_byte() {
    let s = start().await;
    let ds = s.bubblesort_dataset().await;
    let schema = bubblesort::schema();
    let traces = bubblesort::generate(1000, 5);
    let specs: Vec<_> = traces.iter().map(|t| t.to_spec(&schema)).collect();
    let body = serde_json::to_vec(&json!({ "traces": specs })).unwrap();
    assert!(
        body.len() > 2 * 1024 * 1024,
        "the upload is above axum's default limit"
    );
    let a = s
        .send(
            Method::POST,
            &format!("/v1/datasets/{ds}/traces"),
            Some(ADMIN),
            Some("application/json"),
            body,
        )
        .await;
    assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
    let up = a.json();
    assert_eq!(up["inserted"], 1000);
    assert_eq!(up["trace_ids"].as_array().unwrap().len(), 1000);
    let steps: usize = traces.iter().map(|t| t.len()).sum();
    let d = s.get(&format!("/v1/datasets/{ds}")).await.json();
    assert_eq!(d["trace_count"], 1000);
    assert_eq!(d["step_count"], steps);
    assert_eq!(d["annotated_count"], 1000);

    // The download is exactly what `hilt gen` would write for these traces.
    let mut expected = Vec::new();
    for spec in &specs {
        serde_json::to_writer(&mut expected, spec).unwrap();
        expected.push(b'\n');
    }
    let dl = s.get(&format!("/v1/datasets/{ds}/traces.ndjson")).await;
    assert_eq!(dl.status, 200);
    assert_eq!(dl.content_type, "application/x-ndjson");
    assert!(dl.body == expected, "the download differs from the upload");

    let page = s
        .get(&format!("/v1/datasets/{ds}/traces?limit=3"))
        .await
        .json();
    assert_eq!(page["items"].as_array().unwrap().len(), 3);
    assert_eq!(page["items"][0]["steps"], traces[0].len());
    assert_eq!(page["items"][0]["annotated"], true);
    assert!(page["next_cursor"].is_string());
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_ndjson_upload_with_one_bad_step_is_rejected_whole_naming_the_field() {
    let s = start().await;
    let ds = s.bubblesort_dataset().await;
    let schema = bubblesort::schema();
    let traces = bubblesort::generate(5, 8);
    let mut lines: Vec<String> = traces
        .iter()
        .map(|t| serde_json::to_string(&t.to_spec(&schema)).unwrap())
        .collect();
    let mut bad = traces[3].to_spec(&schema);
    bad.steps[17].observation.push(0.0);
    lines[3] = serde_json::to_string(&bad).unwrap();
    let a = s
        .send(
            Method::POST,
            &format!("/v1/datasets/{ds}/traces"),
            Some(ADMIN),
            Some("application/x-ndjson"),
            lines.join("\n").into_bytes(),
        )
        .await;
    let p = a.problem(422);
    assert_eq!(p["pointer"], "/traces/3/steps/17/observation");
    assert_eq!(p["line"], 4);
    let d = s.get(&format!("/v1/datasets/{ds}")).await.json();
    assert_eq!(d["trace_count"], 0, "nothing is stored");

    // An unknown action, and a type error, point at their fields too.
    let mut unknown = traces[0].to_spec(&schema);
    unknown.steps[2].action = Some("jump".into());
    let a = s
        .post(
            &format!("/v1/datasets/{ds}/traces"),
            &json!({"traces": [traces[1].to_spec(&schema), unknown]}),
        )
        .await;
    assert_eq!(a.problem(422)["pointer"], "/traces/1/steps/2/action");
    let a = s
        .post(
            &format!("/v1/datasets/{ds}/traces"),
            &json!({"traces": [{"task": [2], "steps": "no"}]}),
        )
        .await;
    assert_eq!(a.problem(422)["pointer"], "/traces/0/steps");
    s.send(
        Method::POST,
        &format!("/v1/datasets/{ds}/traces"),
        Some(ADMIN),
        Some("application/json"),
        b"{\"traces\": [".to_vec(),
    )
    .await
    .problem(400);
    s.post(&format!("/v1/datasets/{ds}/traces"), &json!({"traces": []}))
        .await
        .problem(422);

    // The good lines go in.
    lines.remove(3);
    let a = s
        .send(
            Method::POST,
            &format!("/v1/datasets/{ds}/traces"),
            Some(ADMIN),
            Some("application/x-ndjson"),
            lines.join("\n").into_bytes(),
        )
        .await;
    assert_eq!(a.status, 201);
    assert_eq!(a.json()["inserted"], 4);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn uploads_of_other_media_types_or_over_the_limit_are_refused() {
    let s = start_with(|c| c.max_upload_bytes = 50_000).await;
    let ds = s.bubblesort_dataset().await;
    let path = format!("/v1/datasets/{ds}/traces");
    s.send(
        Method::POST,
        &path,
        Some(ADMIN),
        Some("text/csv"),
        b"a,b".to_vec(),
    )
    .await
    .problem(415);
    s.send(Method::POST, &path, Some(ADMIN), None, b"{}".to_vec())
        .await
        .problem(415);
    let schema = bubblesort::schema();
    let traces = bubblesort::generate(50, 1);
    let body = serde_json::to_vec(
        &json!({"traces": traces.iter().map(|t| t.to_spec(&schema)).collect::<Vec<_>>()}),
    )
    .unwrap();
    assert!(body.len() > 50_000);
    let p = s
        .send(
            Method::POST,
            &path,
            Some(ADMIN),
            Some("application/json"),
            body,
        )
        .await
        .problem(413);
    assert_eq!(p["limit_bytes"], 50_000);
    s.send(
        Method::POST,
        "/v1/datasets",
        Some(ADMIN),
        Some("text/plain"),
        b"{}".to_vec(),
    )
    .await
    .problem(415);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_dataset_schemas_are_422_with_a_pointer() {
    let s = start().await;
    let p = s
        .post(
            "/v1/datasets",
            &json!({"name": "x", "observation_dim": 0, "actions": ["a"]}),
        )
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/observation_dim");
    let p = s
        .post(
            "/v1/datasets",
            &json!({"name": "x", "observation_dim": 2, "actions": ["a", "a"]}),
        )
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/actions/1");
    let p = s
        .post(
            "/v1/datasets",
            &json!({"name": "", "observation_dim": 2, "actions": ["a"]}),
        )
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/name");
    let p = s
        .post("/v1/datasets", &json!({"name": "x", "preset": "chess"}))
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/preset");
    s.post("/v1/datasets", &json!([1, 2])).await.problem(422);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_are_needed_and_their_scopes_are_enforced() {
    let s = start().await;
    // Public routes need none.
    for path in ["/healthz", "/readyz", "/metrics", "/openapi.json"] {
        let a = s.send(Method::GET, path, None, None, Vec::new()).await;
        assert_eq!(a.status, 200, "{path}");
    }
    let a = s
        .send(Method::GET, "/v1/datasets", None, None, Vec::new())
        .await;
    a.problem(401);
    assert!(a.headers["www-authenticate"]
        .to_str()
        .unwrap()
        .starts_with("Bearer"));
    s.send(Method::GET, "/v1/datasets", Some("wrong"), None, Vec::new())
        .await
        .problem(401);
    let forged = format!("hilt_{}_{}", "0".repeat(16), "1".repeat(64));
    s.send(Method::GET, "/v1/datasets", Some(&forged), None, Vec::new())
        .await
        .problem(401);

    // An admin makes a read token over the API.
    let t = s
        .post("/v1/tokens", &json!({"scope": "read", "name": "reader"}))
        .await;
    assert_eq!(t.status, 201);
    let read = t.json()["token"].as_str().unwrap().to_string();
    let read_id = t.json()["id"].as_str().unwrap().to_string();
    assert_eq!(
        s.send(Method::GET, "/v1/datasets", Some(&read), None, Vec::new())
            .await
            .status,
        200
    );
    let p = s
        .send(
            Method::POST,
            "/v1/datasets",
            Some(&read),
            Some("application/json"),
            br#"{"name":"x","preset":"bubblesort"}"#.to_vec(),
        )
        .await
        .problem(403);
    assert_eq!(p["required_scope"], "write");
    s.send(Method::GET, "/v1/tokens", Some(&read), None, Vec::new())
        .await
        .problem(403);

    // Tokens are stored hashed: the secret is nowhere in the database file (on PostgreSQL:
    // nowhere in the tokens table, read as text).
    let stored = if common::pg::server().is_some() {
        let db = s.open_db().await;
        let rows: Vec<String> = sqlx::query_scalar(
            "SELECT id || ' ' || encode(secret_hash, 'hex') || ' ' || scope || ' ' || name
             FROM tokens",
        )
        .fetch_all(&db.reader)
        .await
        .unwrap();
        db.close().await;
        assert!(rows.len() >= 2, "the tokens are there: {rows:?}");
        vec![rows.join("\n").into_bytes()]
    } else {
        let db = std::fs::read(s.dir.path().join("hilt.sqlite")).unwrap();
        let wal = std::fs::read(s.dir.path().join("hilt.sqlite-wal")).unwrap_or_default();
        vec![db, wal]
    };
    let secret = read.rsplit('_').next().unwrap().as_bytes();
    for bytes in &stored {
        assert!(!bytes.windows(secret.len()).any(|w| w == secret));
    }

    // Revoked tokens stop working.
    assert_eq!(s.delete(&format!("/v1/tokens/{read_id}")).await.status, 204);
    s.send(Method::GET, "/v1/datasets", Some(&read), None, Vec::new())
        .await
        .problem(401);
    let listed = s.get("/v1/tokens").await.json();
    assert!(listed["items"]
        .as_array()
        .unwrap()
        .iter()
        .any(|t| t["id"] == read_id.as_str() && t["revoked"] == true));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_an_admin_token_in_the_environment_one_is_made_and_saved_privately() {
    let s = start_with(|c| c.admin_token = None).await;
    let path = s.dir.path().join("admin-token");
    let token = std::fs::read_to_string(&path).unwrap().trim().to_string();
    match &s.server.bootstrap {
        hilt::http::auth::Bootstrap::Generated { token: printed, .. } => {
            assert_eq!(printed, &token)
        }
        other => panic!("expected a generated token, got {other:?}"),
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(
            std::fs::metadata(&path).unwrap().permissions().mode() & 0o777,
            0o600
        );
    }
    assert_eq!(
        s.send(Method::GET, "/v1/tokens", Some(&token), None, Vec::new())
            .await
            .status,
        200
    );
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_routes_and_methods_answer_with_problems() {
    let s = start().await;
    s.get("/v1/nothing").await.problem(404);
    s.send(Method::PUT, "/v1/datasets", Some(ADMIN), None, Vec::new())
        .await
        .problem(405);
    s.stop().await;
}

fn spec_routes(spec: &Value) -> BTreeSet<(String, String)> {
    let mut out = BTreeSet::new();
    for (path, item) in spec["paths"].as_object().unwrap() {
        for method in item.as_object().unwrap().keys() {
            if ["get", "post", "put", "patch", "delete", "head", "options"]
                .contains(&method.as_str())
            {
                out.insert((method.to_uppercase(), path.clone()));
            }
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_route_in_the_spec_is_served_and_every_served_route_is_in_the_spec() {
    let s = start().await;
    let spec = s
        .send(Method::GET, "/openapi.json", None, None, Vec::new())
        .await
        .json();
    assert_eq!(spec["openapi"], "3.1.0");
    let in_spec = spec_routes(&spec);
    let served: BTreeSet<(String, String)> = hilt::http::served_routes()
        .into_iter()
        .map(|(m, p)| (m.to_string(), p.to_string()))
        .collect();
    assert_eq!(in_spec, served, "the spec and the router disagree");

    // The router really answers each one (no 404 "no such route", no 405), and only those
    // methods: the others are 405.
    let all = [
        Method::GET,
        Method::POST,
        Method::PUT,
        Method::PATCH,
        Method::DELETE,
    ];
    let paths: BTreeSet<&String> = served.iter().map(|(_, p)| p).collect();
    for path in paths {
        let concrete = path.replace("{id}", "1");
        for m in &all {
            let a = s
                .send(
                    m.clone(),
                    &concrete,
                    Some(ADMIN),
                    Some("application/json"),
                    b"{}".to_vec(),
                )
                .await;
            let listed = served.contains(&(m.to_string(), path.clone()));
            let routed =
                !(a.status == 405 || (a.status == 404 && a.json()["detail"] == "no such route"));
            assert_eq!(routed, listed, "{m} {path}: {}", a.status);
        }
    }

    // Each operation's x-scope is the scope the server enforces.
    for (path, item) in spec["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            let m: Method = method.to_uppercase().parse().unwrap();
            let enforced = hilt::http::required_scope(&m, path)
                .map(|s| s.as_str())
                .unwrap_or("none");
            assert_eq!(op["x-scope"], enforced, "{method} {path}");
        }
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_count_requests_by_route_in_prometheus_text() {
    let s = start().await;
    s.get("/v1/datasets").await;
    s.get("/v1/datasets/77").await;
    let m = s
        .send(Method::GET, "/metrics", None, None, Vec::new())
        .await;
    assert!(m
        .content_type
        .starts_with("application/openmetrics-text; version=1.0.0"));
    let text = String::from_utf8(m.body).unwrap();
    assert!(
        text.contains(
            r#"hilt_http_requests_total{route="/v1/datasets",method="GET",status="200"} 1"#
        ),
        "{text}"
    );
    assert!(text.contains(
        r#"hilt_http_requests_total{route="/v1/datasets/{id}",method="GET",status="404"} 1"#
    ));
    assert!(text.contains(
        r#"hilt_http_request_duration_seconds_count{route="/v1/datasets",method="GET"} 1"#
    ));
    assert!(text.contains("hilt_sessions_open 0"));
    s.stop().await;
}
