//! The paper's three generative models, written once against burn's tensor API so that the same
//! code runs on the CPU (`flex`) and the wgpu device:
//!
//! - [`Vae`]: one 24-D latent, a decoder and a transition over the whole latent;
//! - [`Gqn`]: one 24-D latent, decoded together with the absolute 7-D pose of the view to predict;
//! - [`Vaesp`]: a 16-D shape and an 8-D pose latent; the transition moves only the pose, and during
//!   training the shapes of two instances seen from the same viewpoint are swapped before decoding.
//!
//! Each model turns a batch of [`Observations`] into an [`Objective`] (reconstruction and
//! prediction errors and KL terms) that the trainer weighs with GECO.

mod blocks;
pub mod geco;
mod gqn;
pub mod kernels;
mod vae;
mod vaesp;

use std::fmt;
use std::str::FromStr;

use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use blocks::{
    ConvDecoder, ConvEncoder, Gaussian, GaussianHead, LOG_VAR_RANGE, Transition, encoder_sizes,
    to_image,
};
pub use gqn::Gqn;
pub use vae::Vae;
pub use vaesp::ShapePose;
pub use vaesp::Vaesp;

use crate::config::ModelConfig;

/// Where tensors live: burn's CPU backend (`flex`) or its wgpu backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ComputeDevice {
    /// burn's `flex` backend on all CPU cores (the fastest CPU backend of burn 0.22 measured here).
    #[default]
    Cpu,
    /// burn's wgpu backend on the preferred adapter; the renderer then shares its wgpu device.
    Wgpu,
}

impl ComputeDevice {
    /// Opens the device (with autodiff when `train`), and for wgpu the wgpu context the renderer
    /// can share.
    pub fn open(
        self,
        train: bool,
    ) -> Result<(Device, Option<crate::render::GpuContext>), crate::render::RenderError> {
        let (device, gpu) = match self {
            ComputeDevice::Cpu => (Device::flex(), None),
            ComputeDevice::Wgpu => {
                let (device, setup) = Device::wgpu_options().init_with_setup().map_err(|e| {
                    crate::render::RenderError::Gpu(format!(
                        "burn could not open a wgpu device: {e:?}"
                    ))
                })?;
                let gpu = crate::render::GpuContext {
                    info: setup.adapter.get_info(),
                    device: setup.device.clone(),
                    queue: setup.queue.clone(),
                };
                (device, Some(gpu))
            }
        };
        Ok((if train { device.autodiff() } else { device }, gpu))
    }
}

impl FromStr for ComputeDevice {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "cpu" => Ok(ComputeDevice::Cpu),
            "wgpu" | "gpu" => Ok(ComputeDevice::Wgpu),
            other => Err(format!("unknown device `{other}`; expected cpu or wgpu")),
        }
    }
}

/// Which of the three models.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    /// VAE with a transition over the whole latent.
    Vae,
    /// GQN-like model conditioned on the absolute viewpoint.
    Gqn,
    /// VAE with disentangled shape and pose latents.
    Vaesp,
}

impl ModelKind {
    /// All kinds, in the paper's order.
    pub const ALL: [ModelKind; 3] = [ModelKind::Vae, ModelKind::Gqn, ModelKind::Vaesp];

    /// The lowercase name used on the command line and in folder names.
    pub fn name(self) -> &'static str {
        match self {
            ModelKind::Vae => "vae",
            ModelKind::Gqn => "gqn",
            ModelKind::Vaesp => "vaesp",
        }
    }

    /// The trainable parameter count the paper reports for this model.
    pub fn paper_parameter_count(self) -> usize {
        match self {
            ModelKind::Vae => 474_737,
            ModelKind::Gqn => 361_281,
            ModelKind::Vaesp => 464_449,
        }
    }

    /// Whether a training sample carries a second instance seen from the same viewpoints.
    pub fn needs_partner(self) -> bool {
        self == ModelKind::Vaesp
    }

    /// Images a training sample renders and encodes: two views, of two instances for the VAEsp.
    pub fn images_per_sample(self) -> usize {
        if self.needs_partner() { 4 } else { 2 }
    }
}

