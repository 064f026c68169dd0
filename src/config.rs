//! Training configuration: one TOML file per category (`config/<category>.toml`) holding every
//! hyper-parameter of a run, validated before anything starts.
//!
//! Unknown keys are refused by serde (`deny_unknown_fields`), and every out-of-range value is
//! reported with the dotted name of its key (`geco.tolerance`, `data.elevation`, …), so a typo
//! never silently falls back to a default.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::camera::{MAX_ABS_ELEVATION_DEG, MAX_RADIUS, NEAR_PLANE, ViewpointRanges};
use crate::mesh::library::{MeshFiles, MeshSelection};
use crate::mesh::procedural::Category;
use crate::model::ImageError;

/// The most instance ids `data.train_instances` or `data.test_instances` may span: the trainer
/// builds and uploads every training mesh before its first step (a few thousand triangles each),
/// so a range of a billion ids would exhaust memory long before it trained.
pub const MAX_INSTANCES: u64 = 100_000;

/// A configuration that cannot be used, naming the key at fault.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {cause}")]
    Read {
        /// The file.
        path: String,
        /// The I/O error (part of the message, so not also reported as a source).
        cause: std::io::Error,
    },
    /// The TOML is malformed, has an unknown key or a value of the wrong type.
    #[error("invalid config {path}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// The parser's message, which names the key.
        message: String,
    },
    /// A value is out of its range.
    #[error("config key `{key}` {problem}")]
    Invalid {
        /// Dotted key name, e.g. `geco.tolerance`.
        key: &'static str,
        /// What is wrong and what is expected.
        problem: String,
    },
}

/// Every hyper-parameter of a training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Object category trained on.
    pub category: Category,
    /// Seed of every random choice: weights, instances, viewpoints and latent noise.
    pub seed: u64,
    /// Model sizes.
    pub model: ModelConfig,
    /// The GECO constraint on the reconstruction error.
    pub geco: GecoConfig,
    /// Optimisation schedule.
    pub train: ScheduleConfig,
    /// Where the training views come from.
    pub data: DataConfig,
}

/// Sizes of the three models (the paper's values by default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Latent size of the VAE and the GQN (24 in the paper).
    pub latent_dim: usize,
    /// Shape latent size of the VAEsp (16).
    pub shape_dim: usize,
    /// Pose latent size of the VAEsp (8).
    pub pose_dim: usize,
    /// Output channels of the six stride-2 encoder convolutions (4, 8, 16, 32, 64, 128); the decoder
    /// mirrors them.
    pub encoder_channels: Vec<usize>,
    /// Hidden widths of the transition MLP (64, 128, 128).
    pub transition_hidden: Vec<usize>,
    /// Width of the GQN's latent-and-viewpoint layer (128).
    pub gqn_hidden: usize,
    /// Negative slope of the LeakyReLU activations.
    pub leaky_slope: f64,
}

/// GECO (Rezende & Viola 2018): the reconstruction error is held under `tolerance` by a Lagrange
/// multiplier λ on the constraint `SSE − tolerance`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GecoConfig {
    /// Tolerated sum of squared errors per 3×120×120 image in `[0, 1]`.
    pub tolerance: f64,
    /// Initial multiplier.
    pub lambda_init: f64,
    /// Lower bound of the multiplier.
    pub lambda_min: f64,
    /// Upper bound of the multiplier.
    pub lambda_max: f64,
    /// Multiplicative update rate: `λ ← λ·exp(rate · C̄ / tolerance)` each step.
    pub rate: f64,
    /// Smoothing of the constraint's moving average C̄ (`C̄ ← s·C̄ + (1−s)·C`).
    pub smoothing: f64,
    /// How many times each pixel's chroma error counts in the error that `tolerance` holds
    /// ([`crate::model::ImageError`]): 1, the default and the paper's, is the plain sum of squared
    /// errors; the generalising recipe weights chroma so that its models learn colour.
    #[serde(default = "plain_chroma_weight")]
    pub chroma_weight: f64,
    /// Weight of the VAEsp's pose agreement in the loss: the symmetric KL between the pose
    /// beliefs of the two instances that each sample shows from the same viewpoints. The planner
    /// compares the pose latent of a view of *another* instance with its own object's, so a pose
    /// latent that differs between instances at one viewpoint misleads it (the reaching reports'
    /// `(encoded views)` rows). 0, the default and the paper's, leaves the term out of the loss;
    /// the trainer logs it either way.
    #[serde(default)]
    pub pose_agreement: f64,
    /// Weight of the VAEsp's pose contrast in the loss: the distance between the pose means of
    /// the two instances each sample shows from one viewpoint, over the distance between one
    /// instance's two viewpoints, in units of the (held) pose widths (`model::vaesp`). Unlike the
    /// agreement's KL, widening the beliefs cannot lower it. 0, the default and the paper's,
    /// leaves it out of the loss; the trainer logs it either way.
    #[serde(default)]
    pub pose_contrast: f64,
    /// Weight of the decoded images' mean structural dissimilarity `1 − SSIM` (the evaluation's
    /// measure, docs/design.md) in the loss, beside GECO's constraint on the squared error, which
    /// alone rewards blur. 0, the default and the paper's, leaves it out and does not compute it.
    #[serde(default)]
    pub ssim_weight: f64,
}

