//! The CPU kernels behind [`super`], on plain contiguous `f32` slices in NCHW order: 3×3
//! convolution with padding 1, forward and backward, as im2col + GEMM, or, for stride-1 layers
//! with few channels, as a direct convolution (the implicit GEMM of [`super::implicit`], which
//! takes stride-1 layers at least [`IMPLICIT_MIN_WIDTH`] wide on x86-64 CPUs with AVX2 or AVX-512,
//! builds on the helpers here); bilinear resizing with half-pixel centres, forward and adjoint; LeakyReLU and its
//! derivative in place.
//!
//! Work is split over groups of whole images (convolution) or whole planes (resizing) on rayon's
//! pool. Each group's matrix products run single-threaded, on the kernels of [`super::avx512`] or
//! [`super::avx2`] (see [`products`]) and in the `gemm` crate otherwise; the other loops are
//! written to auto-vectorise and compiled again for AVX-512 and for AVX2 + FMA (`multiversion!`),
//! picked at run time the same way.

use rayon::prelude::*;
use std::ops::Range;

use super::geometry::{ConvGeometry, ConvGradients, TARGET_COLUMNS};

/// Stride-1 layers with at most this many (input, output) channel pairs run as direct
/// convolutions instead of im2col + GEMM: with few channels a product is too thin to pay for
/// writing and reading the nine-times-larger im2col matrix. In the models that is the decoder's
/// last two layers (8→4 channels on 60², 4→3 on 120²); its 16→8 layer measured faster on GEMM.
const DIRECT_MAX_CHANNEL_PAIRS: usize = 32;

/// Stride-1 layers at least this wide run as implicit GEMMs ([`super::implicit`]) on CPUs with
/// hand-written [`products`]: computing outputs on the padded grid costs `(H + 1)(W + 2) / HW` as
/// much, which the decoder's 4×4 layer (2.2 times) pays more for in its backward pass than the
/// im2col copy saves (measured with AVX-512: forward 3.0 → 2.5 ms, backward 7.4 → 8.3 ms); its
/// 8×8 layer gains both ways (3.0 → 2.1, 7.2 → 5.3 ms).
pub(super) const IMPLICIT_MIN_WIDTH: usize = 8;

/// Defines `fn $name(args)` that runs `$kernel(args)` compiled for AVX-512 (F and VL, see
/// [`avx512_enabled`]) when the CPU has it and `SHAPEPOSE_NO_AVX512` is not set, else for AVX2 and
/// FMA when it has those, and as compiled for the target otherwise. `$kernel`
/// must be `#[inline(always)]`: it is then inlined into each copy and its loops are
/// auto-vectorised with that copy's registers (16 or 8 lanes), while the binary still runs on any
/// x86-64 and on other architectures (the checks are cached flag reads).
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) => $kernel:ident) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                fn widest($($arg: $ty),*) {
                    $kernel($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn wide($($arg: $ty),*) {
                    $kernel($($arg),*)
                }
                if $crate::model::kernels::host::avx512_enabled() {
                    // SAFETY: the features `widest` is compiled for were just detected on this CPU.
                    return unsafe { widest($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the features `wide` is compiled for were just detected on this CPU.
                    return unsafe { wide($($arg),*) };
                }
            }
            $kernel($($arg),*)
        }
    };
}

/// Whether `SHAPEPOSE_NO_AVX512` is set: the kernels then take their AVX2 copies on a CPU with
/// AVX-512 too (to compare the two, and to test the AVX2 path on such a machine).
pub fn avx512_disabled() -> bool {
    static DISABLED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *DISABLED.get_or_init(|| std::env::var_os("SHAPEPOSE_NO_AVX512").is_some())
}

/// Whether `SHAPEPOSE_PORTABLE_PRODUCTS` is set: the matrix products then run in the `gemm` crate
/// and no layer runs as an implicit GEMM, as on a CPU without AVX2 (to compare, and to test that
/// path on any machine).
pub fn portable_products() -> bool {
    static PORTABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *PORTABLE.get_or_init(|| std::env::var_os("SHAPEPOSE_PORTABLE_PRODUCTS").is_some())
}

/// Whether `SHAPEPOSE_BURN_LAYERS` is set: every layer then runs as burn's own (convolutions,
/// resizing through interpolation matrices, squared errors), none through these kernels, so that a
/// whole training run can be compared with the kernels' (slower; for checks, not for training).
pub fn burn_layers() -> bool {
    static BURN: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *BURN.get_or_init(|| std::env::var_os("SHAPEPOSE_BURN_LAYERS").is_some())
}

/// The hand-written matrix products the kernels run on this CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Products {
    /// [`super::avx512`]: the CPU has AVX-512 F and VL (see [`avx512_enabled`]).
    Avx512,
    /// [`super::avx2`]: the CPU has AVX2 and FMA but AVX-512 is absent or disabled.
    Avx2,
}

/// Which hand-written products this CPU runs: `None` without AVX2 + FMA, off x86-64, or with
/// `SHAPEPOSE_PORTABLE_PRODUCTS` set (the `gemm` crate and im2col then do all the work).
pub(super) fn products() -> Option<Products> {
    #[cfg(target_arch = "x86_64")]
    {
        if portable_products() {
            None
        } else if avx512_enabled() {
            Some(Products::Avx512)
        } else if std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
        {
            Some(Products::Avx2)
        } else {
            None
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        None
    }
}

/// `C[m×n] = A[m×k] · B[k×n]` on the hand-written `products` (see [`super::avx512::product`] for
/// the operands).
///
/// # Safety
/// `products` must come from [`products`] (the CPU has its features), and every element the sizes,
/// strides and row starts address must lie inside the slices.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn hand_product(
    products: Products,
    sizes: (usize, usize, usize),
    a: &[f32],
    a_strides: (usize, usize),
    b: &[f32],
    b_rows: &[usize],
    c: &mut [f32],
    c_rs: usize,
) {
    // SAFETY: the caller's contract is each kernel's.
    unsafe {
        match products {
            Products::Avx512 => super::avx512::product(sizes, a, a_strides, b, b_rows, c, c_rs),
            Products::Avx2 => super::avx2::product(sizes, a, a_strides, b, b_rows, c, c_rs),
        }
    }
}

/// `C[m×n] = A[m×k] · B[n×k]ᵀ` on the hand-written `products` (see
/// [`super::avx512::product_transposed`]).
///
/// # Safety
/// As for [`hand_product`].
#[cfg(target_arch = "x86_64")]
pub(super) unsafe fn hand_product_transposed(
    products: Products,
    k: usize,
    a: (&[f32], &[usize]),
    b: (&[f32], &[usize]),
    c: &mut [f32],
    c_rs: usize,
) {
    // SAFETY: the caller's contract is each kernel's.
    unsafe {
        match products {
            Products::Avx512 => super::avx512::product_transposed(k, a, b, c, c_rs),
            Products::Avx2 => super::avx2::product_transposed(k, a, b, c, c_rs),
        }
    }
}

/// Whether `g` runs as an implicit GEMM ([`super::implicit`]; see [`IMPLICIT_MIN_WIDTH`]).
pub(super) fn runs_implicit(g: &ConvGeometry) -> bool {
    g.stride == 1 && g.width >= IMPLICIT_MIN_WIDTH && products().is_some()
}

/// Whether `g` runs as a direct convolution (see [`DIRECT_MAX_CHANNEL_PAIRS`]).
fn runs_direct(g: &ConvGeometry) -> bool {
    g.stride == 1 && g.in_channels * g.out_channels <= DIRECT_MAX_CHANNEL_PAIRS
}

/// Whether the kernels take their AVX-512 paths (the products of [`super::avx512`], the widest
/// copies of the loops): the CPU has AVX-512 F and VL (every AVX-512 CPU since Skylake-SP; VL
/// lets the compiler zero all 32 vector registers, where without it a kernel's accumulators
/// compete for 16 and spill) and `SHAPEPOSE_NO_AVX512` is not set.
pub(super) fn avx512_enabled() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && !avx512_disabled()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Panics unless the `rows × cols` operand of strides `(rs, cs)` lies inside `len` values.
fn check_operand(what: &str, (rows, cols): (usize, usize), (rs, cs): (usize, usize), len: usize) {
    assert!(
        rows == 0 || cols == 0 || (rows - 1) * rs + (cols - 1) * cs < len,
        "matmul: {what} out of bounds"
    );
}

/// `dst[m×n] = lhs[m×k] · rhs[k×n]`, `dst` row-major and contiguous, `lhs` and `rhs` given by
/// their row and column strides (a transposed operand is just swapped strides). With hand-written
/// [`products`] and `rhs`'s columns contiguous it runs those, otherwise the `gemm` crate.
#[allow(clippy::too_many_arguments)]
fn matmul(
    dst: &mut [f32],
    (m, n, k): (usize, usize, usize),
    lhs: &[f32],
    (lhs_rs, lhs_cs): (usize, usize),
    rhs: &[f32],
    (rhs_rs, rhs_cs): (usize, usize),
) {
    assert!(dst.len() >= m * n, "matmul: destination too small");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        dst[..m * n].fill(0.0);
        return;
    }
    check_operand("lhs", (m, k), (lhs_rs, lhs_cs), lhs.len());
    check_operand("rhs", (k, n), (rhs_rs, rhs_cs), rhs.len());
    #[cfg(target_arch = "x86_64")]
    if let (1, Some(products)) = (rhs_cs, products()) {
        // SAFETY: the products' features were detected, and the checks above keep every addressed
        // element inside the slices.
        let rows = strided(k, rhs_rs);
        unsafe {
            hand_product(
                products,
                (m, n, k),
                lhs,
                (lhs_rs, lhs_cs),
                rhs,
                &rows,
                dst,
                n,
            );
        }
        return;
    }
    // SAFETY: the checks above keep every element the strides address inside the three slices,
    // and `dst` is borrowed mutably, so it aliases neither operand.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            false,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Where `rows` rows of stride `stride` start.
