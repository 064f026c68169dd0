//! Checkpoints, between the trainer that writes them and the agent, evaluation and service that
//! load their models: model weights, optimiser state, GECO state, step, RNG state and the resolved
//! config in one file, written atomically (a temporary file, flushed to disk, then renamed over the
//! old one), so the latest checkpoint is never half written whenever the process dies.
//!
//! Layout: the magic line `SHAPEPOSE-CHECKPOINT 1\n`, then three sections, each a little-endian
//! `u64` length and its bytes: metadata (JSON), model record (burnpack), optimiser record
//! (burnpack; empty in shipped weights, which carry no optimiser state).

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use burn::prelude::*;
use burn::store::ModuleRecord;
use burn::tensor::Bytes;
use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;
use crate::model::geco::Geco;
use crate::model::{GenerativeModel, ModelKind};

const MAGIC: &[u8] = b"SHAPEPOSE-CHECKPOINT 1\n";

/// File names inside a run folder.
pub mod files {
    /// The latest checkpoint (model, optimiser, GECO, step, RNG, config).
    pub const CHECKPOINT: &str = "checkpoint.ckpt";
    /// Final weights without optimiser state: what `models/` ships.
    pub const MODEL: &str = "model.ckpt";
    /// The resolved configuration.
    pub const CONFIG: &str = "config.toml";
    /// One JSON object per logged step.
    pub const METRICS: &str = "metrics.jsonl";
    /// The final metrics and run summary.
    pub const SUMMARY: &str = "summary.json";
    /// Inputs, reconstructions and one-step predictions on test instances.
    pub const RECON: &str = "recon.png";
    /// Loss terms and multiplier over steps.
    pub const CURVES: &str = "curves.png";
    /// Weights (without optimiser state) of the step with the lowest held-out error so far.
    pub const BEST: &str = "best.ckpt";
}

/// The largest checkpoint file read (256 MiB): the models here are a few MB with their
/// optimiser state, so a larger file is not one of them, and reading it whole (a sparse file of
/// gigabytes, say) would take that much memory.
pub const MAX_CHECKPOINT_BYTES: u64 = 256 << 20;

/// A checkpoint that cannot be read or written.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// File system error.
    #[error("cannot {action} {path}: {cause}")]
    Io {
        /// What failed: `read` or `write`.
        action: &'static str,
        /// The file.
        path: String,
        /// The I/O error (part of the message, so not also reported as a source).
        cause: std::io::Error,
    },
    /// Not a checkpoint, or truncated or corrupt.
    #[error("checkpoint {path} is not a valid shapepose checkpoint: {problem}")]
    Format {
        /// The file.
        path: String,
        /// What is wrong.
        problem: String,
    },
}

/// Everything in a checkpoint besides the tensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// Which model the weights belong to.
    pub model: ModelKind,
    /// Optimisation steps completed.
    pub step: u64,
    /// The resolved configuration of the run.
    pub config: TrainConfig,
    /// The GECO multiplier's state.
    pub geco: Geco,
    /// The RNG state: every random draw of step `s` comes from streams seeded by
    /// (`config.seed`, `s`), so the seed and the next step are the whole state.
    pub rng: RngState,
    /// Trainable parameters.
    pub parameters: usize,
    /// Seconds of training so far, over all resumptions.
    pub train_seconds: f64,
    /// The last logged metrics, if any.
    pub last_metrics: Option<serde_json::Value>,
    /// The lowest held-out error so far and its step (absent before held-out evaluation existed).
    #[serde(default)]
    pub best_held_out: Option<BestHeldOut>,
    /// The transition refit these weights had after their joint training, if any (absent from
    /// older files; see [`crate::train::refit`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refit: Option<RefitRecord>,
}

/// How a model's belief transition was fitted to its frozen encoder ([`crate::train::refit`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RefitRecord {
    /// Optimisation steps of the refit (those it took, where a signal stopped it).
    pub steps: u64,
    /// The steps it was to take, where a signal stopped it before them (absent: it took them
    /// all, and from older files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub planned_steps: Option<u64>,
    /// Samples (view pairs) per step.
    pub batch_size: usize,
    /// Peak learning rate, of a cosine decay to zero over the planned steps.
    pub learning_rate: f64,
    /// The transition KL (nats) on the refit's held-out pairs before the refit (the jointly
    /// trained transition's).
    pub held_out_kl_before: f64,
    /// The belief transition's after it.
    pub held_out_kl_after: f64,
    /// Seconds the refit took.
    pub seconds: f64,
}

