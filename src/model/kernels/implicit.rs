//! Stride-1 3×3 convolutions as implicit GEMMs on the hand-written products of AVX-512 or AVX2
//! (see [`super::avx512`], [`super::avx2`]): no im2col matrix is written.
//!
//! A group of images is copied once into zero-bordered planes, one per channel, the images stacked
//! one above the other with one zero row between them (see [`Padded`]). The outputs are computed
//! on that padded grid: output `(y, x)` of the first image becomes column `q = y·(W + 2) + x`, and
//! the columns that fall on the border are discarded. Kernel tap `(c, ky, kx)` then reads, for
//! every column `q`, padded value `q + ky·(W + 2) + kx` of plane `c`: row `(c, ky, kx)` of the
//! im2col matrix is a contiguous run of the padded planes, which the products read in place. The
//! price is computing about `(H + 1)(W + 2) / HW` as many outputs, so it is used for layers at
//! least [`super::host::IMPLICIT_MIN_WIDTH`] wide (in the models: 8 to 120).
//!
//! The backward pass reuses the layout: the input gradient is the forward pass of the transposed
//! layer (flipped kernel) on the padded output gradient, and the weight gradient the dot products
//! of the padded output gradient's rows with the same implicit rows, the discarded columns
//! reading zeros from the border.

use rayon::prelude::*;

use super::geometry::{ConvGeometry, ConvGradients};
use super::host::{
    flipped_transpose, grouped_gradients, hand_product, hand_product_transposed,
    image_group_gradients, leaky_relu, leaky_relu_backward_into, linear_taps, products,
    resize_plane, resize_plane_adjoint, sum,
};

/// The padded layout of a group of images: per channel, the images' planes stacked one above the
/// other, one zero row between neighbours (the bottom border of one is the top border of the
/// next), a zero column on either side, and two values of slack.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Padded {
    /// Values per padded row, `W + 2`.
    width: usize,
    /// Rows per image in the stack, `H + 1` (its rows and the zero row below them).
    pitch: usize,
    /// Values per padded channel, `(G·(H + 1) + 1)·(W + 2) + 2` (the slack is read by the last
    /// tap of the last discarded column).
    plane: usize,
    /// Columns of the padded-width outputs, `(G·(H + 1) − 1)·(W + 2)`: output `(g, y, x)` is
    /// column `(g·(H + 1) + y)·(W + 2) + x`, the rest discarded (no row after the last image).
    grid: usize,
    /// Images in the group.
    images: usize,
}

impl Padded {
    fn of(g: &ConvGeometry, images: usize) -> Self {
        let (width, pitch) = (g.width + 2, g.height + 1);
        Self {
            width,
            pitch,
            plane: (images * pitch + 1) * width + 2,
            grid: (images * pitch - 1) * width,
            images,
        }
    }

    /// Has `write(i, interior)` fill in image `i / channels`, channel `i % channels` (`i` in
    /// `[G, channels]` order) of the planes `padded`, whose borders are zero: `interior` starts at
    /// the image's first value, its rows `W + 2` apart. Every interior value must be written.
    fn write_interiors(
        &self,
        channels: usize,
        padded: &mut [f32],
        mut write: impl FnMut(usize, &mut [f32]),
    ) {
        for i in 0..self.images * channels {
            let (image, c) = (i / channels, i % channels);
            let plane = &mut padded[c * self.plane..][..self.plane];
            write(i, &mut plane[(image * self.pitch + 1) * self.width + 1..]);
        }
    }

