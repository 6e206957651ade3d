//! Starting and stopping the whole service: database, tokens, workers, sweeper, listener.

use std::net::SocketAddr;
use std::sync::Arc;

use anyhow::Context;
use tokio::sync::watch;
use tokio::task::JoinHandle;

use super::auth::{bootstrap, Bootstrap};
use super::{router, AppState};
use crate::config::Config;
use crate::jobs::Jobs;
use crate::serving::StateKey;
use crate::store::Db;

/// A running service.
pub struct Server {
    /// The address it listens on (the real port when the config said 0).
    pub addr: SocketAddr,
    pub state: AppState,
    /// What happened to the bootstrap admin token.
    pub bootstrap: Bootstrap,
    shutdown: watch::Sender<bool>,
    http: JoinHandle<std::io::Result<()>>,
    workers: Vec<JoinHandle<()>>,
    /// The job system's own pools, when it has workers (see [`start`]).
    jobs_db: Option<Db>,
}

/// Read connections in the pool.
const READERS: u32 = 4;
/// Read connections of the job system's own pools (workers read their job's dataset).
const JOB_READERS: u32 = 2;

/// Opens the store, makes sure an admin token exists, starts the workers and the listener.
pub async fn start(config: Config) -> anyhow::Result<Server> {
    let config = Arc::new(config);
    // On PostgreSQL too: the admin token file and the session key live there.
    crate::store::create_data_dir(&config.data_dir)?;
    // Request handlers wait at most `db_lock_wait` for a lock (then answer 503 with
    // Retry-After); the job system's writes (checkpoints, outcomes, the supervisor's record of
    // a dead worker) go through pools of their own that wait as long as a worker's do.
    let db = Db::connect_with(&config.database, READERS, Some(config.db_lock_wait)).await?;
    let bootstrap = bootstrap(&db, &config.data_dir, config.admin_token.as_deref()).await?;
    let key = StateKey::load_or_create(&config.data_dir)?;
    let db_name = db.describe();
    let jobs_db = match config.workers {
        0 => None,
        _ => Some(Db::connect(&config.database, JOB_READERS).await?),
    };
    let jobs = Jobs::new(
        jobs_db.clone().unwrap_or_else(|| db.clone()),
        config.clone(),
    );
    let state = AppState::new(config.clone(), db, jobs.clone(), key);
    let (shutdown, shutdown_rx) = watch::channel(false);
    let workers = jobs.spawn_workers(shutdown_rx.clone());

    // Close idle sessions.
    {
        let state = state.clone();
        let mut stop = shutdown_rx.clone();
        let every = (config.session_idle / 4).clamp(
            std::time::Duration::from_millis(100),
            std::time::Duration::from_secs(30),
        );
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            loop {
                tokio::select! {
                    _ = tick.tick() => {
                        let n = state.sessions.expire();
                        if n > 0 {
                            state.telemetry.sessions_expired.inc_by(n as u64);
                            tracing::debug!(count = n, "idle sessions closed");
                        }
                    }
                    _ = stop.changed() => break,
                }
            }
        });
    }

    // Close the sessions of revoked tokens (a revocation through another server of a shared
    // database, which this one learns of only from the database).
    {
        let state = state.clone();
        let mut stop = shutdown_rx.clone();
        let every = super::revocation_check(&config);
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            loop {
                tokio::select! {
                    _ = tick.tick() => {
                        for owner in state.sessions.owners() {
                            if let Ok(false) = state.auth.is_live(&owner).await {
                                let n = state.sessions.close_owned_by(&owner);
                                tracing::info!(sessions = n, "sessions of a revoked token closed");
                            }
                        }
                    }
                    _ = stop.changed() => break,
                }
            }
        });
    }

    let listener = tokio::net::TcpListener::bind(config.addr)
        .await
        .with_context(|| format!("listening on {}", config.addr))?;
    let addr = listener.local_addr()?;
    let app = router(state.clone());
    let http = tokio::spawn(serve(
        listener,
        app,
        config.max_connections,
        config.header_read_timeout,
        shutdown_rx,
    ));
    tracing::info!(%addr, workers = config.workers, database = %db_name, "hilt is serving");
    Ok(Server {
        addr,
        state,
        bootstrap,
        shutdown,
        http,
        workers,
        jobs_db,
    })
}