/// The best held-out evaluation of a run so far, kept in its checkpoints.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BestHeldOut {
    /// The step it was measured at (`best.ckpt` holds the weights of that step).
    pub step: u64,
    /// Its pixel MSE.
    pub mse: f64,
}

/// The random state of a run at a step boundary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    /// The run's seed.
    pub seed: u64,
    /// The step whose batch and noise are drawn next.
    pub next_step: u64,
}

/// A checkpoint in memory.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// Metadata.
    pub meta: CheckpointMeta,
    /// The model record, burnpack bytes.
    pub model: Vec<u8>,
    /// The optimiser record, burnpack bytes (empty when not kept).
    pub optimizer: Vec<u8>,
}

impl Checkpoint {
    /// Writes the checkpoint to `path` atomically.
    pub fn save(&self, path: &Path) -> Result<(), CheckpointError> {
        let meta = serde_json::to_vec(&self.meta).expect("checkpoint metadata serialises");
        let mut bytes = Vec::with_capacity(
            MAGIC.len() + 24 + meta.len() + self.model.len() + self.optimizer.len(),
        );
        bytes.extend_from_slice(MAGIC);
        for section in [&meta[..], &self.model, &self.optimizer] {
            bytes.extend_from_slice(&(section.len() as u64).to_le_bytes());
            bytes.extend_from_slice(section);
        }
        write_atomically(path, &bytes)
    }

    /// Reads a checkpoint, checking its structure; a file over [`MAX_CHECKPOINT_BYTES`] is
    /// refused before it is read.
    pub fn load(path: &Path) -> Result<Self, CheckpointError> {
        let format = |problem: &str| CheckpointError::Format {
            path: path.display().to_string(),
            problem: problem.to_string(),
        };
        let len = fs::metadata(path)
            .map_err(|cause| io_error("read", path, cause))?
            .len();
        if len > MAX_CHECKPOINT_BYTES {
            return Err(format(&format!(
                "the file is {len} bytes; a checkpoint is at most {MAX_CHECKPOINT_BYTES} (the largest model's weights and optimiser state are a few MB)"
            )));
        }
        let bytes = fs::read(path).map_err(|cause| io_error("read", path, cause))?;
        let mut rest = bytes
            .strip_prefix(MAGIC)
            .ok_or_else(|| format("missing the SHAPEPOSE-CHECKPOINT header"))?;
        let mut sections = Vec::with_capacity(3);
        for name in ["metadata", "model", "optimiser"] {
            if rest.len() < 8 {
                return Err(format(&format!("truncated before the {name} section")));
            }
            let (len, tail) = rest.split_at(8);
            let len = u64::from_le_bytes(len.try_into().expect("8 bytes")) as usize;
            if tail.len() < len {
                return Err(format(&format!("the {name} section is truncated")));
            }
            let (section, tail) = tail.split_at(len);
            sections.push(section.to_vec());
            rest = tail;
        }
        if !rest.is_empty() {
            return Err(format("trailing bytes after the last section"));
        }
        let optimizer = sections.pop().expect("three sections");
        let model = sections.pop().expect("three sections");
        let meta =
            serde_json::from_slice(&sections[0]).map_err(|e| format(&format!("metadata: {e}")))?;
        Ok(Self {
            meta,
            model,
            optimizer,
        })
    }
}

fn io_error(action: &'static str, path: &Path, cause: std::io::Error) -> CheckpointError {
    CheckpointError::Io {
        action,
        path: path.display().to_string(),
        cause,
    }
}

/// Writes `bytes` to `path` through a temporary file in the same folder: flushed to disk, then
/// renamed over `path` (atomic on POSIX file systems), then the folder entry flushed.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let tmp = temporary_path(path);
    let result = (|| {
        let mut file = File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        drop(file);
        fs::rename(&tmp, path)?;
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            // Persist the rename itself; not every platform can open a directory, which is fine.
            if let Ok(dir) = File::open(dir) {
                let _ = dir.sync_all();
            }
        }
        Ok(())
    })();
    result.map_err(|cause| {
        let _ = fs::remove_file(&tmp);
        io_error("write", path, cause)
    })
}

fn temporary_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".tmp");
    path.with_file_name(name)
}

/// The checkpoint `path` names: `path` itself if it is a file, else the first of `names` inside
/// the folder `path`; an error that says which when there is none.
pub fn find_checkpoint(path: &Path, names: [&str; 2]) -> anyhow::Result<PathBuf> {
    if path.is_file() {
        return Ok(path.to_path_buf());
    }
    if !path.exists() {
        anyhow::bail!(
            "{} does not exist; expected a run folder or a checkpoint file",
            path.display()
        );
    }
    names
        .iter()
        .map(|name| path.join(name))
        .find(|p| p.is_file())
        .ok_or_else(|| {
            anyhow::anyhow!(
                "{} holds no {} or {}; expected a run folder written by `shapepose train` or a \
                 shipped model folder",
                path.display(),
                names[0],
                names[1]
            )
        })
}

