//! The agent stage: active inference on a trained model (docs/design.md, "The stages").
//!
//! An [`Agent`] holds one of the three models with its training configuration and can
//! - [`encode`](Agent::encode) images into posterior beliefs (for the VAEsp, shape and pose parts,
//!   see [`LatentLayout`]);
//! - [`predict`](Agent::predict) the belief over the next latent after a camera action, and the
//!   imagined next image;
//! - [`plan`](Agent::plan) one action toward a preferred image by expected free energy over many
//!   candidate viewpoints, scored as batches;
//! - [`reach`](Agent::reach) a preferred view in a [`Scene`], the renderer acting as the
//!   environment: plan, move the camera, observe, repeat.
//!
//! **Expected free energy.** As in the paper, a candidate's EFE is the negative log probability of
//! the latent the model predicts for it under the preferred observation's posterior (a diagonal
//! Gaussian), taken in expectation over the predicted belief `N(μ̂, σ̂²)` after the candidate's
//! action: `½ Σ_d [ln 2π + ln σ²_d + ((μ̂_d − μ_d)² + σ̂²_d) / σ²_d]`, with `μ, σ²` the preferred
//! image's posterior. This closed form is the default; [`PlanOptions::samples`] instead averages
//! the density over that many latents drawn from the predicted belief (Monte Carlo, which
//! converges to it). The paper scores the predicted mean alone, which drops the `σ̂²` term: an
//! action whose outcome the model is unsure of then costs no more than a certain one. For the
//! VAEsp only the pose columns count, since the preferred image may show another instance. The GQN's
//! latent does not depend on the viewpoint, so its candidates are scored in image space: the
//! negative log likelihood of the preferred image under the view decoded at the candidate pose,
//! with unit variance per value (`½ SSE + ½ N ln 2π`, N = 3·120·120). The VAE and VAEsp can be
//! scored that way too ([`Criterion::Image`], through [`plan_over`](Agent::plan_over)):
//! the view they imagine at the candidate's predicted mean latent, so that an evaluation can tell
//! what the model does from what the criterion does.
//!
//! **Search.** A plan scores a budget of candidate viewpoints: the paper's single uniform draw (the
//! default, see [`DEFAULT_REFINE_ROUNDS`]), or that draw refined by the cross-entropy method around
//! the best candidates ([`search`]). A closed-loop [`reach`](Agent::reach) starts every step from the posterior of the
//! view it has just observed, and seeds the step's search with staying where it is and with the
//! previous step's best candidates, so that the loop can settle instead of jumping between
//! independent random draws. Each plan corrects the transition's predictions near the camera by
//! the error it makes at staying put ([`PlanOptions::anchor_width_deg`]), which the closed loop's
//! later steps, planning near where the camera already is, gain from.

pub mod observation;
pub mod search;

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use burn::prelude::*;
use serde::Serialize;

use crate::camera::{Action, POSE_LEN, Pose, Viewpoint, ViewpointRanges};
use crate::checkpoint::{Checkpoint, CheckpointMeta, RngState, files, model_from_checkpoint};
use crate::config::TrainConfig;
use crate::model::{
    Gaussian, GenerativeModel, Gqn, LatentLayout, ModelKind, Vae, Vaesp, image_sse, to_image,
};
use crate::render::{GpuMesh, IMAGE_SIZE, ImageBatch, Renderer, VIEW_LEN, View};

/// Default number of candidate viewpoints a plan scores (the paper's 10,000).
pub const DEFAULT_CANDIDATES: usize = 10_000;

/// Default rounds of cross-entropy refinement after a plan's uniform draw: none, the paper's
/// plan. Measured on the shipped models (`reports/`, the `+ CEM` rows): toward a view of another
/// instance, refining [`CEM_ROUNDS`] rounds over the same 10,000 candidates found candidates of
/// lower expected free energy that were *worse* views (bottle and bowl VAEsp, paired p < 0.05): it
/// exploits the model's errors. Toward a view of the same object it helps (`tests/agent.rs`).
pub const DEFAULT_REFINE_ROUNDS: usize = 0;

/// Rounds of cross-entropy refinement of the evaluation's `+ CEM` rows and its multi-step reach.
pub const CEM_ROUNDS: usize = 3;

/// The most rounds of refinement a plan may take.
pub const MAX_REFINE_ROUNDS: usize = 16;

/// The most Monte Carlo latent samples per candidate a plan may draw.
pub const MAX_SAMPLES: usize = 256;

/// The most candidates one plan may score (memory and time stay bounded).
pub const MAX_CANDIDATES: usize = 1_000_000;

/// Default angular width of a plan's local correction of the transition
/// ([`PlanOptions::anchor_width_deg`]), degrees. Measured on the shipped VAEsp's closed loop over
/// 50 test tasks (docs/agent-and-evaluation.md, Search): after five steps the mug's MSE 0.0053 →
/// 0.0048 (paired p = 0.045) and the can's 0.0024 → 0.0020 (p = 0.066).
pub const DEFAULT_ANCHOR_WIDTH_DEG: f32 = 25.0;