    /// Copies the group's `images` `[G, channels, H, W]` into `scratch`, zero around them.
    fn fill<'a>(
        &self,
        images: &[f32],
        (h, w): (usize, usize),
        scratch: &'a mut PlaneScratch,
    ) -> &'a [f32] {
        let channels = images.len() / (self.images * h * w);
        scratch.fill_with(self, channels, |i, interior| {
            let source = &images[i * h * w..][..h * w];
            for (row, target) in source.chunks(w).zip(interior.chunks_mut(self.width)) {
                target[..w].copy_from_slice(row);
            }
        })
    }

    /// Where the kept columns of row `r` of a padded-width grid of `rows` rows start for image
    /// `i` of `[G, rows]`: output row `y` of that plane is `W` values at `start + y·(W + 2)`.
    fn kept(&self, i: usize, rows: usize) -> usize {
        let (image, r) = (i / rows, i % rows);
        r * self.grid + image * self.pitch * self.width
    }

    /// Where row `(c, ky, kx)` of the implicit im2col matrix of `channels` padded planes starts.
    fn tap_rows(&self, channels: usize) -> Vec<usize> {
        (0..channels * 9)
            .map(|t| (t / 9) * self.plane + (t % 9 / 3) * self.width + t % 3)
            .collect()
    }

    /// `out[g][r][y][x] = grid[r][(g·(H + 1) + y)·(W + 2) + x] + offset(r)`: the kept columns of
    /// padded-width outputs of `rows` channels, back in image order.
    fn crop(
        &self,
        grid: &[f32],
        (h, w): (usize, usize),
        out: &mut [f32],
        offset: impl Fn(usize) -> f32,
    ) {
        let rows = grid.len() / self.grid;
        for (i, plane) in out.chunks_mut(h * w).enumerate() {
            let b = offset(i % rows);
            let source = &grid[self.kept(i, rows)..];
            for (row, source) in plane.chunks_mut(w).zip(source.chunks(self.width)) {
                for (t, v) in row.iter_mut().zip(source) {
                    *t = v + b;
                }
            }
        }
    }
}

/// Scratch space for a group's padded planes that remembers the layout it last held: only
/// interiors are ever written, so its borders are then still zero, and refilling it in the same
/// layout (the next group of a layer, nearly always) writes the interiors alone instead of
/// zeroing the whole buffer first.
#[derive(Default)]
struct PlaneScratch {
    layout: Option<(Padded, usize)>,
    values: Vec<f32>,
}

impl PlaneScratch {
    /// The planes of `channels` channels in `padded`'s layout, zero but for the interiors that
    /// `write` fills in (see [`Padded::write_interiors`]).
    fn fill_with(
        &mut self,
        padded: &Padded,
        channels: usize,
        write: impl FnMut(usize, &mut [f32]),
    ) -> &[f32] {
        if self.layout != Some((*padded, channels)) {
            self.values.clear();
            self.values.resize(channels * padded.plane, 0.0);
            self.layout = Some((*padded, channels));
        }
        padded.write_interiors(channels, &mut self.values, write);
        &self.values
    }
}

/// `dst[m × grid] = a[m × rows] · B` where row `i` of `B` is the `grid` values of `b` from
/// `rows[i]`.
fn product(dst: &mut [f32], a: &[f32], (b, rows): (&[f32], &[usize]), grid: usize) {
    let (m, k) = (a.len() / rows.len(), rows.len());
    assert!(
        a.len() == m * k && dst.len() >= m * grid && rows.iter().all(|&r| r + grid <= b.len()),
        "implicit product: operands out of bounds"
    );
    let products = products().expect("an implicit product needs the hand-written products");
    // SAFETY: `products` was detected on this CPU, and the first assert keeps every addressed
    // element inside the slices.
    unsafe { hand_product(products, (m, grid, k), a, (k, 1), b, rows, dst, grid) };
}

/// `dst[i][j] = ⟨a from a_rows[i], b from b_rows[j]⟩` over `len` values.
fn dots(
    dst: &mut [f32],
    len: usize,
    (a, a_rows): (&[f32], &[usize]),
    (b, b_rows): (&[f32], &[usize]),
) {
    assert!(
        dst.len() >= a_rows.len() * b_rows.len()
            && a_rows.iter().all(|&r| r + len <= a.len())
            && b_rows.iter().all(|&r| r + len <= b.len()),
        "implicit dot products: operands out of bounds"
    );
    let products = products().expect("implicit dot products need the hand-written products");
    // SAFETY: as in `product`.
    unsafe { hand_product_transposed(products, len, (a, a_rows), (b, b_rows), dst, b_rows.len()) };
}

/// The forward pass: `x` `[batch, in, H, W]` → `[batch, out, H, W]`.
pub fn forward(x: &[f32], weight: &[f32], bias: &[f32], g: ConvGeometry) -> Vec<f32> {
    let group = g.images_per_group();
    let mut out = vec![0.0; g.batch * g.output_len()];
    out.par_chunks_mut(group * g.output_len())
        .zip(x.par_chunks(group * g.input_len()))
        .for_each_init(
            || (PlaneScratch::default(), Vec::new()),
            |(scratch, grid), (out, x)| {
                let padded = Padded::of(&g, x.len() / g.input_len());
                let planes = padded.fill(x, (g.height, g.width), scratch);
                convolve(&padded, &g, weight, bias, planes, grid, out);
            },
        );
    out
}