/// The paper's chroma weight, 1: the plain sum of squared errors (the default of
/// `geco.chroma_weight`, and what results from before the key meant).
pub fn plain_chroma_weight() -> f64 {
    1.0
}

/// Optimisation schedule and bookkeeping intervals.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleConfig {
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Samples per step (VAEsp samples are pairs of instances).
    pub batch_size: usize,
    /// Total optimisation steps.
    pub steps: u64,
    /// Steps between checkpoints.
    pub checkpoint_every: u64,
    /// Steps between log lines and `metrics.jsonl` records.
    pub log_every: u64,
    /// The learning rate after the warm-up: constant, or a cosine decay to zero at `steps`.
    #[serde(default)]
    pub lr_schedule: LrSchedule,
    /// Steps of linear warm-up from `learning_rate / warmup_steps` to `learning_rate` (0: none).
    #[serde(default)]
    pub warmup_steps: u64,
    /// Steps between evaluations of the model on a fixed batch of held-out validation instances (0:
    /// never, also what a config without the key means, so runs from before it resume as they
    /// were); a multiple of `log_every`. The best checkpoint by that error is kept as `best.ckpt`.
    #[serde(default)]
    pub held_out_every: u64,
    /// Samples in the held-out batch.
    #[serde(default = "default_held_out_samples")]
    pub held_out_samples: usize,
    /// A checkpoint of a finished run of the same model and architecture whose weights this run
    /// starts from instead of fresh ones (a fine-tune: the optimiser, GECO's multiplier and the
    /// step count start afresh). A relative path is read from the working directory. Absent: fresh
    /// weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_from: Option<std::path::PathBuf>,
}

/// The shape of the learning rate over a run (after any warm-up).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// `learning_rate` throughout.
    #[default]
    Constant,
    /// `learning_rate · ½(1 + cos(π·t))`, t going from 0 after the warm-up to 1 at the last step.
    Cosine,
}

fn default_held_out_samples() -> usize {
    32
}

impl ScheduleConfig {
    /// The learning rate of the update at `step` (0-based).
    pub fn learning_rate_at(&self, step: u64) -> f64 {
        let warm = if step < self.warmup_steps {
            (step + 1) as f64 / self.warmup_steps as f64
        } else {
            1.0
        };
        let decay = match self.lr_schedule {
            LrSchedule::Constant => 1.0,
            LrSchedule::Cosine => {
                let span = self.steps.saturating_sub(self.warmup_steps).max(1) as f64;
                let t = (step.saturating_sub(self.warmup_steps) as f64 / span).min(1.0);
                0.5 * (1.0 + (std::f64::consts::PI * t).cos())
            }
        };
        self.learning_rate * warm * decay
    }
}

/// The rendered training data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Training instance ids `[first, end)` of the procedural generator, at most
    /// [`MAX_INSTANCES`] of them (every one is built and uploaded before training starts). With
    /// [`meshes`](Self::meshes), positions in its list of training models instead.
    pub train_instances: [u64; 2],
    /// Validation instance ids `[first, end)` of the procedural generator: unseen objects for the
    /// held-out curve, `best.ckpt` and the run's pictures, so that nothing but the evaluation
    /// touches the test instances. Must overlap neither training nor test; a config without the
    /// key gets `[2000, 2032)`. Unused with [`meshes`](Self::meshes).
    #[serde(default = "default_validation_instances")]
    pub validation_instances: [u64; 2],
    /// Test instance ids `[first, end)`, for the evaluation only; must not overlap training.
    /// At most [`MAX_INSTANCES`] of them. With [`meshes`](Self::meshes), positions in its list of
    /// test models (a list of its own, so no overlap is possible).
    pub test_instances: [u64; 2],
    /// Azimuth range, degrees.
    pub azimuth: [f32; 2],
    /// Elevation range, degrees.
    pub elevation: [f32; 2],
    /// Camera distance range.
    pub radius: [f32; 2],
    /// MSAA samples of the training renders (1 or 4).
    pub msaa: u32,
    /// Batches rendered ahead of the optimiser.
    pub prefetch: usize,
    /// Objects from meshes on disk instead of the procedural generator (`[data.meshes]`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub meshes: Option<MeshFiles>,
}

fn default_validation_instances() -> [u64; 2] {
    [2000, 2032]
}

impl DataConfig {
    /// The viewpoint ranges of this data.
    pub fn viewpoint_ranges(&self) -> ViewpointRanges {
        ViewpointRanges {
            azimuth: self.azimuth,
            elevation: self.elevation,
            radius: self.radius,
        }
    }
}

