//! Fast CPU paths for the operations that dominate a training step: the 3×3 convolutions of the
//! encoder and decoder, the LeakyReLU after them, and the decoder's bilinear upsampling.
//!
//! burn 0.22's Flex backend runs a convolution's weight gradient as a convolution whose kernel is
//! the whole image (a single-threaded im2col tile) and its input gradient through the generic
//! transposed convolution, and this crate upsampled by matrix products (see
//! [`resize_bilinear`]); together they made up most of a VAEsp step (`shapepose bench train
//! --profile`). The functions below look at where their tensors live: on the Flex CPU device, with
//! or without autodiff, they run the kernels of [`host`] on the tensors' memory and record their
//! own backward step in burn's autograph; anywhere else (the wgpu device) they run burn's own
//! operations, so model code calls them unconditionally and the same model runs on every device.

#[cfg(target_arch = "x86_64")]
pub mod avx2;
#[cfg(target_arch = "x86_64")]
pub mod avx512;
#[cfg(target_arch = "x86_64")]
mod dense;
pub mod geometry;
pub mod host;
#[cfg(target_arch = "x86_64")]
mod implicit;
#[cfg(target_arch = "x86_64")]
mod resized;
#[cfg(target_arch = "x86_64")]
mod tiling;

use burn::nn::conv::Conv2d;
use burn::nn::{LeakyRelu, Linear, PaddingConfig2d};
use burn::prelude::*;
use burn_autodiff::Autodiff;
use burn_autodiff::NodeId;
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::{
    BalancedCheckpointing, CheckpointStrategy, NoCheckpointing,
};
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_backend::tensor::FloatTensor;
use burn_backend::{DType, TensorMetadata};
use burn_dispatch::{DispatchKindConversion, DispatchTensor};
use burn_flex::{Flex, FlexTensor};
use std::borrow::Cow;

use geometry::{ConvGeometry, ConvGradients};

/// `conv.forward(x)` for a 3×3, padding-1, bias-carrying, ungrouped convolution (every layer of
/// the three models), through the fast kernels on the CPU; any other convolution, or another
/// device, goes through burn's `Conv2d::forward`.
pub fn conv3x3(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    fused_conv3x3(conv, &x, None).unwrap_or_else(|| conv.forward(x))
}

/// `activation.forward(conv3x3(conv, x))` in one step: on the CPU the LeakyReLU is applied to
/// the convolution's output as it is written, and its derivative to the incoming gradient
/// inside the convolution's backward step, instead of burn's separate mask-and-select passes
/// over the whole activation.
pub fn conv3x3_leaky_relu(conv: &Conv2d, x: Tensor<4>, activation: &LeakyRelu) -> Tensor<4> {
    let slope = activation.negative_slope as f32;
    fused_conv3x3(conv, &x, Some(slope)).unwrap_or_else(|| activation.forward(conv.forward(x)))
}

/// One block of the decoder: `conv3x3(resize_bilinear(x, size))` through `conv`, followed by
/// `activation` if given.
///
/// On the CPU, where the convolution runs as an implicit GEMM (AVX-512, layers at least
/// [`host::IMPLICIT_MIN_WIDTH`] wide), the two are one step: the resized images are written
/// straight into the convolution's padded planes and kept there for the backward pass, whose input
/// gradient is resized back straight from the padded grid, so neither the resized batch nor its
/// gradient is ever written out. Elsewhere it is the two functions one after the other.
pub fn resize_conv3x3(
    conv: &Conv2d,
    x: Tensor<4>,
    size: [usize; 2],
    activation: Option<&LeakyRelu>,
) -> Tensor<4> {
    #[cfg(target_arch = "x86_64")]
    if let Some(y) = resized::fused(conv, &x, size, activation.map(|a| a.negative_slope as f32)) {
        return y;
    }
    let resized = resize_bilinear(x, size);
    match activation {
        Some(activation) => conv3x3_leaky_relu(conv, resized, activation),
        None => conv3x3(conv, resized),
    }
}

/// One layer of [`dense_stack`]: the linear layers in `parts` applied to the same input, their
/// outputs side by side (a Gaussian head's mean and log-variance as one product), followed by a
/// LeakyReLU of negative slope `slope` if given.
#[derive(Debug, Clone)]
pub struct DenseLayer<'a> {
    /// Linear layers of the same input width; each must carry a bias.
    pub parts: Vec<&'a Linear>,
    /// The LeakyReLU's negative slope after the layer, if it has one.
    pub slope: Option<f32>,
}

/// `x` (`[N, inputs]`, given as parts side by side: the state and the action, say) through
/// `layers` in turn, for inference on the Flex CPU device: blocks of rows are joined and go
/// through every layer while they are in cache, on the hand-written products, with the bias and
/// activation applied as each block is written (see `dense.rs`). `None` where that does not apply
/// — a tensor tracked by autodiff (training), another device, a CPU without the products, a layer
/// without a bias or sizes that do not chain — and the caller runs burn's layers instead.
pub fn dense_stack(x: &[&Tensor<2>], layers: &[DenseLayer]) -> Option<Tensor<2>> {
    #[cfg(target_arch = "x86_64")]
    {
        let products = host::products()?;
        let parts = x
            .iter()
            .map(|part| (part.dtype() == DType::F32).then(|| on::<Flex, 2>(part))?)
            .collect::<Option<Vec<_>>>()?;
        let host_layers = layers.iter().map(host_dense).collect::<Option<Vec<_>>>()?;
        let (first, last) = (host_layers.first()?, host_layers.last()?);
        let rows = x.first()?.dims()[0];
        let inputs: usize = x.iter().map(|part| part.dims()[1]).sum();
        let chained = host_layers.windows(2).all(|w| w[0].outputs == w[1].inputs);
        if inputs != first.inputs || !chained || x.iter().any(|part| part.dims()[0] != rows) {
            return None;
        }
        let outputs = last.outputs;
        let parts: Vec<_> = parts.iter().map(values).collect();
        let parts: Vec<(&[f32], usize)> = parts
            .iter()
            .zip(x)
            .map(|(values, part)| (&values[..], part.dims()[1]))
            .collect();
        let values = dense::stack_forward(products, &parts, &host_layers);
        Some(Tensor::from_primitive::<Flex>(flex_tensor(
            values,
            [rows, outputs],
        )))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (x, layers);
        None
    }
}

/// One [`DenseLayer`]'s weights on the host, its parts' columns side by side; `None` unless every
/// part is an untracked f32 Flex layer with a bias and all share an input width.
#[cfg(target_arch = "x86_64")]
fn host_dense(layer: &DenseLayer) -> Option<dense::HostDense> {
    let mut parts = Vec::with_capacity(layer.parts.len());
    for linear in &layer.parts {
        let weight = on::<Flex, 2>(&linear.weight.val())?;
        let bias = on::<Flex, 1>(&linear.bias.as_ref()?.val())?;
        let [inputs, outputs] = weight.shape().dims::<2>();
        if weight.dtype() != DType::F32 || bias.shape().dims::<1>() != [outputs] {
            return None;
        }
        parts.push((
            values(&weight).into_owned(),
            values(&bias).into_owned(),
            inputs,
            outputs,
        ));
    }
    let inputs = parts.first()?.2;
    if parts.iter().any(|p| p.2 != inputs) {
        return None;
    }
    let outputs: usize = parts.iter().map(|p| p.3).sum();
    let (weight, bias) = if parts.len() == 1 {
        let (weight, bias, _, _) = parts.pop()?;
        (weight, bias)
    } else {
        let mut weight = Vec::with_capacity(inputs * outputs);
        for row in 0..inputs {
            for (w, _, _, width) in &parts {
                weight.extend_from_slice(&w[row * width..][..*width]);
            }
        }
        let bias = parts.iter().flat_map(|p| p.1.iter().copied()).collect();
        (weight, bias)
    };
    Some(dense::HostDense {
        weight,
        bias,
        inputs,
        outputs,
        slope: layer.slope,
    })
}

