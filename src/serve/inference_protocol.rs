//! The Open Inference Protocol (KServe v2) beside `/v1`, so that the field's clients, load
//! generators and gateways (Triton's and KServe's clients among them) can call the models:
//!
//! | route | answer |
//! | --- | --- |
//! | `GET /v2` | server metadata |
//! | `GET /v2/health/live`, `GET /v2/health/ready` | liveness; readiness (200, else 503) |
//! | `GET /v2/models/{name}`, `GET /v2/models/{name}/ready` | a model's metadata; readiness |
//! | `POST /v2/models/{name}/infer` | typed tensors in, typed tensors out |
//!
//! Each served (category, kind) is three v2 models, one per operation: `{category}-{kind}-encode`,
//! `-predict` and `-plan`. Images are `FP32` tensors `[N, 120, 120, 3]` (height, width, RGB in
//! `[0, 1]`, the layout of a decoded PNG), poses and actions `[1, 7]`. A request's tensors may be
//! JSON (`data`, flat or nested) or, with the binary tensor extension, bytes after the JSON
//! header (`Inference-Header-Content-Length`, each input's `binary_data_size`). Answers are JSON.
//! Errors are `{"error": "..."}` with the status `/v1` would give.

use std::sync::Arc;

use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use serde_json::{Value, json};

use super::AppState;
use super::body::read_body;
use super::error::ApiError;
use super::handlers::{self, PlanBudget};
use super::registry::ServedModel;
use super::worker::Job;
use crate::camera::{Action, POSE_LEN};
use crate::render::{IMAGE_SIZE, ImageBatch, VIEW_LEN};

/// The header that gives the JSON part's length when binary tensors follow it.
const HEADER_LENGTH: &str = "inference-header-content-length";

/// The version every model reports (a checkpoint's step is in `/v1/models`).
const VERSION: &str = "1";

/// The operations a served model offers as v2 models.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Operation {
    Encode,
    Predict,
    Plan,
}

impl Operation {
    const ALL: [Operation; 3] = [Operation::Encode, Operation::Predict, Operation::Plan];

    fn name(self) -> &'static str {
        match self {
            Operation::Encode => "encode",
            Operation::Predict => "predict",
            Operation::Plan => "plan",
        }
    }
}

/// An error answer in the protocol's shape: `{"error": "..."}`, with the status `/v1` gives.
pub struct ProtocolError(ApiError);

impl From<ApiError> for ProtocolError {
    fn from(error: ApiError) -> Self {
        Self(error)
    }
}

impl IntoResponse for ProtocolError {
    fn into_response(self) -> Response {
        (
            self.0.status,
            axum::Json(json!({ "error": self.0.message })),
        )
            .into_response()
    }
}

fn bad(message: impl Into<String>) -> ProtocolError {
    ProtocolError(ApiError::bad_request("invalid_tensor", message))
}

/// `GET /v2`.
pub async fn server_metadata() -> Response {
    axum::Json(json!({
        "name": "shapepose",
        "version": env!("CARGO_PKG_VERSION"),
        "extensions": ["binary_tensor_data"],
    }))
    .into_response()
}

/// `GET /v2/health/live`.
pub async fn live() -> Response {
    axum::Json(json!({ "live": true })).into_response()
}

/// `GET /v2/health/ready`: 200 once models are loaded and the renderer is up, else 503.
pub async fn ready(State(state): State<Arc<AppState>>) -> Response {
    let ready = state.readiness_problems().is_empty();
    let status = if ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (status, axum::Json(json!({ "ready": ready }))).into_response()
}

/// The served model and operation a v2 model name stands for.
fn resolve(state: &AppState, name: &str) -> Result<(Arc<ServedModel>, Operation), ProtocolError> {
    let unknown = || {
        let served: Vec<String> = state
            .registry
            .list()
            .iter()
            .flat_map(|m| {
                Operation::ALL
                    .map(|op| format!("{}-{}-{}", m.category.name(), m.kind.name(), op.name()))
            })
            .collect();
        ProtocolError(ApiError::not_found(format!(
            "no model `{name}`; expected {{category}}-{{model}}-{{encode|predict|plan}}, one of: {}",
            if served.is_empty() {
                "none".to_string()
            } else {
                served.join(", ")
            }
        )))
    };
    let mut parts = name.splitn(3, '-');
    let (Some(category), Some(kind), Some(operation)) = (parts.next(), parts.next(), parts.next())
    else {
        return Err(unknown());
    };
    let operation = Operation::ALL
        .into_iter()
        .find(|op| op.name() == operation)
        .ok_or_else(unknown)?;
    let served = state.model(category, kind).map_err(|_| unknown())?;
    Ok((served, operation))
}

/// One tensor's description.
fn tensor_meta(name: &str, shape: &[i64]) -> Value {
    json!({ "name": name, "datatype": "FP32", "shape": shape })
}

