//! `shapepose bench serve`: the server under load on loopback, with a real HTTP client.
//!
//! It starts the server in this process (port 0) over a runs folder, renders two views through
//! `/v1/render` to use as observation and preferred image, then measures with `clients`
//! concurrent connections:
//! 1. `encode` throughput and latency, once with batching off (`--max-batch 1`) and once on;
//! 2. `plan` over 10,000 candidates, with one client and with all of them;
//! 3. a mixed run of every endpoint with 10% malformed requests: the answers by status, and the
//!    process's resident memory after the first thousand requests and at the end.

use std::collections::BTreeMap;
use std::fmt;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, ensure};
use base64::Engine;
use serde_json::json;
use tokio::sync::Mutex;

use super::worker::WorkerSettings;
use super::{ServeOptions, Server};
use crate::mesh::procedural::Category;
use crate::model::ModelKind;

/// What `bench serve` runs (its command-line arguments).
#[derive(Debug, Clone, clap::Args)]
pub struct LoadOptions {
    /// Runs folder served.
    #[arg(long, default_value = "models")]
    pub runs: PathBuf,
    /// Category of the model under load.
    #[arg(long, default_value = "can")]
    pub category: Category,
    /// The model under load.
    #[arg(long, default_value = "vaesp")]
    pub model: ModelKind,
    /// Concurrent clients.
    #[arg(long, default_value_t = 32)]
    pub clients: usize,
    /// Encode requests per measurement.
    #[arg(long, default_value_t = 10_000)]
    pub encode_requests: usize,
    /// Plan requests (10,000 candidates each) per measurement.
    #[arg(long, default_value_t = 64)]
    pub plan_requests: usize,
    /// Requests of the mixed run (10% malformed).
    #[arg(long, default_value_t = 10_000)]
    pub mixed_requests: usize,
}

/// The measured figures, printed one per line.
#[derive(Debug, Clone, Default)]
pub struct LoadReport {
    lines: Vec<String>,
}

impl fmt::Display for LoadReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for line in &self.lines {
            writeln!(f, "{line}")?;
        }
        Ok(())
    }
}

/// Latencies and statuses of one measurement.
#[derive(Debug, Default)]
struct Stats {
    latencies: Vec<f64>,
    statuses: BTreeMap<u16, usize>,
    failures: usize,
    seconds: f64,
}

impl Stats {
    fn quantile(&self, q: f64) -> f64 {
        let mut sorted = self.latencies.clone();
        sorted.sort_by(f64::total_cmp);
        if sorted.is_empty() {
            return f64::NAN;
        }
        let index = ((sorted.len() as f64 - 1.0) * q).round() as usize;
        sorted[index]
    }

    fn summary(&self, what: &str) -> String {
        format!(
            "{what}: {} requests in {:.2} s = {:.0} requests/s; latency p50 {:.1} ms, p99 {:.1} ms; statuses {:?}{}",
            self.latencies.len(),
            self.seconds,
            self.latencies.len() as f64 / self.seconds,
            self.quantile(0.5) * 1e3,
            self.quantile(0.99) * 1e3,
            self.statuses,
            if self.failures > 0 {
                format!("; {} connection failures", self.failures)
            } else {
                String::new()
            }
        )
    }
}

/// One request of a load: method, path, content type and body.
#[derive(Debug, Clone)]
struct Call {
    path: String,
    body: Option<(&'static str, Vec<u8>)>,
}

impl Call {
    fn get(path: &str) -> Self {
        Self {
            path: path.to_string(),
            body: None,
        }
    }