impl fmt::Display for ModelKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown model name.
#[derive(Debug, thiserror::Error)]
#[error("unknown model `{0}`; expected one of vae, gqn, vaesp")]
pub struct UnknownModel(pub String);

impl FromStr for ModelKind {
    type Err = UnknownModel;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        ModelKind::ALL
            .into_iter()
            .find(|k| k.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| UnknownModel(s.to_string()))
    }
}

/// One training batch as tensors: `B` samples of an instance seen at a viewpoint and at a next
/// viewpoint.
#[derive(Debug, Clone)]
pub struct Observations {
    /// Views at the first viewpoint, `[B, 3, 120, 120]`.
    pub first: Tensor<4>,
    /// Views at the next viewpoint, `[B, 3, 120, 120]`.
    pub next: Tensor<4>,
    /// Absolute 7-D poses of the first viewpoints, `[B, 7]`.
    pub first_pose: Tensor<2>,
    /// Absolute 7-D poses of the next viewpoints, `[B, 7]`.
    pub next_pose: Tensor<2>,
    /// 7-D actions from the first to the next viewpoint, `[B, 7]`.
    pub action: Tensor<2>,
    /// For the VAEsp: a second instance seen at the same two viewpoints (`first`, `next`).
    pub partner: Option<(Tensor<4>, Tensor<4>)>,
}

impl Observations {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.first.dims()[0]
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A model's objective terms on one batch, before GECO weighs them.
#[derive(Debug, Clone)]
pub struct Objective {
    /// Sum of squared errors of each reconstructed image (the current view), `[M]`.
    pub reconstruction_sse: Tensor<1>,
    /// Sum of squared errors of each predicted image (the next view), `[M]`.
    pub prediction_sse: Tensor<1>,
    /// KL of the posteriors to the standard-normal prior, mean over samples, `[1]`.
    pub kl_prior: Tensor<1>,
    /// KL of the next observation's posterior to the transition's predicted belief, mean over
    /// samples, `[1]` (zero for the GQN, which has no transition).
    pub kl_transition: Tensor<1>,
    /// The VAEsp's pose disagreement: the symmetric KL between the pose beliefs of its two
    /// instances seen from the same viewpoint, mean over samples and views, `[1]`; weighted by
    /// `geco.pose_agreement` in the loss. `None` for the models without a pose latent.
    pub pose_disagreement: Option<Tensor<1>>,
    /// The VAEsp's pose contrast: the pose means' distance between its two instances at one
    /// viewpoint over their distance between viewpoints, `[1]`; weighted by `geco.pose_contrast`
    /// in the loss. `None` for the models without a pose latent.
    pub pose_contrast: Option<Tensor<1>>,
    /// The mean structural dissimilarity `1 − SSIM` of the decoded images (reconstructions and
    /// predictions) against their targets, `[1]`; weighted by `geco.ssim_weight` in the loss.
    /// `None` unless the objective's [`ImageError`] scores it.
    pub structural_dissimilarity: Option<Tensor<1>>,
}

/// Standard-normal noise for the reparameterisation trick, drawn on the host from a seeded
/// ChaCha8 stream so that a step's noise depends only on the run's seed and the step (and a
/// resumed run draws exactly what the uninterrupted one would have).
#[derive(Debug, Clone)]
pub struct Noise {
    rng: ChaCha8Rng,
    device: Device,
}

impl Noise {
    /// The noise of `step` of a run seeded with `seed`, as tensors on `device`.
    pub fn for_step(seed: u64, step: u64, device: &Device) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6E6F_6973_6500_0000);
        rng.set_stream(step);
        Self {
            rng,
            device: device.clone(),
        }
    }

    /// A `[rows, cols]` tensor of independent standard-normal draws (Box–Muller).
    pub fn standard_normal(&mut self, rows: usize, cols: usize) -> Tensor<2> {
        let values = standard_normal_values(&mut self.rng, rows * cols);
        Tensor::from_data(TensorData::new(values, [rows, cols]), &self.device)
    }
}

