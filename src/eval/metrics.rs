//! Image errors and the statistics of the experiments: pixel MSE, SSIM (docs/design.md's definition),
//! mean ± standard deviation, and the paired Wilcoxon signed-rank test.

use crate::render::IMAGE_SIZE;

/// MSE of planar `[3, H, W]` views `a` and `b` over the pixels where `mask` (one flag per pixel)
/// is set: the error on the object itself, which the black background cannot dilute. 0 for an
/// empty mask.
pub fn masked_mse(a: &[f32], b: &[f32], mask: &[bool]) -> f64 {
    assert_eq!(a.len(), b.len(), "images of different sizes");
    assert_eq!(a.len(), 3 * mask.len(), "one mask flag per pixel");
    let plane = mask.len();
    let (mut sum, mut count) = (0.0, 0usize);
    for (p, _) in mask.iter().enumerate().filter(|(_, on)| **on) {
        for c in 0..3 {
            let d = f64::from(a[c * plane + p]) - f64::from(b[c * plane + p]);
            sum += d * d;
        }
        count += 3;
    }
    if count == 0 { 0.0 } else { sum / count as f64 }
}

/// The mean colour (red, green, blue) of a planar `[3, H, W]` view over the pixels where `mask` is
/// set; `None` for an empty mask.
pub fn masked_mean_colour(view: &[f32], mask: &[bool]) -> Option<[f64; 3]> {
    assert_eq!(view.len(), 3 * mask.len(), "one mask flag per pixel");
    let plane = mask.len();
    let on: Vec<usize> = (0..plane).filter(|&p| mask[p]).collect();
    if on.is_empty() {
        return None;
    }
    Some(std::array::from_fn(|c| {
        on.iter()
            .map(|&p| f64::from(view[c * plane + p]))
            .sum::<f64>()
            / on.len() as f64
    }))
}

/// The object colour error of the issue on generalisation: the mean over the three channels of
/// `|a_c − b_c|` between two mean colours (0–1 scale).
pub fn colour_error(a: [f64; 3], b: [f64; 3]) -> f64 {
    a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum::<f64>() / 3.0
}

/// Pixel mean squared error of two planar images of the same length (values in `[0, 1]`).
pub fn mse(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "images of different sizes");
    let sum: f64 = a
        .iter()
        .zip(b)
        .map(|(&p, &q)| {
            let d = f64::from(p) - f64::from(q);
            d * d
        })
        .sum();
    sum / a.len().max(1) as f64
}

/// Side of the SSIM window.
pub const WINDOW: usize = 11;
/// Standard deviation of the SSIM window's Gaussian weights.
const SIGMA: f64 = 1.5;
/// SSIM stabiliser of the means for data range 1: `(0.01·1)²`.
pub const C1: f64 = 0.0001;
/// SSIM stabiliser of the variances for data range 1: `(0.03·1)²`.
pub const C2: f64 = 0.0009;

/// The normalised 11-tap Gaussian (σ = 1.5) that SSIM windows are weighted with (also the
/// training objective's SSIM term, `model::kernels::image_ssim`).
pub fn gaussian_taps() -> [f64; WINDOW] {
    let radius = (WINDOW / 2) as f64;
    let mut taps = [0.0; WINDOW];
    for (i, t) in taps.iter_mut().enumerate() {
        let x = i as f64 - radius;
        *t = (-x * x / (2.0 * SIGMA * SIGMA)).exp();
    }
    let sum: f64 = taps.iter().sum();
    taps.map(|t| t / sum)
}

/// Gaussian-weighted local means of `plane` (`side × side`) over every window that fits
/// entirely inside it, `(side − 10)²` values (separable: rows, then columns).
fn local_means(plane: &[f64], side: usize, taps: &[f64; WINDOW]) -> Vec<f64> {
    let out = side + 1 - WINDOW;
    let mut rows = vec![0.0; side * out];
    for y in 0..side {
        let line = &plane[y * side..(y + 1) * side];
        for x in 0..out {
            rows[y * out + x] = taps
                .iter()
                .zip(&line[x..x + WINDOW])
                .map(|(t, v)| t * v)
                .sum();
        }
    }
    let mut means = vec![0.0; out * out];
    for y in 0..out {
        for x in 0..out {
            means[y * out + x] = (0..WINDOW).map(|k| taps[k] * rows[(y + k) * out + x]).sum();
        }
    }
    means
}

