//! VAEsp: disentangled shape and pose latents, with the shape swap of the paper.

use burn::prelude::*;

use super::blocks::{ConvDecoder, ConvEncoder, Gaussian, GaussianHead, Transition, to_image};
use super::{GenerativeModel, ModelKind, Noise, Objective, Observations, image_sse};
use crate::config::ModelConfig;

/// Encoder with shape (16-D) and pose (8-D) heads, a decoder of both, and a transition over the
/// pose alone (the object's shape does not change when the camera moves).
#[derive(Module, Debug)]
pub struct Vaesp {
    encoder: ConvEncoder,
    shape: GaussianHead,
    pose: GaussianHead,
    decoder: ConvDecoder,
    transition: Transition,
}

/// The shape and pose beliefs of a batch of images.
#[derive(Debug, Clone)]
pub struct ShapePose {
    /// Belief over the shape latent, `[N, 16]`.
    pub shape: Gaussian,
    /// Belief over the pose latent, `[N, 8]`.
    pub pose: Gaussian,
}

impl Vaesp {
    /// Shape and pose beliefs of `images` `[N, 3, 120, 120]`.
    pub fn encode(&self, images: Tensor<4>) -> ShapePose {
        let features = self.encoder.forward(images);
        ShapePose {
            shape: self.shape.forward(features.clone()),
            pose: self.pose.forward(features),
        }
    }

    /// Image means (unclamped) from shape `[N, 16]` and pose `[N, 8]` latents.
    pub fn decode(&self, shape: Tensor<2>, pose: Tensor<2>) -> Tensor<4> {
        self.decoder.forward(Tensor::cat(vec![shape, pose], 1))
    }

    /// The objective with the shape swap switchable (on in training; off to test that it matters).
    pub(crate) fn objective_with_swap(
        &self,
        batch: &Observations,
        noise: &mut Noise,
        swap: bool,
    ) -> Objective {
        let b = batch.len();
        let (partner_first, partner_next) = batch
            .partner
            .clone()
            .expect("VAEsp batches carry a partner instance (ModelKind::needs_partner)");
        // Instance A = batch.first/next, instance B = partner; one encoder pass over all four views.
        let images = Tensor::cat(
            vec![
                batch.first.clone(),
                partner_first.clone(),
                batch.next.clone(),
                partner_next.clone(),
            ],
            0,
        );
        let beliefs = self.encode(images);
        let current = ShapePose {
            shape: beliefs.shape.rows(0, 2 * b),
            pose: beliefs.pose.rows(0, 2 * b),
        };
        let next_pose = beliefs.pose.rows(2 * b, 2 * b);
        let shape_dim = current.shape.mean.dims()[1];
        let pose_dim = current.pose.mean.dims()[1];
        let shapes = current
            .shape
            .sample(noise.standard_normal(2 * b, shape_dim));
        let poses = current.pose.sample(noise.standard_normal(2 * b, pose_dim));
        let actions = Tensor::cat(vec![batch.action.clone(), batch.action.clone()], 0);
        let predicted = self.transition.forward(poses.clone(), actions);
        let next_poses = predicted.sample(noise.standard_normal(2 * b, pose_dim));

        // Rows 0..b are instance A, b..2b instance B, both at the first viewpoint. Swapping the
        // shapes asks the decoder to draw B's shape in A's pose (= B's view, since both were seen
        // from the same viewpoint) and A's shape in B's pose.
        let (shape_a, shape_b) = (
            shapes.clone().narrow(0, 0, b),
            shapes.clone().narrow(0, b, b),
        );
        let reconstruction_shapes = if swap {
            Tensor::cat(vec![shape_b, shape_a], 0)
        } else {
            shapes.clone()
        };
        let decoded = self.decode(
            Tensor::cat(vec![reconstruction_shapes, shapes], 0),
            Tensor::cat(vec![poses, next_poses], 0),
        );
        let first_targets = Tensor::cat(vec![batch.first.clone(), partner_first], 0);
        let next_targets = Tensor::cat(vec![batch.next.clone(), partner_next], 0);
        Objective {
            reconstruction_sse: image_sse(decoded.clone().narrow(0, 0, 2 * b), first_targets),
            prediction_sse: image_sse(decoded.narrow(0, 2 * b, 2 * b), next_targets),
            kl_prior: (current.shape.kl_to_standard_normal()
                + current.pose.kl_to_standard_normal())
            .mean(),
            kl_transition: next_pose.kl_to(&predicted).mean(),
        }
    }
}

impl GenerativeModel for Vaesp {
    const KIND: ModelKind = ModelKind::Vaesp;

