//! End-to-end tests of the service: the real server on an ephemeral loopback port, a real HTTP
//! client, checkpoints trained by the real binary in the test, the real renderer; a real
//! Prometheus scraping it; the binary itself for SIGTERM and its logs.

mod common;

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use base64::Engine;
use prost::Message;
use serde_json::{Value, json};
use shapepose::agent::Agent;
use shapepose::agent::observation::observation_from_bytes;
use shapepose::camera::Viewpoint;
use shapepose::serve::worker::WorkerSettings;
use shapepose::serve::{ServeOptions, Server, proto};

/// A blocking HTTP client for the tests (reqwest on a runtime of its own).
struct Http {
    runtime: tokio::runtime::Runtime,
    client: reqwest::Client,
    base: String,
}

/// An answer: status, content type and body.
struct Answer {
    status: u16,
    content_type: String,
    body: Vec<u8>,
}

impl Answer {
    fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or_else(|e| {
            panic!(
                "status {}: the body is not JSON ({e}): {}",
                self.status,
                String::from_utf8_lossy(&self.body)
            )
        })
    }

    /// Asserts an error answer with `status` and `code` in the contract's error body.
    fn assert_error(&self, status: u16, code: &str) -> String {
        let body = self.json();
        assert_eq!(self.status, status, "{body}");
        assert_eq!(body["error"]["code"], code, "{body}");
        let message = body["error"]["message"].as_str().unwrap().to_string();
        assert!(!message.is_empty());
        message
    }
}

impl Http {
    fn new(address: SocketAddr) -> Self {
        Self {
            runtime: tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap(),
            client: reqwest::Client::new(),
            base: format!("http://{address}"),
        }
    }

    fn send(&self, request: reqwest::RequestBuilder) -> Answer {
        self.runtime.block_on(async {
            let response = request.send().await.expect("the server answers");
            let status = response.status().as_u16();
            let content_type = response
                .headers()
                .get(reqwest::header::CONTENT_TYPE)
                .map(|v| v.to_str().unwrap().to_string())
                .unwrap_or_default();
            let body = response.bytes().await.unwrap().to_vec();
            Answer {
                status,
                content_type,
                body,
            }
        })
    }

    fn get(&self, path: &str) -> Answer {
        self.send(self.client.get(format!("{}{path}", self.base)))
    }

    fn post(&self, path: &str, content_type: &str, body: Vec<u8>) -> Answer {
        self.send(
            self.client
                .post(format!("{}{path}", self.base))
                .header(reqwest::header::CONTENT_TYPE, content_type)
                .body(body),
        )
    }

    fn post_json(&self, path: &str, body: &Value) -> Answer {
        self.post(path, "application/json", body.to_string().into_bytes())
    }
}

fn base64(bytes: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// A tiny VAEsp trained on cans by the binary (six steps at batch 4), shared by the tests.
fn tiny_run() -> &'static Path {
    static RUN: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    &RUN.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("can-vaesp");
        train(&out, "vaesp", 6);
        (dir, out)
    })
    .1
}

fn train(out: &Path, model: &str, steps: u64) {
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/can.toml");
    common::succeed(&[
        "train",
        "--config",
        config.to_str().unwrap(),
        "--model",
        model,
        "--batch",
        "4",
        "--steps",
        &steps.to_string(),
        "--checkpoint-every",
        "1000",
        "--out",
        out.to_str().unwrap(),
    ]);
}

/// A runs folder holding a copy of the tiny VAEsp under a folder name that says nothing.
fn runs_with_tiny_model() -> tempfile::TempDir {
    let runs = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(runs.path().join("anything")).unwrap();
    std::fs::copy(
        tiny_run().join("model.ckpt"),
        runs.path().join("anything/model.ckpt"),
    )
    .unwrap();
    runs
}

fn start(runs: &Path, configure: impl FnOnce(&mut ServeOptions)) -> (Server, Http) {
    let mut options = ServeOptions {
        runs: runs.to_path_buf(),
        address: "127.0.0.1:0".parse().unwrap(),
        ..ServeOptions::default()
    };
    configure(&mut options);
    let server = Server::start(options).expect("the server starts");
    let http = Http::new(server.address());
    (server, http)
}

/// A PNG of a procedural can from the server's own renderer.
fn render(http: &Http, instance: u64, azimuth: f32, elevation: f32) -> Vec<u8> {
    let answer = http.post_json(
        "/v1/render",
        &json!({"category": "can", "instance": instance, "azimuth": azimuth, "elevation": elevation}),
    );
    assert_eq!(
        answer.status,
        200,
        "{}",
        String::from_utf8_lossy(&answer.body)
    );
    assert_eq!(answer.content_type, "image/png");
    answer.body
}

fn floats(value: &Value) -> Vec<f32> {
    value
        .as_array()
        .unwrap_or_else(|| panic!("{value} is not an array"))
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect()
}

fn png_side(bytes: &[u8]) -> (u32, u32) {
    let image = image::load_from_memory(bytes).expect("a PNG");
    (image.width(), image.height())
}

const ENCODE: &str = "/v1/models/can/vaesp/encode";

