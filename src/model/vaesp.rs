//! VAEsp: disentangled shape and pose latents, with the shape swap of the paper.

use burn::prelude::*;

use super::blocks::{ConvDecoder, ConvEncoder, Gaussian, GaussianHead, Transition};
use super::{GenerativeModel, ImageError, ModelKind, Noise, Objective, Observations};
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
    /// The planner's transition, fitted to the encoder by `refit` (see
    /// [`GenerativeModel::predict_belief`]); `None` until then, and the planner uses `transition`.
    belief_transition: Option<Transition>,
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
    /// The shape and pose column counts of a whole-latent belief.
    fn column_sizes(&self, belief: &Gaussian) -> (usize, usize) {
        let shape_dim = self.shape.mean.weight.val().dims()[1];
        (shape_dim, belief.mean.dims()[1] - shape_dim)
    }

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
        error: ImageError,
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
        // shapes asks the decoder to draw B's shape in A's pose, which must be B's view (both were
        // seen from the same viewpoint, so A's pose latent describes B's pose too), and A's shape
        // in B's pose, which must be A's view. Each swapped row is therefore scored against the
        // image of the instance whose *shape* it carries: the pose slot can only lower the loss by
        // carrying the viewpoint, and the shape slot by carrying the object.
        let (shape_a, shape_b) = (
            shapes.clone().narrow(0, 0, b),
            shapes.clone().narrow(0, b, b),
        );
        let (reconstruction_shapes, first_targets) = if swap {
            (
                Tensor::cat(vec![shape_b, shape_a], 0),
                [partner_first, batch.first.clone()],
            )
        } else {
            (shapes.clone(), [batch.first.clone(), partner_first])
        };
        let decoded = self.decode(
            Tensor::cat(vec![reconstruction_shapes, shapes], 0),
            Tensor::cat(vec![poses, next_poses], 0),
        );
        // One pass scores all four quarters: rows 0..2b against the first views' targets, 2b..4b
        // against the next views.
        let [first_a, first_b] = first_targets;
        let targets = [first_a, first_b, batch.next.clone(), partner_next];
        let sse = error.sse(decoded.clone(), &targets);
        Objective {
            reconstruction_sse: sse.clone().narrow(0, 0, 2 * b),
            prediction_sse: sse.narrow(0, 2 * b, 2 * b),
            kl_prior: (current.shape.kl_to_standard_normal()
                + current.pose.kl_to_standard_normal())
            .mean(),
            kl_transition: next_pose.kl_to(&predicted).mean(),
            pose_disagreement: Some(pose_disagreement(&beliefs.pose, b)),
            pose_contrast: Some(pose_contrast(&beliefs.pose, b)),
            structural_dissimilarity: error.dissimilarity(decoded, &targets),
        }
    }
}

/// The symmetric KL between the pose beliefs of instance A (rows `0..b` and `2b..3b` of `pose`,
/// the first and next views) and instance B (rows `b..2b` and `3b..4b`), each pair seen from one
/// viewpoint: mean over the `2b` pairs, `[1]`. Zero when the encoder gives both instances the
/// same pose belief at every viewpoint.
fn pose_disagreement(pose: &Gaussian, b: usize) -> Tensor<1> {
    let symmetric_kl = |a: Gaussian, partner: Gaussian| a.kl_to(&partner) + partner.kl_to(&a);
    let first = symmetric_kl(pose.rows(0, b), pose.rows(b, b));
    let next = symmetric_kl(pose.rows(2 * b, b), pose.rows(3 * b, b));
    (first + next).mean().mul_scalar(0.25)
}