/// The widest local correction a plan may ask for, degrees (half a turn: every candidate).
pub const MAX_ANCHOR_WIDTH_DEG: f32 = 180.0;

/// Best candidates a reach step hands on to the next step's search.
const REACH_CARRIED_CANDIDATES: usize = 8;

/// How a plan scores its candidate viewpoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Criterion {
    /// The expected free energy of the predicted latent under the preferred image's posterior
    /// (the paper's criterion for the VAE and VAEsp).
    Latent,
    /// The negative log likelihood of the preferred image under the view the model imagines at
    /// the candidate (the paper's criterion for the GQN).
    Image,
}

/// Candidates the GQN decodes per batch when it plans in image space.
const GQN_PLAN_CHUNK: usize = 64;

/// Images encoded or decoded per batch by the batch methods.
const IMAGE_CHUNK: usize = 128;

/// One of the three trained models.
#[derive(Debug)]
enum LoadedModel {
    Vae(Box<Vae>),
    Gqn(Box<Gqn>),
    Vaesp(Box<Vaesp>),
}

/// Runs `$body` with `$m` bound to the agent's model, whatever its kind.
macro_rules! with_model {
    ($agent:expr, $m:ident => $body:expr) => {
        match &$agent.model {
            LoadedModel::Vae($m) => $body,
            LoadedModel::Gqn($m) => $body,
            LoadedModel::Vaesp($m) => $body,
        }
    };
}

/// A trained model ready to perceive and act, with the configuration it was trained with.
#[derive(Debug)]
pub struct Agent {
    model: LoadedModel,
    meta: CheckpointMeta,
    device: Device,
}

/// A diagonal Gaussian belief over one latent, on the host.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Belief {
    /// Means, one per latent dimension.
    pub mean: Vec<f32>,
    /// Log-variances, one per latent dimension.
    #[serde(rename = "logVar")]
    pub log_var: Vec<f32>,
}

impl Belief {
    /// Columns `range` of the belief (e.g. the VAEsp's pose part).
    pub fn part(&self, range: std::ops::Range<usize>) -> Belief {
        Belief {
            mean: self.mean[range.clone()].to_vec(),
            log_var: self.log_var[range].to_vec(),
        }
    }
}

/// A one-step prediction: the belief over the next latent and the imagined next view.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// The planner's predicted belief over the next latent (the belief transition's where the
    /// model was refitted; for the GQN, which has no transition, the current posterior: its
    /// latent does not move with the camera).
    pub belief: Belief,
    /// The imagined next view at the next pose, decoded from the jointly trained transition's
    /// predicted mean (see [`GenerativeModel::imagined_latent`]).
    pub image: ImageBatch,
}

/// How a plan draws and scores its candidates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanOptions {
    /// Number of candidate next viewpoints scored, over all rounds of the search.
    pub candidates: usize,
    /// Seed of the candidates.
    pub seed: u64,
    /// Where candidates are drawn from (`None`: the model's training viewpoint ranges).
    pub ranges: Option<ViewpointRanges>,
    /// How many of the best candidates the plan reports.
    pub keep_best: usize,
    /// Rounds of cross-entropy refinement after the uniform draw (0: the paper's single draw).
    pub refine_rounds: usize,
    /// Latents drawn from each candidate's predicted belief to estimate its EFE (0: the closed
    /// form of the expectation; the GQN, scored in image space, always uses its posterior mean).
    pub samples: usize,
    /// Angular width, degrees, of the local correction of the transition's predictions (0: none,
    /// the paper's plan). Where the camera is, the transition's error is known: the observation's
    /// posterior mean minus what the transition predicts for staying put. Each candidate's
    /// predicted mean moves by that error weighted by `exp(−(θ / width)²)`, θ the angle between
    /// the candidate's and the camera's directions from the object, so that staying put is
    /// scored by the posterior itself, moves nearby by a corrected prediction, and far moves as
    /// predicted (the error there is not the one measured here). Latent criterion only.
    pub anchor_width_deg: f32,
}

impl Default for PlanOptions {
    fn default() -> Self {
        Self {
            candidates: DEFAULT_CANDIDATES,
            seed: 0,
            ranges: None,
            keep_best: 5,
            refine_rounds: DEFAULT_REFINE_ROUNDS,
            samples: 0,
            anchor_width_deg: DEFAULT_ANCHOR_WIDTH_DEG,
        }
    }
}

impl PlanOptions {
    /// The paper's planner: one uniform draw of `candidates`, no refinement, no correction.
    pub fn uniform(candidates: usize, seed: u64) -> Self {
        Self {
            candidates,
            seed,
            refine_rounds: 0,
            anchor_width_deg: 0.0,
            ..Self::default()
        }
    }

