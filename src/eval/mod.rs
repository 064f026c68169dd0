//! The evaluation stage: the paper's experiments on test instances only, as one command that
//! recomputes every table and figure from checkpoints and writes `report.md` (for people),
//! `results.json` (every number, for programs) and the PNG figures.
//!
//! - **One-step prediction** (the paper's Table 1): MSE and SSIM of the predicted next view against
//!   the rendered truth, for random test observations and uniformly random next viewpoints, beside
//!   two reference rows every model must beat: *no motion* (the current view offered as the next)
//!   and the *mean training image*.
//! - **Reaching a preferred viewpoint** (Table 2): the preferred image shows a *different* test
//!   instance; the agent plans one action over K candidates; scored by the MSE between renders of
//!   its own object at the preferred and the reached viewpoint, and the angular error; with
//!   *random* actions, the *oracle* (the best candidate chosen with the true images) and the
//!   oracle that does not know the azimuth as references, paired Wilcoxon signed-rank tests, and
//!   multi-step reaching.
//! - **Disentanglement** (Figure 3 and appendix): violin plots of every latent dimension for one
//!   shape from many poses and many shapes from one pose, and the score of [`disentangle`].
//! - **Figures**: the VAEsp's shape–pose swap grid (Figure 5) and qualitative one-step predictions.

pub mod claims;
pub mod disentangle;
pub mod factor_metrics;
pub mod factors;
pub mod metrics;
mod report;

pub use report::{Rewritten, read_category, rewrite};

pub use report::write_summary;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use burn::prelude::Device;
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, Criterion, PlanOptions, Scene, checkpoint_file};
use crate::camera::{Action, Pose, Viewpoint, ViewpointRanges, ViewpointSampler};
use crate::checkpoint::Checkpoint;
use crate::config::TrainConfig;
use crate::mesh::Mesh;
use crate::mesh::library::{self, MeshLibrary, Split};
use crate::mesh::obj::{self, ObjOptions};
use crate::mesh::procedural::Category;
use crate::model::{ComputeDevice, ModelKind};
use crate::progress::{ProgressLog, format_duration};
use crate::render::{GpuMesh, ImageBatch, MAX_VIEWS_PER_CALL, RenderSettings, Renderer, View};
use disentangle::Disentanglement;
use metrics::{SignedRank, masked_mse, mean_std, mse, view_ssim_with_object};

/// Candidates of the image-space reaching rows by default: decoding an image per candidate costs
/// about 0.9 ms on a 2-core CPU, so the 10,000 of the paper's rows would add 15 minutes a
/// category.
pub const DEFAULT_IMAGE_SPACE_CANDIDATES: usize = 1_000;

/// How large the protocol is (the paper's sizes by default) and how it is seeded.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Protocol {
    /// Test observations of the one-step prediction experiment (500).
    pub observations: usize,
    /// Test meshes of the reaching experiment (50).
    pub meshes: usize,
    /// Candidate viewpoints per plan (10,000).
    pub candidates: usize,
    /// Steps of the multi-step reach (0: skipped).
    pub reach_steps: usize,
    /// Candidates per plan of the multi-step reach.
    pub reach_step_candidates: usize,
    /// Views per set of the disentanglement experiment (50).
    pub latent_views: usize,
    /// Rounds of cross-entropy refinement of the refined planner (the extra reaching rows and the
    /// multi-step reach; the paper's rows score one uniform draw). 0: no refined rows, and the
    /// multi-step reach plans as the paper does.
    pub refine_rounds: usize,
    /// Monte Carlo latents per candidate of the refined planner (0: the closed-form expectation).
    pub samples: usize,
    /// Angular width, degrees, of the refined planner's local correction of the transition
    /// ([`PlanOptions::anchor_width_deg`]; 0: none, as in files written before it existed).
    #[serde(default)]
    pub anchor_width_deg: f32,
    /// Candidates of the `<model> (image space)` reaching rows: the VAE and VAEsp scored by the
    /// GQN's image-space criterion over the first this many of each task's candidates (0: no such
    /// rows; absent from older files).
    #[serde(default)]
    pub image_space_candidates: usize,
    /// Seed of every draw.
    pub seed: u64,
}

impl Default for Protocol {
    fn default() -> Self {
        Self {
            observations: 500,
            meshes: 50,
            candidates: crate::agent::DEFAULT_CANDIDATES,
            reach_steps: 5,
            reach_step_candidates: 1_000,
            latent_views: 50,
            refine_rounds: crate::agent::CEM_ROUNDS,
            samples: 0,
            anchor_width_deg: crate::agent::DEFAULT_ANCHOR_WIDTH_DEG,
            image_space_candidates: DEFAULT_IMAGE_SPACE_CANDIDATES,
            seed: 0,
        }
    }
}

/// Where the test objects come from.
#[derive(Debug, Clone)]
pub enum TestObjects {
    /// The models' own test objects, as their config names them (`data.test_instances` of the
    /// procedural generator, or of the models on disk in `data.meshes`).
    FromConfig,
    /// A folder of OBJ models, one per sub-folder (or one `.obj` file each).
    Folder {
        /// The folder.
        path: PathBuf,
        /// How to load each model.
        options: ObjOptions,
    },
}

/// What `shapepose eval` does.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Folder of run folders (`<category>-<model>/`) or shipped models.
    pub runs: PathBuf,
    /// Output folder (one sub-folder per category with `--all`).
    pub out: PathBuf,
    /// Categories to evaluate.
    pub categories: Vec<Category>,
    /// Protocol sizes and seed.
    pub protocol: Protocol,
    /// Test objects.
    pub test_objects: TestObjects,
    /// Where the models run.
    pub device: ComputeDevice,
}

/// Mean ± standard deviation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stat {
    /// Mean.
    pub mean: f64,
    /// Population standard deviation.
    pub std: f64,
}

impl Stat {
    fn of(values: &[f64]) -> Self {
        let (mean, std) = mean_std(values);
        Self { mean, std }
    }
}

/// One row of the one-step prediction table.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PredictionRow {
    /// Model name, or the reference (`no motion`, `mean training image`).
    pub name: String,
    /// Pixel MSE against the true next view.
    pub mse: Stat,
    /// SSIM against the true next view.
    pub ssim: Stat,
    /// MSE over the object's own pixels in the true next view (its silhouette), which the black
    /// background cannot dilute.
    pub object_mse: Stat,
    /// SSIM over the windows that see the object in the true next view (those whose footprint
    /// holds a pixel of its silhouette, [`metrics::ssim_with_object`]), which the black background's
    /// windows cannot dominate; absent in results written before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object_ssim: Option<Stat>,
    /// Per-observation MSE.
    pub mse_values: Vec<f64>,
    /// Per-observation SSIM.
    pub ssim_values: Vec<f64>,
    /// Per-observation object MSE.
    pub object_mse_values: Vec<f64>,
    /// Per-observation object SSIM (empty in results written before it existed).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub object_ssim_values: Vec<f64>,
}

/// One row of the object colour table: how far the mean colour over the true object's pixels of a
/// model's reconstruction (a prediction with no camera move) is from the truth's.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ColourRow {
    /// Model name, or the reference (`constant guess`: the mean colour of the training objects).
    pub name: String,
    /// Mean over the three channels of `|Δ colour|`, 0–1 scale.
    pub error: Stat,
    /// The row's mean error over the constant guess's (below 1: better than guessing).
    pub ratio_to_constant_guess: f64,
    /// Per-observation error.
    pub values: Vec<f64>,
}

/// One row of the reaching table.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ReachRow {
    /// Model name, or the reference (one of [`claims::REACH_REFERENCES`]).
    pub name: String,
    /// MSE between the own object's renders at the preferred and the reached viewpoint (for
    /// `oracle (azimuth unknown)`, the mean over the ring of views it scores against).
    pub mse: Stat,
    /// Angle between the preferred and the reached camera directions, degrees (for `oracle
    /// (azimuth unknown)`, the mean angle to the ring's views).
    pub angular_error: Stat,
    /// Per-mesh MSE.
    pub mse_values: Vec<f64>,
    /// Per-mesh angular error.
    pub angular_values: Vec<f64>,
}

/// A paired comparison of two rows of the reaching table.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Comparison {
    /// The first row's name.
    pub a: String,
    /// The second row's name.
    pub b: String,
    /// The two-sided Wilcoxon signed-rank test of their per-mesh MSE.
    pub test: SignedRank,
    /// Mean of `a − b`.
    pub mean_difference: f64,
}

/// The multi-step reach of one model: mean MSE and angular error after each step.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MultiStep {
    /// Model name.
    pub name: String,
    /// Per step, the MSE to the preferred view.
    pub mse: Vec<Stat>,
    /// Per step, the angular error.
    pub angular_error: Vec<Stat>,
    /// Per step, each task's MSE, for paired tests between steps and between runs (empty in
    /// results written before they were kept).
    #[serde(default)]
    pub mse_values: Vec<Vec<f64>>,
    /// Per step, each task's angular error (empty likewise).
    #[serde(default)]
    pub angular_values: Vec<Vec<f64>>,
}

