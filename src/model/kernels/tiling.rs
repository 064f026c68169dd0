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
