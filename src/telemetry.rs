//! Prometheus exposition shared by the trainer and the server: one naming scheme (`shapepose_`
//! prefix, base units, `_total` counters, `_seconds`), the text format, the
//! `shapepose_build_info` series both carry, and the trainer's endpoint, served on the same
//! axum/tokio stack as the server.
//!
//! It lies below both: [`crate::serve::metrics`] holds the server's series, and
//! [`crate::train`]'s live values are rendered by its `LiveMetrics` and served by
//! [`MetricsExporter`].

use std::net::SocketAddr;
use std::sync::Arc;

use axum::Router;
use axum::http::StatusCode;
use axum::routing::get;
use prometheus::{Encoder, IntGaugeVec, Opts, Registry, TextEncoder};

/// The Prometheus text format's media type.
pub const TEXT_FORMAT: &str = "text/plain; version=0.0.4; charset=utf-8";

/// Registers `shapepose_build_info{version, component}` (value 1) in `registry`.
pub fn register_build_info(registry: &Registry, component: &str) -> prometheus::Result<()> {
    let info = IntGaugeVec::new(
        Opts::new("shapepose_build_info", "The binary's version (value 1)."),
        &["version", "component"],
    )?;
    info.with_label_values(&[env!("CARGO_PKG_VERSION"), component])
        .set(1);
    registry.register(Box::new(info))
}

/// Every series of `registry` in the text format.
pub fn encode_text(registry: &Registry) -> String {
    let mut buffer = Vec::new();
    TextEncoder::new()
        .encode(&registry.gather(), &mut buffer)
        .expect("the text encoder writes to memory");
    String::from_utf8(buffer).expect("the text format is UTF-8")
}

/// `shapepose_build_info` in the text format, for exporters whose other series are rendered by
/// hand (the trainer's).
pub fn build_info_text(component: &str) -> String {
    let registry = Registry::new();
    register_build_info(&registry, component).expect("the build info series is valid");
    encode_text(&registry)
}

/// The value of the sample `series` (a metric name with its labels exactly as exposed, e.g.
/// `shapepose_batch_size_count{model="can-vaesp"}`) in a text exposition; `None` when absent.
pub fn sample(exposition: &str, series: &str) -> Option<f64> {
    exposition.lines().find_map(|line| {
        let value = line.strip_prefix(series)?.strip_prefix(' ')?;
        value.trim().parse().ok()
    })
}

/// The trainer's metrics endpoint: `GET /metrics` (whatever `render` returns, plus the build
/// info) and `GET /healthz`, served by axum on a background thread of its own.
pub struct MetricsExporter {
    address: SocketAddr,
}

impl MetricsExporter {
    /// Binds `address` (port 0 picks a free port) at once, so a taken port is the caller's error,
    /// and serves from a background thread.
    pub fn start(
        address: SocketAddr,
        render: Arc<dyn Fn() -> String + Send + Sync>,
    ) -> std::io::Result<Self> {
        let listener = std::net::TcpListener::bind(address)?;
        listener.set_nonblocking(true)?;
        let address = listener.local_addr()?;
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        let build_info = build_info_text("trainer");
        let metrics = move || {
            let text = format!("{}{build_info}", render());
            async move { ([(axum::http::header::CONTENT_TYPE, TEXT_FORMAT)], text) }
        };
        let app = Router::new()
            .route("/metrics", get(metrics))
            .route("/healthz", get(|| async { "ok\n" }))
            .fallback(|| async {
                (
                    StatusCode::NOT_FOUND,
                    "no such route; the trainer serves /metrics and /healthz\n",
                )
            });
        std::thread::Builder::new()
            .name("shapepose-metrics".into())
            .spawn(move || {
                runtime.block_on(async move {
                    match tokio::net::TcpListener::from_std(listener) {
                        Ok(listener) => {
                            if let Err(e) = axum::serve(listener, app).await {
                                tracing::error!("the metrics endpoint stopped: {e}");
                            }
                        }
                        Err(e) => tracing::error!("the metrics endpoint cannot listen: {e}"),
                    }
                });
            })?;
        Ok(Self { address })
    }

    /// The bound address.
    pub fn address(&self) -> SocketAddr {
        self.address
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sample_is_found_by_its_whole_name_and_labels() {
        let text = "# TYPE a_total counter\na_total_extra 9\na_total{x=\"1\"} 2\na_total 3.5\n";
        assert_eq!(sample(text, "a_total"), Some(3.5));
        assert_eq!(sample(text, "a_total{x=\"1\"}"), Some(2.0));
        assert_eq!(sample(text, "a_total{x=\"2\"}"), None);
        let trainer = build_info_text("trainer");
        assert_eq!(
            sample(
                &trainer,
                &format!(
                    "shapepose_build_info{{component=\"trainer\",version=\"{}\"}}",
                    env!("CARGO_PKG_VERSION")
                )
            ),
            Some(1.0)
        );
    }
}