/// One group's outputs `out` `[G, out, H, W]` from its padded input `planes` (`grid` is scratch).
fn convolve(
    padded: &Padded,
    g: &ConvGeometry,
    weight: &[f32],
    bias: &[f32],
    planes: &[f32],
    grid: &mut Vec<f32>,
    out: &mut [f32],
) {
    grid.resize(g.out_channels * padded.grid, 0.0);
    let rows = padded.tap_rows(g.in_channels);
    product(grid, weight, (planes, &rows), padded.grid);
    padded.crop(grid, (g.height, g.width), out, |o| bias[o]);
}

/// The backward pass: gradients of the input (when asked for), the weights and the bias given the
/// output gradient `grad`.
pub fn backward(
    x: &[f32],
    weight: &[f32],
    grad: &[f32],
    g: ConvGeometry,
    input_gradient: bool,
) -> ConvGradients {
    let group = g.images_per_group();
    let flipped = flipped_transpose(weight, &g);
    let per_group = |(planes, grad_planes, grid): &mut (PlaneScratch, PlaneScratch, Vec<f32>),
                     (x, grad): (&[f32], &[f32]),
                     dx: Option<&mut [f32]>| {
        let padded = Padded::of(&g, x.len() / g.input_len());
        let planes = padded.fill(x, (g.height, g.width), planes);
        let grad_planes = padded.fill(grad, (g.height, g.width), grad_planes);
        let gradients = parameter_gradients(&padded, &g, planes, grad_planes);
        if let Some(dx) = dx {
            input_gradient_grid(&padded, &g, &flipped, grad_planes, grid);
            padded.crop(grid, (g.height, g.width), dx, |_| 0.0);
        }
        gradients
    };
    let scratch = || (PlaneScratch::default(), PlaneScratch::default(), Vec::new());
    image_group_gradients((x, grad), &g, group, input_gradient, scratch, per_group)
}

/// One group's weight gradient `[out, taps]` and bias gradient `[out]` from its padded input
/// `planes` and padded output gradient `grad_planes`: dot products of the gradient's kept columns
/// with the implicit im2col rows, and the gradient's sums.
fn parameter_gradients(
    padded: &Padded,
    g: &ConvGeometry,
    planes: &[f32],
    grad_planes: &[f32],
) -> (Vec<f32>, Vec<f32>) {
    let co = g.out_channels;
    // The output gradient's kept columns, read from its padded planes: column q is padded value
    // q + W + 3 (one row down, one sample right); the discarded columns land on zeros.
    let kept: Vec<usize> = (0..co)
        .map(|o| o * padded.plane + padded.width + 1)
        .collect();
    let mut dw = vec![0.0; co * g.taps()];
    dots(
        &mut dw,
        padded.grid,
        (grad_planes, &kept),
        (planes, &padded.tap_rows(g.in_channels)),
    );
    let db = grad_planes.chunks(padded.plane).map(sum).collect();
    (dw, db)
}

/// The input gradient of one group on the padded-width grid, `grid` `[in, grid]` (read it with
/// [`Padded::crop`] or [`Padded::kept`]): the transposed layer's forward pass on the padded output
/// gradient, `flipped` being [`flipped_transpose`] of the weights.
fn input_gradient_grid(
    padded: &Padded,
    g: &ConvGeometry,
    flipped: &[f32],
    grad_planes: &[f32],
    grid: &mut Vec<f32>,
) {
    grid.resize(g.in_channels * padded.grid, 0.0);
    let rows = padded.tap_rows(g.out_channels);
    product(grid, flipped, (grad_planes, &rows), padded.grid);
}

/// The padded input planes of [`resized_forward`], one buffer per group of images in batch order,
/// kept for [`resized_backward`] in place of the resized images. Dropped, it hands its buffers to
/// [`SPARE_PLANES`].
pub struct PaddedInputs {
    images_per_group: usize,
    channels: usize,
    groups: Vec<GroupPlanes>,
}

/// One group's padded planes and their layout.
type GroupPlanes = (Padded, Vec<f32>);

impl std::fmt::Debug for PaddedInputs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PaddedInputs")
            .field("images_per_group", &self.images_per_group)
            .field("channels", &self.channels)
            .field("groups", &self.groups.len())
            .finish()
    }
}

impl Drop for PaddedInputs {
    fn drop(&mut self) {
        let mut spare = SPARE_PLANES.lock().unwrap_or_else(|e| e.into_inner());
        for planes in self.groups.drain(..) {
            spare.put(self.channels, planes);
        }
    }
}

