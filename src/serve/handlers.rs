//! The endpoints: each turns a contract message into an agent or renderer call, and its answer
//! back into a message. Every input is checked here, before any model runs, so that a malformed
//! request is a 4xx that names what was wrong.

use std::io::Cursor;
use std::sync::Arc;
use std::time::Instant;

use axum::extract::rejection::PathRejection;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};

use super::AppState;
use super::body::{ApiReply, ApiRequest, Encoding};
use super::error::ApiError;
use super::proto;
use super::registry::ServedModel;
use super::worker::{Job, ReachScene};
use crate::agent::{Belief, PlanOptions, observation::observation_from_bytes};
use crate::camera::{Action, DEFAULT_RADIUS, POSE_LEN, Pose, Viewpoint};
use crate::mesh::procedural::Category;
use crate::model::ModelKind;
use crate::render::{GpuMesh, ImageBatch, Renderer};

/// The most candidates one plan of a latent-space model (the VAE, the VAEsp) may score: about
/// 0.2 s on two cores.
pub const MAX_LATENT_CANDIDATES: u32 = 100_000;

/// The same for the GQN, which decodes an image per candidate (about 1,200 a second on two
/// cores): about 8 s, well inside the default request timeout.
pub const MAX_GQN_CANDIDATES: u32 = 10_000;

/// The most steps a reach request may ask for.
pub const MAX_REACH_STEPS: u32 = 20;

/// The most candidates a reach of a latent-space model may score over all its steps (20 steps of
/// 100,000: about 3 s on two cores).
pub const MAX_LATENT_REACH_EVALUATIONS: u64 = 2_000_000;

/// The same for the GQN (about 17 s on two cores).
pub const MAX_GQN_REACH_EVALUATIONS: u64 = 20_000;

/// The most candidates one plan of a `kind` model may score, sized so that the plan ends
/// inside the request timeout on two cores.
pub fn max_plan_candidates(kind: ModelKind) -> u32 {
    match kind {
        ModelKind::Gqn => MAX_GQN_CANDIDATES,
        ModelKind::Vae | ModelKind::Vaesp => MAX_LATENT_CANDIDATES,
    }
}

/// The most candidates a reach of a `kind` model may score over all its steps.
pub fn max_reach_evaluations(kind: ModelKind) -> u64 {
    match kind {
        ModelKind::Gqn => MAX_GQN_REACH_EVALUATIONS,
        ModelKind::Vae | ModelKind::Vaesp => MAX_LATENT_REACH_EVALUATIONS,
    }
}

/// The most best candidates a plan returns.
pub const MAX_BEST: u32 = 100;

/// Elevation of the pose assumed when a request gives none (azimuth 0, default radius).
const DEFAULT_ELEVATION: f32 = 30.0;

type ApiResult<T> = Result<ApiReply<T>, ApiError>;

/// `GET /healthz`: the process is alive.
pub async fn healthz(State(state): State<Arc<AppState>>) -> ApiReply<proto::HealthResponse> {
    ApiReply {
        message: proto::HealthResponse {
            status: "ok".into(),
            models: state.registry.len() as u32,
            renderer: state.renderer.is_some(),
            message: String::new(),
        },
        encoding: Encoding::Json,
    }
}

/// `GET /readyz`: 200 once models are loaded and the renderer is up, else 503.
pub async fn readyz(State(state): State<Arc<AppState>>) -> Response {
    let models = state.registry.len() as u32;
    let renderer = state.renderer.is_some();
    let problems = state.readiness_problems();
    let ready = problems.is_empty();
    let reply = ApiReply {
        message: proto::HealthResponse {
            status: if ready { "ok" } else { "not_ready" }.into(),
            models,
            renderer,
            message: problems.join("; "),
        },
        encoding: Encoding::Json,
    };
    let status = if ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (status, reply).into_response()
}