#[test]
fn every_endpoint_answers_in_json_and_protobuf() {
    let runs = runs_with_tiny_model();
    let (server, http) = start(runs.path(), |_| {});
    assert_eq!(http.get("/healthz").json()["status"], "ok");
    let ready = http.get("/readyz");
    assert_eq!(ready.status, 200);
    assert_eq!(ready.json()["models"], 1);

    // The listing comes from the checkpoint's metadata, not the folder's name.
    let models = http.get("/v1/models").json();
    let model = &models["models"][0];
    assert_eq!(model["category"], "can");
    assert_eq!(model["model"], "vaesp");
    assert_eq!(model["step"], 6);
    assert_eq!(model["latent"]["dim"], 24);
    assert_eq!(model["latent"]["shape"], json!({"start": 0, "len": 16}));
    assert_eq!(model["latent"]["pose"], json!({"start": 16, "len": 8}));
    assert_eq!(model["checkpoint"], "anything/model.ckpt");

    // Encode: the posterior equals the agent's own, with its shape and pose parts.
    let view = render(&http, 1000, 30.0, 20.0);
    assert_eq!(png_side(&view), (120, 120));
    let encoded = http.post_json(ENCODE, &json!({"image": base64(&view)}));
    assert_eq!(encoded.status, 200);
    let encoded = encoded.json();
    let mean = floats(&encoded["posterior"]["mean"]);
    assert_eq!(mean.len(), 24);
    assert_eq!(floats(&encoded["posterior"]["logVar"]).len(), 24);
    assert_eq!(floats(&encoded["shape"]["mean"]), mean[..16]);
    assert_eq!(floats(&encoded["pose"]["mean"]), mean[16..]);
    let agent = Agent::load(tiny_run(), &burn::prelude::Device::flex()).unwrap();
    let direct = agent
        .encode(&observation_from_bytes(&view).unwrap())
        .unwrap();
    for (served, direct) in mean.iter().zip(&direct[0].mean) {
        assert!((served - direct).abs() < 1e-4, "{served} vs {direct}");
    }

    // The binary encoding gives the same answer.
    let request = proto::EncodeRequest {
        image: view.clone(),
    };
    let binary = http.post(ENCODE, "application/x-protobuf", request.encode_to_vec());
    assert_eq!(binary.status, 200);
    assert_eq!(binary.content_type, "application/x-protobuf");
    let decoded = proto::EncodeResponse::decode(binary.body.as_slice()).unwrap();
    assert_eq!(decoded.posterior.unwrap().mean, mean);

    // Predict: the next pose is the current pose moved by the action.
    let action = [0.2, 0.0, 0.1, 0.0, 0.2588, 0.0, 0.9659];
    let current = [0.0, 0.8, 1.386, -0.2588, 0.0, 0.0, 0.9659];
    let predicted = http.post_json(
        "/v1/models/can/vaesp/predict",
        &json!({"image": base64(&view), "action": action, "currentPose": current}),
    );
    assert_eq!(
        predicted.status,
        200,
        "{}",
        String::from_utf8_lossy(&predicted.body)
    );
    let predicted = predicted.json();
    assert_eq!(floats(&predicted["belief"]["mean"]).len(), 24);
    let image = base64::engine::general_purpose::STANDARD
        .decode(predicted["image"].as_str().unwrap())
        .unwrap();
    assert_eq!(png_side(&image), (120, 120));
    let expected = shapepose::camera::Pose::from_array(current)
        .unwrap()
        .apply(&shapepose::camera::Action::from_array(action).unwrap());
    let next =
        shapepose::camera::Pose::from_array(floats(&predicted["nextPose"]).try_into().unwrap())
            .unwrap();
    assert!(next.approx_eq(&expected, 1e-5));

    // Plan: the chosen candidate is the lowest-EFE one of the best list, which is sorted.
    let preferred = render(&http, 1000, -60.0, 40.0);
    let plan = http.post_json(
        "/v1/models/can/vaesp/plan",
        &json!({"image": base64(&view), "preferredImage": base64(&preferred),
                "candidates": 300, "seed": 7, "best": 4}),
    );
    assert_eq!(plan.status, 200, "{}", String::from_utf8_lossy(&plan.body));
    let plan = plan.json();
    assert_eq!(plan["candidates"], 300);
    let best: Vec<f64> = plan["best"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["efe"].as_f64().unwrap())
        .collect();
    assert_eq!(best.len(), 4);
    assert!(best.windows(2).all(|w| w[0] <= w[1]), "{best:?}");
    assert_eq!(plan["chosen"], plan["best"][0]);
    assert_eq!(floats(&plan["chosen"]["action"]).len(), 7);
    // The same seed gives the same plan.
    let again = http
        .post_json(
            "/v1/models/can/vaesp/plan",
            &json!({"image": base64(&view), "preferredImage": base64(&preferred),
                    "candidates": 300, "seed": 7, "best": 4}),
        )
        .json();
    assert_eq!(again["chosen"], plan["chosen"]);

    // Render by pose equals render by viewpoint.
    let viewpoint = shapepose::camera::Viewpoint::new(30.0, 20.0, 1.6).unwrap();
    let by_pose = http.post_json(
        "/v1/render",
        &json!({"category": "can", "instance": 1000, "pose": viewpoint.pose().to_array()}),
    );
    assert_eq!(by_pose.status, 200);
    let (a, b) = (
        observation_from_bytes(&by_pose.body).unwrap(),
        observation_from_bytes(&view).unwrap(),
    );
    assert!(common::mse(&a, 0, &b, 0) < 1e-5);

    // Reach: every step has its action, view and error against the preferred view.
    let reach = http.post_json(
        "/v1/reach",
        &json!({"category": "can", "model": "vaesp", "instance": 1001,
                "start": {"azimuth": 0.0, "elevation": 10.0},
                "preferred": {"azimuth": 90.0, "elevation": 30.0, "radius": 1.6},
                "steps": 2, "candidates": 200}),
    );
    assert_eq!(
        reach.status,
        200,
        "{}",
        String::from_utf8_lossy(&reach.body)
    );
    let reach = reach.json();
    let steps = reach["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 2);
    for step in steps {
        assert_eq!(floats(&step["action"]).len(), 7);
        assert!(step["mse"].as_f64().unwrap() >= 0.0);
        let image = base64::engine::general_purpose::STANDARD
            .decode(step["image"].as_str().unwrap())
            .unwrap();
        assert_eq!(png_side(&image), (120, 120));
    }
    assert!(reach["startMse"].as_f64().unwrap() > 0.0);
    server.shutdown().unwrap();
}

#[test]
fn bad_requests_get_clear_errors_and_never_a_5xx() {
    let runs = runs_with_tiny_model();
    let (_server, http) = start(runs.path(), |o| o.max_body_bytes = 256 * 1024);
    let view = render(&http, 1000, 30.0, 20.0);
    let plan = |extra: Value| {
        let mut body = json!({"image": base64(&view), "preferredImage": base64(&view)});
        body.as_object_mut()
            .unwrap()
            .extend(extra.as_object().unwrap().clone());
        http.post_json("/v1/models/can/vaesp/plan", &body)
    };

    let message = http
        .post_json(ENCODE, &json!({"image": base64(b"GIF89a not a png")}))
        .assert_error(400, "invalid_image");
    assert!(message.contains("not a PNG or JPEG"), "{message}");
    http.post_json(ENCODE, &json!({}))
        .assert_error(400, "invalid_image");
    let mut truncated = view.clone();
    truncated.truncate(view.len() / 2);
    http.post_json(ENCODE, &json!({"image": base64(&truncated)}))
        .assert_error(400, "invalid_image");
    http.post_json(ENCODE, &json!({"image": "%%% not base64"}))
        .assert_error(400, "invalid_body");
    http.post(ENCODE, "application/json", b"{\"image\": ".to_vec())
        .assert_error(400, "invalid_body");
    http.post(ENCODE, "application/x-protobuf", vec![0xff, 0xff, 0xff])
        .assert_error(400, "invalid_body");
    http.post(ENCODE, "text/plain", b"hello".to_vec())
        .assert_error(415, "unsupported_media_type");
    let big = vec![b'a'; 300 * 1024];
    http.post(ENCODE, "application/json", big)
        .assert_error(413, "payload_too_large");

    let message = http
        .post_json(
            "/v1/models/teapot/vaesp/encode",
            &json!({"image": base64(&view)}),
        )
        .assert_error(404, "not_found");
    assert!(message.contains("teapot"), "{message}");
    http.post_json(
        "/v1/models/can/resnet/encode",
        &json!({"image": base64(&view)}),
    )
    .assert_error(404, "not_found");
    let message = http
        .post_json(
            "/v1/models/mug/vae/encode",
            &json!({"image": base64(&view)}),
        )
        .assert_error(404, "not_found");
    assert!(
        message.contains("can/vaesp"),
        "the message lists what is served: {message}"
    );
    http.get("/v1/nothing").assert_error(404, "not_found");
    http.get(ENCODE).assert_error(405, "method_not_allowed");

    let predict = |action: Value| {
        http.post_json(
            "/v1/models/can/vaesp/predict",
            &json!({"image": base64(&view), "action": action}),
        )
    };
    let message = predict(json!([0.1, 0.0, 0.0])).assert_error(400, "invalid_action");
    assert!(message.contains("has 3 numbers; expected 7"), "{message}");
    // The proto3 JSON mapping spells non-finite floats as strings.
    let message =
        predict(json!([0.1, "NaN", 0.0, 0.0, 0.0, 0.0, 1.0])).assert_error(400, "invalid_action");
    assert!(message.contains("finite"), "{message}");
    predict(json!([0.1, "Infinity", 0.0, 0.0, 0.0, 0.0, 1.0])).assert_error(400, "invalid_action");
    predict(json!([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])).assert_error(400, "invalid_action");
    // Finite but absurd: would overflow the quaternion's norm and make the model's output NaN.
    predict(json!([0.1, 0.0, 0.0, 1e20, 0.0, 0.0, 1.0])).assert_error(400, "invalid_action");
    http.post_json(
        "/v1/models/%FF/vaesp/encode",
        &json!({"image": base64(&view)}),
    )
    .assert_error(400, "invalid_path");

    for candidates in [0, 100_001] {
        let message =
            plan(json!({"candidates": candidates})).assert_error(400, "invalid_candidates");
        assert!(message.contains("between 1 and 100000"), "{message}");
    }
    plan(json!({"currentPose": [1.0, 2.0]})).assert_error(400, "invalid_pose");
    http.post_json(
        "/v1/render",
        &json!({"category": "can", "instance": 3, "azimuth": 10.0, "elevation": 95.0}),
    )
    .assert_error(400, "invalid_viewpoint");
    http.post_json("/v1/render", &json!({"category": "can", "instance": 3}))
        .assert_error(400, "invalid_view");
    http.post_json(
        "/v1/reach",
        &json!({"category": "can", "model": "vaesp", "instance": 1000,
                "start": {"azimuth": 0.0, "elevation": 10.0},
                "preferred": {"azimuth": 0.0, "elevation": 10.0}, "steps": 0}),
    )
    .assert_error(400, "invalid_steps");
    let reach = |steps: u32, candidates: u32| {
        http.post_json(
            "/v1/reach",
            &json!({"category": "can", "model": "vaesp", "instance": 1000,
                    "start": {"azimuth": 0.0, "elevation": 10.0},
                    "preferred": {"azimuth": 0.0, "elevation": 10.0},
                    "steps": steps, "candidates": candidates}),
        )
    };
    reach(21, 10).assert_error(400, "invalid_steps");
    assert_eq!(
        reach(20, 100_000).status,
        200,
        "the largest VAEsp reach is within its budget"
    );
    http.post_json(
        "/v1/reach",
        &json!({"category": "can", "model": "vaesp", "instance": 1000,
                "preferred": {"azimuth": 0.0, "elevation": 10.0}, "steps": 1}),
    )
    .assert_error(400, "invalid_viewpoint");

    // After all of that, the server still answers good requests.
    assert_eq!(
        http.post_json(ENCODE, &json!({"image": base64(&view)}))
            .status,
        200
    );
}

#[test]
fn slow_requests_time_out_and_a_full_queue_refuses_with_503() {
    let runs = runs_with_tiny_model();
    let view = {
        let (_server, http) = start(runs.path(), |_| {});
        render(&http, 1000, 30.0, 20.0)
    };
    let (_server, http) = start(runs.path(), |o| {
        o.request_timeout = Duration::from_millis(50);
        o.workers = WorkerSettings {
            queue: 1,
            max_batch: 1,
        };
    });
    // 100,000 candidates take about a quarter of a second on two cores.
    let body =
        json!({"image": base64(&view), "preferredImage": base64(&view), "candidates": 100000});
    let message = http
        .post_json("/v1/models/can/vaesp/plan", &body)
        .assert_error(503, "timeout");
    assert!(message.contains("limit of 50 ms"), "{message}");

    // Sixteen concurrent large plans into a queue of one: most are refused at once as overloaded,
    // the rest time out; no other answer.
    let answers = http.runtime.block_on(async {
        let requests = (0..16).map(|_| {
            http.client
                .post(format!("{}/v1/models/can/vaesp/plan", http.base))
                .json(&body)
        });
        concurrent_answers(requests).await
    });
    let codes: Vec<&str> = answers
        .iter()
        .map(|(status, body)| {
            assert_eq!(*status, 503, "{body}");
            body["error"]["code"].as_str().unwrap()
        })
        .collect();
    assert!(codes.contains(&"overloaded"), "{codes:?}");
    assert!(
        codes.iter().all(|c| ["overloaded", "timeout"].contains(c)),
        "{codes:?}"
    );
}

/// Sends every request at once and returns their statuses and JSON bodies, in order.
async fn concurrent_answers(
    requests: impl Iterator<Item = reqwest::RequestBuilder>,
) -> Vec<(u16, Value)> {
    let handles: Vec<_> = requests
        .map(|r| {
            tokio::spawn(async move {
                let response = r.send().await.unwrap();
                let status = response.status().as_u16();
                (status, response.json::<Value>().await.unwrap())
            })
        })
        .collect();
    let mut answers = Vec::new();
    for handle in handles {
        answers.push(handle.await.unwrap());
    }
    answers
}

#[test]
fn concurrent_encodes_are_batched_and_answer_each_client_its_own_image() {
    let runs = runs_with_tiny_model();
    let (_server, http) = start(runs.path(), |_| {});
    let views: Vec<Vec<u8>> = (0..24)
        .map(|i| render(&http, 1000 + (i % 3), i as f32 * 15.0, 20.0))
        .collect();
    let agent = Agent::load(tiny_run(), &burn::prelude::Device::flex()).unwrap();
    let answers = http.runtime.block_on(async {
        let handles: Vec<_> = views
            .iter()
            .map(|view| {
                let request = http
                    .client
                    .post(format!("{}{ENCODE}", http.base))
                    .json(&json!({"image": base64(view)}));
                tokio::spawn(async move {
                    let response = request.send().await.unwrap();
                    assert_eq!(response.status(), 200);
                    response.json::<Value>().await.unwrap()
                })
            })
            .collect();
        let mut answers = Vec::new();
        for handle in handles {
            answers.push(handle.await.unwrap());
        }
        answers
    });
    for (view, answer) in views.iter().zip(&answers) {
        let direct = agent
            .encode(&observation_from_bytes(view).unwrap())
            .unwrap();
        let served = floats(&answer["posterior"]["mean"]);
        for (s, d) in served.iter().zip(&direct[0].mean) {
            assert!(
                (s - d).abs() < 1e-4,
                "a client got another image's posterior"
            );
        }
    }
    let metrics = String::from_utf8(http.get("/metrics").body).unwrap();
    let batches = metric_value(&metrics, "shapepose_batch_size_count{model=\"can-vaesp\"}");
    assert!(
        batches < 24.0,
        "24 concurrent encodes took {batches} model calls: nothing was batched"
    );
}

/// The value of the series `name{labels}` in a Prometheus text exposition.
fn metric_value(text: &str, series: &str) -> f64 {
    shapepose::telemetry::sample(text, series).unwrap_or_else(|| panic!("{series} not in:\n{text}"))
}

#[test]
fn checkpoints_that_appear_or_change_are_served_without_a_failed_request() {
    let runs = runs_with_tiny_model();
    let (server, http) = start(runs.path(), |o| {
        o.reload_interval = Duration::from_millis(100);
    });
    let view = render(&http, 1000, 30.0, 20.0);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let address = server.address();
    let load = {
        let (stop, view) = (stop.clone(), view.clone());
        std::thread::spawn(move || {
            let http = Http::new(address);
            let mut statuses = Vec::new();
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                statuses.push(
                    http.post_json(ENCODE, &json!({"image": base64(&view)}))
                        .status,
                );
            }
            statuses
        })
    };
    let wait_for = |what: &str, check: &dyn Fn(&Value) -> bool| {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let models = http.get("/v1/models").json();
            if check(&models) {
                return models;
            }
            assert!(Instant::now() < deadline, "{what}: {models}");
            std::thread::sleep(Duration::from_millis(50));
        }
    };

    // A corrupt checkpoint is skipped with an error; the served model is unchanged.
    std::fs::create_dir_all(runs.path().join("broken")).unwrap();
    std::fs::write(
        runs.path().join("broken/model.ckpt"),
        b"SHAPEPOSE-CHECKPOINT torn",
    )
    .unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    while metric_value(
        &String::from_utf8(http.get("/metrics").body).unwrap(),
        "shapepose_model_loads_total{result=\"error\"}",
    ) < 1.0
    {
        assert!(
            Instant::now() < deadline,
            "the corrupt checkpoint was never tried"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(
        http.get("/v1/models").json()["models"]
            .as_array()
            .unwrap()
            .len(),
        1
    );

    // A half-written copy over the served file: the old model keeps serving.
    let served = runs.path().join("anything/model.ckpt");
    let bytes = std::fs::read(&served).unwrap();
    std::fs::write(&served, &bytes[..bytes.len() / 3]).unwrap();
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(http.get("/v1/models").json()["models"][0]["step"], 6);

    // The training job writes a newer checkpoint (atomically, as it does): it replaces the model.
    let newer = tempfile::tempdir().unwrap();
    train(&newer.path().join("run"), "vaesp", 9);
    let staged = runs.path().join("anything/.model.ckpt.tmp");
    std::fs::copy(newer.path().join("run/model.ckpt"), &staged).unwrap();
    std::fs::rename(&staged, &served).unwrap();
    wait_for("the new checkpoint is served", &|m| {
        m["models"][0]["step"] == 9
    });

    // A new run folder with another model appears: it is served too.
    train(&runs.path().join("gqn-run"), "gqn", 2);
    wait_for("the GQN is served", &|m| {
        m["models"].as_array().unwrap().len() == 2
    });

    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let statuses = load.join().unwrap();
    assert!(statuses.len() > 10, "only {} requests ran", statuses.len());
    assert!(
        statuses.iter().all(|s| *s == 200),
        "requests failed during reloads: {:?}",
        statuses.iter().filter(|s| **s != 200).collect::<Vec<_>>()
    );
}

#[test]
fn of_two_checkpoints_of_one_model_the_nearer_serves_and_the_other_takes_over_when_it_goes() {
    let runs = tempfile::tempdir().unwrap();
    train(&runs.path().join("near"), "vaesp", 3);
    // Copied after training: the deeper checkpoint is the newer file, but farther from the root.
    std::fs::create_dir_all(runs.path().join("deep/er")).unwrap();
    std::fs::copy(
        tiny_run().join("model.ckpt"),
        runs.path().join("deep/er/model.ckpt"),
    )
    .unwrap();
    let (server, http) = start(runs.path(), |o| {
        o.reload_interval = Duration::from_secs(3600)
    });
    let models = http.get("/v1/models").json();
    assert_eq!(models["models"].as_array().unwrap().len(), 1);
    assert_eq!(models["models"][0]["step"], 3);
    assert_eq!(models["models"][0]["checkpoint"], "near/model.ckpt");
    std::fs::remove_dir_all(runs.path().join("near")).unwrap();
    let summary = server.registry().refresh();
    assert_eq!(summary.removed, 1);
    // The shadowed checkpoint is reconsidered on the next refresh.
    server.registry().refresh();
    let models = http.get("/v1/models").json();
    assert_eq!(models["models"][0]["step"], 6, "{models}");
}

/// Runs `promtool check metrics` on an exposition and returns its complaints.
fn promtool_check(text: &str) -> String {
    use std::io::Write;
    let mut child = Command::new("promtool")
        .args(["check", "metrics"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("promtool (Debian's prometheus package, installed by scripts/setup) runs");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(text.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "promtool check metrics failed:\n{}{}\n{text}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// A free loopback port (bound, read and released).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[test]
fn a_real_prometheus_scrapes_the_server_and_a_training_run() {
    let runs = runs_with_tiny_model();
    let (_server, http) = start(runs.path(), |_| {});
    let view = render(&http, 1000, 30.0, 20.0);
    for _ in 0..3 {
        assert_eq!(
            http.post_json(ENCODE, &json!({"image": base64(&view)}))
                .status,
            200
        );
    }
    let server_text = String::from_utf8(http.get("/metrics").body).unwrap();
    promtool_check(&server_text);

    // A training run long enough to be scraped, with its metrics endpoint.
    let trainer_port = free_port();
    let work = tempfile::tempdir().unwrap();
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/can.toml");
    let mut trainer = Command::new(env!("CARGO_BIN_EXE_shapepose"))
        .args([
            "train",
            "--config",
            config.to_str().unwrap(),
            "--model",
            "vae",
        ])
        .args(["--batch", "2", "--steps", "100000", "--log-every", "1"])
        .args(["--out", work.path().join("run").to_str().unwrap()])
        .args(["--metrics-addr", &format!("127.0.0.1:{trainer_port}")])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let trainer_http = Http::new(format!("127.0.0.1:{trainer_port}").parse().unwrap());

    let prometheus_port = free_port();
    let config_file = work.path().join("prometheus.yml");
    std::fs::write(
        &config_file,
        format!(
            "global:\n  scrape_interval: 1s\nscrape_configs:\n  - job_name: server\n    static_configs:\n      - targets: ['{}']\n  - job_name: trainer\n    static_configs:\n      - targets: ['127.0.0.1:{trainer_port}']\n",
            _server.address()
        ),
    )
    .unwrap();
    let mut prometheus = Command::new("prometheus")
        .arg(format!("--config.file={}", config_file.display()))
        .arg(format!(
            "--storage.tsdb.path={}",
            work.path().join("tsdb").display()
        ))
        .arg(format!("--web.listen-address=127.0.0.1:{prometheus_port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("prometheus (Debian's package, installed by scripts/setup) runs");
    let prometheus_http = Http::new(format!("127.0.0.1:{prometheus_port}").parse().unwrap());
    let query = |expr: &str| -> Vec<Value> {
        let url = format!("/api/v1/query?query={}", urlencode(expr));
        let answer =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| prometheus_http.get(&url)));
        match answer {
            Ok(a) if a.status == 200 => a.json()["data"]["result"].as_array().unwrap().clone(),
            _ => Vec::new(),
        }
    };
    let deadline = Instant::now() + Duration::from_secs(90);
    let mut counted_before = None;
    let outcome = loop {
        let up: Vec<(String, String)> = query("up")
            .iter()
            .map(|r| {
                (
                    r["metric"]["job"].as_str().unwrap_or("").to_string(),
                    r["value"][1].as_str().unwrap_or("").to_string(),
                )
            })
            .collect();
        let encodes = query(
            "sum(shapepose_http_requests_total{route=\"/v1/models/{category}/{model}/encode\",status=\"200\"})",
        );
        let count = encodes
            .first()
            .and_then(|r| r["value"][1].as_str())
            .and_then(|v| v.parse::<f64>().ok());
        let trainer_steps = query("shapepose_train_steps_total");
        let both_up = up.iter().filter(|(_, v)| v == "1").count() == 2;
        if both_up && !trainer_steps.is_empty() {
            match (counted_before, count) {
                (None, Some(c)) => {
                    counted_before = Some(c);
                    for _ in 0..5 {
                        http.post_json(ENCODE, &json!({"image": base64(&view)}));
                    }
                }
                (Some(before), Some(now)) if now >= before + 5.0 => break Ok((before, now)),
                _ => {}
            }
        }
        if Instant::now() > deadline {
            break Err(format!(
                "up: {up:?}, encode count: {count:?}, trainer: {trainer_steps:?}"
            ));
        }
        std::thread::sleep(Duration::from_millis(500));
    };
    let trainer_text = String::from_utf8(trainer_http.get("/metrics").body).unwrap();
    let _ = prometheus.kill();
    let _ = trainer.kill();
    let _ = prometheus.wait();
    let _ = trainer.wait();
    let (before, now) = outcome.unwrap();
    assert!(now >= before + 5.0);
    assert!(
        trainer_text.contains("shapepose_train_step{"),
        "{trainer_text}"
    );
    promtool_check(&trainer_text);
}

fn urlencode(text: &str) -> String {
    text.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => {
                (b as char).to_string()
            }
            _ => format!("%{b:02X}"),
        })
        .collect()
}

#[test]
fn every_series_the_dashboard_queries_is_exported() {
    let runs = runs_with_tiny_model();
    let (_server, http) = start(runs.path(), |_| {});
    let view = render(&http, 1000, 30.0, 20.0);
    http.post_json(ENCODE, &json!({"image": base64(&view)}));
    http.post_json(
        "/v1/models/can/vaesp/plan",
        &json!({"image": base64(&view), "preferredImage": base64(&view), "candidates": 10}),
    );
    http.post_json("/v1/models/can/vaesp/encode", &json!({}));
    let mut exported = exported_names(&String::from_utf8(http.get("/metrics").body).unwrap());
    let live = shapepose::train::LiveMetrics {
        labels: "category=\"can\",model=\"vae\"".into(),
        latest: Some(
            serde_json::from_value(json!({
                "step": 1, "loss": 1.0, "recon_mse": 0.1, "pred_mse": 0.1, "kl": 1.0,
                "kl_prior": 1.0, "kl_transition": 0.0, "lambda": 1.0, "constraint": 0.0,
                "steps_per_second": 1.0, "data_wait": 0.0, "elapsed_seconds": 1.0,
                "learning_rate": 0.001
            }))
            .unwrap(),
        ),
        held_out: Some((1, 0.1)),
        ..Default::default()
    };
    exported.extend(exported_names(&live.render()));

    let dashboard: Value = serde_json::from_str(
        &std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("config/grafana-dashboard.json"),
        )
        .unwrap(),
    )
    .unwrap();
    let mut queried = Vec::new();
    for panel in dashboard["panels"].as_array().unwrap() {
        for target in panel["targets"].as_array().unwrap() {
            let expr = target["expr"].as_str().unwrap();
            let mut rest = expr;
            while let Some(at) = rest.find("shapepose_") {
                let name: String = rest[at..]
                    .chars()
                    .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                    .collect();
                rest = &rest[at + name.len()..];
                queried.push(name);
            }
        }
    }
    assert!(queried.len() >= 15, "{queried:?}");
    for name in &queried {
        let family = ["_bucket", "_sum", "_count"]
            .iter()
            .find_map(|suffix| name.strip_suffix(suffix))
            .filter(|base| exported.contains(*base))
            .unwrap_or(name);
        assert!(
            exported.contains(family),
            "the dashboard queries {name}, which nothing exports: {exported:?}"
        );
    }
}

/// The metric family names of an exposition (its `# TYPE` lines).
fn exported_names(text: &str) -> std::collections::BTreeSet<String> {
    text.lines()
        .filter_map(|l| l.strip_prefix("# TYPE "))
        .filter_map(|l| l.split_whitespace().next())
        .map(str::to_string)
        .collect()
}

#[test]
fn sigterm_lets_requests_in_flight_finish_and_json_logs_carry_the_request() {
    let runs = runs_with_tiny_model();
    let port = free_port();
    let mut child = Command::new(env!("CARGO_BIN_EXE_shapepose"))
        .args(["serve", "--runs", runs.path().to_str().unwrap()])
        .args([
            "--addr",
            &format!("127.0.0.1:{port}"),
            "--log-format",
            "json",
        ])
        .env("RUST_LOG", "info,shapepose=debug")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let address: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let http = Http::new(address);
    let deadline = Instant::now() + Duration::from_secs(60);
    while std::net::TcpStream::connect(address).is_err() {
        assert!(Instant::now() < deadline, "the server never listened");
        std::thread::sleep(Duration::from_millis(50));
    }
    // A long reach (20 plans over 100,000 candidates) is in flight when SIGTERM arrives.
    let in_flight = std::thread::spawn(move || {
        Http::new(address).post_json(
            "/v1/reach",
            &json!({"category": "can", "model": "vaesp", "instance": 1000,
                    "start": {"azimuth": 0.0, "elevation": 10.0},
                    "preferred": {"azimuth": 90.0, "elevation": 30.0},
                    "steps": 20, "candidates": 100000}),
        )
    });
    // In flight: the reach, and this /metrics request itself.
    while metric_value(
        &String::from_utf8(http.get("/metrics").body).unwrap(),
        "shapepose_http_requests_in_flight",
    ) < 2.0
    {
        assert!(Instant::now() < deadline, "the reach never started");
        std::thread::sleep(Duration::from_millis(20));
    }
    // SAFETY: sending a signal to a child process of this test.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let answer = in_flight.join().unwrap();
    assert_eq!(answer.status, 200, "the request in flight was cut off");
    assert_eq!(answer.json()["steps"].as_array().unwrap().len(), 20);
    let status = child.wait().unwrap();
    assert!(status.success(), "serve exited with {status}");
    assert!(std::net::TcpStream::connect(address).is_err());

    let lines: Vec<Value> = BufReader::new(child.stderr.take().unwrap())
        .lines()
        .map(|l| l.unwrap())
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(&l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect();
    assert!(
        lines.iter().any(|l| l["span"]["route"] == "/v1/reach"
            && l["span"]["request_id"]
                .as_str()
                .is_some_and(|id| !id.is_empty())),
        "no log line carries the request's route and id: {lines:?}"
    );
    assert!(lines.iter().any(|l| {
        l["fields"]["message"]
            .as_str()
            .is_some_and(|m| m.contains("draining"))
    }));
}

#[test]
fn text_logs_have_no_colour_codes_when_piped() {
    // A port already taken: the server logs (a warning about the missing folder) and fails.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let address = taken.local_addr().unwrap().to_string();
    let out = Command::new(env!("CARGO_BIN_EXE_shapepose"))
        .args(["serve", "--runs", "/nonexistent/folder", "--addr", &address])
        .env("RUST_LOG", "info")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("WARN"), "{stderr}");
    assert!(
        stderr.contains(&format!("cannot listen on {address}")),
        "{stderr}"
    );
    assert!(
        !stderr.contains('\u{1b}'),
        "escape codes in a piped log: {stderr:?}"
    );
}

/// A raw TCP connection to the server, for clients that misbehave below HTTP.
fn raw(address: SocketAddr) -> std::net::TcpStream {
    let stream = std::net::TcpStream::connect(address).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    stream
}

/// Reads until the server closes the connection (or 30 s pass); what it sent, and how long it
/// took.
fn read_to_close(stream: &mut std::net::TcpStream) -> (String, Duration) {
    use std::io::Read;
    let started = Instant::now();
    let mut received = Vec::new();
    let mut buffer = [0u8; 4096];
    loop {
        match stream.read(&mut buffer) {
            Ok(0) | Err(_) => break,
            Ok(n) => received.extend_from_slice(&buffer[..n]),
        }
    }
    (
        String::from_utf8_lossy(&received).into_owned(),
        started.elapsed(),
    )
}

/// A small real JPEG of a render (its header's size fields patched by some tests).
fn jpeg_of(png: &[u8]) -> Vec<u8> {
    let image = image::load_from_memory(png).unwrap().to_rgb8();
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 85)
        .encode_image(&image)
        .unwrap();
    bytes
}

#[test]
fn decompression_bombs_and_cut_jpegs_are_refused_from_their_headers() {
    let runs = runs_with_tiny_model();
    let (_server, http) = start(runs.path(), |_| {});
    let view = render(&http, 1000, 30.0, 20.0);
    let encode = |image: &[u8]| http.post_json(ENCODE, &json!({"image": base64(image)}));

    // 8192² of zeros: 33 KB of PNG, 256 MiB decoded. Refused from the header, at once.
    let mut bomb = Vec::new();
    image::DynamicImage::ImageLuma8(image::GrayImage::new(8192, 8192))
        .write_to(
            &mut std::io::Cursor::new(&mut bomb),
            image::ImageFormat::Png,
        )
        .unwrap();
    let started = Instant::now();
    let message = encode(&bomb).assert_error(400, "invalid_image");
    assert!(
        message.contains("8192×8192") && message.contains("2048"),
        "{message}"
    );
    assert!(
        started.elapsed() < Duration::from_secs(1),
        "{:?}",
        started.elapsed()
    );

    let jpeg = jpeg_of(&view);
    assert_eq!(encode(&jpeg).status, 200);
    // Cut 20 bytes into its scan: the decoder would fill the rest with grey and answer 200.
    let scan = jpeg.windows(2).position(|w| w == [0xFF, 0xDA]).unwrap();
    let message = encode(&jpeg[..scan + 20]).assert_error(400, "invalid_image");
    assert!(message.contains("truncated"), "{message}");
    // The same header claiming 2048² over a 120² scan.
    let mut claims_more = jpeg.clone();
    let sof = claims_more
        .windows(2)
        .position(|w| w == [0xFF, 0xC0])
        .unwrap();
    claims_more[sof + 5..sof + 9].copy_from_slice(&[0x08, 0x00, 0x08, 0x00]);
    let message = encode(&claims_more).assert_error(400, "invalid_image");
    assert!(message.contains("need at least"), "{message}");
    // And claiming 8192²: over the side limit before anything else.
    claims_more[sof + 5..sof + 9].copy_from_slice(&[0x20, 0x00, 0x20, 0x00]);
    let message = encode(&claims_more).assert_error(400, "invalid_image");
    assert!(message.contains("2048"), "{message}");
}

#[test]
fn slow_idle_and_surplus_connections_are_closed() {
    use std::io::Write;
    let runs = runs_with_tiny_model();
    let (_server, http) = start(runs.path(), |o| {
        o.connections.header_read_timeout = Duration::from_secs(1);
        o.connections.max_connections = 8;
    });
    let address = http.base.trim_start_matches("http://").parse().unwrap();
    // Slowloris: headers begun and never finished are cut off at the header-read timeout.
    let mut slow = raw(address);
    slow.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .unwrap();
    let (_, waited) = read_to_close(&mut slow);
    assert!(
        waited < Duration::from_secs(5),
        "a client that never finished its headers was kept for {waited:?}"
    );
    // A kept-alive connection that goes quiet after its answer is closed too.
    let mut idle = raw(address);
    idle.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let (answer, waited) = read_to_close(&mut idle);
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    assert!(waited < Duration::from_secs(5), "idle for {waited:?}");

    // Eight silent connections fill the cap: a ninth is closed at once, unanswered.
    let silent: Vec<_> = (0..8).map(|_| raw(address)).collect();
    std::thread::sleep(Duration::from_millis(200));
    let mut surplus = raw(address);
    let _ = surplus.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n");
    let (answer, waited) = read_to_close(&mut surplus);
    assert!(answer.is_empty(), "{answer}");
    assert!(waited < Duration::from_millis(900), "{waited:?}");
    // Once the header timeout has closed them, the server answers again.
    std::thread::sleep(Duration::from_millis(1500));
    drop(silent);
    assert_eq!(http.get("/healthz").status, 200);
    let metrics = String::from_utf8(http.get("/metrics").body).unwrap();
    assert!(metric_value(&metrics, "shapepose_http_connections_refused_total") >= 1.0);
}

#[test]
fn a_shutdown_ends_at_its_deadline_though_a_client_never_finishes_its_headers() {
    use std::io::Write;
    let runs = runs_with_tiny_model();
    let (server, http) = start(runs.path(), |o| {
        o.connections.header_read_timeout = Duration::from_secs(120);
        o.connections.drain_timeout = Duration::from_secs(1);
    });
    let address = http.base.trim_start_matches("http://").parse().unwrap();
    let mut hostile: Vec<_> = (0..20).map(|_| raw(address)).collect();
    for stream in &mut hostile {
        stream
            .write_all(b"POST /v1/render HTTP/1.1\r\nHost: x\r\n")
            .unwrap();
    }
    assert_eq!(http.get("/healthz").status, 200);
    let started = Instant::now();
    server.shutdown().unwrap();
    let took = started.elapsed();
    assert!(
        took < Duration::from_secs(4),
        "the shutdown took {took:?} with 20 clients holding unfinished headers"
    );
    assert!(std::net::TcpStream::connect(address).is_err());
    let (_, waited) = read_to_close(&mut hostile[0]);
    assert!(
        waited < Duration::from_secs(1),
        "still open after the shutdown"
    );
}

#[test]
fn oversized_declared_bodies_are_refused_at_once_and_trickled_bodies_get_408() {
    use std::io::Write;
    let runs = runs_with_tiny_model();
    let (_server, http) = start(runs.path(), |o| {
        o.body_timeout = Duration::from_millis(500);
    });
    let address = http.base.trim_start_matches("http://").parse().unwrap();
    let mut huge = raw(address);
    huge.write_all(
        format!("POST {ENCODE} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1000000000\r\n\r\n{{\"image\"")
            .as_bytes(),
    )
    .unwrap();
    let (answer, waited) = read_to_close(&mut huge);
    assert!(answer.starts_with("HTTP/1.1 413"), "{answer}");
    assert!(answer.contains("1000000000 bytes"), "{answer}");
    assert!(waited < Duration::from_secs(2), "{waited:?}");

    let mut trickle = raw(address);
    trickle
        .write_all(
            format!("POST {ENCODE} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{{\"ima")
                .as_bytes(),
        )
        .unwrap();
    let (answer, waited) = read_to_close(&mut trickle);
    assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
    assert!(answer.contains("request_timeout"), "{answer}");
    assert!(waited < Duration::from_secs(3), "{waited:?}");
}

#[test]
fn requests_over_the_in_flight_bound_are_shed_with_retry_after() {
    let runs = runs_with_tiny_model();
    let (_server, http) = start(runs.path(), |o| o.max_in_flight = 1);
    let view = render(&http, 1000, 30.0, 20.0);
    let long_reach = json!({"category": "can", "model": "vaesp", "instance": 1000,
        "start": {"azimuth": 0.0, "elevation": 10.0},
        "preferred": {"azimuth": 90.0, "elevation": 30.0}, "steps": 20, "candidates": 100000});
    let (reach, shed) = http.runtime.block_on(async {
        let reach = tokio::spawn(
            http.client
                .post(format!("{}/v1/reach", http.base))
                .json(&long_reach)
                .send(),
        );
        // The reach holds the one slot (the health route needs none).
        let metrics = format!("{}/metrics", http.base);
        loop {
            let text = http
                .client
                .get(&metrics)
                .send()
                .await
                .unwrap()
                .text()
                .await
                .unwrap();
            if metric_value(&text, "shapepose_http_requests_in_flight") >= 2.0 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        let shed = http
            .client
            .post(format!("{}{ENCODE}", http.base))
            .json(&json!({"image": base64(&view)}))
            .send()
            .await
            .unwrap();
        (reach.await.unwrap().unwrap(), shed)
    });
    assert_eq!(shed.status(), 503);
    assert_eq!(shed.headers()["retry-after"], "1");
    assert_eq!(reach.status(), 200);
    assert_eq!(
        http.post_json(ENCODE, &json!({"image": base64(&view)}))
            .status,
        200
    );
    let metrics = String::from_utf8(http.get("/metrics").body).unwrap();
    assert_eq!(
        metric_value(
            &metrics,
            "shapepose_http_requests_shed_total{reason=\"in_flight\"}"
        ),
        1.0
    );
}

#[test]
fn a_token_guards_every_v1_route_and_leaves_health_and_metrics_open() {
    let runs = runs_with_tiny_model();
    let token = "s3cret-token-0123456789";
    let (_server, http) = start(runs.path(), |o| {
        o.auth_token = Some(shapepose::serve::admission::AuthToken::new(token).unwrap());
    });
    for path in ["/healthz", "/readyz", "/metrics"] {
        assert_eq!(http.get(path).status, 200, "{path}");
    }
    let models = format!("{}/v1/models", http.base);
    let without = http.send(http.client.get(&models));
    without.assert_error(401, "unauthorized");
    let wrong = http.runtime.block_on(async {
        http.client
            .get(&models)
            .bearer_auth("s3cret-token-0123456780")
            .send()
            .await
            .unwrap()
    });
    assert_eq!(wrong.status(), 401);
    assert!(
        wrong.headers()["www-authenticate"]
            .to_str()
            .unwrap()
            .contains("invalid_token")
    );
    let right = http.send(http.client.get(&models).bearer_auth(token));
    assert_eq!(right.status, 200);
    // A POST route is guarded the same way, before its body is looked at.
    http.post_json(ENCODE, &json!({"image": "not even base64"}))
        .assert_error(401, "unauthorized");

    // Without a token, the same routes are open.
    let (_open, open_http) = start(runs.path(), |_| {});
    assert_eq!(open_http.get("/v1/models").status, 200);
}

#[test]
fn bad_checkpoints_are_recorded_as_failed_and_never_stop_the_start_or_other_models() {
    let runs = runs_with_tiny_model();
    // Metadata that would panic the model's constructor, naming a model not served otherwise (a
    // checkpoint shadowed by another of its model is never opened further).
    let mut checkpoint =
        shapepose::checkpoint::Checkpoint::load(&tiny_run().join("model.ckpt")).unwrap();
    checkpoint.meta.config.model.encoder_channels = vec![];
    checkpoint.meta.model = shapepose::model::ModelKind::Vae;
    std::fs::create_dir_all(runs.path().join("no-channels")).unwrap();
    checkpoint
        .save(&runs.path().join("no-channels/model.ckpt"))
        .unwrap();
    // A sparse file of 3 GiB: refused from its size, never read.
    std::fs::create_dir_all(runs.path().join("huge")).unwrap();
    std::fs::File::create(runs.path().join("huge/model.ckpt"))
        .unwrap()
        .set_len(3 << 30)
        .unwrap();
    // A run folder linked in from inside the runs folder, as a volume projection does.
    let shelf = runs.path().join("..2026_12_17");
    train(&shelf.join("gqn-run"), "gqn", 2);
    std::os::unix::fs::symlink(shelf.join("gqn-run"), runs.path().join("linked-gqn")).unwrap();

    let started = Instant::now();
    let (server, http) = start(runs.path(), |o| {
        o.reload_interval = Duration::from_secs(3600)
    });
    assert!(started.elapsed() < Duration::from_secs(30));
    let models = http.get("/v1/models").json();
    let served: Vec<&str> = models["models"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["model"].as_str().unwrap())
        .collect();
    assert_eq!(served, ["gqn", "vaesp"], "{models}");
    let metrics = String::from_utf8(http.get("/metrics").body).unwrap();
    assert_eq!(
        metric_value(&metrics, "shapepose_model_loads_total{result=\"error\"}"),
        2.0
    );
    // The linked GQN serves, within its own candidate limit (it decodes an image per candidate).
    let view = render(&http, 1000, 30.0, 20.0);
    let gqn_plan = |candidates: u32| {
        http.post_json(
            "/v1/models/can/gqn/plan",
            &json!({"image": base64(&view), "preferredImage": base64(&view), "candidates": candidates}),
        )
    };
    let message = gqn_plan(10_001).assert_error(400, "invalid_candidates");
    assert!(
        message.contains("between 1 and 10000 for a gqn"),
        "{message}"
    );
    assert_eq!(gqn_plan(64).status, 200);
    // A later refresh neither panics nor reports them again; the good models still reload.
    let summary = server.registry().refresh();
    assert!(summary.failed.is_empty(), "{summary:?}");
    std::fs::remove_file(runs.path().join("huge/model.ckpt")).unwrap();
    // Mended, it is the VAEsp it holds, and newer than the served one: it replaces it.
    checkpoint.meta.config.model.encoder_channels = vec![4, 8, 16, 32, 64, 128];
    checkpoint.meta.model = shapepose::model::ModelKind::Vaesp;
    checkpoint
        .save(&runs.path().join("no-channels/model.ckpt"))
        .unwrap();
    let summary = server.registry().refresh();
    assert_eq!(summary.failed, vec![], "{summary:?}");
    assert_eq!(
        summary.loaded,
        vec![runs.path().join("no-channels/model.ckpt")],
        "{summary:?}"
    );
}

#[test]
fn the_decode_route_draws_a_latent_and_one_views_shape_in_anothers_pose() {
    let runs = runs_with_tiny_model();
    let (_server, http) = start(runs.path(), |_| {});
    let agent = Agent::load(tiny_run(), &burn::prelude::Device::flex()).unwrap();
    let (a, b) = (
        render(&http, 1000, 30.0, 20.0),
        render(&http, 1001, 120.0, 40.0),
    );
    let encoded = |image: &[u8]| {
        let answer = http.post_json(ENCODE, &json!({"image": base64(image)}));
        assert_eq!(answer.status, 200);
        answer.json()
    };
    let (ea, eb) = (encoded(&a), encoded(&b));
    let decode = |body: Value| http.post_json("/v1/models/can/vaesp/decode", &body);
    let pose = Viewpoint::new(0.0, 30.0, 1.6).unwrap().pose();
    let drawn = |answer: Answer| {
        let body = answer.json();
        assert_eq!(answer.status, 200, "{body}");
        let png = base64::engine::general_purpose::STANDARD
            .decode(body["image"].as_str().unwrap())
            .unwrap();
        observation_from_bytes(&png).unwrap()
    };
    // The whole latent draws what the agent draws from it.
    let latent = floats(&ea["posterior"]["mean"]);
    let served = drawn(decode(json!({"latent": latent})));
    let direct = agent
        .decode(std::slice::from_ref(&latent), &[pose])
        .unwrap();
    assert!(common::mse(&served, 0, &direct, 0) < 1e-5);
    // A's shape in B's pose: the latent put together from the two encodes.
    let (shape, pose_part) = (floats(&ea["shape"]["mean"]), floats(&eb["pose"]["mean"]));
    let swapped = drawn(decode(json!({"shape": shape, "pose": pose_part})));
    let direct = agent
        .decode(&[[shape.clone(), pose_part.clone()].concat()], &[pose])
        .unwrap();
    assert!(common::mse(&swapped, 0, &direct, 0) < 1e-5);
    assert!(
        common::mse(&swapped, 0, &served, 0) > 0.0,
        "the pose part changed nothing"
    );

    decode(json!({"latent": [0.5, 1.0]})).assert_error(400, "invalid_latent");
    decode(json!({"shape": shape})).assert_error(400, "invalid_latent");
    decode(json!({"latent": latent, "shape": shape})).assert_error(400, "invalid_latent");
    let mut nan = latent.iter().map(|v| json!(v)).collect::<Vec<_>>();
    nan[0] = json!("NaN");
    let message = decode(json!({"latent": nan})).assert_error(400, "invalid_latent");
    assert!(message.contains("NaN"), "{message}");

    // Predict splits its belief as encode does.
    let predicted = http.post_json(
        "/v1/models/can/vaesp/predict",
        &json!({"image": base64(&a), "action": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]}),
    );
    let body = predicted.json();
    assert_eq!(predicted.status, 200, "{body}");
    let whole = floats(&body["belief"]["mean"]);
    let parts = [
        floats(&body["shape"]["mean"]),
        floats(&body["pose"]["mean"]),
    ]
    .concat();
    assert_eq!(whole, parts);
}

/// A view as the raw little-endian `FP32` `[1, 120, 120, 3]` (HWC) tensor the Open Inference
/// Protocol takes.
fn hwc_tensor(png: &[u8], path: &Path) {
    let planar = observation_from_bytes(png).unwrap();
    let plane = 120 * 120;
    let view = planar.view(0);
    let bytes: Vec<u8> = (0..plane)
        .flat_map(|at| (0..3).map(move |c| view[c * plane + at]))
        .flat_map(f32::to_le_bytes)
        .collect();
    std::fs::write(path, bytes).unwrap();
}

fn close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() < 1e-4, "{what}: {a:?} vs {b:?}");
    }
}

