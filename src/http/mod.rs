//! The HTTP API v1 (axum): one module per resource, one [`AppState`].
//!
//! Every error is `application/problem+json` ([`crate::http::error::ApiError`]). Every route except
//! the health, metrics and spec routes and the dashboard's static assets ([`PUBLIC`]) needs
//! `Authorization: Bearer <token>` with a scope that covers it ([`required_scope`]).

pub mod auth;
pub mod dashboard;
pub mod datasets;
pub mod error;
pub mod extract;
pub mod feedback;
pub mod health;
pub mod jobs;
pub mod metrics;
pub mod policies;
pub mod request_id;
pub mod server;
pub mod sessions;
pub mod strict;
pub mod tokens;
pub mod traces;

use std::collections::HashMap;
use std::sync::{Arc, OnceLock};

use axum::extract::{MatchedPath, Request, State};
use axum::http::{header, HeaderValue, Method};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{delete, get, post, MethodRouter};
use axum::Router;

use crate::config::Config;
use crate::http::error::ApiError;
use crate::jobs::Jobs;
use crate::serving;
use crate::store::tokens::Scope;
use crate::store::Db;

/// Shared by every handler. One `Arc`: every middleware layer and extractor clones the state
/// for every request, and one reference count is cheaper than a dozen (measured: a fifth of the
/// rollout step's throughput on two cores).
#[derive(Clone)]
pub struct AppState(Arc<Services>);

/// What the handlers share, behind [`AppState`].
pub struct Services {
    pub config: Arc<Config>,
    pub db: Db,
    pub jobs: Arc<Jobs>,
    pub auth: Arc<auth::Auth>,
    /// The service's metrics and their registry (`/metrics`).
    pub telemetry: crate::telemetry::Telemetry,
    pub policies: Arc<serving::PolicyCache>,
    pub sessions: Arc<serving::Sessions>,
    /// Signs the opaque rollout states of `/act`.
    pub state_key: Arc<serving::StateKey>,
    /// `api/openapi.yaml` as JSON.
    pub openapi: Arc<bytes::Bytes>,
    /// Permits for requests in flight (`config.max_in_flight`); none left: 429.
    pub in_flight: Arc<tokio::sync::Semaphore>,
}

impl AppState {
    pub fn new(
        config: Arc<Config>,
        db: Db,
        jobs: Arc<Jobs>,
        state_key: serving::StateKey,
    ) -> AppState {
        AppState(Arc::new(Services {
            auth: Arc::new(auth::Auth::new(
                db.reader.clone(),
                revocation_check(&config),
            )),
            telemetry: crate::telemetry::Telemetry::new(&jobs.metrics),
            policies: Arc::new(serving::PolicyCache::new(config.policy_cache)),
            sessions: Arc::new(serving::Sessions::new(
                config.max_sessions,
                config.session_idle,
                config.session_finished,
            )),
            state_key: Arc::new(state_key),
            openapi: Arc::new(health::openapi_json().expect("api/openapi.yaml is valid")),
            in_flight: Arc::new(tokio::sync::Semaphore::new(config.max_in_flight)),
            config,
            db,
            jobs,
        }))
    }
}

/// How often a token's liveness is looked at again (the token cache's time, and the check of
/// open streams and sessions): a third of `config.revocation`, so that a revocation takes
/// effect within the bound (cache, then the next check, then the stream's poll).
pub fn revocation_check(config: &Config) -> std::time::Duration {
    (config.revocation / 3).max(std::time::Duration::from_millis(100))
}

/// Serving's failures as problems: bad input 422 at its field, a missing policy or session
/// 404, a rollout that cannot go on 409, the session cap 429 with `Retry-After`.
impl From<serving::Error> for ApiError {
    fn from(e: serving::Error) -> Self {
        match e {
            serving::Error::NotFound(m) => ApiError::not_found(m),
            serving::Error::Invalid(field) => field.into(),
            serving::Error::Conflict(m) => ApiError::conflict(m),
            serving::Error::Gone(m) => {
                ApiError::new(axum::http::StatusCode::GONE, "episode-must-restart", m)
            }
            serving::Error::Capacity {
                message,
                retry_after_secs,
            } => ApiError::too_many(message, retry_after_secs),
            serving::Error::Database(e) => e.into(),
            serving::Error::Internal(e) => ApiError::internal(format!("{e:#}")),
        }
    }
}

impl std::ops::Deref for AppState {
    type Target = Services;
    fn deref(&self) -> &Services {
        &self.0
    }
}

/// Routes that need no token and are never refused for load (probes, scrapes, the spec, and
/// the dashboard's static assets: the page itself asks for a token).
pub const PUBLIC: [&str; 9] = [
    "/healthz",
    "/readyz",
    "/metrics",
    "/openapi.json",
    "/",
    "/dashboard/app.js",
    "/dashboard/style.css",
    "/dashboard/favicon.svg",
    "/dashboard/envs/{module}",
];