/// `GET /v1/models`.
pub async fn list_models(
    State(state): State<Arc<AppState>>,
    headers: HeaderMap,
) -> ApiReply<proto::ListModelsResponse> {
    ApiReply {
        message: proto::ListModelsResponse {
            models: state
                .registry
                .list()
                .iter()
                .map(|m| m.info.clone())
                .collect(),
        },
        encoding: Encoding::of_accept(&headers),
    }
}

/// `GET /metrics`: the Prometheus text exposition.
pub async fn metrics(State(state): State<Arc<AppState>>) -> Response {
    (
        [(header::CONTENT_TYPE, crate::telemetry::TEXT_FORMAT)],
        state.metrics.render(),
    )
        .into_response()
}

/// `POST /v1/models/{category}/{model}/encode`.
pub async fn encode(
    State(state): State<Arc<AppState>>,
    path: Result<Path<(String, String)>, PathRejection>,
    request: ApiRequest<proto::EncodeRequest>,
) -> ApiResult<proto::EncodeResponse> {
    let served = state.model_at(path)?;
    let image = state.decode_image(request.message.image, "image").await?;
    let belief = served
        .worker
        .ask(|reply| Job::Encode { image, reply })
        .await?;
    let (shape, pose) = split_belief(&served, &belief);
    Ok(ApiReply {
        message: proto::EncodeResponse {
            posterior: Some(belief_message(&belief)),
            shape,
            pose,
        },
        encoding: request.encoding,
    })
}

/// `POST /v1/models/{category}/{model}/predict`.
pub async fn predict(
    State(state): State<Arc<AppState>>,
    path: Result<Path<(String, String)>, PathRejection>,
    request: ApiRequest<proto::PredictRequest>,
) -> ApiResult<proto::PredictResponse> {
    let served = state.model_at(path)?;
    let message = request.message;
    let action = Action::from_array(seven("invalid_action", "action", &message.action)?)
        .map_err(|e| ApiError::bad_request("invalid_action", format!("action: {e}")))?;
    let current = current_pose(&message.current_pose)?;
    let image = state.decode_image(message.image, "image").await?;
    let prediction = state.predict_on(&served, (image, current), action).await?;
    let (shape, pose) = split_belief(&served, &prediction.belief);
    Ok(ApiReply {
        message: proto::PredictResponse {
            belief: Some(belief_message(&prediction.belief)),
            image: png(&prediction.image)?,
            next_pose: current.apply(&action).to_array().to_vec(),
            shape,
            pose,
        },
        encoding: request.encoding,
    })
}

/// `POST /v1/models/{category}/{model}/decode`: the view a latent (or a VAEsp's shape and pose
/// parts) draws.
pub async fn decode(
    State(state): State<Arc<AppState>>,
    path: Result<Path<(String, String)>, PathRejection>,
    request: ApiRequest<proto::DecodeRequest>,
) -> ApiResult<proto::DecodeResponse> {
    let served = state.model_at(path)?;
    let message = request.message;
    let latent = latent_of(&served, &message)?;
    let pose = current_pose(&message.camera_pose)?;
    let image = served
        .worker
        .ask(|reply| Job::Decode {
            latent,
            pose,
            reply,
        })
        .await?;
    Ok(ApiReply {
        message: proto::DecodeResponse {
            image: png(&image)?,
        },
        encoding: request.encoding,
    })
}

/// The largest magnitude a latent value may have: posteriors live within a few units of zero,
/// so anything this large is a mistake.
const MAX_LATENT_VALUE: f32 = 1000.0;

