//! The dashboard: one static page (HTML, CSS, vanilla JS) compiled into the binary and served at
//! `/`, with the drawing module of each built-in environment that has one
//! ([`crate::envs::Environment::dashboard_module`]) at `/dashboard/envs/<name>.js`. The assets
//! need no token: the page asks for one, keeps it in the browser's session storage and calls
//! the API with it. Nothing is loaded from elsewhere, and the Content-Security-Policy says so
//! to the browser.

use std::sync::{LazyLock, OnceLock};

use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};

/// Only this origin's scripts, styles, images and API; no inline script, no frames.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; script-src 'self'; \
     style-src 'self'; img-src 'self'; connect-src 'self'; base-uri 'none'; \
     form-action 'none'; frame-ancestors 'none'";

struct Asset {
    body: &'static [u8],
    content_type: &'static str,
    /// A strong validator: the browser revalidates (`no-cache`) and gets a 304 while the binary
    /// is the same, and the new asset right after an upgrade.
    etag: OnceLock<String>,
}

impl Asset {
    const fn new(body: &'static [u8], content_type: &'static str) -> Asset {
        Asset {
            body,
            content_type,
            etag: OnceLock::new(),
        }
    }
    fn etag(&self) -> &str {
        self.etag.get_or_init(|| etag_of(self.body))
    }
}

fn etag_of(body: &[u8]) -> String {
    let digest = Sha256::digest(body);
    let hex: String = digest[..12].iter().map(|b| format!("{b:02x}")).collect();
    format!("\"{hex}\"")
}

macro_rules! asset {
    ($file:literal, $content_type:literal) => {
        Asset::new(include_bytes!(concat!("dashboard/", $file)), $content_type)
    };
}

static INDEX: Asset = asset!("index.html", "text/html; charset=utf-8");
static APP_JS: Asset = asset!("app.js", "text/javascript; charset=utf-8");
static STYLE_CSS: Asset = asset!("style.css", "text/css; charset=utf-8");
static FAVICON: Asset = asset!("favicon.svg", "image/svg+xml");

/// The environments' drawing modules by file name (`<preset>.js`), built from the registry.
static ENV_MODULES: LazyLock<Vec<(String, Asset)>> = LazyLock::new(|| {
    crate::envs::all()
        .iter()
        .filter_map(|env| {
            let js = env.dashboard_module()?;
            Some((
                format!("{}.js", env.name()),
                Asset::new(js.as_bytes(), "text/javascript; charset=utf-8"),
            ))
        })
        .collect()
});

/// `GET /dashboard/envs/{module}`: the drawing module of the environment `module` names
/// (`bubblesort.js`); 404 for an environment without one.
pub async fn env_module(
    axum::extract::Path(module): axum::extract::Path<String>,
    headers: HeaderMap,
) -> Result<Response, super::error::ApiError> {
    let (_, asset) = ENV_MODULES
        .iter()
        .find(|(file, _)| *file == module)
        .ok_or_else(|| {
            super::error::ApiError::not_found(format!(
                "no environment drawing module {module:?} (known: {})",
                crate::envs::quoted_names()
            ))
        })?;
    Ok(serve(asset, &headers))
}

fn serve(asset: &Asset, request: &HeaderMap) -> Response {
    let etag = asset.etag();
    let fresh = request
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|t| t.trim() == etag || t.trim() == "*"));
    let headers = [
        (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
        (
            header::ETAG,
            HeaderValue::from_str(etag).expect("a hex etag is a header value"),
        ),
        (
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(CONTENT_SECURITY_POLICY),
        ),
        (
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ),
        (
            header::REFERRER_POLICY,
            HeaderValue::from_static("no-referrer"),
        ),
    ];
    if fresh {
        return (StatusCode::NOT_MODIFIED, headers).into_response();
    }
    (
        StatusCode::OK,
        headers,
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static(asset.content_type),
        )],
        asset.body,
    )
        .into_response()
}

pub async fn index(headers: HeaderMap) -> Response {
    serve(&INDEX, &headers)
}

pub async fn app_js(headers: HeaderMap) -> Response {
    serve(&APP_JS, &headers)
}

pub async fn style_css(headers: HeaderMap) -> Response {
    serve(&STYLE_CSS, &headers)
}

pub async fn favicon(headers: HeaderMap) -> Response {
    serve(&FAVICON, &headers)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_loads_only_assets_that_are_served_here() {
        let html = std::str::from_utf8(INDEX.body).unwrap();
        for route in [
            "/dashboard/app.js",
            "/dashboard/style.css",
            "/dashboard/favicon.svg",
        ] {
            assert!(html.contains(route), "index.html does not use {route}");
        }
        // The environments' modules are loaded by app.js, for the datasets that need them.
        let app = std::str::from_utf8(APP_JS.body).unwrap();
        assert!(app.contains("/dashboard/envs/"));
        // The CSP forbids inline script and style: the page must not rely on them.
        assert!(!html.contains("<script>") && !html.contains("style="));
        assert!(!html.contains("http://") && !html.contains("https://"));
    }

    #[test]
    fn an_unchanged_asset_is_answered_304() {
        let mut h = HeaderMap::new();
        h.insert(
            header::IF_NONE_MATCH,
            HeaderValue::from_str(APP_JS.etag()).unwrap(),
        );
        assert_eq!(serve(&APP_JS, &h).status(), StatusCode::NOT_MODIFIED);
        assert_eq!(serve(&APP_JS, &HeaderMap::new()).status(), StatusCode::OK);
    }

    #[test]
    fn every_environment_module_is_served_and_the_generic_script_names_none() {
        let app = std::str::from_utf8(APP_JS.body).unwrap().to_lowercase();
        for env in crate::envs::all() {
            let file = format!("{}.js", env.name());
            let served = ENV_MODULES.iter().find(|(f, _)| *f == file);
            assert_eq!(env.dashboard_module().is_some(), served.is_some());
            assert!(!app.contains(env.name()), "app.js names {}", env.name());
            if let Some((_, asset)) = served {
                let js = std::str::from_utf8(asset.body).unwrap();
                assert!(
                    js.contains(&format!("hiltEnvs.register({:?}", env.name())),
                    "{file} does not register itself"
                );
            }
        }
    }
}
