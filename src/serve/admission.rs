//! Admission of `/v1` requests, before any of their work starts: the bearer token (401), a
//! declared body over the limit (413 at once, before a byte of it is read), and a bound on the
//! requests in flight (503 with `Retry-After` when it is reached: load shedding, so that a flood
//! of large bodies cannot take the server's memory). The health, readiness and metrics routes
//! are not behind it: probes and scrapers need neither a token nor a slot.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result, bail, ensure};
use axum::extract::{Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use subtle::ConstantTimeEq;
use tokio::sync::Semaphore;

use super::error::ApiError;
use super::metrics::{SHED_IN_FLIGHT, ServiceMetrics};

/// The shortest token accepted: a shorter secret is guessable.
pub const MIN_TOKEN_LEN: usize = 16;

/// The realm named in `WWW-Authenticate`.
const REALM: &str = "shapepose";

/// The secret a client must send as `Authorization: Bearer <token>` on every `/v1` route.
#[derive(Clone)]
pub struct AuthToken(Vec<u8>);

impl std::fmt::Debug for AuthToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("AuthToken(<redacted>)")
    }
}

impl AuthToken {
    /// A token from its text: at least [`MIN_TOKEN_LEN`] visible ASCII characters, without
    /// spaces (what a header can carry unchanged).
    pub fn new(text: &str) -> Result<Self> {
        let token = text.trim();
        ensure!(
            token.len() >= MIN_TOKEN_LEN,
            "the token has {} characters; expected at least {MIN_TOKEN_LEN}",
            token.len()
        );
        if let Some(bad) = token.chars().find(|c| !c.is_ascii_graphic()) {
            bail!("the token holds {bad:?}; expected visible ASCII characters only (no spaces)");
        }
        Ok(Self(token.as_bytes().to_vec()))
    }

    /// The token in a file (surrounding whitespace, such as a final newline, ignored): what a
    /// Kubernetes secret mounts.
    pub fn from_file(path: &Path) -> Result<Self> {
        let meta = std::fs::metadata(path)
            .with_context(|| format!("cannot read the token file {}", path.display()))?;
        ensure!(
            meta.len() <= 4096,
            "the token file {} is {} bytes; expected a token of at most 4096",
            path.display(),
            meta.len()
        );
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read the token file {}", path.display()))?;
        Self::new(&text).with_context(|| format!("{} holds no usable token", path.display()))
    }

    /// Whether `presented` is this token, compared in constant time.
    fn matches(&self, presented: &[u8]) -> bool {
        bool::from(self.0.ct_eq(presented))
    }
}

/// What [`admit`] checks.
pub struct Admission {
    /// The token `/v1` requires, if any.
    pub token: Option<AuthToken>,
    /// Bodies declared larger than this are refused at once.
    pub max_body_bytes: usize,
    /// How long a request's body may take to arrive (408 past it).
    pub body_timeout: Duration,
    /// One permit per request in flight.
    pub slots: Arc<Semaphore>,
    /// The server's series (shed requests are counted).
    pub metrics: Arc<ServiceMetrics>,
}

/// How long a body may take to arrive, for [`super::body::ApiRequest`]: set on each admitted
/// request.
#[derive(Debug, Clone, Copy)]
pub struct BodyTimeout(pub Duration);

/// The middleware of every `/v1` route (see the module's documentation).
pub async fn admit(
    State(admission): State<Arc<Admission>>,
    mut request: Request,
    next: Next,
) -> Response {
    if let Some(token) = &admission.token
        && let Err(refusal) = authorised(token, request.headers())
    {
        return refusal;
    }
    let declared = request
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if let Some(length) = declared
        && length > admission.max_body_bytes as u64
    {
        let mut response = ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "payload_too_large",
            format!(
                "the body is {length} bytes; the server's limit is {} (see --max-body-bytes)",
                admission.max_body_bytes
            ),
        )
        .into_response();
        // The body is never read, so the connection cannot carry another request.
        response
            .headers_mut()
            .insert(header::CONNECTION, HeaderValue::from_static("close"));
        return response;
    }
    let Ok(permit) = admission.slots.clone().try_acquire_owned() else {
        admission
            .metrics
            .shed_requests
            .with_label_values(&[SHED_IN_FLIGHT])
            .inc();
        return ApiError::overloaded(
            "the server is answering as many requests as it may at once; retry shortly",
        )
        .into_response();
    };
    request
        .extensions_mut()
        .insert(BodyTimeout(admission.body_timeout));
    let response = next.run(request).await;
    drop(permit);
    response
}

/// `Ok` when the headers carry `Authorization: Bearer <token>`, else the 401 answer.
fn authorised(token: &AuthToken, headers: &axum::http::HeaderMap) -> Result<(), Response> {
    let presented = headers
        .get(header::AUTHORIZATION)
        .map(|v| v.as_bytes())
        .and_then(|v| {
            let (scheme, rest) = v.split_at_checked(7)?;
            scheme
                .eq_ignore_ascii_case(b"bearer ")
                .then(|| rest.trim_ascii())
        });
    let (challenge, message) = match presented {
        Some(presented) if token.matches(presented) => return Ok(()),
        Some(_) => (
            format!("Bearer realm=\"{REALM}\", error=\"invalid_token\""),
            "the bearer token is not the server's",
        ),
        None => (
            format!("Bearer realm=\"{REALM}\""),
            "this route needs `Authorization: Bearer <token>` (the server was started with --auth-token-file)",
        ),
    };
    let mut response =
        ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", message).into_response();
    if let Ok(value) = HeaderValue::from_str(&challenge) {
        response
            .headers_mut()
            .insert(header::WWW_AUTHENTICATE, value);
    }
    Err(response)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_must_be_long_visible_ascii_and_match_exactly() {
        assert!(AuthToken::new("short").is_err());
        let err = AuthToken::new("sixteen chars ok but spaced").unwrap_err();
        assert!(err.to_string().contains("no spaces"), "{err}");
        let token = AuthToken::new("  0123456789abcdef\n").unwrap();
        assert!(token.matches(b"0123456789abcdef"));
        assert!(!token.matches(b"0123456789abcdeF"));
        assert!(!token.matches(b"0123456789abcde"));
        assert!(!token.matches(b"0123456789abcdef0"));
        assert_eq!(format!("{token:?}"), "AuthToken(<redacted>)");
    }

    #[test]
    fn the_bearer_scheme_is_case_insensitive_and_other_schemes_are_refused() {
        let token = AuthToken::new("0123456789abcdef").unwrap();
        let with = |value: &str| {
            let mut headers = axum::http::HeaderMap::new();
            headers.insert(header::AUTHORIZATION, HeaderValue::from_str(value).unwrap());
            authorised(&token, &headers)
        };
        assert!(with("Bearer 0123456789abcdef").is_ok());
        assert!(with("bearer 0123456789abcdef").is_ok());
        let wrong = with("Bearer 0123456789abcdeX").unwrap_err();
        assert_eq!(wrong.status(), StatusCode::UNAUTHORIZED);
        let challenge = wrong.headers()[header::WWW_AUTHENTICATE].to_str().unwrap();
        assert!(challenge.contains("invalid_token"), "{challenge}");
        let basic = with("Basic MDEyMzQ1Njc4OWFiY2RlZg==").unwrap_err();
        assert_eq!(
            basic.headers()[header::WWW_AUTHENTICATE],
            "Bearer realm=\"shapepose\""
        );
        assert!(authorised(&token, &axum::http::HeaderMap::new()).is_err());
    }
}