/// The latent a decode request names: its whole `latent`, or a VAEsp's `shape` and `pose` parts
/// put together, each of the model's length and finite.
fn latent_of(served: &ServedModel, message: &proto::DecodeRequest) -> Result<Vec<f32>, ApiError> {
    let layout = served.layout;
    let expect = |what: &str, values: &[f32], len: usize| {
        if values.len() == len {
            Ok(())
        } else {
            Err(ApiError::bad_request(
                "invalid_latent",
                format!(
                    "{what} has {} numbers; this {} expects {len}",
                    values.len(),
                    served.kind
                ),
            ))
        }
    };
    let parts_given = !message.shape.is_empty() || !message.pose.is_empty();
    let latent = match (message.latent.is_empty(), parts_given) {
        (false, false) => {
            expect("latent", &message.latent, layout.dim())?;
            message.latent.clone()
        }
        (true, true) => {
            let Some(shape_columns) = layout.shape_columns() else {
                return Err(ApiError::bad_request(
                    "invalid_latent",
                    format!(
                        "a {} has no shape and pose parts; give the whole latent ({} numbers)",
                        served.kind,
                        layout.dim()
                    ),
                ));
            };
            let pose_columns = layout.pose_columns();
            expect("shape", &message.shape, shape_columns.len())?;
            expect("pose", &message.pose, pose_columns.len())?;
            let mut latent = vec![0.0; layout.dim()];
            latent[shape_columns].copy_from_slice(&message.shape);
            latent[pose_columns].copy_from_slice(&message.pose);
            latent
        }
        _ => {
            return Err(ApiError::bad_request(
                "invalid_latent",
                "give either latent, or shape and pose (a VAEsp's parts), not both and not neither",
            ));
        }
    };
    bounded("invalid_latent", "the latent", &latent, MAX_LATENT_VALUE)?;
    Ok(latent)
}

/// A VAEsp's belief split into its shape and pose parts (both absent for other models).
fn split_belief(
    served: &ServedModel,
    belief: &Belief,
) -> (Option<proto::Belief>, Option<proto::Belief>) {
    let part = |range: std::ops::Range<usize>| Some(belief_message(&belief.part(range)));
    match served.layout.shape_columns() {
        Some(shape) => (part(shape), part(served.layout.pose_columns())),
        None => (None, None),
    }
}

/// `POST /v1/models/{category}/{model}/plan`.
pub async fn plan(
    State(state): State<Arc<AppState>>,
    path: Result<Path<(String, String)>, PathRejection>,
    request: ApiRequest<proto::PlanRequest>,
) -> ApiResult<proto::PlanResponse> {
    let served = state.model_at(path)?;
    let message = request.message;
    let candidates = candidate_count(message.candidates, served.kind)?;
    let best = message.best.unwrap_or(5);
    if !(1..=MAX_BEST).contains(&best) {
        return Err(ApiError::bad_request(
            "invalid_best",
            format!("best must be between 1 and {MAX_BEST}, got {best}"),
        ));
    }
    let current = current_pose(&message.current_pose)?;
    let image = state.decode_image(message.image, "image").await?;
    let preferred = state
        .decode_image(message.preferred_image, "preferredImage")
        .await?;
    let budget = PlanBudget {
        candidates,
        seed: message.seed.unwrap_or(0),
        keep_best: best as usize,
    };
    let plan = state
        .plan_on(&served, (image, current), preferred, budget)
        .await?;
    Ok(ApiReply {
        message: proto::PlanResponse {
            chosen: Some(candidate_message(&plan.chosen)),
            best: plan.best.iter().map(candidate_message).collect(),
            imagined_image: png(&plan.imagined)?,
            candidates,
            seconds: plan.seconds,
        },
        encoding: request.encoding,
    })
}

/// `POST /v1/render`: a PNG of a procedural instance.
pub async fn render(
    State(state): State<Arc<AppState>>,
    request: ApiRequest<proto::RenderRequest>,
) -> Result<Response, ApiError> {
    let message = request.message;
    let category = parse_category(&message.category)?;
    let pose = if !message.pose.is_empty() {
        if message.azimuth.is_some() || message.elevation.is_some() {
            return Err(ApiError::bad_request(
                "invalid_view",
                "give either a pose or azimuth and elevation, not both",
            ));
        }
        Pose::from_array(seven("invalid_pose", "pose", &message.pose)?)
            .map_err(|e| ApiError::bad_request("invalid_pose", format!("pose: {e}")))?
    } else {
        match (message.azimuth, message.elevation) {
            (Some(azimuth), Some(elevation)) => viewpoint(
                "the view",
                azimuth,
                elevation,
                message.radius.unwrap_or(DEFAULT_RADIUS),
            )?
            .pose(),
            _ => {
                return Err(ApiError::bad_request(
                    "invalid_view",
                    "give azimuth and elevation (degrees, radius optional) or a 7-number pose",
                ));
            }
        }
    };
    let mesh = state.mesh(category, message.instance).await?;
    let views = state.render_views(mesh, vec![pose]).await?;
    Ok(([(header::CONTENT_TYPE, "image/png")], png(&views)?).into_response())
}