/// The SSIM of every window position of one `side × side` channel, `(side − 10)²` values.
fn ssim_map(a: &[f64], b: &[f64], side: usize, taps: &[f64; WINDOW]) -> Vec<f64> {
    let products = |f: &dyn Fn(f64, f64) -> f64| -> Vec<f64> {
        a.iter().zip(b).map(|(&p, &q)| f(p, q)).collect()
    };
    let (mean_a, mean_b) = (local_means(a, side, taps), local_means(b, side, taps));
    let mean_aa = local_means(&products(&|p, _| p * p), side, taps);
    let mean_bb = local_means(&products(&|_, q| q * q), side, taps);
    let mean_ab = local_means(&products(&|p, q| p * q), side, taps);
    (0..mean_a.len())
        .map(|i| {
            let (ma, mb) = (mean_a[i], mean_b[i]);
            let (var_a, var_b, cov) = (
                mean_aa[i] - ma * ma,
                mean_bb[i] - mb * mb,
                mean_ab[i] - ma * mb,
            );
            ((2.0 * ma * mb + C1) * (2.0 * cov + C2))
                / ((ma * ma + mb * mb + C1) * (var_a + var_b + C2))
        })
        .collect()
}

/// The SSIM maps ([`ssim_map`]) of the three channels of planar RGB images `a` and `b`
/// `[3, side, side]`, and `side`.
fn ssim_maps(a: &[f32], b: &[f32]) -> ([Vec<f64>; 3], usize) {
    assert_eq!(a.len(), b.len(), "images of different sizes");
    let plane = a.len() / 3;
    let side = (plane as f64).sqrt().round() as usize;
    assert!(
        side * side * 3 == a.len() && side >= WINDOW,
        "expected planar RGB images of at least {WINDOW}×{WINDOW}"
    );
    let taps = gaussian_taps();
    let widen = |s: &[f32]| s.iter().map(|&v| f64::from(v)).collect::<Vec<_>>();
    let maps = [0, 1, 2].map(|c| {
        let range = c * plane..(c + 1) * plane;
        ssim_map(&widen(&a[range.clone()]), &widen(&b[range]), side, &taps)
    });
    (maps, side)
}

/// The mean over the three channels of the mean of each channel's SSIM map over the window
/// positions where `keep` (given the position's index) holds; `None` where it holds nowhere.
fn mean_where(maps: &[Vec<f64>; 3], keep: impl Fn(usize) -> bool) -> Option<f64> {
    let kept: Vec<usize> = (0..maps[0].len()).filter(|&i| keep(i)).collect();
    if kept.is_empty() {
        return None;
    }
    let total: f64 = maps
        .iter()
        .map(|map| kept.iter().map(|&i| map[i]).sum::<f64>() / kept.len() as f64)
        .sum();
    Some(total / 3.0)
}

/// The structural similarity of two planar RGB images `[3, side, side]` (Wang et al. 2004, as
/// docs/design.md fixes it): 11×11 Gaussian window with σ = 1.5, K1 = 0.01, K2 = 0.03, data range 1,
/// population (not sample) statistics, averaged over the windows that fit inside the image and
/// over the three channels. Equal to scikit-image's `structural_similarity(a, b,
/// gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1,
/// channel_axis=…)`, which the tests check against committed reference values.
pub fn ssim(a: &[f32], b: &[f32]) -> f64 {
    mean_where(&ssim_maps(a, b).0, |_| true).expect("an image of at least one window has a window")
}