impl Server {
    /// The base URL, e.g. `http://127.0.0.1:41234`.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Graceful shutdown: stops accepting connections and claiming jobs, stops running jobs
    /// cooperatively at their next batch (they go back to the queue, lease released, and
    /// resume from their last checkpoint), lets in-flight requests finish for at most
    /// `shutdown_timeout` (then closes what is left, e.g. SSE streams), and closes the database.
    pub async fn shutdown(self) -> anyhow::Result<()> {
        let _ = self.shutdown.send(true);
        for w in self.workers {
            let _ = w.await;
        }
        let limit = self.state.config.shutdown_timeout;
        let mut http = self.http;
        match tokio::time::timeout(limit, &mut http).await {
            Ok(joined) => joined??,
            Err(_) => {
                tracing::warn!(
                    timeout_secs = limit.as_secs(),
                    "requests still open at the shutdown timeout were closed"
                );
                http.abort();
            }
        }
        self.state.db.close().await;
        if let Some(db) = self.jobs_db {
            db.close().await;
        }
        Ok(())
    }
}

/// The accept loop: HTTP/1.1 connections (hyper) over the router, at most `max_connections`
/// at once (past it the listener waits, so the process never runs out of descriptors: pending
/// connections wait in the kernel's backlog), each closed if a request's head (request line
/// and headers) is not in within `header_read_timeout` (a keep-alive connection idle that long
/// is closed too). On shutdown it stops accepting, lets every connection finish its request in
/// flight, and returns when all are closed ([`Server::shutdown`] bounds that wait).
async fn serve(
    listener: tokio::net::TcpListener,
    app: axum::Router,
    max_connections: usize,
    header_read_timeout: std::time::Duration,
    mut stop: watch::Receiver<bool>,
) -> std::io::Result<()> {
    use hyper_util::rt::{TokioIo, TokioTimer};
    use hyper_util::service::TowerToHyperService;

    let permits = Arc::new(tokio::sync::Semaphore::new(max_connections));
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder
        .timer(TokioTimer::new())
        .header_read_timeout(header_read_timeout)
        .max_buf_size(MAX_HEAD_BYTES)
        .keep_alive(true);
    let mut connections = tokio::task::JoinSet::new();
    loop {
        let permit = tokio::select! {
            p = permits.clone().acquire_owned() => p.expect("the semaphore is never closed"),
            _ = stopped(&mut stop) => break,
        };
        let stream = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => stream,
                Err(e) => {
                    // Out of descriptors or a connection reset before it was accepted: wait a
                    // little rather than spin (as axum::serve does).
                    tracing::warn!(error = %e, "accept error");
                    tokio::time::sleep(std::time::Duration::from_millis(100)).await;
                    continue;
                }
            },
            _ = stopped(&mut stop) => break,
        };
        let _ = stream.set_nodelay(true);
        let service = TowerToHyperService::new(app.clone());
        let conn = builder.serve_connection(TokioIo::new(ProblemIo::new(stream)), service);
        let mut stop = stop.clone();
        connections.spawn(async move {
            let _permit = permit;
            let mut conn = std::pin::pin!(conn);
            tokio::select! {
                r = conn.as_mut() => r,
                _ = stopped(&mut stop) => {
                    conn.as_mut().graceful_shutdown();
                    conn.await
                }
            }
        });
        while connections.try_join_next().is_some() {}
    }
    drop(listener);
    while connections.join_next().await.is_some() {}
    Ok(())
}

/// Resolves once the shutdown signal is given.
async fn stopped(stop: &mut watch::Receiver<bool>) {
    let _ = stop.wait_for(|v| *v).await;
}

/// The most bytes of a request's line and headers read before it is answered 431. Set rather
/// than hyper's default (about 408 KiB), which is checked only when a read leaves the head
/// incomplete: a head a little past it that arrives in one read is still served.
const MAX_HEAD_BYTES: usize = 128 * 1024;