    /// Fails unless every size is within its bounds.
    pub fn validate(&self) -> Result<()> {
        ensure!(
            (1..=MAX_CANDIDATES).contains(&self.candidates),
            "candidates must be between 1 and {MAX_CANDIDATES}, got {}",
            self.candidates
        );
        ensure!(
            self.refine_rounds <= MAX_REFINE_ROUNDS,
            "refine rounds must be at most {MAX_REFINE_ROUNDS}, got {}",
            self.refine_rounds
        );
        ensure!(
            self.samples <= MAX_SAMPLES,
            "samples must be at most {MAX_SAMPLES} per candidate, got {}",
            self.samples
        );
        ensure!(
            (0.0..=MAX_ANCHOR_WIDTH_DEG).contains(&self.anchor_width_deg),
            "the anchor width must be between 0 and {MAX_ANCHOR_WIDTH_DEG} degrees, got {}",
            self.anchor_width_deg
        );
        Ok(())
    }
}

/// A scored candidate: where it leads, the action that gets there, and its EFE.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Candidate {
    /// Index in the plan's candidate list.
    pub index: usize,
    /// The next viewpoint.
    pub viewpoint: Viewpoint,
    /// The action from the current pose to it.
    pub action: Action,
    /// Expected free energy (lower is preferred).
    pub efe: f32,
}

/// The outcome of planning one step.
#[derive(Debug, Clone)]
pub struct Plan {
    /// The candidate with the lowest expected free energy.
    pub chosen: Candidate,
    /// The best candidates, lowest EFE first (the chosen one included).
    pub best: Vec<Candidate>,
    /// The view the model imagines after the chosen action.
    pub imagined: ImageBatch,
    /// Every candidate scored, in scoring order (the uniform draw first, then each refinement
    /// round).
    pub candidates: Vec<Viewpoint>,
    /// The EFE of every candidate, in candidate order.
    pub efe: Vec<f32>,
    /// Seconds the plan took (encoding, scoring and imagining).
    pub seconds: f64,
}

/// The environment of a reach: a mesh on the GPU, observed through the renderer.
pub struct Scene<'a> {
    /// The renderer that draws the observations.
    pub renderer: &'a Renderer,
    /// The object.
    pub mesh: &'a GpuMesh,
}

impl Scene<'_> {
    /// The views of the object from `poses`.
    pub fn observe(&self, poses: &[Pose]) -> Result<ImageBatch> {
        let views: Vec<View<'_>> = poses
            .iter()
            .map(|&pose| View {
                mesh: self.mesh,
                pose,
            })
            .collect();
        Ok(self.renderer.render(&views)?)
    }
}

/// One step of a closed-loop reach.
#[derive(Debug, Clone)]
pub struct ReachStep {
    /// The action the agent chose and executed.
    pub action: Action,
    /// The viewpoint the action led to.
    pub viewpoint: Viewpoint,
    /// The chosen candidate's expected free energy.
    pub efe: f32,
    /// The view rendered after the action.
    pub observation: ImageBatch,
    /// The view the model imagined for the action.
    pub imagined: ImageBatch,
    /// Seconds the step took: its plan, the move and the new observation's render.
    pub seconds: f64,
}