/// Every number of one category's evaluation.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CategoryResults {
    /// The category.
    pub category: Category,
    /// The protocol used.
    pub protocol: Protocol,
    /// The models evaluated: name → where its checkpoint was and its training step.
    pub models: BTreeMap<String, ModelEntry>,
    /// The test objects' names.
    pub test_objects: Vec<String>,
    /// The viewpoint ranges of observations, actions and candidates.
    pub ranges: ViewpointRanges,
    /// One-step prediction rows (models, then references): uniformly random next viewpoints.
    pub prediction: Vec<PredictionRow>,
    /// One-step prediction rows for nearby moves: the next viewpoint within ±60° azimuth and ±30°
    /// elevation of the current one (the steps an agent takes), radius uniform.
    pub nearby: Vec<PredictionRow>,
    /// Object colour rows (models, then the constant guess).
    pub colour: Vec<ColourRow>,
    /// Reaching rows: the models with the paper's planner, the latent models with the refined
    /// planner (`<model> + CEM`), then the references.
    pub reaching: Vec<ReachRow>,
    /// Paired tests between reaching rows.
    pub comparisons: Vec<Comparison>,
    /// Every model row against the references it must beat ([`claims::baseline_tests`]);
    /// derived from the rows' values, so absent from older files and recomputed on reading.
    #[serde(default)]
    pub baseline_tests: Vec<claims::BaselineTest>,
    /// Multi-step reaching.
    pub multi_step: Vec<MultiStep>,
    /// Disentanglement per model.
    pub disentanglement: BTreeMap<String, Disentanglement>,
    /// Per model, its disentanglement against the true factors of the views (MIG, DCI, SAP);
    /// empty in files written before they were computed.
    #[serde(default)]
    pub factor_scores: BTreeMap<String, factors::FactorScores>,
    /// Median seconds of one plan, per model.
    pub plan_seconds: BTreeMap<String, f64>,
    /// Wall time of the whole category, seconds.
    pub seconds: f64,
}

/// A model of the evaluation.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelEntry {
    /// Its checkpoint file.
    pub checkpoint: PathBuf,
    /// Its training step.
    pub step: u64,
    /// Its trainable parameters.
    pub parameters: usize,
    /// How it was trained, from its configuration; absent from older files (`shapepose report`
    /// reads it from the run folder's `config.toml`).
    #[serde(default)]
    pub recipe: Option<ModelRecipe>,
}

/// How a model was trained, where that departs from the paper's protocol or the paper does not
/// say: its data, its GECO tolerance, its length and its seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelRecipe {
    /// Procedural training instance ids `[first, end)`.
    pub train_instances: [u64; 2],
    /// Whether real meshes (`[data.meshes]`) were trained on, instead of or among procedural ones.
    pub real_meshes: bool,
    /// GECO's tolerated sum of squared errors per image.
    pub tolerance: f64,
    /// How many times each pixel's chroma error counts in that sum (`geco.chroma_weight`; 1 in
    /// results written before it existed).
    #[serde(default = "crate::config::plain_chroma_weight")]
    pub chroma_weight: f64,
    /// Optimiser steps of the configuration.
    pub steps: u64,
    /// Samples per step.
    pub batch_size: usize,
    /// The learning rate's schedule.
    pub lr_schedule: crate::config::LrSchedule,
    /// The run's seed (weights, instances, viewpoints, latent noise).
    pub seed: u64,
    /// The belief transition fitted for the planner after training (`shapepose refit`), if any;
    /// absent from results written before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refit: Option<crate::checkpoint::RefitRecord>,
    /// Weight of the VAEsp's pose agreement in the loss (`geco.pose_agreement`); 0, the paper's,
    /// is what results written before it existed mean.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub pose_agreement: f64,
    /// Weight of the VAEsp's pose contrast in the loss (`geco.pose_contrast`); 0, the paper's,
    /// is what results written before it existed mean.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub pose_contrast: f64,
    /// Weight of the decoded images' `1 − SSIM` in the loss (`geco.ssim_weight`); 0, the
    /// paper's, is what results written before it existed mean.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub ssim_weight: f64,
    /// Where the run's first weights came from, for a fine-tune (`[train] init_from`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_from: Option<InitFrom>,
}

/// The checkpoint a fine-tune started from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InitFrom {
    /// The checkpoint file, as the run's configuration names it.
    pub checkpoint: PathBuf,
    /// Its training step, where the file could be read when the recipe was taken.
    pub step: Option<u64>,
}

fn is_zero(value: &f64) -> bool {
    *value == 0.0
}

impl ModelRecipe {
    /// The recipe of a run configured by `config` (without a refit: that is in the checkpoint's
    /// metadata, not the configuration); a fine-tune's source checkpoint is read for its step.
    pub fn of(config: &TrainConfig) -> Self {
        Self {
            train_instances: config.data.train_instances,
            real_meshes: config.data.meshes.is_some(),
            tolerance: config.geco.tolerance,
            chroma_weight: config.geco.chroma_weight,
            steps: config.train.steps,
            batch_size: config.train.batch_size,
            lr_schedule: config.train.lr_schedule,
            seed: config.seed,
            refit: None,
            pose_agreement: config.geco.pose_agreement,
            pose_contrast: config.geco.pose_contrast,
            ssim_weight: config.geco.ssim_weight,
            init_from: config.train.init_from.as_ref().map(|checkpoint| InitFrom {
                checkpoint: checkpoint.clone(),
                step: crate::checkpoint::Checkpoint::load(checkpoint)
                    .ok()
                    .map(|c| c.meta.step),
            }),
        }
    }
}

