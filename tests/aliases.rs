//! Policy aliases against a real server: a named alias of a dataset's lineage, moved
//! atomically and recorded (who, when, from which policy), and taken by sessions, `act` and
//! evaluation in place of a policy id.

mod common;

use std::time::Duration;

use common::{is_terminal, start, TestServer};
use hilt::envs::bubblesort::{self, Env};
use hilt::store::jobs::JobStatus;
use reqwest::Method;
use serde_json::{json, Value};

/// A briefly trained HVIL policy of dataset `ds`.
async fn policy(s: &TestServer, ds: i64, seed: u64) -> i64 {
    let a = s
        .post(
            "/v1/jobs",
            &json!({"dataset_id": ds, "algorithm": "hvil", "preset": "bubblesort",
                    "config": {"steps": 40, "seed": seed}}),
        )
        .await;
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let id = a.json()["id"].as_i64().unwrap();
    let done = s.wait_job(id, Duration::from_secs(300), is_terminal).await;
    assert_eq!(done.status, JobStatus::Succeeded, "{done:?}");
    done.policy_id.unwrap()
}

async fn dataset_with_demos(s: &TestServer) -> i64 {
    let ds = s.bubblesort_dataset().await;
    let demos: Vec<_> = [vec![2, 1], vec![3, 1, 2]]
        .into_iter()
        .map(|v| bubblesort::demonstrate(Env::new(v)))
        .collect();
    assert_eq!(s.upload_ndjson(ds, &demos).await.status, 201);
    ds
}

