//! The building blocks the three models share: the convolutional encoder trunk, its mirrored
//! decoder, Gaussian heads and beliefs, and the transition MLP.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{LeakyRelu, LeakyReluConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::prelude::*;

use super::kernels;
use crate::render::IMAGE_SIZE;

/// Log-variances are clamped to this range before use, so that one bad step cannot overflow
/// `exp` (e^±10 spans any variance a unit-scale latent needs).
pub const LOG_VAR_RANGE: (f32, f32) = (-10.0, 10.0);

/// Spatial sizes after each stride-2 convolution of a `size`-pixel input (kernel 3, padding 1):
/// 120 → 60, 30, 15, 8, 4, 2.
pub fn encoder_sizes(size: usize, layers: usize) -> Vec<usize> {
    let mut sizes = Vec::with_capacity(layers);
    let mut s = size;
    for _ in 0..layers {
        s = (s - 1) / 2 + 1;
        sizes.push(s);
    }
    sizes
}

/// A diagonal Gaussian belief over a latent, `[N, D]` means and log-variances.
#[derive(Debug, Clone)]
pub struct Gaussian {
    /// Means, `[N, D]`.
    pub mean: Tensor<2>,
    /// Log-variances, `[N, D]`, clamped to [`LOG_VAR_RANGE`].
    pub log_var: Tensor<2>,
}

impl Gaussian {
    /// A one-row belief repeated as `k` rows, one per candidate action scored from it.
    pub fn repeat_rows(&self, k: usize) -> Gaussian {
        Gaussian {
            mean: self.mean.clone().repeat_dim(0, k),
            log_var: self.log_var.clone().repeat_dim(0, k),
        }
    }

    /// A reparameterised sample `mean + σ·eps` for standard-normal `eps` of the same shape.
    pub fn sample(&self, eps: Tensor<2>) -> Tensor<2> {
        self.mean.clone() + self.log_var.clone().mul_scalar(0.5).exp() * eps
    }

    /// KL divergence to the standard normal prior, summed over dimensions: `[N]`.
    pub fn kl_to_standard_normal(&self) -> Tensor<1> {
        let terms =
            self.log_var.clone().exp() + self.mean.clone().square() - self.log_var.clone() - 1.0;
        terms.sum_dim(1).squeeze_dim::<1>(1).mul_scalar(0.5)
    }

    /// KL divergence `KL(self ‖ other)`, summed over dimensions: `[N]`.
    pub fn kl_to(&self, other: &Gaussian) -> Tensor<1> {
        let var = self.log_var.clone().exp();
        let other_var = other.log_var.clone().exp();
        let diff = self.mean.clone() - other.mean.clone();
        let terms =
            other.log_var.clone() - self.log_var.clone() + (var + diff.square()) / other_var - 1.0;
        terms.sum_dim(1).squeeze_dim::<1>(1).mul_scalar(0.5)
    }

    /// The negative log density of each row of `points` `[K, D]` under this belief, summed over
    /// dimensions: `[K]`. A one-row belief scores every point; otherwise row `k` of the belief
    /// scores point `k`.
    pub fn neg_log_density(&self, points: Tensor<2>) -> Tensor<1> {
        let [k, _] = points.dims();
        let [mean, log_var, var] = self.for_rows(k);
        let ln_2pi = (2.0 * std::f64::consts::PI).ln();
        let terms = log_var + (points - mean).square() / var + ln_2pi;
        terms.sum_dim(1).squeeze_dim::<1>(1).mul_scalar(0.5)
    }

    /// The mean, log-variance and variance that score `k` rows: a one-row belief's repeated `k`
    /// times (its variance computed once, before the repeat: a planner scores thousands of
    /// candidates against one goal), any other belief's as they are.
    fn for_rows(&self, k: usize) -> [Tensor<2>; 3] {
        let var = self.log_var.clone().exp();
        let parts = [self.mean.clone(), self.log_var.clone(), var];
        if self.mean.dims()[0] == 1 && k != 1 {
            parts.map(|t| t.repeat_dim(0, k))
        } else {
            parts
        }
    }

