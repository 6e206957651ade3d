//! A client of one server, in-process or a child process, whose answers are read whole
//! ([`Answer`]), and the requests the HTTP tests share.
#![allow(dead_code)]

use std::time::{Duration, Instant};

use hilt::envs::bubblesort;
use hilt::wire::{CreateDataset, Dataset, Job};
use reqwest::{Method, StatusCode};
use serde::de::DeserializeOwned;
use serde_json::{json, Value};

use super::ADMIN;

/// A response read whole.
#[derive(Debug)]
pub struct Answer {
    pub status: StatusCode,
    pub content_type: String,
    pub headers: reqwest::header::HeaderMap,
    pub body: Vec<u8>,
}

impl Answer {
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&self.body)))
    }
    /// The body as a wire type.
    pub fn parse<T: DeserializeOwned>(&self) -> T {
        serde_json::from_slice(&self.body).unwrap_or_else(|e| {
            panic!(
                "not the expected body ({e}): {}",
                String::from_utf8_lossy(&self.body)
            )
        })
    }
    /// Asserts a problem+json answer with this status and returns it.
    pub fn problem(&self, status: u16) -> Value {
        assert_eq!(
            self.status.as_u16(),
            status,
            "{}",
            String::from_utf8_lossy(&self.body)
        );
        assert_eq!(self.content_type, "application/problem+json");
        let p = self.json();
        assert_eq!(p["status"], status);
        assert!(p["type"].as_str().unwrap().starts_with("urn:hilt:problem:"));
        assert!(p["detail"].as_str().is_some_and(|d| !d.is_empty()));
        p
    }
}

/// A client of the server at `url`; requests carry the admin token unless told otherwise.
#[derive(Clone)]
pub struct Http {
    pub url: String,
    pub http: reqwest::Client,
}

impl Http {
    pub fn new(url: String) -> Http {
        Http {
            url,
            http: reqwest::Client::new(),
        }
    }

    /// The server's address, for raw sockets.
    pub fn addr(&self) -> std::net::SocketAddr {
        self.url
            .trim_start_matches("http://")
            .parse()
            .expect("the server's URL is http://ip:port")
    }

    pub async fn send(
        &self,
        method: Method,
        path: &str,
        token: Option<&str>,
        content_type: Option<&str>,
        body: Vec<u8>,
    ) -> Answer {
        let mut req = self.http.request(method, format!("{}{path}", self.url));
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        if let Some(ct) = content_type {
            req = req.header("content-type", ct);
        }
        let res = req
            .body(body)
            .send()
            .await
            .expect("the request is answered");
        let status = res.status();
        let headers = res.headers().clone();
        let content_type = headers
            .get("content-type")
            .map(|v| v.to_str().unwrap().to_string())
            .unwrap_or_default();
        let body = res.bytes().await.unwrap().to_vec();
        Answer {
            status,
            content_type,
            headers,
            body,
        }
    }

    pub async fn get(&self, path: &str) -> Answer {
        self.send(Method::GET, path, Some(ADMIN), None, Vec::new())
            .await
    }

    /// A typed client of this server (the admin token).
    pub fn client(&self) -> hilt::wire::Client {
        hilt::wire::Client::with_http(self.http.clone(), &self.url, ADMIN).unwrap()
    }

    pub async fn post<B: serde::Serialize + ?Sized>(&self, path: &str, body: &B) -> Answer {
        self.send(
            Method::POST,
            path,
            Some(ADMIN),
            Some("application/json"),
            serde_json::to_vec(body).unwrap(),
        )
        .await
    }

    /// POSTs `body` as it is (application/json) with `token`.
    pub async fn post_raw(&self, path: &str, token: &str, body: &str) -> Answer {
        self.send(
            Method::POST,
            path,
            Some(token),
            Some("application/json"),
            body.as_bytes().to_vec(),
        )
        .await
    }

    pub async fn delete(&self, path: &str) -> Answer {
        self.send(Method::DELETE, path, Some(ADMIN), None, Vec::new())
            .await
    }

    /// A BubbleSort dataset; returns its id.
    pub async fn bubblesort_dataset(&self) -> i64 {
        let a = self
            .post(
                "/v1/datasets",
                &CreateDataset::preset("bubblesort", "bubblesort"),
            )
            .await;
        assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
        a.parse::<Dataset>().id
    }

    /// Uploads `body` to a dataset as `content_type`, with the admin token.
    pub async fn upload(&self, dataset: i64, content_type: &str, body: Vec<u8>) -> Answer {
        self.send(
            Method::POST,
            &format!("/v1/datasets/{dataset}/traces"),
            Some(ADMIN),
            Some(content_type),
            body,
        )
        .await
    }

    /// Uploads traces as NDJSON; returns the answer.
    pub async fn upload_ndjson(&self, dataset: i64, traces: &[hilt::domain::Trace]) -> Answer {
        let schema = bubblesort::schema();
        let mut body = Vec::new();
        for t in traces {
            serde_json::to_writer(&mut body, &t.to_spec(&schema)).unwrap();
            body.push(b'\n');
        }
        self.upload(dataset, "application/x-ndjson", body).await
    }

    /// The traces a dataset holds.
    pub async fn trace_count(&self, dataset: i64) -> i64 {
        self.get(&format!("/v1/datasets/{dataset}")).await.json()["trace_count"]
            .as_i64()
            .unwrap()
    }

    /// A new token of `scope`: (its secret, its id).
    pub async fn token(&self, scope: &str) -> (String, String) {
        let a = self
            .post("/v1/tokens", &json!({"scope": scope, "name": scope}))
            .await;
        assert_eq!(a.status, 201, "{}", String::from_utf8_lossy(&a.body));
        let v = a.json();
        (
            v["token"].as_str().unwrap().to_string(),
            v["id"].as_str().unwrap().to_string(),
        )
    }

    /// Polls a job until `done(job)` holds, for at most `limit`.
    pub async fn wait_job(&self, id: i64, limit: Duration, done: impl Fn(&Job) -> bool) -> Job {
        let start = Instant::now();
        loop {
            let j: Job = self.get(&format!("/v1/jobs/{id}")).await.parse();
            if done(&j) {
                return j;
            }
            assert!(
                start.elapsed() < limit,
                "job {id} did not get there in time: {j:?}"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

/// A valid BubbleSort trace (of a random array of `seed`) as JSON.
pub fn valid_trace(seed: u64) -> Value {
    let t = &bubblesort::generate(1, seed)[0];
    serde_json::to_value(t.to_spec(&bubblesort::schema())).unwrap()
}