/// The [`ssim`] of planar RGB views `a` and `b` `[3, side, side]`, and from the same windows
/// their SSIM over those that see the object: the windows whose 11×11 footprint holds at least
/// one pixel where `mask` (one flag per pixel, the true view's silhouette) is set (`None` for an
/// empty mask). At this framing most windows of [`ssim`] show black background only, where a
/// faint haze costs much and the object nothing; the second scores the object and its outline
/// alone.
pub fn ssim_with_object(a: &[f32], b: &[f32], mask: &[bool]) -> (f64, Option<f64>) {
    assert_eq!(a.len(), 3 * mask.len(), "one mask flag per pixel");
    let (maps, side) = ssim_maps(a, b);
    let inner = side + 1 - WINDOW;
    // Whether each window position's footprint holds a mask pixel: rows, then columns.
    let mut rows = vec![false; side * inner];
    for (line, row) in mask.chunks(side).zip(rows.chunks_mut(inner)) {
        for (x, r) in row.iter_mut().enumerate() {
            *r = line[x..x + WINDOW].iter().any(|&on| on);
        }
    }
    let sees = |i: usize| {
        let (y, x) = (i / inner, i % inner);
        (y..y + WINDOW).any(|r| rows[r * inner + x])
    };
    let whole = mean_where(&maps, |_| true).expect("an image of at least one window has a window");
    (whole, mean_where(&maps, sees))
}

/// Panics unless `a` is a view in the models' format (`3 × 120 × 120`).
fn assert_view(a: &[f32]) {
    assert_eq!(
        a.len(),
        3 * (IMAGE_SIZE * IMAGE_SIZE) as usize,
        "a view is 3 × 120 × 120 values"
    );
}

/// SSIM of two views in the models' format (`3 × 120 × 120`).
pub fn view_ssim(a: &[f32], b: &[f32]) -> f64 {
    assert_view(a);
    ssim(a, b)
}

/// [`ssim_with_object`] of two views in the models' format (`3 × 120 × 120`).
pub fn view_ssim_with_object(a: &[f32], b: &[f32], mask: &[bool]) -> (f64, Option<f64>) {
    assert_view(a);
    ssim_with_object(a, b, mask)
}

/// Mean and (population) standard deviation.
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len().max(1) as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// The outcome of a paired two-sided Wilcoxon signed-rank test.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SignedRank {
    /// Pairs with a non-zero difference (zero differences are dropped, Wilcoxon's convention).
    pub n: usize,
    /// The smaller of the positive and negative rank sums.
    pub statistic: f64,
    /// Two-sided p-value: exact when `n ≤ 50` without tied differences, else the normal
    /// approximation with tie correction and continuity correction.
    pub p_value: f64,
    /// Whether the p-value is exact.
    pub exact: bool,
}

/// The paired two-sided Wilcoxon signed-rank test of `a` against `b` (the same samples under two
/// conditions): does the median of `a − b` differ from zero?
pub fn wilcoxon_signed_rank(a: &[f64], b: &[f64]) -> SignedRank {
    assert_eq!(a.len(), b.len(), "paired samples of different sizes");
    let mut diffs: Vec<f64> = a
        .iter()
        .zip(b)
        .map(|(x, y)| x - y)
        .filter(|d| *d != 0.0 && d.is_finite())
        .collect();
    diffs.sort_by(|x, y| x.abs().total_cmp(&y.abs()));
    let n = diffs.len();
    if n == 0 {
        return SignedRank {
            n,
            statistic: 0.0,
            p_value: 1.0,
            exact: true,
        };
    }
    // Mid-ranks of the absolute differences.
    let mut ranks = vec![0.0; n];
    let mut ties = Vec::new();
    let mut i = 0;
    while i < n {
        let mut j = i;
        while j + 1 < n && diffs[j + 1].abs() == diffs[i].abs() {
            j += 1;
        }
        let rank = (i + j) as f64 / 2.0 + 1.0;
        ranks[i..=j].iter_mut().for_each(|r| *r = rank);
        if j > i {
            ties.push((j - i + 1) as f64);
        }
        i = j + 1;
    }
    let positive: f64 = diffs
        .iter()
        .zip(&ranks)
        .filter(|(d, _)| **d > 0.0)
        .map(|(_, r)| r)
        .sum();
    let total = (n * (n + 1)) as f64 / 2.0;
    let statistic = positive.min(total - positive);
    if n <= 50 && ties.is_empty() {
        // Exact: the number of sign assignments whose positive rank sum is w, for every w.
        let max = n * (n + 1) / 2;
        let mut counts = vec![0.0f64; max + 1];
        counts[0] = 1.0;
        for r in 1..=n {
            for w in (r..=max).rev() {
                counts[w] += counts[w - r];
            }
        }
        let all = 2f64.powi(n as i32);
        let tail: f64 = counts[..=statistic as usize].iter().sum::<f64>() / all;
        return SignedRank {
            n,
            statistic,
            p_value: (2.0 * tail).min(1.0),
            exact: true,
        };
    }
    let nf = n as f64;
    let tie_term: f64 = ties.iter().map(|t| t * t * t - t).sum::<f64>() / 48.0;
    let sd = (nf * (nf + 1.0) * (2.0 * nf + 1.0) / 24.0 - tie_term).sqrt();
    let z = ((statistic - total / 2.0).abs() - 0.5).max(0.0) / sd;
    SignedRank {
        n,
        statistic,
        p_value: (2.0 * normal_upper_tail(z)).min(1.0),
        exact: false,
    }
}

