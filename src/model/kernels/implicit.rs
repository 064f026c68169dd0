//! Stride-1 3×3 convolutions as implicit GEMMs on AVX-512 (see [`super::avx512`]): no im2col
//! matrix is written.
//!
//! Each image's channels are copied once into zero-bordered planes `(H + 2) × (W + 2)` (plus two
//! values of slack). The outputs are computed on the padded width: output `(y, x)` becomes column
//! `q = y·(W + 2) + x`, of which the last two of each row are discarded. Kernel tap `(c, ky, kx)`
//! then reads, for every column `q`, padded value `q + ky·(W + 2) + kx` of plane `c`: row
//! `(c, ky, kx)` of the im2col matrix is a contiguous run of the padded planes, which the
//! products read in place. The price is computing `(W + 2) / W` as many outputs, so it is used for
//! layers at least [`super::host::IMPLICIT_MIN_WIDTH`] wide (in the models: 15 to 120).
//!
//! The backward pass reuses the layout: the input gradient is the forward pass of the transposed
//! layer (flipped kernel) on the padded output gradient, and the weight gradient the dot products
//! of the padded output gradient's rows with the same implicit rows, the discarded columns
//! reading zeros from the border.

use rayon::prelude::*;

use super::avx512;
use super::host::{ConvGeometry, ConvGradients, add_gradients, flipped_transpose};

/// The padded layout of one image's planes.
#[derive(Debug, Clone, Copy)]
struct Padded {
    /// Values per padded row, `W + 2`.
    width: usize,
    /// Values per padded plane, `(H + 2)·(W + 2) + 2` (the slack is read by the last tap of the
    /// last discarded column).
    plane: usize,
    /// Columns of the padded-width outputs, `H·(W + 2)`.
    grid: usize,
}

impl Padded {
    fn of(g: &ConvGeometry) -> Self {
        let width = g.width + 2;
        Self {
            width,
            plane: (g.height + 2) * width + 2,
            grid: g.height * width,
        }
    }

    /// Copies `channels` planes `[H, W]` of `image` into `padded`, zero around them.
    fn fill(&self, image: &[f32], (h, w): (usize, usize), padded: &mut Vec<f32>) {
        let channels = image.len() / (h * w);
        padded.clear();
        padded.resize(channels * self.plane, 0.0);
        for (plane, source) in padded.chunks_mut(self.plane).zip(image.chunks(h * w)) {
            for (y, row) in source.chunks(w).enumerate() {
                plane[(y + 1) * self.width + 1..][..w].copy_from_slice(row);
            }
        }
    }

    /// Where row `(c, ky, kx)` of the implicit im2col matrix of `channels` padded planes starts.
    fn tap_rows(&self, channels: usize) -> Vec<usize> {
        (0..channels * 9)
            .map(|t| (t / 9) * self.plane + (t % 9 / 3) * self.width + t % 3)
            .collect()
    }

    /// `out[r][y][x] = grid[r][y·(W + 2) + x] + offset(r)`: the kept columns of padded-width
    /// outputs.
    fn crop(
        &self,
        grid: &[f32],
        (h, w): (usize, usize),
        out: &mut [f32],
        offset: impl Fn(usize) -> f32,
    ) {
        for (r, (plane, source)) in out
            .chunks_mut(h * w)
            .zip(grid.chunks(self.grid))
            .enumerate()
        {
            let b = offset(r);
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
    let padded = Padded::of(&g);
    let rows = padded.tap_rows(g.in_channels);
    let mut out = vec![0.0; g.batch * g.output_len()];
    out.par_chunks_mut(g.output_len())
        .zip(x.par_chunks(g.input_len()))
        .for_each_init(
            || (Vec::new(), Vec::new()),
            |(planes, grid), (out, x)| {
                padded.fill(x, (g.height, g.width), planes);
                grid.resize(g.out_channels * padded.grid, 0.0);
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
    let padded = Padded::of(&g);
    let (co, taps) = (g.out_channels, g.taps());
    let input_rows = padded.tap_rows(g.in_channels);
    let grad_rows = padded.tap_rows(co);
    // The output gradient's kept columns, read from its padded planes: column q is padded value
    // q + W + 3 (row y + 1, sample x + 1); the discarded columns land on the zero border.
    let kept: Vec<usize> = (0..co)
        .map(|o| o * padded.plane + padded.width + 1)
        .collect();
    let flipped = flipped_transpose(weight, &g);
    let mut dx = if input_gradient {
        vec![0.0; g.batch * g.input_len()]
    } else {
        Vec::new()
    };
    let per_image =
        |(planes, grad_planes, grid, dw): &mut (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>),
         x: &[f32],
         grad: &[f32],
         dx: Option<&mut [f32]>| {
            padded.fill(x, (g.height, g.width), planes);
            padded.fill(grad, (g.height, g.width), grad_planes);
            dw.resize(co * taps, 0.0);
            dots(dw, padded.grid, (grad_planes, &kept), (planes, &input_rows));
            let db: Vec<f32> = grad
                .chunks(g.positions())
                .map(|plane| plane.iter().sum())
                .collect();
            if let Some(dx) = dx {
                grid.resize(g.in_channels * padded.grid, 0.0);
                product(grid, &flipped, (grad_planes, &grad_rows), padded.grid);
                padded.crop(grid, (g.height, g.width), dx, |_| 0.0);
            }
            (dw.clone(), db)
        };
    let scratch = || (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let images = || {
        x.par_chunks(g.input_len())
            .zip(grad.par_chunks(g.output_len()))
    };
    let partials: Vec<(Vec<f32>, Vec<f32>)> = if input_gradient {
        images()
            .zip(dx.par_chunks_mut(g.input_len()))
            .map_init(scratch, |s, ((x, grad), dx)| {
                per_image(s, x, grad, Some(dx))
            })
            .collect()
    } else {
        images()
            .map_init(scratch, |s, (x, grad)| per_image(s, x, grad, None))
            .collect()
    };
    let (weight, bias) = partials
        .into_iter()
        .fold((vec![0.0; co * taps], vec![0.0; co]), add_gradients);
    ConvGradients {
        input: input_gradient.then_some(dx),
        weight,
        bias,
    }
}