/// The scope a route needs; `None` for the public routes.
pub fn required_scope(method: &Method, path: &str) -> Option<Scope> {
    // Rollouts and evaluations change no stored data: a read token may run them.
    const ROLLOUT: [&str; 10] = [
        "/v1/policies/{id}/sessions",
        "/v1/policies/{id}/act",
        "/v1/policies/{id}/evaluate",
        "/v1/sessions/{id}/step",
        "/v1/sessions/{id}/finish",
        "/v1/sessions/{id}",
        "/v1/sessions/batch",
        "/v1/datasets/{id}/aliases/{name}/sessions",
        "/v1/datasets/{id}/aliases/{name}/act",
        "/v1/datasets/{id}/aliases/{name}/evaluate",
    ];
    if PUBLIC.contains(&path) {
        None
    } else if path.starts_with("/v1/tokens") {
        Some(Scope::Admin)
    } else if method == Method::GET || method == Method::HEAD || ROLLOUT.contains(&path) {
        Some(Scope::Read)
    } else {
        Some(Scope::Write)
    }
}

/// Builds the router and the list of `(method, path)` it serves (the spec test compares them).
pub struct Routes {
    router: Router<AppState>,
    served: Vec<(Method, &'static str)>,
}

impl Routes {
    fn new() -> Self {
        Routes {
            router: Router::new(),
            served: Vec::new(),
        }
    }
    fn at(mut self, path: &'static str, methods: &[Method], mr: MethodRouter<AppState>) -> Self {
        for m in methods {
            self.served.push((m.clone(), path));
        }
        self.router = self.router.route(path, mr);
        self
    }
}

/// Every `(method, path)` the API serves, in axum's `{param}` syntax.
pub fn served_routes() -> Vec<(Method, &'static str)> {
    routes().served
}

fn routes() -> Routes {
    use Method as M;
    Routes::new()
        .at("/healthz", &[M::GET], get(health::healthz))
        .at("/readyz", &[M::GET], get(health::readyz))
        .at("/metrics", &[M::GET], get(health::metrics))
        .at("/openapi.json", &[M::GET], get(health::openapi))
        .at("/", &[M::GET], get(dashboard::index))
        .at("/dashboard/app.js", &[M::GET], get(dashboard::app_js))
        .at("/dashboard/style.css", &[M::GET], get(dashboard::style_css))
        .at("/dashboard/favicon.svg", &[M::GET], get(dashboard::favicon))
        .at(
            "/dashboard/envs/{module}",
            &[M::GET],
            get(dashboard::env_module),
        )
        .at(
            "/v1/datasets",
            &[M::GET, M::POST],
            get(datasets::list).post(datasets::create),
        )
        .at(
            "/v1/datasets/{id}",
            &[M::GET, M::DELETE],
            get(datasets::get_one).delete(datasets::remove),
        )
        .at("/v1/traces/{id}", &[M::DELETE], delete(traces::remove))
        .at(
            "/v1/datasets/{id}/traces",
            &[M::GET, M::POST],
            get(traces::list).post(traces::upload),
        )
        .at(
            "/v1/datasets/{id}/traces.ndjson",
            &[M::GET],
            get(traces::download),
        )
        .at(
            "/v1/datasets/{id}/policies",
            &[M::GET],
            get(policies::list_for_dataset),
        )
        .at(
            "/v1/datasets/{id}/aliases",
            &[M::GET],
            get(policies::list_aliases),
        )
        .at(
            "/v1/datasets/{id}/aliases/{name}",
            &[M::GET, M::PUT],
            get(policies::get_alias).put(policies::put_alias),
        )
        .at(
            "/v1/datasets/{id}/aliases/{name}/history",
            &[M::GET],
            get(policies::alias_history),
        )
        .at(
            "/v1/datasets/{id}/aliases/{name}/sessions",
            &[M::POST],
            post(policies::alias_sessions),
        )
        .at(
            "/v1/datasets/{id}/aliases/{name}/act",
            &[M::POST],
            post(policies::alias_act),
        )
        .at(
            "/v1/datasets/{id}/aliases/{name}/evaluate",
            &[M::POST],
            post(policies::alias_evaluate),
        )
        .at(
            "/v1/jobs",
            &[M::GET, M::POST],
            get(jobs::list).post(jobs::create),
        )
        .at("/v1/jobs/{id}", &[M::GET], get(jobs::get_one))
        .at("/v1/jobs/{id}/cancel", &[M::POST], post(jobs::cancel))
        .at("/v1/jobs/{id}/events", &[M::GET], get(jobs::events))
        .at("/v1/policies", &[M::GET], get(policies::list))
        .at("/v1/policies/{id}", &[M::GET], get(policies::get_one))
        .at(
            "/v1/policies/{id}/weights",
            &[M::GET],
            get(policies::weights),
        )
        .at(
            "/v1/policies/{id}/config.json",
            &[M::GET],
            get(policies::config_json),
        )
        .at(
            "/v1/policies/{id}/sessions",
            &[M::POST],
            post(sessions::create),
        )
        .at("/v1/policies/{id}/act", &[M::POST], post(sessions::act))
        .at(
            "/v1/policies/{id}/evaluate",
            &[M::POST],
            post(policies::evaluate),
        )
        .at(
            "/v1/sessions/{id}",
            &[M::GET, M::DELETE],
            get(sessions::get_one).delete(sessions::remove),
        )
        .at("/v1/sessions/{id}/step", &[M::POST], post(sessions::step))
        .at(
            "/v1/sessions/{id}/finish",
            &[M::POST],
            post(feedback::finish),
        )
        .at("/v1/sessions/batch", &[M::POST], post(sessions::batch_step))
        .at(
            "/v1/sessions/{id}/trajectory",
            &[M::GET],
            get(feedback::trajectory),
        )
        .at(
            "/v1/sessions/{id}/feedback",
            &[M::POST],
            post(feedback::create),
        )
        .at(
            "/v1/datasets/{id}/feedback",
            &[M::GET],
            get(feedback::summary),
        )
        .at(
            "/v1/tokens",
            &[M::GET, M::POST],
            get(tokens::list).post(tokens::create),
        )
        .at("/v1/tokens/{id}", &[M::DELETE], delete(tokens::revoke))
}

/// The whole application.
pub fn router(state: AppState) -> Router {
    routes()
        .router
        .fallback(|| async { ApiError::not_found("no such route").into_response() })
        .method_not_allowed_fallback(|| async { ApiError::method_not_allowed().into_response() })
        .layer(middleware::from_fn_with_state(state.clone(), authenticate))
        .layer(middleware::from_fn_with_state(state.clone(), guard))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            metrics::record,
        ))
        .layer(middleware::from_fn(request_id::track))
        .with_state(state)
}