/// `P(Z > z)` for a standard normal `Z` (complementary error function, Numerical Recipes'
/// Chebyshev fit, relative error below 1.2e-7).
fn normal_upper_tail(z: f64) -> f64 {
    let x = z / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.5 * x.abs());
    let poly = -x * x - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let erfc = t * poly.exp();
    0.5 * if x >= 0.0 { erfc } else { 2.0 - erfc }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_colour_and_its_error_are_over_the_masked_pixels_only() {
        // A 2×1 image, planar: pixel 0 is (0.75, 0.25, 0.0), pixel 1 is (0.25, 0.5, 1.0).
        let view = [0.75, 0.25, 0.25, 0.5, 0.0, 1.0];
        assert_eq!(
            masked_mean_colour(&view, &[true, false]),
            Some([0.75, 0.25, 0.0])
        );
        assert_eq!(
            masked_mean_colour(&view, &[true, true]),
            Some([0.5, 0.375, 0.5])
        );
        assert_eq!(masked_mean_colour(&view, &[false, false]), None);
        let error = colour_error([0.75, 0.25, 0.0], [0.5, 0.375, 0.5]);
        assert!((error - 0.875 / 3.0).abs() < 1e-12, "{error}");
        assert_eq!(colour_error([0.2; 3], [0.2; 3]), 0.0);
    }

    #[test]
    fn masked_mse_averages_over_the_masked_pixels_only() {
        // Two 2×1 images: pixel 0 differs by 0.5 in every channel, pixel 1 by 0.1 in red only.
        let a = [0.5, 0.1, 0.5, 0.0, 0.5, 0.0];
        let b = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        assert!((masked_mse(&a, &b, &[true, false]) - 0.25).abs() < 1e-8);
        assert!((masked_mse(&a, &b, &[false, true]) - 0.01 / 3.0).abs() < 1e-8);
        assert!((masked_mse(&a, &b, &[true, true]) - mse(&a, &b)).abs() < 1e-12);
        assert_eq!(masked_mse(&a, &b, &[false, false]), 0.0);
    }

    /// The object SSIM is the SSIM when every pixel is the object's, none without the object,
    /// and blind to a change whose pixels no window that sees the object covers; a change the
    /// windows that see the object do cover lowers it. The whole view's SSIM beside it is
    /// [`ssim`]'s, whatever the mask.
    #[test]
    fn masked_ssim_scores_the_windows_that_see_the_object_only() {
        let masked_ssim = |a: &[f32], b: &[f32], mask: &[bool]| {
            let (whole, object) = ssim_with_object(a, b, mask);
            assert_eq!(whole, ssim(a, b));
            object
        };
        let side = 40;
        let image: Vec<f32> = (0..3 * side * side)
            .map(|i| ((i * 37) % 101) as f32 / 100.0)
            .collect();
        let mut other = image.clone();
        // A change in the bottom-right corner, beyond the reach of the windows seeing a mask in
        // the top-left 6×6 pixels (their footprints end at row and column 15).
        for c in 0..3 {
            for y in 30..side {
                for x in 30..side {
                    other[c * side * side + y * side + x] = 0.0;
                }
            }
        }
        let full = vec![true; side * side];
        let ssim_all = masked_ssim(&image, &other, &full).unwrap();
        assert!((ssim_all - ssim(&image, &other)).abs() < 1e-12);
        assert!(ssim_all < 0.99, "{ssim_all}");
        let corner: Vec<bool> = (0..side * side)
            .map(|p| p / side < 6 && p % side < 6)
            .collect();
        assert!((masked_ssim(&image, &other, &corner).unwrap() - 1.0).abs() < 1e-12);
        let near: Vec<bool> = (0..side * side)
            .map(|p| p / side == 25 && p % side == 25)
            .collect();
        assert!(masked_ssim(&image, &other, &near).unwrap() < 0.99);
        assert_eq!(masked_ssim(&image, &other, &vec![false; side * side]), None);
    }

    #[test]
    fn identical_images_have_ssim_one_and_mse_zero() {
        let image: Vec<f32> = (0..3 * 40 * 40)
            .map(|i| ((i * 37) % 101) as f32 / 100.0)
            .collect();
        assert!((ssim(&image, &image) - 1.0).abs() < 1e-12);
        assert_eq!(mse(&image, &image), 0.0);
        let inverted: Vec<f32> = image.iter().map(|v| 1.0 - v).collect();
        assert!(ssim(&image, &inverted) < 0.0);
    }

    #[test]
    fn ssim_matches_scikit_image_on_committed_fixtures() {
        // Reference values from scikit-image (scripts/ssim_fixtures.py writes the images and
        // values): structural_similarity(gaussian_weights=True, sigma=1.5,
        // use_sample_covariance=False, data_range=1, channel_axis=0).
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/ssim");
        let text = std::fs::read_to_string(dir.join("values.json")).expect("fixture values");
        let cases: Vec<serde_json::Value> = serde_json::from_str(&text).unwrap();
        assert!(cases.len() >= 4);
        let planar = |name: &str| -> Vec<f32> {
            let img = image::open(dir.join(name)).unwrap().to_rgb8();
            (0..3)
                .flat_map(|c| {
                    img.pixels()
                        .map(move |p| f32::from(p[c]) / 255.0)
                        .collect::<Vec<_>>()
                })
                .collect()
        };
        for case in cases {
            let (a, b) = (
                planar(case["a"].as_str().unwrap()),
                planar(case["b"].as_str().unwrap()),
            );
            let expected_ssim = case["ssim"].as_f64().unwrap();
            let expected_mse = case["mse"].as_f64().unwrap();
            let got = ssim(&a, &b);
            assert!((got - expected_ssim).abs() < 1e-6, "{case}: got {got}");
            // The pixels are f32 here: agreement to f32 precision.
            assert!(
                (mse(&a, &b) - expected_mse).abs() <= 1e-6 * expected_mse.max(1e-3),
                "{case}"
            );
        }
    }

    #[test]
    fn signed_rank_p_values_match_known_values() {
        // Every difference positive, n = 10: the exact two-sided p is 2 / 2^10.
        let a: Vec<f64> = (1..=10).map(f64::from).collect();
        let zeros = vec![0.0; 10];
        let test = wilcoxon_signed_rank(&a, &zeros);
        assert!(test.exact && test.statistic == 0.0);
        assert!((test.p_value - 2.0 / 1024.0).abs() < 1e-12, "{test:?}");
        // scipy.stats.wilcoxon([1, -2, 3, -4, 5, 6, -7, 8, 9, 10], zeros) → W = 13, p = 0.16015625.
        let mixed = [1.0, -2.0, 3.0, -4.0, 5.0, 6.0, -7.0, 8.0, 9.0, 10.0];
        let test = wilcoxon_signed_rank(&mixed, &zeros);
        assert_eq!(test.statistic, 13.0);
        assert!((test.p_value - 0.160_156_25).abs() < 1e-9, "{test:?}");
        // No differences: nothing to reject.
        assert_eq!(wilcoxon_signed_rank(&a, &a).p_value, 1.0);
        // Large n: the normal approximation with continuity correction, as
        // scipy.stats.wilcoxon(method="approx", correction=True) gives (p = 0.0065857).
        let big: Vec<f64> = (1..=80)
            .map(|i| {
                if i % 3 == 0 {
                    -f64::from(i)
                } else {
                    f64::from(i)
                }
            })
            .collect();
        let test = wilcoxon_signed_rank(&big, &vec![0.0; 80]);
        assert!(!test.exact && test.statistic == 1053.0, "{test:?}");
        assert!((test.p_value - 0.006_585_736).abs() < 1e-6, "{test:?}");
        assert!((normal_upper_tail(1.959_964) - 0.025).abs() < 1e-6);
    }
}