impl TrainConfig {
    /// Which objects this run trains, steers and is evaluated on, for [`MeshLibrary::open`]
    /// (`crate::mesh::library::MeshLibrary`).
    ///
    /// [`MeshLibrary::open`]: crate::mesh::library::MeshLibrary::open
    pub fn mesh_selection(&self) -> MeshSelection<'_> {
        MeshSelection {
            category: self.category,
            files: self.data.meshes.as_ref(),
            train: self.data.train_instances,
            validation: self.data.validation_instances,
            test: self.data.test_instances,
        }
    }

    /// The built-in configuration of `category`: the paper's architecture and tolerances, except
    /// for bottles and mugs (the paper's 350 and 520, ours 150 and 300).
    ///
    /// The paper's 350 for bottles was tuned on its own renders; on ours a bottle covers few
    /// pixels and an image that draws nothing of it is already within 350 (an MSE of 0.0081):
    /// trained with it, the VAE's KL fell to 0.2 and λ to its floor while its error rose to the
    /// tolerance, a model that ignores its input (measured, 4,000 × 32 steps). At 150 the
    /// constraint stays active and the latents informative. The paper's 520 for mugs is 81% of the
    /// mean training image's error here, so it barely constrains; 300 does.
    pub fn for_category(category: Category) -> Self {
        let tolerance = match category {
            Category::Bottle => 150.0,
            Category::Bowl => 250.0,
            Category::Can => 280.0,
            Category::Mug => 300.0,
        };
        let ranges = ViewpointRanges::default();
        Self {
            category,
            seed: 0,
            model: ModelConfig {
                latent_dim: 24,
                shape_dim: 16,
                pose_dim: 8,
                encoder_channels: vec![4, 8, 16, 32, 64, 128],
                transition_hidden: vec![64, 128, 128],
                gqn_hidden: 128,
                leaky_slope: 0.01,
            },
            geco: GecoConfig {
                tolerance,
                lambda_init: 1.0,
                lambda_min: 1e-2,
                lambda_max: 1e2,
                rate: 5e-3,
                smoothing: 0.99,
                chroma_weight: plain_chroma_weight(),
                pose_agreement: 0.0,
                pose_contrast: 0.0,
                ssim_weight: 0.0,
            },
            train: ScheduleConfig {
                learning_rate: 1e-3,
                batch_size: 32,
                steps: 6000,
                checkpoint_every: 250,
                log_every: 10,
                lr_schedule: LrSchedule::Constant,
                warmup_steps: 0,
                held_out_every: 250,
                held_out_samples: default_held_out_samples(),
                init_from: None,
            },
            data: DataConfig {
                train_instances: [0, 15],
                validation_instances: default_validation_instances(),
                test_instances: [1000, 1050],
                azimuth: ranges.azimuth,
                elevation: ranges.elevation,
                radius: ranges.radius,
                msaa: 1,
                prefetch: 3,
                meshes: None,
            },
        }
    }

    /// Reads and validates a TOML file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|cause| ConfigError::Read {
            path: path.display().to_string(),
            cause,
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses and validates TOML text; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let config: Self = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: origin.to_string(),
            message: e.to_string().trim().replace('\n', " "),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// This configuration as TOML (what a run folder and a shipped model keep).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a TrainConfig always serialises")
    }

    /// Checks every value against its range, section by section.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.model.validate()?;
        self.geco.validate()?;
        self.train.validate()?;
        self.data.validate()
    }
}

impl ModelConfig {
    /// Checks the `[model]` section: positive sizes, six encoder stages, a slope in [0, 1].
    fn validate(&self) -> Result<(), ConfigError> {
        let m = self;
        positive("model.latent_dim", m.latent_dim as f64)?;
        positive("model.shape_dim", m.shape_dim as f64)?;
        positive("model.pose_dim", m.pose_dim as f64)?;
        if m.encoder_channels.len() != 6 || m.encoder_channels.contains(&0) {
            return invalid(
                "model.encoder_channels",
                format!(
                    "must list 6 positive channel counts (120→2 pixels in six stride-2 steps), got {:?}",
                    m.encoder_channels
                ),
            );
        }
        if m.transition_hidden.is_empty() || m.transition_hidden.contains(&0) {
            return invalid(
                "model.transition_hidden",
                format!(
                    "must list at least one positive width, got {:?}",
                    m.transition_hidden
                ),
            );
        }
        positive("model.gqn_hidden", m.gqn_hidden as f64)?;
        within("model.leaky_slope", m.leaky_slope, 0.0, 1.0)?;
        Ok(())
    }
}

impl GecoConfig {
    /// Checks the `[geco]` section: a positive tolerance, λ bounds in order with λ₀ between them,
    /// a chroma weight within [0.01, 1000], a pose agreement weight within [0, 10000].
    fn validate(&self) -> Result<(), ConfigError> {
        let g = self;
        positive("geco.tolerance", g.tolerance)?;
        positive("geco.lambda_min", g.lambda_min)?;
        if !(g.lambda_max.is_finite() && g.lambda_max >= g.lambda_min) {
            return invalid(
                "geco.lambda_max",
                format!(
                    "must be finite and at least geco.lambda_min ({}), got {}",
                    g.lambda_min, g.lambda_max
                ),
            );
        }
        within(
            "geco.lambda_init",
            g.lambda_init,
            g.lambda_min,
            g.lambda_max,
        )?;
        within("geco.rate", g.rate, 0.0, 1.0)?;
        within("geco.smoothing", g.smoothing, 0.0, 0.9999)?;
        within("geco.chroma_weight", g.chroma_weight, 0.01, 1000.0)?;
        within("geco.pose_agreement", g.pose_agreement, 0.0, 10_000.0)?;
        within("geco.pose_contrast", g.pose_contrast, 0.0, 1_000_000.0)?;
        within("geco.ssim_weight", g.ssim_weight, 0.0, 10_000_000.0)?;
        Ok(())
    }