/// Padded planes of earlier [`resized_forward`] passes, by layout (and channels), for later passes
/// of the same layout: only interiors are ever written, so their borders are still zero and a pass
/// that takes one writes the interiors alone, where a new buffer costs a zeroing pass over memory
/// the cache no longer holds. A training step hands back all it took when its graph is dropped.
static SPARE_PLANES: std::sync::Mutex<SparePlanes> =
    std::sync::Mutex::new(SparePlanes::new(SPARE_PLANES_MAX_VALUES));

/// At most this many values (128 MiB) wait in spare buffers, the oldest dropped first: a VAEsp
/// step at batch 32 hands back about 500 buffers, 60 MB.
const SPARE_PLANES_MAX_VALUES: usize = 32 << 20;

/// The spare buffers, oldest first, with their channel counts, how many values they hold and how
/// many they may.
struct SparePlanes {
    buffers: std::collections::VecDeque<(usize, GroupPlanes)>,
    values: usize,
    budget: usize,
}

impl SparePlanes {
    const fn new(budget: usize) -> Self {
        Self {
            buffers: std::collections::VecDeque::new(),
            values: 0,
            budget,
        }
    }

    /// Keeps `planes` of `channels` channels, dropping the oldest buffers to stay in budget (a
    /// buffer larger than the whole budget is not kept).
    fn put(&mut self, channels: usize, planes: GroupPlanes) {
        let len = planes.1.len();
        if len > self.budget {
            return;
        }
        while self.values + len > self.budget {
            let Some((_, (_, oldest))) = self.buffers.pop_front() else {
                break;
            };
            self.values -= oldest.len();
        }
        self.values += len;
        self.buffers.push_back((channels, planes));
    }

    /// The newest buffer of `channels` channels in `padded`'s layout, if one waits.
    fn take(&mut self, padded: Padded, channels: usize) -> Option<Vec<f32>> {
        let matches = |(c, (layout, _)): &(usize, GroupPlanes)| *c == channels && *layout == padded;
        let at = self.buffers.iter().rposition(matches)?;
        let (_, (_, planes)) = self.buffers.remove(at)?;
        self.values -= planes.len();
        Some(planes)
    }
}

/// Zeroed planes of `channels` channels in `padded`'s layout: a spare one (zero borders, stale
/// interiors to be overwritten) if there is one, else new.
fn planes_for(padded: Padded, channels: usize) -> Vec<f32> {
    let spare = SPARE_PLANES
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .take(padded, channels);
    spare.unwrap_or_else(|| vec![0.0; channels * padded.plane])
}

/// Bilinear resizing of `x` `[batch, in, from]` to the layer's input size (half-pixel centres,
/// as [`super::host::resize_forward`]), then the convolution and, with `slope`, a LeakyReLU: the
/// resized images are written straight into each group's padded planes, which are returned for
/// the backward pass, and never exist as images of their own.
pub fn resized_forward(
    x: &[f32],
    from: [usize; 2],
    (weight, bias): (&[f32], &[f32]),
    g: ConvGeometry,
    slope: Option<f32>,
) -> (Vec<f32>, PaddedInputs) {
    let group = g.images_per_group();
    let (rows, columns) = (
        linear_taps(from[0], g.height),
        linear_taps(from[1], g.width),
    );
    let source_len = from[0] * from[1];
    let mut out = vec![0.0; g.batch * g.output_len()];
    let groups = out
        .par_chunks_mut(group * g.output_len())
        .zip(x.par_chunks(group * g.in_channels * source_len))
        .map_init(
            || (Vec::new(), Vec::new()),
            |(grid, widened), (out, x)| {
                let padded = Padded::of(&g, out.len() / g.output_len());
                widened.resize(from[0] * g.width, 0.0);
                let mut planes = planes_for(padded, g.in_channels);
                padded.write_interiors(g.in_channels, &mut planes, |i, interior| {
                    let source = &x[i * source_len..][..source_len];
                    let target = (interior, padded.width);
                    resize_plane(source, from[1], widened, target, &rows, &columns);
                });
                convolve(&padded, &g, weight, bias, &planes, grid, out);
                if let Some(slope) = slope {
                    leaky_relu(out, slope);
                }
                (padded, planes)
            },
        )
        .collect();
    let inputs = PaddedInputs {
        images_per_group: group,
        channels: g.in_channels,
        groups,
    };
    (out, inputs)
}