/// `POST /v1/reach`: a closed-loop reach in the server's renderer.
pub async fn reach(
    State(state): State<Arc<AppState>>,
    request: ApiRequest<proto::ReachRequest>,
) -> ApiResult<proto::ReachResponse> {
    let message = request.message;
    let served = state.model(&message.category, &message.model)?;
    let start = viewpoint_message("start", message.start)?;
    let goal = viewpoint_message("preferred", message.preferred)?;
    if !(1..=MAX_REACH_STEPS).contains(&message.steps) {
        return Err(ApiError::bad_request(
            "invalid_steps",
            format!(
                "steps must be between 1 and {MAX_REACH_STEPS}, got {}",
                message.steps
            ),
        ));
    }
    let candidates = candidate_count(message.candidates, served.kind)?;
    let budget = max_reach_evaluations(served.kind);
    let evaluations = u64::from(candidates) * u64::from(message.steps);
    if evaluations > budget {
        return Err(ApiError::bad_request(
            "invalid_candidates",
            format!(
                "steps × candidates is {evaluations}; a {} reach may score at most {budget} candidates in all",
                served.kind
            ),
        ));
    }
    let renderer = state.renderer()?;
    let mesh = state.mesh(served.category, message.instance).await?;
    let views = state
        .render_views(mesh.clone(), vec![goal.pose(), start.pose()])
        .await?;
    let split = |i: usize| ImageBatch::from_planar(views.view(i).to_vec());
    let (preferred, start_view) = (
        split(0).map_err(|e| ApiError::internal(e.to_string()))?,
        split(1).map_err(|e| ApiError::internal(e.to_string()))?,
    );
    let trajectory = served
        .worker
        .ask(|reply| Job::Reach {
            scene: ReachScene { renderer, mesh },
            start,
            preferred: preferred.clone(),
            steps: message.steps as usize,
            options: PlanOptions {
                candidates: candidates as usize,
                seed: message.seed.unwrap_or(0),
                ranges: Some(served.ranges),
                keep_best: 1,
                ..PlanOptions::default()
            },
            reply,
        })
        .await?;
    // The agent rendered its start view and one view per step.
    state
        .metrics
        .rendered_views
        .inc_by(trajectory.len() as u64 + 1);
    let mse = |view: &ImageBatch| crate::eval::metrics::mse(view.view(0), preferred.view(0)) as f32;
    let steps = trajectory
        .iter()
        .map(|step| {
            Ok(proto::ReachStep {
                action: step.action.to_array().to_vec(),
                viewpoint: Some(viewpoint_to_message(&step.viewpoint)),
                efe: step.efe,
                image: png(&step.observation)?,
                mse: mse(&step.observation),
                imagined_image: png(&step.imagined)?,
                seconds: step.seconds,
            })
        })
        .collect::<Result<Vec<_>, ApiError>>()?;
    Ok(ApiReply {
        message: proto::ReachResponse {
            steps,
            preferred_image: png(&preferred)?,
            start_mse: mse(&start_view),
        },
        encoding: request.encoding,
    })
}

/// The answer for a route that does not exist.
pub async fn no_route() -> ApiError {
    ApiError::not_found(
        "no such route; see GET /v1/models, POST /v1/models/{category}/{model}/encode|predict|plan|decode, \
         POST /v1/render, POST /v1/reach, GET /healthz, /readyz, /metrics",
    )
}

/// The answer for a known route called with the wrong method.
pub async fn wrong_method() -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        "this route does not take that method (the /v1 model routes take POST with a body)",
    )
}