/// The models under `runs`, found through each checkpoint's own metadata (category and kind),
/// for `category`, in the paper's order. Folders without a checkpoint, and runs still training
/// (a `checkpoint.ckpt` short of its steps, no `model.ckpt`), are skipped; two checkpoints of the
/// same category and kind are an error.
pub fn find_models(runs: &Path, category: Category) -> Result<Vec<(ModelKind, PathBuf)>> {
    if !runs.is_dir() {
        bail!(
            "{} is not a folder; expected a folder of run folders (e.g. models/)",
            runs.display()
        );
    }
    let mut found: BTreeMap<usize, (ModelKind, PathBuf)> = BTreeMap::new();
    let mut entries: Vec<PathBuf> = std::fs::read_dir(runs)
        .with_context(|| format!("cannot list {}", runs.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    entries.sort();
    for dir in entries {
        let Ok(file) = checkpoint_file(&dir) else {
            continue;
        };
        let meta = Checkpoint::load(&file)?.meta;
        if meta.config.category != category {
            continue;
        }
        if !file.ends_with(crate::checkpoint::files::MODEL) && meta.step < meta.config.train.steps {
            tracing::info!(
                "skipping {}: a run still training (step {} of {}, no model.ckpt yet)",
                dir.display(),
                meta.step,
                meta.config.train.steps
            );
            continue;
        }
        let rank = ModelKind::ALL
            .iter()
            .position(|&k| k == meta.model)
            .expect("a known kind");
        if let Some((_, other)) = found.get(&rank) {
            bail!(
                "both {} and {} hold a {category} {}; keep one per category and model under {}",
                other.display(),
                file.display(),
                meta.model,
                runs.display()
            );
        }
        found.insert(rank, (meta.model, file));
    }
    Ok(found.into_values().collect())
}

/// The test objects with their names.
fn load_test_objects(objects: &TestObjects, library: &MeshLibrary) -> Result<Vec<(String, Mesh)>> {
    match objects {
        TestObjects::FromConfig => Ok(library.named_meshes(Split::Test)),
        TestObjects::Folder { path, options } => library::model_paths(path)?
            .iter()
            .map(|p| {
                obj::load(p, options)
                    .with_context(|| format!("test mesh {}", p.display()))
                    .map(|m| (library::model_name(p), m))
            })
            .collect(),
    }
}

/// A renderer and the test objects on it.
struct World {
    renderer: Renderer,
    meshes: Vec<GpuMesh>,
    names: Vec<String>,
    /// The same objects on a depth renderer, for the objects' silhouettes.
    depth_renderer: Renderer,
    depth_meshes: Vec<GpuMesh>,
}

impl World {
    /// The objects on a colour renderer with `msaa` samples (the models' own), and on a depth
    /// renderer for their silhouettes.
    fn new(objects: Vec<(String, Mesh)>, msaa: u32) -> Result<Self> {
        let open = |settings: RenderSettings| -> Result<(Renderer, Vec<GpuMesh>)> {
            let renderer = Renderer::new(settings)?;
            let meshes = objects
                .iter()
                .map(|(_, m)| renderer.upload(m))
                .collect::<Result<Vec<_>, _>>()?;
            Ok((renderer, meshes))
        };
        let (renderer, meshes) = open(RenderSettings {
            msaa_samples: msaa,
            ..RenderSettings::default()
        })?;
        let (depth_renderer, depth_meshes) = open(RenderSettings {
            msaa_samples: 1,
            output: crate::render::RenderOutput::Depth,
            ..RenderSettings::default()
        })?;
        Ok(Self {
            renderer,
            meshes,
            names: objects.into_iter().map(|(n, _)| n).collect(),
            depth_renderer,
            depth_meshes,
        })
    }

    /// Renders `(object, viewpoint)` pairs of `meshes` on `renderer`, in batches it accepts.
    fn render_on(
        renderer: &Renderer,
        meshes: &[GpuMesh],
        views: &[(usize, Viewpoint)],
    ) -> Result<ImageBatch> {
        let mut out = Vec::new();
        for chunk in views.chunks(MAX_VIEWS_PER_CALL.min(1024)) {
            let views: Vec<View<'_>> = chunk
                .iter()
                .map(|&(object, viewpoint)| View {
                    mesh: &meshes[object],
                    pose: viewpoint.pose(),
                })
                .collect();
            out.extend(renderer.render(&views)?.into_vec());
        }
        Ok(ImageBatch::from_planar(out)?)
    }

    /// Renders `(object, viewpoint)` pairs.
    fn render(&self, views: &[(usize, Viewpoint)]) -> Result<ImageBatch> {
        Self::render_on(&self.renderer, &self.meshes, views)
    }

    /// The silhouette (one flag per pixel) of each `(object, viewpoint)` pair.
    fn masks(&self, views: &[(usize, Viewpoint)]) -> Result<Vec<Vec<bool>>> {
        let depths = Self::render_on(&self.depth_renderer, &self.depth_meshes, views)?;
        Ok((0..depths.len())
            .map(|i| {
                crate::render::decode_depth(depths.view(i))
                    .iter()
                    .map(|&z| z > 0.0)
                    .collect()
            })
            .collect())
    }

    fn scene(&self, object: usize) -> Scene<'_> {
        Scene {
            renderer: &self.renderer,
            mesh: &self.meshes[object],
        }
    }
}

/// Runs the evaluation of every category in `options` and writes the reports; with more than one
/// category also `summary.md` and `summary.json` in `options.out`.
pub fn evaluate(options: &EvalOptions) -> Result<Vec<CategoryResults>> {
    let started = Instant::now();
    let (device, _) = options.device.open(false)?;
    let several = options.categories.len() > 1;
    let mut all = Vec::new();
    for &category in &options.categories {
        let out = if several {
            options.out.join(category.name())
        } else {
            options.out.clone()
        };
        let results = evaluate_category(options, category, &device, &out)?;
        all.push(results);
    }
    if several {
        report::write_summary(&options.out, &all, started.elapsed().as_secs_f64())?;
    }
    tracing::info!(
        "evaluated {} categories in {}; report in {}",
        all.len(),
        format_duration(started.elapsed().as_secs_f64()),
        options.out.display()
    );
    Ok(all)
}

/// Fails, saying which flag is wrong, on a protocol the experiments cannot run.
fn check_protocol(protocol: &Protocol) -> Result<()> {
    ensure!(
        protocol.observations >= 1,
        "--observations must be at least 1"
    );
    ensure!(protocol.meshes >= 1, "--meshes must be at least 1");
    ensure!(
        (1..=crate::agent::MAX_CANDIDATES).contains(&protocol.candidates),
        "--candidates must be between 1 and {}, got {}",
        crate::agent::MAX_CANDIDATES,
        protocol.candidates
    );
    Ok(())
}

/// The checkpoints found and the agents loaded from them, in the same order.
type LoadedModels = (Vec<(ModelKind, PathBuf)>, Vec<(ModelKind, Agent)>);

/// The agents of every model of `category` under `runs`, with their checkpoints; fails where
/// there is none.
fn load_agents(runs: &Path, category: Category, device: &Device) -> Result<LoadedModels> {
    let found = find_models(runs, category)?;
    if found.is_empty() {
        bail!(
            "{} holds no {category} model; expected run folders such as {}/{category}-vaesp written by `shapepose train`",
            runs.display(),
            runs.display()
        );
    }
    let agents = found
        .iter()
        .map(|(kind, path)| Ok((*kind, Agent::load(path, device)?)))
        .collect::<Result<Vec<_>>>()?;
    Ok((found, agents))
}

/// The test world of the models' configuration `reference`: its meshes, the test objects the
/// options name (at least one; with one, the reaching tasks show the agent its own object and the
/// disentanglement experiments, which compare objects, are not run), and the training objects'
/// reference images.
fn test_world(
    options: &EvalOptions,
    reference: &TrainConfig,
    ranges: &ViewpointRanges,
) -> Result<(World, TrainingReference)> {
    let library =
        MeshLibrary::open(reference.mesh_selection()).context("cannot load the models' meshes")?;
    let objects = load_test_objects(&options.test_objects, &library)?;
    ensure!(
        !objects.is_empty(),
        "the evaluation needs at least one test object"
    );
    let world = World::new(objects, reference.data.msaa)?;
    let training =
        training_reference(&library, reference.data.msaa, ranges, options.protocol.seed)?;
    Ok((world, training))
}

/// Each model's checkpoint, training step and parameters, by model name.
fn model_entries(
    found: &[(ModelKind, PathBuf)],
    agents: &[(ModelKind, Agent)],
) -> BTreeMap<String, ModelEntry> {
    found
        .iter()
        .zip(agents)
        .map(|((kind, path), (_, agent))| {
            (
                kind.name().to_string(),
                ModelEntry {
                    checkpoint: path.clone(),
                    step: agent.meta().step,
                    parameters: agent.meta().parameters,
                    recipe: Some(ModelRecipe {
                        refit: agent.meta().refit,
                        ..ModelRecipe::of(agent.config())
                    }),
                },
            )
        })
        .collect()
}

fn evaluate_category(
    options: &EvalOptions,
    category: Category,
    device: &Device,
    out: &Path,
) -> Result<CategoryResults> {
    let started = Instant::now();
    let mut protocol = options.protocol;
    check_protocol(&protocol)?;
    // The image-space rows score a subset of the candidates: results.json records its real size.
    protocol.image_space_candidates = protocol.image_space_candidates.min(protocol.candidates);
    let (found, agents) = load_agents(&options.runs, category, device)?;
    let reference = agents[0].1.config().clone();
    let ranges = reference.data.viewpoint_ranges();
    for (kind, agent) in &agents {
        let data = &agent.config().data;
        if (data.test_instances, &data.meshes)
            != (reference.data.test_instances, &reference.data.meshes)
        {
            tracing::warn!(
                "the {kind}'s test instances differ from the {}'s; using the {}'s",
                agents[0].0,
                agents[0].0
            );
        }
    }
    let (world, training) = test_world(options, &reference, &ranges)?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    tracing::info!(
        "evaluating {} {category} models ({}) on {} test objects: {} observations, {} meshes × {} candidates",
        agents.len(),
        agents
            .iter()
            .map(|(k, _)| k.name())
            .collect::<Vec<_>>()
            .join(", "),
        world.names.len(),
        protocol.observations,
        protocol.meshes,
        protocol.candidates
    );

    let random_moves = random_moves(&world, &ranges, &protocol)?;
    let (prediction, qualitative) =
        one_step_prediction(&agents, &world, &random_moves, &training.mean_image)?;
    crate::render::save_png(&qualitative, &out.join("predictions.png"))?;
    let (nearby, nearby_sheet) = one_step_prediction(
        &agents,
        &world,
        &nearby_moves(&world, &ranges, &protocol)?,
        &training.mean_image,
    )?;
    crate::render::save_png(&nearby_sheet, &out.join("predictions-nearby.png"))?;
    let colour = object_colour(&agents, &world, &random_moves, training.mean_colour)?;
    let (reaching, multi_step, plan_seconds, reach_sheet) =
        reaching(&agents, &world, &ranges, &protocol)?;
    crate::render::save_png(&reach_sheet, &out.join("reaching.png"))?;
    let comparisons = compare_rows(&reaching);
    let mut disentanglement = BTreeMap::new();
    let mut factor_scores = BTreeMap::new();
    // Shape against pose needs two shapes: with one test object the sections say so instead.
    let comparable = world.meshes.len() >= 2;
    for (kind, agent) in agents.iter().filter(|_| comparable) {
        let (score, violin) = latent_experiment(agent, &world, &ranges, &protocol)?;
        crate::render::save_png(&violin, &out.join(format!("violin-{kind}.png")))?;
        disentanglement.insert(kind.name().to_string(), score);
        let scores = factors::factor_experiment(agent, &world, &ranges, &protocol)?;
        factor_scores.insert(kind.name().to_string(), scores);
    }
    if let Some((_, vaesp)) = agents
        .iter()
        .find(|(k, _)| *k == ModelKind::Vaesp && comparable)
    {
        let grid = swap_grid(vaesp, &world, &ranges, protocol.seed)?;
        crate::render::save_png(&grid, &out.join("swap-grid.png"))?;
    }
    let mut results = CategoryResults {
        category,
        protocol,
        models: model_entries(&found, &agents),
        test_objects: world.names.clone(),
        ranges,
        prediction,
        nearby,
        colour,
        reaching,
        comparisons,
        baseline_tests: Vec::new(),
        multi_step,
        disentanglement,
        factor_scores,
        plan_seconds,
        seconds: started.elapsed().as_secs_f64(),
    };
    results.baseline_tests = claims::baseline_tests(&results);
    report::write_category(out, &results)?;
    tracing::info!(
        "{category}: done in {}; wrote {}",
        format_duration(results.seconds),
        out.join("report.md").display()
    );
    Ok(results)
}

/// A ChaCha8 stream for one experiment of the protocol.
fn stream(seed: u64, experiment: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6576_616c_0000_0000);
    rng.set_stream(experiment);
    rng
}

/// One observation of a one-step experiment: the test object, its viewpoint and the next one.
type Move = (usize, Viewpoint, Viewpoint);

/// The paper's one-step observations: a random test object at a random viewpoint, and a uniformly
/// random next viewpoint in the ranges.
fn random_moves(world: &World, ranges: &ViewpointRanges, protocol: &Protocol) -> Result<Vec<Move>> {
    let mut rng = stream(protocol.seed, 1);
    let mut sampler = ViewpointSampler::new(*ranges, rng.random())?;
    Ok((0..protocol.observations)
        .map(|_| {
            let object = rng.random_range(0..world.meshes.len());
            (object, sampler.sample(), sampler.sample())
        })
        .collect())
}

/// Largest azimuth change of a nearby move, degrees.
pub const NEARBY_AZIMUTH: f32 = 60.0;

/// Largest elevation change of a nearby move, degrees.
pub const NEARBY_ELEVATION: f32 = 30.0;

/// Nearby one-step observations: a random test object at a random viewpoint, and a next viewpoint
/// within ±[`NEARBY_AZIMUTH`] azimuth and ±[`NEARBY_ELEVATION`] elevation of it (clamped to the
/// elevation range), radius uniform in its range.
fn nearby_moves(world: &World, ranges: &ViewpointRanges, protocol: &Protocol) -> Result<Vec<Move>> {
    let mut rng = stream(protocol.seed, 4);
    let mut sampler = ViewpointSampler::new(*ranges, rng.random())?;
    let mut offsets = ViewpointSampler::new(
        ViewpointRanges {
            azimuth: [-NEARBY_AZIMUTH, NEARBY_AZIMUTH],
            elevation: [-NEARBY_ELEVATION, NEARBY_ELEVATION],
            radius: ranges.radius,
        },
        rng.random(),
    )?;
    Ok((0..protocol.observations)
        .map(|_| {
            let object = rng.random_range(0..world.meshes.len());
            let first = sampler.sample();
            let offset = offsets.sample();
            let [lo, hi] = ranges.elevation;
            let next = Viewpoint {
                azimuth: first.azimuth + offset.azimuth,
                elevation: (first.elevation + offset.elevation).clamp(lo, hi),
                radius: offset.radius,
            };
            (object, first, next)
        })
        .collect())
}

