//! The GQN-like baseline: the decoder is told the absolute pose of the view it must draw.

use burn::nn::{LeakyRelu, LeakyReluConfig, Linear, LinearConfig};
use burn::prelude::*;

use super::blocks::{ConvDecoder, ConvEncoder, Gaussian, GaussianHead, Transition};
use super::{GenerativeModel, ImageError, ModelKind, Noise, Objective, Observations};
use crate::camera::POSE_LEN;
use crate::config::ModelConfig;

/// Encoder, 24-D Gaussian latent, and a decoder of the latent concatenated with a 7-D viewpoint
/// through a 128-unit layer. No transition: the viewpoint says where the camera went.
#[derive(Module, Debug)]
pub struct Gqn {
    encoder: ConvEncoder,
    latent: GaussianHead,
    viewpoint: Linear,
    activation: LeakyRelu,
    decoder: ConvDecoder,
}

impl Gqn {
    fn decode(&self, latent: Tensor<2>, pose: Tensor<2>) -> Tensor<4> {
        let code = self
            .activation
            .forward(self.viewpoint.forward(Tensor::cat(vec![latent, pose], 1)));
        self.decoder.forward(code)
    }
}

impl GenerativeModel for Gqn {
    const KIND: ModelKind = ModelKind::Gqn;

    fn init(config: &ModelConfig, device: &Device) -> Self {
        let (encoder, features) = ConvEncoder::from_config(config, device);
        let slope = config.leaky_slope;
        Self {
            encoder,
            latent: GaussianHead::new(features, config.latent_dim, device),
            viewpoint: LinearConfig::new(config.latent_dim + POSE_LEN, config.gqn_hidden)
                .init(device),
            activation: LeakyReluConfig::new().with_negative_slope(slope).init(),
            decoder: ConvDecoder::new(config.gqn_hidden, &config.encoder_channels, slope, device),
        }
    }

    fn objective(&self, batch: &Observations, noise: &mut Noise, error: ImageError) -> Objective {
        let b = batch.len();
        let posterior = self
            .latent
            .forward(self.encoder.forward(batch.first.clone()));
        let dim = posterior.mean.dims()[1];
        let latent = posterior.sample(noise.standard_normal(b, dim));
        // Decode the same latent at the current and at the next viewpoint in one pass.
        let decoded = self.decode(
            Tensor::cat(vec![latent.clone(), latent], 0),
            Tensor::cat(vec![batch.first_pose.clone(), batch.next_pose.clone()], 0),
        );
        let device = posterior.mean.device();
        // One pass scores both halves: rows 0..b against the current views, b..2b the next.
        let targets = [batch.first.clone(), batch.next.clone()];
        let sse = error.sse(decoded.clone(), &targets);
        Objective {
            reconstruction_sse: sse.clone().narrow(0, 0, b),
            prediction_sse: sse.narrow(0, b, b),
            kl_prior: posterior.kl_to_standard_normal().mean(),
            kl_transition: Tensor::zeros([1], &device),
            pose_disagreement: None,
            pose_contrast: None,
            structural_dissimilarity: error.dissimilarity(decoded, &targets),
        }
    }

    fn posterior(&self, images: Tensor<4>) -> Gaussian {
        self.latent.forward(self.encoder.forward(images))
    }

    fn predict_belief(&self, _current: &Gaussian, _action: Tensor<2>) -> Option<Gaussian> {
        None
    }

    fn decode_latent(&self, latent: Tensor<2>, pose: Tensor<2>) -> Tensor<4> {
        self.decode(latent, pose)
    }

    fn imagined_latent(&self, _current: &Gaussian, _action: Tensor<2>) -> Option<Tensor<2>> {
        None
    }

    fn transition_slots(&mut self) -> Option<(&Transition, &mut Option<Transition>)> {
        None
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn shapes() {
        super::super::test_support::check_model_shapes::<super::Gqn>();
    }

    #[test]
    fn reconstruction_and_prediction_rows_meet_their_own_targets() {
        super::super::test_support::check_rows_meet_their_targets::<super::Gqn>();
    }
}