impl Agent {
    /// Loads a model from a checkpoint file, or from a run folder (its `model.ckpt`, else its
    /// latest `checkpoint.ckpt`), onto `device`. The kind, sizes and training ranges come from the
    /// checkpoint's own metadata.
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let file = checkpoint_file(path)?;
        let checkpoint = Checkpoint::load(&file)?;
        Self::from_checkpoint(checkpoint, &file, device)
    }

    /// The model held by `checkpoint` (read from `origin`, named in errors) on `device`.
    pub fn from_checkpoint(checkpoint: Checkpoint, origin: &Path, device: &Device) -> Result<Self> {
        let kind = checkpoint.meta.model;
        let (model, meta) = match kind {
            ModelKind::Vae => {
                let (m, meta) = model_from_checkpoint(checkpoint, origin, device)?;
                (LoadedModel::Vae(Box::new(m)), meta)
            }
            ModelKind::Gqn => {
                let (m, meta) = model_from_checkpoint(checkpoint, origin, device)?;
                (LoadedModel::Gqn(Box::new(m)), meta)
            }
            ModelKind::Vaesp => {
                let (m, meta) = model_from_checkpoint(checkpoint, origin, device)?;
                (LoadedModel::Vaesp(Box::new(m)), meta)
            }
        };
        Ok(Self {
            model,
            meta,
            device: device.clone(),
        })
    }

    /// A freshly initialised model of `kind` with `config` (weights from `seed`): for timing and
    /// tests, where trained weights do not matter.
    pub fn untrained(kind: ModelKind, config: TrainConfig, seed: u64, device: &Device) -> Self {
        device.seed(seed);
        let model = match kind {
            ModelKind::Vae => LoadedModel::Vae(Box::new(Vae::init(&config.model, device))),
            ModelKind::Gqn => LoadedModel::Gqn(Box::new(Gqn::init(&config.model, device))),
            ModelKind::Vaesp => LoadedModel::Vaesp(Box::new(Vaesp::init(&config.model, device))),
        };
        let parameters = crate::model::parameter_count(kind, &config.model, device);
        let meta = CheckpointMeta {
            model: kind,
            step: 0,
            geco: crate::model::geco::Geco::new(&config.geco),
            rng: RngState { seed, next_step: 0 },
            parameters,
            train_seconds: 0.0,
            last_metrics: None,
            best_held_out: None,
            refit: None,
            config,
        };
        Self {
            model,
            meta,
            device: device.clone(),
        }
    }

    /// Which model this is.
    pub fn kind(&self) -> ModelKind {
        self.meta.model
    }

    /// The configuration the model was trained with (category, sizes, viewpoint ranges, splits).
    pub fn config(&self) -> &TrainConfig {
        &self.meta.config
    }

    /// The checkpoint's metadata (training step, parameters, last metrics).
    pub fn meta(&self) -> &CheckpointMeta {
        &self.meta
    }

    /// What the latent's dimensions mean.
    pub fn layout(&self) -> LatentLayout {
        LatentLayout::of(self.kind(), &self.meta.config.model)
    }

    /// The device the model runs on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    fn images(&self, batch: &ImageBatch) -> Tensor<4> {
        let n = batch.len();
        let size = IMAGE_SIZE as usize;
        Tensor::from_data(
            TensorData::new(batch.as_slice().to_vec(), [n, 3, size, size]),
            &self.device,
        )
    }

    fn rows7(&self, rows: &[[f32; POSE_LEN]]) -> Tensor<2> {
        let values: Vec<f32> = rows.iter().flatten().copied().collect();
        Tensor::from_data(
            TensorData::new(values, [rows.len(), POSE_LEN]),
            &self.device,
        )
    }

    fn posterior(&self, images: Tensor<4>) -> Gaussian {
        with_model!(self, m => m.posterior(images))
    }

    /// The latent-space EFE toward `preferred` of each of `views`, scored as if the transition
    /// had predicted that view's own posterior exactly: [`latent_efe_of`] of the posteriors under
    /// the preferred image's. Given the agent's true renders at its candidates, the choice by
    /// these scores is the plan of a perfect transition, so that the evaluation can tell the
    /// transition's share of a reaching error from the encoder's. The GQN's latent does not depend
    /// on the viewpoint, so it has no such score.
    pub fn encoded_efe(&self, preferred: &ImageBatch, views: &ImageBatch) -> Result<Vec<f32>> {
        one_view(preferred, "the preferred image")?;
        ensure!(
            self.kind() != ModelKind::Gqn,
            "the GQN's latent does not depend on the viewpoint; it has no latent-space EFE"
        );
        let goal = self.posterior(self.images(preferred));
        let mut efe = Vec::with_capacity(views.len());
        for chunk in chunks(views) {
            let posterior = self.posterior(self.images(&chunk));
            efe.extend(latent_efe_of(&goal, &posterior, self.layout())?);
        }
        Ok(efe)
    }

    /// The posterior beliefs of every view in `images`.
    pub fn encode(&self, images: &ImageBatch) -> Result<Vec<Belief>> {
        let mut beliefs = Vec::with_capacity(images.len());
        for chunk in chunks(images) {
            let posterior = self.posterior(self.images(&chunk));
            let dim = posterior.mean.dims()[1];
            let means = host(posterior.mean)?;
            let log_vars = host(posterior.log_var)?;
            for (mean, log_var) in means.chunks(dim).zip(log_vars.chunks(dim)) {
                beliefs.push(Belief {
                    mean: mean.to_vec(),
                    log_var: log_var.to_vec(),
                });
            }
        }
        check_finite_beliefs(&beliefs)?;
        Ok(beliefs)
    }

    /// The belief over the next latent after `action` from the view `image` taken at `current`,
    /// and the imagined next view.
    pub fn predict(
        &self,
        image: &ImageBatch,
        current: &Pose,
        action: &Action,
    ) -> Result<Prediction> {
        one_view(image, "the observation")?;
        let next_pose = current.apply(action);
        let posterior = self.posterior(self.images(image));
        let latent = self.imagined_latents(&posterior, &[action.to_array()]);
        let belief =
            with_model!(self, m => m.predict_belief(&posterior, self.rows7(&[action.to_array()])))
                .unwrap_or(posterior);
        let decoded =
            with_model!(self, m => m.decode_latent(latent, self.rows7(&[next_pose.to_array()])));
        let belief = Belief {
            mean: host(belief.mean)?,
            log_var: host(belief.log_var)?,
        };
        check_finite_beliefs(std::slice::from_ref(&belief))?;
        Ok(Prediction {
            belief,
            image: ImageBatch::from_planar(host(to_image(decoded))?)?,
        })
    }

    /// One-step predictions for many samples at once: the view after `actions[i]` (reaching the
    /// absolute `next_poses[i]`) from view `i` of `images`.
    pub fn predict_views(
        &self,
        images: &ImageBatch,
        actions: &[Action],
        next_poses: &[Pose],
    ) -> Result<ImageBatch> {
        ensure!(
            actions.len() == images.len() && next_poses.len() == images.len(),
            "{} images, {} actions and {} poses; expected one action and pose per image",
            images.len(),
            actions.len(),
            next_poses.len()
        );
        let mut out = Vec::with_capacity(images.len() * VIEW_LEN);
        for (i, chunk) in chunks(images).into_iter().enumerate() {
            let range = i * IMAGE_CHUNK..i * IMAGE_CHUNK + chunk.len();
            let actions: Vec<_> = actions[range.clone()]
                .iter()
                .map(Action::to_array)
                .collect();
            let poses: Vec<_> = next_poses[range].iter().map(Pose::to_array).collect();
            let predicted = with_model!(self, m => m.predict(self.images(&chunk), self.rows7(&actions), self.rows7(&poses)));
            out.extend(host(predicted)?);
        }
        Ok(ImageBatch::from_planar(out)?)
    }

    /// Reconstructions of the views in `images` (seen from `poses`, which only the GQN uses).
    pub fn reconstruct_views(&self, images: &ImageBatch, poses: &[Pose]) -> Result<ImageBatch> {
        ensure!(poses.len() == images.len(), "expected one pose per image");
        let mut out = Vec::with_capacity(images.len() * VIEW_LEN);
        for (i, chunk) in chunks(images).into_iter().enumerate() {
            let poses: Vec<_> = poses[i * IMAGE_CHUNK..i * IMAGE_CHUNK + chunk.len()]
                .iter()
                .map(Pose::to_array)
                .collect();
            let decoded =
                with_model!(self, m => m.reconstruct(self.images(&chunk), self.rows7(&poses)));
            out.extend(host(decoded)?);
        }
        Ok(ImageBatch::from_planar(out)?)
    }

    /// Images decoded from latents (rows of `latents`, each of the layout's length) seen from
    /// `poses` (only the GQN uses them): e.g. one instance's shape with another view's pose.
    pub fn decode(&self, latents: &[Vec<f32>], poses: &[Pose]) -> Result<ImageBatch> {
        let dim = self.layout().dim();
        ensure!(latents.len() == poses.len(), "expected one pose per latent");
        if let Some(bad) = latents.iter().find(|l| l.len() != dim) {
            bail!(
                "a latent has {} values; this {} expects {dim}",
                bad.len(),
                self.kind()
            );
        }
        let mut out = Vec::with_capacity(latents.len() * VIEW_LEN);
        for (rows, poses) in latents.chunks(IMAGE_CHUNK).zip(poses.chunks(IMAGE_CHUNK)) {
            let values: Vec<f32> = rows.iter().flatten().copied().collect();
            let latent =
                Tensor::from_data(TensorData::new(values, [rows.len(), dim]), &self.device);
            let poses: Vec<_> = poses.iter().map(Pose::to_array).collect();
            let decoded = with_model!(self, m => m.decode_latent(latent, self.rows7(&poses)));
            out.extend(host(to_image(decoded))?);
        }
        Ok(ImageBatch::from_planar(out)?)
    }

    /// Plans one action from the view `observation` taken at `current` toward the view
    /// `preferred`: `options.candidates` candidate viewpoints (a seeded uniform draw, refined by
    /// `options.refine_rounds` rounds of the cross-entropy method), each turned into the action
    /// that reaches it, scored by expected free energy as batches; the lowest wins.
    pub fn plan(
        &self,
        observation: &ImageBatch,
        current: &Pose,
        preferred: &ImageBatch,
        options: &PlanOptions,
    ) -> Result<Plan> {
        self.plan_seeded(observation, current, preferred, options, &[], &|| true)
    }

    /// [`plan`](Agent::plan), asking `keep_going` between batches of image-space scoring (the
    /// GQN's slow path) and stopping with an error when it says no: a server's client that gave
    /// up frees the model at once instead of after the whole plan.
    pub fn plan_while(
        &self,
        observation: &ImageBatch,
        current: &Pose,
        preferred: &ImageBatch,
        options: &PlanOptions,
        keep_going: &dyn Fn() -> bool,
    ) -> Result<Plan> {
        self.plan_seeded(observation, current, preferred, options, &[], keep_going)
    }

    /// [`plan_while`](Agent::plan_while) with `seeds` scored before the uniform draw (and counted
    /// in its budget): viewpoints worth considering whatever the draw, such as where the camera
    /// is.
    pub fn plan_seeded(
        &self,
        observation: &ImageBatch,
        current: &Pose,
        preferred: &ImageBatch,
        options: &PlanOptions,
        seeds: &[Viewpoint],
        keep_going: &dyn Fn() -> bool,
    ) -> Result<Plan> {
        let started = Instant::now();
        options.validate()?;
        let ranges = options
            .ranges
            .unwrap_or_else(|| self.meta.config.data.viewpoint_ranges());
        let beliefs = self.now_and_goal(observation, preferred)?;
        let scored = search::cross_entropy(
            &ranges,
            options.seed,
            options.candidates,
            options.refine_rounds,
            seeds,
            |candidates| {
                self.score_candidates(
                    &beliefs, current, preferred, candidates, options, keep_going,
                )
            },
        )?;
        self.choose(&beliefs.0, current, scored, options.keep_best, started)
    }

    /// How this model scores candidates unless told otherwise: in latent space where it has a
    /// transition (VAE, VAEsp), in image space where its latent does not depend on the viewpoint
    /// (GQN).
    pub fn criterion(&self) -> Criterion {
        match self.kind() {
            ModelKind::Gqn => Criterion::Image,
            ModelKind::Vae | ModelKind::Vaesp => Criterion::Latent,
        }
    }

    /// Plans over the given candidate viewpoints, each scored once by `criterion` (the model's
    /// own is [`Agent::criterion`]; see [`plan`](Agent::plan)). The GQN, which has no transition,
    /// cannot plan in latent space.
    pub fn plan_over(
        &self,
        observation: &ImageBatch,
        current: &Pose,
        preferred: &ImageBatch,
        candidates: &[Viewpoint],
        keep_best: usize,
        criterion: Criterion,
    ) -> Result<Plan> {
        let started = Instant::now();
        ensure!(
            !candidates.is_empty(),
            "a plan needs at least one candidate"
        );
        let beliefs = self.now_and_goal(observation, preferred)?;
        let options = PlanOptions::uniform(candidates.len(), 0);
        let efe = match criterion {
            Criterion::Image => {
                self.image_space_efe(&beliefs.0, current, preferred, candidates, &|| true)?
            }
            Criterion::Latent => {
                ensure!(
                    self.kind() != ModelKind::Gqn,
                    "the GQN has no transition to plan with in latent space; it plans in image space"
                );
                self.score_candidates(&beliefs, current, preferred, candidates, &options, &|| true)?
            }
        };
        let scored = search::Scored {
            candidates: candidates.to_vec(),
            efe,
        };
        self.choose(&beliefs.0, current, scored, keep_best, started)
    }

    /// The posteriors of the observation and of the preferred image (one view each).
    fn now_and_goal(
        &self,
        observation: &ImageBatch,
        preferred: &ImageBatch,
    ) -> Result<(Gaussian, Gaussian)> {
        one_view(observation, "the observation")?;
        one_view(preferred, "the preferred image")?;
        let both =
            ImageBatch::from_planar([observation.as_slice(), preferred.as_slice()].concat())?;
        let posterior = self.posterior(self.images(&both));
        Ok((posterior.rows(0, 1), posterior.rows(1, 1)))
    }

    /// The EFE of each candidate viewpoint from the posterior `now` at `current`, toward the
    /// preferred posterior `goal` (`beliefs` is `(now, goal)`).
    fn score_candidates(
        &self,
        (now, goal): &(Gaussian, Gaussian),
        current: &Pose,
        preferred: &ImageBatch,
        candidates: &[Viewpoint],
        options: &PlanOptions,
        keep_going: &dyn Fn() -> bool,
    ) -> Result<Vec<f32>> {
        match self.criterion() {
            Criterion::Image => {
                self.image_space_efe(now, current, preferred, candidates, keep_going)
            }
            Criterion::Latent => {
                let poses: Vec<Pose> = candidates.iter().map(Viewpoint::pose).collect();
                let actions: Vec<Action> = poses.iter().map(|p| current.action_to(p)).collect();
                let anchor = Anchor::around(current, &poses, options.anchor_width_deg);
                self.latent_efe(now, goal, &actions, anchor.as_ref(), options)
            }
        }
    }

    /// The plan's choice among the scored candidates: the best few by EFE and the imagined view of
    /// the lowest.
    fn choose(
        &self,
        now: &Gaussian,
        current: &Pose,
        scored: search::Scored,
        keep_best: usize,
        started: Instant,
    ) -> Result<Plan> {
        let search::Scored { candidates, efe } = scored;
        if efe.iter().all(|e| e.is_nan()) {
            bail!(
                "every candidate's expected free energy is NaN: the model's outputs are not finite"
            );
        }
        // The best few by EFE: a selection, then a sort of those few only.
        let mut order = search::lowest(&efe, keep_best);
        order.sort_by(search::by_efe(&efe));
        let best: Vec<Candidate> = order
            .iter()
            .map(|&index| Candidate {
                index,
                viewpoint: candidates[index],
                action: current.action_to(&candidates[index].pose()),
                efe: efe[index],
            })
            .collect();
        let chosen = best[0];
        let imagined = self.imagine(now, &chosen)?;
        Ok(Plan {
            chosen,
            best,
            imagined,
            candidates,
            efe,
            seconds: started.elapsed().as_secs_f64(),
        })
    }

    /// EFE of each action in latent space: the expected negative log density of the predicted
    /// latent under the preferred posterior, over the pose columns (closed form, or a Monte Carlo
    /// average over `options.samples` latents drawn with `options.seed`), the predictions
    /// corrected by `anchor` where there is one.
    fn latent_efe(
        &self,
        now: &Gaussian,
        goal: &Gaussian,
        actions: &[Action],
        anchor: Option<&Anchor>,
        options: &PlanOptions,
    ) -> Result<Vec<f32>> {
        let k = actions.len();
        let rows: Vec<_> = actions.iter().map(Action::to_array).collect();
        let mut predicted =
            with_model!(self, m => m.predict_belief(&now.repeat_rows(k), self.rows7(&rows)))
                .context("this model has no transition to plan with")?;
        if let Some(anchor) = anchor {
            let still = anchor.still.to_array();
            let staying = with_model!(self, m => m.predict_belief(now, self.rows7(&[still])))
                .context("this model has no transition to plan with")?;
            let error = now.mean.clone() - staying.mean;
            let weights =
                Tensor::<1>::from_floats(anchor.weights.as_slice(), &self.device).reshape([k, 1]);
            predicted.mean = predicted.mean + weights * error.repeat_dim(0, k);
        }
        match options.samples {
            0 => latent_efe_of(goal, &predicted, self.layout()),
            samples => {
                let noise = crate::model::Noise::for_step(options.seed, k as u64, &self.device);
                sampled_latent_efe_of(goal, &predicted, self.layout(), samples, noise)
            }
        }
    }

    /// EFE of each candidate in image space: the negative log likelihood of the preferred image
    /// under the view the model imagines at the candidate (as an image, in `[0, 1]`), unit
    /// variance per value. The GQN decodes its posterior mean at the candidate's pose; the VAE
    /// and VAEsp decode the mean of the belief their transition predicts after the action from
    /// `current`, as [`imagine`](Agent::imagine) does. `keep_going` is asked before each batch.
    fn image_space_efe(
        &self,
        now: &Gaussian,
        current: &Pose,
        preferred: &ImageBatch,
        candidates: &[Viewpoint],
        keep_going: &dyn Fn() -> bool,
    ) -> Result<Vec<f32>> {
        let constant = 0.5 * VIEW_LEN as f32 * (2.0 * std::f32::consts::PI).ln();
        let target = self.images(preferred);
        let mut efe = Vec::with_capacity(candidates.len());
        for chunk in candidates.chunks(GQN_PLAN_CHUNK) {
            ensure!(
                keep_going(),
                "the plan was cancelled after {} of {} candidates",
                efe.len(),
                candidates.len()
            );
            let n = chunk.len();
            let poses: Vec<_> = chunk.iter().map(|v| v.pose().to_array()).collect();
            let actions: Vec<_> = chunk
                .iter()
                .map(|v| current.action_to(&v.pose()).to_array())
                .collect();
            let latent = self.imagined_latents(now, &actions);
            let decoded = with_model!(self, m => m.decode_latent(latent, self.rows7(&poses)));
            let sse = host(image_sse(
                to_image(decoded),
                &[target.clone().repeat_dim(0, n)],
            ))?;
            efe.extend(sse.into_iter().map(|s| 0.5 * s + constant));
        }
        Ok(efe)
    }

    /// The latents the model decodes after each of `actions` from the one-row posterior `now`:
    /// the means its jointly trained transition predicts ([`GenerativeModel::imagined_latent`]),
    /// or, for the GQN, which has none, the posterior mean.
    fn imagined_latents(&self, now: &Gaussian, actions: &[[f32; POSE_LEN]]) -> Tensor<2> {
        let repeated = now.repeat_rows(actions.len());
        with_model!(self, m => m.imagined_latent(&repeated, self.rows7(actions)))
            .unwrap_or(repeated.mean)
    }

    /// The view the model imagines after the candidate's action from the posterior `now`.
    fn imagine(&self, now: &Gaussian, candidate: &Candidate) -> Result<ImageBatch> {
        let latent = self.imagined_latents(now, &[candidate.action.to_array()]);
        let pose = self.rows7(&[candidate.viewpoint.pose().to_array()]);
        let decoded = with_model!(self, m => m.decode_latent(latent, pose));
        Ok(ImageBatch::from_planar(host(to_image(decoded))?)?)
    }

    /// A closed-loop reach in `scene`: from `start`, `steps` times plan toward `preferred`, move
    /// the camera by the chosen action, and observe. Step `i` draws its candidates with seed
    /// `options.seed + i`.
    pub fn reach(
        &self,
        scene: &Scene<'_>,
        start: Viewpoint,
        preferred: &ImageBatch,
        steps: usize,
        options: &PlanOptions,
    ) -> Result<Vec<ReachStep>> {
        self.reach_while(scene, start, preferred, steps, options, || true)
    }

    /// [`reach`](Agent::reach), asking `keep_going` before each step and stopping with an error
    /// when it says no (a server's client that gave up).
    pub fn reach_while(
        &self,
        scene: &Scene<'_>,
        start: Viewpoint,
        preferred: &ImageBatch,
        steps: usize,
        options: &PlanOptions,
        keep_going: impl Fn() -> bool,
    ) -> Result<Vec<ReachStep>> {
        ensure!(steps >= 1, "a reach needs at least one step");
        let mut viewpoint = start;
        let mut pose = start.pose();
        let mut observation = scene.observe(&[pose])?;
        let mut trajectory = Vec::with_capacity(steps);
        let mut seeds = Vec::new();
        for step in 0..steps {
            ensure!(
                keep_going(),
                "the reach was cancelled after {step} of {steps} steps"
            );
            // Staying put and the previous step's best candidates compete with the new draw, so
            // the loop moves only where the latest observation's posterior says it gains.
            seeds.insert(0, viewpoint);
            let started = Instant::now();
            let plan = self.plan_seeded(
                &observation,
                &pose,
                preferred,
                &PlanOptions {
                    seed: options.seed.wrapping_add(step as u64),
                    keep_best: options.keep_best.max(REACH_CARRIED_CANDIDATES),
                    ..*options
                },
                &seeds,
                &keep_going,
            )?;
            // The chosen one is where the camera goes: the next step seeds it as staying put.
            seeds = plan.best.iter().skip(1).map(|c| c.viewpoint).collect();
            viewpoint = plan.chosen.viewpoint;
            pose = pose.apply(&plan.chosen.action);
            observation = scene.observe(&[pose])?;
            trajectory.push(ReachStep {
                action: plan.chosen.action,
                viewpoint: plan.chosen.viewpoint,
                efe: plan.chosen.efe,
                observation: observation.clone(),
                imagined: plan.imagined,
                seconds: started.elapsed().as_secs_f64(),
            });
        }
        Ok(trajectory)
    }
}

