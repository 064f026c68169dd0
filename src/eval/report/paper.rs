//! The paper's own figures (Ferraro et al., Tables 1 and 2), which the reports set beside ours.

use crate::mesh::procedural::Category;

/// The paper's Table 1 (one-step prediction): per model, (MSE, SSIM) means for bottle, bowl, can,
/// mug. Its MSE column is on another scale than a per-pixel mean (0.47–0.71 for images in [0, 1]
/// cannot be a per-pixel MSE of these renders), so only its SSIM is comparable.
pub(super) const PAPER_PREDICTION: [(&str, [(f64, f64); 4]); 3] = [
    (
        "gqn",
        [
            (0.473, 0.748),
            (0.487, 0.814),
            (0.707, 0.868),
            (0.656, 0.824),
        ],
    ),
    (
        "vae",
        [
            (0.471, 0.828),
            (0.486, 0.907),
            (0.693, 0.844),
            (0.646, 0.874),
        ],
    ),
    (
        "vaesp",
        [
            (0.480, 0.854),
            (0.485, 0.902),
            (0.702, 0.880),
            (0.626, 0.814),
        ],
    ),
];

/// The paper's Table 2 (reaching): per model, MSE mean ± std for bottle, bowl, can, mug.
pub(super) const PAPER_REACHING: [(&str, [(f64, f64); 4]); 3] = [
    (
        "gqn",
        [
            (0.0833, 0.0580),
            (0.0888, 0.0594),
            (0.0806, 0.0547),
            (0.1250, 0.0681),
        ],
    ),
    (
        "vae",
        [
            (0.0698, 0.0564),
            (0.0795, 0.0599),
            (0.0608, 0.0560),
            (0.1247, 0.0656),
        ],
    ),
    (
        "vaesp",
        [
            (0.0557, 0.0404),
            (0.0799, 0.0737),
            (0.0487, 0.0381),
            (0.1212, 0.0572),
        ],
    ),
];

fn column(category: Category) -> usize {
    Category::ALL
        .iter()
        .position(|&c| c == category)
        .expect("a known category")
}

/// The paper's (mean, second figure) of `model` on `category` in `table`, if it has that model.
pub(super) fn paper<'a>(
    table: &'a [(&str, [(f64, f64); 4]); 3],
    model: &str,
    category: Category,
) -> Option<&'a (f64, f64)> {
    table
        .iter()
        .find(|(m, _)| *m == model)
        .map(|(_, values)| &values[column(category)])
}

/// The paper's trainable parameters per model (its appendix A).
pub(super) const PAPER_PARAMETERS: [(&str, usize); 3] =
    [("vae", 474_737), ("gqn", 361_281), ("vaesp", 464_449)];

/// The paper's GECO tolerances per category, in [`Category::ALL`]'s order (its appendix A).
pub(super) const PAPER_TOLERANCE: [f64; 4] = [350.0, 250.0, 280.0, 520.0];

/// The paper's tolerance for `category`.
pub(super) fn paper_tolerance(category: Category) -> f64 {
    PAPER_TOLERANCE[column(category)]
}

/// The paper's parameter count of `model`, if it has that model.
pub(super) fn paper_parameters(model: &str) -> Option<usize> {
    PAPER_PARAMETERS
        .iter()
        .find(|(m, _)| *m == model)
        .map(|(_, n)| *n)
}
