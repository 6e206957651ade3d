//! hg-DAgger/Q over HTTP with the environment on the client's side (issue 17, item 3): a
//! corridor task of our own, annotated demonstrations, an `hg-dagger-q` job on their
//! high-level labels alone, sessions that explore (`epsilon`) and send the pseudo-reward of
//! the option in force with each observation, a second job on that experience, and the
//! refusals of what cannot work. Then a job killed with SIGKILL resumes from its checkpoint
//! and ends as an uninterrupted run does.

mod common;

use std::time::Duration;

use common::child::Hilt;
use common::{is_terminal, ADMIN};
use hilt::wire::Job;
use serde_json::{json, Value};

/// Cells of the corridor.
const N: usize = 5;

/// The corridor: walk to the right end (option `there`), then back to the left end (option
/// `back`). Observation: the position one-hot, then whether the right end was reached.
#[derive(Debug, Clone, Copy)]
struct Corridor {
    pos: usize,
    turned: bool,
}

impl Corridor {
    fn new(pos: usize) -> Corridor {
        Corridor { pos, turned: false }
    }
    fn observation(&self) -> Vec<f32> {
        let mut o = vec![0.0; N + 1];
        o[self.pos] = 1.0;
        o[N] = f32::from(u8::from(self.turned));
        o
    }
    fn done(&self) -> bool {
        self.turned && self.pos == 0
    }
    /// Takes `action`; returns the pseudo-reward of `option` (the one in force): +1 when the
    /// move reaches its subgoal (the right end for `there`, the left end once turned for
    /// `back`), else 0.
    fn act(&mut self, action: &str, option: &str) -> f64 {
        match action {
            "left" => self.pos = self.pos.saturating_sub(1),
            "right" => self.pos = (self.pos + 1).min(N - 1),
            other => panic!("unknown action {other}"),
        }
        let reached = match option {
            "there" => !self.turned && self.pos == N - 1,
            "back" => self.turned && self.pos == 0,
            other => panic!("unknown option {other}"),
        };
        if self.pos == N - 1 {
            self.turned = true;
        }
        f64::from(u8::from(reached))
    }
}

fn hierarchy() -> Value {
    json!({"root": "task", "procedures": [
        {"name": "task", "calls": ["there", "back"]},
        {"name": "there", "calls": ["left", "right"]},
        {"name": "back", "calls": ["left", "right"]},
    ]})
}

/// The teacher's demonstration from `start`, annotated with its call stack.
fn demo(start: usize, annotated: bool) -> Value {
    let mut env = Corridor::new(start);
    let (mut steps, mut annotation) = (Vec::new(), Vec::new());
    let mut first = true;
    while !env.turned {
        steps.push(json!({"observation": env.observation(), "action": "right"}));
        annotation.push(if first {
            json!(["there", "right"])
        } else {
            json!(["right"])
        });
        first = false;
        env.act("right", "there");
    }
    let mut first = true;
    while !env.done() {
        steps.push(json!({"observation": env.observation(), "action": "left"}));
        annotation.push(if first {
            json!([null, "back", "left"])
        } else {
            json!(["left"])
        });
        first = false;
        env.act("left", "back");
    }
    steps.push(json!({"observation": env.observation(), "action": null}));
    annotation.push(json!([null, null]));
    if annotated {
        json!({"steps": steps, "annotation": annotation})
    } else {
        json!({"steps": steps})
    }
}

/// A client of one server (in-process or a child process), with the admin token.
/// The shared test client ([`common::child::Api`]) with this file's corridor helpers.
struct Api {
    inner: common::child::Api,
}

impl Api {
    fn new(url: &str) -> Api {
        Api {
            inner: common::child::Api {
                url: url.to_string(),
                http: reqwest::Client::new(),
            },
        }
    }

    async fn send(&self, method: reqwest::Method, path: &str, body: Option<Value>) -> (u16, Value) {
        let (status, value) = self.inner.call(method, path, body).await;
        (status.as_u16(), value)
    }

