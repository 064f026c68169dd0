//! Request and response bodies in either encoding of the contract: the proto3 JSON mapping
//! (`application/json`) or the binary encoding (`application/x-protobuf`).

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use serde::de::DeserializeOwned;

use super::admission::BodyTimeout;
use super::error::ApiError;

/// The media type of the binary encoding.
pub const PROTOBUF: &str = "application/x-protobuf";

/// How long a body may take to arrive when the route's admission set no other bound (408 past
/// it, so that a client trickling its body is told what happened rather than timed out as if the
/// server were slow).
pub const DEFAULT_BODY_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(20);

/// Which encoding a body uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// The proto3 JSON mapping.
    Json,
    /// The protobuf binary encoding.
    Protobuf,
}

impl Encoding {
    /// The encoding a request's `Content-Type` names; `None` for another type (absent counts as
    /// JSON, for `curl -d` users).
    pub fn of_content_type(headers: &HeaderMap) -> Option<Self> {
        let Some(value) = headers.get(header::CONTENT_TYPE) else {
            return Some(Encoding::Json);
        };
        let media = value.to_str().ok()?.split(';').next()?.trim();
        if media.eq_ignore_ascii_case("application/json") {
            Some(Encoding::Json)
        } else if media.eq_ignore_ascii_case(PROTOBUF)
            || media.eq_ignore_ascii_case("application/protobuf")
        {
            Some(Encoding::Protobuf)
        } else {
            None
        }
    }

    /// The encoding a GET's `Accept` header asks for (JSON unless it names protobuf).
    pub fn of_accept(headers: &HeaderMap) -> Self {
        let accepts_protobuf = headers
            .get(header::ACCEPT)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.contains(PROTOBUF));
        if accepts_protobuf {
            Encoding::Protobuf
        } else {
            Encoding::Json
        }
    }

    fn content_type(self) -> &'static str {
        match self {
            Encoding::Json => "application/json",
            Encoding::Protobuf => PROTOBUF,
        }
    }
}

/// A request body decoded into the contract's message `T`, with the encoding the answer uses.
#[derive(Debug)]
pub struct ApiRequest<T> {
    /// The decoded message.
    pub message: T,
    /// The request's encoding.
    pub encoding: Encoding,
}

impl<T, S> FromRequest<S> for ApiRequest<T>
where
    T: prost::Message + Default + DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request(request: Request, state: &S) -> Result<Self, Self::Rejection> {
        let encoding = Encoding::of_content_type(request.headers()).ok_or_else(|| {
            ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                format!(
                    "the body's Content-Type is {:?}; expected application/json or {PROTOBUF}",
                    request
                        .headers()
                        .get(header::CONTENT_TYPE)
                        .and_then(|v| v.to_str().ok())
                        .unwrap_or("?")
                ),
            )
        })?;
        let bytes = read_body(request, state).await?;
        let name = std::any::type_name::<T>()
            .rsplit("::")
            .next()
            .unwrap_or("message");
        let message = match encoding {
            Encoding::Json => serde_json::from_slice(&bytes).map_err(|e| {
                ApiError::bad_request(
                    "invalid_body",
                    format!("the body is not a valid {name} in JSON: {e}"),
                )
            })?,
            Encoding::Protobuf => T::decode(bytes).map_err(|e| {
                ApiError::bad_request(
                    "invalid_body",
                    format!("the body is not a valid binary {name}: {e}"),
                )
            })?,
        };
        Ok(Self { message, encoding })
    }
}

/// The whole body of `request`, within the route's [`BodyTimeout`] (408 past it) and the body
/// limit (413).
pub async fn read_body<S: Send + Sync>(request: Request, state: &S) -> Result<Bytes, ApiError> {
    let timeout = request
        .extensions()
        .get::<BodyTimeout>()
        .map_or(DEFAULT_BODY_TIMEOUT, |t| t.0);
    tokio::time::timeout(timeout, Bytes::from_request(request, state))
        .await
        .map_err(|_| {
            ApiError::new(
                StatusCode::REQUEST_TIMEOUT,
                "request_timeout",
                format!("the body did not arrive within {} s", timeout.as_secs_f64()),
            )
        })?
        .map_err(|rejection| {
            let status = rejection.status();
            if status == StatusCode::PAYLOAD_TOO_LARGE {
                ApiError::new(
                    status,
                    "payload_too_large",
                    "the body is larger than the server's limit (see --max-body-bytes)",
                )
            } else {
                ApiError::new(status, "unreadable_body", rejection.body_text())
            }
        })
}

/// A contract message as an answer, in the request's encoding.
#[derive(Debug)]
pub struct ApiReply<T> {
    /// The message.
    pub message: T,
    /// Its encoding.
    pub encoding: Encoding,
}

impl<T: prost::Message + Serialize> IntoResponse for ApiReply<T> {
    fn into_response(self) -> Response {
        let body = match self.encoding {
            Encoding::Json => match serde_json::to_vec(&self.message) {
                Ok(body) => body,
                Err(e) => {
                    return ApiError::internal(format!("cannot encode the answer: {e}"))
                        .into_response();
                }
            },
            Encoding::Protobuf => self.message.encode_to_vec(),
        };
        ([(header::CONTENT_TYPE, self.encoding.content_type())], body).into_response()
    }
}