fn strided(rows: usize, stride: usize) -> Vec<usize> {
    (0..rows).map(|i| i * stride).collect()
}

/// `dst[m×n] = a[m×k] · b[n×k]ᵀ`, the dot products of the rows of `a` (row stride `a_rs`) with
/// the rows of `b` (row stride `b_rs`), all contiguous: the hand-written [`products`]' transposed
/// product where there are some; otherwise `dstᵀ = b · aᵀ` in the `gemm` crate (whose kernels
/// measured faster with the many-rowed operand on the left) and a transpose.
fn matmul_transposed(
    dst: &mut [f32],
    (m, n, k): (usize, usize, usize),
    a: &[f32],
    a_rs: usize,
    b: &[f32],
    b_rs: usize,
) {
    assert!(dst.len() >= m * n, "matmul: destination too small");
    if m == 0 || n == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if let (true, Some(products)) = (k > 0, products()) {
        check_operand("lhs", (m, k), (a_rs, 1), a.len());
        check_operand("rhs", (n, k), (b_rs, 1), b.len());
        // SAFETY: the products' features were detected, and the checks above keep every addressed
        // element inside the slices.
        let (a_rows, b_rows) = (strided(m, a_rs), strided(n, b_rs));
        unsafe {
            hand_product_transposed(products, k, (a, &a_rows), (b, &b_rows), dst, n);
        }
        return;
    }
    let mut transposed = vec![0.0; n * m];
    matmul(&mut transposed, (n, m, k), b, (b_rs, 1), a, (1, a_rs));
    for (j, row) in transposed.chunks(m).enumerate() {
        for (i, v) in row.iter().enumerate() {
            dst[i * n + j] = *v;
        }
    }
}

/// How one input plane with its zero border of padding 1 is laid out so that every kernel tap
/// reads each output row's samples as one contiguous run: `(H + 2) × (W + 2)` as it is for stride
/// 1; for stride 2 each padded row split into its even then its odd samples (output `x` reads
/// padded sample `2x + kx`: even `x`, odd `x`, even `x + 1`); larger strides gather sample by
/// sample from the plain layout.
#[derive(Debug, Clone, Copy)]
struct PaddedLayout {
    /// Values per padded row, `W + 2`.
    width: usize,
    stride: usize,
}

impl PaddedLayout {
    /// Visits the runs of the taps of one plane: `visit(tap, oy, run)` with `run` the range of
    /// the padded plane that output row `oy` reads for kernel tap `tap = ky·3 + kx`: its `OW`
    /// samples for strides 1 and 2, its first sample (then every `stride`-th) for larger ones.
    fn runs(&self, geometry: &ConvGeometry, mut visit: impl FnMut(usize, usize, Range<usize>)) {
        let (oh, ow, s) = (geometry.out_height(), geometry.out_width(), self.stride);
        for ky in 0..3 {
            for kx in 0..3 {
                let start = match (s, kx) {
                    (2, 0) => 0,
                    (2, 1) => self.width.div_ceil(2),
                    (2, _) => 1,
                    _ => kx,
                };
                for oy in 0..oh {
                    let row = (oy * s + ky) * self.width + start;
                    visit(ky * 3 + kx, oy, row..row + ow);
                }
            }
        }
    }
}

/// Layers whose outputs are at most this wide gather their im2col rows through a table of
/// indices ([`PaddedPlane::gather`]) instead of copying one run per output row: a run of a few
/// values costs more to set up than to copy. In the models that is the encoder's 4×4 and 2×2
/// outputs and the decoder's 4×4 layer (measured at 128 images: forward 0.87 → 0.70, 0.87 → 0.63
/// and 2.97 → 2.27 ms, backward 1.96 → 1.58, 1.87 → 1.37 and 6.88 → 5.44 ms); at 8 wide it made
/// no difference and at 15 it was slower (1.03 → 1.15 ms forward).
const GATHER_MAX_WIDTH: usize = 4;

/// One padded input plane in its [`PaddedLayout`], the scratch space of [`im2col`] and
/// [`col2im`].
struct PaddedPlane {
    layout: PaddedLayout,
    values: Vec<f32>,
    /// For outputs at most [`GATHER_MAX_WIDTH`] wide: `[9, positions]`, where in the plane each
    /// tap of each output position reads.
    gather: Option<Vec<usize>>,
}

impl PaddedPlane {
    /// A zeroed plane for inputs of `geometry`.
    fn new(geometry: &ConvGeometry) -> Self {
        let width = geometry.width + 2;
        let layout = PaddedLayout {
            width,
            stride: geometry.stride,
        };
        let (ow, positions) = (geometry.out_width(), geometry.positions());
        let step = if geometry.stride <= 2 {
            1
        } else {
            geometry.stride
        };
        let gather = (ow <= GATHER_MAX_WIDTH).then(|| {
            let mut table = vec![0; 9 * positions];
            layout.runs(geometry, |tap, oy, run| {
                for ox in 0..ow {
                    table[tap * positions + oy * ow + ox] = run.start + ox * step;
                }
            });
            table
        });
        Self {
            layout,
            values: vec![0.0; (geometry.height + 2) * width],
            gather,
        }
    }

    /// Copies `plane` `[H, W]` into the interior (the border stays zero).
    fn fill(&mut self, plane: &[f32], w: usize) {
        let layout = self.layout;
        for (y, source) in plane.chunks(w).enumerate() {
            let row = &mut self.values[(y + 1) * layout.width..][..layout.width];
            if layout.stride == 2 {
                // Padded sample x + 1 holds input x: the even inputs are the odd padded samples.
                let (even, odd) = row.split_at_mut(layout.width.div_ceil(2));
                deinterleave(source, &mut odd[..w.div_ceil(2)], &mut even[1..=w / 2]);
            } else {
                row[1..=w].copy_from_slice(source);
            }
        }
    }

    /// Adds the interior onto `plane` `[H, W]` (the adjoint of [`PaddedPlane::fill`]).
    fn add_interior_to(&self, plane: &mut [f32], w: usize) {
        let layout = self.layout;
        for (y, target) in plane.chunks_mut(w).enumerate() {
            let row = &self.values[(y + 1) * layout.width..][..layout.width];
            if layout.stride == 2 {
                let (even, odd) = row.split_at(layout.width.div_ceil(2));
                add_interleaved(target, &odd[..w.div_ceil(2)], &even[1..=w / 2]);
            } else {
                target.iter_mut().zip(&row[1..]).for_each(|(t, v)| *t += v);
            }
        }
    }
}

multiversion! {
    /// `even[i] = source[2i]`, `odd[i] = source[2i + 1]` (`even` holds the extra sample of an
    /// odd length).
    fn deinterleave(source: &[f32], even: &mut [f32], odd: &mut [f32]) => deinterleave_kernel
}

#[inline(always)]
fn deinterleave_kernel(source: &[f32], even: &mut [f32], odd: &mut [f32]) {
    let pairs = odd.len();
    let chunks = source[..2 * pairs].chunks_exact(2);
    for (pair, (e, o)) in chunks.zip(even[..pairs].iter_mut().zip(odd.iter_mut())) {
        *e = pair[0];
        *o = pair[1];
    }
    if even.len() > pairs {
        even[pairs] = source[2 * pairs];
    }
}

multiversion! {
    /// The adjoint of [`deinterleave`]: `target[2i] += even[i]`, `target[2i + 1] += odd[i]`.
    fn add_interleaved(target: &mut [f32], even: &[f32], odd: &[f32]) => add_interleaved_kernel
}

#[inline(always)]
fn add_interleaved_kernel(target: &mut [f32], even: &[f32], odd: &[f32]) {
    let pairs = odd.len();
    for (pair, (e, o)) in target.chunks_exact_mut(2).zip(even.iter().zip(odd)) {
        pair[0] += e;
        pair[1] += o;
    }
    if even.len() > pairs {
        target[2 * pairs] += even[pairs];
    }
}

/// Writes the im2col matrix of `images` consecutive images into `col`, `[taps, images·positions]`:
/// row `c·9 + ky·3 + kx`, column `g·positions + oy·OW + ox` holds input `(g, c, oy·s+ky−1,
/// ox·s+kx−1)`, zero outside the image. `padded` is scratch space.
fn im2col(
    x: &[f32],
    geometry: &ConvGeometry,
    images: usize,
    col: &mut [f32],
    padded: &mut PaddedPlane,
) {
    let (h, w, s, ow) = (
        geometry.height,
        geometry.width,
        geometry.stride,
        geometry.out_width(),
    );
    let (columns, positions) = (images * geometry.positions(), geometry.positions());
    for g in 0..images {
        let image = &x[g * geometry.input_len()..][..geometry.input_len()];
        for c in 0..geometry.in_channels {
            padded.fill(&image[c * h * w..][..h * w], w);
            let source = &padded.values;
            if let Some(table) = &padded.gather {
                for (tap, table) in table.chunks(positions).enumerate() {
                    let start = (c * 9 + tap) * columns + g * positions;
                    for (value, &at) in col[start..][..positions].iter_mut().zip(table) {
                        *value = source[at];
                    }
                }
                continue;
            }
            padded.layout.runs(geometry, |tap, oy, run| {
                let start = (c * 9 + tap) * columns + g * positions + oy * ow;
                let out = &mut col[start..][..ow];
                if s <= 2 {
                    out.copy_from_slice(&source[run]);
                } else {
                    for (ox, value) in out.iter_mut().enumerate() {
                        *value = source[run.start + ox * s];
                    }
                }
            });
        }
    }
}