/// The weight and bias of `conv` when the CPU kernels can run it on `x`: a 3×3, padding-1,
/// bias-carrying, ungrouped convolution with the same stride along both axes, whose input channels
/// match `x`'s f32 values; `None` otherwise.
fn kernel_parameters(conv: &Conv2d, x: &Tensor<4>) -> Option<(Tensor<4>, Tensor<1>)> {
    let fast_shape = conv.kernel_size == [3, 3]
        && conv.dilation == [1, 1]
        && conv.groups == 1
        && conv.stride[0] == conv.stride[1]
        && conv.padding == PaddingConfig2d::Explicit(1, 1, 1, 1)
        && x.dtype() == DType::F32;
    let (Some(bias), true) = (&conv.bias, fast_shape) else {
        return None;
    };
    let (weight, bias) = (conv.weight.val(), bias.val());
    let [_, in_channels, _, _] = x.dims();
    let [out_channels, weight_in, _, _] = weight.dims();
    (weight_in == in_channels && bias.dims() == [out_channels]).then_some((weight, bias))
}

/// Registers a convolution's `gradients` for those of its parents (input, weight, bias) that
/// want them (the nodes given).
fn register_gradients(
    grads: &mut Gradients,
    [input, weight_node, bias]: [Option<NodeId>; 3],
    gradients: ConvGradients,
    (input_shape, weight_shape): (burn_backend::Shape, burn_backend::Shape),
) {
    if let (Some(node), Some(values)) = (input, gradients.input) {
        grads.register::<Flex>(node, flex_tensor(values, input_shape));
    }
    if let Some(node) = weight_node {
        grads.register::<Flex>(node, flex_tensor(gradients.weight, weight_shape));
    }
    if let Some(node) = bias {
        let channels = gradients.bias.len();
        grads.register::<Flex>(node, flex_tensor(gradients.bias, [channels]));
    }
}

/// The convolution of `conv` on `x`, followed by a LeakyReLU of negative slope `slope` if given,
/// on the CPU kernels; `None` when they do not apply (layer shape or device).
fn fused_conv3x3(conv: &Conv2d, x: &Tensor<4>, slope: Option<f32>) -> Option<Tensor<4>> {
    let (weight, bias) = kernel_parameters(conv, x)?;
    let layer = Layer {
        stride: conv.stride[0],
        slope,
    };
    conv_tracked::<NoCheckpointing>(x, &weight, &bias, layer)
        .or_else(|| conv_tracked::<BalancedCheckpointing>(x, &weight, &bias, layer))
        .or_else(|| {
            let (x, weight, bias) = (
                on::<Flex, 4>(x)?,
                on::<Flex, 4>(&weight)?,
                on::<Flex, 1>(&bias)?,
            );
            Some(Tensor::from_primitive::<Flex>(conv_forward(
                &x, &weight, &bias, layer,
            )))
        })
}

/// What a fused convolution step does besides the tensors: its stride and, if it ends in a
/// LeakyReLU, that activation's negative slope.
#[derive(Debug, Clone, Copy)]
struct Layer {
    stride: usize,
    slope: Option<f32>,
}

/// Bilinear resizing of `[N, C, H, W]` to `[N, C, size[0], size[1]]` with half-pixel centres
/// (burn's `interpolate` in bilinear mode without corner alignment, PyTorch's
/// `align_corners = false`).
///
/// On the CPU it blends neighbours directly (forward and backward); elsewhere it is two matrix
/// products with fixed interpolation matrices, because burn 0.22's wgpu backend has no bilinear
/// interpolation backward (it fails at run time) while every backend differentiates a product.
pub fn resize_bilinear(x: Tensor<4>, size: [usize; 2]) -> Tensor<4> {
    if x.dtype() == DType::F32 {
        let fast = resize_tracked::<NoCheckpointing>(&x, size)
            .or_else(|| resize_tracked::<BalancedCheckpointing>(&x, size))
            .or_else(|| {
                let output = resize_forward(&on::<Flex, 4>(&x)?, size);
                Some(Tensor::from_primitive::<Flex>(output))
            });
        if let Some(resized) = fast {
            return resized;
        }
    }
    resize_by_products(x, size)
}

/// Per-image sums of squared errors, `[N]`, between `output` `[N, C, H, W]` and the images of
/// `targets` stacked in order (as many images as `output` has, of its size), so that one call
/// scores a decoder pass whose rows have targets in several batches. The targets are constants,
/// observed images: the gradient flows to `output` only, whatever the targets are tracked for.
///
/// On the Flex CPU device it is one pass over the images forward and one backward
/// (`2 · (output − target) · g`), instead of burn's difference, square and sum and their backward
/// passes, each over the whole batch; elsewhere it is those operations on the concatenated,
/// detached targets.
pub fn image_sse(output: Tensor<4>, targets: &[Tensor<4>]) -> Tensor<1> {
    chroma_weighted_sse(output, targets, 1.0)
}

/// [`image_sse`] with each pixel's chroma error (its deviation from the mean of the channels'
/// errors) counted `chroma_weight` times and its brightness (that mean) once:
/// `Σ_p C·ē_p² + w·Σ_c (e_pc − ē_p)²` per image ([`crate::model::ImageError`]). On the Flex CPU
/// device it is one pass forward and one backward, like the plain error; elsewhere the map
/// `x ↦ √w·x + (1 − √w)·mean_c(x)` of both sides before the plain error's operations, whose
/// squared error is the same.
pub fn chroma_weighted_sse(
    output: Tensor<4>,
    targets: &[Tensor<4>],
    chroma_weight: f32,
) -> Tensor<1> {
    ImageScore::Sse { chroma_weight }.score(output, targets)
}

/// Per-image SSIM, `[N]`, of `output` `[N, C, H, W]` against the images of `targets` stacked in
/// order (as [`image_sse`] takes them), as docs/design.md defines it (`crate::eval::metrics::ssim`,
/// the evaluation's measure): the 11×11 Gaussian window (σ = 1.5) at every position where it fits,
/// averaged over positions and channels. The gradient flows to `output` only. On the Flex CPU
/// device it is one pass over the images forward and one backward; elsewhere the window means are
/// products with fixed banded matrices. Images must be at least 11 pixels each way.
pub fn image_ssim(output: Tensor<4>, targets: &[Tensor<4>]) -> Tensor<1> {
    let [_, _, h, w] = output.dims();
    let window = crate::eval::metrics::WINDOW;
    assert!(
        h >= window && w >= window,
        "SSIM needs images of at least {window}×{window} pixels, not {h}×{w}"
    );
    ImageScore::Ssim.score(output, targets)
}