/// `len` independent standard-normal draws from `rng` (Box–Muller, two per pair of uniforms): the
/// one normal sampler of the crate, for the trainer's noise and the planner's search alike.
pub fn standard_normal_values(rng: &mut impl Rng, len: usize) -> Vec<f32> {
    let mut values = Vec::with_capacity(len + 1);
    while values.len() < len {
        let u1: f64 = 1.0 - rng.random::<f64>();
        let u2: f64 = rng.random();
        let r = (-2.0 * u1.ln()).sqrt();
        let theta = std::f64::consts::TAU * u2;
        values.push((r * theta.cos()) as f32);
        values.push((r * theta.sin()) as f32);
    }
    values.truncate(len);
    values
}

/// What the trainer, the pictures and the tests need from each of the three models.
pub trait GenerativeModel: Module + Sized {
    /// Which model this is.
    const KIND: ModelKind;

    /// A freshly initialised model (weights from the device's seeded RNG).
    fn init(config: &ModelConfig, device: &Device) -> Self;

    /// The objective terms on `batch`, sampling latents with `noise` and measuring each decoded
    /// image's error with `error`.
    fn objective(&self, batch: &Observations, noise: &mut Noise, error: ImageError) -> Objective;

    /// The posterior over the whole latent of `images` `[N, 3, 120, 120]`: `[N, D]` (for the VAEsp
    /// the shape columns, then the pose columns; see [`LatentLayout`]).
    fn posterior(&self, images: Tensor<4>) -> Gaussian;

    /// The planner's belief over the next latent after `action` `[N, 7]` from the posterior
    /// `current` (the transition's input at the posterior mean): the belief transition's where
    /// [`refit`](crate::train::refit) fitted one to the encoder, else the jointly trained
    /// transition's. `None` for a model without a transition (the GQN, whose latent does not
    /// depend on the viewpoint).
    fn predict_belief(&self, current: &Gaussian, action: Tensor<2>) -> Option<Gaussian>;

    /// The latent the decoder draws the view after `action` `[N, 7]` from, given the posterior
    /// `current`: the mean of the jointly trained transition's prediction, whose latents decode
    /// sharper than the belief transition's (the decoder was trained on them). `None` for a model
    /// without a transition.
    fn imagined_latent(&self, current: &Gaussian, action: Tensor<2>) -> Option<Tensor<2>>;

    /// The loss of the refit ([`crate::train::refit`]) on `batch`: the mean KL from each next
    /// view's posterior to the belief the planner predicts ([`predict_belief`]
    /// (GenerativeModel::predict_belief)) from the first view's posterior after the batch's
    /// action, over the columns the transition moves (`layout`'s pose columns). Both posteriors
    /// are detached: the belief transition is fitted to the encoder as the planner uses it, from
    /// the posterior mean. `None` for a model without a transition (the GQN).
    fn transition_fit(&self, batch: &Observations, layout: LatentLayout) -> Option<Tensor<1>> {
        let b = batch.len();
        let both = self.posterior(Tensor::cat(
            vec![batch.first.clone(), batch.next.clone()],
            0,
        ));
        let both = Gaussian {
            mean: both.mean.detach(),
            log_var: both.log_var.detach(),
        };
        let predicted = self.predict_belief(&both.rows(0, b), batch.action.clone())?;
        let columns = layout.pose_columns();
        let (start, len) = (columns.start, columns.len());
        Some(
            both.rows(b, b)
                .columns(start, len)
                .kl_to(&predicted.columns(start, len))
                .mean(),
        )
    }

    /// The jointly trained transition and the belief transition's slot (`None` until a refit),
    /// for the refit's two steps below; `None` for a model without a transition (the GQN).
    fn transition_slots(&mut self) -> Option<(&Transition, &mut Option<Transition>)>;

    /// The model with a belief transition (the planner's, see [`predict_belief`]
    /// (GenerativeModel::predict_belief)): where it has none yet, a copy of the jointly trained
    /// transition with parameters of its own, which the refit trains. The GQN, which has no
    /// transition, as it is.
    fn with_belief_transition(mut self) -> Self {
        if let Some((joint, belief @ None)) = self.transition_slots() {
            *belief = Some(joint.fresh_copy());
        }
        self
    }

