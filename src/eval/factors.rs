//! The disentanglement experiment against the true factors of each view: a model's posterior
//! means of random views of the test objects, scored with the field's metrics
//! ([`super::factor_metrics`]: MIG, DCI, SAP) against the factors that rendered them.
//!
//! The factors are the azimuth as its sine and cosine (a circle has no linear coordinate), the
//! elevation, the radius (continuous) and the object (discrete). Two consequences of that choice,
//! measured on a perfect encoder in the metrics' tests: the sine and cosine depend on each other,
//! so their MIG is at most about 0.46 each; and with more objects than the 20 bins, the object's
//! MIG is at most `ln 20 / ln objects`.

use anyhow::{Context, Result};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::factor_metrics::{self, FactorKind};
use super::{Protocol, World, stream};
use crate::agent::Agent;
use crate::camera::{ViewpointRanges, ViewpointSampler};

/// The factors' names, in their column order (a factor that does not vary in a protocol, such
/// as the radius of a fixed-distance camera or the object of a one-object test set, is left out).
const FACTORS: [&str; 5] = [
    "azimuth sine",
    "azimuth cosine",
    "elevation",
    "radius",
    "object",
];

/// Views encoded per model for each view of the protocol's disentanglement sets
/// ([`Protocol::latent_views`]): 2,000 at its default of 50. Half fit the metrics' predictors,
/// half score them.
const VIEWS_PER_LATENT_VIEW: usize = 40;

/// A model's scores against the true factors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FactorScores {
    /// The factors scored, in the order of the per-factor figures.
    pub factors: Vec<String>,
    /// Mutual information gap (Chen et al. 2018), mean over the factors.
    pub mig: f64,
    /// MIG per factor.
    pub mig_per_factor: Vec<f64>,
    /// DCI disentanglement (Eastwood & Williams 2018): how much each latent captures one factor.
    pub dci_disentanglement: f64,
    /// DCI completeness: how much each factor is captured by one latent.
    pub dci_completeness: f64,
    /// DCI informativeness of the continuous factors: the test-set R² of the lasso predictors.
    pub dci_informativeness_r2: Option<f64>,
    /// DCI informativeness of the object: the test-set accuracy of its linear classifier (none
    /// with one test object).
    pub dci_object_accuracy: Option<f64>,
    /// Separated attribute predictability (Kumar et al. 2018), mean over the factors.
    pub sap: f64,
    /// SAP per factor.
    pub sap_per_factor: Vec<f64>,
    /// Views encoded (half to fit, half to score).
    pub views: usize,
}

/// Encodes [`VIEWS_PER_LATENT_VIEW`] × [`Protocol::latent_views`] random views of the test
/// objects with `agent` and scores its posterior means against their true factors.
pub(super) fn factor_experiment(
    agent: &Agent,
    world: &World,
    ranges: &ViewpointRanges,
    protocol: &Protocol,
) -> Result<FactorScores> {
    let mut rng = stream(protocol.seed, 7);
    let mut sampler = ViewpointSampler::new(*ranges, rng.random())?;
    let objects = world.meshes.len();
    let count = (VIEWS_PER_LATENT_VIEW * protocol.latent_views).max(40);
    let views: Vec<_> = (0..count)
        .map(|_| (rng.random_range(0..objects), sampler.sample()))
        .collect();
    let mut latents = Vec::with_capacity(count);
    // Rendered and encoded in chunks, so that memory stays that of one chunk.
    for chunk in views.chunks(200) {
        let beliefs = agent.encode(&world.render(chunk)?)?;
        latents.extend(
            beliefs
                .into_iter()
                .map(|b| b.mean.iter().map(|&x| f64::from(x)).collect::<Vec<_>>()),
        );
    }
    let all: Vec<[f64; 5]> = views
        .iter()
        .map(|(object, v)| {
            let azimuth = f64::from(v.azimuth).to_radians();
            [
                azimuth.sin(),
                azimuth.cos(),
                f64::from(v.elevation),
                f64::from(v.radius),
                *object as f64,
            ]
        })
        .collect();
    let varying: Vec<usize> = (0..FACTORS.len())
        .filter(|&k| all.iter().any(|row| row[k] != all[0][k]))
        .collect();
    let factors: Vec<Vec<f64>> = all
        .iter()
        .map(|row| varying.iter().map(|&k| row[k]).collect())
        .collect();
    let kinds: Vec<FactorKind> = varying
        .iter()
        .map(|&k| {
            if FACTORS[k] == "object" {
                FactorKind::Discrete
            } else {
                FactorKind::Continuous
            }
        })
        .collect();
    let half = count / 2;
    let (fit_latents, score_latents) = latents.split_at(half);
    let (fit_factors, score_factors) = factors.split_at(half);
    let what = || {
        format!(
            "the {} {} factor metrics",
            agent.config().category,
            agent.kind()
        )
    };
    let mig = factor_metrics::mig(&latents, &factors, &kinds, factor_metrics::DEFAULT_BINS)
        .with_context(what)?;
    let dci = factor_metrics::dci(
        fit_latents,
        fit_factors,
        score_latents,
        score_factors,
        &kinds,
        factor_metrics::DEFAULT_LASSO_ALPHA,
    )
    .with_context(what)?;
    let sap = factor_metrics::sap(
        fit_latents,
        fit_factors,
        score_latents,
        score_factors,
        &kinds,
    )
    .with_context(what)?;
    Ok(FactorScores {
        factors: varying.iter().map(|&k| FACTORS[k].to_string()).collect(),
        mig: mig.score,
        mig_per_factor: mig.per_factor,
        dci_disentanglement: dci.disentanglement,
        dci_completeness: dci.completeness,
        dci_informativeness_r2: dci.r2_test,
        dci_object_accuracy: dci.accuracy_test,
        sap: sap.score,
        sap_per_factor: sap.per_factor,
        views: count,
    })
}