/// Scores each model's one-step predictions of `moves` against the rendered next views, beside
/// the references *no motion* and the *mean training image* `mean`; with a sheet of the first
/// eight observations.
fn one_step_prediction(
    agents: &[(ModelKind, Agent)],
    world: &World,
    moves: &[Move],
    mean: &ImageBatch,
) -> Result<(Vec<PredictionRow>, RgbImage)> {
    let MoveViews {
        firsts,
        nexts,
        actions,
        next_poses,
    } = MoveViews::render(world, moves)?;
    let next_masks = world.masks(&moves.iter().map(|&(o, _, v)| (o, v)).collect::<Vec<_>>())?;

    let score = |name: &str, predicted: &ImageBatch| -> PredictionRow {
        let (mut mse_values, mut ssim_values, mut object_mse_values, mut object_ssim_values) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (i, mask) in next_masks.iter().enumerate().take(predicted.len()) {
            let (p, truth) = (predicted.view(i), nexts.view(i));
            mse_values.push(mse(p, truth));
            object_mse_values.push(masked_mse(p, truth, mask));
            // One SSIM map for both; a view with no object pixel (the object outside the frame)
            // has no windows that see it.
            let (whole, object) = view_ssim_with_object(p, truth, mask);
            ssim_values.push(whole);
            object_ssim_values.extend(object);
        }
        PredictionRow {
            name: name.to_string(),
            mse: Stat::of(&mse_values),
            ssim: Stat::of(&ssim_values),
            object_mse: Stat::of(&object_mse_values),
            object_ssim: Some(Stat::of(&object_ssim_values)),
            mse_values,
            ssim_values,
            object_mse_values,
            object_ssim_values,
        }
    };
    let mut rows = Vec::new();
    let mut predictions = Vec::new();
    for (kind, agent) in agents {
        let t = Instant::now();
        let predicted = agent.predict_views(&firsts, &actions, &next_poses)?;
        tracing::info!(
            "one-step prediction: {kind} on {} observations in {:.1} s",
            predicted.len(),
            t.elapsed().as_secs_f64()
        );
        rows.push(score(kind.name(), &predicted));
        predictions.push(predicted);
    }
    rows.push(score("no motion", &firsts));
    let repeated = ImageBatch::from_planar(mean.as_slice().repeat(nexts.len()))?;
    rows.push(score("mean training image", &repeated));

    // Qualitative: the first eight observations, as columns; rows input, truth, each model.
    let sheet = prediction_sheet([&firsts, &nexts].into_iter().chain(&predictions), 8);
    Ok((rows, sheet))
}

/// What a set of moves shows and asks: the rendered current and next views, the action between
/// them and the next pose (the GQN draws absolute poses).
struct MoveViews {
    firsts: ImageBatch,
    nexts: ImageBatch,
    actions: Vec<Action>,
    next_poses: Vec<Pose>,
}

impl MoveViews {
    fn render(world: &World, moves: &[Move]) -> Result<Self> {
        Ok(Self {
            firsts: world.render(&moves.iter().map(|&(o, v, _)| (o, v)).collect::<Vec<_>>())?,
            nexts: world.render(&moves.iter().map(|&(o, _, v)| (o, v)).collect::<Vec<_>>())?,
            actions: moves
                .iter()
                .map(|(_, a, b)| a.pose().action_to(&b.pose()))
                .collect(),
            next_poses: moves.iter().map(|(_, _, b)| b.pose()).collect(),
        })
    }
}

/// A contact sheet of the first `columns` views of each batch, one row per batch.
fn prediction_sheet<'a>(
    batches: impl IntoIterator<Item = &'a ImageBatch>,
    columns: usize,
) -> RgbImage {
    let batches: Vec<_> = batches.into_iter().collect();
    let shown = batches
        .iter()
        .map(|b| b.len())
        .min()
        .unwrap_or(0)
        .min(columns);
    let tiles: Vec<_> = batches
        .iter()
        .flat_map(|batch| (0..shown).map(|i| batch.to_image(i)))
        .collect();
    crate::render::contact_sheet(&tiles, shown)
}

/// What `shapepose sheet` draws: the same unseen test observations predicted by several models,
/// for comparing them by eye (the README's before/after sheets: the paper protocol's model and
/// the generalising one).
#[derive(Debug, Clone)]
pub struct SheetOptions {
    /// Run folders (or shipped models), one row each in this order; all of `category`.
    pub runs: Vec<PathBuf>,
    /// The category whose test objects (the first run's configuration's) are drawn.
    pub category: Category,
    /// Observations, one column each: `eval`'s first ones for the same seed.
    pub columns: usize,
    /// Nearby moves (`eval`'s nearby row) instead of the paper's uniform ones.
    pub nearby: bool,
    /// `eval`'s seed.
    pub seed: u64,
    /// Where the models run.
    pub device: ComputeDevice,
}

/// The most columns a sheet draws.
pub const SHEET_MAX_COLUMNS: usize = 32;

/// The sheet of [`SheetOptions`]: rows input view, true next view, then each run's one-step
/// prediction; columns `eval`'s first `columns` observations of the test objects for the seed.
pub fn comparison_sheet(options: &SheetOptions) -> Result<RgbImage> {
    ensure!(!options.runs.is_empty(), "a sheet needs at least one run");
    ensure!(
        (1..=SHEET_MAX_COLUMNS).contains(&options.columns),
        "a sheet has 1 to {SHEET_MAX_COLUMNS} columns; asked for {}",
        options.columns
    );
    let (device, _) = options.device.open(false)?;
    let agents = options
        .runs
        .iter()
        .map(|run| {
            let agent = Agent::load(run, &device)?;
            let category = agent.config().category;
            ensure!(
                category == options.category,
                "{} holds a {category} model; the sheet is of {}",
                run.display(),
                options.category
            );
            Ok(agent)
        })
        .collect::<Result<Vec<_>>>()?;
    let reference = agents[0].config();
    let ranges = reference.data.viewpoint_ranges();
    let library =
        MeshLibrary::open(reference.mesh_selection()).context("cannot load the models' meshes")?;
    let objects = load_test_objects(&TestObjects::FromConfig, &library)?;
    let world = World::new(objects, reference.data.msaa)?;
    let protocol = Protocol {
        observations: options.columns,
        seed: options.seed,
        ..Protocol::default()
    };
    let moves = if options.nearby {
        nearby_moves(&world, &ranges, &protocol)?
    } else {
        random_moves(&world, &ranges, &protocol)?
    };
    let views = MoveViews::render(&world, &moves)?;
    let predictions = agents
        .iter()
        .map(|agent| agent.predict_views(&views.firsts, &views.actions, &views.next_poses))
        .collect::<Result<Vec<_>>>()?;
    Ok(prediction_sheet(
        [&views.firsts, &views.nexts]
            .into_iter()
            .chain(&predictions),
        options.columns,
    ))
}

/// What the training objects look like on average: the best constant predictions a model could
/// learn without looking at its input.
struct TrainingReference {
    /// The mean training view.
    mean_image: ImageBatch,
    /// The mean colour over the training objects' own pixels.
    mean_colour: [f64; 3],
}

/// The mean of 512 training views (training instances at random viewpoints) and the mean colour
/// over their objects' pixels.
fn training_reference(
    library: &MeshLibrary,
    msaa: u32,
    ranges: &ViewpointRanges,
    seed: u64,
) -> Result<TrainingReference> {
    let [lo, hi] = library.ids(Split::Train);
    let objects = (lo..hi)
        .map(|id| (id.to_string(), library.mesh(Split::Train, id)))
        .collect();
    let world = World::new(objects, msaa)?;
    let mut rng = stream(seed, 2);
    let mut sampler = ViewpointSampler::new(*ranges, rng.random())?;
    let count = 512;
    let views: Vec<(usize, Viewpoint)> = (0..count)
        .map(|_| (rng.random_range(0..world.meshes.len()), sampler.sample()))
        .collect();
    let batch = world.render(&views)?;
    let masks = world.masks(&views)?;
    let mean = batch.mean_view();
    let (mut colour, mut lit) = ([0.0f64; 3], 0usize);
    for (i, mask) in masks.iter().enumerate() {
        let plane = mask.len();
        for p in (0..plane).filter(|&p| mask[p]) {
            for (c, sum) in colour.iter_mut().enumerate() {
                *sum += f64::from(batch.view(i)[c * plane + p]);
            }
            lit += 1;
        }
    }
    ensure!(lit > 0, "no training view shows its object");
    Ok(TrainingReference {
        mean_image: ImageBatch::from_planar(mean.into_iter().map(|v| v.clamp(0.0, 1.0)).collect())?,
        mean_colour: colour.map(|sum| sum / lit as f64),
    })
}