    fn json(path: &str, value: serde_json::Value) -> Self {
        Self {
            path: path.to_string(),
            body: Some(("application/json", value.to_string().into_bytes())),
        }
    }
}

/// Sends `total` calls (`make(i)` is call `i`) from `clients` concurrent tasks.
async fn hammer(
    client: &reqwest::Client,
    base: &str,
    clients: usize,
    total: usize,
    make: impl Fn(usize) -> Call + Send + Sync + 'static,
) -> Stats {
    let next = Arc::new(AtomicUsize::new(0));
    let stats = Arc::new(Mutex::new(Stats::default()));
    let make = Arc::new(make);
    let started = Instant::now();
    let mut tasks = Vec::new();
    for _ in 0..clients.max(1) {
        let (client, next, stats, make, base) = (
            client.clone(),
            next.clone(),
            stats.clone(),
            make.clone(),
            base.to_string(),
        );
        tasks.push(tokio::spawn(async move {
            loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= total {
                    break;
                }
                let call = make(i);
                let url = format!("{base}{}", call.path);
                let request = match call.body {
                    Some((content_type, body)) => client
                        .post(&url)
                        .header(reqwest::header::CONTENT_TYPE, content_type)
                        .body(body),
                    None => client.get(&url),
                };
                let sent = Instant::now();
                let outcome = match request.send().await {
                    Ok(response) => {
                        let status = response.status().as_u16();
                        response.bytes().await.map(|_| status).ok()
                    }
                    Err(_) => None,
                };
                let seconds = sent.elapsed().as_secs_f64();
                let mut stats = stats.lock().await;
                match outcome {
                    Some(status) => {
                        stats.latencies.push(seconds);
                        *stats.statuses.entry(status).or_default() += 1;
                    }
                    None => stats.failures += 1,
                }
            }
        }));
    }
    for task in tasks {
        let _ = task.await;
    }
    let mut stats = Arc::try_unwrap(stats)
        .map(Mutex::into_inner)
        .unwrap_or_default();
    stats.seconds = started.elapsed().as_secs_f64();
    stats
}

/// The resident memory of this process, in MiB (Linux; `NaN` elsewhere).
fn resident_mib() -> f64 {
    resident_mib_of(std::process::id())
}