    /// The expected negative log density under this belief of a point drawn from each row of
    /// `predicted` `[K, D]`, summed over dimensions: `[K]`, in closed form,
    /// `½ Σ_d [ln 2π + ln σ²_d + ((μ̂_d − μ_d)² + σ̂²_d) / σ²_d]`. It is
    /// [`neg_log_density`](Gaussian::neg_log_density) at the predicted means plus the predicted
    /// variance's share, so an uncertain prediction costs more than a confident one at the same
    /// mean. Broadcasts a one-row belief as `neg_log_density` does.
    pub fn expected_neg_log_density(&self, predicted: &Gaussian) -> Tensor<1> {
        let [k, _] = predicted.mean.dims();
        let [mean, log_var, var] = self.for_rows(k);
        let ln_2pi = (2.0 * std::f64::consts::PI).ln();
        let terms = log_var
            + ((predicted.mean.clone() - mean).square() + predicted.log_var.clone().exp()) / var
            + ln_2pi;
        terms.sum_dim(1).squeeze_dim::<1>(1).mul_scalar(0.5)
    }

    /// Columns `start..start + len` of the belief (a part of the latent, e.g. the VAEsp's pose).
    pub fn columns(&self, start: usize, len: usize) -> Gaussian {
        Gaussian {
            mean: self.mean.clone().narrow(1, start, len),
            log_var: self.log_var.clone().narrow(1, start, len),
        }
    }

    /// The beliefs side by side: `[N, D1 + D2 + …]` (independent parts of one latent).
    pub fn concat(parts: Vec<Gaussian>) -> Gaussian {
        let (means, log_vars) = parts.into_iter().map(|g| (g.mean, g.log_var)).unzip();
        Gaussian {
            mean: Tensor::cat(means, 1),
            log_var: Tensor::cat(log_vars, 1),
        }
    }

    /// Rows `start..start + len` of the belief.
    pub fn rows(&self, start: usize, len: usize) -> Gaussian {
        Gaussian {
            mean: self.mean.clone().narrow(0, start, len),
            log_var: self.log_var.clone().narrow(0, start, len),
        }
    }
}

/// Two linear layers mapping features to a [`Gaussian`] (mean and log-variance).
#[derive(Module, Debug)]
pub struct GaussianHead {
    pub(crate) mean: Linear,
    pub(crate) log_var: Linear,
}

impl GaussianHead {
    /// A head from `inputs` features to a `dim`-dimensional belief.
    pub fn new(inputs: usize, dim: usize, device: &Device) -> Self {
        Self {
            mean: LinearConfig::new(inputs, dim).init(device),
            log_var: LinearConfig::new(inputs, dim).init(device),
        }
    }

    /// The belief for `features` `[N, inputs]`.
    pub fn forward(&self, features: Tensor<2>) -> Gaussian {
        let (lo, hi) = LOG_VAR_RANGE;
        Gaussian {
            mean: self.mean.forward(features.clone()),
            log_var: self.log_var.forward(features).clamp(lo, hi),
        }
    }
}

/// The encoder trunk: six stride-2 3×3 convolutions with LeakyReLU, flattened (`[N, 512]` for the
/// paper's channels).
#[derive(Module, Debug)]
pub struct ConvEncoder {
    convs: Vec<Conv2d>,
    activation: LeakyRelu,
}

impl ConvEncoder {
    /// An encoder of RGB images with the given output channels per layer.
    pub fn new(channels: &[usize], leaky_slope: f64, device: &Device) -> Self {
        let mut inputs = 3;
        let convs = channels
            .iter()
            .map(|&outputs| {
                let conv = Conv2dConfig::new([inputs, outputs], [3, 3])
                    .with_stride([2, 2])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                    .init(device);
                inputs = outputs;
                conv
            })
            .collect();
        Self {
            convs,
            activation: LeakyReluConfig::new()
                .with_negative_slope(leaky_slope)
                .init(),
        }
    }

    /// The encoder a model configuration describes, with the length of its features.
    pub fn from_config(config: &crate::config::ModelConfig, device: &Device) -> (Self, usize) {
        let channels = &config.encoder_channels;
        (
            Self::new(channels, config.leaky_slope, device),
            Self::feature_len(channels),
        )
    }

    /// Number of features of the flattened output.
    pub fn feature_len(channels: &[usize]) -> usize {
        let side = *encoder_sizes(IMAGE_SIZE as usize, channels.len())
            .last()
            .expect("at least one layer");
        channels.last().expect("at least one layer") * side * side
    }

    /// Features `[N, feature_len]` of images `[N, 3, 120, 120]`.
    pub fn forward(&self, images: Tensor<4>) -> Tensor<2> {
        let mut x = images;
        for conv in &self.convs {
            x = kernels::conv3x3_leaky_relu(conv, x, &self.activation);
        }
        x.flatten(1, 3)
    }
}