/// The object colour experiment: each model reconstructs the first view of every move (a
/// prediction with no camera move), and the mean colour over the true object's pixels is compared
/// with the truth's; the reference is the training objects' mean colour, guessed for every object.
fn object_colour(
    agents: &[(ModelKind, Agent)],
    world: &World,
    moves: &[Move],
    constant_guess: [f64; 3],
) -> Result<Vec<ColourRow>> {
    let views: Vec<(usize, Viewpoint)> = moves.iter().map(|&(o, v, _)| (o, v)).collect();
    let truths = world.render(&views)?;
    let masks = world.masks(&views)?;
    let true_colours: Vec<Option<[f64; 3]>> = masks
        .iter()
        .enumerate()
        .map(|(i, mask)| metrics::masked_mean_colour(truths.view(i), mask))
        .collect();
    let errors = |colour_of: &dyn Fn(usize) -> [f64; 3]| -> Vec<f64> {
        true_colours
            .iter()
            .enumerate()
            .filter_map(|(i, truth)| truth.map(|t| metrics::colour_error(colour_of(i), t)))
            .collect()
    };
    let guess = errors(&|_| constant_guess);
    let guess_mean = mean_std(&guess).0;
    let row = |name: &str, values: Vec<f64>| {
        let error = Stat::of(&values);
        ColourRow {
            name: name.to_string(),
            ratio_to_constant_guess: error.mean / guess_mean,
            error,
            values,
        }
    };
    let stay: Vec<Pose> = views.iter().map(|(_, v)| v.pose()).collect();
    let zero: Vec<_> = stay.iter().map(|p| p.action_to(p)).collect();
    let mut rows = Vec::new();
    for (kind, agent) in agents {
        let reconstructed = agent.predict_views(&truths, &zero, &stay)?;
        let values = errors(&|i| {
            metrics::masked_mean_colour(reconstructed.view(i), &masks[i])
                .expect("only views whose mask is not empty are scored")
        });
        rows.push(row(kind.name(), values));
    }
    rows.push(row("constant guess", guess));
    Ok(rows)
}

/// Angle between the camera directions of two viewpoints, degrees.
pub fn angular_error(a: &Viewpoint, b: &Viewpoint) -> f64 {
    let (p, q) = (a.pose().position.normalize(), b.pose().position.normalize());
    f64::from(p.dot(q).clamp(-1.0, 1.0)).acos().to_degrees()
}

/// One reaching task: the agent's object, where it starts, and what it is shown.
struct ReachTask {
    object: usize,
    start: Viewpoint,
    preferred_object: usize,
    preferred: Viewpoint,
}

type ReachOutcome = (
    Vec<ReachRow>,
    Vec<MultiStep>,
    BTreeMap<String, f64>,
    RgbImage,
);

/// Tasks of the reaching sheet (`reaching.png`), the first of the experiment.
const REACH_SHEET_TASKS: usize = 4;

/// `count` reaching tasks: the agent's objects in turn, each shown another object (its own where
/// the world holds one), from random start and preferred viewpoints.
fn reach_tasks(
    world: &World,
    ranges: &ViewpointRanges,
    count: usize,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<ReachTask>> {
    let n_objects = world.meshes.len();
    let mut sampler = ViewpointSampler::new(*ranges, rng.random())?;
    Ok((0..count)
        .map(|m| {
            let object = m % n_objects;
            let other = rng.random_range(0..n_objects.max(2) - 1);
            ReachTask {
                object,
                start: sampler.sample(),
                preferred_object: if n_objects == 1 {
                    object
                } else if other >= object {
                    other + 1
                } else {
                    other
                },
                preferred: sampler.sample(),
            }
        })
        .collect())
}

/// The planner's options for a model of `kind` in the reaching experiment: the CEM rounds of the
/// protocol (none for the GQN, whose image-space scoring costs too much for them) over
/// `candidates` drawn from `seed`.
fn reach_plan_options(
    kind: ModelKind,
    protocol: &Protocol,
    ranges: &ViewpointRanges,
    candidates: usize,
    seed: u64,
) -> PlanOptions {
    PlanOptions {
        candidates,
        seed,
        ranges: Some(*ranges),
        keep_best: 1,
        refine_rounds: if kind == ModelKind::Gqn {
            0
        } else {
            protocol.refine_rounds
        },
        samples: protocol.samples,
        anchor_width_deg: protocol.anchor_width_deg,
    }
}

/// One task's rendered images: the preferred image (the other object), the target (the agent's
/// object at the preferred viewpoint) and the start view.
struct TaskViews<'a> {
    world: &'a World,
    task: &'a ReachTask,
    preferred: ImageBatch,
    target: ImageBatch,
    start: ImageBatch,
}

impl<'a> TaskViews<'a> {
    fn render(world: &'a World, task: &'a ReachTask) -> Result<Self> {
        let images = world.render(&[
            (task.preferred_object, task.preferred),
            (task.object, task.preferred),
            (task.object, task.start),
        ])?;
        let one = |i: usize| ImageBatch::from_planar(images.view(i).to_vec());
        Ok(Self {
            world,
            task,
            preferred: one(0)?,
            target: one(1)?,
            start: one(2)?,
        })
    }

    /// The MSE of the agent's object seen from `viewpoint` against the target, and the angle
    /// between `viewpoint` and the preferred one.
    fn score(&self, viewpoint: &Viewpoint) -> Result<(f64, f64)> {
        let reached = self.world.render(&[(self.task.object, *viewpoint)])?;
        Ok((
            mse(reached.view(0), self.target.view(0)),
            angular_error(viewpoint, &self.task.preferred),
        ))
    }