    /// The model with every parameter but the belief transition's frozen (not tracked by
    /// autodiff), so that the refit trains it alone; the GQN, which has none, entirely frozen.
    fn only_belief_transition_trains(mut self) -> Self {
        let belief = self
            .transition_slots()
            .and_then(|(_, belief)| belief.clone());
        let mut frozen = self.no_grad();
        if let Some((_, slot)) = frozen.transition_slots() {
            *slot = belief;
        }
        frozen
    }

    /// Image means (unclamped, see [`to_image`]) of latents `[N, D]` seen from the absolute
    /// `pose` `[N, 7]` (only the GQN's decoder uses the pose).
    fn decode_latent(&self, latent: Tensor<2>, pose: Tensor<2>) -> Tensor<4>;

    /// Reconstructions of `images` `[N, 3, 120, 120]`, seen from `pose` `[N, 7]`, from their
    /// posterior means (only the GQN uses the pose), as images in `[0, 1]`.
    fn reconstruct(&self, images: Tensor<4>, pose: Tensor<2>) -> Tensor<4> {
        to_image(self.decode_latent(self.posterior(images).mean, pose))
    }

    /// One-step predictions of the views after `action` `[N, 7]` (to absolute `next_pose`
    /// `[N, 7]`) from `images`, through posterior and transition means, as images in `[0, 1]`.
    fn predict(&self, images: Tensor<4>, action: Tensor<2>, next_pose: Tensor<2>) -> Tensor<4> {
        let current = self.posterior(images);
        let latent = self
            .imagined_latent(&current, action)
            .unwrap_or(current.mean);
        to_image(self.decode_latent(latent, next_pose))
    }
}

/// What the dimensions of a model's latent mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum LatentLayout {
    /// One latent for everything (VAE, GQN).
    Single {
        /// Latent dimensions.
        dim: usize,
    },
    /// The VAEsp's shape columns `0..shape` followed by its pose columns `shape..shape + pose`.
    ShapePose {
        /// Shape latent dimensions.
        shape: usize,
        /// Pose latent dimensions.
        pose: usize,
    },
}

impl LatentLayout {
    /// The layout of `kind` built from `config`.
    pub fn of(kind: ModelKind, config: &ModelConfig) -> Self {
        match kind {
            ModelKind::Vae | ModelKind::Gqn => LatentLayout::Single {
                dim: config.latent_dim,
            },
            ModelKind::Vaesp => LatentLayout::ShapePose {
                shape: config.shape_dim,
                pose: config.pose_dim,
            },
        }
    }

    /// Total latent dimensions.
    pub fn dim(self) -> usize {
        match self {
            LatentLayout::Single { dim } => dim,
            LatentLayout::ShapePose { shape, pose } => shape + pose,
        }
    }

    /// The columns that describe the viewpoint, which planning compares with the preferred
    /// observation's: the pose part of a VAEsp (the preferred image may show another instance),
    /// the whole latent otherwise.
    pub fn pose_columns(self) -> std::ops::Range<usize> {
        match self {
            LatentLayout::Single { dim } => 0..dim,
            LatentLayout::ShapePose { shape, pose } => shape..shape + pose,
        }
    }

    /// The shape columns of a VAEsp (`None` for a single latent).
    pub fn shape_columns(self) -> Option<std::ops::Range<usize>> {
        match self {
            LatentLayout::Single { .. } => None,
            LatentLayout::ShapePose { shape, .. } => Some(0..shape),
        }
    }
}

pub use kernels::image_sse;

/// How the objective measures an image's error: the sum of squared errors with each pixel's
/// *chroma* (its error's deviation from the mean of its three channels) counted `chroma_weight`
/// times and its brightness (that mean) once, `Σ_p 3·ē_p² + w·Σ_c (e_pc − ē_p)²`. At weight 1 it
/// is the plain sum of squared errors. Hue is a weak part of a view's variance behind brightness
/// and shape, which networks learn first: at weight 1 the generalising models drew every object in
/// grey, and weighting the chroma gives its gradient the strength to be learned (`[geco]
/// chroma_weight`; docs/training.md, Generalising models). As a likelihood, it is a Gaussian whose
/// variance along the two chroma directions of colour space is `1/w` of that along brightness.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageError {
    /// How many times each pixel's chroma error counts (1: the plain sum of squared errors).
    pub chroma_weight: f32,
    /// Whether the objective also scores each image's structural dissimilarity, 1 − SSIM (the
    /// evaluation's measure), which `[geco] ssim_weight` weighs in the loss: the squared error
    /// rewards the blur that averages plausible views, SSIM rewards the local contrast and
    /// structure that blur loses.
    pub structure: bool,
}