/// The decoder, a mirror of [`ConvEncoder`]: a linear layer to the encoder's last feature map,
/// then six blocks of bilinear upsampling (to the encoder's sizes in reverse: 4, 8, 15, 30, 60,
/// 120) and a stride-1 3×3 convolution, LeakyReLU between. The output is the mean of the Gaussian
/// image likelihood, unbounded: a sigmoid there saturates on the black background within the first
/// hundred steps and the decoder never recovers (measured: the pixel MSE stalls at the all-black
/// image's 0.07), so images for people are clamped with [`to_image`] instead.
#[derive(Module, Debug)]
pub struct ConvDecoder {
    input: Linear,
    convs: Vec<Conv2d>,
    activation: LeakyRelu,
    sizes: Vec<usize>,
    channels: usize,
    side: usize,
}

impl ConvDecoder {
    /// A decoder of `inputs`-dimensional codes, mirroring an encoder with `channels`.
    pub fn new(inputs: usize, channels: &[usize], leaky_slope: f64, device: &Device) -> Self {
        let mut sizes = encoder_sizes(IMAGE_SIZE as usize, channels.len());
        let side = sizes.pop().expect("at least one layer");
        sizes.reverse();
        sizes.push(IMAGE_SIZE as usize);
        let mut mirrored: Vec<usize> = channels.iter().rev().copied().collect();
        mirrored.push(3);
        let convs = mirrored
            .windows(2)
            .map(|pair| {
                Conv2dConfig::new([pair[0], pair[1]], [3, 3])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                    .init(device)
            })
            .collect();
        let top = mirrored[0];
        Self {
            input: LinearConfig::new(inputs, top * side * side).init(device),
            convs,
            activation: LeakyReluConfig::new()
                .with_negative_slope(leaky_slope)
                .init(),
            sizes,
            channels: top,
            side,
        }
    }

    /// Image means `[N, 3, 120, 120]` from codes `[N, inputs]` (not clamped; see [`to_image`]).
    pub fn forward(&self, codes: Tensor<2>) -> Tensor<4> {
        let [n, _] = codes.dims();
        let mut x = self.activation.forward(self.input.forward(codes)).reshape([
            n,
            self.channels,
            self.side,
            self.side,
        ]);
        let last = self.convs.len() - 1;
        for (i, (conv, &size)) in self.convs.iter().zip(&self.sizes).enumerate() {
            let activation = (i < last).then_some(&self.activation);
            x = kernels::resize_conv3x3(conv, x, [size, size], activation);
        }
        x
    }
}

/// Decoder output as an image: clamped to `[0, 1]`.
pub fn to_image(decoded: Tensor<4>) -> Tensor<4> {
    decoded.clamp(0.0, 1.0)
}

/// The transition model: an MLP from a latent sample and a 7-D action to the belief over the next
/// latent.
#[derive(Module, Debug)]
pub struct Transition {
    layers: Vec<Linear>,
    head: GaussianHead,
    activation: LeakyRelu,
}

/// Maps every float parameter to a new one of the same value with a fresh id (trainable), so
/// that a copy of a module trains apart from the original: burn's gradients and optimiser state
/// are keyed by parameter id, which a clone shares.
struct FreshParams;

impl burn::module::ModuleMapper for FreshParams {
    fn map_float<const D: usize>(
        &mut self,
        param: burn::module::Param<Tensor<D>>,
    ) -> burn::module::Param<Tensor<D>> {
        burn::module::Param::from_tensor(param.val())
    }
}

impl Transition {
    /// A copy of this transition with parameters of its own (same values, new ids): the refit's
    /// starting point for the belief transition.
    pub fn fresh_copy(&self) -> Self {
        self.clone().map(&mut FreshParams)
    }

    /// A transition of `latent`-dimensional states under 7-D actions, with `hidden` widths.
    pub fn new(latent: usize, hidden: &[usize], leaky_slope: f64, device: &Device) -> Self {
        let mut inputs = latent + crate::camera::POSE_LEN;
        let layers = hidden
            .iter()
            .map(|&width| {
                let layer = LinearConfig::new(inputs, width).init(device);
                inputs = width;
                layer
            })
            .collect();
        Self {
            layers,
            head: GaussianHead::new(inputs, latent, device),
            activation: LeakyReluConfig::new()
                .with_negative_slope(leaky_slope)
                .init(),
        }
    }