/// Load and time limits: past `max_in_flight` requests at once a request is answered 429 with
/// `Retry-After` (the public routes are exempt); a request whose handler (reading its body
/// included) takes longer than `request_timeout` is answered 503. A streamed response body
/// (SSE, downloads) is not timed.
async fn guard(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let public = req
        .extensions()
        .get::<MatchedPath>()
        .is_some_and(|p| PUBLIC.contains(&p.as_str()));
    let _permit = if public {
        None
    } else {
        match state.in_flight.clone().try_acquire_owned() {
            Ok(p) => Some(p),
            Err(_) => {
                return ApiError::too_many(
                    format!(
                        "the server is handling its limit of {} requests; retry shortly",
                        state.config.max_in_flight
                    ),
                    1,
                )
                .into_response()
            }
        }
    };
    let limit = state.config.request_timeout;
    match tokio::time::timeout(limit, next.run(req)).await {
        Ok(res) => res,
        Err(_) => ApiError::unavailable_retry(
            format!(
                "the request took longer than the limit of {} s",
                limit.as_secs()
            ),
            1,
        )
        .into_response(),
    }
}

/// The methods a served path takes (`HEAD` wherever `GET`) and its `Allow` header value.
fn allowed_methods(path: &str) -> Option<&'static (Vec<Method>, HeaderValue)> {
    static MAP: OnceLock<HashMap<&'static str, (Vec<Method>, HeaderValue)>> = OnceLock::new();
    MAP.get_or_init(|| {
        let mut by_path: HashMap<&'static str, Vec<Method>> = HashMap::new();
        for (m, p) in served_routes() {
            let methods = by_path.entry(p).or_default();
            if m == Method::GET {
                methods.push(Method::HEAD);
            }
            methods.push(m);
        }
        by_path
            .into_iter()
            .map(|(p, mut methods)| {
                methods.sort_by(|a, b| a.as_str().cmp(b.as_str()));
                methods.dedup();
                let names: Vec<&str> = methods.iter().map(|m| m.as_str()).collect();
                let allow = HeaderValue::from_str(&names.join(", ")).expect("method names");
                (p, (methods, allow))
            })
            .collect()
    })
    .get(path)
}

/// Answers 405 with `Allow` for a method the matched path does not take (before any token is
/// looked at: which methods a route takes is public, in the spec), then checks the bearer
/// token against the scope the matched route needs.
async fn authenticate(State(state): State<AppState>, mut req: Request, next: Next) -> Response {
    let Some(path) = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_owned())
    else {
        return next.run(req).await;
    };
    if let Some((methods, allow)) = allowed_methods(&path) {
        if !methods.contains(req.method()) {
            return ApiError::method_not_allowed()
                .with_header(header::ALLOW, allow.clone())
                .into_response();
        }
    }
    let Some(needed) = required_scope(req.method(), &path) else {
        return next.run(req).await;
    };
    match state.auth.authorize(req.headers(), needed).await {
        Ok(principal) => {
            req.extensions_mut().insert(principal);
            next.run(req).await
        }
        Err(e) => e.into_response(),
    }
}

/// A page of a listing (the wire type).
pub use crate::wire::Page;