/// `GET /v2/models/{name}`: the model's inputs and outputs.
pub async fn model_metadata(
    State(state): State<Arc<AppState>>,
    Path(name): Path<String>,
) -> Result<Response, ProtocolError> {
    let (served, operation) = resolve(&state, &name)?;
    let dim = served.layout.dim() as i64;
    let side = i64::from(IMAGE_SIZE);
    let image = [-1, side, side, 3];
    let one_image = [1, side, side, 3];
    let pose = [1, POSE_LEN as i64];
    let (inputs, outputs) = match operation {
        Operation::Encode => (
            vec![tensor_meta("IMAGE", &image)],
            vec![
                tensor_meta("MEAN", &[-1, dim]),
                tensor_meta("LOG_VAR", &[-1, dim]),
            ],
        ),
        Operation::Predict => (
            vec![
                tensor_meta("IMAGE", &one_image),
                tensor_meta("ACTION", &pose),
                tensor_meta("CURRENT_POSE", &pose),
            ],
            vec![
                tensor_meta("MEAN", &[1, dim]),
                tensor_meta("LOG_VAR", &[1, dim]),
                tensor_meta("IMAGE", &one_image),
                tensor_meta("NEXT_POSE", &pose),
            ],
        ),
        Operation::Plan => (
            vec![
                tensor_meta("IMAGE", &one_image),
                tensor_meta("PREFERRED_IMAGE", &one_image),
                tensor_meta("CURRENT_POSE", &pose),
            ],
            vec![
                tensor_meta("ACTION", &pose),
                tensor_meta("VIEWPOINT", &[1, 3]),
                tensor_meta("EFE", &[1]),
                tensor_meta("IMAGINED_IMAGE", &one_image),
            ],
        ),
    };
    Ok(axum::Json(json!({
        "name": name,
        "versions": [VERSION],
        "platform": "shapepose",
        "inputs": inputs,
        "outputs": outputs,
        "parameters": {
            "category": served.category.name(),
            "model": served.kind.name(),
            "step": served.info.step,
            "optional_inputs": ["CURRENT_POSE"],
            "request_parameters": if operation == Operation::Plan {
                json!({"candidates": "integer", "seed": "integer"})
            } else {
                json!({})
            },
        },
    }))
    .into_response())
}

/// `GET /v2/models/{name}/ready`.
pub async fn model_ready(
    State(state): State<Arc<AppState>>,
    Path(name): Path<String>,
) -> Result<Response, ProtocolError> {
    resolve(&state, &name)?;
    Ok(axum::Json(json!({ "name": name, "ready": true })).into_response())
}

/// An input tensor of a request.
#[derive(Debug, Deserialize)]
struct InputTensor {
    name: String,
    shape: Vec<i64>,
    datatype: String,
    #[serde(default)]
    parameters: serde_json::Map<String, Value>,
    #[serde(default)]
    data: Option<Value>,
}

/// An inference request's JSON part.
#[derive(Debug, Deserialize)]
struct InferRequest {
    #[serde(default)]
    id: Option<String>,
    #[serde(default)]
    parameters: serde_json::Map<String, Value>,
    inputs: Vec<InputTensor>,
}

/// A decoded input: its shape and values.
struct Tensor {
    shape: Vec<usize>,
    values: Vec<f32>,
}

