//! The matrix products of [`super::avx512`] in AVX2 + FMA, for x86-64 CPUs without AVX-512 (AMD
//! before Zen 4, Intel client CPUs; checked at run time by the caller).
//!
//! Same two shapes, same contracts, same fixed order of additions (bit-reproducible runs), sized
//! for 16 vector registers of 8 lanes instead of 32 of 16:
//!
//! - [`product`]: `C = A · B` with `B`'s rows anywhere (an implicit im2col): panels of [`ROWS`]
//!   rows of `A`, each step loading 16 columns of one row of `B` into 2 registers and adding them,
//!   times one broadcast entry of `A`, into 6 × 2 accumulators.
//! - [`product_transposed`]: `C = A · Bᵀ` over contiguous rows: 3 × 4 dot products at a time,
//!   eight positions per step, reduced at the end.
//!
//! With these the stride-1 layers run as implicit GEMMs on AVX2 too, instead of building the
//! nine-times-larger im2col matrix for the `gemm` crate. Tails use masked loads and stores.

use std::arch::x86_64::*;

use super::tiling::{Epilogue, at, dot_tiles, pack_panels, row_products};

/// Rows of `A` per panel of [`product`]: 6 × 2 accumulators, 2 loads of `B` and a broadcast fill
/// 15 of the 16 vector registers.
const ROWS: usize = 6;

/// Columns of `B` per strip of [`product`]: two 8-lane vectors.
const STRIP: usize = 16;

/// The load/store mask of the first `n` of 8 lanes (`n` ≥ 8 gives all of them).
#[target_feature(enable = "avx2,fma")]
fn lanes(n: usize) -> __m256i {
    let n = n.min(8) as i32;
    _mm256_cmpgt_epi32(
        _mm256_set1_epi32(n),
        _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
    )
}

row_products!("avx2,fma", "The CPU must have AVX2 and FMA,");

/// The strips and panels of [`product`], as [`super::avx512`]'s: `panel(p)` points at the `A`
/// values of rows `p · ROWS ..`, packed ([`pack_panels`]) or in rows `a_rs` apart (see [`at`]).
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
        // SAFETY: `strips` is only inlined into functions with AVX2 enabled, and the epilogue's
        // bias holds `n` values (caller's contract), of which the masks read the strip's.
        let (masks, finish) = unsafe {
            let masks = [lanes(width), lanes(width.saturating_sub(8))];
            (masks, Finish::of(epilogue, j, masks))
        };
        for p in 0..m.div_ceil(ROWS) {
            let rows = ROWS.min(m - p * ROWS);
            // SAFETY: the strip's columns `j..j + width` and the panel's rows lie inside `B` and
            // `C` (caller's contract); masked lanes are neither read nor written.
            unsafe {
                let b = (b.as_ptr().add(j), b_rows);
                let c = (c.as_mut_ptr().add(p * ROWS * c_rs + j), c_rs);
                let a = (panel(p), a_rs);
                let full = width == STRIP;
                match (rows, full) {
                    (6, true) => strip_kernel::<6, true, PACKED>(a, b, masks, finish, c),
                    (6, false) => strip_kernel::<6, false, PACKED>(a, b, masks, finish, c),
                    (5, _) => strip_kernel::<5, false, PACKED>(a, b, masks, finish, c),
                    (4, _) => strip_kernel::<4, false, PACKED>(a, b, masks, finish, c),
                    (3, _) => strip_kernel::<3, false, PACKED>(a, b, masks, finish, c),
                    (2, _) => strip_kernel::<2, false, PACKED>(a, b, masks, finish, c),
                    _ => strip_kernel::<1, false, PACKED>(a, b, masks, finish, c),
                }
            }
        }
    }
}

/// An [`Epilogue`] in registers for one strip: the strip's 16 bias values and the slope.
#[derive(Clone, Copy)]
struct Finish {
    bias: Option<[__m256; 2]>,
    slope: Option<__m256>,
}

impl Finish {
    /// The epilogue of the strip whose first column is `j` (`masks` its lanes).
    ///
    /// # Safety
    /// The bias, if any, must hold the strip's unmasked columns.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn of(epilogue: Epilogue, j: usize, masks: [__m256i; 2]) -> Self {
        let bias = match epilogue.bias {
            // SAFETY: the unmasked lanes lie inside the bias (caller's contract).
            Some(bias) => unsafe {
                // `wrapping_add`: a narrow strip's masked vector may start past the bias's end.
                let at = bias.as_ptr().wrapping_add(j);
                Some([
                    _mm256_maskload_ps(at, masks[0]),
                    _mm256_maskload_ps(at.wrapping_add(8), masks[1]),
                ])
            },
            None => None,
        };
        let slope = epilogue.slope.map(|slope| _mm256_set1_ps(slope));
        Self { bias, slope }
    }

    /// Vector `v` of a row's sums, finished: plus the bias, then through the LeakyReLU (`x` where
    /// `x > 0`, else `slope · x`, as `host::leaky_relu`).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn apply(self, v: usize, mut x: __m256) -> __m256 {
        if let Some(bias) = self.bias {
            x = _mm256_add_ps(x, bias[v]);
        }
        if let Some(slope) = self.slope {
            let positive = _mm256_cmp_ps::<_CMP_GT_OQ>(x, _mm256_setzero_ps());
            x = _mm256_blendv_ps(_mm256_mul_ps(x, slope), x, positive);
        }
        x
    }
}

