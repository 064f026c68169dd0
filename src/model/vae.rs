//! The VAE baseline: one latent for everything, a transition over the whole latent.

use burn::prelude::*;

use super::blocks::{ConvDecoder, ConvEncoder, Gaussian, GaussianHead, Transition};
use super::{GenerativeModel, ImageError, ModelKind, Noise, Objective, Observations};
use crate::config::ModelConfig;

/// Encoder, 24-D Gaussian latent, mirrored decoder and transition MLP (latent + action → latent).
#[derive(Module, Debug)]
pub struct Vae {
    encoder: ConvEncoder,
    latent: GaussianHead,
    decoder: ConvDecoder,
    transition: Transition,
    /// The planner's transition, fitted to the encoder by `refit` (see
    /// [`GenerativeModel::predict_belief`]); `None` until then, and the planner uses `transition`.
    belief_transition: Option<Transition>,
}

impl GenerativeModel for Vae {
    const KIND: ModelKind = ModelKind::Vae;

    fn init(config: &ModelConfig, device: &Device) -> Self {
        let (encoder, features) = ConvEncoder::from_config(config, device);
        let slope = config.leaky_slope;
        Self {
            encoder,
            latent: GaussianHead::new(features, config.latent_dim, device),
            decoder: ConvDecoder::new(config.latent_dim, &config.encoder_channels, slope, device),
            transition: Transition::new(
                config.latent_dim,
                &config.transition_hidden,
                slope,
                device,
            ),
            belief_transition: None,
        }
    }

    fn objective(&self, batch: &Observations, noise: &mut Noise, error: ImageError) -> Objective {
        let b = batch.len();
        // One encoder pass over both views.
        let images = Tensor::cat(vec![batch.first.clone(), batch.next.clone()], 0);
        let posterior = self.latent.forward(self.encoder.forward(images));
        let (current, next) = (posterior.rows(0, b), posterior.rows(b, b));
        let dim = current.mean.dims()[1];
        let state = current.sample(noise.standard_normal(b, dim));
        let predicted = self.transition.forward(state.clone(), batch.action.clone());
        let next_state = predicted.sample(noise.standard_normal(b, dim));
        let decoded = self
            .decoder
            .forward(Tensor::cat(vec![state, next_state], 0));
        // One pass scores both halves: rows 0..b against the current views, b..2b the next.
        let targets = [batch.first.clone(), batch.next.clone()];
        let sse = error.sse(decoded.clone(), &targets);
        Objective {
            reconstruction_sse: sse.clone().narrow(0, 0, b),
            prediction_sse: sse.narrow(0, b, b),
            kl_prior: current.kl_to_standard_normal().mean(),
            kl_transition: next.kl_to(&predicted).mean(),
            pose_disagreement: None,
            pose_contrast: None,
            structural_dissimilarity: error.dissimilarity(decoded, &targets),
        }
    }

    fn posterior(&self, images: Tensor<4>) -> Gaussian {
        self.latent.forward(self.encoder.forward(images))
    }

    fn predict_belief(&self, current: &Gaussian, action: Tensor<2>) -> Option<Gaussian> {
        let transition = self.belief_transition.as_ref().unwrap_or(&self.transition);
        Some(transition.forward(current.mean.clone(), action))
    }

    fn imagined_latent(&self, current: &Gaussian, action: Tensor<2>) -> Option<Tensor<2>> {
        Some(self.transition.forward(current.mean.clone(), action).mean)
    }

    fn decode_latent(&self, latent: Tensor<2>, _pose: Tensor<2>) -> Tensor<4> {
        self.decoder.forward(latent)
    }

    fn transition_slots(&mut self) -> Option<(&Transition, &mut Option<Transition>)> {
        Some((&self.transition, &mut self.belief_transition))
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn shapes() {
        super::super::test_support::check_model_shapes::<super::Vae>();
    }

    #[test]
    fn reconstruction_and_prediction_rows_meet_their_own_targets() {
        super::super::test_support::check_rows_meet_their_targets::<super::Vae>();
    }

    #[test]
    fn the_refit_trains_the_belief_transition_alone() {
        super::super::test_support::check_refit_trains_the_belief_transition_alone::<super::Vae>();
    }
}