/// The request's JSON part and its tensors by name, binary parts read where given.
fn parse_request(
    headers: &HeaderMap,
    body: &[u8],
) -> Result<(InferRequest, Vec<(String, Tensor)>), ProtocolError> {
    let json_len = match headers.get(HEADER_LENGTH) {
        Some(value) => value
            .to_str()
            .ok()
            .and_then(|v| v.parse::<usize>().ok())
            .filter(|n| *n <= body.len())
            .ok_or_else(|| {
                bad(format!(
                    "{HEADER_LENGTH} must be the JSON part's length, at most the body's {} bytes",
                    body.len()
                ))
            })?,
        None => body.len(),
    };
    let request: InferRequest = serde_json::from_slice(&body[..json_len])
        .map_err(|e| bad(format!("the body is not an inference request in JSON: {e}")))?;
    let mut binary = &body[json_len..];
    let mut tensors = Vec::with_capacity(request.inputs.len());
    for input in &request.inputs {
        if input.datatype != "FP32" {
            return Err(bad(format!(
                "input {} is {}; expected FP32",
                input.name, input.datatype
            )));
        }
        let shape: Vec<usize> = input
            .shape
            .iter()
            .map(|&d| usize::try_from(d).ok().filter(|d| *d <= 1 << 24))
            .collect::<Option<_>>()
            .ok_or_else(|| {
                bad(format!(
                    "input {} has the shape {:?}",
                    input.name, input.shape
                ))
            })?;
        let count = shape
            .iter()
            .try_fold(1usize, |n, d| n.checked_mul(*d))
            .filter(|n| *n <= 1 << 24)
            .ok_or_else(|| bad(format!("input {} is too large", input.name)))?;
        let values = match (
            &input.data,
            input
                .parameters
                .get("binary_data_size")
                .and_then(Value::as_u64),
        ) {
            (None, Some(size)) => {
                let size = size as usize;
                if size != count * 4 || size > binary.len() {
                    return Err(bad(format!(
                        "input {}'s binary_data_size is {size}; its shape needs {} bytes and {} remain",
                        input.name,
                        count * 4,
                        binary.len()
                    )));
                }
                let (bytes, rest) = binary.split_at(size);
                binary = rest;
                bytes
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect()
            }
            (Some(data), None) => {
                let mut values = Vec::with_capacity(count);
                flatten(data, &mut values, &input.name)?;
                values
            }
            _ => {
                return Err(bad(format!(
                    "input {} needs either data or a binary_data_size parameter",
                    input.name
                )));
            }
        };
        if values.len() != count {
            return Err(bad(format!(
                "input {} has {} values; its shape {:?} needs {count}",
                input.name,
                values.len(),
                input.shape
            )));
        }
        if let Some(bad_value) = values.iter().find(|v| !v.is_finite()) {
            return Err(bad(format!(
                "input {} holds {bad_value}; expected finite numbers",
                input.name
            )));
        }
        tensors.push((input.name.clone(), Tensor { shape, values }));
    }
    Ok((request, tensors))
}

/// Appends the numbers of a flat or nested JSON array to `out`.
fn flatten(value: &Value, out: &mut Vec<f32>, name: &str) -> Result<(), ProtocolError> {
    match value {
        Value::Array(items) => items.iter().try_for_each(|v| flatten(v, out, name)),
        Value::Number(n) => {
            out.push(n.as_f64().unwrap_or(f64::NAN) as f32);
            Ok(())
        }
        other => Err(bad(format!("input {name} holds {other}; expected numbers"))),
    }
}

/// The tensor called `name`, if the request has it.
fn take(tensors: &mut Vec<(String, Tensor)>, name: &str) -> Option<Tensor> {
    let at = tensors.iter().position(|(n, _)| n == name)?;
    Some(tensors.swap_remove(at).1)
}

fn required(tensors: &mut Vec<(String, Tensor)>, name: &str) -> Result<Tensor, ProtocolError> {
    take(tensors, name).ok_or_else(|| bad(format!("the input {name} is missing")))
}

/// Images `[N, 120, 120, 3]` (HWC, values in `[0, 1]`) as the models' planar batch.
fn images(tensor: &Tensor, name: &str, batch: Option<usize>) -> Result<ImageBatch, ProtocolError> {
    let side = IMAGE_SIZE as usize;
    let n = tensor.shape.first().copied().unwrap_or(0);
    if tensor.shape.len() != 4 || tensor.shape[1..] != [side, side, 3] || n == 0 {
        return Err(bad(format!(
            "input {name} has the shape {:?}; expected [N, {side}, {side}, 3]",
            tensor.shape
        )));
    }
    if let Some(batch) = batch
        && n != batch
    {
        return Err(bad(format!(
            "input {name} holds {n} images; expected {batch}"
        )));
    }
    if let Some(v) = tensor.values.iter().find(|v| !(0.0..=1.0).contains(*v)) {
        return Err(bad(format!(
            "input {name} holds {v}; expected values in [0, 1]"
        )));
    }
    let mut planar = vec![0.0; n * VIEW_LEN];
    let plane = side * side;
    for (i, pixel) in tensor.values.chunks_exact(3).enumerate() {
        let (view, at) = (i / plane, i % plane);
        for (c, value) in pixel.iter().enumerate() {
            planar[view * VIEW_LEN + c * plane + at] = *value;
        }
    }
    ImageBatch::from_planar(planar).map_err(|e| bad(e.to_string()))
}

/// A planar view as HWC values, for an `[1, 120, 120, 3]` output.
fn hwc(images: &ImageBatch) -> Vec<f32> {
    let plane = (IMAGE_SIZE * IMAGE_SIZE) as usize;
    let view = images.view(0);
    (0..plane)
        .flat_map(|at| (0..3).map(move |c| view[c * plane + at]))
        .collect()
}

/// Seven numbers `[1, 7]` of the tensor called `name`.
fn seven_of(tensor: &Tensor, name: &str) -> Result<[f32; POSE_LEN], ProtocolError> {
    if tensor.shape != [1, POSE_LEN] && tensor.shape != [POSE_LEN] {
        return Err(bad(format!(
            "input {name} has the shape {:?}; expected [1, {POSE_LEN}]",
            tensor.shape
        )));
    }
    Ok(handlers::seven("invalid_tensor", name, &tensor.values)?)
}