/// A per-image score of decoded images against observed (constant) target images, computed by
/// the CPU kernels in one pass forward and one backward, or by burn's operations elsewhere.
#[derive(Debug, Clone, Copy)]
enum ImageScore {
    /// [`chroma_weighted_sse`].
    Sse { chroma_weight: f32 },
    /// [`image_ssim`].
    Ssim,
}

impl ImageScore {
    /// The scores `[N]` of `output` against the stacked `targets`.
    fn score(self, output: Tensor<4>, targets: &[Tensor<4>]) -> Tensor<1> {
        let [n, c, h, w] = output.dims();
        if n == 0 || targets.is_empty() {
            return Tensor::zeros([n], &output.device());
        }
        let stacked: usize = targets.iter().map(|t| t.dims()[0]).sum();
        let fast = output.dtype() == DType::F32
            && stacked == n
            && c * h * w > 0
            && targets
                .iter()
                .all(|t| t.dtype() == DType::F32 && t.dims()[1..] == [c, h, w]);
        if fast {
            let scores = self
                .tracked::<NoCheckpointing>(&output, targets)
                .or_else(|| self.tracked::<BalancedCheckpointing>(&output, targets))
                .or_else(|| {
                    let output = on::<Flex, 4>(&output)?;
                    let targets: Option<Vec<_>> = targets.iter().map(on::<Flex, 4>).collect();
                    Some(Tensor::from_primitive::<Flex>(
                        self.forward(&output, &targets?),
                    ))
                });
            if let Some(scores) = scores {
                return scores;
            }
        }
        self.by_operations(output, targets)
    }

    /// The scores as burn's operations, the path for devices without the CPU kernels.
    fn by_operations(self, output: Tensor<4>, targets: &[Tensor<4>]) -> Tensor<1> {
        let targets = Tensor::cat(targets.to_vec(), 0).detach();
        match self {
            ImageScore::Sse { chroma_weight } => {
                chroma_weighted_sse_by_operations(output, targets, chroma_weight)
            }
            ImageScore::Ssim => ssim_by_operations(output, targets),
        }
    }

    /// The scores `[N]` on the CPU kernels.
    fn forward(self, output: &FlexTensor, targets: &[FlexTensor]) -> FlexTensor {
        let [n, channels, _, width] = output.shape().dims::<4>();
        let output = values(output);
        let targets: Vec<_> = targets.iter().map(values).collect();
        let rows = target_rows(&targets, output.len() / n);
        let scores = match self {
            ImageScore::Sse { chroma_weight } => {
                host::sse_forward(&output, &rows, channels, chroma_weight)
            }
            ImageScore::Ssim => host::ssim_forward(&output, &rows, channels, width),
        };
        flex_tensor(scores, [n])
    }

    /// The gradient for `output` on the CPU kernels, given the gradient `grad` `[N]` of the scores.
    fn backward(
        self,
        output: &FlexTensor,
        targets: &[FlexTensor],
        grad: &FlexTensor,
    ) -> FlexTensor {
        let shape = output.shape();
        let [n, channels, _, width] = shape.dims::<4>();
        let output = values(output);
        let targets: Vec<_> = targets.iter().map(values).collect();
        let rows = target_rows(&targets, output.len() / n);
        let grad = values(grad);
        let gradient = match self {
            ImageScore::Sse { chroma_weight } => {
                host::sse_backward(&output, &rows, &grad, channels, chroma_weight)
            }
            ImageScore::Ssim => host::ssim_backward(&output, &rows, &grad, channels, width),
        };
        flex_tensor(gradient, shape)
    }

    /// The scores on the autodiff Flex device with checkpointing strategy `C`, or `None` when the
    /// tensors are not there.
    fn tracked<C: CheckpointStrategy>(
        self,
        output: &Tensor<4>,
        targets: &[Tensor<4>],
    ) -> Option<Tensor<1>>
    where
        DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
    {
        let output = on::<Autodiff<Flex, C>, 4>(output)?;
        let targets: Vec<FlexTensor> = targets
            .iter()
            .map(|t| Some(on::<Autodiff<Flex, C>, 4>(t)?.primitive().clone()))
            .collect::<Option<_>>()?;
        let scores = self.forward(output.primitive(), &targets);
        let scores = match ScoreBackward
            .prepare::<C>([output.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                prep.finish((output.primitive().clone(), targets, self), scores)
            }
            OpsKind::UnTracked(prep) => prep.finish(scores),
        };
        Some(Tensor::from_primitive::<Autodiff<Flex, C>>(scores))
    }
}

/// The backward step of an [`ImageScore`] on the autodiff Flex device: the parent is the output;
/// the state holds the output, the targets and the score.
#[derive(Debug)]
struct ScoreBackward;

impl Backward<Flex, 1> for ScoreBackward {
    type State = (FlexTensor, Vec<FlexTensor>, ImageScore);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [output_node] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        if let Some(node) = output_node {
            let (output, targets, score) = ops.state;
            grads.register::<Flex>(node.id, score.backward(&output, &targets, &grad));
        }
    }
}

/// [`chroma_weighted_sse`] as burn's operations, the path for devices without the CPU kernels;
/// `targets` are the stacked, detached target images.
fn chroma_weighted_sse_by_operations(
    output: Tensor<4>,
    targets: Tensor<4>,
    chroma_weight: f32,
) -> Tensor<1> {
    let n = output.dims()[0];
    let scale = chroma_weight.sqrt();
    let weigh = |x: Tensor<4>| {
        if chroma_weight == 1.0 {
            return x;
        }
        let channels = x.dims()[1];
        let brightness = x.clone().mean_dim(1).repeat_dim(1, channels);
        x.mul_scalar(scale) + brightness.mul_scalar(1.0 - scale)
    };
    (weigh(output) - weigh(targets))
        .square()
        .reshape([n as i32, -1])
        .sum_dim(1)
        .squeeze_dim::<1>(1)
}

/// The `[side − 10, side]` matrix whose rows are the SSIM window's Gaussian taps at each position
/// where the window fits: its product with a column of `side` values is their window means.
fn ssim_window_matrix(side: usize) -> Vec<f32> {
    let taps = crate::eval::metrics::gaussian_taps();
    let inner = side + 1 - taps.len();
    let mut matrix = vec![0.0; inner * side];
    for (position, row) in matrix.chunks_mut(side).enumerate() {
        for (k, t) in taps.iter().enumerate() {
            row[position + k] = *t as f32;
        }
    }
    matrix
}