#[test]
fn tritons_own_client_speaks_the_open_inference_protocol_and_gets_the_json_apis_numbers() {
    let runs = runs_with_tiny_model();
    let (server, http) = start(runs.path(), |_| {});
    let (a, b) = (
        render(&http, 1000, 30.0, 20.0),
        render(&http, 1001, -60.0, 40.0),
    );
    let dir = tempfile::tempdir().unwrap();
    hwc_tensor(&a, &dir.path().join("a.f32"));
    hwc_tensor(&b, &dir.path().join("b.f32"));
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/clients/open_inference.py");
    let out = Command::new("python3")
        .arg(&script)
        .arg(server.address().to_string())
        .arg(dir.path().join("a.f32"))
        .arg(dir.path().join("b.f32"))
        .output()
        .expect("python3 runs (scripts/setup installs it with tritonclient[http])");
    assert!(
        out.status.success(),
        "the Triton client failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v2: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v2["live"], true);
    assert_eq!(v2["ready"], true);
    assert_eq!(v2["model_ready"], true);
    let inputs: Vec<&str> = v2["metadata"]["inputs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| i["name"].as_str().unwrap())
        .collect();
    assert_eq!(inputs, ["IMAGE", "PREFERRED_IMAGE", "CURRENT_POSE"]);

    let rows =
        |value: &Value| -> Vec<Vec<f32>> { value.as_array().unwrap().iter().map(floats).collect() };
    let encode = |png: &[u8]| {
        http.post_json(ENCODE, &json!({"image": base64(png)}))
            .json()
    };
    let (ea, eb) = (encode(&a), encode(&b));
    close(
        &rows(&v2["encode_json"]["MEAN"])[0],
        &floats(&ea["posterior"]["mean"]),
        "encode",
    );
    close(
        &rows(&v2["encode_json"]["LOG_VAR"])[0],
        &floats(&ea["posterior"]["logVar"]),
        "encode log-variance",
    );
    // Binary tensors, two images in one request.
    let binary = rows(&v2["encode_binary"]["MEAN"]);
    close(
        &binary[0],
        &floats(&ea["posterior"]["mean"]),
        "binary encode, first",
    );
    close(
        &binary[1],
        &floats(&eb["posterior"]["mean"]),
        "binary encode, second",
    );

    let action = json!([0.2, 0.0, 0.1, 0.0, 0.2588, 0.0, 0.9659]);
    let predicted = http
        .post_json(
            "/v1/models/can/vaesp/predict",
            &json!({"image": base64(&a), "action": action}),
        )
        .json();
    close(
        &rows(&v2["predict"]["MEAN"])[0],
        &floats(&predicted["belief"]["mean"]),
        "predict",
    );
    close(
        &rows(&v2["predict"]["NEXT_POSE"])[0],
        &floats(&predicted["nextPose"]),
        "next pose",
    );
    assert_eq!(
        v2["predict"]["IMAGE"].as_array().unwrap()[0]
            .as_array()
            .unwrap()
            .len(),
        120
    );

    let plan = http
        .post_json(
            "/v1/models/can/vaesp/plan",
            &json!({"image": base64(&a), "preferredImage": base64(&b), "candidates": 500, "seed": 3}),
        )
        .json();
    close(
        &rows(&v2["plan"]["ACTION"])[0],
        &floats(&plan["chosen"]["action"]),
        "plan action",
    );
    let viewpoint = &plan["chosen"]["viewpoint"];
    close(
        &rows(&v2["plan"]["VIEWPOINT"])[0],
        &[
            viewpoint["azimuth"].as_f64().unwrap() as f32,
            viewpoint["elevation"].as_f64().unwrap() as f32,
            viewpoint["radius"].as_f64().unwrap() as f32,
        ],
        "plan viewpoint",
    );
    close(
        &floats(&v2["plan"]["EFE"]),
        &[plan["chosen"]["efe"].as_f64().unwrap() as f32],
        "plan EFE",
    );

    let errors: Vec<&str> = v2["errors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e.as_str().unwrap_or("no error"))
        .collect();
    assert!(errors[0].contains("can-vaesp-encode"), "{errors:?}");
    assert!(errors[1].contains("[N, 120, 120, 3]"), "{errors:?}");
}

#[test]
fn an_idle_server_hands_the_memory_of_a_burst_back() {
    let runs = runs_with_tiny_model();
    let port = free_port();
    let mut child = Command::new(env!("CARGO_BIN_EXE_shapepose"))
        .args(["serve", "--runs", runs.path().to_str().unwrap()])
        .args(["--addr", &format!("127.0.0.1:{port}")])
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let address: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while std::net::TcpStream::connect(address).is_err() {
        assert!(Instant::now() < deadline, "the server never listened");
        std::thread::sleep(Duration::from_millis(50));
    }
    let http = Http::new(address);
    assert_eq!(http.get("/healthz").status, 200);
    let fresh = shapepose::serve::load::resident_mib_of(child.id());
    // A burst of 32 concurrent encodes of 1400² noise (6 MB decoded each, 7.8 MB bodies, under the
    // 8 MiB limit): with the trainer's allocator tuning, the server stayed at its peak.
    let png = shapepose::serve::attack::noise_png(1400).unwrap();
    let body = json!({"image": base64(&png)}).to_string();
    let answers = http.runtime.block_on(async {
        let requests = (0..32).map(|_| {
            http.client
                .post(format!("{}{ENCODE}", http.base))
                .header("content-type", "application/json")
                .body(body.clone())
        });
        concurrent_answers(requests).await
    });
    assert!(answers.iter().any(|(status, _)| *status == 200));
    let peak = shapepose::serve::load::resident_mib_of(child.id());
    // The trim runs every 10 s.
    let deadline = Instant::now() + Duration::from_secs(25);
    let idle = loop {
        let now = shapepose::serve::load::resident_mib_of(child.id());
        if now <= 2.0 * fresh || Instant::now() > deadline {
            break now;
        }
        std::thread::sleep(Duration::from_millis(500));
    };
    // SAFETY: sending a signal to a child process of this test.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    child.wait().unwrap();
    assert!(
        idle <= 2.0 * fresh,
        "{fresh:.0} MiB fresh, {peak:.0} MiB after the burst, still {idle:.0} MiB idle"
    );
}

/// Headless Chromium (Debian's, installed by scripts/setup) on `url`, with `mode` (`--dump-dom`
/// or a `--screenshot=` path); what it printed.
fn chromium(mode: &str, url: &str) -> String {
    let profile = tempfile::tempdir().unwrap();
    let out = Command::new("chromium")
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--hide-scrollbars",
            "--window-size=1280,2200",
            "--virtual-time-budget=30000",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .arg(mode)
        .arg(url)
        .output()
        .expect("chromium runs (scripts/setup installs Debian's chromium)");
    assert!(
        out.status.success(),
        "chromium failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The text of every `<span class="{class}">` in `dom`.
fn spans<'a>(dom: &'a str, class: &str) -> Vec<&'a str> {
    let open = format!("<span class=\"{class}\">");
    dom.split(&open)
        .skip(1)
        .map(|rest| rest.split('<').next().unwrap())
        .collect()
}

#[test]
fn the_page_runs_a_reach_in_a_real_browser_and_shows_the_servers_errors() {
    let runs = runs_with_tiny_model();
    let (_server, http) = start(runs.path(), |_| {});
    let page = http.get("/");
    assert_eq!(page.status, 200);
    assert_eq!(page.content_type, "text/html; charset=utf-8");
    for (path, kind) in [
        ("/page/app.js", "text/javascript; charset=utf-8"),
        ("/page/style.css", "text/css; charset=utf-8"),
    ] {
        let asset = http.get(path);
        assert_eq!(
            (asset.status, asset.content_type.as_str()),
            (200, kind),
            "{path}"
        );
    }

    let url = format!(
        "{}/?model=can/vaesp&instance=1000&start=0,10&preferred=90,30&steps=3&candidates=300&run=1&swap=1",
        http.base
    );
    let dom = chromium("--dump-dom", &url);
    for step in 1..=3 {
        assert!(
            dom.contains(&format!("data-step=\"{step}\"")),
            "no step {step}: {dom}"
        );
    }
    assert!(!dom.contains("data-step=\"4\""));
    // Each step shows the rendered, the imagined and the preferred view, as real PNGs.
    for class in ["rendered", "imagined", "goal"] {
        let images = dom
            .matches(&format!(
                "class=\"{class}\" width=\"120\" height=\"120\" src=\"data:image/png;base64,iVBOR"
            ))
            .count();
        assert_eq!(images, 3, "{class} images: {dom}");
    }
    let efe = spans(&dom, "efe");
    assert_eq!(efe.len(), 3);
    assert!(
        efe.iter()
            .all(|e| e.parse::<f32>().is_ok_and(f32::is_finite)),
        "{efe:?}"
    );
    let errors = spans(&dom, "angular-error");
    assert_eq!(errors.len(), 3);
    for error in &errors {
        let degrees: f32 = error.trim_end_matches('°').parse().unwrap();
        assert!((0.0..=180.0).contains(&degrees), "{errors:?}");
    }
    assert_eq!(spans(&dom, "seconds").len(), 3);
    // The swap grid drew four views through the decode route.
    for id in ["swap-00", "swap-01", "swap-10", "swap-11"] {
        let at = dom.find(&format!("id=\"{id}\"")).unwrap();
        let tag = &dom[dom[..at].rfind('<').unwrap()..at + dom[at..].find('>').unwrap()];
        assert!(tag.contains("src=\"data:image/png;base64,"), "{id}: {tag}");
    }
    assert!(dom.contains("id=\"error\" role=\"alert\" aria-live=\"assertive\"></p>"));

    // A screenshot, as a person sees it: the views are drawn (black backgrounds with an object
    // on them), not blank.
    let shot = tempfile::tempdir().unwrap();
    let path = shot.path().join("page.png");
    chromium(&format!("--screenshot={}", path.display()), &url);
    let screenshot = image::open(&path).unwrap().to_rgb8();
    let (mut black, mut coloured) = (0usize, 0usize);
    for p in screenshot.pixels() {
        let [r, g, b] = p.0.map(i32::from);
        if r.max(g).max(b) < 8 {
            black += 1;
        } else if (r - g).abs().max((g - b).abs()).max((r - b).abs()) > 24 {
            coloured += 1;
        }
    }
    // Eight rendered 120² views (start, preferred, and per step the rendered and the preferred one)
    // are mostly black background: at least five views' worth (the page itself has none).
    assert!(
        black > 5 * 120 * 120,
        "{black} black pixels: the views are missing"
    );
    assert!(
        coloured > 2_000,
        "{coloured} coloured pixels: the views are blank"
    );
    std::fs::copy(
        &path,
        Path::new(env!("CARGO_TARGET_TMPDIR")).join("page.png"),
    )
    .unwrap();

    // A bad input on the page shows the server's own message.
    let bad = chromium(
        "--dump-dom",
        &format!("{}/?model=can/vaesp&steps=0&run=1", http.base),
    );
    assert!(
        bad.contains("aria-live=\"assertive\">steps must be between 1 and 20, got 0</p>"),
        "{bad}"
    );
}