/// How much a plan searches and what it returns.
#[derive(Debug, Clone, Copy)]
pub struct PlanBudget {
    /// Candidates scored (already checked against the model's limit).
    pub candidates: u32,
    /// The seed of their draw.
    pub seed: u64,
    /// The best candidates returned.
    pub keep_best: usize,
}

impl AppState {
    /// Why the server is not ready to answer (`/readyz`, `/v2/health/ready`): no model loaded,
    /// no renderer; empty when ready.
    pub(super) fn readiness_problems(&self) -> Vec<String> {
        let mut problems = Vec::new();
        if self.registry.is_empty() {
            problems.push(format!(
                "no model is loaded from {}",
                self.registry.root().display()
            ));
        }
        if self.renderer.is_none() {
            problems.push("the renderer is not available".to_string());
        }
        problems
    }

    /// Runs one plan from `image` (taken at `current`) toward `preferred` on `served`'s worker,
    /// and counts it in the plan metrics (for `/v1` and `/v2` alike).
    pub async fn plan_on(
        &self,
        served: &ServedModel,
        (image, current): (ImageBatch, Pose),
        preferred: ImageBatch,
        budget: PlanBudget,
    ) -> Result<crate::agent::Plan, ApiError> {
        let options = PlanOptions {
            candidates: budget.candidates as usize,
            seed: budget.seed,
            ranges: Some(served.ranges),
            keep_best: budget.keep_best,
            ..PlanOptions::default()
        };
        let plan = served
            .worker
            .ask(|reply| Job::Plan {
                image,
                preferred,
                current,
                options,
                reply,
            })
            .await?;
        let labels = [served.category.name(), served.kind.name()];
        self.metrics
            .plan_candidates
            .with_label_values(&labels)
            .inc_by(u64::from(budget.candidates));
        self.metrics
            .plan_seconds
            .with_label_values(&labels)
            .inc_by(plan.seconds);
        Ok(plan)
    }

    /// The belief and imagined view after `action` from `image` (taken at `current`), on
    /// `served`'s worker.
    pub async fn predict_on(
        &self,
        served: &ServedModel,
        (image, current): (ImageBatch, Pose),
        action: Action,
    ) -> Result<crate::agent::Prediction, ApiError> {
        served
            .worker
            .ask(|reply| Job::Predict {
                image,
                current,
                action,
                reply,
            })
            .await
    }

    /// The served model named by a route's `{category}/{model}` segments, or 404 (400 for
    /// segments that are not text).
    fn model_at(
        &self,
        path: Result<Path<(String, String)>, PathRejection>,
    ) -> Result<Arc<ServedModel>, ApiError> {
        let Path((category, model)) =
            path.map_err(|e| ApiError::bad_request("invalid_path", e.body_text()))?;
        self.model(&category, &model)
    }

    /// The served model named by the path segments, or 404.
    pub(super) fn model(&self, category: &str, model: &str) -> Result<Arc<ServedModel>, ApiError> {
        let category = parse_category(category)?;
        let kind: ModelKind = model
            .parse()
            .map_err(|e| ApiError::not_found(format!("{e}")))?;
        self.registry.get(category, kind).ok_or_else(|| {
            let served: Vec<String> = self
                .registry
                .list()
                .iter()
                .map(|m| format!("{}/{}", m.category.name(), m.kind))
                .collect();
            ApiError::not_found(format!(
                "no {} {kind} model is served (served: {})",
                category.name(),
                if served.is_empty() {
                    "none".to_string()
                } else {
                    served.join(", ")
                }
            ))
        })
    }