/// The adjoint of [`im2col`]: adds each column entry back onto the input position it was read
/// from. `padded` is scratch space of its own: the sums land on its border too, which an
/// [`im2col`] plane must keep at zero.
fn col2im(
    col: &[f32],
    geometry: &ConvGeometry,
    images: usize,
    dx: &mut [f32],
    padded: &mut PaddedPlane,
) {
    let (h, w, s, ow) = (
        geometry.height,
        geometry.width,
        geometry.stride,
        geometry.out_width(),
    );
    let (columns, positions) = (images * geometry.positions(), geometry.positions());
    for g in 0..images {
        let image = &mut dx[g * geometry.input_len()..][..geometry.input_len()];
        for c in 0..geometry.in_channels {
            padded.values.fill(0.0);
            let (layout, target) = (padded.layout, &mut padded.values);
            if let Some(table) = &padded.gather {
                for (tap, table) in table.chunks(positions).enumerate() {
                    let start = (c * 9 + tap) * columns + g * positions;
                    for (value, &at) in col[start..][..positions].iter().zip(table) {
                        target[at] += value;
                    }
                }
                padded.add_interior_to(&mut image[c * h * w..][..h * w], w);
                continue;
            }
            layout.runs(geometry, |tap, oy, run| {
                let start = (c * 9 + tap) * columns + g * positions + oy * ow;
                let values = &col[start..][..ow];
                if s <= 2 {
                    for (t, v) in target[run].iter_mut().zip(values) {
                        *t += v;
                    }
                } else {
                    for (ox, v) in values.iter().enumerate() {
                        target[run.start + ox * s] += v;
                    }
                }
            });
            padded.add_interior_to(&mut image[c * h * w..][..h * w], w);
        }
    }
}

/// Swaps the two outer axes of `src`, `[outer, inner, block]` → `dst` `[inner, outer, block]`:
/// output images `[g, channels, positions]` to the `[channels, g·positions]` matrix the products
/// use, and back.
fn swap_outer_axes(src: &[f32], (outer, inner): (usize, usize), block: usize, dst: &mut [f32]) {
    for o in 0..outer {
        for i in 0..inner {
            dst[(i * outer + o) * block..][..block]
                .copy_from_slice(&src[(o * inner + i) * block..][..block]);
        }
    }
}

/// 3×3 convolution with padding 1 on the paths of every CPU (a direct convolution or im2col +
/// GEMM; [`super::conv3x3_forward`] also takes the implicit GEMM): `x` `[batch, in, H, W]`,
/// `weight` `[out, in, 3, 3]`, `bias` `[out]`; returns `[batch, out, OH, OW]`.
pub fn conv3x3_forward(
    x: &[f32],
    weight: &[f32],
    bias: &[f32],
    geometry: ConvGeometry,
) -> Vec<f32> {
    if runs_direct(&geometry) {
        direct_forward(x, weight, Some(bias), geometry)
    } else {
        gemm_forward(x, weight, bias, geometry)
    }
}

/// Gradients of [`conv3x3_forward`] given the loss gradient `grad` `[batch, out, OH, OW]`; the
/// input's only when `input_gradient` (an encoder's first layer reads images, which need none).
pub fn conv3x3_backward(
    x: &[f32],
    weight: &[f32],
    grad: &[f32],
    geometry: ConvGeometry,
    input_gradient: bool,
) -> ConvGradients {
    if runs_direct(&geometry) {
        direct_backward(x, weight, grad, geometry, input_gradient)
    } else {
        gemm_backward(x, weight, grad, geometry, input_gradient)
    }
}

/// [`conv3x3_forward`] as im2col + one GEMM per group of images.
fn gemm_forward(x: &[f32], weight: &[f32], bias: &[f32], geometry: ConvGeometry) -> Vec<f32> {
    let (input_len, output_len) = (geometry.input_len(), geometry.output_len());
    let (co, taps, positions) = (geometry.out_channels, geometry.taps(), geometry.positions());
    let group = geometry.images_per_group();
    let mut out = vec![0.0; geometry.batch * output_len];
    out.par_chunks_mut(group * output_len)
        .zip(x.par_chunks(group * input_len))
        .for_each_init(
            || (Vec::new(), Vec::new(), PaddedPlane::new(&geometry)),
            |(col, product, padded), (out, x)| {
                let images = x.len() / input_len;
                let columns = images * positions;
                col.resize(taps * columns, 0.0);
                im2col(x, &geometry, images, col, padded);
                // out[co, columns] = W[co, taps] · col[taps, columns].
                let project = |dst: &mut [f32]| {
                    matmul(
                        dst,
                        (co, columns, taps),
                        weight,
                        (taps, 1),
                        col,
                        (columns, 1),
                    )
                };
                if images == 1 {
                    project(out);
                } else {
                    product.resize(co * columns, 0.0);
                    project(product);
                    swap_outer_axes(product, (co, images), positions, out);
                }
                for (plane, b) in out.chunks_mut(positions).zip(bias.iter().cycle()) {
                    plane.iter_mut().for_each(|v| *v += b);
                }
            },
        );
    out
}

/// [`conv3x3_backward`] as im2col + GEMMs per group of images.
fn gemm_backward(
    x: &[f32],
    weight: &[f32],
    grad: &[f32],
    geometry: ConvGeometry,
    input_gradient: bool,
) -> ConvGradients {
    let input_len = geometry.input_len();
    let (co, taps, positions) = (geometry.out_channels, geometry.taps(), geometry.positions());
    let group = geometry.images_per_group();
    // One group of images: its weight and bias gradients, and when asked for, its share of the
    // input gradient `dx`.
    let per_group =
        |(col, gathered, padded, sums): &mut (Vec<f32>, Vec<f32>, PaddedPlane, PaddedPlane),
         (x, grad): (&[f32], &[f32]),
         dx: Option<&mut [f32]>| {
            let images = x.len() / input_len;
            let columns = images * positions;
            let grad_matrix: &[f32] = if images == 1 {
                grad
            } else {
                gathered.resize(co * columns, 0.0);
                swap_outer_axes(grad, (images, co), positions, gathered);
                gathered
            };
            let bias_grad: Vec<f32> = grad_matrix.chunks(columns).map(sum).collect();
            col.resize(taps * columns, 0.0);
            im2col(x, &geometry, images, col, padded);
            // dW[co, taps] = G[co, columns] · col[taps, columns]ᵀ, a dot product per weight.
            let mut weight_grad = vec![0.0; co * taps];
            matmul_transposed(
                &mut weight_grad,
                (co, taps, columns),
                grad_matrix,
                columns,
                col,
                columns,
            );
            if let Some(dx) = dx {
                // dcol[taps, columns] = Wᵀ[taps, co] · G[co, columns], then back to pixels.
                matmul(
                    col,
                    (taps, columns, co),
                    weight,
                    (1, taps),
                    grad_matrix,
                    (columns, 1),
                );
                col2im(col, &geometry, images, dx, sums);
            }
            (weight_grad, bias_grad)
        };
    let scratch = || {
        let plane = || PaddedPlane::new(&geometry);
        (Vec::new(), Vec::new(), plane(), plane())
    };
    image_group_gradients(
        (x, grad),
        &geometry,
        group,
        input_gradient,
        scratch,
        per_group,
    )
}

/// [`grouped_gradients`] over groups of `group` whole images: each is handed its images of `x`,
/// their output gradient in `grad` and, when `input_gradient`, its share of the input gradient.
pub(super) fn image_group_gradients<S>(
    (x, grad): (&[f32], &[f32]),
    g: &ConvGeometry,
    group: usize,
    input_gradient: bool,
    scratch: impl Fn() -> S + Sync + Send,
    per_group: impl Fn(&mut S, (&[f32], &[f32]), Option<&mut [f32]>) -> (Vec<f32>, Vec<f32>)
    + Sync
    + Send,
) -> ConvGradients {
    let input_len = g.input_len();
    let groups = x
        .par_chunks(group * input_len)
        .zip(grad.par_chunks(group * g.output_len()));
    let dx = input_gradient.then_some((g.batch * input_len, group * input_len));
    grouped_gradients(groups, g, dx, scratch, per_group)
}

/// Runs `per_group(scratch, group, dx)` on rayon's pool for each item of `groups` (what one group
/// of images reads) and sums the groups' (weight, bias) gradients in batch order (see
/// [`add_gradients`]). `input_gradient` is `(values, per group)`: the input gradient is allocated
/// (zeroed), and each group handed its share, only when it is asked for: freed memory the process
/// keeps is not fresh zero pages, so a zeroed buffer costs a pass over it.
pub(super) fn grouped_gradients<S, T: Send>(
    groups: impl IndexedParallelIterator<Item = T>,
    g: &ConvGeometry,
    input_gradient: Option<(usize, usize)>,
    scratch: impl Fn() -> S + Sync + Send,
    per_group: impl Fn(&mut S, T, Option<&mut [f32]>) -> (Vec<f32>, Vec<f32>) + Sync + Send,
) -> ConvGradients {
    let mut dx = input_gradient.map(|(values, _)| vec![0.0; values]);
    let partials: Vec<(Vec<f32>, Vec<f32>)> = match (&mut dx, input_gradient) {
        (Some(dx), Some((_, per_group_values))) => groups
            .zip(dx.par_chunks_mut(per_group_values))
            .map_init(&scratch, |s, (group, dx)| per_group(s, group, Some(dx)))
            .collect(),
        _ => groups
            .map_init(&scratch, |s, group| per_group(s, group, None))
            .collect(),
    };
    let (weight, bias) = partials.into_iter().fold(
        (
            vec![0.0; g.out_channels * g.taps()],
            vec![0.0; g.out_channels],
        ),
        add_gradients,
    );
    ConvGradients {
        input: dx,
        weight,
        bias,
    }
}