    /// The scores of the three reference rows ([`claims::REACH_REFERENCES`]): a candidate drawn
    /// uniformly at random from `candidates` (what acting without a model reaches); the oracle,
    /// the candidate whose true render is closest to the target (the best any planner over them
    /// can do); and the oracle that does not know the azimuth, the candidate whose true render is
    /// closest on average to the agent's own object seen from the preferred elevation and radius
    /// at every azimuth of a ring of [`AZIMUTH_BLIND_VIEWS`] (its angle: the mean angle to those
    /// views). On objects of revolution whose marks (a label's logo) sit at a random azimuth on
    /// each instance (bottles, cans), another object's view says nothing of where the agent's
    /// own marks will be: no planner that reads the pose from another object's view can expect to
    /// do better than the third row, while the oracle, which renders the agent's own object, can.
    /// On a plain object of revolution (the procedural bowls) the two oracles agree; on a mug,
    /// whose handle gives the azimuth away, the third bounds nothing, nor where the preferred
    /// image shows the agent's own object (a test set of one). The ring's fixed azimuths make the
    /// mean a little low for a candidate near one of them: the bound errs low.
    fn references(
        &self,
        candidates: &[Viewpoint],
        rng: &mut ChaCha8Rng,
    ) -> Result<[(f64, f64); 3]> {
        let random = candidates[rng.random_range(0..candidates.len())];
        let goal = self.task.preferred;
        let ring = (0..AZIMUTH_BLIND_VIEWS)
            .map(|i| {
                let azimuth = -180.0 + 360.0 * i as f32 / AZIMUTH_BLIND_VIEWS as f32;
                Viewpoint::new(azimuth, goal.elevation, goal.radius)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let own: Vec<_> = ring.iter().map(|&v| (self.task.object, v)).collect();
        let ring_views = self.world.render(&own)?;
        let [(best, best_mse), (blind, blind_mse)] = oracles(
            self.world,
            self.task.object,
            candidates,
            &self.target,
            &ring_views,
        )?;
        let ring_angle =
            ring.iter().map(|v| angular_error(&blind, v)).sum::<f64>() / ring.len() as f64;
        Ok([
            self.score(&random)?,
            (best_mse, angular_error(&best, &goal)),
            (blind_mse, ring_angle),
        ])
    }

    /// Per agent, the MSE and angle of the candidate a perfect transition would choose: the one
    /// whose true render's posterior has the lowest latent EFE toward the preferred image
    /// ([`Agent::encoded_efe`]). Between the model's own row and the oracle, this row splits a
    /// reaching error into the transition's share (model row minus this one) and the encoder's
    /// (this one minus the oracle: the preferred image's pose latent is not the one the agent's
    /// own object has at that viewpoint).
    fn encoded_choices(
        &self,
        agents: &[&Agent],
        candidates: &[Viewpoint],
    ) -> Result<Vec<(f64, f64)>> {
        let own: Vec<_> = candidates.iter().map(|&v| (self.task.object, v)).collect();
        let rendered = self.world.render(&own)?;
        agents
            .iter()
            .map(|agent| {
                let efe = agent.encoded_efe(&self.preferred, &rendered)?;
                // The planner's own choice rule: the lowest EFE, NaN worst, ties to the first.
                let best = crate::agent::search::lowest(&efe, 1)[0];
                ensure!(
                    !efe[best].is_nan(),
                    "every encoded candidate's EFE is NaN: the encoder's outputs are not finite"
                );
                Ok((
                    mse(rendered.view(best), self.target.view(0)),
                    angular_error(&candidates[best], &self.task.preferred),
                ))
            })
            .collect()
    }

    /// The MSE and angle after each step of a closed loop from the start view.
    fn closed_loop(
        &self,
        agent: &Agent,
        steps: usize,
        options: &PlanOptions,
    ) -> Result<Vec<(f64, f64)>> {
        let trajectory = agent.reach(
            &self.world.scene(self.task.object),
            self.task.start,
            &self.preferred,
            steps,
            options,
        )?;
        Ok(trajectory
            .iter()
            .map(|step| {
                (
                    mse(step.observation.view(0), self.target.view(0)),
                    angular_error(&step.viewpoint, &self.task.preferred),
                )
            })
            .collect())
    }

    /// The task's row of the reaching sheet: the preferred image, the start view, then per model
    /// the view it reached and the view it imagined there.
    fn sheet_row(&self, reached: Vec<(Viewpoint, RgbImage)>) -> Result<Vec<RgbImage>> {
        let mut tiles = vec![self.preferred.to_image(0), self.start.to_image(0)];
        for (viewpoint, imagined) in reached {
            tiles.push(
                self.world
                    .render(&[(self.task.object, viewpoint)])?
                    .to_image(0),
            );
            tiles.push(imagined);
        }
        Ok(tiles)
    }
}

/// The reaching experiment's figures as they accumulate: per row (the models, their refined
/// planners, then the references) one MSE and angle per task; per model the closed loop's
/// per step, and its plan times.
struct ReachTally {
    names: Vec<String>,
    mse: Vec<Vec<f64>>,
    angular: Vec<Vec<f64>>,
    per_step: Vec<Vec<Vec<(f64, f64)>>>,
    plan_seconds: Vec<Vec<f64>>,
}

impl ReachTally {
    /// A tally of the rows `names` (the first `models` of them the models, which also plan the
    /// closed loop of `steps`), then the [`claims::REACH_REFERENCES`].
    fn new(names: Vec<String>, models: usize, steps: usize) -> Self {
        let names: Vec<String> = names
            .into_iter()
            .chain(claims::REACH_REFERENCES.map(String::from))
            .collect();
        Self {
            mse: vec![Vec::new(); names.len()],
            angular: vec![Vec::new(); names.len()],
            per_step: vec![vec![Vec::new(); steps]; models],
            plan_seconds: vec![Vec::new(); models],
            names,
        }
    }

    fn random_row(&self) -> usize {
        self.names.len() - 3
    }

    fn oracle_row(&self) -> usize {
        self.names.len() - 2
    }

    fn azimuth_blind_row(&self) -> usize {
        self.names.len() - 1
    }

    fn record(&mut self, row: usize, (mse, angle): (f64, f64)) {
        self.mse[row].push(mse);
        self.angular[row].push(angle);
    }

    fn record_closed_loop(&mut self, model: usize, steps: Vec<(f64, f64)>) {
        for (s, figures) in steps.into_iter().enumerate() {
            self.per_step[model][s].push(figures);
        }
    }

    /// The rows, the closed loop's rows (none without steps) and each model's median plan time.
    fn finish(self) -> (Vec<ReachRow>, Vec<MultiStep>, BTreeMap<String, f64>) {
        let stats = |values: &[Vec<f64>]| values.iter().map(|v| Stat::of(v)).collect();
        let multi_step = self
            .names
            .iter()
            .zip(&self.per_step)
            .filter(|(_, steps)| !steps.is_empty())
            .map(|(name, steps)| {
                let values = |part: fn(&(f64, f64)) -> f64| -> Vec<Vec<f64>> {
                    steps.iter().map(|v| v.iter().map(part).collect()).collect()
                };
                let (mse_values, angular_values) = (values(|p| p.0), values(|p| p.1));
                MultiStep {
                    name: name.clone(),
                    mse: stats(&mse_values),
                    angular_error: stats(&angular_values),
                    mse_values,
                    angular_values,
                }
            })
            .collect();
        let plan_seconds = self
            .names
            .iter()
            .zip(self.plan_seconds)
            .map(|(name, mut times)| {
                times.sort_by(f64::total_cmp);
                (name.clone(), times[times.len() / 2])
            })
            .collect();
        let rows = self
            .names
            .into_iter()
            .zip(self.mse.into_iter().zip(self.angular))
            .map(|(name, (mse_values, angular_values))| ReachRow {
                name,
                mse: Stat::of(&mse_values),
                angular_error: Stat::of(&angular_values),
                mse_values,
                angular_values,
            })
            .collect();
        (rows, multi_step, plan_seconds)
    }
}

fn reaching(
    agents: &[(ModelKind, Agent)],
    world: &World,
    ranges: &ViewpointRanges,
    protocol: &Protocol,
) -> Result<ReachOutcome> {
    let mut rng = stream(protocol.seed, 3);
    let tasks = reach_tasks(world, ranges, protocol.meshes, &mut rng)?;
    // The latent models plan a second time with the refined planner over the same budget (the
    // GQN's image-space scoring costs too much for a second pass).
    let refined: Vec<usize> = (0..agents.len())
        .filter(|&a| protocol.refine_rounds > 0 && agents[a].0 != ModelKind::Gqn)
        .collect();
    // The latent models plan a third time by the GQN's image-space criterion, over the first
    // `image_candidates` of the same candidates.
    let image_candidates = protocol.image_space_candidates;
    let image_space: Vec<usize> = (0..agents.len())
        .filter(|&a| image_candidates > 0 && agents[a].0 != ModelKind::Gqn)
        .collect();
    let names = agents
        .iter()
        .map(|(k, _)| k.name().to_string())
        .chain(refined.iter().map(|&a| refined_name(agents[a].0)))
        .chain(image_space.iter().map(|&a| image_space_name(agents[a].0)))
        .chain(image_space.iter().map(|&a| encoded_name(agents[a].0)))
        .collect();
    let steps = protocol.reach_steps;
    let mut tally = ReachTally::new(names, agents.len(), steps);
    let mut sheet_tiles = Vec::new();
    let mut progress = ProgressLog::new("reaching: meshes", tasks.len());
    for (m, task) in tasks.iter().enumerate() {
        let draw_seed = protocol.seed ^ (m as u64 + 1) << 20;
        let candidates =
            ViewpointSampler::new(*ranges, draw_seed)?.sample_many(protocol.candidates);
        let views = TaskViews::render(world, task)?;
        let mut reached_views = Vec::new();
        for (a, (kind, agent)) in agents.iter().enumerate() {
            let plan = agent.plan_over(
                &views.start,
                &task.start.pose(),
                &views.preferred,
                &candidates,
                1,
                agent.criterion(),
            )?;
            tally.plan_seconds[a].push(plan.seconds);
            tally.record(a, views.score(&plan.chosen.viewpoint)?);
            if m < REACH_SHEET_TASKS {
                reached_views.push((plan.chosen.viewpoint, plan.imagined.to_image(0)));
            }
            if steps > 0 {
                let loop_seed = protocol.seed ^ (m as u64 + 1) << 40;
                let options = reach_plan_options(
                    *kind,
                    protocol,
                    ranges,
                    protocol.reach_step_candidates,
                    loop_seed,
                );
                tally.record_closed_loop(a, views.closed_loop(agent, steps, &options)?);
            }
        }
        for (r, &a) in refined.iter().enumerate() {
            let (kind, agent) = &agents[a];
            let options =
                reach_plan_options(*kind, protocol, ranges, protocol.candidates, draw_seed);
            let plan = agent.plan(&views.start, &task.start.pose(), &views.preferred, &options)?;
            tally.record(agents.len() + r, views.score(&plan.chosen.viewpoint)?);
        }
        for (r, &a) in image_space.iter().enumerate() {
            let plan = agents[a].1.plan_over(
                &views.start,
                &task.start.pose(),
                &views.preferred,
                &candidates[..image_candidates],
                1,
                Criterion::Image,
            )?;
            let row = agents.len() + refined.len() + r;
            tally.record(row, views.score(&plan.chosen.viewpoint)?);
        }
        if !image_space.is_empty() {
            let latent_agents: Vec<&Agent> = image_space.iter().map(|&a| &agents[a].1).collect();
            let choices = views.encoded_choices(&latent_agents, &candidates[..image_candidates])?;
            for (r, figures) in choices.into_iter().enumerate() {
                tally.record(
                    agents.len() + refined.len() + image_space.len() + r,
                    figures,
                );
            }
        }
        let [random, best, blind] = views.references(&candidates, &mut rng)?;
        tally.record(tally.random_row(), random);
        tally.record(tally.oracle_row(), best);
        tally.record(tally.azimuth_blind_row(), blind);
        if m < REACH_SHEET_TASKS {
            sheet_tiles.extend(views.sheet_row(reached_views)?);
        }
        progress.tick(m + 1);
    }
    let (rows, multi_step, plan_seconds) = tally.finish();
    let columns = 2 + 2 * agents.len();
    Ok((
        rows,
        multi_step,
        plan_seconds,
        crate::render::contact_sheet(&sheet_tiles, columns),
    ))
}

/// Azimuths of the targets the oracle that does not know the azimuth scores against
/// ([`TaskViews::references`]), 22.5° apart.
pub(crate) const AZIMUTH_BLIND_VIEWS: usize = 16;

/// The reaching row of a latent model planning by the GQN's image-space criterion.
pub fn image_space_name(kind: ModelKind) -> String {
    format!("{} (image space)", kind.name())
}

/// The reaching row of a model's perfect-transition plan ([`TaskViews::encoded_choices`]).
pub fn encoded_name(kind: ModelKind) -> String {
    format!("{} (encoded views)", kind.name())
}

/// The reaching row of a model planning with the refined planner.
pub fn refined_name(kind: ModelKind) -> String {
    format!("{} + CEM", kind.name())
}

/// The candidate whose true render of `object` is closest (MSE) to `target`, and the one closest
/// on average to the views of `ring`, each with that MSE. The mean squared distance to the ring's
/// views is the squared distance to their mean image plus their spread about it, so the second is
/// the candidate nearest the mean image, scored with one MSE instead of one per ring view.
fn oracles(
    world: &World,
    object: usize,
    candidates: &[Viewpoint],
    target: &ImageBatch,
    ring: &ImageBatch,
) -> Result<[(Viewpoint, f64); 2]> {
    let n = ring.len();
    let mean_view = ring.mean_view();
    let spread = (0..n).map(|t| mse(ring.view(t), &mean_view)).sum::<f64>() / n as f64;
    let mut best = [(candidates[0], f64::INFINITY); 2];
    for chunk in candidates.chunks(512) {
        let views: Vec<_> = chunk.iter().map(|&v| (object, v)).collect();
        let rendered = world.render(&views)?;
        for (i, v) in chunk.iter().enumerate() {
            let view = rendered.view(i);
            let on_ring = mse(view, &mean_view) + spread;
            for (b, e) in best.iter_mut().zip([mse(view, target.view(0)), on_ring]) {
                if e < b.1 {
                    *b = (*v, e);
                }
            }
        }
    }
    Ok(best)
}

/// Paired tests of every model against every other model and against random actions, on the
/// tasks' MSE ([`claims::paired`]; every row holds one value per task).
fn compare_rows(rows: &[ReachRow]) -> Vec<Comparison> {
    let models: Vec<&ReachRow> = rows.iter().filter(|r| claims::is_planner(r)).collect();
    let random = rows.iter().find(|r| r.name == claims::REACH_REFERENCE);
    let mut out = Vec::new();
    for (i, a) in models.iter().enumerate() {
        for b in models.iter().skip(i + 1).copied().chain(random) {
            if let Some((mean_difference, test)) = claims::paired(&a.mse_values, &b.mse_values) {
                out.push(Comparison {
                    a: a.name.clone(),
                    b: b.name.clone(),
                    test,
                    mean_difference,
                });
            }
        }
    }
    out
}

/// Groups of anchors averaged by the disentanglement score (the violin plots show the first).
const LATENT_GROUPS: usize = 5;

/// The views of the disentanglement experiment, one pair of sets per anchor group: `n` views of
/// one object from random viewpoints (fixed shape), and `n` objects (in turn from the group's
/// own) from one random viewpoint (fixed pose).
type LatentSets = Vec<(Vec<(usize, Viewpoint)>, Vec<(usize, Viewpoint)>)>;

/// The [`LatentSets`] of [`LATENT_GROUPS`] groups over `n_objects` test objects.
fn latent_sets(n_objects: usize, n: usize, sampler: &mut ViewpointSampler) -> LatentSets {
    (0..LATENT_GROUPS)
        .map(|group| {
            let object = group % n_objects;
            let fixed_shape = (0..n).map(|_| (object, sampler.sample())).collect();
            let viewpoint = sampler.sample();
            let fixed_pose = (0..n)
                .map(|i| ((group + i) % n_objects, viewpoint))
                .collect();
            (fixed_shape, fixed_pose)
        })
        .collect()
}

fn latent_experiment(
    agent: &Agent,
    world: &World,
    ranges: &ViewpointRanges,
    protocol: &Protocol,
) -> Result<(Disentanglement, RgbImage)> {
    let n = protocol.latent_views.max(2);
    let n_objects = world.meshes.len();
    let mut rng = stream(protocol.seed, 4);
    let mut sampler = ViewpointSampler::new(*ranges, rng.random())?;
    let (mut fixed_shape, mut fixed_pose) = (Vec::new(), Vec::new());
    for (shape_views, pose_views) in latent_sets(n_objects, n, &mut sampler) {
        let means = |views: &[(usize, Viewpoint)]| -> Result<Vec<Vec<f32>>> {
            let beliefs = agent.encode(&world.render(views)?)?;
            Ok(beliefs.into_iter().map(|b| b.mean).collect())
        };
        fixed_shape.push(means(&shape_views)?);
        fixed_pose.push(means(&pose_views)?);
    }
    let score = disentangle::disentanglement(&fixed_shape, &fixed_pose, agent.layout());
    let dim = agent.layout().dim();
    let chart = crate::plot::ViolinChart {
        title: format!(
            "{} {} latent dims: fixed shape (blue), fixed pose (orange), score {:.2}",
            agent.config().category,
            agent.kind(),
            score.score
        ),
        sets: [
            ("fixed shape, varying pose".into(), [31, 119, 180]),
            ("fixed pose, varying shape".into(), [255, 127, 14]),
        ],
        dims: (0..dim)
            .map(|d| {
                let column = |set: &[Vec<f32>]| set.iter().map(|v| f64::from(v[d])).collect();
                [column(&fixed_shape[0]), column(&fixed_pose[0])]
            })
            .collect(),
    };
    Ok((score, crate::plot::violin_chart(&chart)))
}

/// Figure 5: images decoded from the shape latent of each row's instance and the pose latent of
/// each column's view. The top row shows the pose sources, the left column the shape sources.
fn swap_grid(
    agent: &Agent,
    world: &World,
    ranges: &ViewpointRanges,
    seed: u64,
) -> Result<RgbImage> {
    let layout = agent.layout();
    let (Some(shape_columns), pose_columns) = (layout.shape_columns(), layout.pose_columns())
    else {
        bail!("the swap grid needs a model with shape and pose latents");
    };
    let mut rng = stream(seed, 5);
    let mut sampler = ViewpointSampler::new(*ranges, rng.random())?;
    let n_objects = world.meshes.len();
    let (rows, columns) = (5.min(n_objects), 6);
    let fixed = sampler.sample();
    let shape_views: Vec<_> = (0..rows).map(|r| (r, fixed)).collect();
    let pose_views: Vec<_> = (0..columns)
        .map(|_| ((rows) % n_objects, sampler.sample()))
        .collect();
    let shape_images = world.render(&shape_views)?;
    let pose_images = world.render(&pose_views)?;
    let shapes = agent.encode(&shape_images)?;
    let poses = agent.encode(&pose_images)?;
    let mut latents = Vec::new();
    let mut decode_poses = Vec::new();
    for shape in &shapes {
        for (c, pose) in poses.iter().enumerate() {
            let mut latent = shape.mean[shape_columns.clone()].to_vec();
            latent.extend_from_slice(&pose.mean[pose_columns.clone()]);
            latents.push(latent);
            decode_poses.push(pose_views[c].1.pose());
        }
    }
    let decoded = agent.decode(&latents, &decode_poses)?;
    let mut tiles = vec![RgbImage::new(
        crate::render::IMAGE_SIZE,
        crate::render::IMAGE_SIZE,
    )];
    tiles.extend((0..columns).map(|c| pose_images.to_image(c)));
    for r in 0..rows {
        tiles.push(shape_images.to_image(r));
        tiles.extend((0..columns).map(|c| decoded.to_image(r * columns + c)));
    }
    Ok(crate::render::contact_sheet(&tiles, columns + 1))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn row(name: &str, mse_values: Vec<f64>) -> ReachRow {
        ReachRow {
            name: name.into(),
            mse: Stat::of(&mse_values),
            angular_error: Stat::of(&mse_values),
            angular_values: mse_values.clone(),
            mse_values,
        }
    }

    #[test]
    fn runs_still_training_are_skipped_and_finished_ones_found() {
        use crate::checkpoint::files;
        use crate::checkpoint::test_support::save_metadata_only;
        let runs = tempfile::tempdir().unwrap();
        let config = TrainConfig::for_category(Category::Can);
        let save = |folder: &str, file: &str, kind: ModelKind, step: u64| {
            let dir = runs.path().join(folder);
            std::fs::create_dir_all(&dir).unwrap();
            save_metadata_only(&dir.join(file), kind, config.clone(), step);
        };
        // A training checkpoint short of its steps: a run another process is still training.
        save("can-vae", files::CHECKPOINT, ModelKind::Vae, 10);
        assert!(find_models(runs.path(), Category::Can).unwrap().is_empty());
        // Its finished model is found, and so is a run stopped at its last step.
        save("can-vae", files::MODEL, ModelKind::Vae, config.train.steps);
        save(
            "can-gqn",
            files::CHECKPOINT,
            ModelKind::Gqn,
            config.train.steps,
        );
        let found = find_models(runs.path(), Category::Can).unwrap();
        assert_eq!(found.len(), 2, "{found:?}");
        assert!(found[0].1.ends_with("can-vae/model.ckpt"), "{found:?}");
        assert!(found[1].1.ends_with("can-gqn/checkpoint.ckpt"), "{found:?}");
    }

    /// Bottle results whose one-step tables (random and nearby moves alike) hold one row per
    /// `(name, SSIM values)`, with MSE values `1 − SSIM` (the better row on one is the better on
    /// the other); nothing else is filled in.
    #[test]
    fn fixed_shape_sets_hold_one_object_and_fixed_pose_sets_one_viewpoint() {
        let mut sampler = ViewpointSampler::new(ViewpointRanges::default(), 4).unwrap();
        let sets = latent_sets(7, 5, &mut sampler);
        assert_eq!(sets.len(), LATENT_GROUPS);
        for (group, (shape, pose)) in sets.iter().enumerate() {
            assert_eq!((shape.len(), pose.len()), (5, 5));
            // Fixed shape: the group's own object throughout, every viewpoint different.
            assert!(shape.iter().all(|(object, _)| *object == group % 7));
            for (i, (_, a)) in shape.iter().enumerate() {
                assert!(shape[i + 1..].iter().all(|(_, b)| a != b), "group {group}");
            }
            // Fixed pose: one viewpoint throughout, every object different, starting at the
            // group's own.
            assert!(pose.iter().all(|(_, v)| *v == pose[0].1));
            let objects: std::collections::BTreeSet<usize> = pose.iter().map(|(o, _)| *o).collect();
            assert_eq!(objects.len(), 5);
            assert_eq!(pose[0].0, group % 7);
            assert!(!shape.iter().any(|(_, v)| *v == pose[0].1));
        }
    }

    pub(crate) fn results_with(rows: &[(&str, &[f64])]) -> CategoryResults {
        let prediction: Vec<PredictionRow> = rows
            .iter()
            .map(|(name, ssim)| {
                let mse: Vec<f64> = ssim.iter().map(|v| 1.0 - v).collect();
                PredictionRow {
                    name: name.to_string(),
                    mse: Stat::of(&mse),
                    ssim: Stat::of(ssim),
                    object_mse: Stat::of(&mse),
                    object_ssim: None,
                    object_mse_values: mse.clone(),
                    object_ssim_values: Vec::new(),
                    mse_values: mse,
                    ssim_values: ssim.to_vec(),
                }
            })
            .collect();
        CategoryResults {
            category: Category::Bottle,
            protocol: Protocol::default(),
            models: BTreeMap::new(),
            test_objects: Vec::new(),
            ranges: ViewpointRanges::default(),
            nearby: prediction.clone(),
            prediction,
            colour: Vec::new(),
            reaching: Vec::new(),
            comparisons: Vec::new(),
            baseline_tests: Vec::new(),
            multi_step: Vec::new(),
            disentanglement: BTreeMap::new(),
            factor_scores: BTreeMap::new(),
            plan_seconds: BTreeMap::new(),
            seconds: 0.0,
        }
    }

    /// Every model is compared with every later model and with random actions, never with the
    /// oracle; the difference is `a − b`, so a model that reaches better than `b` has a negative
    /// one, and a clear difference over twelve meshes is significant.
    #[test]
    fn comparisons_pair_models_in_order_and_with_random() {
        let better: Vec<f64> = (0..12).map(|i| 0.001 + 1e-4 * i as f64).collect();
        let worse: Vec<f64> = better.iter().map(|v| v + 0.004).collect();
        let random: Vec<f64> = better.iter().map(|v| v + 0.02).collect();
        let rows = [
            row("vaesp", better.clone()),
            row("vae", worse),
            row("random", random),
            row("oracle", vec![0.0; 12]),
            row("oracle (azimuth unknown)", vec![0.0; 12]),
        ];
        let comparisons = compare_rows(&rows);
        let pairs: Vec<(&str, &str)> = comparisons
            .iter()
            .map(|c| (c.a.as_str(), c.b.as_str()))
            .collect();
        assert_eq!(
            pairs,
            [("vaesp", "vae"), ("vaesp", "random"), ("vae", "random")]
        );
        let first = &comparisons[0];
        assert!((first.mean_difference + 0.004).abs() < 1e-12, "{first:?}");
        assert!(first.test.p_value < 0.01, "{first:?}");
        assert!(comparisons.iter().all(|c| c.mean_difference < 0.0));
    }

    /// A model entry for report tests: its checkpoint, step and size, no recipe.
    pub(crate) fn model_entry() -> ModelEntry {
        ModelEntry {
            checkpoint: "run/model.ckpt".into(),
            step: 1,
            parameters: 1,
            recipe: None,
        }
    }

    /// Each task shows the agent another object, every object in turn takes the agent's part,
    /// and a world of one object shows the agent that object (the one goal there is).
    #[test]
    fn reach_tasks_show_another_object_or_the_only_one() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let ranges = ViewpointRanges::default();
        let tasks = reach_tasks(&can_and_mug(), &ranges, 6, &mut rng).unwrap();
        let pairs: Vec<(usize, usize)> = tasks
            .iter()
            .map(|t| (t.object, t.preferred_object))
            .collect();
        assert_eq!(pairs, [(0, 1), (1, 0), (0, 1), (1, 0), (0, 1), (1, 0)]);

        let can = World::new(
            vec![(
                "can 1000".into(),
                crate::mesh::procedural::instance(Category::Can, 1000),
            )],
            1,
        )
        .unwrap();
        let tasks = reach_tasks(&can, &ranges, 3, &mut rng).unwrap();
        assert!(
            tasks
                .iter()
                .all(|t| (t.object, t.preferred_object) == (0, 0))
        );
        assert!(tasks.iter().all(|t| t.start != t.preferred));
    }

    /// A can and a mug of the test split, on the evaluation's renderers.
    fn can_and_mug() -> World {
        let objects = [(Category::Can, 1000), (Category::Mug, 1001)].map(|(c, id)| {
            (
                format!("{c} {id}"),
                crate::mesh::procedural::instance(c, id),
            )
        });
        World::new(objects.to_vec(), 1).unwrap()
    }

    fn viewpoint(azimuth: f32, elevation: f32) -> Viewpoint {
        Viewpoint::new(azimuth, elevation, 1.6).unwrap()
    }

    /// Each one-step row is scored against its own observation's next view: the object of the
    /// move at the next viewpoint, not the first viewpoint and not another observation's view.
    /// *No motion* is exact where the camera stays put, and a constant image is exact only on the
    /// observation whose next view it is. The shipped can VAEsp, told the move, draws the next
    /// view closer than the current view is, where the move changes the picture most.
    #[test]
    fn one_step_rows_are_scored_against_the_right_next_view() {
        let world = can_and_mug();
        let (high, low) = (viewpoint(30.0, 70.0), viewpoint(-20.0, -10.0));
        let moves: Vec<Move> = vec![
            (0, high, low),
            (1, low, low),
            (0, low, high),
            (1, high, low),
        ];
        let constant = world.render(&[(1, low)]).unwrap();
        let run = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/paper/can-vaesp");
        let agents = [(
            ModelKind::Vaesp,
            Agent::load(&run, &Device::flex()).unwrap(),
        )];
        let (rows, _) = one_step_prediction(&agents, &world, &moves, &constant).unwrap();
        let names: Vec<&str> = rows.iter().map(|r| r.name.as_str()).collect();
        assert_eq!(names, ["vaesp", "no motion", "mean training image"]);
        let (model, still, mean) = (&rows[0], &rows[1], &rows[2]);

        assert_eq!(still.mse_values[1], 0.0);
        assert!((still.ssim_values[1] - 1.0).abs() < 1e-9);
        for i in [0, 2, 3] {
            assert!(still.mse_values[i] > 1e-3, "move {i}: {still:?}");
        }
        // The mug at `low` is the next view of moves 1 and 3, never of the can's moves 0 and 2
        // (a view rendered alone and in a batch may differ in a few edge pixels by 1/255).
        assert!(
            mean.mse_values[1] < 1e-8 && mean.mse_values[3] < 1e-8,
            "{mean:?}"
        );
        assert!(
            mean.mse_values[0] > 1e-3 && mean.mse_values[2] > 1e-3,
            "{mean:?}"
        );
        // Between the can's top and its side the view changes most: there the model's prediction
        // of the next view must beat offering the current one.
        for i in [0, 2] {
            assert!(
                model.mse_values[i] < still.mse_values[i],
                "move {i}: vaesp {} against no motion {}",
                model.mse_values[i],
                still.mse_values[i]
            );
        }
    }

    /// The random row is a candidate drawn uniformly from the task's own candidates, scored like
    /// a planner's choice; the oracle is the best of them, so never worse than the random row.
    #[test]
    fn the_random_row_draws_a_candidate_and_the_oracle_takes_the_best() {
        let world = can_and_mug();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let tasks = reach_tasks(&world, &ViewpointRanges::default(), 1, &mut rng).unwrap();
        let views = TaskViews::render(&world, &tasks[0]).unwrap();
        let candidates = ViewpointSampler::new(ViewpointRanges::default(), 9)
            .unwrap()
            .sample_many(12);
        let scores: Vec<(f64, f64)> = candidates.iter().map(|v| views.score(v).unwrap()).collect();
        let best = scores.iter().map(|s| s.0).fold(f64::INFINITY, f64::min);
        let mut picked = std::collections::BTreeSet::new();
        for _ in 0..48 {
            let [random, oracle, _] = views.references(&candidates, &mut rng).unwrap();
            let index = scores.iter().position(|s| *s == random);
            picked.insert(index.expect("the random row scores one of the candidates"));
            // The oracle renders its candidates in a batch, the scores one by one.
            assert!(
                (oracle.0 - best).abs() < 1e-4 * best,
                "{} against {best}",
                oracle.0
            );
            assert!(oracle.0 <= random.0);
        }
        // 48 uniform draws from 12 candidates miss at most a few of them.
        assert!(picked.len() >= 9, "{picked:?}");
    }

    /// The oracle that does not know the azimuth is the oracle on a plain object of revolution,
    /// seen alike from every azimuth (the light follows the camera), and far behind it on a can,
    /// whose label's logo turns with the azimuth; from a candidate on the equator its angle is
    /// the mean of the ring's, 90°.
    #[test]
    fn the_azimuth_blind_oracle_misses_only_what_turns_with_the_azimuth() {
        let objects = [(Category::Bowl, 1000), (Category::Can, 1000)].map(|(c, id)| {
            (
                format!("{c} {id}"),
                crate::mesh::procedural::instance(c, id),
            )
        });
        let world = World::new(objects.to_vec(), 1).unwrap();
        // Candidates at the goal's elevation and radius, every 10° of azimuth.
        let candidates: Vec<Viewpoint> = (0..36)
            .map(|i| viewpoint(-175.0 + 10.0 * i as f32, 0.0))
            .collect();
        let references = |object: usize| {
            let task = ReachTask {
                object,
                start: viewpoint(0.0, 20.0),
                preferred_object: 1 - object,
                preferred: viewpoint(40.0, 0.0),
            };
            let views = TaskViews::render(&world, &task).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            views.references(&candidates, &mut rng).unwrap()
        };
        let [_, bowl_oracle, bowl_blind] = references(0);
        let [_, can_oracle, can_blind] = references(1);
        assert!(
            (bowl_blind.0 - bowl_oracle.0).abs() < 2e-5,
            "bowl: oracle {bowl_oracle:?}, blind {bowl_blind:?}"
        );
        assert!(
            can_blind.0 > 3.0 * can_oracle.0 + 1e-4,
            "can: oracle {can_oracle:?}, blind {can_blind:?}"
        );
        assert!((bowl_blind.1 - 90.0).abs() < 1e-3, "{bowl_blind:?}");
        // The mean-image shortcut scores what the mean over the ring's sixteen views does.
        let own = |views: &[Viewpoint]| {
            let pairs: Vec<_> = views.iter().map(|&v| (1, v)).collect();
            world.render(&pairs).unwrap()
        };
        let ring: Vec<Viewpoint> = (0..AZIMUTH_BLIND_VIEWS)
            .map(|i| viewpoint(-180.0 + 22.5 * i as f32, 0.0))
            .collect();
        let (ring_views, rendered) = (own(&ring), own(&candidates));
        let brute_force = (0..candidates.len())
            .map(|c| {
                (0..ring.len())
                    .map(|t| mse(rendered.view(c), ring_views.view(t)))
                    .sum::<f64>()
                    / ring.len() as f64
            })
            .fold(f64::INFINITY, f64::min);
        assert!(
            (can_blind.0 - brute_force).abs() <= 1e-5 * brute_force,
            "{} against {brute_force}",
            can_blind.0
        );
    }

    #[test]
    fn angular_error_is_the_angle_between_camera_directions() {
        let a = Viewpoint::new(0.0, 0.0, 1.6).unwrap();
        let b = Viewpoint::new(90.0, 0.0, 1.5).unwrap();
        let c = Viewpoint::new(0.0, 60.0, 1.7).unwrap();
        assert!((angular_error(&a, &b) - 90.0).abs() < 1e-3);
        assert!((angular_error(&a, &c) - 60.0).abs() < 1e-3);
        assert!(angular_error(&a, &a).abs() < 1e-2);
    }
}
