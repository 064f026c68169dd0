//! The service stage (docs/design.md, "The stages"): an axum HTTP API over the agent and the renderer.
//!
//! `shapepose serve` loads every checkpoint under a runs folder ([`registry`]), one thread per
//! model ([`worker`], which batches concurrent `encode` requests), and answers the contract of
//! `proto/shapepose/v1/api.proto` in its JSON mapping or binary encoding ([`body`]):
//!
//! | route | answer |
//! | --- | --- |
//! | `GET /` | the page for people ([`page`]) |
//! | `GET /healthz`, `GET /readyz` | liveness; readiness (models loaded, renderer up) |
//! | `GET /v1/models` | every model's category, kind, step, parameters and latent layout |
//! | `POST /v1/models/{category}/{model}/encode` | the posterior of an image |
//! | `POST /v1/models/{category}/{model}/predict` | the belief and imagined view after an action |
//! | `POST /v1/models/{category}/{model}/plan` | the action of lowest expected free energy |
//! | `POST /v1/models/{category}/{model}/decode` | the view a latent (or a VAEsp's shape and pose) draws |
//! | `POST /v1/render` | a PNG of a procedural instance |
//! | `POST /v1/reach` | a closed-loop reach in the server's renderer |
//! | `GET /metrics` | Prometheus text ([`metrics`]) |
//! | `/v2/...` | the Open Inference Protocol (KServe v2) over the same models ([`inference_protocol`]) |
//!
//! Every request is bounded: its headers by a read timeout and the connections by a cap
//! ([`connections`]), `/v1` by a bearer token when one is set and by a bound on requests in
//! flight ([`admission`]: 401, 503 with `Retry-After`), the body by a size limit (413, at once
//! when declared) and a read timeout (408), the handler by a timeout (503), images by a side
//! limit and a short decode queue, each model's queue and the renderer's by a capacity (503 when
//! full); errors are [`error::ApiError`]s with a JSON body, and panics become 500s. Checkpoints
//! that appear or change under the runs folder are loaded while the server runs. A shutdown
//! drains within a deadline.

pub mod admission;
pub mod attack;
pub mod body;
pub mod connections;
pub mod error;
pub mod handlers;
pub mod inference_protocol;
pub mod load;
pub mod metrics;
pub mod page;
pub mod proto;
pub mod registry;
pub mod worker;

use std::collections::{HashMap, VecDeque};
use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result};
use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::response::IntoResponse;
use axum::routing::{get, post};
use tokio::sync::Semaphore;

use crate::mesh::procedural::Category;
use crate::model::ComputeDevice;
use crate::render::{GpuMesh, RenderSettings, Renderer};
use metrics::ServiceMetrics;
use registry::ModelRegistry;
use worker::WorkerSettings;

/// The default request body limit (8 MiB).
pub const DEFAULT_MAX_BODY_BYTES: usize = 8 * 1024 * 1024;

/// Procedural instances kept on the renderer's devices.
const MESH_CACHE: usize = 64;

/// Images decoded at once: a large image takes real memory while it is decoded (up to
/// [`crate::agent::observation::MAX_DECODE_BYTES`] and a copy), and two cores decode two at a
/// time anyway.
const DECODE_SLOTS: usize = 2;

/// Images that may wait for a decode slot; one more is refused with 503 at once, so that a flood
/// of large images queues neither memory nor latency. As many as `bench serve`'s 32 clients, so
/// that a normal load is never refused here.
const DECODE_QUEUE: usize = 32;

/// File descriptors kept for other than connections: checkpoints, the runs folder's walk, the
/// renderer's device, logs.
const OTHER_DESCRIPTORS: u64 = 256;

/// How often freed memory is handed back to the system (see [`trim_heap`]).
const TRIM_INTERVAL: Duration = Duration::from_secs(10);