/// Adds the three horizontal taps `k` of one kernel row to an output row: `row[x] += k0·src[x−1]
/// + k1·src[x] + k2·src[x+1]`, zero outside `src` (padding 1).
#[inline(always)]
fn add_row_taps(row: &mut [f32], src: &[f32], k: &[f32]) {
    let w = row.len();
    if w == 1 {
        row[0] += k[1] * src[0];
        return;
    }
    row[0] += k[1] * src[0] + k[2] * src[1];
    row[w - 1] += k[0] * src[w - 2] + k[1] * src[w - 1];
    let interior = row[1..w - 1].iter_mut();
    for (((r, a), b), c) in interior
        .zip(&src[..w - 2])
        .zip(&src[1..w - 1])
        .zip(&src[2..])
    {
        *r += k[0] * a + k[1] * b + k[2] * c;
    }
}

/// The sum of `values` in sixteen running lanes (vectorised, where a plain `iter().sum()` adds one
/// value at a time), in a fixed order.
pub(super) fn sum(values: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 16];
    let chunks = values.chunks_exact(16);
    let tail: f32 = chunks.remainder().iter().sum();
    for chunk in chunks {
        for lane in 0..16 {
            lanes[lane] += chunk[lane];
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// `Σ (a − b)²` in sixteen running lanes, in a fixed order (see [`sum`]).
fn squared_distance(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 16];
    let (a_chunks, b_chunks) = (a.chunks_exact(16), b.chunks_exact(16));
    let tail: f32 = a_chunks
        .remainder()
        .iter()
        .zip(b_chunks.remainder())
        .map(|(x, y)| (x - y) * (x - y))
        .sum();
    for (x, y) in a_chunks.zip(b_chunks) {
        for lane in 0..16 {
            let d = x[lane] - y[lane];
            lanes[lane] += d * d;
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// Sums of squared errors per image of `output` `[N, len]` against its `N` target rows (which may
/// lie in different buffers), for images of `channels` planes. With `e` the error and `ē` its
/// mean over the channels at a pixel, each pixel's chroma counts `chroma_weight` times:
/// `sse[i] = Σ_p C·ē_p² + w·Σ_c (e_pc − ē_p)²`, which at weight 1 is the plain
/// `Σ_j (output[i][j] − targets[i][j])²`, computed as that.
pub fn sse_forward(
    output: &[f32],
    targets: &[&[f32]],
    channels: usize,
    chroma_weight: f32,
) -> Vec<f32> {
    let len = output.len() / targets.len().max(1);
    output
        .par_chunks(len)
        .zip(targets.par_iter())
        .map(|(output, target)| {
            if chroma_weight == 1.0 {
                return squared_distance(output, target);
            }
            let (errors, mean) = channel_errors(output, target, channels);
            let chroma: f32 = errors
                .chunks(len / channels)
                .map(|e| squared_distance(e, &mean))
                .sum();
            channels as f32 * dot(&mean, &mean) + chroma_weight * chroma
        })
        .collect()
}

/// One image's errors `output − target` and their mean over the `channels` planes per pixel.
fn channel_errors(output: &[f32], target: &[f32], channels: usize) -> (Vec<f32>, Vec<f32>) {
    let plane = output.len() / channels;
    let errors: Vec<f32> = output.iter().zip(target).map(|(o, t)| o - t).collect();
    let mut mean = vec![0.0f32; plane];
    for e in errors.chunks(plane) {
        for (m, e) in mean.iter_mut().zip(e) {
            *m += e;
        }
    }
    let inverse = 1.0 / channels as f32;
    mean.iter_mut().for_each(|m| *m *= inverse);
    (errors, mean)
}

multiversion! {
    /// One image's gradient of its squared error: `dst = scale · (output − target)`.
    fn scaled_difference(output: &[f32], target: &[f32], scale: f32, dst: &mut [f32]) => scaled_difference_kernel
}

#[inline(always)]
fn scaled_difference_kernel(output: &[f32], target: &[f32], scale: f32, dst: &mut [f32]) {
    for ((d, o), t) in dst.iter_mut().zip(output).zip(target) {
        *d = scale * (o - t);
    }
}

/// The gradient of [`sse_forward`] for `output` given the gradient `grad` `[N]` of the sums:
/// `2 · ((1 − w)·ē_p + w·e_pc) · grad[i]`, at weight 1 the plain `2 · (output[i] − targets[i]) ·
/// grad[i]`.
pub fn sse_backward(
    output: &[f32],
    targets: &[&[f32]],
    grad: &[f32],
    channels: usize,
    chroma_weight: f32,
) -> Vec<f32> {
    let len = output.len() / targets.len().max(1);
    let mut gradient = vec![0.0; output.len()];
    gradient
        .par_chunks_mut(len)
        .zip(output.par_chunks(len))
        .zip(targets.par_iter().zip(grad))
        .for_each(|((dst, output), (target, g))| {
            let scale = 2.0 * g;
            if chroma_weight == 1.0 {
                return scaled_difference(output, target, scale, dst);
            }
            let (errors, mean) = channel_errors(output, target, channels);
            let plane = len / channels;
            for (dst, errors) in dst.chunks_mut(plane).zip(errors.chunks(plane)) {
                for ((d, e), m) in dst.iter_mut().zip(errors).zip(&mean) {
                    *d = scale * ((1.0 - chroma_weight) * m + chroma_weight * e);
                }
            }
        });
    gradient
}

/// The SSIM window of docs/design.md (`crate::eval::metrics`) in `f32`: its Gaussian taps.
fn ssim_taps() -> Vec<f32> {
    crate::eval::metrics::gaussian_taps()
        .iter()
        .map(|&t| t as f32)
        .collect()
}

multiversion! {
    /// `out` `[(H − k + 1) × (W − k + 1)]`: the `H × W` `plane` weighted by the separable window
    /// `taps` (`k` of them) at every position where the window fits inside it, through the scratch
    /// `rows` `[H × (W − k + 1)]` (the rows filtered first).
    fn window_means(plane: &[f32], width: usize, taps: &[f32], rows: &mut [f32], out: &mut [f32]) => window_means_kernel
}

#[inline(always)]
fn window_means_kernel(
    plane: &[f32],
    width: usize,
    taps: &[f32],
    rows: &mut [f32],
    out: &mut [f32],
) {
    let inner = width + 1 - taps.len();
    for (line, row) in plane.chunks(width).zip(rows.chunks_mut(inner)) {
        row.fill(0.0);
        for (k, &t) in taps.iter().enumerate() {
            add_scaled(row, t, &line[k..k + inner]);
        }
    }
    for (y, means) in out.chunks_mut(inner).enumerate() {
        means.fill(0.0);
        for (k, &t) in taps.iter().enumerate() {
            add_scaled(means, t, &rows[(y + k) * inner..(y + k + 1) * inner]);
        }
    }
}

multiversion! {
    /// The adjoint of [`window_means`]: `out` `[H × W]` receives, at each pixel, the sum over the
    /// windows covering it of `map`'s value there times the pixel's weight in that window.
    fn window_means_adjoint(map: &[f32], width: usize, taps: &[f32], rows: &mut [f32], out: &mut [f32]) => window_means_adjoint_kernel
}

#[inline(always)]
fn window_means_adjoint_kernel(
    map: &[f32],
    width: usize,
    taps: &[f32],
    rows: &mut [f32],
    out: &mut [f32],
) {
    let inner = width + 1 - taps.len();
    rows.fill(0.0);
    for (y, values) in map.chunks(inner).enumerate() {
        for (k, &t) in taps.iter().enumerate() {
            add_scaled(&mut rows[(y + k) * inner..(y + k + 1) * inner], t, values);
        }
    }
    for (line, row) in out.chunks_mut(width).zip(rows.chunks(inner)) {
        line.fill(0.0);
        for (k, &t) in taps.iter().enumerate() {
            add_scaled(&mut line[k..k + inner], t, row);
        }
    }
}

/// `dst += t · src`, element by element, over the shorter of the two (inlined into the caller's
/// target features).
#[inline(always)]
fn add_scaled(dst: &mut [f32], t: f32, src: &[f32]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d += t * s;
    }
}

/// The windowed statistics of one pair of planes (`a` the target, `b` the output) that SSIM is
/// built from, one value per window position.
struct WindowStatistics {
    mean_a: Vec<f32>,
    mean_b: Vec<f32>,
    var_a: Vec<f32>,
    var_b: Vec<f32>,
    cov: Vec<f32>,
}

impl WindowStatistics {
    fn of(a: &[f32], b: &[f32], width: usize, taps: &[f32]) -> Self {
        let inner = width + 1 - taps.len();
        let windows = (a.len() / width + 1 - taps.len()) * inner;
        let mut rows = vec![0.0; a.len() / width * inner];
        let mut means = |plane: &[f32]| {
            let mut out = vec![0.0; windows];
            window_means(plane, width, taps, &mut rows, &mut out);
            out
        };
        let products = |f: fn(f32, f32) -> f32| -> Vec<f32> {
            a.iter().zip(b).map(|(&p, &q)| f(p, q)).collect()
        };
        let (mean_a, mean_b) = (means(a), means(b));
        // Second moments, then the (population) variances and covariance.
        let mut var_a = means(&products(|p, _| p * p));
        let mut var_b = means(&products(|_, q| q * q));
        let mut cov = means(&products(|p, q| p * q));
        for i in 0..windows {
            var_a[i] -= mean_a[i] * mean_a[i];
            var_b[i] -= mean_b[i] * mean_b[i];
            cov[i] -= mean_a[i] * mean_b[i];
        }
        Self {
            mean_a,
            mean_b,
            var_a,
            var_b,
            cov,
        }
    }

    /// The four factors of window `i`'s SSIM `(l1 · c1) / (l2 · c2)`: `2μaμb + C1`,
    /// `2σab + C2`, `μa² + μb² + C1` and `σa² + σb² + C2`.
    fn factors(&self, i: usize) -> [f32; 4] {
        let (c1, c2) = (
            crate::eval::metrics::C1 as f32,
            crate::eval::metrics::C2 as f32,
        );
        let (ma, mb) = (self.mean_a[i], self.mean_b[i]);
        [
            2.0 * ma * mb + c1,
            2.0 * self.cov[i] + c2,
            ma * ma + mb * mb + c1,
            self.var_a[i] + self.var_b[i] + c2,
        ]
    }

    /// Window `i`'s SSIM `S = (l1 · c1) / (l2 · c2)` differentiated by the window means of the
    /// output `b`, of `b²` and of `ab` (the target `a` fixed):
    /// `∂S/∂μb = 2μa (c1 − l1) / (l2 c2) + 2μb S (1/c2 − 1/l2)`, `∂S/∂E[b²] = −S/c2` and
    /// `∂S/∂E[ab] = 2 l1 / (l2 c2)`. Only `l2`
    /// (at least `C1`) and `c2` (at least `C2`) divide: `l1` and `c1` cross zero wherever an
    /// output's window mean or a covariance turns negative enough, and a gradient written as
    /// `S · ∂ln S`, which divides by them, is infinite there (it made a fine-tune's every
    /// gradient infinite at its 1,071st step).
    fn partials(&self, i: usize) -> [f32; 3] {
        let [l1, c1, l2, c2] = self.factors(i);
        let (ma, mb) = (self.mean_a[i], self.mean_b[i]);
        let denominator = l2 * c2;
        let s = (l1 * c1) / denominator;
        [
            2.0 * ma * (c1 - l1) / denominator + 2.0 * mb * s * (1.0 / c2 - 1.0 / l2),
            -s / c2,
            2.0 * l1 / denominator,
        ]
    }

    /// The mean SSIM over the windows.
    fn ssim(&self) -> f64 {
        let total: f64 = (0..self.mean_a.len())
            .map(|i| {
                let [l1, c1, l2, c2] = self.factors(i);
                f64::from((l1 * c1) / (l2 * c2))
            })
            .sum();
        total / self.mean_a.len() as f64
    }
}

/// Per-image SSIM of `output` `[N, channels, H, W]` against its `N` target rows, as
/// docs/design.md defines it (`crate::eval::metrics::ssim`: the 11×11 Gaussian window over every
/// position where it fits, averaged over positions and channels), in `f32` arithmetic.
pub fn ssim_forward(output: &[f32], targets: &[&[f32]], channels: usize, width: usize) -> Vec<f32> {
    let len = output.len() / targets.len().max(1);
    let taps = ssim_taps();
    output
        .par_chunks(len)
        .zip(targets.par_iter())
        .map(|(output, target)| {
            let plane = len / channels;
            let total: f64 = output
                .chunks(plane)
                .zip(target.chunks(plane))
                .map(|(b, a)| WindowStatistics::of(a, b, width, &taps).ssim())
                .sum();
            (total / channels as f64) as f32
        })
        .collect()
}

/// The gradient of [`ssim_forward`] for `output` given the gradient `grad` `[N]` of the SSIMs.
/// With `μ`, `E[b²]` and `E[ab]` the window means of `b`, `b²` and `ab`, each window's SSIM
/// has the partial derivatives of `WindowStatistics::partials`; the window means' adjoint
/// carries each back to the pixels, where `∂E[b²]/∂b = 2b` and `∂E[ab]/∂b = a` weigh them.
pub fn ssim_backward(
    output: &[f32],
    targets: &[&[f32]],
    grad: &[f32],
    channels: usize,
    width: usize,
) -> Vec<f32> {
    let len = output.len() / targets.len().max(1);
    let taps = ssim_taps();
    let mut gradient = vec![0.0; output.len()];
    gradient
        .par_chunks_mut(len)
        .zip(output.par_chunks(len))
        .zip(targets.par_iter().zip(grad))
        .for_each(|((dst, output), (target, g))| {
            let plane = len / channels;
            let height = plane / width;
            let inner = width + 1 - taps.len();
            let mut rows = vec![0.0; height * inner];
            let mut spread = vec![0.0; plane];
            for ((dst, b), a) in dst
                .chunks_mut(plane)
                .zip(output.chunks(plane))
                .zip(target.chunks(plane))
            {
                let stats = WindowStatistics::of(a, b, width, &taps);
                let windows = stats.mean_a.len();
                // Each window's share of the image's SSIM, times the incoming gradient.
                let scale = g / (channels * windows) as f32;
                let (mut by_mean, mut by_square, mut by_product) =
                    (vec![0.0; windows], vec![0.0; windows], vec![0.0; windows]);
                for i in 0..windows {
                    let [mean, square, product] = stats.partials(i);
                    by_mean[i] = scale * mean;
                    by_square[i] = scale * square;
                    by_product[i] = scale * product;
                }
                window_means_adjoint(&by_mean, width, &taps, &mut rows, dst);
                window_means_adjoint(&by_square, width, &taps, &mut rows, &mut spread);
                for ((d, s), q) in dst.iter_mut().zip(&spread).zip(b) {
                    *d += 2.0 * q * s;
                }
                window_means_adjoint(&by_product, width, &taps, &mut rows, &mut spread);
                for ((d, s), p) in dst.iter_mut().zip(&spread).zip(a) {
                    *d += p * s;
                }
            }
        });
    gradient
}

/// The dot product of two equally long slices, in eight independent lanes so that it vectorises
/// (a single running sum would force one addition after another).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (a_chunks, b_chunks) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = a_chunks
        .remainder()
        .iter()
        .zip(b_chunks.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in a_chunks.zip(b_chunks) {
        for lane in 0..8 {
            lanes[lane] += x[lane] * y[lane];
        }
    }
    lanes.iter().sum::<f32>() + tail
}

multiversion! {
    /// One image of a stride-1 direct convolution: `out` `[out, H, W]` from `x` `[in, H, W]`.
    fn direct_image(
        x: &[f32],
        weight: &[f32],
        bias: Option<&[f32]>,
        g: &ConvGeometry,
        out: &mut [f32],
    ) => direct_image_kernel
}

#[inline(always)]
fn direct_image_kernel(
    x: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    g: &ConvGeometry,
    out: &mut [f32],
) {
    let (h, w, ci) = (g.height, g.width, g.in_channels);
    for (o, plane) in out.chunks_mut(h * w).enumerate() {
        for (y, row) in plane.chunks_mut(w).enumerate() {
            row.fill(bias.map_or(0.0, |b| b[o]));
            for c in 0..ci {
                for ky in 0..3 {
                    let iy = y + ky;
                    if iy == 0 || iy > h {
                        continue;
                    }
                    let src = &x[(c * h + iy - 1) * w..][..w];
                    add_row_taps(row, src, &weight[((o * ci + c) * 3 + ky) * 3..][..3]);
                }
            }
        }
    }
}

multiversion! {
    /// Adds one image's weight gradient of a stride-1 convolution to `dw` `[out, in, 3, 3]`.
    fn direct_weight_grad(x: &[f32], grad: &[f32], g: &ConvGeometry, dw: &mut [f32]) => direct_weight_grad_kernel
}

#[inline(always)]
fn direct_weight_grad_kernel(x: &[f32], grad: &[f32], g: &ConvGeometry, dw: &mut [f32]) {
    let (h, w, ci) = (g.height, g.width, g.in_channels);
    for (o, grad_plane) in grad.chunks(h * w).enumerate() {
        for c in 0..ci {
            let x_plane = &x[c * h * w..][..h * w];
            let taps = &mut dw[(o * ci + c) * 9..][..9];
            for (y, g_row) in grad_plane.chunks(w).enumerate() {
                for ky in 0..3 {
                    let iy = y + ky;
                    if iy == 0 || iy > h {
                        continue;
                    }
                    let x_row = &x_plane[(iy - 1) * w..][..w];
                    // Output x reads input x + kx − 1.
                    taps[ky * 3] += dot(&g_row[1..], &x_row[..w - 1]);
                    taps[ky * 3 + 1] += dot(g_row, x_row);
                    taps[ky * 3 + 2] += dot(&g_row[..w - 1], &x_row[1..]);
                }
            }
        }
    }
}

/// The kernel of a stride-1 convolution's input gradient: `[in, out, 3, 3]`, each 3×3 kernel
/// rotated by half a turn.
pub(super) fn flipped_transpose(weight: &[f32], g: &ConvGeometry) -> Vec<f32> {
    let (ci, co) = (g.in_channels, g.out_channels);
    let mut flipped = vec![0.0; weight.len()];
    for o in 0..co {
        for c in 0..ci {
            for tap in 0..9 {
                flipped[(c * co + o) * 9 + 8 - tap] = weight[(o * ci + c) * 9 + tap];
            }
        }
    }
    flipped
}

/// [`conv3x3_forward`] as a direct convolution, one image per task.
fn direct_forward(x: &[f32], weight: &[f32], bias: Option<&[f32]>, g: ConvGeometry) -> Vec<f32> {
    let mut out = vec![0.0; g.batch * g.output_len()];
    out.par_chunks_mut(g.output_len())
        .zip(x.par_chunks(g.input_len()))
        .for_each(|(out, x)| direct_image(x, weight, bias, &g, out));
    out
}

/// [`conv3x3_backward`] as direct convolutions: the input gradient is the forward kernel on the
/// output gradient with [`flipped_transpose`]d weights.
fn direct_backward(
    x: &[f32],
    weight: &[f32],
    grad: &[f32],
    g: ConvGeometry,
    input_gradient: bool,
) -> ConvGradients {
    let (co, taps, positions) = (g.out_channels, g.taps(), g.positions());
    let input = input_gradient
        .then(|| direct_forward(grad, &flipped_transpose(weight, &g), None, g.transposed()));
    let group = g.images_per_group();
    let (weight_grad, bias_grad) = x
        .par_chunks(group * g.input_len())
        .zip(grad.par_chunks(group * g.output_len()))
        .map(|(x, grad)| {
            let (mut dw, mut db) = (vec![0.0; co * taps], vec![0.0; co]);
            for (x, grad) in x.chunks(g.input_len()).zip(grad.chunks(g.output_len())) {
                direct_weight_grad(x, grad, &g, &mut dw);
                for (b, plane) in db.iter_mut().zip(grad.chunks(positions)) {
                    *b += sum(plane);
                }
            }
            (dw, db)
        })
        .collect::<Vec<_>>()
        .into_iter()
        .fold((vec![0.0; co * taps], vec![0.0; co]), add_gradients);
    ConvGradients {
        input,
        weight: weight_grad,
        bias: bias_grad,
    }
}

/// Sums two partial (weight, bias) gradients.
/// Adds one group's weight and bias gradients to the running sums. The groups are summed one after
/// another in batch order, never in a tree that rayon's work stealing shapes: float addition is not
/// associative, and a split that varied from run to run made training with one seed differ in the
/// fourth digit of its loss after a few steps.
pub(super) fn add_gradients(
    (mut dw, mut db): (Vec<f32>, Vec<f32>),
    (w, b): (Vec<f32>, Vec<f32>),
) -> (Vec<f32>, Vec<f32>) {
    dw.iter_mut().zip(&w).for_each(|(a, v)| *a += v);
    db.iter_mut().zip(&b).for_each(|(a, v)| *a += v);
    (dw, db)
}

multiversion! {
    /// LeakyReLU in place: negative values scaled by `slope`.
    pub fn leaky_relu(values: &mut [f32], slope: f32) => leaky_relu_kernel
}

#[inline(always)]
fn leaky_relu_kernel(values: &mut [f32], slope: f32) {
    for v in values {
        *v = if *v > 0.0 { *v } else { *v * slope };
    }
}

multiversion! {
    /// A plane of gradients `[H, W]` times the LeakyReLU's derivative (read off its `output`, as
    /// [`leaky_relu_backward`]; a slope of 1 copies), written into rows `pitch` apart (a padded
    /// plane's interior).
    pub(super) fn leaky_relu_backward_into(grad: &[f32], output: &[f32], w: usize, target: (&mut [f32], usize), slope: f32) => leaky_relu_backward_into_kernel
}

#[inline(always)]
fn leaky_relu_backward_into_kernel(
    grad: &[f32],
    output: &[f32],
    w: usize,
    (target, pitch): (&mut [f32], usize),
    slope: f32,
) {
    for (y, (grad, output)) in grad.chunks(w).zip(output.chunks(w)).enumerate() {
        let target = &mut target[y * pitch..][..w];
        for ((t, g), o) in target.iter_mut().zip(grad).zip(output) {
            *t = if *o > 0.0 { *g } else { *g * slope };
        }
    }
}

multiversion! {
    /// The LeakyReLU's derivative applied to a gradient in place, read off the activation's
    /// `output` (positive exactly where its input was, for a positive slope).
    pub fn leaky_relu_backward(grad: &mut [f32], output: &[f32], slope: f32) => leaky_relu_backward_kernel
}

#[inline(always)]
fn leaky_relu_backward_kernel(grad: &mut [f32], output: &[f32], slope: f32) {
    for (g, y) in grad.iter_mut().zip(output) {
        *g = if *y > 0.0 { *g } else { *g * slope };
    }
}

/// One output sample of 1-D linear interpolation: the two input samples it blends and the weight
/// of the upper one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tap {
    /// Index of the lower input sample.
    pub lower: usize,
    /// Index of the upper input sample (equal to `lower` at the far edge).
    pub upper: usize,
    /// Weight of `upper`; `lower` gets `1 − weight`.
    pub weight: f32,
}

/// The taps of resizing `from` samples to `to` with half-pixel centres (PyTorch's
/// `align_corners = false`, edge samples repeated).
pub fn linear_taps(from: usize, to: usize) -> Vec<Tap> {
    let scale = from as f64 / to as f64;
    (0..to)
        .map(|i| {
            let source = ((i as f64 + 0.5) * scale - 0.5).max(0.0);
            let lower = (source.floor() as usize).min(from - 1);
            Tap {
                lower,
                upper: (lower + 1).min(from - 1),
                weight: (source - lower as f64) as f32,
            }
        })
        .collect()
}

/// Planes per rayon task when resizing: small planes are batched so a task is worth its cost.
fn planes_per_task(plane_len: usize) -> usize {
    TARGET_COLUMNS.div_ceil(plane_len).max(1)
}

multiversion! {
    /// One plane of [`resize_forward`]: `x` `[H, W]` → `widened` `[H, W']` → `out` `[H', W']`,
    /// output row `y` at `out[y·pitch..]` (`pitch` is `W'` for a plain plane, more for a padded
    /// one).
    pub(super) fn resize_plane(x: &[f32], w: usize, widened: &mut [f32], out: (&mut [f32], usize), rows: &[Tap], columns: &[Tap]) => resize_plane_kernel
}

#[inline(always)]
fn resize_plane_kernel(
    x: &[f32],
    w: usize,
    widened: &mut [f32],
    (out, pitch): (&mut [f32], usize),
    rows: &[Tap],
    columns: &[Tap],
) {
    let ow = columns.len();
    for (source, target) in x.chunks(w).zip(widened.chunks_mut(ow)) {
        widen_row(source, target, columns);
    }
    for (y, tap) in rows.iter().enumerate() {
        let target = &mut out[y * pitch..][..ow];
        let lower = &widened[tap.lower * ow..][..ow];
        let upper = &widened[tap.upper * ow..][..ow];
        for ((t, a), b) in target.iter_mut().zip(lower).zip(upper) {
            *t = a + tap.weight * (b - a);
        }
    }
}

multiversion! {
    /// One plane of [`resize_backward`]: `grad` `[H', W']` (row `y` at `grad[y·pitch..]`) →
    /// `widened` `[H, W']` (zeroed) → added onto `dx` `[H, W]`.
    pub(super) fn resize_plane_adjoint(grad: (&[f32], usize), widened: &mut [f32], dx: &mut [f32], w: usize, rows: &[Tap], columns: &[Tap]) => resize_plane_adjoint_kernel
}

#[inline(always)]
fn resize_plane_adjoint_kernel(
    (grad, pitch): (&[f32], usize),
    widened: &mut [f32],
    dx: &mut [f32],
    w: usize,
    rows: &[Tap],
    columns: &[Tap],
) {
    let ow = columns.len();
    for (y, tap) in rows.iter().enumerate() {
        let source = &grad[y * pitch..][..ow];
        let lower_weight = 1.0 - tap.weight;
        for (t, g) in widened[tap.lower * ow..][..ow].iter_mut().zip(source) {
            *t += lower_weight * g;
        }
        for (t, g) in widened[tap.upper * ow..][..ow].iter_mut().zip(source) {
            *t += tap.weight * g;
        }
    }
    for (source, target) in widened.chunks(ow).zip(dx.chunks_mut(w)) {
        add_widened_row_adjoint(source, target, columns);
    }
}

/// One row of a resize along its width: `target[j]` blends the two samples of `source` that tap
/// `j` reads. Doubling (the decoder's 2→4, 4→8, 15→30, 30→60, 60→120) has fixed taps, 0.25 and
/// 0.75 of the neighbours on either side, and runs as one vectorised pass instead of a gather per
/// sample, each computed with the generic blend's own expression (bit for bit).
#[inline(always)]
fn widen_row(source: &[f32], target: &mut [f32], columns: &[Tap]) {
    let n = source.len();
    if target.len() != 2 * n || n < 2 {
        for (t, tap) in target.iter_mut().zip(columns) {
            *t = source[tap.lower] + tap.weight * (source[tap.upper] - source[tap.lower]);
        }
        return;
    }
    target[0] = source[0];
    target[1] = source[0] + 0.25 * (source[1] - source[0]);
    let neighbours = source[..n - 2]
        .iter()
        .zip(&source[1..n - 1])
        .zip(&source[2..]);
    for (pair, ((a, b), c)) in target[2..2 * n - 2].chunks_exact_mut(2).zip(neighbours) {
        pair[0] = a + 0.75 * (b - a);
        pair[1] = b + 0.25 * (c - b);
    }
    target[2 * n - 2] = source[n - 2] + 0.75 * (source[n - 1] - source[n - 2]);
    target[2 * n - 1] = source[n - 1];
}

/// The adjoint of [`widen_row`]: adds onto `target` each input sample's share of the gradient
/// `source` of the widened row (doubling gathers each sample's four outputs in one pass).
#[inline(always)]
fn add_widened_row_adjoint(source: &[f32], target: &mut [f32], columns: &[Tap]) {
    let n = target.len();
    if source.len() != 2 * n || n < 2 {
        for (g, tap) in source.iter().zip(columns) {
            target[tap.lower] += (1.0 - tap.weight) * g;
            target[tap.upper] += tap.weight * g;
        }
        return;
    }
    target[0] += source[0] + 0.75 * source[1] + 0.25 * source[2];
    // Interior sample i is read by outputs 2i − 1 (0.25), 2i, 2i + 1 (0.75) and 2i + 2 (0.25).
    let before = source[1..2 * n - 3].chunks_exact(2);
    let after = source[3..2 * n - 1].chunks_exact(2);
    for (t, (p, q)) in target[1..n - 1].iter_mut().zip(before.zip(after)) {
        *t += 0.25 * p[0] + 0.75 * p[1] + 0.75 * q[0] + 0.25 * q[1];
    }
    target[n - 1] += 0.25 * source[2 * n - 3] + 0.75 * source[2 * n - 2] + source[2 * n - 1];
}

/// Bilinear resizing of `planes` planes of `from` `[H, W]` to `to` `[H', W']`: rows first
/// (into a `[H, W']` buffer), then columns.
pub fn resize_forward(x: &[f32], from: [usize; 2], to: [usize; 2]) -> Vec<f32> {
    let ([h, w], [oh, ow]) = (from, to);
    let (rows, columns) = (linear_taps(h, oh), linear_taps(w, ow));
    let mut out = vec![0.0; x.len() / (h * w) * oh * ow];
    out.par_chunks_mut(oh * ow)
        .zip(x.par_chunks(h * w))
        .with_min_len(planes_per_task(oh * ow))
        .for_each_init(Vec::new, |widened: &mut Vec<f32>, (out, x)| {
            widened.resize(h * ow, 0.0);
            resize_plane(x, w, widened, (out, ow), &rows, &columns);
        });
    out
}

/// The adjoint of [`resize_forward`]: the gradient `[planes, H, W]` of its input given the
/// gradient `grad` `[planes, H', W']` of its output.
pub fn resize_backward(grad: &[f32], from: [usize; 2], to: [usize; 2]) -> Vec<f32> {
    let ([h, w], [oh, ow]) = (from, to);
    let (rows, columns) = (linear_taps(h, oh), linear_taps(w, ow));
    let mut dx = vec![0.0; grad.len() / (oh * ow) * h * w];
    dx.par_chunks_mut(h * w)
        .zip(grad.par_chunks(oh * ow))
        .with_min_len(planes_per_task(oh * ow))
        .for_each_init(Vec::new, |widened: &mut Vec<f32>, (dx, grad)| {
            widened.clear();
            widened.resize(h * ow, 0.0);
            resize_plane_adjoint((grad, ow), widened, dx, w, &rows, &columns);
        });
    dx
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// A window whose luminance factor `l1` and structure factor `c1` are exactly zero (an
    /// output mean of `−C1 / 2μa`, a covariance of `−C2 / 2`: both occur in training, where the
    /// decoder's outputs are unbounded) has finite partial derivatives, the quotient rule's, and
    /// so has a generic window; the gradient in the form `S · ∂ln S` was `0 · ∞` there.
    #[test]
    fn ssim_partials_are_the_quotient_rule_s_where_l1_and_c1_vanish() {
        let (k1, k2) = (crate::eval::metrics::C1, crate::eval::metrics::C2);
        // S of one window from the target's mean and second moment and the output's statistics.
        let (mean_a, square_a) = (0.5f64, 0.26f64);
        let ssim = |mean_b: f64, square_b: f64, product: f64| {
            let (var_a, var_b) = (square_a - mean_a * mean_a, square_b - mean_b * mean_b);
            let cov = product - mean_a * mean_b;
            ((2.0 * mean_a * mean_b + k1) * (2.0 * cov + k2))
                / ((mean_a * mean_a + mean_b * mean_b + k1) * (var_a + var_b + k2))
        };
        // l1 = 2 · 0.5 · μb + C1 and c1 = 2σab + C2, exactly zero in f32 at these values.
        let (zero_l1, zero_c1) = (-(k1 as f32), -(k2 as f32) / 2.0);
        for (mean_b, cov, vanishing) in [
            (zero_l1, 0.003f32, [true, false]),
            (0.2, zero_c1, [false, true]),
            (zero_l1, zero_c1, [true, true]),
            (0.3, 0.004, [false, false]),
        ] {
            let stats = WindowStatistics {
                mean_a: vec![mean_a as f32],
                mean_b: vec![mean_b],
                var_a: vec![(square_a - mean_a * mean_a) as f32],
                var_b: vec![0.02],
                cov: vec![cov],
            };
            let [l1, c1, ..] = stats.factors(0);
            assert_eq!([l1 == 0.0, c1 == 0.0], vanishing, "l1 {l1}, c1 {c1}");
            let partials = stats.partials(0);
            let (mb, square_b) = (f64::from(mean_b), 0.02 + f64::from(mean_b).powi(2));
            let product = f64::from(cov) + mean_a * mb;
            let h = 1e-6;
            let expected = [
                (ssim(mb + h, square_b, product) - ssim(mb - h, square_b, product)) / (2.0 * h),
                (ssim(mb, square_b + h, product) - ssim(mb, square_b - h, product)) / (2.0 * h),
                (ssim(mb, square_b, product + h) - ssim(mb, square_b, product - h)) / (2.0 * h),
            ];
            for (got, want) in partials.iter().zip(expected) {
                assert!(got.is_finite(), "{partials:?} at μb {mean_b}, σab {cov}");
                assert!(
                    (f64::from(*got) - want).abs() <= 1e-3 * want.abs().max(1.0),
                    "{partials:?} against {expected:?} at μb {mean_b}, σab {cov}"
                );
            }
        }
    }

    /// On a CPU with AVX-512, the tests above run the kernels' AVX-512 copies; this one runs them
    /// again in a child process told to take the AVX2 copies, so both instruction sets are checked
    /// against the definitions.
    #[test]
    fn the_avx2_and_portable_paths_pass_the_same_tests() {
        // Every kernel test again in a child process on each slower path this CPU can take: the
        // AVX2 copies and products (on an AVX-512 CPU), and the `gemm` crate with im2col only.
        #[cfg(target_arch = "x86_64")]
        let has_avx512 = std::arch::is_x86_feature_detected!("avx512f");
        #[cfg(not(target_arch = "x86_64"))]
        let has_avx512 = false;
        let mut paths = Vec::new();
        if has_avx512 && !avx512_disabled() {
            paths.push("SHAPEPOSE_NO_AVX512");
        }
        if products().is_some() {
            paths.push("SHAPEPOSE_PORTABLE_PRODUCTS");
        }
        for variable in paths {
            let out = std::process::Command::new(std::env::current_exe().unwrap())
                .args(["--test-threads", "1", "model::kernels::"])
                .args(["--skip", "the_avx2_and_portable_paths_pass_the_same_tests"])
                .env(variable, "1")
                .output()
                .unwrap();
            let stdout = String::from_utf8_lossy(&out.stdout);
            assert!(out.status.success(), "with {variable}:\n{stdout}");
            assert!(
                stdout.contains("convolution_gradients_are_the_adjoint_of_the_forward_pass ... ok"),
                "{stdout}"
            );
        }
    }

    /// Direct six-loop convolution, the definition the fast kernel must agree with.
    fn reference_conv(x: &[f32], weight: &[f32], bias: &[f32], g: &ConvGeometry) -> Vec<f32> {
        let (oh, ow) = (g.out_height(), g.out_width());
        let mut out = vec![0.0; g.batch * g.out_channels * oh * ow];
        for n in 0..g.batch {
            for o in 0..g.out_channels {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let mut sum = bias[o] as f64;
                        for c in 0..g.in_channels {
                            for ky in 0..3 {
                                for kx in 0..3 {
                                    let (iy, ix) = (oy * g.stride + ky, ox * g.stride + kx);
                                    if iy == 0 || ix == 0 || iy > g.height || ix > g.width {
                                        continue;
                                    }
                                    let xi = ((n * g.in_channels + c) * g.height + iy - 1)
                                        * g.width
                                        + ix
                                        - 1;
                                    let wi = ((o * g.in_channels + c) * 3 + ky) * 3 + kx;
                                    sum += x[xi] as f64 * weight[wi] as f64;
                                }
                            }
                        }
                        out[((n * g.out_channels + o) * oh + oy) * ow + ox] = sum as f32;
                    }
                }
            }
        }
        out
    }

    /// `len` deterministic values in [−1, 1] from `seed`.
    pub(in crate::model::kernels) fn values(len: usize, seed: u32) -> Vec<f32> {
        (0..len)
            .map(|i| {
                let v = (i as u32)
                    .wrapping_mul(2_654_435_761)
                    .wrapping_add(seed * 97)
                    >> 8;
                (v % 2001) as f32 / 1000.0 - 1.0
            })
            .collect()
    }

    fn geometries() -> Vec<ConvGeometry> {
        let g = |batch, in_channels, height, width, out_channels, stride| ConvGeometry {
            batch,
            in_channels,
            height,
            width,
            out_channels,
            stride,
        };
        vec![
            g(3, 3, 12, 12, 4, 2),
            g(2, 4, 15, 15, 3, 1),
            g(5, 8, 15, 15, 16, 2),
            g(4, 16, 4, 4, 8, 1),
            g(1, 2, 7, 5, 3, 2),
            g(9, 6, 2, 2, 5, 2),
            // Stride 2 onto 4×4 outputs from a non-square input: gathered im2col rows.
            g(2, 5, 8, 7, 6, 2),
            g(2, 16, 6, 6, 12, 1),
            g(3, 2, 1, 4, 3, 1),
            // Wide enough for the implicit GEMM on AVX-512: not square, seven output channels (a
            // full panel of six and one more), nine input channels (dot tiles with tails).
            g(2, 9, 12, 14, 7, 1),
            // Implicit GEMM on stacks of three and two images.
            g(5, 3, 8, 9, 4, 1),
        ]
    }

    /// `ours` equals `expected` to 1e-4 of its largest magnitude.
    pub(in crate::model::kernels) fn assert_close(ours: &[f32], expected: &[f32], what: &str) {
        assert_eq!(ours.len(), expected.len(), "{what}: length");
        let scale = expected.iter().fold(1.0f32, |m, v| m.max(v.abs()));
        for (i, (a, b)) in ours.iter().zip(expected).enumerate() {
            assert!((a - b).abs() <= 1e-4 * scale, "{what}[{i}]: {a} vs {b}");
        }
    }

    type Forward = fn(&[f32], &[f32], &[f32], ConvGeometry) -> Vec<f32>;
    type BackwardFn = fn(&[f32], &[f32], &[f32], ConvGeometry, bool) -> ConvGradients;

    /// Both implementations of every geometry they cover (direct convolution: stride 1 only).
    fn implementations() -> Vec<(ConvGeometry, &'static str, Forward, BackwardFn)> {
        let mut cases = Vec::new();
        for g in geometries() {
            cases.push((
                g,
                "gemm",
                gemm_forward as Forward,
                gemm_backward as BackwardFn,
            ));
            if g.stride == 1 {
                let forward: Forward = |x, w, b, g| direct_forward(x, w, Some(b), g);
                cases.push((g, "direct", forward, direct_backward as BackwardFn));
            }
        }
        cases
    }

    #[test]
    fn convolution_matches_the_direct_definition() {
        for (g, name, forward, _) in implementations() {
            let x = values(g.batch * g.input_len(), 1);
            let w = values(g.out_channels * g.taps(), 2);
            let b = values(g.out_channels, 3);
            let ours = forward(&x, &w, &b, g);
            assert_close(
                &ours,
                &reference_conv(&x, &w, &b, &g),
                &format!("{name} {g:?}"),
            );
        }
        // The public entry picks one of them for each layer shape.
        let layer = |in_channels, out_channels| ConvGeometry {
            batch: 1,
            in_channels,
            height: 8,
            width: 8,
            out_channels,
            stride: 1,
        };
        assert!(
            runs_direct(&layer(4, 3)) && runs_direct(&layer(8, 4)) && !runs_direct(&layer(16, 8))
        );
        // With hand-written products (AVX2 or AVX-512), layers 8 or more wide (the test cases
        // 15×15, 12×14 and 8×9 above) run as implicit GEMMs; narrower ones (4×4, 6×6) and other
        // CPUs keep the paths above.
        assert_eq!(runs_implicit(&layer(4, 3)), products().is_some());
        let narrow = ConvGeometry {
            width: 6,
            ..layer(16, 12)
        };
        assert!(!runs_implicit(&narrow));
    }

    /// The backward pass is checked as an adjoint: for random `r`, `⟨r, conv(x)⟩` is linear in
    /// `x`, `w` and the bias, so each gradient must equal the change of that product along a basis
    /// direction, which the direct convolution computes exactly.
    #[test]
    fn convolution_gradients_are_the_adjoint_of_the_forward_pass() {
        for (g, name, _, backward) in implementations() {
            let x = values(g.batch * g.input_len(), 4);
            let w = values(g.out_channels * g.taps(), 5);
            let r = values(g.batch * g.output_len(), 7);
            let grads = backward(&x, &w, &r, g, true);
            let g_name = format!("{name} {g:?}");
            let dot = |y: &[f32]| {
                y.iter()
                    .zip(&r)
                    .map(|(a, b)| *a as f64 * *b as f64)
                    .sum::<f64>()
            };
            let zero_bias = vec![0.0; g.out_channels];
            // d⟨r, conv⟩/dw[i] = ⟨r, conv(x; e_i, 0)⟩, and likewise for x and b.
            let weight: Vec<f32> = (0..w.len())
                .map(|i| {
                    let mut e = vec![0.0; w.len()];
                    e[i] = 1.0;
                    dot(&reference_conv(&x, &e, &zero_bias, &g)) as f32
                })
                .collect();
            assert_close(&grads.weight, &weight, &format!("weight {g_name}"));
            let input: Vec<f32> = (0..x.len())
                .map(|i| {
                    let mut e = vec![0.0; x.len()];
                    e[i] = 1.0;
                    dot(&reference_conv(&e, &w, &zero_bias, &g)) as f32
                })
                .collect();
            assert_close(
                grads.input.as_deref().unwrap(),
                &input,
                &format!("input {g_name}"),
            );
            let positions = g.positions();
            let bias: Vec<f32> = (0..g.out_channels)
                .map(|o| {
                    (0..g.batch)
                        .flat_map(|n| r[(n * g.out_channels + o) * positions..][..positions].iter())
                        .sum()
                })
                .collect();
            assert_close(&grads.bias, &bias, &format!("bias {g_name}"));
            assert!(backward(&x, &w, &r, g, false).input.is_none());
        }
    }

    /// A batch split into many groups of images (more than one per thread) must give what the
    /// images give one at a time: the input gradient image by image and the sum of the weight and
    /// bias gradients. (Scratch space one group leaves dirty for the next shows only when rayon
    /// hands a thread several groups, which it does not always do at this size; the training
    /// test `the_same_seed_gives_the_same_curve_bit_for_bit` caught such a bug at batch 32.)
    /// Doubling a row (fixed taps, one vectorised pass) gives the generic blend of its taps bit
    /// for bit, and its adjoint the generic scatter, for the decoder's widths and the smallest.
    #[test]
    fn doubling_a_row_is_the_generic_resize() {
        for n in [2, 3, 4, 15, 30, 60] {
            let (source, columns) = (values(n, 31), linear_taps(n, 2 * n));
            let mut doubled = vec![0.0; 2 * n];
            widen_row(&source, &mut doubled, &columns);
            for (j, (value, tap)) in doubled.iter().zip(&columns).enumerate() {
                let blend =
                    source[tap.lower] + tap.weight * (source[tap.upper] - source[tap.lower]);
                assert_eq!(*value, blend, "{n} → {}: sample {j}", 2 * n);
            }
            let grad = values(2 * n, 32);
            let mut ours = values(n, 33);
            let mut scattered = ours.clone();
            add_widened_row_adjoint(&grad, &mut ours, &columns);
            for (g, tap) in grad.iter().zip(&columns) {
                scattered[tap.lower] += (1.0 - tap.weight) * g;
                scattered[tap.upper] += tap.weight * g;
            }
            assert_close(&ours, &scattered, &format!("adjoint of {n} → {}", 2 * n));
        }
    }

    #[test]
    fn taps_blend_neighbours_with_convex_weights() {
        // 2 → 4 with half-pixel centres: sources −0.25 (clamped to 0), 0.25, 0.75, 1.25 (upper
        // clamped to the last sample).
        let taps = linear_taps(2, 4);
        let expected = [(0, 1, 0.0), (0, 1, 0.25), (0, 1, 0.75), (1, 1, 0.25)];
        for (tap, (lower, upper, weight)) in taps.iter().zip(expected) {
            assert_eq!((tap.lower, tap.upper), (lower, upper));
            assert!((tap.weight - weight).abs() < 1e-6);
        }
        assert!(
            linear_taps(15, 30)
                .iter()
                .all(|t| (0.0..1.0).contains(&t.weight))
        );
    }

    #[test]
    fn resizing_backward_is_the_adjoint_of_forward() {
        for (from, to) in [
            ([2, 2], [4, 4]),
            ([8, 8], [15, 15]),
            ([5, 3], [3, 7]),
            ([30, 30], [60, 60]),
        ] {
            let planes = 3;
            let x = values(planes * from[0] * from[1], 8);
            let r = values(planes * to[0] * to[1], 9);
            let dot = |a: &[f32], b: &[f32]| {
                a.iter()
                    .zip(b)
                    .map(|(a, b)| *a as f64 * *b as f64)
                    .sum::<f64>()
            };
            // ⟨r, resize(x)⟩ = ⟨resizeᵀ(r), x⟩ for a linear map and its adjoint.
            let lhs = dot(&r, &resize_forward(&x, from, to));
            let rhs = dot(&resize_backward(&r, from, to), &x);
            assert!(
                (lhs - rhs).abs() < 1e-3 * lhs.abs().max(1.0),
                "{from:?}→{to:?}: {lhs} vs {rhs}"
            );
        }
        // A constant plane stays constant, and its gradient sums the output's.
        let ones = resize_forward(&[1.0; 4 * 6], [4, 6], [9, 5]);
        assert!(ones.iter().all(|v| (v - 1.0).abs() < 1e-6));
        let back = resize_backward(&[1.0; 9 * 5], [4, 6], [9, 5]);
        assert!((back.iter().sum::<f32>() - 45.0).abs() < 1e-4);
    }
}