    /// The belief over the next latent given `state` `[N, latent]` and `action` `[N, 7]`.
    ///
    /// Untracked on the CPU (planning: thousands of candidate actions at once) the whole MLP runs
    /// as one [`kernels::dense_stack`], block by block in cache; in training, and on other
    /// devices, as burn's layers ([`forward_by_layers`](Self::forward_by_layers)).
    pub fn forward(&self, state: Tensor<2>, action: Tensor<2>) -> Gaussian {
        let slope = Some(self.activation.negative_slope as f32);
        let mut stack: Vec<_> = self
            .layers
            .iter()
            .map(|layer| kernels::DenseLayer {
                parts: vec![layer],
                slope,
            })
            .collect();
        stack.push(kernels::DenseLayer {
            parts: vec![&self.head.mean, &self.head.log_var],
            slope: None,
        });
        match kernels::dense_stack(&[&state, &action], &stack) {
            Some(both) => {
                let latent = both.dims()[1] / 2;
                let (lo, hi) = LOG_VAR_RANGE;
                Gaussian {
                    mean: both.clone().narrow(1, 0, latent),
                    log_var: both.narrow(1, latent, latent).clamp(lo, hi),
                }
            }
            None => self.forward_by_layers(Tensor::cat(vec![state, action], 1)),
        }
    }