/// [`image_ssim`] as burn's operations, the path for devices without the CPU kernels; `targets`
/// are the stacked, detached target images.
fn ssim_by_operations(output: Tensor<4>, targets: Tensor<4>) -> Tensor<1> {
    let [n, _, h, w] = output.dims();
    let device = output.device();
    let window = |side: usize| {
        let inner = side + 1 - crate::eval::metrics::WINDOW;
        Tensor::<2>::from_data(
            TensorData::new(ssim_window_matrix(side), [inner, side]),
            &device,
        )
    };
    let (rows, columns) = (
        window(h).unsqueeze::<4>(),
        window(w).transpose().unsqueeze::<4>(),
    );
    let means = |x: Tensor<4>| rows.clone().matmul(x.matmul(columns.clone()));
    let (mean_a, mean_b) = (means(targets.clone()), means(output.clone()));
    let var_a = means(targets.clone().square()) - mean_a.clone().square();
    let var_b = means(output.clone().square()) - mean_b.clone().square();
    let cov = means(targets * output) - mean_a.clone() * mean_b.clone();
    let (c1, c2) = (crate::eval::metrics::C1, crate::eval::metrics::C2);
    let ssim = ((mean_a.clone() * mean_b.clone())
        .mul_scalar(2.0)
        .add_scalar(c1)
        * cov.mul_scalar(2.0).add_scalar(c2))
        / ((mean_a.square() + mean_b.square()).add_scalar(c1) * (var_a + var_b).add_scalar(c2));
    ssim.reshape([n as i32, -1]).mean_dim(1).squeeze_dim::<1>(1)
}

/// The target rows of [`image_sse`], one slice per image, borrowed from `targets`' values.
fn target_rows<'a>(targets: &'a [Cow<'a, [f32]>], len: usize) -> Vec<&'a [f32]> {
    targets.iter().flat_map(|t| t.chunks(len)).collect()
}

/// The `[to, from]` matrix of 1-D linear interpolation from `from` to `to` samples with half-pixel
/// centres (the matrix form of [`host::linear_taps`]).
pub fn interpolation_matrix(from: usize, to: usize) -> Vec<f32> {
    let mut matrix = vec![0.0; to * from];
    for (row, tap) in matrix.chunks_mut(from).zip(host::linear_taps(from, to)) {
        row[tap.lower] += 1.0 - tap.weight;
        row[tap.upper] += tap.weight;
    }
    matrix
}

/// [`resize_bilinear`] as two matrix products, the path for devices without the CPU kernels.
fn resize_by_products(x: Tensor<4>, size: [usize; 2]) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    let device = x.device();
    let rows = Tensor::<2>::from_data(
        TensorData::new(interpolation_matrix(h, size[0]), [size[0], h]),
        &device,
    );
    let columns = Tensor::<2>::from_data(
        TensorData::new(interpolation_matrix(w, size[1]), [size[1], w]),
        &device,
    );
    // [N, C, H, W] · [W, W'] → [N, C, H, W'], then [H', H] · that → [N, C, H', W'].
    let widened = x.matmul(columns.transpose().unsqueeze::<4>());
    rows.unsqueeze::<4>().matmul(widened)
}

/// `t`'s primitive on backend `B`, or `None` when it lives elsewhere (`t` itself is untouched) or
/// when `SHAPEPOSE_BURN_LAYERS` asks for burn's own layers ([`host::burn_layers`]): every kernel
/// takes its tensors through here and falls back to burn's operations on `None`.
fn on<B: burn_backend::Backend, const D: usize>(t: &Tensor<D>) -> Option<FloatTensor<B>>
where
    DispatchTensor: DispatchKindConversion<B>,
{
    if host::burn_layers() {
        return None;
    }
    t.clone().try_into_primitive::<B>().ok()
}

/// A Flex tensor's values as one contiguous slice (borrowed when already laid out so).
fn values(t: &FlexTensor) -> Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(values) => Cow::Borrowed(values),
        None => Cow::Owned(
            t.to_contiguous()
                .as_slice::<f32>()
                .expect("a contiguous f32 tensor")
                .to_vec(),
        ),
    }
}

/// A Flex tensor's values to change in place: its own buffer when it is contiguous, starts at the
/// buffer's start, spans all of it and nothing else holds it; `None` otherwise.
fn unique_values(t: &mut FlexTensor) -> Option<&mut [f32]> {
    let len = t.shape().num_elements();
    if !t.is_contiguous() || t.layout().start_offset() != 0 {
        return None;
    }
    t.try_storage_mut::<f32>()
        .filter(|values| values.len() == len)
}

/// A contiguous Flex tensor of `shape` holding `values`.
fn flex_tensor(values: Vec<f32>, shape: impl Into<burn_backend::Shape>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape.into()))
}

fn geometry(x: &FlexTensor, weight: &FlexTensor, stride: usize) -> ConvGeometry {
    let [batch, in_channels, height, width] = x.shape().dims::<4>();
    ConvGeometry {
        batch,
        in_channels,
        height,
        width,
        out_channels: weight.shape().dims::<4>()[0],
        stride,
    }
}

/// 3×3 convolution with padding 1 on the fastest path for its shape and this CPU: the implicit
/// GEMM ([`implicit`]) where [`host::runs_implicit`], else [`host::conv3x3_forward`].
fn conv3x3_forward(x: &[f32], weight: &[f32], bias: &[f32], geometry: ConvGeometry) -> Vec<f32> {
    #[cfg(target_arch = "x86_64")]
    if host::runs_implicit(&geometry) {
        return implicit::forward(x, weight, bias, geometry);
    }
    host::conv3x3_forward(x, weight, bias, geometry)
}

/// The gradients of [`conv3x3_forward`] on the same path as its forward pass (see
/// [`host::conv3x3_backward`] for the arguments).
fn conv3x3_backward(
    x: &[f32],
    weight: &[f32],
    grad: &[f32],
    geometry: ConvGeometry,
    input_gradient: bool,
) -> ConvGradients {
    #[cfg(target_arch = "x86_64")]
    if host::runs_implicit(&geometry) {
        return implicit::backward(x, weight, grad, geometry, input_gradient);
    }
    host::conv3x3_backward(x, weight, grad, geometry, input_gradient)
}

fn conv_forward(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: &FlexTensor,
    layer: Layer,
) -> FlexTensor {
    let geometry = geometry(x, weight, layer.stride);
    let mut output = conv3x3_forward(&values(x), &values(weight), &values(bias), geometry);
    if let Some(slope) = layer.slope {
        host::leaky_relu(&mut output, slope);
    }
    let shape = [
        geometry.batch,
        geometry.out_channels,
        geometry.out_height(),
        geometry.out_width(),
    ];
    flex_tensor(output, shape)
}

fn resize_forward(x: &FlexTensor, size: [usize; 2]) -> FlexTensor {
    let [n, c, h, w] = x.shape().dims::<4>();
    flex_tensor(
        host::resize_forward(&values(x), [h, w], size),
        [n, c, size[0], size[1]],
    )
}

/// The backward step of [`conv3x3`] and [`conv3x3_leaky_relu`] on the autodiff Flex device:
/// parents are input, weight and bias; the state holds the checkpointed input and weight, the
/// layer and, for a fused activation, the step's output (whose sign gives the activation's
/// derivative).
#[derive(Debug)]
struct Conv3x3Backward;