async fn put(s: &TestServer, token: &str, path: &str, body: Value) -> common::child::http::Answer {
    s.send(
        Method::PUT,
        path,
        Some(token),
        Some("application/json"),
        serde_json::to_vec(&body).unwrap(),
    )
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_alias_is_moved_atomically_with_its_history_and_serves_sessions_act_and_evaluation() {
    let s = start().await;
    let ds = dataset_with_demos(&s).await;
    let (p1, p2) = (policy(&s, ds, 1).await, policy(&s, ds, 2).await);
    let other_ds = dataset_with_demos(&s).await;
    let foreign = policy(&s, other_ds, 3).await;
    let bot = s
        .post(
            "/v1/tokens",
            &json!({"scope": "write", "name": "trainer-bot"}),
        )
        .await
        .json();
    let (bot_id, bot_token) = (
        bot["id"].as_str().unwrap().to_string(),
        bot["token"].as_str().unwrap().to_string(),
    );
    let at = format!("/v1/datasets/{ds}/aliases/production");

    let created = put(&s, &bot_token, &at, json!({"policy_id": p1})).await;
    assert_eq!(
        created.status,
        201,
        "{}",
        String::from_utf8_lossy(&created.body)
    );
    assert_eq!(created.json()["previous_policy_id"], Value::Null);
    let moved = put(&s, &bot_token, &at, json!({"policy_id": p2})).await;
    assert_eq!(moved.status, 200);
    assert_eq!(
        (
            moved.json()["policy_id"].clone(),
            moved.json()["previous_policy_id"].clone()
        ),
        (json!(p2), json!(p1))
    );
    // Where it points already: nothing recorded.
    assert_eq!(
        put(&s, common::ADMIN, &at, json!({"policy_id": p2}))
            .await
            .json()["moves"],
        2
    );
    let history = s.get(&format!("{at}/history")).await.json();
    let moves = history["moves"].as_array().unwrap();
    assert_eq!(moves.len(), 2);
    assert_eq!(
        (
            moves[0]["from_policy_id"].clone(),
            moves[0]["to_policy_id"].clone()
        ),
        (json!(p1), json!(p2))
    );
    assert_eq!(moves[1]["from_policy_id"], Value::Null);
    for m in moves {
        assert_eq!(m["token_id"], bot_id.as_str());
        assert_eq!(m["token_name"], "trainer-bot");
        assert!(m["moved_at"].as_str().unwrap().ends_with('Z'));
    }

    // Refusals: a policy of another lineage, a bad name, a read token, unknown ones.
    let p = put(&s, common::ADMIN, &at, json!({"policy_id": foreign}))
        .await
        .problem(422);
    assert_eq!(p["pointer"], "/policy_id");
    put(&s, common::ADMIN, &at, json!({"policy_id": 999}))
        .await
        .problem(422);
    put(
        &s,
        common::ADMIN,
        &format!("/v1/datasets/{ds}/aliases/-bad"),
        json!({"policy_id": p1}),
    )
    .await
    .problem(400);
    let reader = s.post("/v1/tokens", &json!({"scope": "read"})).await.json();
    put(
        &s,
        reader["token"].as_str().unwrap(),
        &at,
        json!({"policy_id": p1}),
    )
    .await
    .problem(403);
    s.get(&format!("/v1/datasets/{ds}/aliases/staging"))
        .await
        .problem(404);
    s.get("/v1/datasets/999/aliases").await.problem(404);
    assert_eq!(
        s.get(&at).await.json()["policy_id"],
        p2,
        "refusals moved nothing"
    );

    // Sessions, act and evaluation through the alias use the policy it points at.
    let env = Env::new(vec![2, 1]);
    let session = s
        .post(&format!("{at}/sessions"), &json!({"task": env.task()}))
        .await;
    assert_eq!(session.status, 201);
    assert_eq!(session.json()["policy_id"], p2);
    let via_alias = s
        .post(
            &format!("{at}/act"),
            &json!({"task": env.task(), "observation": env.observation()}),
        )
        .await
        .json();
    let direct = s
        .post(
            &format!("/v1/policies/{p2}/act"),
            &json!({"task": env.task(), "observation": env.observation()}),
        )
        .await
        .json();
    assert_eq!(via_alias["policy_id"], p2);
    assert_eq!(via_alias["action"], direct["action"]);
    let evaluation = s
        .post(&format!("{at}/evaluate"), &json!({"dataset_id": ds}))
        .await
        .json();
    assert_eq!(evaluation["policy_id"], p2);
    // An act episode begun before a move goes on with the policy it began on.
    assert_eq!(
        put(&s, common::ADMIN, &at, json!({"policy_id": p1}))
            .await
            .status,
        200
    );
    let mut next = env.clone();
    if let Some(a) = via_alias["action"].as_str() {
        next.act(bubblesort::ACTIONS.iter().position(|x| *x == a).unwrap());
    }
    let goes_on = s
        .post(
            &format!("{at}/act"),
            &json!({"state": via_alias["state"], "observation": next.observation()}),
        )
        .await;
    assert_eq!(
        goes_on.status,
        200,
        "{}",
        String::from_utf8_lossy(&goes_on.body)
    );
    assert_eq!(goes_on.json()["policy_id"], p2);
    let listed = s.get(&format!("/v1/datasets/{ds}/aliases")).await.json();
    assert_eq!(listed["items"][0]["name"], "production");
    assert_eq!(listed["items"][0]["policy_id"], p1);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_moves_each_record_the_policy_the_previous_one_left() {
    let s = start().await;
    let ds = dataset_with_demos(&s).await;
    let (p1, p2) = (policy(&s, ds, 1).await, policy(&s, ds, 2).await);
    let at = format!("/v1/datasets/{ds}/aliases/canary");
    let moves = (0..16).map(|i| {
        let (s, at) = (&s, at.clone());
        async move {
            let target = if i % 2 == 0 { p1 } else { p2 };
            put(s, common::ADMIN, &at, json!({"policy_id": target})).await
        }
    });
    for a in futures::future::join_all(moves).await {
        assert!(
            a.status.is_success(),
            "{}",
            String::from_utf8_lossy(&a.body)
        );
    }
    let alias = s.get(&at).await.json();
    let history = s.get(&format!("{at}/history")).await.json();
    let moves = history["moves"].as_array().unwrap();
    assert_eq!(moves.len() as i64, alias["moves"].as_i64().unwrap());
    // Newest first: each move starts where the one before it ended, and the newest ends
    // where the alias points.
    assert_eq!(moves[0]["to_policy_id"], alias["policy_id"]);
    for w in moves.windows(2) {
        assert_eq!(w[0]["from_policy_id"], w[1]["to_policy_id"], "{history}");
        assert_ne!(w[0]["from_policy_id"], w[0]["to_policy_id"]);
    }
    assert_eq!(moves.last().unwrap()["from_policy_id"], Value::Null);
    s.stop().await;
}
