//! Stride-1 3×3 convolutions as implicit GEMMs on AVX-512 (see [`super::avx512`]): no im2col
//! matrix is written.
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

use super::avx512;
use super::host::{ConvGeometry, ConvGradients, flipped_transpose, grouped_gradients};

/// The padded layout of a group of images: per channel, the images' planes stacked one above the
/// other, one zero row between neighbours (the bottom border of one is the top border of the
/// next), a zero column on either side, and two values of slack.
#[derive(Debug, Clone, Copy)]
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

    /// Copies the group's `images` `[G, channels, H, W]` into `padded`, zero around them.
    fn fill(&self, images: &[f32], (h, w): (usize, usize), padded: &mut Vec<f32>) {
        let channels = images.len() / (self.images * h * w);
        padded.clear();
        padded.resize(channels * self.plane, 0.0);
        for (i, source) in images.chunks(h * w).enumerate() {
            let (image, c) = (i / channels, i % channels);
            let plane = &mut padded[c * self.plane..][..self.plane];
            for (y, row) in source.chunks(w).enumerate() {
                let at = (image * self.pitch + y + 1) * self.width + 1;
                plane[at..][..w].copy_from_slice(row);
            }
        }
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
            let (image, r) = (i / rows, i % rows);
            let b = offset(r);
            let source = &grid[r * self.grid + image * self.pitch * self.width..];
            for (row, source) in plane.chunks_mut(w).zip(source.chunks(self.width)) {
                for (t, v) in row.iter_mut().zip(source) {
                    *t = v + b;
                }
            }
        }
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
    // SAFETY: only called when `super::host` found AVX-512 F (`ConvGeometry::implicit`), and the
    // assert keeps every addressed element inside the slices.
    unsafe { avx512::product((m, grid, k), a, (k, 1), b, rows, dst, grid) };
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
    // SAFETY: as in `product`.
    unsafe { avx512::product_transposed(len, (a, a_rows), (b, b_rows), dst, b_rows.len()) };
}

/// The forward pass: `x` `[batch, in, H, W]` → `[batch, out, H, W]`.
pub fn forward(x: &[f32], weight: &[f32], bias: &[f32], g: ConvGeometry) -> Vec<f32> {
    let group = g.images_per_group();
    let mut out = vec![0.0; g.batch * g.output_len()];
    out.par_chunks_mut(group * g.output_len())
        .zip(x.par_chunks(group * g.input_len()))
        .for_each_init(
            || (Vec::new(), Vec::new()),
            |(planes, grid), (out, x)| {
                let padded = Padded::of(&g, x.len() / g.input_len());
                padded.fill(x, (g.height, g.width), planes);
                grid.resize(g.out_channels * padded.grid, 0.0);
                let rows = padded.tap_rows(g.in_channels);
                product(grid, weight, (planes, &rows), padded.grid);
                padded.crop(grid, (g.height, g.width), out, |o| bias[o]);
            },
        );
    out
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
    let (co, taps, group) = (g.out_channels, g.taps(), g.images_per_group());
    let flipped = flipped_transpose(weight, &g);
    let per_group = |(planes, grad_planes, grid): &mut (Vec<f32>, Vec<f32>, Vec<f32>),
                     x: &[f32],
                     grad: &[f32],
                     dx: Option<&mut [f32]>| {
        let padded = Padded::of(&g, x.len() / g.input_len());
        padded.fill(x, (g.height, g.width), planes);
        padded.fill(grad, (g.height, g.width), grad_planes);
        // The output gradient's kept columns, read from its padded planes: column q is padded
        // value q + W + 3 (one row down, one sample right); the discarded columns land on zeros.
        let kept: Vec<usize> = (0..co)
            .map(|o| o * padded.plane + padded.width + 1)
            .collect();
        let mut dw = vec![0.0; co * taps];
        dots(
            &mut dw,
            padded.grid,
            (grad_planes, &kept),
            (planes, &padded.tap_rows(g.in_channels)),
        );
        let mut db = vec![0.0; co];
        for (i, plane) in grad.chunks(g.positions()).enumerate() {
            db[i % co] += plane.iter().sum::<f32>();
        }
        if let Some(dx) = dx {
            grid.resize(g.in_channels * padded.grid, 0.0);
            let rows = padded.tap_rows(co);
            product(grid, &flipped, (grad_planes, &rows), padded.grid);
            padded.crop(grid, (g.height, g.width), dx, |_| 0.0);
        }
        (dw, db)
    };
    let scratch = || (Vec::new(), Vec::new(), Vec::new());
    grouped_gradients((x, grad), &g, group, input_gradient, scratch, per_group)
}