    async fn post(&self, path: &str, body: Value) -> (u16, Value) {
        self.send(reqwest::Method::POST, path, Some(body)).await
    }

    /// Asserts a 422 naming `pointer`; returns its detail.
    async fn refused(&self, path: &str, body: Value, pointer: &str) -> String {
        let (status, p) = self.post(path, body.clone()).await;
        assert_eq!(status, 422, "{path} {body}: {p}");
        assert_eq!(p["pointer"], pointer, "{path} {body}: {p}");
        p["detail"].as_str().unwrap().to_string()
    }

    /// A corridor dataset with the hierarchy and `demos` demonstrations from each start.
    async fn corridor(&self, annotated: bool) -> i64 {
        let (status, ds) = self
            .post(
                "/v1/datasets",
                json!({"name": "corridor", "observation_dim": N + 1,
                       "actions": ["left", "right"], "task_dim": 0, "hierarchy": hierarchy()}),
            )
            .await;
        assert_eq!(status, 201, "{ds}");
        let id = ds["id"].as_i64().unwrap();
        let body: String = (0..N - 1)
            .map(|s| demo(s, annotated).to_string() + "\n")
            .collect();
        let res = self
            .inner
            .http
            .post(format!("{}/v1/datasets/{id}/traces", self.inner.url))
            .bearer_auth(ADMIN)
            .header("content-type", "application/x-ndjson")
            .body(body)
            .send()
            .await
            .unwrap();
        assert_eq!(res.status(), 201, "{}", res.text().await.unwrap());
        id
    }

    async fn job(&self, body: Value) -> i64 {
        let (status, job) = self.post("/v1/jobs", body).await;
        assert_eq!(status, 202, "{job}");
        job["id"].as_i64().unwrap()
    }

    async fn get_job(&self, id: i64) -> Job {
        let (status, v) = self
            .send(reqwest::Method::GET, &format!("/v1/jobs/{id}"), None)
            .await;
        assert_eq!(status, 200, "{v}");
        serde_json::from_value(v).unwrap()
    }

