//! The server's Prometheus metrics: its series in a [`ServiceMetrics`] registry (with
//! [`crate::telemetry`]'s naming scheme and `shapepose_build_info`), and the middleware that
//! counts, times and traces every request.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use prometheus::{
    Counter, CounterVec, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, Opts,
    Registry,
};
use tracing::Instrument;

use super::error::ApiError;
use crate::telemetry::{encode_text, register_build_info};

/// The header that carries a request's id (taken from the client when it sends one).
pub const REQUEST_ID: &str = "x-request-id";

/// The server's series.
pub struct ServiceMetrics {
    registry: Registry,
    /// `shapepose_http_requests_total{route, method, status}`.
    pub requests: IntCounterVec,
    /// `shapepose_http_request_duration_seconds{route, method}`.
    pub latency: HistogramVec,
    /// `shapepose_plan_candidates_total{category, model}`: candidates scored by plans.
    pub plan_candidates: IntCounterVec,
    /// `shapepose_plan_seconds_total{category, model}`: model time spent planning.
    pub plan_seconds: CounterVec,
    /// `shapepose_rendered_views_total`: views the server's renderer drew.
    pub rendered_views: IntCounter,
    /// `shapepose_render_seconds_total`: time spent rendering.
    pub render_seconds: Counter,
    /// `shapepose_models_loaded`.
    pub models_loaded: IntGauge,
    /// `shapepose_model_loads_total{result}`: checkpoint loads, `ok` or `error`.
    pub model_loads: IntCounterVec,
    /// `shapepose_batch_size{model}`: requests answered per model call.
    pub batch_size: HistogramVec,
    /// `shapepose_http_requests_in_flight`.
    pub in_flight: IntGauge,
    /// `shapepose_http_connections_open`.
    pub open_connections: IntGauge,
    /// `shapepose_http_connections_refused_total`: connections closed at once, over the cap.
    pub refused_connections: IntCounter,
    /// `shapepose_http_requests_shed_total{reason}`: requests refused with 503 before any work,
    /// because the server was at its bound (`in_flight`, `decode_queue`).
    pub shed_requests: IntCounterVec,
}

impl ServiceMetrics {
    /// A registry with every series of the server.
    pub fn new() -> Self {
        Self::build().expect("the metric definitions are valid")
    }

    fn build() -> prometheus::Result<Self> {
        let registry = Registry::new();
        macro_rules! register {
            ($metric:expr) => {{
                let metric = $metric;
                registry.register(Box::new(metric.clone()))?;
                metric
            }};
        }
        register_build_info(&registry, "server")?;
        let latency_buckets = vec![
            0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
        ];
        Ok(Self {
            requests: register!(IntCounterVec::new(
                Opts::new(
                    "shapepose_http_requests_total",
                    "HTTP requests answered, by route, method and status."
                ),
                &["route", "method", "status"]
            )?),
            latency: register!(HistogramVec::new(
                HistogramOpts::new(
                    "shapepose_http_request_duration_seconds",
                    "Time from a request's arrival to its answer, by route and method."
                )
                .buckets(latency_buckets),
                &["route", "method"]
            )?),
            plan_candidates: register!(IntCounterVec::new(
                Opts::new(
                    "shapepose_plan_candidates_total",
                    "Candidate actions scored by plans."
                ),
                &["category", "model"]
            )?),
            plan_seconds: register!(CounterVec::new(
                Opts::new(
                    "shapepose_plan_seconds_total",
                    "Model time spent planning (candidates per second = the ratio of the rates)."
                ),
                &["category", "model"]
            )?),
            rendered_views: register!(IntCounter::new(
                "shapepose_rendered_views_total",
                "Views drawn by the server's renderer."
            )?),
            render_seconds: register!(Counter::new(
                "shapepose_render_seconds_total",
                "Time spent rendering."
            )?),
            models_loaded: register!(IntGauge::new(
                "shapepose_models_loaded",
                "Models being served."
            )?),
            model_loads: register!(IntCounterVec::new(
                Opts::new(
                    "shapepose_model_loads_total",
                    "Checkpoint loads, by result (ok, error)."
                ),
                &["result"]
            )?),
            batch_size: register!(HistogramVec::new(
                HistogramOpts::new(
                    "shapepose_batch_size",
                    "Requests answered by one model call, by model."
                )
                .buckets(vec![1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0]),
                &["model"]
            )?),
            in_flight: register!(IntGauge::new(
                "shapepose_http_requests_in_flight",
                "Requests being answered."
            )?),
            open_connections: register!(IntGauge::new(
                "shapepose_http_connections_open",
                "HTTP connections open."
            )?),
            refused_connections: register!(IntCounter::new(
                "shapepose_http_connections_refused_total",
                "Connections closed as soon as accepted, because the cap of open connections was reached."
            )?),
            shed_requests: register!(IntCounterVec::new(
                Opts::new(
                    "shapepose_http_requests_shed_total",
                    "Requests refused with 503 before any work, by the bound that was full (in_flight, decode_queue)."
                ),
                &["reason"]
            )?),
            registry,
        }
        .with_known_labels())
    }

