//! GECO (Rezende & Viola 2018, "Taming VAEs"): minimise the KL terms subject to the
//! reconstruction error staying under a tolerance, with a Lagrange multiplier λ.
//!
//! The loss is `KL + λ·C` with the constraint `C = SSE − tolerance` (per-image sum of squared
//! errors, batch mean). λ follows a smoothed constraint C̄: it grows while C̄ > 0 (the error is above
//! tolerance) and shrinks while C̄ < 0, multiplicatively, within `[lambda_min, lambda_max]`.

use burn::prelude::*;
use serde::{Deserialize, Serialize};

use super::Objective;
use crate::config::GecoConfig;

/// The multiplier's state: what a checkpoint keeps so that a resumed run weighs its loss exactly as
/// the uninterrupted one would.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Geco {
    /// The current multiplier λ.
    pub lambda: f64,
    /// Moving average C̄ of the constraint; `None` before the first step.
    pub constraint_average: Option<f64>,
    config: GecoConfig,
}

impl Geco {
    /// A multiplier at `lambda_init`, with no history.
    pub fn new(config: &GecoConfig) -> Self {
        Self {
            lambda: config.lambda_init,
            constraint_average: None,
            config: config.clone(),
        }
    }

    /// The tolerance on the per-image sum of squared errors.
    pub fn tolerance(&self) -> f64 {
        self.config.tolerance
    }

    /// The weight of the VAEsp's pose disagreement in the loss (`geco.pose_agreement`).
    pub fn pose_agreement(&self) -> f64 {
        self.config.pose_agreement
    }

    /// The weight of the VAEsp's pose contrast in the loss (`geco.pose_contrast`).
    pub fn pose_contrast(&self) -> f64 {
        self.config.pose_contrast
    }

    /// The weight of the images' structural dissimilarity `1 − SSIM` in the loss
    /// (`geco.ssim_weight`).
    pub fn ssim_weight(&self) -> f64 {
        self.config.ssim_weight
    }

    /// The constraint value for a batch whose mean per-image SSE is `sse`.
    pub fn constraint(&self, sse: f64) -> f64 {
        sse - self.config.tolerance
    }

    /// Folds in one step's constraint value and moves λ; returns the new λ. Non-finite values
    /// leave the state unchanged (a NaN batch must not poison the multiplier).
    pub fn update(&mut self, constraint: f64) -> f64 {
        if !constraint.is_finite() {
            return self.lambda;
        }
        let s = self.config.smoothing;
        let average = match self.constraint_average {
            Some(previous) => s * previous + (1.0 - s) * constraint,
            None => constraint,
        };
        self.constraint_average = Some(average);
        let step = (self.config.rate * average / self.config.tolerance).clamp(-1.0, 1.0);
        self.lambda =
            (self.lambda * step.exp()).clamp(self.config.lambda_min, self.config.lambda_max);
        self.lambda
    }
}

/// The GECO loss `KL + w·D + v·R + s·(1 − SSIM) + λ·(SSE − tolerance)` of an objective, with the
/// SSE the mean per-image sum of squared errors over the reconstructions and the predictions, λ
/// held constant, `D` the VAEsp's pose disagreement weighted by `w`, the config's
/// `pose_agreement`, `R` its pose contrast weighted by `v`, the config's `pose_contrast`, and
/// `1 − SSIM` the decoded images' mean structural dissimilarity weighted by `s`, the config's
/// `ssim_weight` (each absent at 0).
pub fn geco_loss(objective: &Objective, geco: &Geco) -> Tensor<1> {
    let kl = objective.kl_prior.clone() + objective.kl_transition.clone();
    let sse = (objective.reconstruction_sse.clone().mean()
        + objective.prediction_sse.clone().mean())
    .mul_scalar(0.5);
    let mut loss = kl + (sse - geco.tolerance()).mul_scalar(geco.lambda);
    for (term, weight) in [
        (&objective.pose_disagreement, geco.pose_agreement()),
        (&objective.pose_contrast, geco.pose_contrast()),
        (&objective.structural_dissimilarity, geco.ssim_weight()),
    ] {
        if let Some(term) = term
            && weight != 0.0
        {
            loss = loss + term.clone().mul_scalar(weight);
        }
    }
    loss
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TrainConfig;
    use crate::mesh::procedural::Category;

    fn geco() -> Geco {
        Geco::new(&TrainConfig::for_category(Category::Can).geco)
    }

    #[test]
    fn multiplier_grows_while_the_constraint_is_violated() {
        let mut g = geco();
        let start = g.lambda;
        let violated = g.constraint(2.0 * g.tolerance());
        assert!(violated > 0.0);
        for _ in 0..10 {
            g.update(violated);
        }
        assert!(g.lambda > start, "{} <= {start}", g.lambda);
    }

    #[test]
    fn multiplier_shrinks_while_the_constraint_is_satisfied() {
        let mut g = geco();
        let start = g.lambda;
        let satisfied = g.constraint(0.5 * g.tolerance());
        assert!(satisfied < 0.0);
        for _ in 0..10 {
            g.update(satisfied);
        }
        assert!(g.lambda < start, "{} >= {start}", g.lambda);
    }

    #[test]
    fn multiplier_stays_within_bounds_and_ignores_nan() {
        let mut g = geco();
        for _ in 0..100_000 {
            g.update(1e9);
        }
        assert_eq!(g.lambda, g.config.lambda_max);
        let before = g.clone();
        g.update(f64::NAN);
        assert_eq!(g, before);
        for _ in 0..100_000 {
            g.update(-1e9);
        }
        assert_eq!(g.lambda, g.config.lambda_min);
    }

    #[test]
    fn moving_average_smooths_the_constraint() {
        let mut g = geco();
        g.update(100.0);
        assert_eq!(g.constraint_average, Some(100.0));
        g.update(0.0);
        assert!((g.constraint_average.unwrap() - 99.0).abs() < 1e-9);
    }
}
