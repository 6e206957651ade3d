//! The typed HTTP client of the API (reqwest): what the CLI's client commands, the benches and
//! the tests call a server with. Every route's body is a wire type; an error answer becomes a
//! [`Problem`] error (downcast an `anyhow::Error` to it to read the status or pointer).

use anyhow::Context;
use futures::stream::BoxStream;
use futures::StreamExt;
use reqwest::header::{HeaderValue, ACCEPT, AUTHORIZATION, CONTENT_TYPE};
use reqwest::{Method, RequestBuilder, Response, StatusCode};
use serde::de::DeserializeOwned;
use serde::Serialize;

use super::{
    Alias, AliasHistory, CreateDataset, CreateFeedback, CreateJob, CreateSession, Dataset,
    Evaluate, EvaluationAnswer, FeedbackCreated, FeedbackSummary, Job, JobEvent, MoveAlias, Page,
    Policy, Problem, SessionCreated, Step, StepAnswer, Trajectory, UploadTraces, Uploaded,
};

/// A client of one server, with one bearer token.
#[derive(Clone)]
pub struct Client {
    http: reqwest::Client,
    base: String,
    auth: HeaderValue,
}

impl Client {
    /// A client of the server at `base` (`http://host:port`), sending `token`.
    pub fn new(base: &str, token: &str) -> anyhow::Result<Client> {
        Client::with_http(reqwest::Client::new(), base, token)
    }

    /// The same on a reqwest client of the caller's (connection pool, `TCP_NODELAY`…).
    pub fn with_http(http: reqwest::Client, base: &str, token: &str) -> anyhow::Result<Client> {
        let mut auth = HeaderValue::from_str(&format!("Bearer {token}"))
            .context("the token is not a valid header value")?;
        auth.set_sensitive(true);
        Ok(Client {
            http,
            base: base.trim_end_matches('/').to_string(),
            auth,
        })
    }

    /// The server's base URL.
    pub fn base(&self) -> &str {
        &self.base
    }

    /// A request to `path` (with its query), authenticated.
    pub fn request(&self, method: Method, path: &str) -> RequestBuilder {
        self.http
            .request(method, format!("{}{path}", self.base))
            .header(AUTHORIZATION, self.auth.clone())
    }

    /// Passes a success through; turns an error status into a [`Problem`].
    pub async fn check(res: Response) -> anyhow::Result<Response> {
        let status = res.status();
        if status.is_success() {
            return Ok(res);
        }
        let title = status.canonical_reason().unwrap_or("error");
        let text = res.text().await.unwrap_or_default();
        let mut problem = serde_json::from_str::<Problem>(&text)
            .unwrap_or_else(|_| Problem::from_text(status.as_u16(), title, &text));
        problem.status = status.as_u16();
        if problem.title.is_empty() {
            problem.title = title.to_string();
        }
        Err(problem.into())
    }

    /// Sends a request and checks its status.
    async fn answer(&self, req: RequestBuilder) -> anyhow::Result<Response> {
        let res = req
            .send()
            .await
            .with_context(|| format!("cannot reach the server at {}", self.base))?;
        Client::check(res).await
    }

    /// Sends and reads a JSON answer; an error status becomes a [`Problem`].
    pub async fn send<T: DeserializeOwned>(&self, req: RequestBuilder) -> anyhow::Result<T> {
        self.answer(req)
            .await?
            .json()
            .await
            .context("reading the server's answer")
    }

    /// Sends a request answered without a body (204).
    pub async fn send_empty(&self, req: RequestBuilder) -> anyhow::Result<StatusCode> {
        Ok(self.answer(req).await?.status())
    }

    pub async fn get<T: DeserializeOwned>(&self, path: &str) -> anyhow::Result<T> {
        self.send(self.request(Method::GET, path)).await
    }

    pub async fn post<B: Serialize + ?Sized, T: DeserializeOwned>(
        &self,
        path: &str,
        body: &B,
    ) -> anyhow::Result<T> {
        self.send(self.request(Method::POST, path).json(body)).await
    }

    pub async fn delete(&self, path: &str) -> anyhow::Result<()> {
        self.send_empty(self.request(Method::DELETE, path))
            .await
            .map(drop)
    }