impl ImageError {
    /// The plain sum of squared errors (the paper's objective).
    pub const PLAIN: Self = Self {
        chroma_weight: 1.0,
        structure: false,
    };

    /// Per-image error `[N]` of `output` `[N, 3, H, W]` against the images of `targets` stacked in
    /// order, as [`image_sse`] lays them out ([`kernels::chroma_weighted_sse`]).
    pub fn sse(self, output: Tensor<4>, targets: &[Tensor<4>]) -> Tensor<1> {
        kernels::chroma_weighted_sse(output, targets, self.chroma_weight)
    }

    /// The mean structural dissimilarity `1 − SSIM` `[1]` of `output` `[N, 3, H, W]` against the
    /// stacked `targets` ([`kernels::image_ssim`]), when this error scores it (`None` otherwise,
    /// and nothing is computed).
    pub fn dissimilarity(self, output: Tensor<4>, targets: &[Tensor<4>]) -> Option<Tensor<1>> {
        self.structure.then(|| {
            kernels::image_ssim(output, targets)
                .neg()
                .add_scalar(1.0)
                .mean()
        })
    }
}

/// The trainable parameter count of `kind` built from `config`.
pub fn parameter_count(kind: ModelKind, config: &ModelConfig, device: &Device) -> usize {
    match kind {
        ModelKind::Vae => Vae::init(config, device).num_params(),
        ModelKind::Gqn => Gqn::init(config, device).num_params(),
        ModelKind::Vaesp => Vaesp::init(config, device).num_params(),
    }
}

#[cfg(test)]
pub(crate) mod test_support {
    use super::*;
    use crate::config::TrainConfig;
    use crate::mesh::procedural::Category;

    /// The paper's model sizes.
    pub fn paper_config() -> ModelConfig {
        TrainConfig::for_category(Category::Can).model
    }

    /// A batch of `b` random observations on the CPU device (autodiff when asked).
    pub fn random_batch(b: usize, partner: bool, device: &Device) -> Observations {
        let mut noise = Noise::for_step(7, 0, device);
        let image = |noise: &mut Noise| {
            burn::tensor::activation::sigmoid(noise.standard_normal(b, 3 * 120 * 120))
                .reshape([b, 3, 120, 120])
        };
        Observations {
            first: image(&mut noise),
            next: image(&mut noise),
            first_pose: noise.standard_normal(b, 7),
            next_pose: noise.standard_normal(b, 7),
            action: noise.standard_normal(b, 7),
            partner: partner.then(|| (image(&mut noise), image(&mut noise))),
        }
    }

    /// Checks the shapes every model's outputs must have.
    pub fn check_model_shapes<M: GenerativeModel>() {
        let device = Device::flex();
        let model = M::init(&paper_config(), &device);
        let batch = random_batch(2, M::KIND.needs_partner(), &device);
        let mut noise = Noise::for_step(0, 0, &device);
        let objective = model.objective(&batch, &mut noise, ImageError::PLAIN);
        let m = if M::KIND.needs_partner() { 4 } else { 2 };
        assert_eq!(objective.reconstruction_sse.dims(), [m]);
        assert_eq!(objective.prediction_sse.dims(), [m]);
        assert_eq!(objective.kl_prior.dims(), [1]);
        assert_eq!(objective.kl_transition.dims(), [1]);
        let reconstructed = model.reconstruct(batch.first.clone(), batch.first_pose.clone());
        assert_eq!(reconstructed.dims(), [2, 3, 120, 120]);
        let predicted = model.predict(batch.first, batch.action, batch.next_pose);
        assert_eq!(predicted.dims(), [2, 3, 120, 120]);
    }