/// How far apart the pose means of two instances lie at one viewpoint, relative to how far one
/// instance's lie between its two viewpoints, `[1]`: the sum over the `2b` same-viewpoint pairs
/// (rows of A `0..b`, `2b..3b` against B's `b..2b`, `3b..4b`) of the squared difference of the
/// means in units of the pair's mean variance, over the same sum for the `2b` same-instance
/// pairs (first against next view). The variances are held (detached), so neither widening the
/// beliefs nor shrinking every mean lowers it, unlike the KL of [`pose_disagreement`]: only pose
/// means that mark the viewpoint alike for both instances do, which is what the planner's nearest
/// pose to a preferred image of another instance needs.
fn pose_contrast(pose: &Gaussian, b: usize) -> Tensor<1> {
    let distance = |x: Gaussian, y: Gaussian| {
        let scale = (x.log_var.exp() + y.log_var.exp()).mul_scalar(0.5).detach();
        ((x.mean - y.mean).square() / scale).sum()
    };
    let [a_first, b_first, a_next, b_next] = [0, b, 2 * b, 3 * b].map(|start| pose.rows(start, b));
    let across_instances =
        distance(a_first.clone(), b_first.clone()) + distance(a_next.clone(), b_next.clone());
    let across_viewpoints = distance(a_first, a_next) + distance(b_first, b_next);
    across_instances / (across_viewpoints + 1e-6)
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
            belief_transition: None,
        }
    }

    fn objective(&self, batch: &Observations, noise: &mut Noise, error: ImageError) -> Objective {
        self.objective_with_swap(batch, noise, error, true)
    }

    fn posterior(&self, images: Tensor<4>) -> Gaussian {
        let beliefs = self.encode(images);
        Gaussian::concat(vec![beliefs.shape, beliefs.pose])
    }

    fn predict_belief(&self, current: &Gaussian, action: Tensor<2>) -> Option<Gaussian> {
        // The shape does not change when the camera moves: only the pose columns transition.
        let (shape_dim, pose_dim) = self.column_sizes(current);
        let transition = self.belief_transition.as_ref().unwrap_or(&self.transition);
        let pose = transition.forward(current.columns(shape_dim, pose_dim).mean, action);
        Some(Gaussian::concat(vec![current.columns(0, shape_dim), pose]))
    }

    fn imagined_latent(&self, current: &Gaussian, action: Tensor<2>) -> Option<Tensor<2>> {
        let (shape_dim, pose_dim) = self.column_sizes(current);
        let pose = self
            .transition
            .forward(current.columns(shape_dim, pose_dim).mean, action)
            .mean;
        Some(Tensor::cat(
            vec![current.mean.clone().narrow(1, 0, shape_dim), pose],
            1,
        ))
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
    use super::super::image_sse;
    use super::super::test_support::{check_model_shapes, paper_config, random_batch};
    use super::*;
    use crate::config::GecoConfig;

    #[test]
    fn shapes() {
        check_model_shapes::<Vaesp>();
    }

    #[test]
    fn the_refit_trains_the_belief_transition_alone() {
        super::super::test_support::check_refit_trains_the_belief_transition_alone::<Vaesp>();
    }

    fn values(t: Tensor<1>) -> Vec<f32> {
        t.into_data().try_into_vec().unwrap()
    }

    /// The posterior's columns are the shape head's, then the pose head's: the agent's pose
    /// columns, the transition and the service's shape/pose split all rely on that order.
    #[test]
    fn the_posterior_is_the_shape_head_then_the_pose_head() {
        let device = Device::flex();
        let model = Vaesp::init(&paper_config(), &device);
        let images = random_batch(3, true, &device).first;
        let beliefs = model.encode(images.clone());
        let posterior = model.posterior(images);
        let shape_dim = beliefs.shape.mean.dims()[1];
        let pose_dim = beliefs.pose.mean.dims()[1];
        assert_eq!(posterior.mean.dims(), [3, shape_dim + pose_dim]);
        let flat = |t: Tensor<2>| values(t.flatten(0, 1));
        for (part, head) in [
            (posterior.columns(0, shape_dim), beliefs.shape),
            (posterior.columns(shape_dim, pose_dim), beliefs.pose),
        ] {
            assert_eq!(flat(part.mean), flat(head.mean));
            assert_eq!(flat(part.log_var), flat(head.log_var));
        }
    }

    #[test]
    fn swapping_shapes_changes_the_decoded_images() {
        let device = Device::flex();
        let model = Vaesp::init(&paper_config(), &device);
        let batch = random_batch(2, true, &device);
        let run = |swap| {
            let mut noise = Noise::for_step(3, 0, &device);
            model.objective_with_swap(&batch, &mut noise, ImageError::PLAIN, swap)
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

    /// The pose disagreement is the symmetric KL (the mean of both directions) per viewpoint:
    /// instance A's pose belief N(0, 1) and B's N(1, 2) in each of 8 dimensions differ by
    /// ½·(KL(A‖B) + KL(B‖A)) = ½·8·½·((1 + 1)/2 + (2 + 1)/1 − 2) = 4 nats, at both viewpoints.
    #[test]
    fn pose_disagreement_is_the_symmetric_kl_per_viewpoint() {
        let device = Device::flex();
        let b = 3;
        let rows = |mean: f32, var: f32| Gaussian {
            mean: Tensor::full([b, 8], mean, &device),
            log_var: Tensor::full([b, 8], var.ln(), &device),
        };
        let (a, partner) = (rows(0.0, 1.0), rows(1.0, 2.0));
        let pose = Gaussian {
            mean: Tensor::cat(
                vec![a.mean.clone(), partner.mean.clone(), a.mean, partner.mean],
                0,
            ),
            log_var: Tensor::cat(
                vec![
                    a.log_var.clone(),
                    partner.log_var.clone(),
                    a.log_var,
                    partner.log_var,
                ],
                0,
            ),
        };
        let found = values(pose_disagreement(&pose, b))[0];
        assert!((found - 4.0).abs() < 1e-5, "{found}");
    }

    /// The pose contrast in a known case, and what it is blind to. Unit widths, one sample, two
    /// dimensions: A at (0, 0) and (0, 4), B at (1, 0) and (1, 4) from the first and next
    /// viewpoint. The instances lie 1 apart at each viewpoint, each instance's viewpoints 4 apart,
    /// so the contrast is (1 + 1) / (16 + 16). Scaling every mean and width alike, or widening
    /// every belief, leaves it where it was; moving B onto A at each viewpoint brings it to 0.
    #[test]
    fn pose_contrast_is_the_instances_distance_over_the_viewpoints_in_held_widths() {
        let device = Device::flex();
        let pose = |means: [[f32; 2]; 4], var: f32| Gaussian {
            mean: Tensor::<1>::from_floats(means.as_flattened(), &device).reshape([4, 2]),
            log_var: Tensor::full([4, 2], var.ln(), &device),
        };
        let points = [[0.0, 0.0], [1.0, 0.0], [0.0, 4.0], [1.0, 4.0]];
        let contrast = |means, var| values(pose_contrast(&pose(means, var), 1))[0];
        let expected = 2.0 / 32.0;
        let found = contrast(points, 1.0);
        assert!((found - expected).abs() < 1e-6, "{found}");
        let scaled = points.map(|p| p.map(|x| 3.0 * x));
        for (case, value) in [
            ("means and widths scaled by 3", contrast(scaled, 9.0)),
            ("every belief 10 times wider", contrast(points, 10.0)),
        ] {
            assert!((value - expected).abs() < 1e-6, "{case}: {value}");
        }
        let agreeing = [[0.0, 0.0], [0.0, 0.0], [0.0, 4.0], [0.0, 4.0]];
        assert_eq!(contrast(agreeing, 1.0), 0.0);
    }

    /// The trained can VAEsp's objective reports the disagreement and the contrast of its own
    /// encoder's pose beliefs: none between two copies of one instance, some between two
    /// instances; the loss adds each at the config's weight, and not at all at 0.
    #[test]
    fn the_objective_weighs_the_encoders_pose_disagreement_and_contrast() {
        let device = Device::flex();
        let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("models/paper/can-vaesp/model.ckpt");
        let (model, meta) = crate::checkpoint::load_model::<Vaesp>(&shipped, &device).unwrap();
        let objective = |batch: &Observations| {
            model.objective(
                batch,
                &mut Noise::for_step(1, 0, &device),
                ImageError::PLAIN,
            )
        };
        let mut twins = random_batch(2, true, &device);
        twins.partner = Some((twins.first.clone(), twins.next.clone()));
        let twin_objective = objective(&twins);
        for (term, same) in [
            ("disagreement", twin_objective.pose_disagreement),
            ("contrast", twin_objective.pose_contrast),
        ] {
            let same = values(same.unwrap())[0];
            assert!(
                same.abs() < 1e-3,
                "two copies of one instance have a pose {term} of {same}"
            );
        }

        let batch = random_batch(2, true, &device);
        let (partner_first, partner_next) = batch.partner.clone().unwrap();
        let beliefs = model.encode(Tensor::cat(
            vec![
                batch.first.clone(),
                partner_first,
                batch.next.clone(),
                partner_next,
            ],
            0,
        ));
        let expected = values(pose_disagreement(&beliefs.pose, 2))[0];
        let objective = objective(&batch);
        let found = values(objective.pose_disagreement.clone().unwrap())[0];
        assert!(
            expected > 0.1,
            "two random instances encode alike: {expected}"
        );
        assert!(
            (found - expected).abs() <= 1e-4 * expected,
            "{found} vs {expected}"
        );

        let contrast = values(objective.pose_contrast.clone().unwrap())[0];
        assert!(
            contrast > 0.0,
            "two random instances' pose contrast is {contrast}"
        );

        // Each weight adds its own term, 10 times over, and nothing at 0.
        for (term, value, set) in [
            (
                "agreement",
                found,
                (|c, w| c.pose_agreement = w) as fn(&mut GecoConfig, f64),
            ),
            ("contrast", contrast, |c, w| c.pose_contrast = w),
        ] {
            let loss_at = |weight: f64| {
                let mut config = meta.config.geco.clone();
                set(&mut config, weight);
                let geco = super::super::geco::Geco::new(&config);
                f64::from(values(super::super::geco::geco_loss(&objective, &geco))[0])
            };
            let (unweighted, weighted) = (loss_at(0.0), loss_at(10.0));
            let added = weighted - unweighted;
            assert!(
                (added - 10.0 * f64::from(value)).abs() <= 1e-4 * weighted.abs().max(1.0),
                "the {term} weight added {added}, against 10 × {value}"
            );
        }
    }

    /// A batch whose instance A is seen as all-black views and instance B as all-white ones.
    fn black_and_white_batch(b: usize, device: &Device) -> Observations {
        let mut batch = random_batch(b, true, device);
        let zeros = Tensor::zeros([b, 3, 120, 120], device);
        let ones = Tensor::ones([b, 3, 120, 120], device);
        batch.first = zeros.clone();
        batch.next = zeros;
        batch.partner = Some((ones.clone(), ones));
        batch
    }

    /// The shape and pose samples `[2B, ·]` (A's rows, then B's) that the objective draws for the
    /// first views with the noise of step 0 of `seed`: the first two draws of its stream.
    fn first_view_samples(
        model: &Vaesp,
        batch: &Observations,
        seed: u64,
    ) -> (Tensor<2>, Tensor<2>) {
        let b = batch.len();
        let device = batch.first.device();
        let (partner_first, _) = batch.partner.clone().unwrap();
        let beliefs = model.encode(Tensor::cat(vec![batch.first.clone(), partner_first], 0));
        let mut noise = Noise::for_step(seed, 0, &device);
        let shapes = beliefs.shape.sample(noise.standard_normal(2 * b, 16));
        let poses = beliefs.pose.sample(noise.standard_normal(2 * b, 8));
        (shapes, poses)
    }

    #[test]
    fn swapped_rows_are_scored_against_the_image_of_the_shape_they_carry() {
        // With the swap, the row that decodes B's shape in A's pose must be scored against B's
        // image (both were seen from the same viewpoint), and A's shape in B's pose against A's.
        // Recompute the decodes from the same noise and check which image each row was scored
        // against: A is black and B white, so a mix-up of the rows or targets is unmissable.
        let device = Device::flex();
        let model = Vaesp::init(&paper_config(), &device);
        let b = 2;
        let batch = black_and_white_batch(b, &device);
        let reconstruction_sse = |swap| {
            let mut noise = Noise::for_step(5, 0, &device);
            values(
                model
                    .objective_with_swap(&batch, &mut noise, ImageError::PLAIN, swap)
                    .reconstruction_sse,
            )
        };
        let (shapes, poses) = first_view_samples(&model, &batch, 5);
        let rows = |t: &Tensor<2>, instance: usize| t.clone().narrow(0, instance * b, b);
        let black = Tensor::zeros([b, 3, 120, 120], &device);
        let white = Tensor::ones([b, 3, 120, 120], &device);
        // SSE of decoding the shape of instance `shape` in the pose of instance `pose` (0 = A,
        // 1 = B) against `target`.
        let scored = |shape: usize, pose: usize, target: &Tensor<4>| {
            let decoded = model.decode(rows(&shapes, shape), rows(&poses, pose));
            values(image_sse(decoded, std::slice::from_ref(target)))
        };
        let close = |x: &[f32], y: &[f32]| {
            x.iter()
                .zip(y)
                .all(|(p, q)| (p - q).abs() <= 1e-3 * q.abs().max(1.0))
        };

        let swapped = reconstruction_sse(true);
        let (b_in_a_white, b_in_a_black) = (scored(1, 0, &white), scored(1, 0, &black));
        assert!(
            close(&swapped[..b], &b_in_a_white) && !close(&swapped[..b], &b_in_a_black),
            "B's shape in A's pose must be scored against B's (white) view: {:?}, against white {b_in_a_white:?}, against black {b_in_a_black:?}",
            &swapped[..b]
        );
        let (a_in_b_black, a_in_b_white) = (scored(0, 1, &black), scored(0, 1, &white));
        assert!(
            close(&swapped[b..], &a_in_b_black) && !close(&swapped[b..], &a_in_b_white),
            "A's shape in B's pose must be scored against A's (black) view: {:?}, against black {a_in_b_black:?}, against white {a_in_b_white:?}",
            &swapped[b..]
        );

        // Without the swap each row draws its own instance and is scored against its own view.
        let plain = reconstruction_sse(false);
        assert!(close(&plain[..b], &scored(0, 0, &black)), "{plain:?}");
        assert!(close(&plain[b..], &scored(1, 1, &white)), "{plain:?}");
    }

    #[test]
    fn swapped_reconstruction_reaches_both_instances_and_trains_both_heads() {
        let device = Device::flex().autodiff();
        let model = Vaesp::init(&paper_config(), &device);
        let mut batch = random_batch(2, true, &device);
        batch.first = batch.first.require_grad();
        let (partner_first, partner_next) = batch.partner.take().unwrap();
        let partner_first = partner_first.require_grad();
        batch.partner = Some((partner_first.clone(), partner_next));
        let input_grad = |swap: bool| {
            let mut noise = Noise::for_step(3, 0, &device);
            let objective = model.objective_with_swap(&batch, &mut noise, ImageError::PLAIN, swap);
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