    /// How the objective measures an image's error under this section's `chroma_weight` and
    /// `ssim_weight` (the SSIM is scored only where it is weighed).
    pub fn image_error(&self) -> ImageError {
        ImageError {
            chroma_weight: self.chroma_weight as f32,
            structure: self.ssim_weight > 0.0,
        }
    }
}

impl ScheduleConfig {
    /// Checks the `[train]` section: learning rate, batch, step counts and their multiples.
    fn validate(&self) -> Result<(), ConfigError> {
        let t = self;
        within("train.learning_rate", t.learning_rate, 1e-7, 1.0)?;
        within("train.batch_size", t.batch_size as f64, 1.0, 512.0)?;
        positive("train.steps", t.steps as f64)?;
        positive("train.checkpoint_every", t.checkpoint_every as f64)?;
        positive("train.log_every", t.log_every as f64)?;
        if t.warmup_steps >= t.steps {
            return invalid(
                "train.warmup_steps",
                format!(
                    "must be below train.steps ({}), got {}",
                    t.steps, t.warmup_steps
                ),
            );
        }
        if !t.held_out_every.is_multiple_of(t.log_every) {
            return invalid(
                "train.held_out_every",
                format!(
                    "must be 0 or a multiple of train.log_every ({}), got {}",
                    t.log_every, t.held_out_every
                ),
            );
        }
        within(
            "train.held_out_samples",
            t.held_out_samples as f64,
            1.0,
            512.0,
        )?;
        Ok(())
    }
}

impl DataConfig {
    /// Checks the `[data]` section: the instance ranges, the viewpoint ranges, rendering and the
    /// meshes on disk.
    fn validate(&self) -> Result<(), ConfigError> {
        self.validate_instance_ranges()?;
        self.validate_views()?;
        match &self.meshes {
            Some(meshes) => meshes.validate(),
            None => Ok(()),
        }
    }

    /// The three instance ranges: non-empty, not too large, and (procedural objects) disjoint.
    fn validate_instance_ranges(&self) -> Result<(), ConfigError> {
        let d = self;
        for (key, [lo, hi]) in [
            ("data.train_instances", d.train_instances),
            ("data.validation_instances", d.validation_instances),
            ("data.test_instances", d.test_instances),
        ] {
            if lo >= hi {
                return invalid(
                    key,
                    format!("must be [first, end) with first < end, got [{lo}, {hi}]"),
                );
            }
            if hi - lo > MAX_INSTANCES {
                return invalid(
                    key,
                    format!(
                        "spans {} instances, got [{lo}, {hi}]; expected at most {MAX_INSTANCES} \
                         (each one is generated and uploaded before training)",
                        hi - lo
                    ),
                );
            }
        }
        let overlap = |[a, b]: [u64; 2], [c, e]: [u64; 2]| a < e && c < b;
        // Procedural ids must not overlap (meshes that join the procedural ones keep them ids).
        if d.meshes.as_ref().is_none_or(|m| !m.replaces_procedural()) {
            for (key, range, other_key, other) in [
                (
                    "data.test_instances",
                    d.test_instances,
                    "data.train_instances",
                    d.train_instances,
                ),
                (
                    "data.validation_instances",
                    d.validation_instances,
                    "data.train_instances",
                    d.train_instances,
                ),
                (
                    "data.validation_instances",
                    d.validation_instances,
                    "data.test_instances",
                    d.test_instances,
                ),
            ] {
                if overlap(range, other) {
                    let ([c, e], [a, b]) = (range, other);
                    return invalid(
                        key,
                        format!(
                            "[{c}, {e}) overlaps {other_key} [{a}, {b}): validation and test instances must be unseen and distinct"
                        ),
                    );
                }
            }
        }
        Ok(())
    }

    /// The viewpoint ranges within the camera's bounds, MSAA and prefetch depth.
    fn validate_views(&self) -> Result<(), ConfigError> {
        let d = self;
        let bounds = [
            ("data.azimuth", d.azimuth, -360.0, 360.0),
            (
                "data.elevation",
                d.elevation,
                -MAX_ABS_ELEVATION_DEG,
                MAX_ABS_ELEVATION_DEG,
            ),
            ("data.radius", d.radius, NEAR_PLANE + 0.5, MAX_RADIUS),
        ];
        for (key, [lo, hi], min, max) in bounds {
            if !(lo.is_finite() && hi.is_finite() && min <= lo && lo <= hi && hi <= max) {
                return invalid(
                    key,
                    format!(
                        "must be [min, max] with {min} <= min <= max <= {max}, got [{lo}, {hi}]"
                    ),
                );
            }
        }
        if !matches!(d.msaa, 1 | 4) {
            return invalid("data.msaa", format!("must be 1 or 4, got {}", d.msaa));
        }
        within("data.prefetch", d.prefetch as f64, 1.0, 64.0)?;
        Ok(())
    }
}