    /// Checks the refit's contract: a new belief transition predicts as the joint one does; a
    /// refit step on [`GenerativeModel::transition_fit`] moves the planner's beliefs and
    /// lowers the fit's loss, and leaves the encoder, the joint transition (the imagined
    /// latents) and the decoder as they were (the copy trains apart from the original).
    pub fn check_refit_trains_the_belief_transition_alone<M: GenerativeModel>() {
        let device = Device::flex().autodiff();
        device.seed(3);
        let config = paper_config();
        let layout = LatentLayout::of(M::KIND, &config);
        let joint = M::init(&config, &device);
        let batch = random_batch(4, false, &device);
        let host = |t: Tensor<2>| t.into_data().try_into_vec::<f32>().unwrap();
        let posterior = |m: &M| m.valid().posterior(batch.first.clone().inner());
        let belief = |m: &M| {
            host(
                m.valid()
                    .predict_belief(&posterior(m), batch.action.clone().inner())
                    .unwrap()
                    .mean,
            )
        };
        let imagined = |m: &M| {
            host(
                m.valid()
                    .imagined_latent(&posterior(m), batch.action.clone().inner())
                    .unwrap(),
            )
        };
        let decoded = |m: &M| {
            let d = m
                .valid()
                .decode_latent(posterior(m).mean, batch.next_pose.clone().inner());
            d.into_data().try_into_vec::<f32>().unwrap()
        };
        let fit = |m: &M| {
            m.transition_fit(&batch, layout)
                .unwrap()
                .into_scalar::<f32>()
        };
        let mut model = joint.clone().with_belief_transition();
        assert_eq!(belief(&model), belief(&joint), "{}", M::KIND);
        assert_eq!(imagined(&model), imagined(&joint), "{}", M::KIND);
        model = model.only_belief_transition_trains();
        let before = fit(&model);
        let mut optimizer = burn::optim::AdamConfig::new().init();
        for _ in 0..5 {
            let loss = model.transition_fit(&batch, layout).unwrap();
            let grads = burn::optim::GradientsParams::from_grads(loss.backward(), &model);
            model = optimizer.step(1e-2, model, grads);
        }
        assert!(fit(&model) < before, "{}: the fit did not fall", M::KIND);
        assert_ne!(belief(&model), belief(&joint), "{}", M::KIND);
        let same = |a: Vec<f32>, b: Vec<f32>, what: &str| assert_eq!(a, b, "{}: {what}", M::KIND);
        same(
            host(posterior(&model).mean),
            host(posterior(&joint).mean),
            "the encoder moved",
        );
        same(
            imagined(&model),
            imagined(&joint),
            "the joint transition moved",
        );
        same(decoded(&model), decoded(&joint), "the decoder moved");
    }

    /// Checks which image each decoded row of the objective is scored against: the
    /// reconstruction rows against the current views (they do not move when the next view, the
    /// action or the next pose change), the prediction rows against the next view (they move with
    /// it, and with the action or next pose that the prediction is made for).
    pub fn check_rows_meet_their_targets<M: GenerativeModel>() {
        let device = Device::flex();
        let model = M::init(&paper_config(), &device);
        let batch = random_batch(2, M::KIND.needs_partner(), &device);
        let objective = |batch: &Observations| {
            let mut noise = Noise::for_step(5, 0, &device);
            let o = model.objective(batch, &mut noise, ImageError::PLAIN);
            let host = |t: Tensor<1>| t.into_data().try_into_vec::<f32>().unwrap();
            (host(o.reconstruction_sse), host(o.prediction_sse))
        };
        let (reconstruction, prediction) = objective(&batch);
        let other = random_batch(2, false, &device);
        let new_next = Observations {
            next: other.first.clone(),
            ..batch.clone()
        };
        let (r, p) = objective(&new_next);
        assert_eq!(
            r,
            reconstruction,
            "{}: the reconstruction saw the next view",
            M::KIND
        );
        assert_ne!(
            p,
            prediction,
            "{}: the prediction ignores the next view",
            M::KIND
        );
        // (random_batch draws from one seed: a move of its own comes from another.)
        let mut moves = Noise::for_step(11, 0, &device);
        let new_move = Observations {
            action: moves.standard_normal(2, 7),
            next_pose: moves.standard_normal(2, 7),
            ..batch.clone()
        };
        let (r, p) = objective(&new_move);
        assert_eq!(
            r,
            reconstruction,
            "{}: the reconstruction saw the move",
            M::KIND
        );
        assert_ne!(
            p,
            prediction,
            "{}: the prediction ignores the move",
            M::KIND
        );
    }
}