/// A connection's socket, through which hyper's own answers to a request it cannot parse
/// (400 for a malformed request line or header, 414 for a URI past 65,534 bytes, 431 for a
/// head past [`MAX_HEAD_BYTES`]), which are empty, go out as problem+json like every
/// other error of the API.
struct ProblemIo<I> {
    inner: I,
    /// A replacement being written: its bytes, how many are out, and how many bytes of
    /// hyper's write it stands for.
    replacing: Option<(Vec<u8>, usize, usize)>,
}

impl<I> ProblemIo<I> {
    fn new(inner: I) -> Self {
        ProblemIo {
            inner,
            replacing: None,
        }
    }
}

/// The problem+json response standing for hyper's automatic `head`, if `head` is one.
fn problem_for_automatic(head: &[u8]) -> Option<Vec<u8>> {
    use axum::http::StatusCode;
    let rest = head.strip_prefix(b"HTTP/1.1 ")?;
    let (status, kind, detail) = match rest.get(..4)? {
        b"400 " => (
            StatusCode::BAD_REQUEST,
            "bad-request",
            "the request line or a header is malformed",
        ),
        b"414 " => (
            StatusCode::URI_TOO_LONG,
            "uri-too-long",
            "the URI is longer than the limit of 65534 bytes",
        ),
        b"431 " => (
            StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE,
            "header-fields-too-large",
            "the request's head (line and headers) exceeds the limit of 128 KiB",
        ),
        _ => return None,
    };
    // Only hyper's own, bodiless answer: every answer of the application has a content type.
    let lower = head.to_ascii_lowercase();
    if lower.windows(13).any(|w| w == b"content-type:")
        || !lower.windows(18).any(|w| w == b"content-length: 0\r")
    {
        return None;
    }
    let body = serde_json::to_vec(&super::error::ApiError::new(status, kind, detail).problem())
        .expect("a problem serialises");
    let mut out = format!(
        "HTTP/1.1 {} {}\r\ncontent-type: {}\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
        status.as_u16(),
        status.canonical_reason().unwrap_or(""),
        super::error::PROBLEM_JSON,
        body.len()
    )
    .into_bytes();
    out.extend_from_slice(&body);
    Some(out)
}

impl<I: tokio::io::AsyncRead + Unpin> tokio::io::AsyncRead for ProblemIo<I> {
    fn poll_read(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl<I: tokio::io::AsyncWrite + Unpin> ProblemIo<I> {
    /// Writes the replacement on; `Ready(n)` (hyper's bytes it stands for) once all is out.
    fn poll_replacement(
        &mut self,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<usize>> {
        use std::task::Poll;
        while let Some((bytes, done, stands_for)) = &mut self.replacing {
            if *done == bytes.len() {
                let n = *stands_for;
                self.replacing = None;
                return Poll::Ready(Ok(n));
            }
            match std::pin::Pin::new(&mut self.inner).poll_write(cx, &bytes[*done..]) {
                Poll::Ready(Ok(0)) => {
                    return Poll::Ready(Err(std::io::ErrorKind::WriteZero.into()))
                }
                Poll::Ready(Ok(n)) => *done += n,
                Poll::Ready(Err(e)) => return Poll::Ready(Err(e)),
                Poll::Pending => return Poll::Pending,
            }
        }
        Poll::Ready(Ok(0))
    }
}

impl<I: tokio::io::AsyncWrite + Unpin> tokio::io::AsyncWrite for ProblemIo<I> {
    fn poll_write(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &[u8],
    ) -> std::task::Poll<std::io::Result<usize>> {
        if self.replacing.is_none() {
            match problem_for_automatic(buf) {
                Some(bytes) => self.replacing = Some((bytes, 0, buf.len())),
                None => return std::pin::Pin::new(&mut self.inner).poll_write(cx, buf),
            }
        }
        self.poll_replacement(cx)
    }

    fn poll_write_vectored(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> std::task::Poll<std::io::Result<usize>> {
        if self.replacing.is_none() {
            let first = bufs.iter().find(|b| !b.is_empty());
            match first.and_then(|b| problem_for_automatic(b).map(|p| (p, b.len()))) {
                Some((bytes, n)) => self.replacing = Some((bytes, 0, n)),
                None => return std::pin::Pin::new(&mut self.inner).poll_write_vectored(cx, bufs),
            }
        }
        self.poll_replacement(cx)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}