    /// Waits for job `id` to end; returns it.
    async fn ended(&self, id: i64) -> Job {
        let start = std::time::Instant::now();
        loop {
            let j = self.get_job(id).await;
            if is_terminal(&j) {
                return j;
            }
            assert!(start.elapsed() < Duration::from_secs(300), "{j:?}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Job `body` to its end; returns its policy.
    async fn trained(&self, body: Value) -> i64 {
        let id = self.job(body).await;
        let j = self.ended(id).await;
        assert_eq!(j.status, hilt::store::jobs::JobStatus::Succeeded, "{j:?}");
        j.policy_id.unwrap()
    }

    /// One episode of `policy` from `start` on the client's side: each step sends the
    /// observation with the pseudo-reward of the previous action's option (read from the
    /// answer's `stack`); the episode's end is sent as `terminated`, a cut-off one finished.
    /// Returns the session and whether it reached the goal.
    async fn episode(
        &self,
        policy: i64,
        epsilon: Option<f64>,
        start: usize,
        horizon: usize,
    ) -> (String, bool) {
        let body = match epsilon {
            Some(e) => json!({"epsilon": e}),
            None => json!({}),
        };
        let (status, s) = self
            .post(&format!("/v1/policies/{policy}/sessions"), body)
            .await;
        assert_eq!(status, 201, "{s}");
        let id = s["id"].as_str().unwrap().to_string();
        let step = format!("/v1/sessions/{id}/step");
        let mut env = Corridor::new(start);
        let mut reward: Option<f64> = None;
        for _ in 0..horizon {
            let mut body = json!({"observation": env.observation()});
            if let Some(r) = reward {
                body["reward"] = json!(r);
            }
            let (status, a) = self.post(&step, body).await;
            assert_eq!(status, 200, "{a}");
            assert_eq!(a["stack"].as_array().unwrap().len(), 2, "{a}");
            let option = a["stack"][1].as_str().unwrap().to_string();
            let action = a["action"].as_str().expect("the policy acts").to_string();
            let r = env.act(&action, &option);
            if env.done() {
                let (status, a) = self
                    .post(
                        &step,
                        json!({"observation": env.observation(), "reward": r,
                               "terminated": true}),
                    )
                    .await;
                assert_eq!(status, 200, "{a}");
                assert_eq!(a["done"], true, "{a}");
                assert!(a["action"].is_null(), "{a}");
                return (id, true);
            }
            reward = Some(r);
        }
        let (status, v) = self
            .post(&format!("/v1/sessions/{id}/finish"), json!({}))
            .await;
        assert!(status < 300, "{v}");
        (id, false)
    }
}

/// The model of the test's jobs: flat observations (no crop), small networks, a target
/// network copied often.
fn model() -> Value {
    json!({"q": {"crop": null, "hidden": 32}, "meta": {"hidden": 32},
           "learning": {"gamma": 0.9, "batch": 32, "target_sync": 25}})
}

fn job(dataset: i64, steps: usize, warm: Option<i64>) -> Value {
    let mut j = json!({"dataset_id": dataset, "algorithm": "hg-dagger-q",
        "config": {"steps": steps, "batch_size": 4, "seed": 3, "learning_rate": 0.003,
                   "model": model()}});
    if let Some(p) = warm {
        j["warm_start"] = json!({"policy_id": p});
    }
    j
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_round_over_http_trains_the_options_on_the_rewards_the_client_sent_and_serves_the_policy(
) {
    let server = common::start().await;
    let api = Api::new(&server.url);
    let ds = api.corridor(true).await;

    // Round 0: the high-level labels of the demonstrations alone. The meta-controller learns
    // which option each state calls for; the options are untrained.
    let p0 = api.trained(job(ds, 400, None)).await;
    let mut solved0 = 0;
    for start in 0..N - 1 {
        solved0 += usize::from(api.episode(p0, None, start, 3 * N).await.1);
    }

    // Episodes on the client's side, exploring: every action at random (ε = 1).
    let mut sessions = Vec::new();
    for e in 0..12 {
        let (id, _) = api.episode(p0, Some(1.0), e % (N - 1), 60).await;
        sessions.push(id);
    }
    // The experience is stored with its provenance: step, option in force, action, reward.
    let db = server.open_db().await;
    let mut transitions = 0;
    let mut rewarded = 0;
    for id in &sessions {
        let ts = hilt::store::experience::of_session(&db.reader, id)
            .await
            .unwrap();
        assert!(!ts.is_empty(), "session {id} stored its experience");
        for (k, t) in ts.iter().enumerate() {
            assert_eq!(t.step, k as i64, "one transition per step, in order");
            assert!(matches!(t.option, Some(0 | 1)), "{t:?}");
            assert!(matches!(t.action, 0 | 1), "{t:?}");
        }
        transitions += ts.len();
        rewarded += ts.iter().filter(|t| t.reward > 0.0).count();
    }
    assert!(rewarded > 0, "random play reached a subgoal at least once");

    // Round 1: the options learn by Double DQN from that experience, warm from round 0.
    let p1 = api.trained(job(ds, 2400, Some(p0))).await;
    let mut solved = 0;
    for start in 0..N - 1 {
        // Greedy (no epsilon): the meta-controller picks the option, the option acts on its
        // Q-values.
        let (_, ok) = api.episode(p1, None, start, 3 * N).await;
        solved += usize::from(ok);
    }
    eprintln!(
        "hg-dagger-q over HTTP: round 0 (labels only) solves {solved0} of {n} starts greedily; \
         {transitions} transitions ({rewarded} rewarded) from 12 random episodes; round 1 \
         solves {solved} of {n}",
        n = N - 1
    );
    assert!(
        solved0 < N - 1,
        "untrained options do not solve the corridor"
    );
    assert_eq!(solved, N - 1, "the trained options walk there and back");

    // The stateless route and the batch step serve it too.
    let (status, a) = api
        .post(
            &format!("/v1/policies/{p1}/act"),
            json!({"observation": Corridor::new(0).observation()}),
        )
        .await;
    assert_eq!(status, 200, "{a}");
    assert_eq!(a["action"], "right", "{a}");
    assert_eq!(a["stack"], json!(["task", "there"]), "{a}");
    let (_, s) = api
        .post(&format!("/v1/policies/{p1}/sessions"), json!({}))
        .await;
    let sid = s["id"].as_str().unwrap();
    let mut turned = Corridor::new(N - 1);
    turned.turned = true;
    let (status, b) = api
        .post(
            "/v1/sessions/batch",
            json!({"steps": [{"session_id": sid, "observation": turned.observation()}]}),
        )
        .await;
    assert_eq!(status, 200, "{b}");
    assert_eq!(b["results"][0]["result"]["action"], "left", "{b}");
    assert_eq!(b["results"][0]["result"]["stack"][1], "back", "{b}");
    // A batch item's own bad field (a reward out of range, an empty session id) refuses the
    // whole request, before any session is looked up or stepped.
    let turned_obs = turned.observation();
    api.refused(
        "/v1/sessions/batch",
        json!({"steps": [{"session_id": sid, "observation": turned_obs.clone()},
                         {"session_id": "nosuch", "observation": turned_obs.clone(),
                          "reward": 1e12}]}),
        "/steps/1/reward",
    )
    .await;
    api.refused(
        "/v1/sessions/batch",
        json!({"steps": [{"session_id": "", "observation": turned_obs.clone()}]}),
        "/steps/0/session_id",
    )
    .await;
    // The session itself is untouched by the refusals and steps on.
    let (status, b) = api
        .post(
            "/v1/sessions/batch",
            json!({"steps": [{"session_id": sid, "observation": turned_obs}]}),
        )
        .await;
    assert_eq!(status, 200, "{b}");
    assert_eq!(b["results"][0]["ok"], true, "{b}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn what_cannot_work_is_refused_at_submit_or_at_the_step_naming_the_field() {
    let server = common::start().await;
    let api = Api::new(&server.url);
    let ds = api.corridor(true).await;

    // A held-out split cannot rank a policy that never terminates by itself.
    let mut j = job(ds, 10, None);
    j["config"]["validation_split"] = json!(0.25);
    api.refused("/v1/jobs", j, "/config/validation_split").await;
    // The root must call options, and the options actions.
    let mut j = job(ds, 10, None);
    j["hierarchy"] = json!({"root": "task", "procedures": [
        {"name": "task", "calls": ["there", "left"]},
        {"name": "there", "calls": ["left", "right"]}]});
    let detail = api.refused("/v1/jobs", j, "/hierarchy").await;
    assert!(detail.contains("options only"), "{detail}");
    // The default Q-network crops an image around the agent: flat observations have none.
    let mut j = job(ds, 10, None);
    j["config"]["model"] = json!({});
    api.refused("/v1/jobs", j, "/config/model/q/crop").await;
    // Demonstrations without their call stacks give the meta-controller no label.
    let plain = api.corridor(false).await;
    let detail = api
        .refused("/v1/jobs", job(plain, 10, None), "/dataset_id")
        .await;
    assert!(detail.contains("high-level labels"), "{detail}");

    let p = api.trained(job(ds, 40, None)).await;
    let sessions = format!("/v1/policies/{p}/sessions");
    api.refused(&sessions, json!({"epsilon": 1.5}), "/epsilon")
        .await;
    api.refused(&sessions, json!({"epsilon": -0.1}), "/epsilon")
        .await;
    // Only an hg-dagger-q policy explores.
    let flat = api
        .trained(json!({"dataset_id": ds, "algorithm": "bc-mlp", "config": {"steps": 8}}))
        .await;
    let detail = api
        .refused(
            &format!("/v1/policies/{flat}/sessions"),
            json!({"epsilon": 0.1}),
            "/epsilon",
        )
        .await;
    assert!(detail.contains("bc-mlp"), "{detail}");

    let (_, s) = api.post(&sessions, json!({"epsilon": 0.5})).await;
    let step = format!("/v1/sessions/{}/step", s["id"].as_str().unwrap());
    let o = Corridor::new(0).observation();
    let detail = api
        .refused(&step, json!({"observation": o, "reward": 1.0}), "/reward")
        .await;
    assert!(detail.contains("first step"), "{detail}");
    api.refused(
        &step,
        json!({"observation": o, "terminated": true}),
        "/terminated",
    )
    .await;
    let (status, a) = api.post(&step, json!({"observation": o})).await;
    assert_eq!(status, 200, "{a}");
    api.refused(&step, json!({"observation": o, "reward": 2e9}), "/reward")
        .await;
    api.refused(
        &step,
        json!({"observation": o, "terminated": true}),
        "/reward",
    )
    .await;
    api.refused(
        &step,
        json!({"observation": [0.0], "reward": 0.0, "terminated": true}),
        "/observation",
    )
    .await;
    let (status, p) = api
        .post(&step, json!({"observation": o, "reward": "1"}))
        .await;
    assert_eq!(status, 422, "{p}");
    // Nothing refused was recorded: the session goes on and ends where the client says.
    let (status, a) = api
        .post(
            &step,
            json!({"observation": o, "reward": 0.0, "terminated": true}),
        )
        .await;
    assert_eq!(status, 200, "{a}");
    assert_eq!(a["done"], true);
    let (status, _) = api.post(&step, json!({"observation": o})).await;
    assert_eq!(status, 409, "a finished session takes no more steps");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_hg_dagger_q_job_killed_after_a_checkpoint_resumes_and_ends_as_an_uninterrupted_run_would(
) {
    let dir = tempfile::tempdir().unwrap();
    let first = Hilt::start(dir.path(), 1, &[]);
    let api = Api::new(&first.url);
    let ds = api.corridor(true).await;
    let p0 = api.trained(job(ds, 40, None)).await;
    for e in 0..6 {
        api.episode(p0, Some(1.0), e % (N - 1), 40).await;
    }
    let long = || {
        let mut j = job(ds, 24_000, Some(p0));
        j["config"]["checkpoint_every"] = json!(4_000);
        j
    };
    let id = api.job(long()).await;
    first
        .wait_job(id, Duration::from_secs(300), |j| {
            j.checkpoint_step.is_some_and(|s| s >= 4_000)
        })
        .await;
    first.kill();

    let second = Hilt::start(dir.path(), 2, &[]);
    let api = Api::new(&second.url);
    // The same job again, never interrupted, beside the rescued one.
    let reference = api.job(long()).await;
    let done = api.ended(id).await;
    assert_eq!(
        done.status,
        hilt::store::jobs::JobStatus::Succeeded,
        "{done:?}"
    );
    let from = done
        .resumed_from_step
        .expect("it resumed from its checkpoint");
    assert!((4_000..24_000).contains(&from), "{done:?}");
    let reference = api.ended(reference).await;
    assert!(reference.resumed_from_step.is_none(), "{reference:?}");
    assert_eq!(
        second.weights(done.policy_id.unwrap()).await,
        second.weights(reference.policy_id.unwrap()).await,
        "the resumed run (replay rebuilt from the stored sessions, priorities and target \
         networks from the checkpoint) equals the uninterrupted one, bit for bit"
    );
    eprintln!("hg-dagger-q crash: SIGKILL after checkpoint; resumed from step {from}");
    second.kill();
}