/// A plan's local correction of the transition ([`PlanOptions::anchor_width_deg`]): the action
/// of staying where the camera is, and one weight per candidate.
struct Anchor {
    still: Action,
    weights: Vec<f32>,
}

impl Anchor {
    /// The correction around the camera at `current` for candidates at `poses`, each weighing
    /// `exp(−(θ / width)²)`, θ the angle in degrees between the candidate's and the camera's
    /// directions from the object; `None` at width 0 (no correction).
    fn around(current: &Pose, poses: &[Pose], width_deg: f32) -> Option<Self> {
        if width_deg <= 0.0 {
            return None;
        }
        let here = current.position.normalize();
        let weights = poses
            .iter()
            .map(|p| {
                let cos = here.dot(p.position.normalize()).clamp(-1.0, 1.0);
                (-(cos.acos().to_degrees() / width_deg).powi(2)).exp()
            })
            .collect();
        Some(Self {
            still: current.action_to(current),
            weights,
        })
    }
}

/// The checkpoint file of `path`: the file itself, or a run folder's `model.ckpt` (finished
/// runs and shipped models), else its `checkpoint.ckpt` (a run still training).
pub fn checkpoint_file(path: &Path) -> Result<std::path::PathBuf> {
    crate::checkpoint::find_checkpoint(path, [files::MODEL, files::CHECKPOINT])
}

