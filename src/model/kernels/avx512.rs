//! Matrix products in AVX-512 for the convolution kernels of [`super::host`], on x86-64 CPUs that
//! have it (checked at run time by the caller).
//!
//! The `gemm` crate picks its widest kernels at run time too, but as this crate builds it (without
//! its `x86-v4` feature, which measured no faster) those stop at AVX2 + FMA: on the development
//! CPU it reached 45–50 GFLOP/s per core on the convolutions' products, where these reach 80–120.
//! They are the two shapes the convolutions need and nothing else:
//!
//! - [`product`]: `C = A · B` with `B`'s rows contiguous (the forward pass `W · col`, and the
//!   input gradient `Wᵀ · G`). `A` is packed into panels of up to [`ROWS`] rows; each step of the
//!   inner loop loads 64 columns of one row of `B` and adds them, times one broadcast entry of
//!   `A`, into 4 × rows accumulators held in registers.
//! - [`product_transposed`]: `C = A · Bᵀ` with both operands' rows contiguous (the weight
//!   gradient `G · colᵀ`, a sum over positions): 4 × 6 dot products at a time, sixteen positions
//!   per step, reduced at the end.
//!
//! Both add in one fixed order whatever the alignment or the thread, so results are reproducible
//! bit for bit (a resumed training run must follow the uninterrupted one exactly). Column and
//! position tails use masked loads and stores, so any size works.

use std::arch::x86_64::*;

use super::tiling::{Epilogue, at, dot_tiles, pack_panels, row_products};

/// Rows of `A` per panel of [`product`]: 6 × 4 accumulators, 4 loads of `B` and a broadcast
/// fill 29 of the 32 vector registers.
pub const ROWS: usize = 6;

/// Columns of `B` per strip of [`product`]: four 16-lane vectors.
const STRIP: usize = 64;

/// The mask of the first `n` of 16 lanes (`n` ≥ 16 gives all of them).
#[inline(always)]
fn lanes(n: usize) -> __mmask16 {
    if n >= 16 {
        0xFFFF
    } else {
        ((1u32 << n) - 1) as __mmask16
    }
}

row_products!("avx512f,avx512vl", "The CPU must have AVX-512 F and VL,");

/// The strips and panels of [`product`]: `panel(p)` points at the `A` values of rows
/// `p · ROWS ..`, packed ([`pack_panels`]) or in rows `a_rs` apart (see [`at`]).
#[inline(always)]
unsafe fn strips<const PACKED: bool>(
    (m, n): (usize, usize),
    panel: impl Fn(usize) -> *const f32,
    a_rs: usize,
    (b, b_rows): (&[f32], &[usize]),
    (c, c_rs): (&mut [f32], usize),
    epilogue: Epilogue,
) {
    for j in (0..n).step_by(STRIP) {
        let width = STRIP.min(n - j);
        let masks = [0, 16, 32, 48].map(|v| lanes(width.saturating_sub(v)));
        // SAFETY: `strips` is only inlined into functions with AVX-512 enabled, and the
        // epilogue's bias holds `n` values (caller's contract), of which the masks read the
        // strip's.
        let finish = unsafe { Finish::of(epilogue, j, masks) };
        for p in 0..m.div_ceil(ROWS) {
            let rows = ROWS.min(m - p * ROWS);
            // SAFETY: the strip's columns `j..j + width` and the panel's rows lie inside `B` and
            // `C` (caller's contract); masked lanes are neither read nor written.
            unsafe {
                let b = (b.as_ptr().add(j), b_rows);
                let c = (c.as_mut_ptr().add(p * ROWS * c_rs + j), c_rs);
                let a = (panel(p), a_rs);
                match rows {
                    6 => strip_kernel::<6, PACKED>(a, b, masks, finish, c),
                    5 => strip_kernel::<5, PACKED>(a, b, masks, finish, c),
                    4 => strip_kernel::<4, PACKED>(a, b, masks, finish, c),
                    3 => strip_kernel::<3, PACKED>(a, b, masks, finish, c),
                    2 => strip_kernel::<2, PACKED>(a, b, masks, finish, c),
                    _ => strip_kernel::<1, PACKED>(a, b, masks, finish, c),
                }
            }
        }
    }
}

/// An [`Epilogue`] in registers for one strip: the strip's 64 bias values and the slope.
#[derive(Clone, Copy)]
struct Finish {
    bias: Option<[__m512; 4]>,
    slope: Option<__m512>,
}

impl Finish {
    /// The epilogue of the strip whose first column is `j` (`masks` its lanes).
    ///
    /// # Safety
    /// The bias, if any, must hold the strip's unmasked columns.
    #[target_feature(enable = "avx512f,avx512vl")]
    unsafe fn of(epilogue: Epilogue, j: usize, masks: [__mmask16; 4]) -> Self {
        let bias = match epilogue.bias {
            // SAFETY: the unmasked lanes lie inside the bias (caller's contract).
            Some(bias) => unsafe {
                // `wrapping_add`: a narrow strip's masked vectors may start past the bias's end.
                let at = bias.as_ptr().wrapping_add(j);
                Some([
                    _mm512_maskz_loadu_ps(masks[0], at),
                    _mm512_maskz_loadu_ps(masks[1], at.wrapping_add(16)),
                    _mm512_maskz_loadu_ps(masks[2], at.wrapping_add(32)),
                    _mm512_maskz_loadu_ps(masks[3], at.wrapping_add(48)),
                ])
            },
            None => None,
        };
        let slope = epilogue.slope.map(|slope| _mm512_set1_ps(slope));
        Self { bias, slope }
    }