    /// Every item of a paginated listing, following `next_cursor`.
    pub async fn list_all<T: DeserializeOwned>(&self, path: &str) -> anyhow::Result<Vec<T>> {
        let sep = if path.contains('?') { '&' } else { '?' };
        let mut items = Vec::new();
        let mut cursor: Option<String> = None;
        loop {
            let url = match &cursor {
                Some(c) => format!("{path}{sep}limit=500&cursor={c}"),
                None => format!("{path}{sep}limit=500"),
            };
            let page: Page<T> = self.get(&url).await?;
            items.extend(page.items);
            match page.next_cursor {
                Some(c) => cursor = Some(c),
                None => return Ok(items),
            }
        }
    }

    /// `POST /v1/datasets`.
    pub async fn create_dataset(&self, body: &CreateDataset) -> anyhow::Result<Dataset> {
        self.post("/v1/datasets", body).await
    }

    /// `POST /v1/datasets/{id}/traces` with a body already encoded as `content_type`
    /// (`application/json` or `application/x-ndjson`).
    pub async fn upload(
        &self,
        dataset: i64,
        content_type: &str,
        body: impl Into<reqwest::Body>,
    ) -> anyhow::Result<Uploaded> {
        self.send(
            self.request(Method::POST, &format!("/v1/datasets/{dataset}/traces"))
                .header(CONTENT_TYPE, content_type)
                .body(body),
        )
        .await
    }

    /// `POST /v1/datasets/{id}/traces` as JSON.
    pub async fn upload_traces(
        &self,
        dataset: i64,
        body: &UploadTraces,
    ) -> anyhow::Result<Uploaded> {
        self.post(&format!("/v1/datasets/{dataset}/traces"), body)
            .await
    }

    /// `GET /v1/datasets/{id}/traces.ndjson`: the dataset's traces, one a line.
    pub async fn download_traces(&self, dataset: i64) -> anyhow::Result<String> {
        self.answer(self.request(
            Method::GET,
            &format!("/v1/datasets/{dataset}/traces.ndjson"),
        ))
        .await?
        .text()
        .await
        .context("reading the dataset's traces")
    }

    /// `POST /v1/jobs`.
    pub async fn create_job(&self, body: &CreateJob) -> anyhow::Result<Job> {
        self.post("/v1/jobs", body).await
    }

    /// `GET /v1/jobs/{id}` (with its attempts).
    pub async fn job(&self, id: i64) -> anyhow::Result<Job> {
        self.get(&format!("/v1/jobs/{id}")).await
    }

    /// Every policy, or those trained on `dataset`.
    pub async fn policies(&self, dataset: Option<i64>) -> anyhow::Result<Vec<Policy>> {
        match dataset {
            Some(d) => self.list_all(&format!("/v1/datasets/{d}/policies")).await,
            None => self.list_all("/v1/policies").await,
        }
    }

    /// `POST /v1/policies/{id}/sessions`.
    pub async fn open_session(
        &self,
        policy: i64,
        body: &CreateSession,
    ) -> anyhow::Result<SessionCreated> {
        self.post(&format!("/v1/policies/{policy}/sessions"), body)
            .await
    }

    /// `PUT /v1/datasets/{id}/aliases/{name}`: points the alias at `policy` (a policy trained
    /// on the dataset), creating it; the server records the move (none if it points there).
    pub async fn move_alias(&self, dataset: i64, name: &str, policy: i64) -> anyhow::Result<Alias> {
        self.send(
            self.request(
                Method::PUT,
                &format!("/v1/datasets/{dataset}/aliases/{name}"),
            )
            .json(&MoveAlias { policy_id: policy }),
        )
        .await
    }

    /// `GET /v1/datasets/{id}/aliases/{name}`.
    pub async fn alias(&self, dataset: i64, name: &str) -> anyhow::Result<Alias> {
        self.get(&format!("/v1/datasets/{dataset}/aliases/{name}"))
            .await
    }

    /// `GET /v1/datasets/{id}/aliases/{name}/history`: every move, newest first.
    pub async fn alias_history(&self, dataset: i64, name: &str) -> anyhow::Result<AliasHistory> {
        self.get(&format!("/v1/datasets/{dataset}/aliases/{name}/history"))
            .await
    }

    /// `POST /v1/datasets/{id}/aliases/{name}/sessions`: a session of the policy the alias
    /// points at now.
    pub async fn open_alias_session(
        &self,
        dataset: i64,
        name: &str,
        body: &CreateSession,
    ) -> anyhow::Result<SessionCreated> {
        self.post(
            &format!("/v1/datasets/{dataset}/aliases/{name}/sessions"),
            body,
        )
        .await
    }

    /// `POST /v1/sessions/{id}/step`.
    pub async fn step(&self, session: &str, body: &Step) -> anyhow::Result<StepAnswer> {
        self.post(&format!("/v1/sessions/{session}/step"), body)
            .await
    }

