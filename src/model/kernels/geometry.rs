//! The shape of a 3×3, padding-1 convolution and its gradients: what the portable kernels
//! ([`super::host`]) and the implicit GEMM ([`super::implicit`]) share, in a file of its own so
//! that neither imports the other for it.

/// Below this many output positions per matrix product, images are grouped so that one product
/// covers several of them (deep layers have 2×2 or 4×4 outputs; a product per image would spend
/// its time packing the weight matrix).
pub(super) const TARGET_COLUMNS: usize = 256;

/// The shape of one 3×3, padding-1 convolution of a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvGeometry {
    /// Images in the batch.
    pub batch: usize,
    /// Input channels.
    pub in_channels: usize,
    /// Input height.
    pub height: usize,
    /// Input width.
    pub width: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Stride, the same along both axes (1 or 2 in the models).
    pub stride: usize,
}

impl ConvGeometry {
    /// Output height: `(height + 2·1 − 3) / stride + 1`.
    pub fn out_height(&self) -> usize {
        (self.height - 1) / self.stride + 1
    }

    /// Output width.
    pub fn out_width(&self) -> usize {
        (self.width - 1) / self.stride + 1
    }

    /// Rows of the im2col matrix: one per input channel and kernel tap.
    pub(super) fn taps(&self) -> usize {
        self.in_channels * 9
    }

    /// Output positions per image.
    pub(super) fn positions(&self) -> usize {
        self.out_height() * self.out_width()
    }

    /// Values of one input image.
    pub(super) fn input_len(&self) -> usize {
        self.in_channels * self.height * self.width
    }

    /// Values of one output image.
    pub(super) fn output_len(&self) -> usize {
        self.out_channels * self.positions()
    }

    /// The geometry of this layer's input gradient as a convolution: for stride 1 it is the
    /// convolution of the output gradient with the flipped, transposed kernel.
    pub(super) fn transposed(&self) -> ConvGeometry {
        ConvGeometry {
            in_channels: self.out_channels,
            out_channels: self.in_channels,
            ..*self
        }
    }

    /// Images per unit of work: enough that a product has about [`TARGET_COLUMNS`] columns, few
    /// enough that every thread of the pool gets a group.
    pub(super) fn images_per_group(&self) -> usize {
        let wanted = TARGET_COLUMNS.div_ceil(self.positions());
        let fair_share = self.batch.div_ceil(rayon::current_num_threads().max(1));
        wanted.clamp(1, fair_share.max(1))
    }
}

/// Gradients of a convolution's loss with respect to its three inputs.
#[derive(Debug, Clone)]
pub struct ConvGradients {
    /// Of the input images, `[batch, in, H, W]`, when asked for.
    pub input: Option<Vec<f32>>,
    /// Of the weights, `[out, in, 3, 3]`.
    pub weight: Vec<f32>,
    /// Of the bias, `[out]`.
    pub bias: Vec<f32>,
}