/// How `shapepose serve` runs.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// The folder whose checkpoints are served (searched a few levels deep).
    pub runs: PathBuf,
    /// Where to listen (port 0 picks a free port).
    pub address: SocketAddr,
    /// Where the models run.
    pub device: ComputeDevice,
    /// Request bodies above this are refused with 413.
    pub max_body_bytes: usize,
    /// Requests not answered within this are answered 503.
    pub request_timeout: Duration,
    /// How often the runs folder is checked for new or changed checkpoints.
    pub reload_interval: Duration,
    /// Each model's queue and batching.
    pub workers: WorkerSettings,
    /// Renders (and mesh uploads) that may run or wait at once before 503.
    pub render_queue: usize,
    /// `/v1` requests answered at once; more are shed with 503 and `Retry-After`.
    pub max_in_flight: usize,
    /// How long a request body may take to arrive (408 past it).
    pub body_timeout: Duration,
    /// The bearer token `/v1` requires (none: open).
    pub auth_token: Option<admission::AuthToken>,
    /// Header-read timeout, connection cap and drain deadline.
    pub connections: connections::ConnectionLimits,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self {
            runs: PathBuf::from("models"),
            address: SocketAddr::from(([127, 0, 0, 1], 8080)),
            device: ComputeDevice::Cpu,
            max_body_bytes: DEFAULT_MAX_BODY_BYTES,
            request_timeout: Duration::from_secs(60),
            reload_interval: Duration::from_secs(2),
            workers: WorkerSettings::default(),
            render_queue: 64,
            max_in_flight: 64,
            body_timeout: body::DEFAULT_BODY_TIMEOUT,
            auth_token: None,
            connections: connections::ConnectionLimits::default(),
        }
    }
}

/// What every handler shares.
pub struct AppState {
    registry: Arc<ModelRegistry>,
    renderer: Option<Arc<Renderer>>,
    meshes: MeshCache,
    render_slots: Arc<Semaphore>,
    decode_queue: Arc<Semaphore>,
    decode_slots: Arc<Semaphore>,
    metrics: Arc<ServiceMetrics>,
}

/// Procedural instances already uploaded, oldest evicted first.
#[derive(Default)]
struct MeshCache {
    meshes: Mutex<CachedMeshes>,
}

/// The cache's meshes by (category, instance), and their keys in insertion order.
#[derive(Default)]
struct CachedMeshes {
    by_key: HashMap<(Category, u64), Arc<GpuMesh>>,
    order: VecDeque<(Category, u64)>,
}

impl MeshCache {
    fn get(&self, category: Category, instance: u64) -> Option<Arc<GpuMesh>> {
        let cache = self.meshes.lock().unwrap_or_else(|e| e.into_inner());
        cache.by_key.get(&(category, instance)).cloned()
    }

    fn insert(&self, category: Category, instance: u64, mesh: Arc<GpuMesh>) {
        let mut cache = self.meshes.lock().unwrap_or_else(|e| e.into_inner());
        if cache.by_key.insert((category, instance), mesh).is_none() {
            cache.order.push_back((category, instance));
        }
        while cache.order.len() > MESH_CACHE {
            if let Some(oldest) = cache.order.pop_front() {
                cache.by_key.remove(&oldest);
            }
        }
    }
}

/// The router of every endpoint over `state`.
pub fn router(state: Arc<AppState>, options: &ServeOptions) -> Router {
    let observed = axum::middleware::from_fn_with_state(
        (state.metrics.clone(), options.request_timeout),
        metrics::observe,
    );
    let admission = Arc::new(admission::Admission {
        token: options.auth_token.clone(),
        max_body_bytes: options.max_body_bytes,
        body_timeout: options.body_timeout,
        slots: Arc::new(Semaphore::new(options.max_in_flight.max(1))),
        metrics: state.metrics.clone(),
    });
    let api = Router::new()
        .route("/v1/models", get(handlers::list_models))
        .route(
            "/v1/models/{category}/{model}/encode",
            post(handlers::encode),
        )
        .route(
            "/v1/models/{category}/{model}/predict",
            post(handlers::predict),
        )
        .route("/v1/models/{category}/{model}/plan", post(handlers::plan))
        .route(
            "/v1/models/{category}/{model}/decode",
            post(handlers::decode),
        )
        .route("/v1/render", post(handlers::render))
        .route("/v1/reach", post(handlers::reach))
        .route("/v2/models/{name}", get(inference_protocol::model_metadata))
        .route(
            "/v2/models/{name}/ready",
            get(inference_protocol::model_ready),
        )
        .route("/v2/models/{name}/infer", post(inference_protocol::infer))
        .route_layer(axum::middleware::from_fn_with_state(
            admission,
            admission::admit,
        ));
    Router::new()
        .route("/", get(page::index))
        .route("/page/app.js", get(page::script))
        .route("/page/style.css", get(page::style))
        .route("/healthz", get(handlers::healthz))
        .route("/readyz", get(handlers::readyz))
        .route("/metrics", get(handlers::metrics))
        .route("/v2", get(inference_protocol::server_metadata))
        .route("/v2/health/live", get(inference_protocol::live))
        .route("/v2/health/ready", get(inference_protocol::ready))
        .merge(api)
        .method_not_allowed_fallback(handlers::wrong_method)
        // Inside the observing layer, so a panic is answered, counted and logged like any 500.
        .route_layer(tower_http::catch_panic::CatchPanicLayer::custom(
            |_: Box<dyn std::any::Any + Send>| {
                error::ApiError::internal("the handler panicked on this request").into_response()
            },
        ))
        .route_layer(observed)
        .fallback(handlers::no_route)
        .layer(DefaultBodyLimit::max(options.max_body_bytes))
        .with_state(state)
}