fn output(name: &str, shape: &[usize], data: Vec<f32>) -> Value {
    json!({ "name": name, "datatype": "FP32", "shape": shape, "data": data })
}

/// An integer request parameter.
fn integer(request: &InferRequest, name: &str) -> Result<Option<u64>, ProtocolError> {
    match request.parameters.get(name) {
        None => Ok(None),
        Some(value) => value.as_u64().map(Some).ok_or_else(|| {
            bad(format!(
                "the parameter {name} is {value}; expected a non-negative integer"
            ))
        }),
    }
}

/// `POST /v2/models/{name}/infer`.
pub async fn infer(
    State(state): State<Arc<AppState>>,
    Path(name): Path<String>,
    request: axum::extract::Request,
) -> Result<Response, ProtocolError> {
    let (served, operation) = resolve(&state, &name)?;
    let headers = request.headers().clone();
    let body = read_body(request, &()).await?;
    let (request, mut tensors) = parse_request(&headers, &body)?;
    let dim = served.layout.dim();
    let mut current = || match take(&mut tensors, "CURRENT_POSE") {
        Some(t) => Ok::<_, ProtocolError>(handlers::current_pose(&seven_of(&t, "CURRENT_POSE")?)?),
        None => Ok(handlers::current_pose(&[])?),
    };
    let outputs = match operation {
        Operation::Encode => {
            let batch = images(&required(&mut tensors, "IMAGE")?, "IMAGE", None)?;
            let n = batch.len();
            let mut means = Vec::with_capacity(n * dim);
            let mut log_vars = Vec::with_capacity(n * dim);
            for i in 0..n {
                let image = ImageBatch::from_planar(batch.view(i).to_vec())
                    .map_err(|e| bad(e.to_string()))?;
                let belief = served
                    .worker
                    .ask(|reply| Job::Encode { image, reply })
                    .await?;
                means.extend(belief.mean);
                log_vars.extend(belief.log_var);
            }
            vec![
                output("MEAN", &[n, dim], means),
                output("LOG_VAR", &[n, dim], log_vars),
            ]
        }
        Operation::Predict => {
            let current = current()?;
            let image = images(&required(&mut tensors, "IMAGE")?, "IMAGE", Some(1))?;
            let action =
                Action::from_array(seven_of(&required(&mut tensors, "ACTION")?, "ACTION")?)
                    .map_err(|e| bad(format!("ACTION: {e}")))?;
            let prediction = state.predict_on(&served, (image, current), action).await?;
            let side = IMAGE_SIZE as usize;
            vec![
                output("MEAN", &[1, dim], prediction.belief.mean),
                output("LOG_VAR", &[1, dim], prediction.belief.log_var),
                output("IMAGE", &[1, side, side, 3], hwc(&prediction.image)),
                output(
                    "NEXT_POSE",
                    &[1, POSE_LEN],
                    current.apply(&action).to_array().to_vec(),
                ),
            ]
        }
        Operation::Plan => {
            let current = current()?;
            let image = images(&required(&mut tensors, "IMAGE")?, "IMAGE", Some(1))?;
            let preferred = images(
                &required(&mut tensors, "PREFERRED_IMAGE")?,
                "PREFERRED_IMAGE",
                Some(1),
            )?;
            let candidates =
                integer(&request, "candidates")?.map(|c| u32::try_from(c).unwrap_or(u32::MAX));
            let candidates = handlers::candidate_count(candidates, served.kind)?;
            let budget = PlanBudget {
                candidates,
                seed: integer(&request, "seed")?.unwrap_or(0),
                keep_best: 1,
            };
            let plan = state
                .plan_on(&served, (image, current), preferred, budget)
                .await?;
            let viewpoint = plan.chosen.viewpoint;
            let side = IMAGE_SIZE as usize;
            vec![
                output(
                    "ACTION",
                    &[1, POSE_LEN],
                    plan.chosen.action.to_array().to_vec(),
                ),
                output(
                    "VIEWPOINT",
                    &[1, 3],
                    vec![viewpoint.azimuth, viewpoint.elevation, viewpoint.radius],
                ),
                output("EFE", &[1], vec![plan.chosen.efe]),
                output("IMAGINED_IMAGE", &[1, side, side, 3], hwc(&plan.imagined)),
            ]
        }
    };
    if let Some((extra, _)) = tensors.first() {
        return Err(bad(format!(
            "the input {extra} is not one of {name}'s (see GET /v2/models/{name})"
        )));
    }
    let mut answer = json!({
        "model_name": name,
        "model_version": VERSION,
        "outputs": outputs,
    });
    if let Some(id) = request.id {
        answer["id"] = Value::String(id);
    }
    Ok(axum::Json(answer).into_response())
}
