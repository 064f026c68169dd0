//! What a run reports while it trains: `metrics.jsonl` in the run folder (one JSON object per
//! logged step), and a Prometheus text endpoint on `/metrics` for dashboards.

use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use serde::{Deserialize, Serialize};

use crate::telemetry::MetricsExporter;

/// The metrics of one logged step (averages over the steps since the previous record, except
/// `step` and `lambda`, which are the values at this step).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepMetrics {
    /// Optimisation steps completed.
    pub step: u64,
    /// The GECO loss `KL + λ·C`.
    pub loss: f64,
    /// Pixel MSE of the reconstructions (mean over all 3×120×120 values in `[0, 1]`).
    pub recon_mse: f64,
    /// Pixel MSE of the one-step predictions.
    pub pred_mse: f64,
    /// Total KL (`kl_prior + kl_transition`).
    pub kl: f64,
    /// KL of the posteriors to the standard-normal prior.
    pub kl_prior: f64,
    /// KL of the next posterior to the transition's belief.
    pub kl_transition: f64,
    /// The GECO multiplier after this step.
    pub lambda: f64,
    /// The constraint: mean per-image SSE minus the tolerance.
    pub constraint: f64,
    /// Optimisation steps per second.
    pub steps_per_second: f64,
    /// Share of step time spent waiting for rendered data, in `[0, 1]`.
    pub data_wait: f64,
    /// Seconds of training so far.
    pub elapsed_seconds: f64,
    /// The learning rate of this step's update (absent in records written before schedules).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learning_rate: Option<f64>,
    /// Pixel MSE of the reconstructions and one-step predictions of the fixed held-out batch
    /// (test instances), on the records of held-out evaluations only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub held_out_mse: Option<f64>,
    /// Total KL of the held-out batch, beside `held_out_mse`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub held_out_kl: Option<f64>,
    /// The VAEsp's pose disagreement (the symmetric KL between two instances' pose beliefs at one
    /// viewpoint, see [`crate::model::Objective`]), whether or not the loss weighs it; absent for
    /// the other models and in records written before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose_disagreement: Option<f64>,
    /// The VAEsp's pose contrast ([`crate::model::Objective`]), whether or not the loss weighs it;
    /// absent for the other models and in records written before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose_contrast: Option<f64>,
    /// The decoded images' mean `1 − SSIM` ([`crate::model::Objective`]), where the loss weighs
    /// it (`geco.ssim_weight`); absent otherwise and in records written before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub structural_dissimilarity: Option<f64>,
}

/// The append-only `metrics.jsonl` of a run.
pub struct MetricsLog {
    path: PathBuf,
    file: File,
}

impl MetricsLog {
    /// Opens `path` for appending. When resuming at `resume_step`, records after that step (logged
    /// after the checkpoint the run resumes from) and a torn last line are dropped first, so the
    /// curve continues without duplicates or gaps.
    pub fn open(path: &Path, resume_step: Option<u64>) -> std::io::Result<Self> {
        match resume_step {
            Some(step) if path.exists() => {
                let kept: Vec<String> = read_records(path)?
                    .into_iter()
                    .filter(|(s, _)| *s <= step)
                    .map(|(_, line)| line)
                    .collect();
                let mut text = kept.join("\n");
                if !text.is_empty() {
                    text.push('\n');
                }
                crate::checkpoint::write_atomically(path, text.as_bytes())
                    .map_err(std::io::Error::other)?;
            }
            Some(_) => {}
            None => {
                File::create(path)?;
            }
        }
        let file = OpenOptions::new().create(true).append(true).open(path)?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
        })
    }

    /// Appends one record (one line, flushed, so a kill loses at most the line being written).
    pub fn append(&mut self, metrics: &StepMetrics) -> std::io::Result<()> {
        let mut line = serde_json::to_string(metrics).expect("metrics serialise");
        line.push('\n');
        self.file.write_all(line.as_bytes())?;
        self.file.flush()
    }

    /// The file written.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// The `(step, line)` records of a `metrics.jsonl`, skipping lines that do not parse (a torn last