/// A server running on a background thread (for tests and `bench serve`; `shapepose serve` runs
/// [`serve`] on the main thread).
pub struct Server {
    address: SocketAddr,
    registry: Arc<ModelRegistry>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<Result<()>>>,
}

impl Server {
    /// Loads the models, binds and starts serving; returns once the server accepts requests.
    pub fn start(options: ServeOptions) -> Result<Self> {
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let (ready, bound) = std::sync::mpsc::channel();
        let thread = std::thread::Builder::new()
            .name("shapepose-server".into())
            .spawn(move || {
                serve(
                    options,
                    async {
                        stopped.await.ok();
                    },
                    move |address, registry| {
                        let _ = ready.send((address, registry));
                    },
                )
            })?;
        match bound.recv() {
            Ok((address, registry)) => Ok(Self {
                address,
                registry,
                stop: Some(stop),
                thread: Some(thread),
            }),
            Err(_) => Err(thread
                .join()
                .map_err(|_| anyhow::anyhow!("the server thread panicked"))?
                .err()
                .unwrap_or_else(|| anyhow::anyhow!("the server stopped before it was ready"))),
        }
    }

    /// The address it listens on.
    pub fn address(&self) -> SocketAddr {
        self.address
    }

    /// Its models (e.g. to [`refresh`](ModelRegistry::refresh) at once in a test).
    pub fn registry(&self) -> &Arc<ModelRegistry> {
        &self.registry
    }

    /// Stops accepting, finishes the requests in flight, and waits for the server to end.
    pub fn shutdown(mut self) -> Result<()> {
        self.stop_and_join()
    }

    fn stop_and_join(&mut self) -> Result<()> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        match self.thread.take() {
            Some(thread) => thread
                .join()
                .map_err(|_| anyhow::anyhow!("the server thread panicked"))?,
            None => Ok(()),
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.stop_and_join();
    }
}