impl MeshFiles {
    /// Checks `[data.meshes]`: listed ids or two distinct folders, test models unseen, a positive
    /// triangle budget; for real models among the procedural ones, one in 2 to 1000 ids.
    fn validate(&self) -> Result<(), ConfigError> {
        match self {
            MeshFiles::ShapeNet {
                train_ids,
                test_ids,
                triangle_budget,
                ..
            } => {
                for (key, ids) in [
                    ("data.meshes.train_ids", train_ids),
                    ("data.meshes.test_ids", test_ids),
                ] {
                    if ids.is_empty() || ids.iter().any(|id| id.trim().is_empty()) {
                        return invalid(
                            key,
                            format!("must list ShapeNet model ids (folder names), got {ids:?}"),
                        );
                    }
                }
                if let Some(id) = test_ids.iter().find(|id| train_ids.contains(id)) {
                    return invalid(
                        "data.meshes.test_ids",
                        format!("lists '{id}', a training model: test models must be unseen"),
                    );
                }
                positive("data.meshes.triangle_budget", *triangle_budget as f64)?;
            }
            MeshFiles::Folders {
                train,
                test,
                triangle_budget,
                ..
            } => {
                if train == test {
                    return invalid(
                        "data.meshes.test",
                        format!(
                            "is the training folder {}: test models must be unseen",
                            train.display()
                        ),
                    );
                }
                positive("data.meshes.triangle_budget", *triangle_budget as f64)?;
            }
            MeshFiles::Mixed {
                every,
                triangle_budget,
                ..
            } => {
                within("data.meshes.every", *every as f64, 2.0, 1000.0)?;
                positive("data.meshes.triangle_budget", *triangle_budget as f64)?;
            }
        }
        Ok(())
    }
}

fn invalid(key: &'static str, problem: String) -> Result<(), ConfigError> {
    Err(ConfigError::Invalid { key, problem })
}

fn positive(key: &'static str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        invalid(key, format!("must be a positive number, got {value}"))
    }
}