/// line after a kill).
pub fn read_records(path: &Path) -> std::io::Result<Vec<(u64, String)>> {
    let reader = BufReader::new(File::open(path)?);
    let mut records = Vec::new();
    for line in reader.lines() {
        let line = line?;
        if let Ok(value) = serde_json::from_str::<serde_json::Value>(&line)
            && let Some(step) = value.get("step").and_then(|s| s.as_u64())
        {
            records.push((step, line));
        }
    }
    Ok(records)
}

/// Reads every record of a `metrics.jsonl`.
pub fn read_metrics(path: &Path) -> std::io::Result<Vec<StepMetrics>> {
    Ok(read_records(path)?
        .into_iter()
        .filter_map(|(_, line)| serde_json::from_str(&line).ok())
        .collect())
}

/// The live values the Prometheus endpoint serves.
#[derive(Debug, Clone, Default)]
pub struct LiveMetrics {
    /// `category` and `model` labels.
    pub labels: String,
    /// Target step of the run.
    pub target_steps: u64,
    /// The latest record.
    pub latest: Option<StepMetrics>,
    /// Optimisation steps run by this process.
    pub steps_total: u64,
    /// Images rendered by this process.
    pub rendered_images_total: u64,
    /// Seconds this process waited for data.
    pub data_wait_seconds_total: f64,
    /// Checkpoints written by this process.
    pub checkpoints_total: u64,
    /// The latest held-out evaluation: its step and pixel MSE.
    pub held_out: Option<(u64, f64)>,
}

impl LiveMetrics {
    /// The Prometheus text exposition (format 0.0.4).
    pub fn render(&self) -> String {
        let l = &self.labels;
        let mut out = String::new();
        let mut metric = |name: &str, kind: &str, help: &str, value: f64| {
            out.push_str(&format!(
                "# HELP shapepose_train_{name} {help}\n# TYPE shapepose_train_{name} {kind}\nshapepose_train_{name}{{{l}}} {value}\n"
            ));
        };
        metric(
            "target_steps",
            "gauge",
            "Steps the run trains for.",
            self.target_steps as f64,
        );
        metric(
            "steps_total",
            "counter",
            "Optimisation steps run by this process.",
            self.steps_total as f64,
        );
        metric(
            "rendered_images_total",
            "counter",
            "Training images rendered by this process.",
            self.rendered_images_total as f64,
        );
        metric(
            "data_wait_seconds_total",
            "counter",
            "Seconds the optimiser waited for rendered data.",
            self.data_wait_seconds_total,
        );
        metric(
            "checkpoints_total",
            "counter",
            "Checkpoints written by this process.",
            self.checkpoints_total as f64,
        );
        if let Some(m) = &self.latest {
            metric(
                "step",
                "gauge",
                "Optimisation steps completed.",
                m.step as f64,
            );
            metric(
                "loss",
                "gauge",
                "GECO loss at the last logged step.",
                m.loss,
            );
            metric(
                "recon_mse",
                "gauge",
                "Pixel MSE of the reconstructions.",
                m.recon_mse,
            );
            metric(
                "pred_mse",
                "gauge",
                "Pixel MSE of the one-step predictions.",
                m.pred_mse,
            );
            metric("kl", "gauge", "Total KL term.", m.kl);
            metric("lambda", "gauge", "GECO Lagrange multiplier.", m.lambda);
            metric(
                "constraint",
                "gauge",
                "Mean per-image SSE minus the tolerance.",
                m.constraint,
            );
            metric(
                "steps_per_second",
                "gauge",
                "Optimisation steps per second.",
                m.steps_per_second,
            );
            metric(
                "data_wait_ratio",
                "gauge",
                "Share of step time spent waiting for data.",
                m.data_wait,
            );
            if let Some(rate) = m.learning_rate {
                metric(
                    "learning_rate",
                    "gauge",
                    "Learning rate of the last logged step.",
                    rate,
                );
            }
        }
        if let Some((step, mse)) = self.held_out {
            metric(
                "held_out_mse",
                "gauge",
                "Pixel MSE of the held-out batch (test instances) at its last evaluation.",
                mse,
            );
            metric(
                "held_out_step",
                "gauge",
                "Step of the last held-out evaluation.",
                step as f64,
            );
        }
        out
    }
}

