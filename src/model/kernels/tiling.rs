//! What the hand-written products of [`super::avx512`] and [`super::avx2`] share apart from their
//! registers: packing `A` into panels of rows, and walking `C = A · Bᵀ` tile by tile.

/// `A` (`m × k`, row and column strides `a_rs`, `a_cs`) packed into panels of `rows` rows:
/// `packed[panel][k][rows]`, rows past `m` zero, so a kernel reads one panel column per step.
pub(super) fn pack_panels(
    (m, k): (usize, usize),
    a: &[f32],
    (a_rs, a_cs): (usize, usize),
    rows: usize,
) -> Vec<f32> {
    let panels = m.div_ceil(rows);
    let mut packed = vec![0.0f32; panels * k * rows];
    for (p, panel) in packed.chunks_mut(k * rows).enumerate() {
        for i in 0..rows.min(m - p * rows) {
            let row = (p * rows + i) * a_rs;
            for kk in 0..k {
                panel[kk * rows + i] = a[row + kk * a_cs];
            }
        }
    }
    packed
}

/// What a product kernel applies to each finished value of `C` before it stores it: a bias per
/// column of `C` (added to the sum), then a LeakyReLU of that negative slope. A dense layer's
/// bias and activation ride along with its product this way instead of taking two more passes
/// over `C` (`dense.rs`).
#[derive(Debug, Clone, Copy)]
pub struct Epilogue<'a> {
    /// One value per column of `C`.
    pub bias: Option<&'a [f32]>,
    /// The LeakyReLU's negative slope.
    pub slope: Option<f32>,
}

impl Epilogue<'_> {
    /// Store the sums as they are.
    pub const NONE: Epilogue<'static> = Epilogue {
        bias: None,
        slope: None,
    };
}

/// Defines a kernel file's two entry points of `C[m×n] = A[m×k] · B[k×n]` over its own
/// `strips::<PACKED>` (the strips and panels loop, inlined) and `ROWS`, compiled for `$features`:
/// `product`, whose `A` is given by its row and column strides and packed into panels first, and
/// `product_rows`, whose `A` of contiguous rows is read where it lies (for products with many rows
/// of `A` and few columns of `C`, such as a dense layer over a block of inputs, where packing costs
/// as much as the product). `C` has row stride `c_rs`; `B` is given by where each of its `k` rows
/// starts (`b_rows`, contiguous columns), so rows anywhere make `B` an implicit im2col.
macro_rules! row_products {
    ($features:literal, $cpu:literal) => {
        /// `C = A · B` with `A` packed into panels of [`ROWS`] rows first (see `row_products!` in
        /// `tiling.rs` for the operands).
        ///
        /// # Safety
        #[doc = $cpu]
        /// and every element the sizes, strides and row starts address must lie inside the
        /// slices (the caller checks both).
        #[target_feature(enable = $features)]
        #[allow(clippy::too_many_arguments)]
        pub unsafe fn product(
            (m, n, k): (usize, usize, usize),
            a: &[f32],
            (a_rs, a_cs): (usize, usize),
            b: &[f32],
            b_rows: &[usize],
            c: &mut [f32],
            c_rs: usize,
        ) {
            let packed = pack_panels((m, k), a, (a_rs, a_cs), ROWS);
            let panels = packed.as_ptr();
            // SAFETY: panel `p` starts `p · k · ROWS` into `packed` and holds `k` columns of
            // `ROWS` values; the rest is the caller's contract.
            unsafe {
                strips::<true>(
                    (m, n),
                    |p| panels.add(p * k * ROWS),
                    0,
                    (b, b_rows),
                    (c, c_rs),
                    Epilogue::NONE,
                )
            }
        }

        /// [`product`] for an `A` of contiguous rows `a_rs` apart, read where it lies instead of
        /// packed first, with `epilogue` applied to each value of `C` as it is stored.
        ///
        /// # Safety
        /// As for [`product`], with `a` holding `m` rows of `k` values, `a_rs` apart, and the
        /// epilogue's bias `n` values.
        #[target_feature(enable = $features)]
        pub unsafe fn product_rows(
            (m, n): (usize, usize),
            (a, a_rs): (&[f32], usize),
            (b, b_rows): (&[f32], &[usize]),
            (c, c_rs): (&mut [f32], usize),
            epilogue: Epilogue,
        ) {
            let a = a.as_ptr();
            // SAFETY: rows `p · ROWS ..` of `A` start `p · ROWS · a_rs` into `a` (caller's
            // contract).
            unsafe {
                strips::<false>(
                    (m, n),
                    |p| a.add(p * ROWS * a_rs),
                    a_rs,
                    (b, b_rows),
                    (c, c_rs),
                    epilogue,
                )
            }
        }
    };
}
pub(super) use row_products;

/// Where the product kernels find `A[i][kk]` of a panel of `ROWS` rows: in a packed panel
/// ([`pack_panels`], `panel[kk][i]`) or, unpacked, in rows `a_rs` apart. A constant `PACKED`
/// leaves the packed path's addressing what it was before rows could be read in place.
#[inline(always)]
pub(super) fn at<const PACKED: bool, const ROWS: usize>(i: usize, kk: usize, a_rs: usize) -> usize {
    if PACKED { kk * ROWS + i } else { i * a_rs + kk }
}

/// A kernel of `R × C` dot products of `k` values between rows of `A` and rows of `B`.
pub(super) type DotTile<const R: usize, const C: usize> =
    unsafe fn(usize, [*const f32; R], [*const f32; C]) -> [[f32; C]; R];

/// `C[m×n] = A[m×k] · B[n×k]ᵀ`, `C[i][j]` the dot product of the `k` values from `a[a_rows[i]]`
/// and from `b[b_rows[j]]` (row stride `c_rs`), computed `R × C` at a time by `tile`. Rows past
/// the end repeat the last one; their sums are not stored.
///
/// # Safety
/// `tile` must be callable on this CPU, and each row start must address `k` values inside its
/// slice.
pub(super) unsafe fn dot_tiles<const R: usize, const C: usize>(
    k: usize,
    (a, a_rows): (&[f32], &[usize]),
    (b, b_rows): (&[f32], &[usize]),
    c: &mut [f32],
    c_rs: usize,
    tile: DotTile<R, C>,
) {
    let (m, n) = (a_rows.len(), b_rows.len());
    if m == 0 || n == 0 {
        return;
    }
    for i in (0..m).step_by(R) {
        let rows: [usize; R] = std::array::from_fn(|r| (i + r).min(m - 1));
        for j in (0..n).step_by(C) {
            let columns: [usize; C] = std::array::from_fn(|s| (j + s).min(n - 1));
            // SAFETY: every row index is below `m` or `n`, each row holds `k` values, and `tile`
            // runs on this CPU (caller's contract).
            let sums = unsafe {
                tile(
                    k,
                    rows.map(|r| a.as_ptr().add(a_rows[r])),
                    columns.map(|s| b.as_ptr().add(b_rows[s])),
                )
            };
            for (r, sums) in sums.iter().enumerate().take(m - i) {
                for (s, sum) in sums.iter().enumerate().take(n - j) {
                    c[(i + r) * c_rs + j + s] = *sum;
                }
            }
        }
    }
}