    /// [`forward`](Self::forward) on `[state, action]` side by side, as burn's layers.
    fn forward_by_layers(&self, mut x: Tensor<2>) -> Gaussian {
        for layer in &self.layers {
            x = self.activation.forward(layer.forward(x));
        }
        self.head.forward(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn device() -> Device {
        Device::flex()
    }

    #[test]
    fn encoder_sizes_match_the_paper() {
        assert_eq!(encoder_sizes(120, 6), vec![60, 30, 15, 8, 4, 2]);
    }

    #[test]
    fn encoder_and_decoder_shapes() {
        let device = device();
        let channels = [4, 8, 16, 32, 64, 128];
        let encoder = ConvEncoder::new(&channels, 0.01, &device);
        let features = encoder.forward(Tensor::zeros([2, 3, 120, 120], &device));
        assert_eq!(features.dims(), [2, 512]);
        assert_eq!(ConvEncoder::feature_len(&channels), 512);
        let decoder = ConvDecoder::new(24, &channels, 0.01, &device);
        let images = to_image(decoder.forward(Tensor::zeros([2, 24], &device)));
        assert_eq!(images.dims(), [2, 3, 120, 120]);
    }

    #[test]
    fn images_for_people_clamp_only_what_lies_outside_the_unit_range() {
        let device = device();
        let decoded =
            Tensor::<1>::from_floats([-0.5, 0.0, 0.3, 1.0, 1.7], &device).reshape([1, 5, 1, 1]);
        let values: Vec<f32> = to_image(decoded).into_data().try_into_vec().unwrap();
        assert_eq!(values, [0.0, 0.0, 0.3, 1.0, 1.0]);
    }

    #[test]
    fn transition_shapes() {
        let device = device();
        let transition = Transition::new(8, &[64, 128, 128], 0.01, &device);
        let belief = transition.forward(
            Tensor::zeros([3, 8], &device),
            Tensor::zeros([3, 7], &device),
        );
        assert_eq!(belief.mean.dims(), [3, 8]);
        assert_eq!(belief.log_var.dims(), [3, 8]);
    }

    /// The planner's path (the MLP as one fused stack on untracked CPU tensors) gives burn's
    /// layers' values, across several blocks of rows and a partial one.
    #[test]
    fn the_fused_transition_gives_the_values_of_burn_s_layers() {
        let device = device();
        device.seed(5);
        let transition = Transition::new(8, &[64, 128, 128], 0.01, &device);
        let normal = burn::tensor::Distribution::Normal(0.0, 1.0);
        let state = Tensor::<2>::random([250, 8], normal, &device);
        let action = Tensor::<2>::random([250, 7], normal, &device);
        let x = Tensor::cat(vec![state.clone(), action.clone()], 1);
        let fused_runs = kernels::dense_stack(
            &[&x],
            &[kernels::DenseLayer {
                parts: vec![&transition.layers[0]],
                slope: None,
            }],
        )
        .is_some();
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
            && !kernels::host::portable_products()
            && !kernels::host::burn_layers()
        {
            assert!(fused_runs, "the fused stack did not run on this CPU");
        }
        let fused = transition.forward(state, action);
        let layers = transition.forward_by_layers(x);
        let values = |t: Tensor<2>| -> Vec<f32> { t.into_data().try_into_vec().unwrap() };
        for (ours, theirs, what) in [
            (fused.mean, layers.mean, "mean"),
            (fused.log_var, layers.log_var, "log-variance"),
        ] {
            let (ours, theirs) = (values(ours), values(theirs));
            let scale = theirs.iter().fold(1.0f32, |m, v| m.max(v.abs()));
            let worst = ours
                .iter()
                .zip(&theirs)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(
                worst <= 1e-5 * scale,
                "{what}: off by {worst} (fused {fused_runs})"
            );
        }
    }

    fn belief(mean: &[f32], log_var: &[f32]) -> Gaussian {
        let device = device();
        let n = mean.len();
        Gaussian {
            mean: Tensor::from_data(TensorData::new(mean.to_vec(), [1, n]), &device),
            log_var: Tensor::from_data(TensorData::new(log_var.to_vec(), [1, n]), &device),
        }
    }

    fn scalar(t: Tensor<1>) -> f32 {
        t.into_data().try_into_vec::<f32>().unwrap()[0]
    }

    #[test]
    fn negative_log_density_matches_closed_form_and_broadcasts() {
        // −ln N(x; μ, σ²) = ½ (ln 2π + ln σ² + (x − μ)²/σ²), summed over dimensions.
        let q = belief(&[1.0, -2.0], &[0.0, 2.0f32.ln()]);
        let points = Tensor::from_data(
            TensorData::new(vec![1.0, -2.0, 3.0, 0.0], [2, 2]),
            &device(),
        );
        let values: Vec<f32> = q
            .neg_log_density(points)
            .into_data()
            .try_into_vec()
            .unwrap();
        let ln_2pi = (2.0 * std::f32::consts::PI).ln();
        let at_mean = 0.5 * (2.0 * ln_2pi + 2.0f32.ln());
        let away = at_mean + 0.5 * (4.0 + 4.0 / 2.0);
        assert!((values[0] - at_mean).abs() < 1e-5, "{values:?}");
        assert!((values[1] - away).abs() < 1e-5, "{values:?}");
    }

    #[test]
    fn expected_negative_log_density_adds_the_predicted_variance() {
        // Under N(μ = 1, σ² = 2) a prediction N(μ̂ = 3, σ̂² = e) costs
        // ½ (ln 2π + ln 2 + (4 + e) / 2); a certain prediction (σ̂² → 0) only the density at 3.
        let goal = belief(&[1.0], &[2.0f32.ln()]);
        let predicted = Gaussian {
            mean: Tensor::from_data(TensorData::new(vec![3.0, 3.0], [2, 1]), &device()),
            log_var: Tensor::from_data(TensorData::new(vec![1.0, -30.0], [2, 1]), &device()),
        };
        let values: Vec<f32> = goal
            .expected_neg_log_density(&predicted)
            .into_data()
            .try_into_vec()
            .unwrap();
        let ln_2pi = (2.0 * std::f32::consts::PI).ln();
        let at_three = 0.5 * (ln_2pi + 2.0f32.ln() + 4.0 / 2.0);
        let expected = at_three + 0.5 * std::f32::consts::E / 2.0;
        assert!(
            (values[0] - expected).abs() < 1e-5,
            "{values:?} vs {expected}"
        );
        assert!(
            (values[1] - at_three).abs() < 1e-5,
            "{values:?} vs {at_three}"
        );
    }

    #[test]
    fn kl_matches_closed_form() {
        // KL(N(1, e^0.5) ‖ N(0, 1)) = 0.5 (e^0.5 + 1 − 1 − 0.5) per dimension.
        let q = belief(&[1.0, 1.0], &[0.5, 0.5]);
        let expected = 2.0 * 0.5 * (0.5f32.exp() + 1.0 - 1.0 - 0.5);
        assert!((scalar(q.kl_to_standard_normal()) - expected).abs() < 1e-5);
        // KL to itself is zero; to a standard normal it equals the prior form.
        assert!(scalar(q.kl_to(&q)).abs() < 1e-6);
        let prior = belief(&[0.0, 0.0], &[0.0, 0.0]);
        assert!((scalar(q.kl_to(&prior)) - expected).abs() < 1e-5);
        // KL(N(0,1) ‖ N(2, e^1)) = 0.5 (1 − 0 + (1 + 4)/e − 1).
        let p = belief(&[0.0], &[0.0]);
        let r = belief(&[2.0], &[1.0]);
        let expected = 0.5 * (1.0 + 5.0 / std::f32::consts::E - 1.0);
        assert!((scalar(p.kl_to(&r)) - expected).abs() < 1e-5);
    }
}