/// The resident memory of process `pid`, in MiB (Linux's `/proc`; `NaN` elsewhere).
pub fn resident_mib_of(pid: u32) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|status| {
            status
                .lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// Runs the measurements and returns the figures.
pub fn run(options: &LoadOptions) -> Result<LoadReport> {
    ensure!(options.clients >= 1, "--clients must be at least 1");
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(options.clients)
        .timeout(Duration::from_secs(120))
        .build()?;
    let mut report = LoadReport::default();
    let model_path = format!(
        "/v1/models/{}/{}",
        options.category.name(),
        options.model.name()
    );
    let mut images: Option<(Vec<u8>, Vec<u8>)> = None;
    for max_batch in [1, WorkerSettings::default().max_batch] {
        let server = start(options, max_batch)?;
        let base = format!("http://{}", server.address());
        let (observation, preferred) = match &images {
            Some(pair) => pair.clone(),
            None => {
                let pair = runtime.block_on(render_pair(&client, &base, options.category))?;
                images = Some(pair.clone());
                pair
            }
        };
        let encode = encode_call(&model_path, &observation);
        let stats = runtime.block_on(hammer(
            &client,
            &base,
            options.clients,
            options.encode_requests,
            move |_| encode.clone(),
        ));
        let name = format!("{}-{}", options.category.name(), options.model);
        let batch = runtime.block_on(mean_batch(&client, &base, &name))?;
        report.lines.push(stats.summary(&format!(
            "encode, {} clients, max batch {max_batch} (mean batch {batch:.1})",
            options.clients
        )));
        if max_batch > 1 {
            let plan = plan_call(&model_path, &observation, &preferred, 10_000);
            for clients in [1, options.clients] {
                let plan = plan.clone();
                let stats = runtime.block_on(hammer(
                    &client,
                    &base,
                    clients,
                    options.plan_requests,
                    move |_| plan.clone(),
                ));
                report
                    .lines
                    .push(stats.summary(&format!("plan 10,000 candidates, {clients} clients")));
            }
            let (first, rest) = (
                options.mixed_requests.min(1000),
                options.mixed_requests.saturating_sub(1000),
            );
            let calls = mixed_calls(&model_path, options.category, &observation, &preferred);
            let calls = Arc::new(calls);
            let make = |offset: usize| {
                let calls = calls.clone();
                move |i: usize| calls[(i + offset) % calls.len()].clone()
            };
            let mut stats =
                runtime.block_on(hammer(&client, &base, options.clients, first, make(0)));
            let after_first = resident_mib();
            let tail = runtime.block_on(hammer(&client, &base, options.clients, rest, make(first)));
            let at_end = resident_mib();
            stats.latencies.extend(tail.latencies);
            for (status, count) in tail.statuses {
                *stats.statuses.entry(status).or_default() += count;
            }
            stats.failures += tail.failures;
            stats.seconds += tail.seconds;
            let server_errors: usize = stats
                .statuses
                .iter()
                .filter(|(s, _)| **s >= 500)
                .map(|(_, n)| n)
                .sum();
            report.lines.push(stats.summary(&format!(
                "mixed (10% malformed), {} clients",
                options.clients
            )));
            report.lines.push(format!(
                "mixed: {server_errors} answers 5xx; resident memory {after_first:.0} MiB after {first} requests, {at_end:.0} MiB after {} ({:+.1}%)",
                options.mixed_requests,
                (at_end / after_first - 1.0) * 100.0
            ));
        }
        server.shutdown()?;
    }
    Ok(report)
}

fn start(options: &LoadOptions, max_batch: usize) -> Result<Server> {
    let server = Server::start(ServeOptions {
        runs: options.runs.clone(),
        address: "127.0.0.1:0".parse().expect("a valid address"),
        workers: WorkerSettings {
            max_batch,
            ..WorkerSettings::default()
        },
        ..ServeOptions::default()
    })?;
    ensure!(
        server
            .registry()
            .get(options.category, options.model)
            .is_some(),
        "no {} {} checkpoint under {}",
        options.category.name(),
        options.model,
        options.runs.display()
    );
    Ok(server)
}

/// Two views of the category's first test instance, as PNG bytes: an observation and a
/// preferred view.
async fn render_pair(
    client: &reqwest::Client,
    base: &str,
    category: Category,
) -> Result<(Vec<u8>, Vec<u8>)> {
    let instance = crate::mesh::procedural::Split::Test.instance_ids().start;
    let mut views = Vec::new();
    for (azimuth, elevation) in [(30.0, 20.0), (-60.0, 40.0)] {
        let response = client
            .post(format!("{base}/v1/render"))
            .json(&json!({
                "category": category.name(), "instance": instance,
                "azimuth": azimuth, "elevation": elevation,
            }))
            .send()
            .await?;
        ensure!(
            response.status().is_success(),
            "render answered {}",
            response.status()
        );
        views.push(response.bytes().await?.to_vec());
    }
    let preferred = views.pop().context("two views")?;
    Ok((views.pop().context("two views")?, preferred))
}

/// The mean number of requests per model call of `name` so far, from the server's own metrics.
async fn mean_batch(client: &reqwest::Client, base: &str, name: &str) -> Result<f64> {
    let text = client
        .get(format!("{base}/metrics"))
        .send()
        .await?
        .text()
        .await?;
    let value = |series: &str| {
        crate::telemetry::sample(&text, series)
            .with_context(|| format!("{series} is not in the server's metrics"))
    };
    let labels = format!("{{model=\"{name}\"}}");
    Ok(value(&format!("shapepose_batch_size_sum{labels}"))?
        / value(&format!("shapepose_batch_size_count{labels}"))?)
}

fn base64(bytes: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

fn encode_call(model_path: &str, image: &[u8]) -> Call {
    Call::json(
        &format!("{model_path}/encode"),
        json!({ "image": base64(image) }),
    )
}

fn plan_call(model_path: &str, image: &[u8], preferred: &[u8], candidates: u32) -> Call {
    Call::json(
        &format!("{model_path}/plan"),
        json!({ "image": base64(image), "preferredImage": base64(preferred), "candidates": candidates }),
    )
}

/// Twenty calls that the mixed run cycles through: two malformed (10%), the rest every endpoint.
fn mixed_calls(model_path: &str, category: Category, image: &[u8], preferred: &[u8]) -> Vec<Call> {
    use prost::Message;
    let action = [0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    let predict = Call::json(
        &format!("{model_path}/predict"),
        json!({ "image": base64(image), "action": action }),
    );
    let protobuf_encode = Call {
        path: format!("{model_path}/encode"),
        body: Some((
            super::body::PROTOBUF,
            super::proto::EncodeRequest {
                image: image.to_vec(),
            }
            .encode_to_vec(),
        )),
    };
    let mut calls = vec![
        Call::json(
            &format!("{model_path}/encode"),
            json!({ "image": base64(b"this is not an image") }),
        ),
        Call::json(
            &format!("{model_path}/predict"),
            json!({ "image": base64(image), "action": [0.1, 0.0, 0.0] }),
        ),
    ];
    calls.extend(std::iter::repeat_n(encode_call(model_path, image), 10));
    calls.extend(std::iter::repeat_n(predict, 3));
    calls.extend(std::iter::repeat_n(
        plan_call(model_path, image, preferred, 1000),
        2,
    ));
    calls.push(Call::json(
        "/v1/render",
        json!({ "category": category.name(), "instance": 3, "azimuth": 10.0, "elevation": 15.0 }),
    ));
    calls.push(Call::get("/v1/models"));
    calls.push(protobuf_encode);
    calls
}