/// Loads a model from a checkpoint file (`checkpoint.ckpt` or `model.ckpt`) onto `device`.
pub fn load_model<M: GenerativeModel>(
    path: &Path,
    device: &Device,
) -> anyhow::Result<(M, CheckpointMeta)> {
    model_from_checkpoint(Checkpoint::load(path)?, path, device)
}

/// The model of kind `M` held by `checkpoint` (read from `path`, named in errors) on `device`,
/// with the checkpoint's metadata; an error when it holds another kind, its configuration is not
/// valid or its weights do not fit.
pub fn model_from_checkpoint<M: GenerativeModel>(
    checkpoint: Checkpoint,
    path: &Path,
    device: &Device,
) -> anyhow::Result<(M, CheckpointMeta)> {
    if checkpoint.meta.model != M::KIND {
        bail!(
            "{} holds a {} model, not {}",
            path.display(),
            checkpoint.meta.model,
            M::KIND
        );
    }
    // A checkpoint's configuration is checked like a configuration file: the constructors assume
    // valid sizes (six encoder channels, a positive latent), and a hand-edited or corrupt
    // metadata section must be an error, not a panic.
    checkpoint
        .meta
        .config
        .validate()
        .with_context(|| format!("the configuration in {} is not valid", path.display()))?;
    // A refitted model carries a belief transition beside the joint one: the record has its
    // weights, so the module must have the slot before they are applied.
    let mut model = M::init(&checkpoint.meta.config.model, device);
    if checkpoint.meta.refit.is_some() {
        model = model.with_belief_transition();
    }
    let model = model
        .try_load_record(ModuleRecord::from_bytes(Bytes::from_bytes_vec(
            checkpoint.model,
        ))?)
        .with_context(|| format!("the weights in {} do not fit the model", path.display()))?;
    Ok((model, checkpoint.meta))
}

/// Checkpoint files for tests that need a run folder without training one.
#[cfg(test)]
pub(crate) mod test_support {
    use super::*;

    /// Writes to `path` a checkpoint of an untrained `kind` model with `config`, at `step`, holding
    /// metadata only (no weights): enough for what reads a checkpoint's metadata.
    pub(crate) fn save_metadata_only(path: &Path, kind: ModelKind, config: TrainConfig, step: u64) {
        let device = burn::prelude::Device::flex();
        let agent = crate::agent::Agent::untrained(kind, config, 0, &device);
        Checkpoint {
            meta: CheckpointMeta {
                step,
                ..agent.meta().clone()
            },
            model: Vec::new(),
            optimizer: Vec::new(),
        }
        .save(path)
        .unwrap();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::procedural::Category;

    fn checkpoint() -> Checkpoint {
        let config = TrainConfig::for_category(Category::Bowl);
        Checkpoint {
            meta: CheckpointMeta {
                model: ModelKind::Vaesp,
                step: 42,
                geco: Geco::new(&config.geco),
                rng: RngState {
                    seed: 3,
                    next_step: 42,
                },
                config,
                parameters: 10,
                train_seconds: 1.5,
                last_metrics: None,
                best_held_out: Some(BestHeldOut { step: 7, mse: 0.25 }),
                refit: None,
            },
            model: vec![1, 2, 3],
            optimizer: vec![4, 5],
        }
    }

    #[test]
    fn round_trip_and_no_temporary_left() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("checkpoint.ckpt");
        checkpoint().save(&path).unwrap();
        let back = Checkpoint::load(&path).unwrap();
        assert_eq!(back.meta, checkpoint().meta);
        assert_eq!((back.model, back.optimizer), (vec![1, 2, 3], vec![4, 5]));
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn truncated_or_foreign_files_are_refused_with_a_reason() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.ckpt");
        checkpoint().save(&path).unwrap();
        let bytes = fs::read(&path).unwrap();
        fs::write(&path, &bytes[..bytes.len() - 1]).unwrap();
        let err = Checkpoint::load(&path).unwrap_err().to_string();
        assert!(err.contains("truncated"), "{err}");
        fs::write(&path, b"PK\x03\x04 a zip file").unwrap();
        let err = Checkpoint::load(&path).unwrap_err().to_string();
        assert!(err.contains("header"), "{err}");
    }
}