/// Runs the server until `shutdown` resolves, then stops accepting and finishes the requests in
/// flight. Models are loaded and the renderer opened before it listens; `on_listening` is told
/// the bound address.
pub fn serve(
    options: ServeOptions,
    shutdown: impl Future<Output = ()> + Send + 'static,
    on_listening: impl FnOnce(SocketAddr, Arc<ModelRegistry>),
) -> Result<()> {
    let (device, gpu) = options.device.open(false)?;
    let metrics = Arc::new(ServiceMetrics::new());
    let registry = Arc::new(ModelRegistry::new(
        &options.runs,
        device,
        options.workers,
        metrics.clone(),
    ));
    if !options.runs.is_dir() {
        tracing::warn!(
            "{} is not a folder yet: no model is served until checkpoints appear there",
            options.runs.display()
        );
    }
    let summary = registry.refresh();
    tracing::info!(
        "loaded {} models from {} ({} failed)",
        summary.loaded.len(),
        options.runs.display(),
        summary.failed.len()
    );
    // The models were trained on renders without anti-aliasing.
    let settings = RenderSettings {
        msaa_samples: 1,
        ..RenderSettings::default()
    };
    let renderer = match gpu {
        Some(gpu) => Renderer::with_context(gpu, settings),
        None => Renderer::new(settings),
    };
    let renderer = match renderer {
        Ok(renderer) => Some(Arc::new(renderer)),
        Err(e) => {
            tracing::error!("no renderer: /v1/render and /v1/reach answer 503 ({e})");
            None
        }
    };
    let state = Arc::new(AppState {
        registry: registry.clone(),
        renderer,
        meshes: MeshCache::default(),
        render_slots: Arc::new(Semaphore::new(options.render_queue.max(1))),
        decode_queue: Arc::new(Semaphore::new(DECODE_SLOTS + DECODE_QUEUE)),
        decode_slots: Arc::new(Semaphore::new(DECODE_SLOTS)),
        metrics: metrics.clone(),
    });
    let mut limits = options.connections;
    match connections::raise_open_file_limit() {
        Some(files) => {
            // Connections beyond the descriptors left over would fail to accept anyway, and
            // the runs folder, models and renderer need some of their own.
            let fit =
                usize::try_from(files.saturating_sub(OTHER_DESCRIPTORS)).unwrap_or(usize::MAX);
            if limits.max_connections > fit {
                tracing::warn!(
                    "at most {fit} connections: the process may open {files} files (--max-connections {})",
                    limits.max_connections
                );
                limits.max_connections = fit.max(1);
            }
        }
        None => tracing::warn!("cannot read the limit on open files"),
    }
    let app = router(state, &options);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("shapepose-http")
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(options.address)
            .await
            .with_context(|| format!("cannot listen on {}", options.address))?;
        let address = listener.local_addr()?;
        tracing::info!("serving {} models on http://{address}", registry.len());
        on_listening(address, registry.clone());
        let reloader = {
            let registry = registry.clone();
            tokio::spawn(every(
                options.reload_interval,
                "a checkpoint reload (the served models are unchanged)",
                move || {
                    registry.refresh();
                },
            ))
        };
        let trimmer = tokio::spawn(every(TRIM_INTERVAL, "a heap trim", trim_heap));
        let drained =
            connections::serve_connections(listener, app, limits, metrics, shutdown)
                .await;
        reloader.abort();
        trimmer.abort();
        if drained.dropped == 0 {
            tracing::info!(
                "the server stopped after {:.1} s of draining; every request in flight was answered",
                drained.seconds
            );
        } else {
            tracing::warn!(
                "the server stopped after {:.1} s of draining; {} of {} connections were dropped at the deadline",
                drained.seconds,
                drained.dropped,
                drained.open
            );
        }
        Ok(())
    })
}

/// Runs `work` on the blocking pool every `interval`, the first time one interval from now (a
/// checkpoint reload, a heap trim); a panic is logged as `what` and the next tick runs it again.
async fn every(interval: Duration, what: &'static str, work: impl Fn() + Clone + Send + 'static) {
    let mut ticks = tokio::time::interval(interval);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    ticks.tick().await;
    loop {
        ticks.tick().await;
        if tokio::task::spawn_blocking(work.clone()).await.is_err() {
            tracing::error!("{what} panicked");
        }
    }
}

/// Hands memory freed by the allocator back to the system (glibc's `malloc_trim`: the unused
/// top of every heap and the free pages inside them). A burst of large requests (images, plans)
/// leaves glibc's heap at its peak, which it keeps for reuse otherwise; an idle server should be
/// its usual size again.
fn trim_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: `malloc_trim` takes no pointers and is safe to call from any thread.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Resolves on SIGTERM or SIGINT (Ctrl-C): `shapepose serve`'s cue to drain and stop.
pub async fn termination_signal() {
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(e) => {
                tracing::error!("cannot listen for SIGTERM: {e}");
                std::future::pending::<()>().await;
            }
        }
    };
    tokio::select! {
        _ = terminate => tracing::info!("SIGTERM: draining requests in flight, then stopping"),
        _ = tokio::signal::ctrl_c() => tracing::info!("SIGINT: draining requests in flight, then stopping"),
    }
}