/// The latent-space expected free energy of predicted beliefs `[K, D]` under the preferred
/// posterior `goal` (one row): the expected negative log density over the layout's pose columns,
/// in closed form, `[K]`.
pub fn latent_efe_of(
    goal: &Gaussian,
    predicted: &Gaussian,
    layout: LatentLayout,
) -> Result<Vec<f32>> {
    let columns = layout.pose_columns();
    let (start, len) = (columns.start, columns.len());
    host(
        goal.columns(start, len)
            .expected_neg_log_density(&predicted.columns(start, len)),
    )
}

/// [`latent_efe_of`] estimated by Monte Carlo: the negative log density averaged over `samples`
/// latents drawn from each predicted belief with `noise`, `[K]`.
pub fn sampled_latent_efe_of(
    goal: &Gaussian,
    predicted: &Gaussian,
    layout: LatentLayout,
    samples: usize,
    mut noise: crate::model::Noise,
) -> Result<Vec<f32>> {
    let columns = layout.pose_columns();
    let (start, len) = (columns.start, columns.len());
    let part = predicted.columns(start, len);
    let k = part.mean.dims()[0];
    // Each candidate's row repeated `samples` times, consecutively: `[K·S, P]`.
    let spread = |t: Tensor<2>| {
        t.unsqueeze_dim::<3>(1)
            .repeat_dim(1, samples)
            .reshape([k * samples, len])
    };
    let repeated = Gaussian {
        mean: spread(part.mean),
        log_var: spread(part.log_var),
    };
    let points = repeated.sample(noise.standard_normal(k * samples, len));
    let density = goal.columns(start, len).neg_log_density(points);
    host(
        density
            .reshape([k, samples])
            .mean_dim(1)
            .squeeze_dim::<1>(1),
    )
}