    /// `DELETE /v1/sessions/{id}`.
    pub async fn close_session(&self, session: &str) -> anyhow::Result<()> {
        self.delete(&format!("/v1/sessions/{session}")).await
    }

    /// `GET /v1/policies/{id}`.
    pub async fn policy(&self, id: i64) -> anyhow::Result<Policy> {
        self.get(&format!("/v1/policies/{id}")).await
    }

    /// `POST /v1/policies/{id}/evaluate`.
    pub async fn evaluate(&self, policy: i64, body: &Evaluate) -> anyhow::Result<EvaluationAnswer> {
        self.post(&format!("/v1/policies/{policy}/evaluate"), body)
            .await
    }

    /// `GET /v1/sessions/{id}/trajectory`: the session's recorded rollout.
    pub async fn trajectory(&self, session: &str) -> anyhow::Result<Trajectory> {
        self.get(&format!("/v1/sessions/{session}/trajectory"))
            .await
    }

    /// `POST /v1/sessions/{id}/finish`: ends a session the client cut off where it stands;
    /// answers its trajectory.
    pub async fn finish_session(&self, session: &str) -> anyhow::Result<Trajectory> {
        self.post(
            &format!("/v1/sessions/{session}/finish"),
            &serde_json::json!({}),
        )
        .await
    }

    /// `POST /v1/sessions/{id}/feedback`.
    pub async fn post_feedback(
        &self,
        session: &str,
        body: &CreateFeedback,
    ) -> anyhow::Result<FeedbackCreated> {
        self.post(&format!("/v1/sessions/{session}/feedback"), body)
            .await
    }

    /// `GET /v1/datasets/{id}/feedback`: the dataset's expert cost by kind and round.
    pub async fn feedback_summary(&self, dataset: i64) -> anyhow::Result<FeedbackSummary> {
        self.get(&format!("/v1/datasets/{dataset}/feedback")).await
    }

    /// `GET /v1/jobs/{id}/events`: the job's server-sent events, read as they come.
    pub async fn job_events(
        &self,
        id: i64,
    ) -> anyhow::Result<BoxStream<'static, anyhow::Result<JobEvent>>> {
        let res = self
            .answer(
                self.request(Method::GET, &format!("/v1/jobs/{id}/events"))
                    .header(ACCEPT, "text/event-stream"),
            )
            .await?;
        Ok(job_events(res.bytes_stream()).boxed())
    }
}

/// The job events of a `text/event-stream` body (LF, CRLF or CR line ends; comments, such as
/// the keep-alives, and events of a name this API does not send are skipped).
pub fn job_events<S, B, E>(body: S) -> impl futures::Stream<Item = anyhow::Result<JobEvent>>
where
    S: futures::Stream<Item = Result<B, E>>,
    B: AsRef<[u8]>,
    E: std::fmt::Display,
{
    use eventsource_stream::Eventsource;
    body.eventsource().filter_map(|ev| async move {
        match ev {
            Err(e) => Some(Err(anyhow::anyhow!("reading the job's event stream: {e}"))),
            Ok(ev) => JobEvent::parse(&ev.event, &ev.data).map(|parsed| {
                parsed.with_context(|| format!("a {} event the client cannot read", ev.event))
            }),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::Progress;

    fn events(chunks: &[&'static str]) -> Vec<JobEvent> {
        let body = futures::stream::iter(
            chunks
                .iter()
                .map(|c| Ok::<_, std::convert::Infallible>(c.as_bytes())),
        );
        futures::executor::block_on(job_events(body).collect::<Vec<_>>())
            .into_iter()
            .collect::<anyhow::Result<_>>()
            .unwrap()
    }

    #[test]
    fn events_split_across_chunks_with_crlf_line_ends_are_read_and_comments_skipped() {
        let progress = serde_json::to_string(&Progress::zero(7)).unwrap();
        let text = format!(
            ":keep-alive\r\n\r\nevent: progress\r\ndata: {progress}\r\n\r\nevent: error\ndata: gone\n\n"
        );
        let text: &'static str = Box::leak(text.into_boxed_str());
        let (a, b) = text.split_at(30);
        assert_eq!(
            events(&[a, b]),
            vec![
                JobEvent::Progress(Progress::zero(7)),
                JobEvent::Error("gone".into())
            ]
        );
    }

    #[test]
    fn an_error_answer_becomes_its_problem() {
        let problem = Problem::from_text(404, "Not Found", "no dataset 999");
        assert_eq!(problem.to_string(), "404 Not Found: no dataset 999");
    }
}