impl Backward<Flex, 3> for Conv3x3Backward {
    type State = (NodeId, NodeId, Layer, Option<FlexTensor>);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [input_node, weight_node, bias_node] = ops.parents;
        let mut grad = grads.consume::<Flex>(&ops.node);
        let (input_id, weight_id, layer, output) = ops.state;
        let x: FlexTensor = checkpointer.retrieve_node_output(input_id);
        let weight: FlexTensor = checkpointer.retrieve_node_output(weight_id);
        let geometry = geometry(&x, &weight, layer.stride);
        if let (Some(slope), Some(output)) = (layer.slope, &output) {
            // The activation's derivative in place: in the gradient's own buffer when nothing
            // else holds it (as a step's gradients are), else in a copy.
            if unique_values(&mut grad).is_none() {
                grad = flex_tensor(values(&grad).into_owned(), grad.shape());
            }
            let values_in_place = unique_values(&mut grad).expect("a tensor just copied is unique");
            host::leaky_relu_backward(values_in_place, &values(output), slope);
        }
        let grad = values(&grad);
        let gradients = conv3x3_backward(
            &values(&x),
            &values(&weight),
            &grad,
            geometry,
            input_node.is_some(),
        );
        let nodes = [input_node, weight_node, bias_node].map(|node| node.map(|n| n.id));
        register_gradients(grads, nodes, gradients, (x.shape(), weight.shape()));
    }
}

/// The backward step of [`resize_bilinear`] on the autodiff Flex device; the state is the input's
/// spatial size.
#[derive(Debug)]
struct ResizeBackward;

impl Backward<Flex, 1> for ResizeBackward {
    type State = [usize; 2];

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [input_node] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        if let Some(node) = input_node {
            let [n, c, oh, ow] = grad.shape().dims::<4>();
            let from = ops.state;
            let input = host::resize_backward(&values(&grad), from, [oh, ow]);
            grads.register::<Flex>(node.id, flex_tensor(input, [n, c, from[0], from[1]]));
        }
    }
}

/// [`conv3x3`] on the autodiff Flex device with checkpointing strategy `C`, or `None` when the
/// tensors are not there.
fn conv_tracked<C: CheckpointStrategy>(
    x: &Tensor<4>,
    weight: &Tensor<4>,
    bias: &Tensor<1>,
    layer: Layer,
) -> Option<Tensor<4>>
where
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let x = on::<Autodiff<Flex, C>, 4>(x)?;
    let weight = on::<Autodiff<Flex, C>, 4>(weight)?;
    let bias = on::<Autodiff<Flex, C>, 1>(bias)?;
    let forward = || conv_forward(x.primitive(), weight.primitive(), bias.primitive(), layer);
    let output = match Conv3x3Backward
        .prepare::<C>([x.node(), weight.node(), bias.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(mut prep) => {
            let (input_id, weight_id) = (prep.checkpoint(&x), prep.checkpoint(&weight));
            let output = forward();
            let activated = layer.slope.map(|_| output.clone());
            prep.finish((input_id, weight_id, layer, activated), output)
        }
        OpsKind::UnTracked(prep) => prep.finish(forward()),
    };
    Some(Tensor::from_primitive::<Autodiff<Flex, C>>(output))
}