/// The backward pass of [`resized_forward`] from its padded `inputs` and the output gradient
/// `grad`; `activation` is the forward pass's output and slope when it ended in a LeakyReLU. The
/// input gradient, `[batch, in, from]` (when asked for), is resized back (the adjoint) straight
/// from the padded grid.
pub fn resized_backward(
    inputs: &PaddedInputs,
    from: [usize; 2],
    weight: &[f32],
    (grad, activation): (&[f32], Option<(&[f32], f32)>),
    g: ConvGeometry,
    input_gradient: bool,
) -> ConvGradients {
    let (group, co, positions) = (inputs.images_per_group, g.out_channels, g.positions());
    // Without an activation the derivative is one: a slope of one on any output copies.
    let (output, slope) = activation.unwrap_or((grad, 1.0));
    assert!(
        grad.len() == g.batch * g.output_len()
            && output.len() == grad.len()
            && inputs.groups.len() == g.batch.div_ceil(group),
        "resized convolution backward: gradient or inputs do not match the layer"
    );
    let flipped = flipped_transpose(weight, &g);
    let (rows, columns) = (
        linear_taps(from[0], g.height),
        linear_taps(from[1], g.width),
    );
    let source_len = from[0] * from[1];
    let per_group = |(grad_planes, grid, widened): &mut (PlaneScratch, Vec<f32>, Vec<f32>),
                     (((padded, planes), grad), output): ((&GroupPlanes, &[f32]), &[f32]),
                     dx: Option<&mut [f32]>| {
        let padded = *padded;
        let grad_planes = grad_planes.fill_with(&padded, co, |i, interior| {
            let (grad, output) = (&grad[i * positions..], &output[i * positions..]);
            let (grad, output) = (&grad[..positions], &output[..positions]);
            let target = (interior, padded.width);
            leaky_relu_backward_into(grad, output, g.width, target, slope);
        });
        let gradients = parameter_gradients(&padded, &g, planes, grad_planes);
        if let Some(dx) = dx {
            input_gradient_grid(&padded, &g, &flipped, grad_planes, grid);
            for (i, dx) in dx.chunks_mut(source_len).enumerate() {
                widened.clear();
                widened.resize(from[0] * g.width, 0.0);
                let source = (&grid[padded.kept(i, g.in_channels)..], padded.width);
                resize_plane_adjoint(source, widened, dx, from[1], &rows, &columns);
            }
        }
        gradients
    };
    let scratch = || (PlaneScratch::default(), Vec::new(), Vec::new());
    let groups = inputs
        .groups
        .par_iter()
        .zip(grad.par_chunks(group * g.output_len()))
        .zip(output.par_chunks(group * g.output_len()));
    let dx_len = g.in_channels * source_len;
    grouped_gradients(
        groups,
        &g,
        input_gradient.then_some((g.batch * dx_len, group * dx_len)),
        scratch,
        per_group,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Spare planes come back only for their own layout and channel count, newest first, and
    /// never hold more values than their budget.
    #[test]
    fn spare_planes_stay_in_budget_and_hand_back_their_own_layout() {
        let layout = |side| {
            let g = ConvGeometry {
                batch: 1,
                in_channels: 1,
                height: side,
                width: side,
                out_channels: 1,
                stride: 1,
            };
            Padded::of(&g, 1)
        };
        let (small, large) = (layout(8), layout(16));
        let mut spare = SparePlanes::new(3 * large.plane);
        spare.put(2, (small, vec![1.0; 2 * small.plane]));
        spare.put(2, (small, vec![2.0; 2 * small.plane]));
        assert!(spare.take(small, 3).is_none(), "another channel count");
        assert!(spare.take(large, 2).is_none(), "another layout");
        assert_eq!(spare.take(small, 2).map(|p| p[0]), Some(2.0), "the newest");
        assert_eq!(spare.values, 2 * small.plane);
        // Past the budget the oldest go first; a buffer over the whole budget is not kept.
        spare.put(1, (large, vec![3.0; large.plane]));
        spare.put(1, (large, vec![4.0; 2 * large.plane]));
        assert!(spare.values <= spare.budget);
        assert!(spare.take(small, 2).is_none(), "the oldest was dropped");
        spare.put(1, (large, vec![5.0; 4 * large.plane]));
        assert!(spare.values <= spare.budget && spare.buffers.len() == 2);
    }
}