    /// Vector `v` of a row's sums, finished: plus the bias, then through the LeakyReLU (`x` where
    /// `x > 0`, else `slope · x`, as `host::leaky_relu`).
    #[target_feature(enable = "avx512f,avx512vl")]
    #[inline]
    fn apply(self, v: usize, mut x: __m512) -> __m512 {
        if let Some(bias) = self.bias {
            x = _mm512_add_ps(x, bias[v]);
        }
        if let Some(slope) = self.slope {
            let positive = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(x, _mm512_setzero_ps());
            x = _mm512_mask_blend_ps(positive, _mm512_mul_ps(x, slope), x);
        }
        x
    }
}

/// `R` rows × one strip of [`product`]: `c[i][0..64] = finish(Σₖ A[i][k] · b[k][0..64])`
/// (`A[i][k]` at `a + at::<PACKED, ROWS>(i, k, a_rs)`), lanes outside `masks` untouched.
#[inline(always)]
unsafe fn strip_kernel<const R: usize, const PACKED: bool>(
    (a, a_rs): (*const f32, usize),
    (b, b_rows): (*const f32, &[usize]),
    masks: [__mmask16; 4],
    finish: Finish,
    (c, c_rs): (*mut f32, usize),
) {
    // SAFETY (whole body): pointers as promised by `product`, and `strip_kernel` is only
    // inlined into functions with AVX-512 enabled.
    unsafe {
        let mut acc = [[_mm512_setzero_ps(); 4]; R];
        for (kk, &start) in b_rows.iter().enumerate() {
            let row = b.add(start);
            // Loops, not closures: a closure does not inherit this function's target features.
            let mut bv = [_mm512_setzero_ps(); 4];
            for v in 0..4 {
                // A masked vector of a narrow strip may start past the row's end: no `add`,
                // whose in-bounds rule would not hold.
                bv[v] = _mm512_maskz_loadu_ps(masks[v], row.wrapping_add(16 * v));
            }
            for (i, acc) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*a.add(at::<PACKED, ROWS>(i, kk, a_rs)));
                for v in 0..4 {
                    acc[v] = _mm512_fmadd_ps(av, bv[v], acc[v]);
                }
            }
        }
        for (i, acc) in acc.iter().enumerate() {
            let row = c.add(i * c_rs);
            for v in 0..4 {
                _mm512_mask_storeu_ps(row.wrapping_add(16 * v), masks[v], finish.apply(v, acc[v]));
            }
        }
    }
}

/// Rows of `A` and of `B` per tile of [`product_transposed`].
const TILE_ROWS: usize = 4;
const TILE_COLUMNS: usize = 6;

/// `C[m×n] = A[m×k] · B[n×k]ᵀ`: `C[i][j]` is the dot product of the `k` contiguous values of
/// row `i` of `A` (starting at `a[a_rows[i]]`) and of row `j` of `B` (at `b[b_rows[j]]`); `C`
/// has row stride `c_rs`. With rows anywhere, `B` can be an implicit im2col matrix (see
/// [`product`]).
///
/// # Safety
/// As for [`product`].
#[target_feature(enable = "avx512f,avx512vl")]
pub unsafe fn product_transposed(
    k: usize,
    (a, a_rows): (&[f32], &[usize]),
    (b, b_rows): (&[f32], &[usize]),
    c: &mut [f32],
    c_rs: usize,
) {
    // SAFETY: `dot_tile` needs this function's features (caller's contract), and the row
    // starts address `k` values each (caller's contract).
    unsafe { dot_tiles(k, (a, a_rows), (b, b_rows), c, c_rs, dot_tile) }
}

/// The 4 × 6 dot products of `k` values between the rows `a` and the rows `b`. Not inlined: on its
/// own the register allocator keeps all 24 accumulators in registers.
#[target_feature(enable = "avx512f,avx512vl")]
#[inline(never)]
unsafe fn dot_tile(
    k: usize,
    a: [*const f32; TILE_ROWS],
    b: [*const f32; TILE_COLUMNS],
) -> [[f32; TILE_COLUMNS]; TILE_ROWS] {
    // SAFETY (whole body): each pointer addresses `k` readable values.
    unsafe {
        let mut acc = [[_mm512_setzero_ps(); TILE_COLUMNS]; TILE_ROWS];
        for start in (0..k).step_by(16) {
            let mask = lanes(k - start);
            // Loops, not closures: a closure does not inherit this function's target features.
            let mut av = [_mm512_setzero_ps(); TILE_ROWS];
            for r in 0..TILE_ROWS {
                av[r] = _mm512_maskz_loadu_ps(mask, a[r].add(start));
            }
            for s in 0..TILE_COLUMNS {
                let bv = _mm512_maskz_loadu_ps(mask, b[s].add(start));
                for r in 0..TILE_ROWS {
                    acc[r][s] = _mm512_fmadd_ps(av[r], bv, acc[r][s]);
                }
            }
        }
        let mut sums = [[0.0; TILE_COLUMNS]; TILE_ROWS];
        for r in 0..TILE_ROWS {
            for s in 0..TILE_COLUMNS {
                sums[r][s] = _mm512_reduce_add_ps(acc[r][s]);
            }
        }
        sums
    }
}