/// [`resize_bilinear`] on the autodiff Flex device with checkpointing strategy `C`, or `None`
/// when the tensor is not there.
fn resize_tracked<C: CheckpointStrategy>(x: &Tensor<4>, size: [usize; 2]) -> Option<Tensor<4>>
where
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let x = on::<Autodiff<Flex, C>, 4>(x)?;
    let [_, _, h, w] = x.primitive().shape().dims::<4>();
    let output = match ResizeBackward
        .prepare::<C>([x.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish([h, w], resize_forward(x.primitive(), size)),
        OpsKind::UnTracked(prep) => prep.finish(resize_forward(x.primitive(), size)),
    };
    Some(Tensor::from_primitive::<Autodiff<Flex, C>>(output))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::LeakyReluConfig;
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::Distribution;
    use burn::tensor::module::interpolate;
    use burn::tensor::ops::{InterpolateMode, InterpolateOptions};

    fn host_values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_into_vec().expect("f32 values")
    }

    fn assert_close(ours: Vec<f32>, expected: Vec<f32>, what: &str) {
        assert_eq!(ours.len(), expected.len(), "{what}: length");
        let scale = expected.iter().fold(1.0f32, |m, v| m.max(v.abs()));
        let worst = ours
            .iter()
            .zip(&expected)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(
            worst <= 2e-5 * scale,
            "{what}: worst difference {worst} (scale {scale})"
        );
    }

    fn conv(channels: [usize; 2], stride: usize, device: &Device) -> Conv2d {
        Conv2dConfig::new(channels, [3, 3])
            .with_stride([stride, stride])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init(device)
    }

    /// The fused step with its activation, or burn's layers, for a comparison.
    fn fused(layer: &Conv2d, x: Tensor<4>, activation: Option<&LeakyRelu>) -> Tensor<4> {
        let slope = activation.map(|a| a.negative_slope as f32);
        fused_conv3x3(layer, &x, slope).expect("the CPU kernels take Flex tensors")
    }

    fn burns(layer: &Conv2d, x: Tensor<4>, activation: Option<&LeakyRelu>) -> Tensor<4> {
        let y = layer.forward(x);
        activation.map_or(y.clone(), |a| a.forward(y))
    }

    #[test]
    fn convolution_matches_burn_on_the_cpu() {
        let device = Device::flex();
        let relu = LeakyReluConfig::new().with_negative_slope(0.1).init();
        for (channels, stride, side) in [([3, 4], 2, 120), ([8, 16], 2, 15), ([4, 3], 1, 30)] {
            let layer = conv(channels, stride, &device);
            let x =
                Tensor::<4>::random([3, channels[0], side, side], Distribution::Default, &device)
                    .sub_scalar(0.5);
            for activation in [None, Some(&relu)] {
                assert_close(
                    host_values(fused(&layer, x.clone(), activation)),
                    host_values(burns(&layer, x.clone(), activation)),
                    &format!("{channels:?} {activation:?}"),
                );
            }
        }
        // The public functions agree with the fused step.
        let layer = conv([4, 3], 1, &device);
        let x = Tensor::<4>::random([2, 4, 9, 9], Distribution::Default, &device);
        assert_close(
            host_values(conv3x3_leaky_relu(&layer, x.clone(), &relu)),
            host_values(burns(&layer, x, Some(&relu))),
            "conv3x3_leaky_relu",
        );
    }

    /// The recorded backward step must give burn's gradients for the input, the weights and the
    /// bias, through a loss that weights every output differently, with and without the fused
    /// activation.
    #[test]
    fn convolution_gradients_match_burn() {
        // Both gradient-checkpointing strategies of the autodiff device take the kernels.
        for device in [
            Device::flex().autodiff(),
            Device::flex().autodiff().gradient_checkpointing(),
        ] {
            convolution_gradients_match_burn_on(&device);
        }
    }

    fn convolution_gradients_match_burn_on(device: &Device) {
        let device = device.clone();
        let relu = LeakyReluConfig::new().with_negative_slope(0.1).init();
        for (channels, stride, side) in [([3, 4], 2, 24), ([16, 8], 1, 8), ([4, 3], 1, 15)] {
            let layer = conv(channels, stride, &device);
            let x =
                Tensor::<4>::random([2, channels[0], side, side], Distribution::Default, &device)
                    .sub_scalar(0.5)
                    .require_grad();
            let out_side = (side - 1) / stride + 1;
            let weights = Tensor::<4>::random(
                [2, channels[1], out_side, out_side],
                Distribution::Default,
                &device,
            );
            let gradients = |output| gradients_of(&layer, &x, &weights, output);
            for activation in [None, Some(&relu)] {
                let ours = gradients(fused(&layer, x.clone(), activation));
                let burns = gradients(burns(&layer, x.clone(), activation));
                assert_gradients_close(ours, burns, &format!("{channels:?} {activation:?}"));
            }
        }
    }

    /// The gradients of `Σ output · weights` for `x`, `layer`'s weight and its bias.
    fn gradients_of(
        layer: &Conv2d,
        x: &Tensor<4>,
        weights: &Tensor<4>,
        output: Tensor<4>,
    ) -> [Vec<f32>; 3] {
        let grads = (output * weights.clone()).sum().backward();
        let bias = layer.bias.as_ref().expect("bias").val();
        [
            host_values(x.grad(&grads).expect("input gradient")),
            host_values(layer.weight.val().grad(&grads).expect("weight gradient")),
            host_values(bias.grad(&grads).expect("bias gradient")),
        ]
    }

    /// [`gradients_of`] two ways agree: input, weight and bias.
    fn assert_gradients_close(ours: [Vec<f32>; 3], burns: [Vec<f32>; 3], case: &str) {
        for ((ours, burns), what) in ours.into_iter().zip(burns).zip(["input", "weight", "bias"]) {
            assert_close(ours, burns, &format!("{what} of {case}"));
        }
    }

    /// burn's bilinear resizing (PyTorch's half-pixel centres) then `layer` and `activation`.
    fn burns_block(
        layer: &Conv2d,
        x: Tensor<4>,
        size: [usize; 2],
        activation: Option<&LeakyRelu>,
    ) -> Tensor<4> {
        let options = InterpolateOptions::new(InterpolateMode::Bilinear)
            .with_align_corners(false)
            .with_output_size(size);
        burns(layer, interpolate(x, options), activation)
    }

    /// A decoder block, fused or not, gives burn's resize, convolution and activation: forward on
    /// the plain device, and the gradients of the input, the weights and the bias on both
    /// autodiff devices (burn has no bilinear backward there, so its resize is the matrix form,
    /// itself checked against `interpolate` above).
    #[test]
    fn a_resized_convolution_matches_burns_layers() {
        let relu = LeakyReluConfig::new().with_negative_slope(0.1).init();
        // 4×4 outputs run on im2col (not fused); the others fuse on AVX-512.
        let cases = [
            ([8, 4], [2, 2], 4),
            ([4, 7], [4, 4], 8),
            ([5, 3], [8, 9], 15),
        ];
        let device = Device::flex();
        for (channels, from, side) in cases {
            let layer = conv(channels, 1, &device);
            let x = Tensor::<4>::random(
                [3, channels[0], from[0], from[1]],
                Distribution::Default,
                &device,
            )
            .sub_scalar(0.5);
            let fused = resized::fused(&layer, &x, [side, side], None);
            assert_eq!(
                fused.is_some(),
                side >= 8 && host::products().is_some(),
                "{channels:?} at {side}"
            );
            for activation in [None, Some(&relu)] {
                assert_close(
                    host_values(resize_conv3x3(&layer, x.clone(), [side, side], activation)),
                    host_values(burns_block(&layer, x.clone(), [side, side], activation)),
                    &format!("{channels:?} {from:?}→{side} {activation:?}"),
                );
            }
        }
        for device in [
            Device::flex().autodiff(),
            Device::flex().autodiff().gradient_checkpointing(),
        ] {
            for (channels, from, side) in cases {
                let layer = conv(channels, 1, &device);
                let x = Tensor::<4>::random(
                    [2, channels[0], from[0], from[1]],
                    Distribution::Default,
                    &device,
                )
                .sub_scalar(0.5)
                .require_grad();
                let weights = Tensor::<4>::random(
                    [2, channels[1], side, side],
                    Distribution::Default,
                    &device,
                );
                let gradients = |output| gradients_of(&layer, &x, &weights, output);
                for activation in [None, Some(&relu)] {
                    let ours =
                        gradients(resize_conv3x3(&layer, x.clone(), [side, side], activation));
                    let resized = resize_by_products(x.clone(), [side, side]);
                    let burns = gradients(burns(&layer, resized, activation));
                    let case = format!("{channels:?} {from:?}→{side} {activation:?}");
                    assert_gradients_close(ours, burns, &case);
                }
            }
        }
    }

    /// The tests above use small images; the models run these kernels on 120×120 views, where
    /// other code paths take over (implicit GEMMs from 8 pixels wide, image groups, the row
    /// doubling). The encoder's first two layers and the decoder's last three blocks, at their own
    /// sizes and channels, must give burn's gradients too: a slip there could drop the colour
    /// channels' share of the signal while the pictures still looked right.
    #[test]
    fn the_model_s_largest_layers_give_burn_s_gradients() {
        let device = Device::flex().autodiff();
        // Seeded: of some 900,000 random pre-activations a few can lie within rounding of the
        // LeakyReLU kink, where the two paths may take different slopes; fixed inputs keep the
        // test deterministic.
        device.seed(7);
        let relu = LeakyReluConfig::new().with_negative_slope(0.01).init();
        let random = |shape: [usize; 4]| {
            Tensor::<4>::random(shape, Distribution::Default, &device).sub_scalar(0.5)
        };
        for (channels, side) in [([3, 4], 120), ([4, 8], 60), ([3, 16], 120)] {
            let layer = conv(channels, 2, &device);
            let x = random([64, channels[0], side, side]).require_grad();
            let weights = random([64, channels[1], side / 2, side / 2]);
            let gradients = |output| gradients_of(&layer, &x, &weights, output);
            assert_gradients_close(
                gradients(fused(&layer, x.clone(), Some(&relu))),
                gradients(burns(&layer, x.clone(), Some(&relu))),
                &format!("encoder {channels:?} at {side}"),
            );
        }
        for (channels, from, side) in [([16, 8], 15, 30), ([8, 4], 30, 60), ([4, 3], 60, 120)] {
            let layer = conv(channels, 1, &device);
            let x = random([64, channels[0], from, from]).require_grad();
            let weights = random([64, channels[1], side, side]);
            let gradients = |output| gradients_of(&layer, &x, &weights, output);
            // The last block has no activation.
            let activation = (channels[1] != 3).then_some(&relu);
            let resized = resize_by_products(x.clone(), [side, side]);
            assert_gradients_close(
                gradients(resize_conv3x3(&layer, x.clone(), [side, side], activation)),
                gradients(burns(&layer, resized, activation)),
                &format!("decoder {channels:?} {from}→{side}"),
            );
        }
    }

    /// burn's squared errors per image, the definition [`image_sse`] must match.
    fn burns_sse(output: Tensor<4>, target: Tensor<4>) -> Tensor<1> {
        let n = output.dims()[0];
        (output - target)
            .square()
            .reshape([n as i32, -1])
            .sum_dim(1)
            .squeeze_dim::<1>(1)
    }

    /// Each fused image score (the chroma-weighted error, the SSIM) gives the operations' (the
    /// path of other devices) per image and for the output's gradient, with targets from two
    /// batches, on both autodiff devices and without autodiff. The SSIM's images are a target
    /// and a noisy, brightened copy of it, so that its windows span the measure's range.
    #[test]
    fn the_fused_image_scores_give_the_operations_values_and_gradients() {
        for (score, size) in [
            (ImageScore::Sse { chroma_weight: 7.0 }, [9, 11]),
            (ImageScore::Ssim, [13, 17]),
        ] {
            let what = |part: &str| format!("{score:?} {part}");
            let images = |device: &Device| {
                let image = |n| {
                    Tensor::<4>::random([n, 3, size[0], size[1]], Distribution::Default, device)
                };
                let (first, second) = (image(2), image(3));
                let truth = Tensor::cat(vec![first.clone(), second.clone()], 0);
                let output = truth.mul_scalar(0.8).add_scalar(0.1) + image(5).mul_scalar(0.3);
                (output, [first, second])
            };
            let (output, targets) = images(&Device::flex());
            assert_close(
                host_values(score.score(output.clone(), &targets)),
                host_values(score.by_operations(output, &targets)),
                &what("forward"),
            );
            for device in [
                Device::flex().autodiff(),
                Device::flex().autodiff().gradient_checkpointing(),
            ] {
                let (output, targets) = images(&device);
                let output = output.detach().require_grad();
                let weights = Tensor::<1>::random([5], Distribution::Default, &device);
                let run = |scores: Tensor<1>| {
                    let values = host_values(scores.clone());
                    let grads = (scores * weights.clone()).sum().backward();
                    (
                        values,
                        host_values(output.grad(&grads).expect("output gradient")),
                    )
                };
                let (ours, our_gradient) = run(score.score(output.clone(), &targets));
                let (theirs, their_gradient) = run(score.by_operations(output.clone(), &targets));
                assert_close(ours, theirs, &what("tracked forward"));
                assert_close(our_gradient, their_gradient, &what("gradient"));
            }
        }
    }

    /// The objective's SSIM is the evaluation's (`eval::metrics::ssim`, checked against
    /// scikit-image): 1 for an image against itself, and the same value for a blurred, shifted
    /// copy of a structured image, per image of a batch.
    #[test]
    fn image_ssim_is_the_evaluations_ssim() {
        let device = Device::flex();
        let side = 24;
        let plane = |phase: f32| -> Vec<f32> {
            (0..3 * side * side)
                .map(|i| {
                    let (c, y, x) = (i / (side * side), (i / side) % side, i % side);
                    let wave =
                        ((x as f32 + phase) * 0.7).sin() * ((y as f32) * 0.4 + c as f32).cos();
                    0.5 + 0.4 * wave
                })
                .collect()
        };
        let (truth, other) = ([plane(0.0), plane(3.0)], [plane(0.5), plane(1.0)]);
        let batch = |images: &[Vec<f32>; 2]| {
            Tensor::<4>::from_data(
                TensorData::new(images.concat(), [2, 3, side, side]),
                &device,
            )
        };
        let ours = host_values(image_ssim(batch(&other), &[batch(&truth)]));
        for i in 0..2 {
            let expected = crate::eval::metrics::ssim(&other[i], &truth[i]) as f32;
            assert!(
                (ours[i] - expected).abs() < 1e-5,
                "{i}: {} against {expected}",
                ours[i]
            );
            assert!(expected < 0.99, "{i}: the pair must differ ({expected})");
        }
        let same = host_values(image_ssim(batch(&truth), &[batch(&truth)]));
        assert!(same.iter().all(|s| (s - 1.0).abs() < 1e-5), "{same:?}");
    }

    /// The fused squared errors give burn's per image, with targets stacked from several batches
    /// in order, and burn's gradient for the output on both autodiff devices; targets are
    /// constants, tracked or not (a leaf that wants a gradient, or one computed from such a leaf,
    /// gets none).
    #[test]
    fn image_sse_matches_burns_difference_square_and_sum() {
        let device = Device::flex();
        let image = |n| Tensor::<4>::random([n, 3, 9, 11], Distribution::Default, &device);
        let (output, first, second) = (image(5), image(2), image(3));
        let stacked = Tensor::cat(vec![first.clone(), second.clone()], 0);
        assert_close(
            host_values(image_sse(output.clone(), &[first.clone(), second.clone()])),
            host_values(burns_sse(output.clone(), stacked.clone())),
            "forward",
        );
        // The order of the targets is the order of the rows they score.
        let swapped = host_values(image_sse(output.clone(), &[second.clone(), first.clone()]));
        assert!(swapped != host_values(burns_sse(output, stacked)));
        for device in [
            Device::flex().autodiff(),
            Device::flex().autodiff().gradient_checkpointing(),
        ] {
            let image = |n| Tensor::<4>::random([n, 3, 9, 11], Distribution::Default, &device);
            let (output, first, second) = (image(5).require_grad(), image(2), image(3));
            let weights = Tensor::<1>::random([5], Distribution::Default, &device);
            let gradient = |sse: Tensor<1>| {
                let grads = (sse * weights.clone()).sum().backward();
                host_values(output.grad(&grads).expect("output gradient"))
            };
            let targets = [first.clone(), second.clone()];
            let ours = gradient(image_sse(output.clone(), &targets));
            let stacked = Tensor::cat(targets.to_vec(), 0);
            assert_close(
                ours,
                gradient(burns_sse(output.clone(), stacked)),
                "gradient",
            );
            let leaf = first.require_grad();
            let computed = leaf.clone() * 2.0;
            let grads = image_sse(output.clone(), &[computed, second.clone()])
                .sum()
                .backward();
            assert!(leaf.grad(&grads).is_none(), "a computed target's leaf");
            let grads = image_sse(output.clone(), &[leaf.clone(), second])
                .sum()
                .backward();
            assert!(leaf.grad(&grads).is_none(), "a tracked target");
            assert!(output.grad(&grads).is_some(), "the output");
        }
    }

    /// Only a tensor whose buffer is its own, whole and in order is changed in place (the
    /// backward step copies any other before applying the activation's derivative).
    #[test]
    fn only_an_unshared_contiguous_tensor_is_changed_in_place() {
        let mut t = flex_tensor(vec![1.0; 6], [2, 3]);
        assert_eq!(unique_values(&mut t).map(|v| v.len()), Some(6));
        let shared = t.clone();
        assert!(unique_values(&mut t).is_none(), "shared");
        drop(shared);
        assert!(unique_values(&mut t).is_some());
        let mut transposed = flex_tensor(vec![1.0; 6], [2, 3]).transpose(0, 1);
        assert!(unique_values(&mut transposed).is_none(), "strided");
        let mut row = flex_tensor(vec![1.0; 6], [2, 3]).narrow(0, 1, 1);
        assert!(
            unique_values(&mut row).is_none(),
            "a view of part of a buffer"
        );
    }

    #[test]
    fn other_layers_and_devices_take_burns_path() {
        let device = Device::flex();
        let x = Tensor::<4>::random([1, 2, 6, 6], Distribution::Default, &device);
        let five = Conv2dConfig::new([2, 3], [5, 5])
            .with_padding(PaddingConfig2d::Explicit(2, 2, 2, 2))
            .init(&device);
        assert!(fused_conv3x3(&five, &x, None).is_none());
        let unbiased = Conv2dConfig::new([2, 3], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .with_bias(false)
            .init(&device);
        assert!(fused_conv3x3(&unbiased, &x, None).is_none());
        // The public entry still computes such a layer (through burn).
        assert_eq!(conv3x3(&five, x).dims(), [1, 3, 6, 6]);
    }

    #[test]
    fn resizing_matches_burns_interpolate_and_the_matrix_form() {
        let device = Device::flex();
        for (from, to) in [(2, 4), (8, 15), (30, 60), (60, 120), (5, 3)] {
            let x = Tensor::<4>::random([2, 3, from, from + 1], Distribution::Default, &device);
            let options = InterpolateOptions::new(InterpolateMode::Bilinear)
                .with_align_corners(false)
                .with_output_size([to, to + 2]);
            let burns = host_values(interpolate(x.clone(), options));
            let ours = resize_bilinear(x.clone(), [to, to + 2]);
            assert_close(host_values(ours), burns.clone(), &format!("{from}→{to}"));
            let products = resize_by_products(x, [to, to + 2]);
            assert_close(
                host_values(products),
                burns,
                &format!("products {from}→{to}"),
            );
        }
        // Rows of the matrix are convex weights.
        let m = interpolation_matrix(15, 30);
        for row in m.chunks(15) {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-6 && row.iter().all(|&v| v >= 0.0));
        }
    }

    #[test]
    fn resizing_gradient_matches_the_matrix_form() {
        let device = Device::flex().autodiff();
        for (from, to) in [(4, 8), (8, 15), (60, 120)] {
            let x = Tensor::<4>::random([2, 3, from, from], Distribution::Default, &device)
                .require_grad();
            let weights = Tensor::<4>::random([2, 3, to, to], Distribution::Default, &device);
            let gradient = |output: Tensor<4>| {
                let grads = (output * weights.clone()).sum().backward();
                host_values(x.grad(&grads).expect("input gradient"))
            };
            let fast = resize_tracked::<NoCheckpointing>(&x, [to, to]).expect("CPU kernel");
            let ours = gradient(fast);
            let products = gradient(resize_by_products(x.clone(), [to, to]));
            assert_close(ours, products, &format!("{from}→{to}"));
        }
    }

    #[test]
    fn a_batch_of_many_groups_gives_the_gradients_of_its_images() {
        use host::tests::{assert_close, values};
        let g = |in_channels, width, out_channels, stride| ConvGeometry {
            batch: 7,
            in_channels,
            height: width,
            width,
            out_channels,
            stride,
        };
        // Stride 2 and stride 1 on im2col (positions ≥ 256: one image per group), the implicit
        // GEMM (with AVX-512) and the direct convolution.
        for g in [
            g(2, 33, 3, 2),
            g(3, 4, 5, 1),
            g(2, 17, 3, 1),
            g(2, 16, 2, 1),
        ] {
            assert!(g.batch > 2 * g.images_per_group() || g.positions() < geometry::TARGET_COLUMNS);
            let x = values(g.batch * g.input_len(), 11);
            let w = values(g.out_channels * g.taps(), 12);
            let r = values(g.batch * g.output_len(), 13);
            let batched = conv3x3_backward(&x, &w, &r, g, true);
            let one = ConvGeometry { batch: 1, ..g };
            let mut weight = vec![0.0; w.len()];
            let mut bias = vec![0.0; g.out_channels];
            let mut input = Vec::new();
            for (x, r) in x.chunks(g.input_len()).zip(r.chunks(g.output_len())) {
                let single = conv3x3_backward(x, &w, r, one, true);
                weight
                    .iter_mut()
                    .zip(&single.weight)
                    .for_each(|(a, v)| *a += v);
                bias.iter_mut().zip(&single.bias).for_each(|(a, v)| *a += v);
                input.extend(single.input.unwrap());
            }
            assert_close(&batched.weight, &weight, &format!("weight {g:?}"));
            assert_close(&batched.bias, &bias, &format!("bias {g:?}"));
            assert_close(
                batched.input.as_deref().unwrap(),
                &input,
                &format!("input {g:?}"),
            );
        }
    }

    /// The fused resize + convolution (+ LeakyReLU) of the decoder's blocks gives its parts one
    /// after the other, forward and backward: non-square sizes, up- and downsampling, channel
    /// counts with tails, several groups of stacked images, with and without the input gradient.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn a_resized_convolution_is_its_resize_then_its_convolution() {
        use host::tests::{assert_close, values};
        use host::{leaky_relu, leaky_relu_backward, resize_backward, resize_forward};
        use implicit::{resized_backward, resized_forward};
        if host::products().is_none() {
            return;
        }
        let g = |batch, in_channels, height, width, out_channels| ConvGeometry {
            batch,
            in_channels,
            height,
            width,
            out_channels,
            stride: 1,
        };
        for (from, g) in [
            ([4, 5], g(3, 5, 8, 9, 7)),
            ([8, 8], g(9, 9, 15, 15, 4)),
            ([30, 30], g(2, 2, 60, 60, 3)),
            ([20, 9], g(4, 3, 12, 14, 2)),
        ] {
            let to = [g.height, g.width];
            let (w, b) = (
                values(g.out_channels * g.taps(), 22),
                values(g.out_channels, 23),
            );
            let grad = values(g.batch * g.output_len(), 24);
            // Other images for the second pass, which reuses the first one's padded planes
            // (spare once dropped): every interior must be rewritten.
            for (seed, slope) in [(21, None), (25, Some(0.1))] {
                let x = values(g.batch * g.in_channels * from[0] * from[1], seed);
                let resized = resize_forward(&x, from, to);
                let what = format!("{from:?} → {g:?}, slope {slope:?}");
                let (ours, inputs) = resized_forward(&x, from, (&w, &b), g, slope);
                let mut expected = conv3x3_forward(&resized, &w, &b, g);
                if let Some(slope) = slope {
                    leaky_relu(&mut expected, slope);
                }
                assert_close(&ours, &expected, &format!("output of {what}"));
                // The activation's derivative from our output's signs on both sides.
                let mut masked = grad.clone();
                if let Some(slope) = slope {
                    leaky_relu_backward(&mut masked, &ours, slope);
                }
                let parts = conv3x3_backward(&resized, &w, &masked, g, true);
                let input = resize_backward(&parts.input.unwrap(), from, to);
                let activation = slope.map(|s| (&ours[..], s));
                for input_gradient in [true, false] {
                    let fused =
                        resized_backward(&inputs, from, &w, (&grad, activation), g, input_gradient);
                    assert_close(&fused.weight, &parts.weight, &format!("weight of {what}"));
                    assert_close(&fused.bias, &parts.bias, &format!("bias of {what}"));
                    assert_eq!(fused.input.is_some(), input_gradient, "{what}");
                    if let Some(ours) = fused.input {
                        assert_close(&ours, &input, &format!("input of {what}"));
                    }
                }
            }
        }
    }
}