/// Fails unless `batch` holds exactly one view.
fn one_view(batch: &ImageBatch, what: &str) -> Result<()> {
    ensure!(
        batch.len() == 1,
        "{what} holds {} views; expected one",
        batch.len()
    );
    Ok(())
}

fn check_finite_beliefs(beliefs: &[Belief]) -> Result<()> {
    let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
    ensure!(
        beliefs
            .iter()
            .all(|b| finite(&b.mean) && finite(&b.log_var)),
        "the model's belief is not finite (NaN or infinite weights?)"
    );
    Ok(())
}

/// `images` split into batches of at most [`IMAGE_CHUNK`] views.
fn chunks(images: &ImageBatch) -> Vec<ImageBatch> {
    images
        .as_slice()
        .chunks(IMAGE_CHUNK * VIEW_LEN)
        .map(|c| ImageBatch::from_planar(c.to_vec()).expect("slices of a valid batch are valid"))
        .collect()
}

/// A tensor's values on the host.
fn host<const D: usize>(tensor: Tensor<D>) -> Result<Vec<f32>> {
    tensor
        .into_data()
        .try_into_vec::<f32>()
        .map_err(|e| anyhow::anyhow!("cannot read a tensor back: {e:?}"))
}

#[cfg(test)]
mod tests;