    /// Decodes an image field off the async threads (bounded: a large image is real work).
    async fn decode_image(&self, bytes: Vec<u8>, field: &str) -> Result<ImageBatch, ApiError> {
        if bytes.is_empty() {
            return Err(ApiError::bad_request(
                "invalid_image",
                format!("{field} is missing: expected PNG or JPEG bytes (base64 in JSON)"),
            ));
        }
        // A place in the short queue, or 503 at once; then a decode slot. Both permits move into
        // the decode, so a client that gives up does not free them while its image is still
        // being decoded.
        let Ok(queued) = self.decode_queue.clone().try_acquire_owned() else {
            self.metrics
                .shed_requests
                .with_label_values(&[super::metrics::SHED_DECODE_QUEUE])
                .inc();
            return Err(ApiError::overloaded(
                "the image decoders' queue is full; retry shortly",
            ));
        };
        let permit = self
            .decode_slots
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| ApiError::internal("the server is shutting down"))?;
        let field = field.to_string();
        tokio::task::spawn_blocking(move || {
            let _permits = (queued, permit);
            observation_from_bytes(&bytes)
                .map_err(|e| ApiError::bad_request("invalid_image", format!("{field}: {e:#}")))
        })
        .await
        .map_err(|_| ApiError::internal("the image decoder panicked"))?
    }

    fn renderer(&self) -> Result<Arc<Renderer>, ApiError> {
        self.renderer.clone().ok_or_else(|| {
            ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "renderer_unavailable",
                "the server has no renderer (no Vulkan or GL adapter was found at start-up)",
            )
        })
    }

    /// The procedural instance on the renderer's devices (generated and uploaded once, then
    /// cached).
    async fn mesh(&self, category: Category, instance: u64) -> Result<Arc<GpuMesh>, ApiError> {
        if let Some(mesh) = self.meshes.get(category, instance) {
            return Ok(mesh);
        }
        let renderer = self.renderer()?;
        let mesh = self
            .blocking_render_work(move || {
                let mesh = crate::mesh::procedural::instance(category, instance);
                renderer.upload(&mesh).map_err(|e| e.to_string())
            })
            .await?;
        let mesh = Arc::new(mesh);
        self.meshes.insert(category, instance, mesh.clone());
        Ok(mesh)
    }

    /// Renders `poses` of a mesh from [`mesh`](Self::mesh).
    async fn render_views(
        &self,
        mesh: Arc<GpuMesh>,
        poses: Vec<Pose>,
    ) -> Result<ImageBatch, ApiError> {
        let renderer = self.renderer()?;
        let count = poses.len() as u64;
        let started = Instant::now();
        let views = self
            .blocking_render_work(move || {
                renderer
                    .render_poses(&mesh, &poses)
                    .map_err(|e| e.to_string())
            })
            .await?;
        self.metrics.rendered_views.inc_by(count);
        self.metrics
            .render_seconds
            .inc_by(started.elapsed().as_secs_f64());
        Ok(views)
    }

    /// Runs renderer work on the blocking pool, refusing with 503 when every slot is taken.
    async fn blocking_render_work<T: Send + 'static>(
        &self,
        work: impl FnOnce() -> Result<T, String> + Send + 'static,
    ) -> Result<T, ApiError> {
        let permit = self
            .render_slots
            .clone()
            .try_acquire_owned()
            .map_err(|_| ApiError::overloaded("the renderer's queue is full; retry shortly"))?;
        tokio::task::spawn_blocking(move || {
            let _permit = permit;
            work()
        })
        .await
        .map_err(|_| ApiError::internal("the renderer panicked"))?
        .map_err(|e| ApiError::internal(format!("rendering failed: {e}")))
    }
}

fn parse_category(name: &str) -> Result<Category, ApiError> {
    name.parse().map_err(|_| {
        ApiError::not_found(format!(
            "unknown category `{name}`; expected one of mug, bottle, bowl, can"
        ))
    })
}

/// The largest magnitude a pose or action number may have: camera distances are about 1.6 and
/// quaternion components at most 1, so anything this large is a mistake (and would overflow the
/// quaternion's norm into a zero rotation).
const MAX_POSE_VALUE: f32 = 1000.0;

/// Exactly seven finite numbers of at most [`MAX_POSE_VALUE`], or 400 `code` naming `what`.
pub(super) fn seven(
    code: &'static str,
    what: &str,
    values: &[f32],
) -> Result<[f32; POSE_LEN], ApiError> {
    let array: [f32; POSE_LEN] = values.try_into().map_err(|_| {
        ApiError::bad_request(
            code,
            format!(
                "{what} has {} numbers; expected {POSE_LEN}: [x, y, z, qx, qy, qz, qw]",
                values.len()
            ),
        )
    })?;
    bounded(code, what, &array, MAX_POSE_VALUE)?;
    Ok(array)
}