/// Serves `live` as Prometheus text on `GET /metrics` (with the build info), on the same
/// axum/tokio stack as the server: [`MetricsExporter`].
pub fn start_exporter(
    address: SocketAddr,
    live: Arc<Mutex<LiveMetrics>>,
) -> std::io::Result<MetricsExporter> {
    MetricsExporter::start(
        address,
        Arc::new(move || live.lock().map(|m| m.render()).unwrap_or_default()),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(step: u64) -> StepMetrics {
        StepMetrics {
            step,
            loss: 1.0,
            recon_mse: 0.01,
            pred_mse: 0.02,
            kl: 3.0,
            kl_prior: 2.0,
            kl_transition: 1.0,
            lambda: 1.5,
            constraint: -4.0,
            steps_per_second: 2.0,
            data_wait: 0.01,
            elapsed_seconds: step as f64,
            learning_rate: Some(1e-3),
            held_out_mse: None,
            held_out_kl: None,
            pose_disagreement: None,
            pose_contrast: None,
            structural_dissimilarity: None,
        }
    }

    #[test]
    fn resume_drops_records_after_the_checkpoint_and_torn_lines() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.jsonl");
        let mut log = MetricsLog::open(&path, None).unwrap();
        for step in [10, 20, 30] {
            log.append(&record(step)).unwrap();
        }
        drop(log);
        let mut file = OpenOptions::new().append(true).open(&path).unwrap();
        file.write_all(b"{\"step\": 40, \"lo").unwrap();
        drop(file);
        let mut log = MetricsLog::open(&path, Some(20)).unwrap();
        log.append(&record(30)).unwrap();
        let steps: Vec<u64> = read_metrics(&path)
            .unwrap()
            .iter()
            .map(|m| m.step)
            .collect();
        assert_eq!(steps, vec![10, 20, 30]);
    }

    #[test]
    fn prometheus_endpoint_serves_the_latest_values() {
        let live = Arc::new(Mutex::new(LiveMetrics {
            labels: "category=\"can\",model=\"vae\"".into(),
            target_steps: 100,
            ..LiveMetrics::default()
        }));
        live.lock().unwrap().latest = Some(record(20));
        live.lock().unwrap().held_out = Some((20, 0.0125));
        let server = start_exporter("127.0.0.1:0".parse().unwrap(), live).unwrap();
        let get = |path: &str| {
            use std::io::Read;
            let mut stream = std::net::TcpStream::connect(server.address()).unwrap();
            write!(
                stream,
                "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
            )
            .unwrap();
            let mut response = String::new();
            stream.read_to_string(&mut response).unwrap();
            response
        };
        let response = get("/metrics");
        assert!(response.starts_with("HTTP/1.1 200"), "{response}");
        assert!(
            response.contains("shapepose_train_step{category=\"can\",model=\"vae\"} 20\n"),
            "{response}"
        );
        assert!(response.contains("# TYPE shapepose_train_steps_total counter"));
        assert!(
            response.contains("shapepose_build_info{component=\"trainer\""),
            "{response}"
        );
        for line in [
            "shapepose_train_held_out_mse{category=\"can\",model=\"vae\"} 0.0125\n",
            "shapepose_train_learning_rate{category=\"can\",model=\"vae\"} 0.001\n",
        ] {
            assert!(response.contains(line), "{line} not in {response}");
        }
        assert!(get("/other").starts_with("HTTP/1.1 404"));
    }
}