#[cfg(test)]
mod tests {
    use super::test_support::paper_config;
    use super::*;

    #[test]
    fn parameter_counts_are_stable() {
        // Pinned: a change here changes the architecture (see docs/training.md for the paper's
        // counts).
        let device = Device::flex();
        let config = paper_config();
        assert_eq!(parameter_count(ModelKind::Vae, &config, &device), 267_507);
        assert_eq!(parameter_count(ModelKind::Gqn, &config, &device), 291_779);
        assert_eq!(parameter_count(ModelKind::Vaesp, &config, &device), 262_355);
    }

    #[test]
    fn the_chroma_weight_scales_chroma_errors_and_leaves_brightness_errors() {
        // Errors of one image `[1, 3, 2, 2]` against a grey target: a brightness error (the same
        // in every channel) and a chroma error (channels summing to zero), and their sum.
        let device = Device::flex().autodiff();
        let target = Tensor::<4>::full([1, 3, 2, 2], 0.5, &device);
        let brightness = Tensor::<4>::full([1, 3, 2, 2], 0.1, &device);
        let chroma = Tensor::<4>::from_data(
            TensorData::new([[0.2f32; 4], [-0.2; 4], [0.0; 4]].concat(), [1, 3, 2, 2]),
            &device,
        );
        let weighted = ImageError {
            chroma_weight: 9.0,
            structure: false,
        };
        let value = |error: ImageError, e: &Tensor<4>| {
            let sse = error.sse(target.clone() + e.clone(), std::slice::from_ref(&target));
            sse.into_scalar()
        };
        let close = |a: f32, b: f32| (a - b).abs() < 1e-5 * b.max(1.0);
        // 12 values of 0.1²; 8 values of 0.2².
        assert!(close(value(ImageError::PLAIN, &brightness), 0.12));
        assert!(close(value(weighted, &brightness), 0.12));
        assert!(close(value(ImageError::PLAIN, &chroma), 0.32));
        assert!(close(value(weighted, &chroma), 9.0 * 0.32));
        let both = brightness.clone() + chroma.clone();
        assert!(close(value(weighted, &both), 0.12 + 9.0 * 0.32));
        // The gradient reaching the output: 2·(brightness error + 9 · chroma error).
        let output = (target.clone() + both).require_grad();
        let grads = weighted
            .sse(output.clone(), std::slice::from_ref(&target))
            .sum()
            .backward();
        let gradient: Vec<f32> = output
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_into_vec()
            .unwrap();
        let expected = [[2.0 * (0.1 + 1.8); 4], [2.0 * (0.1 - 1.8); 4], [0.2; 4]].concat();
        assert!(
            gradient
                .iter()
                .zip(&expected)
                .all(|(g, e)| (g - e).abs() < 1e-4),
            "{gradient:?}"
        );
    }

    #[test]
    fn noise_is_standard_normal_and_seeded() {
        let device = Device::flex();
        let draw = |seed, step| -> Vec<f32> {
            Noise::for_step(seed, step, &device)
                .standard_normal(100, 100)
                .into_data()
                .try_into_vec()
                .unwrap()
        };
        let a = draw(1, 5);
        assert_eq!(a, draw(1, 5));
        assert_ne!(a, draw(1, 6));
        assert_ne!(a, draw(2, 5));
        let mean = a.iter().sum::<f32>() / a.len() as f32;
        let var = a.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / a.len() as f32;
        assert!(
            mean.abs() < 0.05 && (var - 1.0).abs() < 0.05,
            "{mean} {var}"
        );
    }

    #[test]
    fn model_names_parse() {
        for kind in ModelKind::ALL {
            assert_eq!(kind.name().parse::<ModelKind>().unwrap(), kind);
        }
        let err = "vqvae".parse::<ModelKind>().unwrap_err().to_string();
        assert!(err.contains("vqvae") && err.contains("vaesp"), "{err}");
    }
}
