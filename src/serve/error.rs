//! The service's error answers: a status and `{"error": {"code", "message"}}`, the contract's
//! `ErrorResponse` in its JSON mapping, whatever went wrong.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};

use super::proto;

/// The code of a 503 that a client may retry: a queue or bound was full.
const OVERLOADED: &str = "overloaded";

/// Seconds an overloaded answer asks its client to wait before it retries.
pub const RETRY_AFTER_SECONDS: u32 = 1;

/// An error answer: its HTTP status, a stable code, and a message for people.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ApiError {
    /// The HTTP status.
    pub status: StatusCode,
    /// Machine-readable code, e.g. `invalid_image`.
    pub code: &'static str,
    /// What was wrong and what was expected.
    pub message: String,
}

impl ApiError {
    /// An error with `status`, `code` and `message`.
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        Self {
            status,
            code,
            message: message.into(),
        }
    }

    /// 400: the request is malformed (`code` says which part).
    pub fn bad_request(code: &'static str, message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, code, message)
    }

    /// 404: no such model, category or route.
    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, "not_found", message)
    }

    /// 503: a queue or bound is full; the client may retry later (the answer says when, with
    /// `Retry-After`).
    pub fn overloaded(message: impl Into<String>) -> Self {
        Self::new(StatusCode::SERVICE_UNAVAILABLE, OVERLOADED, message)
    }

    /// 500: the model or renderer failed on a valid request.
    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", message)
    }

    /// The contract's message for this error.
    pub fn to_proto(&self) -> proto::ErrorResponse {
        proto::ErrorResponse {
            error: Some(proto::ErrorDetail {
                code: self.code.to_string(),
                message: self.message.clone(),
            }),
        }
    }
}

impl std::fmt::Display for ApiError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} {}: {}",
            self.status.as_u16(),
            self.code,
            self.message
        )
    }
}

impl std::error::Error for ApiError {}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = serde_json::to_vec(&self.to_proto()).expect("an error message serialises");
        let mut response = (
            self.status,
            [(axum::http::header::CONTENT_TYPE, "application/json")],
            body,
        )
            .into_response();
        if self.code == OVERLOADED {
            response.headers_mut().insert(
                axum::http::header::RETRY_AFTER,
                axum::http::HeaderValue::from(RETRY_AFTER_SECONDS),
            );
        }
        response
    }
}