    fn init(config: &ModelConfig, device: &Device) -> Self {
        let (encoder, features) = ConvEncoder::from_config(config, device);
        let slope = config.leaky_slope;
        let latent = config.shape_dim + config.pose_dim;
        Self {
            encoder,
            shape: GaussianHead::new(features, config.shape_dim, device),
            pose: GaussianHead::new(features, config.pose_dim, device),
            decoder: ConvDecoder::new(latent, &config.encoder_channels, slope, device),
            transition: Transition::new(config.pose_dim, &config.transition_hidden, slope, device),
        }
    }

    fn objective(&self, batch: &Observations, noise: &mut Noise) -> Objective {
        self.objective_with_swap(batch, noise, true)
    }

    fn reconstruct(&self, images: Tensor<4>, _pose: Tensor<2>) -> Tensor<4> {
        let beliefs = self.encode(images);
        to_image(self.decode(beliefs.shape.mean, beliefs.pose.mean))
    }

    fn predict(&self, images: Tensor<4>, action: Tensor<2>, _next_pose: Tensor<2>) -> Tensor<4> {
        let beliefs = self.encode(images);
        let predicted = self.transition.forward(beliefs.pose.mean, action);
        to_image(self.decode(beliefs.shape.mean, predicted.mean))
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{check_model_shapes, paper_config, random_batch};
    use super::*;

    #[test]
    fn shapes() {
        check_model_shapes::<Vaesp>();
    }

    fn values(t: Tensor<1>) -> Vec<f32> {
        t.into_data().try_into_vec().unwrap()
    }

    #[test]
    fn swapping_shapes_changes_the_decoded_images() {
        let device = Device::flex();
        let model = Vaesp::init(&paper_config(), &device);
        let batch = random_batch(2, true, &device);
        let run = |swap| {
            let mut noise = Noise::for_step(3, 0, &device);
            model.objective_with_swap(&batch, &mut noise, swap)
        };
        let (swapped, plain) = (run(true), run(false));
        // Same noise, same poses: only the shapes fed to the reconstruction differ.
        assert_ne!(
            values(swapped.reconstruction_sse),
            values(plain.reconstruction_sse)
        );
        assert_eq!(values(swapped.prediction_sse), values(plain.prediction_sse));

        // The decoder draws the shape it is given: two clearly different shape codes in the same
        // pose give different images. (The encoder's means of two random images at
        // initialisation are too close to each other to show it reliably.)
        let beliefs = model.encode(batch.first.clone());
        let pose = beliefs.pose.mean;
        let shape_dim = beliefs.shape.mean.dims()[1];
        let draw =
            |value: f32| model.decode(Tensor::full([2, shape_dim], value, &device), pose.clone());
        let diff: f32 = values((draw(2.0) - draw(-2.0)).abs().sum()).pop().unwrap();
        assert!(
            diff > 1.0,
            "decoding another shape in the same pose changed nothing ({diff})"
        );
    }

    #[test]
    fn swapped_reconstruction_takes_the_partner_shape_and_trains_both_heads() {
        let device = Device::flex().autodiff();
        let model = Vaesp::init(&paper_config(), &device);
        let mut batch = random_batch(2, true, &device);
        batch.first = batch.first.require_grad();
        let (partner_first, partner_next) = batch.partner.take().unwrap();
        let partner_first = partner_first.require_grad();
        batch.partner = Some((partner_first.clone(), partner_next));
        let input_grad = |swap: bool| {
            let mut noise = Noise::for_step(3, 0, &device);
            let objective = model.objective_with_swap(&batch, &mut noise, swap);
            // The reconstruction of instance A's view alone (rows 0..2).
            let grads = objective
                .reconstruction_sse
                .narrow(0, 0, 2)
                .sum()
                .backward();
            let magnitude = |t: Option<Tensor<4>>| -> f32 {
                values(t.expect("input gradient").abs().sum())
                    .pop()
                    .unwrap()
            };
            let heads = |head: &GaussianHead| -> f32 {
                let grad = head.mean.weight.val().grad(&grads).expect("head gradient");
                values(grad.abs().sum()).pop().unwrap()
            };
            (
                magnitude(batch.first.grad(&grads)),
                magnitude(partner_first.grad(&grads)),
                heads(&model.shape),
                heads(&model.pose),
            )
        };
        let (own, partner, shape_head, pose_head) = input_grad(true);
        assert!(own > 0.0, "A's pose must come from A's image");
        assert!(
            partner > 0.0,
            "with the swap, A's view is drawn with B's shape"
        );
        assert!(
            shape_head > 0.0 && pose_head > 0.0,
            "{shape_head} {pose_head}"
        );
        let (_, partner_without_swap, _, _) = input_grad(false);
        assert_eq!(
            partner_without_swap, 0.0,
            "without the swap B's image cannot reach A's view"
        );
    }
}