/// `Ok` when every value is finite and of magnitude at most `limit`, else 400 `code` naming
/// `what`.
fn bounded(code: &'static str, what: &str, values: &[f32], limit: f32) -> Result<(), ApiError> {
    match values.iter().find(|v| !v.is_finite() || v.abs() > limit) {
        Some(bad) => Err(ApiError::bad_request(
            code,
            format!("{what} holds {bad}; expected finite numbers of magnitude at most {limit}"),
        )),
        None => Ok(()),
    }
}

/// The request's current pose, or the default view when it gives none.
pub(super) fn current_pose(values: &[f32]) -> Result<Pose, ApiError> {
    if values.is_empty() {
        return Ok(Viewpoint::new(0.0, DEFAULT_ELEVATION, DEFAULT_RADIUS)
            .expect("the default viewpoint is valid")
            .pose());
    }
    Pose::from_array(seven("invalid_pose", "currentPose", values)?)
        .map_err(|e| ApiError::bad_request("invalid_pose", format!("currentPose: {e}")))
}

/// The request's candidate count (the agent's default when it gives none), within the limit
/// of a `kind` model.
pub(super) fn candidate_count(requested: Option<u32>, kind: ModelKind) -> Result<u32, ApiError> {
    let candidates = requested.unwrap_or(crate::agent::DEFAULT_CANDIDATES as u32);
    let limit = max_plan_candidates(kind);
    if !(1..=limit).contains(&candidates) {
        return Err(ApiError::bad_request(
            "invalid_candidates",
            format!(
                "candidates must be between 1 and {limit} for a {kind} model, got {candidates}"
            ),
        ));
    }
    Ok(candidates)
}

fn viewpoint(what: &str, azimuth: f32, elevation: f32, radius: f32) -> Result<Viewpoint, ApiError> {
    Viewpoint::new(azimuth, elevation, radius)
        .map_err(|e| ApiError::bad_request("invalid_viewpoint", format!("{what}: {e}")))
}

fn viewpoint_message(what: &str, message: Option<proto::Viewpoint>) -> Result<Viewpoint, ApiError> {
    let message = message.ok_or_else(|| {
        ApiError::bad_request(
            "invalid_viewpoint",
            format!("{what} is missing: expected {{azimuth, elevation, radius}}"),
        )
    })?;
    let radius = if message.radius == 0.0 {
        DEFAULT_RADIUS
    } else {
        message.radius
    };
    viewpoint(what, message.azimuth, message.elevation, radius)
}

fn viewpoint_to_message(viewpoint: &Viewpoint) -> proto::Viewpoint {
    proto::Viewpoint {
        azimuth: viewpoint.azimuth,
        elevation: viewpoint.elevation,
        radius: viewpoint.radius,
    }
}

fn belief_message(belief: &Belief) -> proto::Belief {
    proto::Belief {
        mean: belief.mean.clone(),
        log_var: belief.log_var.clone(),
    }
}

fn candidate_message(candidate: &crate::agent::Candidate) -> proto::Candidate {
    proto::Candidate {
        index: candidate.index as u32,
        viewpoint: Some(viewpoint_to_message(&candidate.viewpoint)),
        action: candidate.action.to_array().to_vec(),
        pose: candidate.viewpoint.pose().to_array().to_vec(),
        efe: candidate.efe,
    }
}

/// The first view of `images` as PNG bytes.
fn png(images: &ImageBatch) -> Result<Vec<u8>, ApiError> {
    let mut bytes = Vec::new();
    images
        .to_image(0)
        .write_to(&mut Cursor::new(&mut bytes), image::ImageFormat::Png)
        .map_err(|e| ApiError::internal(format!("cannot encode a PNG: {e}")))?;
    Ok(bytes)
}
