//! The page for people at `GET /`: a model's views, the agent's reach step by step, the VAEsp's
//! shape and pose swap, and the serving health, in the browser. Plain HTML, CSS and JavaScript,
//! embedded in the binary at build time (nothing is fetched from elsewhere, so it works with no
//! network); its script calls the same `/v1` routes and `/metrics` as any client, with the bearer
//! token typed into the page when the server needs one.

use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};

const INDEX: &str = include_str!("page/index.html");
const SCRIPT: &str = include_str!("page/app.js");
const STYLE: &str = include_str!("page/style.css");

/// Only this server's own scripts, styles and images (rendered views arrive as `data:` and
/// `blob:` URLs).
const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; img-src 'self' data: blob:; \
     script-src 'self'; style-src 'self'; connect-src 'self'; object-src 'none'; \
     base-uri 'none'; frame-ancestors 'none'";

fn asset(body: &'static str, content_type: &'static str, cache: &'static str) -> Response {
    let mut response = body.into_response();
    let headers = response.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static(cache));
    headers.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    headers.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CONTENT_SECURITY_POLICY),
    );
    response
}

/// `GET /`: the page (revalidated on every load, so an upgraded server's page is seen at once).
pub async fn index() -> Response {
    asset(INDEX, "text/html; charset=utf-8", "no-cache")
}

/// `GET /page/app.js`: the page's script.
pub async fn script() -> Response {
    asset(
        SCRIPT,
        "text/javascript; charset=utf-8",
        "public, max-age=300, must-revalidate",
    )
}

/// `GET /page/style.css`: the page's styles.
pub async fn style() -> Response {
    asset(
        STYLE,
        "text/css; charset=utf-8",
        "public, max-age=300, must-revalidate",
    )
}