fn within(key: &'static str, value: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if value.is_finite() && (lo..=hi).contains(&value) {
        Ok(())
    } else {
        invalid(key, format!("must be within [{lo}, {hi}], got {value}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::DEFAULT_TRIANGLE_BUDGET;
    use crate::mesh::obj::UpAxis;

    fn default_toml() -> String {
        TrainConfig::for_category(Category::Bottle).to_toml()
    }

    #[test]
    fn built_in_config_round_trips_through_toml() {
        for category in Category::ALL {
            let config = TrainConfig::for_category(category);
            let back = TrainConfig::parse(&config.to_toml(), "test").unwrap();
            assert_eq!(back, config);
        }
    }

    #[test]
    fn meshes_on_disk_are_read_from_toml_and_checked() {
        let base =
            default_toml().replace("test_instances = [1000, 1050]", "test_instances = [0, 2]");
        let shapenet = format!(
            "{base}\n[data.meshes]\nsource = \"shapenet\"\nroot = \"/data/ShapeNetCore.v2\"\n\
             train_ids = [\"a\", \"b\"]\ntest_ids = [\"c\", \"d\"]\n"
        );
        // Positions in two lists of their own may overlap, unlike procedural ids.
        let config = TrainConfig::parse(&shapenet, "x.toml").unwrap();
        let Some(MeshFiles::ShapeNet {
            root,
            test_ids,
            triangle_budget,
            ..
        }) = &config.data.meshes
        else {
            panic!("{:?}", config.data.meshes)
        };
        assert_eq!(root, Path::new("/data/ShapeNetCore.v2"));
        assert_eq!(test_ids, &["c", "d"]);
        assert_eq!(*triangle_budget, DEFAULT_TRIANGLE_BUDGET);
        assert_eq!(
            TrainConfig::parse(&config.to_toml(), "back").unwrap(),
            config
        );
        let without = TrainConfig::parse(&base, "x.toml");
        assert!(without.unwrap_err().to_string().contains("overlaps"));

        let folders = format!(
            "{base}\n[data.meshes]\nsource = \"folders\"\ntrain = \"meshes/train\"\n\
             test = \"meshes/test\"\nup = \"z\"\n"
        );
        let config = TrainConfig::parse(&folders, "x.toml").unwrap();
        assert!(matches!(
            config.data.meshes,
            Some(MeshFiles::Folders { up: UpAxis::Z, .. })
        ));
        assert_eq!(
            TrainConfig::parse(&config.to_toml(), "back").unwrap(),
            config
        );

        for (from, to, expected) in [
            ("\"shapenet\"", "\"shapnet\"", "shapnet"),
            (
                "test_ids = [\"c\", \"d\"]",
                "test_ids = [\"c\", \"a\"]",
                "lists 'a'",
            ),
            (
                "test_ids = [\"c\", \"d\"]",
                "test_ids = []",
                "data.meshes.test_ids",
            ),
            ("train_ids", "train_models", "train_models"),
        ] {
            assert!(shapenet.contains(from), "{from}");
            let err = TrainConfig::parse(&shapenet.replace(from, to), "x.toml").unwrap_err();
            assert!(err.to_string().contains(expected), "{to}: {err}");
        }
        let same = folders.replace("\"meshes/test\"", "\"meshes/train\"");
        assert_ne!(same, folders);
        let err = TrainConfig::parse(&same, "x.toml").unwrap_err();
        assert!(err.to_string().contains("data.meshes.test"), "{err}");

        // Real models among the procedural ones keep procedural ids: the ranges must be
        // disjoint again, and one id in 2 to 1000 is a real model.
        let mixed =
            "\n[data.meshes]\nsource = \"mixed\"\nfolder = \"meshes/real/mug/train\"\nevery = 10\n";
        let config = TrainConfig::parse(&format!("{}{mixed}", default_toml()), "x.toml").unwrap();
        assert!(matches!(
            config.data.meshes,
            Some(MeshFiles::Mixed {
                every: 10,
                up: UpAxis::Y,
                ..
            })
        ));
        assert!(!config.data.meshes.as_ref().unwrap().replaces_procedural());
        assert_eq!(
            TrainConfig::parse(&config.to_toml(), "back").unwrap(),
            config
        );
        let err = TrainConfig::parse(&format!("{base}{mixed}"), "x.toml").unwrap_err();
        assert!(err.to_string().contains("overlaps"), "{err}");
        let every_one = format!(
            "{}{}",
            default_toml(),
            mixed.replace("every = 10", "every = 1")
        );
        let err = TrainConfig::parse(&every_one, "x.toml").unwrap_err();
        assert!(err.to_string().contains("data.meshes.every"), "{err}");
    }

    #[test]
    fn learning_rate_schedules_warm_up_and_decay() {
        let mut t = TrainConfig::for_category(Category::Can).train;
        t.steps = 110;
        t.learning_rate = 1e-3;
        assert_eq!(t.learning_rate_at(0), 1e-3);
        assert_eq!(t.learning_rate_at(109), 1e-3);
        t.warmup_steps = 10;
        assert!((t.learning_rate_at(0) - 1e-4).abs() < 1e-12);
        assert!((t.learning_rate_at(4) - 5e-4).abs() < 1e-12);
        assert_eq!(t.learning_rate_at(10), 1e-3);
        t.lr_schedule = LrSchedule::Cosine;
        assert_eq!(t.learning_rate_at(10), 1e-3);
        // Half way through the 100 steps after the warm-up: half the rate; at the end: none.
        assert!((t.learning_rate_at(60) - 5e-4).abs() < 1e-12);
        assert!(t.learning_rate_at(110) < 1e-12);
        let rates: Vec<f64> = (10..110).map(|s| t.learning_rate_at(s)).collect();
        assert!(rates.windows(2).all(|w| w[1] < w[0]));
    }

    #[test]
    fn held_out_and_warm_up_settings_are_checked() {
        let mut config = TrainConfig::for_category(Category::Can);
        config.train.held_out_every = 25;
        let err = config.validate().unwrap_err().to_string();
        assert!(
            err.contains("train.held_out_every") && err.contains("multiple"),
            "{err}"
        );
        config.train.held_out_every = 0;
        config.validate().unwrap();
        config.train.warmup_steps = config.train.steps;
        let err = config.validate().unwrap_err().to_string();
        assert!(err.contains("train.warmup_steps"), "{err}");
        // A config from before these keys (a shipped model's) still parses, with the defaults.
        let old: String = default_toml()
            .lines()
            .filter(|l| {
                ![
                    "lr_schedule",
                    "warmup_steps",
                    "held_out_every",
                    "held_out_samples",
                ]
                .iter()
                .any(|k| l.starts_with(k))
            })
            .map(|l| format!("{l}\n"))
            .collect();
        assert!(!old.contains("held_out_every"));
        let parsed = TrainConfig::parse(&old, "old.toml").unwrap();
        assert_eq!(parsed.train.held_out_every, 0);
        assert_eq!(parsed.train.lr_schedule, LrSchedule::Constant);
    }

    #[test]
    fn unknown_key_is_named() {
        let text = default_toml().replace("[geco]\n", "[geco]\ntolerence = 3.0\n");
        let err = TrainConfig::parse(&text, "x.toml").unwrap_err().to_string();
        assert!(err.contains("tolerence"), "{err}");
    }

    #[test]
    fn out_of_range_values_name_their_key() {
        let cases = [
            ("tolerance = 150.0", "tolerance = -1.0", "geco.tolerance"),
            ("batch_size = 32", "batch_size = 0", "train.batch_size"),
            ("msaa = 1", "msaa = 2", "data.msaa"),
            (
                "elevation = [-15.0, 75.0]",
                "elevation = [-15.0, 95.0]",
                "data.elevation",
            ),
            (
                "test_instances = [1000, 1050]",
                "test_instances = [10, 20]",
                "data.test_instances",
            ),
            (
                "train_instances = [0, 15]",
                "train_instances = [0, 1000000000]",
                "data.train_instances",
            ),
            (
                "test_instances = [1000, 1050]",
                "test_instances = [1000, 100001000]",
                "data.test_instances",
            ),
            (
                "learning_rate = 0.001",
                "learning_rate = nan",
                "train.learning_rate",
            ),
        ];
        for (from, to, key) in cases {
            let text = default_toml();
            assert!(text.contains(from), "{from} not in\n{text}");
            let err = TrainConfig::parse(&text.replace(from, to), "x.toml").unwrap_err();
            assert!(err.to_string().contains(key), "{to}: {err}");
        }
    }

    #[test]
    fn instance_ranges_are_bounded_and_the_error_names_the_key() {
        let mut config = TrainConfig::for_category(Category::Can);
        config.data.train_instances = [0, MAX_INSTANCES];
        config.data.test_instances = [MAX_INSTANCES, 2 * MAX_INSTANCES];
        config.data.validation_instances = [2 * MAX_INSTANCES, 2 * MAX_INSTANCES + 32];
        config.validate().unwrap();

        // Validation instances must be unseen and kept apart from the test instances.
        for (range, other) in [
            ([10, 20], "data.train_instances"),
            ([150_000, 150_010], "data.test_instances"),
        ] {
            let mut overlapping = config.clone();
            overlapping.data.validation_instances = range;
            let err = overlapping.validate().unwrap_err().to_string();
            assert!(
                err.contains("`data.validation_instances`") && err.contains(other),
                "{err}"
            );
        }

        let mut too_many = config.clone();
        too_many.data.train_instances = [0, MAX_INSTANCES + 1];
        too_many.data.test_instances = [MAX_INSTANCES + 1, MAX_INSTANCES + 2];
        let err = too_many.validate().unwrap_err().to_string();
        assert!(err.contains("`data.train_instances`"), "{err}");
        assert!(err.contains("at most 100000"), "{err}");

        let mut too_many = config;
        too_many.data.train_instances = [1_000_000_000, 1_000_000_015];
        too_many.data.test_instances = [0, 1_000_000_000];
        let err = too_many.validate().unwrap_err().to_string();
        assert!(err.contains("`data.test_instances`"), "{err}");
    }

    /// The pose-agreement, pose-contrast and SSIM fine-tunes (docs/training.md), of the VAEsp and
    /// (`ssim-vae`) of the VAE, are each their category's generalising recipe with the term
    /// weighted, λ started at its cap, a short schedule, and the weights of a committed run of
    /// that model that has not been refitted; nothing else differs.
    #[test]
    fn the_fine_tunes_change_only_what_they_say() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        type Weight = fn(&mut GecoConfig) -> &mut f64;
        let agreement: Weight = |g| &mut g.pose_agreement;
        let contrast: Weight = |g| &mut g.pose_contrast;
        let ssim: Weight = |g| &mut g.ssim_weight;
        use crate::model::ModelKind::{Vae, Vaesp};
        // (folder, category, weight, value, kind, the folder of the recipe the tune starts from)
        let tunes = std::iter::once(("pose-agreement", Category::Mug, agreement, 100.0, Vaesp))
            .chain(
                [Category::Mug, Category::Bottle]
                    .map(|c| ("pose-contrast", c, contrast, 30_000.0, Vaesp)),
            )
            .chain(
                [Category::Mug, Category::Bowl, Category::Can]
                    .map(|c| ("ssim", c, ssim, 100_000.0, Vaesp)),
            )
            .chain(std::iter::once((
                "ssim-heavy",
                Category::Can,
                ssim,
                300_000.0,
                Vaesp,
            )))
            .chain([Category::Mug, Category::Bowl].map(|c| ("ssim-vae", c, ssim, 100_000.0, Vae)))
            .chain([Category::Mug, Category::Bottle].map(|c| ("continued", c, ssim, 0.0, Vaesp)))
            .map(|(folder, category, weight, value, kind)| {
                (folder, category, weight, value, kind, "")
            })
            .chain([
                (
                    "wide/ssim-heavy",
                    Category::Can,
                    ssim,
                    300_000.0,
                    Vaesp,
                    "wide/",
                ),
                ("wide/ssim", Category::Mug, ssim, 100_000.0, Vaesp, "wide/"),
            ]);
        for (folder, category, weight, value, kind, base) in tunes {
            let name = category.name();
            let general =
                TrainConfig::load(&root.join(format!("config/general/{base}{name}.toml")));
            let mut general = general.unwrap();
            let path = root.join(format!("config/general/{folder}/{name}.toml"));
            let mut tune = TrainConfig::load(&path).unwrap();
            assert_eq!(*weight(&mut tune.geco), value, "{}", path.display());
            assert_eq!(*weight(&mut general.geco), 0.0, "{name}");
            let source = tune.train.init_from.clone().unwrap();
            let checkpoint = crate::checkpoint::Checkpoint::load(&root.join(&source)).unwrap();
            assert_eq!(checkpoint.meta.model, kind, "{}", source.display());
            assert!(checkpoint.meta.refit.is_none(), "{}", source.display());
            assert_eq!(checkpoint.meta.config, general);
            let mut expected = general.clone();
            *weight(&mut expected.geco) = value;
            expected.geco.lambda_init = expected.geco.lambda_max;
            expected.train.steps = 3000;
            expected.train.warmup_steps = 100;
            expected.train.init_from = Some(source);
            assert_eq!(tune, expected, "{}", path.display());
        }
    }

    /// The stacked fine-tunes are the recipe of the shipped run they start from, as its
    /// checkpoint records it, with the pose contrast added and nothing else changed: 3,000 more
    /// steps of the same recipe, so what they measure is the contrast's.
    #[test]
    fn the_stacked_fine_tunes_add_only_the_pose_contrast_to_the_run_they_start_from() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        for (folder, category) in [
            ("wide/ssim-heavy/pose-contrast", Category::Can),
            ("ssim/pose-contrast", Category::Bowl),
        ] {
            let path = root.join(format!("config/general/{folder}/{}.toml", category.name()));
            let tune = TrainConfig::load(&path).unwrap();
            let source = tune.train.init_from.clone().unwrap();
            let checkpoint = crate::checkpoint::Checkpoint::load(&root.join(&source)).unwrap();
            assert_eq!(checkpoint.meta.model, crate::model::ModelKind::Vaesp);
            assert!(checkpoint.meta.refit.is_none(), "{}", source.display());
            let mut expected = checkpoint.meta.config.clone();
            assert_eq!(expected.geco.pose_contrast, 0.0, "{}", source.display());
            expected.geco.pose_contrast = 30_000.0;
            expected.train.init_from = Some(source);
            assert_eq!(tune, expected, "{}", path.display());
        }
    }

    /// The wide recipes are their category's generalising recipe with every convolution 1.5 times
    /// as wide, and nothing else changed: what they measure is the width's.
    #[test]
    fn the_wide_recipes_change_only_the_widths() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/general");
        for category in [Category::Can, Category::Mug] {
            let name = category.name();
            let general = TrainConfig::load(&root.join(format!("{name}.toml"))).unwrap();
            let wide = TrainConfig::load(&root.join(format!("wide/{name}.toml"))).unwrap();
            let mut expected = general.clone();
            expected.model.encoder_channels = general
                .model
                .encoder_channels
                .iter()
                .map(|c| c + c / 2)
                .collect();
            assert_eq!(wide.model.encoder_channels, [6, 12, 24, 48, 96, 192]);
            assert_eq!(wide, expected, "{name}");
        }
    }

    #[test]
    fn shipped_config_files_parse_and_match_the_built_in_tolerances() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("config");
        for category in Category::ALL {
            let path = root.join(format!("{}.toml", category.name()));
            let config = TrainConfig::load(&path).unwrap();
            assert_eq!(config.category, category);
            let built_in = TrainConfig::for_category(category);
            assert_eq!(config.geco.tolerance, built_in.geco.tolerance, "{category}");
            // The generalising recipe: the same model on 1,000 instances, longer, apart from the
            // validation and test instances, and with GECO's error alone changed: chroma weighted,
            // and a tolerance that `train::held_out` holds below a colourless image's error.
            let general = TrainConfig::load(
                &root
                    .join("general")
                    .join(format!("{}.toml", category.name())),
            )
            .unwrap();
            assert_eq!(general.category, category);
            assert_eq!(general.model, config.model, "{category}");
            let paper_geco = GecoConfig {
                tolerance: general.geco.tolerance,
                chroma_weight: general.geco.chroma_weight,
                ..config.geco.clone()
            };
            assert_eq!(general.geco, paper_geco, "{category}");
            assert_eq!(config.geco.chroma_weight, 1.0, "{category}");
            assert_eq!(general.data.train_instances, [0, 1000]);
            assert_eq!(general.data.test_instances, config.data.test_instances);
            assert!(general.train.steps > config.train.steps);
            // The category's real training models join the procedural ones; its real test
            // models are another folder, which no configuration trains on.
            let Some(MeshFiles::Mixed { folder, .. }) = &general.data.meshes else {
                panic!("{category}: {:?}", general.data.meshes)
            };
            let real = Path::new("meshes/real").join(category.name());
            assert_eq!(folder, &real.join("train"), "{category}");
            let repository = root.parent().unwrap();
            assert!(repository.join(folder).is_dir(), "{category}");
            assert!(repository.join(real.join("test")).is_dir(), "{category}");
        }
    }

    #[test]
    fn the_procedural_library_generates_the_configs_instances() {
        use crate::mesh::library::{MeshLibrary, Split};
        use crate::mesh::procedural;
        let config = TrainConfig::for_category(Category::Bowl);
        let library = MeshLibrary::open(config.mesh_selection()).unwrap();
        assert_eq!(library.ids(Split::Test), config.data.test_instances);
        assert_eq!(
            library.mesh(Split::Test, 1003),
            procedural::instance(Category::Bowl, 1003)
        );
        assert_eq!(library.named_meshes(Split::Train)[2].0, "bowl 2");
    }

    #[test]
    fn the_default_splits_are_the_meshes_splits() {
        use crate::mesh::procedural::Split;
        let (train, test) = (Split::Train.instance_ids(), Split::Test.instance_ids());
        for category in Category::ALL {
            // What the runs train and test on is what the splits say, and the configuration's own
            // check (which refuses overlapping ranges) accepts it.
            let config = TrainConfig::for_category(category);
            assert_eq!(config.data.train_instances, [train.start, train.end]);
            assert_eq!(config.data.test_instances, [test.start, test.end]);
            config.validate().unwrap();
        }
    }
}