    /// Series whose labels are known in advance start at zero, so that a dashboard sees them
    /// (and `rate` and `increase` work) before the first event.
    fn with_known_labels(self) -> Self {
        for result in ["ok", "error"] {
            self.model_loads.with_label_values(&[result]);
        }
        for reason in [SHED_IN_FLIGHT, SHED_DECODE_QUEUE] {
            self.shed_requests.with_label_values(&[reason]);
        }
        self
    }

    /// Records that one model call answered `size` requests of model `name`.
    pub fn observe_batch(&self, name: &str, size: usize) {
        self.batch_size
            .with_label_values(&[name])
            .observe(size as f64);
    }

    /// The Prometheus text exposition of every series.
    pub fn render(&self) -> String {
        encode_text(&self.registry)
    }
}

impl Default for ServiceMetrics {
    fn default() -> Self {
        Self::new()
    }
}

static NEXT_REQUEST_ID: AtomicU64 = AtomicU64::new(1);

/// Middleware of every matched route: gives the request an id (the client's `x-request-id`, else
/// a fresh one) and a tracing span with it and the route, bounds it by `timeout` (503 with the
/// error body past it), counts it and times it.
pub async fn observe(
    State((metrics, timeout)): State<(Arc<ServiceMetrics>, std::time::Duration)>,
    request: Request,
    next: Next,
) -> Response {
    let started = Instant::now();
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or("unmatched", |p| p.as_str())
        .to_string();
    // A fixed set of method labels: a client's made-up method must not create series.
    let method = match request.method().as_str() {
        m @ ("GET" | "POST" | "PUT" | "DELETE" | "HEAD" | "OPTIONS" | "PATCH") => m,
        _ => "other",
    }
    .to_string();
    let id = request
        .headers()
        .get(REQUEST_ID)
        .and_then(|v| v.to_str().ok())
        .filter(|v| !v.is_empty() && v.len() <= 128)
        .map_or_else(
            || format!("{:016x}", NEXT_REQUEST_ID.fetch_add(1, Ordering::Relaxed)),
            str::to_string,
        );
    let span = tracing::info_span!("request", request_id = %id, route = %route, method = %method);
    let in_flight = InFlight::enter(&metrics.in_flight);
    let answered = tokio::time::timeout(timeout, next.run(request).instrument(span.clone())).await;
    drop(in_flight);
    let mut response = answered.unwrap_or_else(|_| {
        ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "timeout",
            format!(
                "the request took longer than the server's limit of {} ms",
                timeout.as_millis()
            ),
        )
        .into_response()
    });
    let seconds = started.elapsed().as_secs_f64();
    let status = response.status();
    metrics
        .requests
        .with_label_values(&[route.as_str(), method.as_str(), status.as_str()])
        .inc();
    metrics
        .latency
        .with_label_values(&[route.as_str(), method.as_str()])
        .observe(seconds);
    span.in_scope(|| {
        if status.is_server_error() {
            tracing::warn!(status = status.as_u16(), seconds, "answered");
        } else {
            tracing::debug!(status = status.as_u16(), seconds, "answered");
        }
    });
    if let Ok(value) = HeaderValue::from_str(&id) {
        response.headers_mut().insert(REQUEST_ID, value);
    }
    response
}

/// The `reason` of a request shed because the bound on requests in flight was reached.
pub const SHED_IN_FLIGHT: &str = "in_flight";

/// The `reason` of a request shed because the image decoders' queue was full.
pub const SHED_DECODE_QUEUE: &str = "decode_queue";

/// Counts something in progress (a request, a connection) on a gauge until dropped, also when
/// its future is dropped half-way (a client that disconnected, a connection dropped at the drain
/// deadline).
pub struct InFlight(IntGauge);

impl InFlight {
    /// Adds one to `gauge` until the guard is dropped.
    pub fn enter(gauge: &IntGauge) -> Self {
        gauge.inc();
        Self(gauge.clone())
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        self.0.dec();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::telemetry::sample;

    #[test]
    fn the_server_exposition_carries_the_build_info() {
        let server = ServiceMetrics::new().render();
        assert_eq!(
            sample(
                &server,
                &format!(
                    "shapepose_build_info{{component=\"server\",version=\"{}\"}}",
                    env!("CARGO_PKG_VERSION")
                )
            ),
            Some(1.0)
        );
    }
}