/// `R` rows × one strip of [`product`]: `c[i][0..16] = finish(Σₖ A[i][k] · b[k][0..16])`
/// (`A[i][k]` at `a + at::<PACKED, ROWS>(i, k, a_rs)`); with `FULL` every lane is read and
/// written, otherwise only those of `masks`.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn strip_kernel<const R: usize, const FULL: bool, const PACKED: bool>(
    (a, a_rs): (*const f32, usize),
    (b, b_rows): (*const f32, &[usize]),
    masks: [__m256i; 2],
    finish: Finish,
    (c, c_rs): (*mut f32, usize),
) {
    // SAFETY (whole body): pointers as promised by `product`.
    unsafe {
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        for (kk, &start) in b_rows.iter().enumerate() {
            let row = b.add(start);
            // Loops, not closures: a closure does not inherit this function's target features.
            let mut bv = [_mm256_setzero_ps(); 2];
            for v in 0..2 {
                bv[v] = if FULL {
                    _mm256_loadu_ps(row.add(8 * v))
                } else {
                    // A masked vector of a narrow strip may start past the row's end: no `add`,
                    // whose in-bounds rule would not hold.
                    _mm256_maskload_ps(row.wrapping_add(8 * v), masks[v])
                };
            }
            for (i, acc) in acc.iter_mut().enumerate() {
                let av = _mm256_broadcast_ss(&*a.add(at::<PACKED, ROWS>(i, kk, a_rs)));
                for v in 0..2 {
                    acc[v] = _mm256_fmadd_ps(av, bv[v], acc[v]);
                }
            }
        }
        for (i, acc) in acc.iter().enumerate() {
            let row = c.add(i * c_rs);
            for v in 0..2 {
                let x = finish.apply(v, acc[v]);
                if FULL {
                    _mm256_storeu_ps(row.add(8 * v), x);
                } else {
                    _mm256_maskstore_ps(row.wrapping_add(8 * v), masks[v], x);
                }
            }
        }
    }
}

/// Rows of `A` and of `B` per tile of [`product_transposed`]: 12 accumulators, 3 loads of `A`
/// and one of `B` fill the 16 registers.
const TILE_ROWS: usize = 3;
const TILE_COLUMNS: usize = 4;

/// `C[m×n] = A[m×k] · B[n×k]ᵀ`, as [`super::avx512::product_transposed`]: `C[i][j]` is the dot
/// product of the `k` contiguous values from `a[a_rows[i]]` and from `b[b_rows[j]]`; `C` has row
/// stride `c_rs`.
///
/// # Safety
/// As for [`product`].
#[target_feature(enable = "avx2,fma")]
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

/// The sum of the eight lanes of `v`, in a fixed order.
#[target_feature(enable = "avx2,fma")]
fn lane_sum(v: __m256) -> f32 {
    let halves = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let pairs = _mm_add_ps(halves, _mm_movehl_ps(halves, halves));
    _mm_cvtss_f32(_mm_add_ss(pairs, _mm_shuffle_ps::<0b01>(pairs, pairs)))
}

/// The 3 × 4 dot products of `k` values between the rows `a` and the rows `b`. Not inlined, so
/// that the register allocator keeps the 12 accumulators in registers.
#[target_feature(enable = "avx2,fma")]
#[inline(never)]
unsafe fn dot_tile(
    k: usize,
    a: [*const f32; TILE_ROWS],
    b: [*const f32; TILE_COLUMNS],
) -> [[f32; TILE_COLUMNS]; TILE_ROWS] {
    // SAFETY (whole body): each pointer addresses `k` readable values.
    unsafe {
        let mut acc = [[_mm256_setzero_ps(); TILE_COLUMNS]; TILE_ROWS];
        let whole = k - k % 8;
        for start in (0..whole).step_by(8) {
            let mut av = [_mm256_setzero_ps(); TILE_ROWS];
            for r in 0..TILE_ROWS {
                av[r] = _mm256_loadu_ps(a[r].add(start));
            }
            for s in 0..TILE_COLUMNS {
                let bv = _mm256_loadu_ps(b[s].add(start));
                for r in 0..TILE_ROWS {
                    acc[r][s] = _mm256_fmadd_ps(av[r], bv, acc[r][s]);
                }
            }
        }
        if whole < k {
            let mask = lanes(k - whole);
            let mut av = [_mm256_setzero_ps(); TILE_ROWS];
            for r in 0..TILE_ROWS {
                av[r] = _mm256_maskload_ps(a[r].add(whole), mask);
            }
            for s in 0..TILE_COLUMNS {
                let bv = _mm256_maskload_ps(b[s].add(whole), mask);
                for r in 0..TILE_ROWS {
                    acc[r][s] = _mm256_fmadd_ps(av[r], bv, acc[r][s]);
                }
            }
        }
        let mut sums = [[0.0; TILE_COLUMNS]; TILE_ROWS];
        for r in 0..TILE_ROWS {
            for s in 0..TILE_COLUMNS {
                sums[r][s] = lane_sum(acc[r][s]);
            }
        }
        sums
    }
}
