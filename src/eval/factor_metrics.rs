//! Ground-truth-factor disentanglement metrics (MIG, DCI and SAP), computed from a model's
//! posterior means on test instances and the true factors that rendered them: here the azimuth
//! sine and cosine, the elevation and the radius (continuous) and the instance id (discrete).
//!
//! The definitions follow Google's `disentanglement_lib` (Locatello et al. 2019, "Challenging
//! Common Assumptions in the Unsupervised Learning of Disentangled Representations"), files
//! `evaluation/metrics/{mig,dci,sap_score,utils}.py`, closely. The places where this file departs
//! from it:
//!
//! - **MIG** ([`mig`]; Chen et al. 2018, "Isolating Sources of Disentanglement in VAEs"). The lib
//!   discretises each latent into equal-width histogram bins over its own range
//!   (`_histogram_discretize`: `np.digitize(x, np.histogram(x, bins)[1][:-1])`, reproduced here
//!   edge for edge) and *requires the factors to be discrete already*. Here a continuous factor is
//!   discretised with the same histogram and the same number of bins, and a discrete factor is
//!   used as it is (one class per distinct value). A constant factor, whose entropy is 0 and which
//!   makes the lib divide by zero, is an error.
//! - **DCI** ([`dci`]; Eastwood & Williams 2018, "A Framework for the Quantitative Evaluation of
//!   Disentangled Representations"). The lib fits one sklearn `GradientBoostingClassifier` per
//!   factor and takes its `feature_importances_`. Gradient boosting is not reimplemented here.
//!   Instead each factor gets the *linear* regressor that the original paper also uses: a lasso
//!   (coordinate descent, sklearn's objective `‖y − Xw‖² / (2n) + α‖w‖₁`) of the standardised
//!   factor on the standardised latents, with importance `|w|`. A discrete factor is one-hot
//!   encoded, with one lasso per class (each indicator standardised), importance summed over the
//!   classes, and the class with the largest prediction predicted. Each factor's importance column
//!   is then scaled to sum to 1, as the lib's tree importances do, so that every factor weighs the
//!   same and the importances of discrete and continuous factors are comparable. Disentanglement
//!   and completeness then follow the lib's formulas exactly (the `1e-11` added before the
//!   entropies, the weights by importance share, the all-ones fallback for an all-zero matrix).
//!   Informativeness is reported as the coefficient of determination R² on the train and test sets
//!   for continuous factors (higher is better; the paper's NRMSE is `sqrt(1 − R²)`) and as the
//!   classification accuracy (as in the lib) for discrete factors.
//! - **SAP** ([`sap`]; Kumar et al. 2018, "Variational Inference of Disentangled Latent Concepts
//!   from Unlabeled Observations"). The lib treats either all factors as continuous or all as
//!   discrete (`continuous_factors`); here the choice is made per factor. A continuous factor
//!   scores each latent with the lib's squared covariance over the product of the variances (the
//!   R² of a 1-D linear regression, from the train set). A discrete factor scores each latent by
//!   the test accuracy of a 1-D classifier trained on the train set. The lib uses a
//!   `LinearSVC(C=0.01, class_weight="balanced")`; here it is the nearest class mean along the
//!   latent, which is also a linear multi-class classifier (class scores `2μ_c·x − μ_c²`) and, like
//!   the balanced SVM, ignores the class frequencies.
//!
//! Every function checks its input (not empty, rectangular, finite, the same number of rows for
//! latents and factors, at least 2 latents) and returns a [`MetricError`] rather than panicking.
//!
//! Two limits of MIG with these factors: the azimuth sine and cosine are not independent (given
//! one, the other is known up to its sign), so even a perfect encoder scores well below 1 on both;
//! and a latent discretised into `bins` bins carries at most `ln(bins)` nats, so with more than
//! `bins` instances the instance id's MIG is at most `ln(bins) / ln(instances)`.

use std::error::Error;
use std::fmt;

/// The number of histogram bins `disentanglement_lib` uses for MIG (`discretizer.num_bins = 20`).
pub const DEFAULT_BINS: usize = 20;

/// The default lasso penalty α for [`dci`], in units of the standardised factors: small enough
/// that a factor a latent explains keeps a weight near 1, large enough that the weights of latents
/// unrelated to a factor (sample correlations of order `1/√N`) are mostly set to exactly 0.
pub const DEFAULT_LASSO_ALPHA: f64 = 0.01;

/// SAP's threshold on a latent's variance below which its score is 0 (as in the lib).
const SAP_MIN_VARIANCE: f64 = 1e-12;

/// The constant `disentanglement_lib` adds to every importance before taking entropies.
const DCI_EPSILON: f64 = 1e-11;

/// Coordinate-descent sweeps of the lasso at most, and its tolerance on the largest weight change.
const LASSO_MAX_SWEEPS: usize = 10_000;
const LASSO_TOLERANCE: f64 = 1e-10;

/// Whether a ground-truth factor takes continuous values (azimuth, elevation, radius) or is a
/// label (the instance id): it decides how each metric treats the factor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FactorKind {
    /// A real-valued factor: discretised into histogram bins for MIG, regressed for DCI and scored
    /// by R² for SAP.
    Continuous,
    /// A categorical factor, one class per distinct value: used as labels for MIG, one-hot encoded
    /// for DCI and classified for SAP.
    Discrete,
}

/// Why a metric could not be computed: which input was wrong and what was expected.
#[derive(Debug, Clone, PartialEq)]
pub enum MetricError {
    /// A matrix has no rows.
    Empty {
        /// Which input, e.g. `"train latents"`.
        what: &'static str,
    },
    /// A row has a different number of values from the first row.
    Ragged {
        /// Which input.
        what: &'static str,
        /// The offending row.
        row: usize,
        /// The length of the first row.
        expected: usize,
        /// The length of the offending row.
        found: usize,
    },
    /// A value is NaN or infinite.
    NonFinite {
        /// Which input.
        what: &'static str,
        /// The row of the value.
        row: usize,
        /// The column of the value.
        column: usize,
        /// The value itself.
        value: f64,
    },
    /// The latents and the factors have different numbers of rows.
    RowCountMismatch {
        /// Which latents.
        latents: &'static str,
        /// Which factors.
        factors: &'static str,
        /// Rows of the latents.
        latent_rows: usize,
        /// Rows of the factors.
        factor_rows: usize,
    },
    /// The test set has a different number of columns from the train set.
    ColumnMismatch {
        /// Which input of the test set.
        what: &'static str,
        /// Columns in the train set.
        expected: usize,
        /// Columns in the test set.
        found: usize,
    },
    /// Fewer than 2 latent dimensions: every metric compares the best latent with the second best.
    TooFewLatents {
        /// Which input.
        what: &'static str,
        /// Columns found.
        found: usize,
    },
    /// Fewer factors than the metric needs.
    TooFewFactors {
        /// Which input.
        what: &'static str,
        /// Columns found.
        found: usize,
        /// Columns needed.
        needed: usize,
    },
    /// The number of factor kinds differs from the number of factor columns.
    KindCount {
        /// Kinds given.
        kinds: usize,
        /// Factor columns.
        factors: usize,
    },
    /// A factor takes a single value (one histogram bin or one class), so it has no variance or
    /// entropy to explain.
    ConstantFactor {
        /// Which input.
        what: &'static str,
        /// The factor's column.
        factor: usize,
        /// Its value in the first row.
        value: f64,
    },
    /// A parameter is out of range.
    InvalidParameter {
        /// The parameter's name.
        name: &'static str,
        /// The value given.
        value: f64,
        /// What was expected.
        expected: &'static str,
    },
}

impl fmt::Display for MetricError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::Empty { what } => {
                write!(
                    f,
                    "{what} are empty: expected at least one row (one per observation)"
                )
            }
            Self::Ragged {
                what,
                row,
                expected,
                found,
            } => write!(
                f,
                "{what}: row {row} has {found} values, expected {expected} like row 0 \
                 (one value per column in every row)"
            ),
            Self::NonFinite {
                what,
                row,
                column,
                value,
            } => write!(
                f,
                "{what}: the value in row {row}, column {column} is {value}, expected a finite \
                 number"
            ),
            Self::RowCountMismatch {
                latents,
                factors,
                latent_rows,
                factor_rows,
            } => write!(
                f,
                "{latents} have {latent_rows} rows but {factors} have {factor_rows}: expected \
                 one row of factors per row of latents"
            ),
            Self::ColumnMismatch {
                what,
                expected,
                found,
            } => write!(
                f,
                "{what} have {found} columns but the train set has {expected}: expected the same \
                 columns in the train and the test set"
            ),
            Self::TooFewLatents { what, found } => write!(
                f,
                "{what} have {found} columns, expected at least 2 latent dimensions (the metrics \
                 compare the best latent with the second best)"
            ),
            Self::TooFewFactors {
                what,
                found,
                needed,
            } => write!(
                f,
                "{what} have {found} columns, expected at least {needed} factors"
            ),
            Self::KindCount { kinds, factors } => write!(
                f,
                "{kinds} factor kinds given for {factors} factor columns, expected one kind per \
                 factor"
            ),
            Self::ConstantFactor {
                what,
                factor,
                value,
            } => write!(
                f,
                "factor {factor} of the {what} is constant (a single value or class, {value}): \
                 the metric needs a factor that varies"
            ),
            Self::InvalidParameter {
                name,
                value,
                expected,
            } => write!(f, "{name} is {value}, expected {expected}"),
        }
    }
}

impl Error for MetricError {}

/// The mutual information gap of a representation, with its per-factor detail.
#[derive(Debug, Clone, PartialEq)]
pub struct MigScore {
    /// The mean over factors of the normalised gaps (`discrete_mig` in the lib): 1 when every
    /// factor is captured by one latent alone, 0 when the two most informative latents about
    /// every factor are equally informative.
    pub score: f64,
    /// Per factor: the mutual information of the best latent minus that of the second best,
    /// divided by the factor's entropy.
    pub per_factor: Vec<f64>,
    /// Per factor: the index of the latent with the most mutual information about it.
    pub top_latent: Vec<usize>,
    /// The mutual information in nats between each discretised latent (rows, D) and each
    /// (discretised) factor (columns, K).
    pub mutual_info: Vec<Vec<f64>>,
    /// Per factor: the entropy in nats of its (discretised) values.
    pub factor_entropy: Vec<f64>,
}

/// How a factor's informativeness is measured in [`DciFactor`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Informativeness {
    /// The coefficient of determination `1 − Σ(y − ŷ)² / Σ(y − ȳ)²` of a continuous factor's
    /// regression (1 perfect, 0 no better than the mean, negative worse). NRMSE is `sqrt(1 − R²)`.
    RSquared,
    /// The fraction of rows whose class a discrete factor's classifier predicts correctly.
    Accuracy,
}

/// The DCI detail of one factor.
#[derive(Debug, Clone, PartialEq)]
pub struct DciFactor {
    /// `1 − H(importance column)` in base D: 1 when a single latent captures the factor.
    pub completeness: f64,
    /// The factor's share of the total importance, its weight in the completeness.
    pub weight: f64,
    /// How well the factor's regressor predicts it on the train set.
    pub informativeness_train: f64,
    /// How well the factor's regressor predicts it on the test set.
    pub informativeness_test: f64,
    /// Whether the two informativeness values are R² or accuracies.
    pub measure: Informativeness,
}

/// Disentanglement, completeness and informativeness of a representation, with their detail.
#[derive(Debug, Clone, PartialEq)]
pub struct DciScore {
    /// `Σ_d ρ_d (1 − H_K(P_d))`: each latent's disentanglement weighted by its importance share.
    pub disentanglement: f64,
    /// `Σ_k w_k (1 − H_D(column k))`: each factor's completeness weighted by its importance share
    /// (with the columns normalised to sum 1, the plain mean).
    pub completeness: f64,
    /// The mean train R² over the continuous factors (`None` without continuous factors).
    pub r2_train: Option<f64>,
    /// The mean test R² over the continuous factors (`None` without continuous factors).
    pub r2_test: Option<f64>,
    /// The mean train accuracy over the discrete factors (`None` without discrete factors).
    pub accuracy_train: Option<f64>,
    /// The mean test accuracy over the discrete factors (`None` without discrete factors).
    pub accuracy_test: Option<f64>,
    /// The importance of each latent (rows, D) for each factor (columns, K), each column summing to
    /// 1 (or all 0 where the lasso kept no latent).
    pub importance: Vec<Vec<f64>>,
    /// Per latent: `1 − H(importance row)` in base K, 1 when the latent matters for one factor.
    pub latent_disentanglement: Vec<f64>,
    /// Per latent: its share of the total importance, its weight in the disentanglement.
    pub latent_weight: Vec<f64>,
    /// Per factor: completeness, weight and informativeness.
    pub factors: Vec<DciFactor>,
}

/// The separated attribute predictability of a representation, with its per-factor detail.
#[derive(Debug, Clone, PartialEq)]
pub struct SapScore {
    /// The mean over factors of the gap between the two best latents' scores (`SAP_score`).
    pub score: f64,
    /// Per factor: the best latent's score minus the second best's.
    pub per_factor: Vec<f64>,
    /// Per factor: the index of the best-scoring latent.
    pub top_latent: Vec<usize>,
    /// The score of each latent (rows, D) for each factor (columns, K): R² for a continuous factor,
    /// test accuracy for a discrete one.
    pub score_matrix: Vec<Vec<f64>>,
}

/// The mutual information gap (MIG) of `latents` (N rows of D posterior means) about `factors`
/// (N rows of K true factors, whose kinds `kinds` gives), with every latent and every continuous
/// factor discretised into `bins` equal-width bins over its own range ([`DEFAULT_BINS`] in the
/// lib). Follows `mig.py::_compute_mig`, except that the lib needs discrete factors.
///
/// # Errors
///
/// [`MetricError`] for empty, ragged or non-finite input, mismatched row or kind counts, fewer
/// than 2 latents, `bins < 2`, or a constant factor (zero entropy).
pub fn mig(
    latents: &[Vec<f64>],
    factors: &[Vec<f64>],
    kinds: &[FactorKind],
    bins: usize,
) -> Result<MigScore, MetricError> {
    if bins < 2 {
        return Err(MetricError::InvalidParameter {
            name: "bins",
            value: bins as f64,
            expected: "at least 2 histogram bins (disentanglement_lib uses 20)",
        });
    }
    let set = check_set(latents, factors, ["latents", "factors"], 1)?;
    check_kinds(kinds, set.factors.len())?;
    let codes: Vec<Vec<usize>> = set
        .latents
        .iter()
        .map(|column| histogram_discretize(column, bins))
        .collect();
    let mut targets = Vec::with_capacity(kinds.len());
    let mut factor_entropy = Vec::with_capacity(kinds.len());
    for (factor, (column, kind)) in set.factors.iter().zip(kinds).enumerate() {
        let (labels, count) = match kind {
            FactorKind::Continuous => (histogram_discretize(column, bins), bins),
            FactorKind::Discrete => {
                let classes = distinct(column);
                let labels = column
                    .iter()
                    .map(|&x| class_of(&classes, x).unwrap_or(0))
                    .collect();
                (labels, classes.len())
            }
        };
        let entropy = entropy(&labels, count);
        if entropy <= 0.0 {
            return Err(MetricError::ConstantFactor {
                what: "factors",
                factor,
                value: column[0],
            });
        }
        targets.push((labels, count));
        factor_entropy.push(entropy);
    }
    let mutual_info: Vec<Vec<f64>> = codes
        .iter()
        .map(|code| {
            targets
                .iter()
                .map(|(labels, count)| mutual_info(code, bins, labels, *count))
                .collect()
        })
        .collect();
    let mut per_factor = Vec::with_capacity(kinds.len());
    let mut top_latent = Vec::with_capacity(kinds.len());
    for (factor, entropy) in factor_entropy.iter().enumerate() {
        let (top, best, second) = top_two(mutual_info.iter().map(|row| row[factor]));
        per_factor.push((best - second) / entropy);
        top_latent.push(top);
    }
    Ok(MigScore {
        score: mean(&per_factor),
        per_factor,
        top_latent,
        mutual_info,
        factor_entropy,
    })
}

/// The DCI scores (Eastwood & Williams 2018) of a representation: one lasso regressor per factor
/// (penalty `alpha`, [`DEFAULT_LASSO_ALPHA`] by default; 0 for least squares) is fitted on the
/// train rows and its absolute weights give the importance matrix; informativeness is measured on
/// both sets. Follows `dci.py::_compute_dci` with the lib's gradient-boosted trees replaced by the
/// lasso (see the module documentation). Needs at least 2 factors, as the disentanglement is an
/// entropy in base K.
///
/// # Errors
///
/// [`MetricError`] for empty, ragged or non-finite input, mismatched row, column or kind counts,
/// fewer than 2 latents or 2 factors, a negative or non-finite `alpha`, a factor that is constant
/// in the train set, or a continuous factor that is constant in the test set (R² undefined).
pub fn dci(
    train_latents: &[Vec<f64>],
    train_factors: &[Vec<f64>],
    test_latents: &[Vec<f64>],
    test_factors: &[Vec<f64>],
    kinds: &[FactorKind],
    alpha: f64,
) -> Result<DciScore, MetricError> {
    if !(alpha.is_finite() && alpha >= 0.0) {
        return Err(MetricError::InvalidParameter {
            name: "alpha",
            value: alpha,
            expected: "a finite lasso penalty of at least 0 (0 is least squares)",
        });
    }
    let (train, test) = check_split(train_latents, train_factors, test_latents, test_factors, 2)?;
    check_kinds(kinds, train.factors.len())?;
    let scaler = Standardiser::fit(&train.latents);
    let z_train = scaler.rows(&train.latents);
    let z_test = scaler.rows(&test.latents);
    let dim = train.latents.len();
    let n = z_train.len() as f64;
    let mut gram = vec![vec![0.0; dim]; dim];
    for row in &z_train {
        for (g_row, &a) in gram.iter_mut().zip(row) {
            for (g, &b) in g_row.iter_mut().zip(row) {
                *g += a * b;
            }
        }
    }
    for g in gram.iter_mut().flatten() {
        *g /= n;
    }
    let regression = Regression {
        z_train: &z_train,
        z_test: &z_test,
        gram: &gram,
        alpha,
    };
    let mut fits = Vec::with_capacity(kinds.len());
    for (factor, ((y_train, y_test), kind)) in train
        .factors
        .iter()
        .zip(&test.factors)
        .zip(kinds)
        .enumerate()
    {
        fits.push(match kind {
            FactorKind::Continuous => regression.continuous(factor, y_train, y_test)?,
            FactorKind::Discrete => regression.discrete(factor, y_train, y_test)?,
        });
    }
    // The importance matrix, D rows × K columns, each column scaled to sum 1.
    let mut importance = vec![vec![0.0; fits.len()]; dim];
    for (factor, fit) in fits.iter().enumerate() {
        let total: f64 = fit.importance.iter().sum();
        for (row, &value) in importance.iter_mut().zip(&fit.importance) {
            row[factor] = if total > 0.0 { value / total } else { 0.0 };
        }
    }
    let k = fits.len();
    let latent_disentanglement: Vec<f64> = importance
        .iter()
        .map(|row| 1.0 - entropy_in_base(row.iter().map(|&p| p + DCI_EPSILON), k))
        .collect();
    let completeness_per_factor: Vec<f64> = (0..k)
        .map(|factor| {
            let column = importance.iter().map(|row| row[factor] + DCI_EPSILON);
            1.0 - entropy_in_base(column, dim)
        })
        .collect();
    let total: f64 = importance.iter().flatten().sum();
    let (latent_weight, factor_weight): (Vec<f64>, Vec<f64>) = if total == 0.0 {
        // The lib replaces an all-zero matrix by ones for the weights.
        (vec![1.0 / dim as f64; dim], vec![1.0 / k as f64; k])
    } else {
        (
            importance
                .iter()
                .map(|row| row.iter().sum::<f64>() / total)
                .collect(),
            (0..k)
                .map(|factor| importance.iter().map(|row| row[factor]).sum::<f64>() / total)
                .collect(),
        )
    };
    let disentanglement = dot(&latent_disentanglement, &latent_weight);
    let completeness = dot(&completeness_per_factor, &factor_weight);
    let mean_of = |measure: Informativeness, test: bool| {
        let values: Vec<f64> = fits
            .iter()
            .filter(|fit| fit.measure == measure)
            .map(|fit| if test { fit.test } else { fit.train })
            .collect();
        (!values.is_empty()).then(|| mean(&values))
    };
    let factors = fits
        .iter()
        .zip(&completeness_per_factor)
        .zip(&factor_weight)
        .map(|((fit, &completeness), &weight)| DciFactor {
            completeness,
            weight,
            informativeness_train: fit.train,
            informativeness_test: fit.test,
            measure: fit.measure,
        })
        .collect();
    Ok(DciScore {
        disentanglement,
        completeness,
        r2_train: mean_of(Informativeness::RSquared, false),
        r2_test: mean_of(Informativeness::RSquared, true),
        accuracy_train: mean_of(Informativeness::Accuracy, false),
        accuracy_test: mean_of(Informativeness::Accuracy, true),
        importance,
        latent_disentanglement,
        latent_weight,
        factors,
    })
}

/// The SAP score (Kumar et al. 2018) of a representation: per factor and latent a score (the R²
/// of a 1-D linear fit on the train rows for a continuous factor, the test accuracy of a 1-D
/// nearest-class-mean classifier trained on the train rows for a discrete one), then the mean
/// over factors of the gap between the two best latents. Follows `sap_score.py::_compute_sap`,
/// with the kind chosen per factor and the lib's `LinearSVC` replaced (see the module
/// documentation). The test rows are used by discrete factors only, as in the lib.
///
/// # Errors
///
/// [`MetricError`] for empty, ragged or non-finite input, mismatched row, column or kind counts,
/// fewer than 2 latents, or a factor that is constant in the train set.
pub fn sap(
    train_latents: &[Vec<f64>],
    train_factors: &[Vec<f64>],
    test_latents: &[Vec<f64>],
    test_factors: &[Vec<f64>],
    kinds: &[FactorKind],
) -> Result<SapScore, MetricError> {
    let (train, test) = check_split(train_latents, train_factors, test_latents, test_factors, 1)?;
    check_kinds(kinds, train.factors.len())?;
    let dim = train.latents.len();
    let mut score_matrix = vec![vec![0.0; kinds.len()]; dim];
    for (factor, ((y_train, y_test), kind)) in train
        .factors
        .iter()
        .zip(&test.factors)
        .zip(kinds)
        .enumerate()
    {
        let constant = || MetricError::ConstantFactor {
            what: "train factors",
            factor,
            value: y_train[0],
        };
        match kind {
            FactorKind::Continuous => {
                let (y_mean, y_var) = mean_variance(y_train);
                if y_var <= 0.0 {
                    return Err(constant());
                }
                for (row, mu) in score_matrix.iter_mut().zip(&train.latents) {
                    let (mu_mean, mu_var) = mean_variance(mu);
                    row[factor] = if mu_var > SAP_MIN_VARIANCE {
                        let cov = mu
                            .iter()
                            .zip(y_train)
                            .map(|(&m, &y)| (m - mu_mean) * (y - y_mean))
                            .sum::<f64>()
                            / (mu.len() as f64 - 1.0);
                        cov * cov / (mu_var * y_var)
                    } else {
                        0.0
                    };
                }
            }
            FactorKind::Discrete => {
                let classes = distinct(y_train);
                if classes.len() < 2 {
                    return Err(constant());
                }
                let train_labels: Vec<usize> = y_train
                    .iter()
                    .map(|&y| class_of(&classes, y).unwrap_or(0))
                    .collect();
                let test_labels: Vec<Option<usize>> =
                    y_test.iter().map(|&y| class_of(&classes, y)).collect();
                for ((row, mu), mu_test) in score_matrix
                    .iter_mut()
                    .zip(&train.latents)
                    .zip(&test.latents)
                {
                    row[factor] = nearest_mean_accuracy(
                        mu,
                        &train_labels,
                        classes.len(),
                        mu_test,
                        &test_labels,
                    );
                }
            }
        }
    }
    let mut per_factor = Vec::with_capacity(kinds.len());
    let mut top_latent = Vec::with_capacity(kinds.len());
    for factor in 0..kinds.len() {
        let (top, best, second) = top_two(score_matrix.iter().map(|row| row[factor]));
        per_factor.push(best - second);
        top_latent.push(top);
    }
    Ok(SapScore {
        score: mean(&per_factor),
        per_factor,
        top_latent,
        score_matrix,
    })
}

/// One set of checked inputs, stored by column.
struct Columns {
    latents: Vec<Vec<f64>>,
    factors: Vec<Vec<f64>>,
}

/// Checks that `rows` is non-empty, rectangular and finite; returns its number of columns.
fn check_matrix(rows: &[Vec<f64>], what: &'static str) -> Result<usize, MetricError> {
    let Some(first) = rows.first() else {
        return Err(MetricError::Empty { what });
    };
    let width = first.len();
    for (row, values) in rows.iter().enumerate() {
        if values.len() != width {
            return Err(MetricError::Ragged {
                what,
                row,
                expected: width,
                found: values.len(),
            });
        }
        if let Some((column, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(MetricError::NonFinite {
                what,
                row,
                column,
                value,
            });
        }
    }
    Ok(width)
}

/// The columns of a checked rectangular matrix.
fn to_columns(rows: &[Vec<f64>], width: usize) -> Vec<Vec<f64>> {
    (0..width)
        .map(|column| rows.iter().map(|row| row[column]).collect())
        .collect()
}

/// Checks one set of latents and factors (names `[latents, factors]` for the messages).
fn check_set(
    latents: &[Vec<f64>],
    factors: &[Vec<f64>],
    names: [&'static str; 2],
    min_factors: usize,
) -> Result<Columns, MetricError> {
    let dim = check_matrix(latents, names[0])?;
    let k = check_matrix(factors, names[1])?;
    if latents.len() != factors.len() {
        return Err(MetricError::RowCountMismatch {
            latents: names[0],
            factors: names[1],
            latent_rows: latents.len(),
            factor_rows: factors.len(),
        });
    }
    if dim < 2 {
        return Err(MetricError::TooFewLatents {
            what: names[0],
            found: dim,
        });
    }
    if k < min_factors {
        return Err(MetricError::TooFewFactors {
            what: names[1],
            found: k,
            needed: min_factors,
        });
    }
    Ok(Columns {
        latents: to_columns(latents, dim),
        factors: to_columns(factors, k),
    })
}

/// Checks a train and a test set, and that they have the same columns.
fn check_split(
    train_latents: &[Vec<f64>],
    train_factors: &[Vec<f64>],
    test_latents: &[Vec<f64>],
    test_factors: &[Vec<f64>],
    min_factors: usize,
) -> Result<(Columns, Columns), MetricError> {
    let names = ["train latents", "train factors"];
    let train = check_set(train_latents, train_factors, names, min_factors)?;
    let names = ["test latents", "test factors"];
    let test = check_set(test_latents, test_factors, names, min_factors)?;
    for (what, expected, found) in [
        ("test latents", train.latents.len(), test.latents.len()),
        ("test factors", train.factors.len(), test.factors.len()),
    ] {
        if expected != found {
            return Err(MetricError::ColumnMismatch {
                what,
                expected,
                found,
            });
        }
    }
    Ok((train, test))
}

/// Checks that there is one kind per factor.
fn check_kinds(kinds: &[FactorKind], factors: usize) -> Result<(), MetricError> {
    if kinds.len() == factors {
        Ok(())
    } else {
        Err(MetricError::KindCount {
            kinds: kinds.len(),
            factors,
        })
    }
}

/// The lib's `_histogram_discretize` of one column, as bin indices `0..bins`: the left edges
/// `lo + i·(hi − lo)/bins` of `np.histogram` (with `lo − 0.5, hi + 0.5` for a constant column),
/// each value going to the last edge at or below it, as `np.digitize` does (minus its offset 1).
fn histogram_discretize(column: &[f64], bins: usize) -> Vec<usize> {
    let (mut lo, mut hi) = column
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
            (lo.min(x), hi.max(x))
        });
    if lo == hi {
        lo -= 0.5;
        hi += 0.5;
    }
    let step = (hi - lo) / bins as f64;
    let edges: Vec<f64> = (0..bins).map(|i| i as f64 * step + lo).collect();
    column
        .iter()
        .map(|&x| edges.partition_point(|&edge| edge <= x).saturating_sub(1))
        .collect()
}

/// The distinct values of a column, sorted (with −0 read as 0).
fn distinct(column: &[f64]) -> Vec<f64> {
    let mut values: Vec<f64> = column.iter().map(|&x| x + 0.0).collect();
    values.sort_by(f64::total_cmp);
    values.dedup();
    values
}

/// The class index of `value` among the sorted distinct `classes`, if it is one of them.
fn class_of(classes: &[f64], value: f64) -> Option<usize> {
    let value = value + 0.0;
    classes.binary_search_by(|c| c.total_cmp(&value)).ok()
}

/// The entropy in nats of labels in `0..count` (sklearn's `mutual_info_score(y, y)`).
fn entropy(labels: &[usize], count: usize) -> f64 {
    let mut counts = vec![0usize; count];
    for &label in labels {
        counts[label] += 1;
    }
    let n = labels.len() as f64;
    -counts
        .iter()
        .filter(|&&c| c > 0)
        .map(|&c| {
            let p = c as f64 / n;
            p * p.ln()
        })
        .sum::<f64>()
}

/// The mutual information in nats of two label sequences, `a` in `0..count_a` and `b` in
/// `0..count_b`, from their contingency table (sklearn's `mutual_info_score`, clipped at 0).
fn mutual_info(a: &[usize], count_a: usize, b: &[usize], count_b: usize) -> f64 {
    let mut joint = vec![0usize; count_a * count_b];
    let mut margin_a = vec![0usize; count_a];
    let mut margin_b = vec![0usize; count_b];
    for (&x, &y) in a.iter().zip(b) {
        joint[x * count_b + y] += 1;
        margin_a[x] += 1;
        margin_b[y] += 1;
    }
    let n = a.len() as f64;
    let mut mi = 0.0;
    for (row, &ma) in joint.chunks_exact(count_b).zip(&margin_a) {
        for (&c, &mb) in row.iter().zip(&margin_b) {
            if c > 0 {
                let c = c as f64;
                mi += c / n * (c * n / (ma as f64 * mb as f64)).ln();
            }
        }
    }
    mi.max(0.0)
}

/// `scipy.stats.entropy(values, base=base)`: the values normalised to sum 1, entropy in `base`.
fn entropy_in_base(values: impl Iterator<Item = f64> + Clone, base: usize) -> f64 {
    let total: f64 = values.clone().sum();
    let nats: f64 = -values
        .filter(|&v| v > 0.0)
        .map(|v| {
            let p = v / total;
            p * p.ln()
        })
        .sum::<f64>();
    nats / (base as f64).ln()
}

/// The index of the largest value (the first of equals), the largest and the second largest.
fn top_two(values: impl Iterator<Item = f64>) -> (usize, f64, f64) {
    let (mut top, mut best, mut second) = (0, f64::NEG_INFINITY, f64::NEG_INFINITY);
    for (index, value) in values.enumerate() {
        if value > best {
            second = best;
            best = value;
            top = index;
        } else if value > second {
            second = value;
        }
    }
    (top, best, second)
}

/// The mean of a non-empty slice.
fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}

/// The dot product of two equal-length slices.
fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The mean and the sample variance (`ddof = 1`, as `np.cov`; 0 for a single value).
fn mean_variance(values: &[f64]) -> (f64, f64) {
    let m = mean(values);
    if values.len() < 2 {
        return (m, 0.0);
    }
    let ss: f64 = values.iter().map(|&x| (x - m) * (x - m)).sum();
    (m, ss / (values.len() as f64 - 1.0))
}

/// The mean and the population standard deviation (`ddof = 0`, as `np.std`).
fn mean_std(values: &[f64]) -> (f64, f64) {
    let m = mean(values);
    let ss: f64 = values.iter().map(|&x| (x - m) * (x - m)).sum();
    (m, (ss / values.len() as f64).sqrt())
}

/// The test accuracy of the 1-D nearest-class-mean classifier fitted on `train` with `labels`
/// (classes `0..count`, every one present); test rows of unseen classes count as errors.
fn nearest_mean_accuracy(
    train: &[f64],
    labels: &[usize],
    count: usize,
    test: &[f64],
    test_labels: &[Option<usize>],
) -> f64 {
    let mut sums = vec![0.0; count];
    let mut counts = vec![0usize; count];
    for (&x, &label) in train.iter().zip(labels) {
        sums[label] += x;
        counts[label] += 1;
    }
    let mut means: Vec<(f64, usize)> = sums
        .iter()
        .zip(&counts)
        .enumerate()
        .map(|(class, (&s, &c))| (s / c.max(1) as f64, class))
        .collect();
    means.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let predict = |x: f64| {
        let pos = means.partition_point(|&(m, _)| m <= x);
        match (pos.checked_sub(1).map(|i| means[i]), means.get(pos)) {
            (Some(below), Some(above)) if above.0 - x < x - below.0 => above.1,
            (Some(below), _) => below.1,
            (None, Some(above)) => above.1,
            (None, None) => 0,
        }
    };
    let correct = test
        .iter()
        .zip(test_labels)
        .filter(|&(&x, &label)| label == Some(predict(x)))
        .count();
    correct as f64 / test.len() as f64
}

/// Standardisation of the latents with the train set's mean and standard deviation; a constant
/// latent (a collapsed dimension) becomes a column of zeros, which the lasso gives weight 0.
struct Standardiser {
    mean: Vec<f64>,
    inverse_std: Vec<f64>,
}

impl Standardiser {
    fn fit(columns: &[Vec<f64>]) -> Self {
        let (mean, inverse_std) = columns
            .iter()
            .map(|column| {
                let (m, s) = mean_std(column);
                (m, if s > 0.0 { 1.0 / s } else { 0.0 })
            })
            .unzip();
        Self { mean, inverse_std }
    }

    /// The standardised rows of a set given by columns.
    fn rows(&self, columns: &[Vec<f64>]) -> Vec<Vec<f64>> {
        let n = columns.first().map_or(0, Vec::len);
        (0..n)
            .map(|i| {
                columns
                    .iter()
                    .zip(self.mean.iter().zip(&self.inverse_std))
                    .map(|(column, (&m, &inv))| (column[i] - m) * inv)
                    .collect()
            })
            .collect()
    }
}

/// The fit of one factor for DCI: the latents' importances and the informativeness.
struct FactorFit {
    importance: Vec<f64>,
    train: f64,
    test: f64,
    measure: Informativeness,
}

/// What every DCI regression shares: the standardised latents and their Gram matrix `ZᵀZ/n`.
struct Regression<'a> {
    z_train: &'a [Vec<f64>],
    z_test: &'a [Vec<f64>],
    gram: &'a [Vec<f64>],
    alpha: f64,
}

impl Regression<'_> {
    /// `Zᵀ·(y − mean)/(n·std)`: the right-hand side of the standardised target's normal equations.
    fn correlation(&self, y: &[f64], mean: f64, std: f64) -> Vec<f64> {
        let mut c = vec![0.0; self.gram.len()];
        for (row, &target) in self.z_train.iter().zip(y) {
            let t = target - mean;
            for (ci, &z) in c.iter_mut().zip(row) {
                *ci += z * t;
            }
        }
        let scale = 1.0 / (self.z_train.len() as f64 * std);
        for ci in &mut c {
            *ci *= scale;
        }
        c
    }

    /// Lasso of a continuous factor; informativeness R².
    fn continuous(
        &self,
        factor: usize,
        y_train: &[f64],
        y_test: &[f64],
    ) -> Result<FactorFit, MetricError> {
        let (centre, spread) = mean_std(y_train);
        if spread <= 0.0 {
            return Err(MetricError::ConstantFactor {
                what: "train factors",
                factor,
                value: y_train[0],
            });
        }
        let w = lasso(
            self.gram,
            &self.correlation(y_train, centre, spread),
            self.alpha,
        );
        let predict = |z: &Vec<f64>| centre + spread * dot(z, &w);
        let r2 = |z: &[Vec<f64>], y: &[f64]| {
            let y_mean = mean(y);
            let total: f64 = y.iter().map(|&v| (v - y_mean) * (v - y_mean)).sum();
            let residual: f64 = z
                .iter()
                .zip(y)
                .map(|(z, &v)| (v - predict(z)).powi(2))
                .sum();
            (total > 0.0).then(|| 1.0 - residual / total)
        };
        let train = r2(self.z_train, y_train).unwrap_or(0.0);
        let test = r2(self.z_test, y_test).ok_or(MetricError::ConstantFactor {
            what: "test factors",
            factor,
            value: y_test[0],
        })?;
        Ok(FactorFit {
            importance: w.iter().map(|v| v.abs()).collect(),
            train,
            test,
            measure: Informativeness::RSquared,
        })
    }

    /// One lasso per class of a discrete factor (standardised indicators), importances summed
    /// over the classes; predicts the class with the largest predicted indicator; accuracy.
    fn discrete(
        &self,
        factor: usize,
        y_train: &[f64],
        y_test: &[f64],
    ) -> Result<FactorFit, MetricError> {
        let classes = distinct(y_train);
        if classes.len() < 2 {
            return Err(MetricError::ConstantFactor {
                what: "train factors",
                factor,
                value: y_train[0],
            });
        }
        let labels: Vec<usize> = y_train
            .iter()
            .map(|&y| class_of(&classes, y).unwrap_or(0))
            .collect();
        let dim = self.gram.len();
        let n = labels.len() as f64;
        let mut class_sums = vec![vec![0.0; dim]; classes.len()];
        let mut counts = vec![0usize; classes.len()];
        let mut z_sum = vec![0.0; dim];
        for (row, &label) in self.z_train.iter().zip(&labels) {
            counts[label] += 1;
            for ((s, t), &z) in class_sums[label].iter_mut().zip(z_sum.iter_mut()).zip(row) {
                *s += z;
                *t += z;
            }
        }
        let mut importance = vec![0.0; dim];
        // Per class: the indicator's mean, its standard deviation and the lasso weights.
        let models: Vec<(f64, f64, Vec<f64>)> = class_sums
            .iter()
            .zip(&counts)
            .map(|(sums, &count)| {
                let p = count as f64 / n;
                let std = (p * (1.0 - p)).sqrt();
                let c: Vec<f64> = sums
                    .iter()
                    .zip(&z_sum)
                    .map(|(&s, &t)| (s - p * t) / (n * std))
                    .collect();
                let w = lasso(self.gram, &c, self.alpha);
                for (imp, v) in importance.iter_mut().zip(&w) {
                    *imp += v.abs();
                }
                (p, std, w)
            })
            .collect();
        let predict = |z: &Vec<f64>| {
            let scores = models.iter().map(|(p, std, w)| p + std * dot(z, w));
            top_two(scores).0
        };
        let accuracy = |z: &[Vec<f64>], y: &[f64]| {
            let correct = z
                .iter()
                .zip(y)
                .filter(|&(z, &v)| class_of(&classes, v) == Some(predict(z)))
                .count();
            correct as f64 / y.len() as f64
        };
        Ok(FactorFit {
            importance,
            train: accuracy(self.z_train, y_train),
            test: accuracy(self.z_test, y_test),
            measure: Informativeness::Accuracy,
        })
    }
}

/// The lasso `argmin_w wᵀGw/2 − cᵀw + α‖w‖₁` by cyclic coordinate descent on the Gram matrix
/// `G = ZᵀZ/n` and `c = Zᵀy/n` (sklearn's `Lasso` objective for centred data, no intercept).
/// Coordinates with `G_jj = 0` (constant latents) keep weight 0.
fn lasso(gram: &[Vec<f64>], c: &[f64], alpha: f64) -> Vec<f64> {
    let mut w = vec![0.0; c.len()];
    for _ in 0..LASSO_MAX_SWEEPS {
        let mut largest_step: f64 = 0.0;
        for (j, (row, &cj)) in gram.iter().zip(c).enumerate() {
            let diagonal = row[j];
            if diagonal <= 0.0 {
                continue;
            }
            let rho = cj - dot(row, &w) + diagonal * w[j];
            let updated = rho.signum() * (rho.abs() - alpha).max(0.0) / diagonal;
            largest_step = largest_step.max((updated - w[j]).abs());
            w[j] = updated;
        }
        if largest_step < LASSO_TOLERANCE {
            break;
        }
    }
    w
}

#[cfg(test)]
mod tests {
    use super::*;
    use FactorKind::{Continuous, Discrete};

    /// SplitMix64: a small deterministic generator for the synthetic encoders.
    struct Rng(u64);

    impl Rng {
        fn next_u64(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }

        /// Uniform in `[0, 1)`.
        fn uniform(&mut self) -> f64 {
            (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
        }

        fn range(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * self.uniform()
        }

        /// Standard normal (Box–Muller).
        fn normal(&mut self) -> f64 {
            let u1 = 1.0 - self.uniform();
            let u2 = self.uniform();
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        }

        fn below(&mut self, n: u64) -> u64 {
            self.next_u64() % n
        }
    }

    const N: usize = 5_000;
    const INSTANCES: u64 = 10;
    const KINDS: [FactorKind; 5] = [Continuous, Continuous, Continuous, Continuous, Discrete];

    /// Four independent continuous factors on different ranges and a discrete instance id.
    fn factors(rng: &mut Rng, n: usize) -> Vec<Vec<f64>> {
        (0..n)
            .map(|_| {
                vec![
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                    rng.range(-0.5, 0.5),
                    rng.range(1.0, 3.0),
                    rng.below(INSTANCES) as f64,
                ]
            })
            .collect()
    }

    /// Latents = the factors, plus one nuisance latent of noise.
    fn identity(factors: &[Vec<f64>], rng: &mut Rng) -> Vec<Vec<f64>> {
        factors
            .iter()
            .map(|f| {
                let mut z = f.clone();
                z.push(rng.normal());
                z
            })
            .collect()
    }

    /// Like [`identity`] but the first two factors rotated by 45°: each of the first two latents
    /// mixes them equally.
    fn rotated(factors: &[Vec<f64>], rng: &mut Rng) -> Vec<Vec<f64>> {
        let s = std::f64::consts::FRAC_1_SQRT_2;
        identity(factors, rng)
            .into_iter()
            .map(|mut z| {
                let (a, b) = (z[0], z[1]);
                z[0] = s * (a + b);
                z[1] = s * (a - b);
                z
            })
            .collect()
    }

    /// Latents independent of the factors.
    fn noise(rng: &mut Rng, n: usize, dim: usize) -> Vec<Vec<f64>> {
        (0..n)
            .map(|_| (0..dim).map(|_| rng.normal()).collect())
            .collect()
    }

    /// The same latents with their columns reordered.
    fn permute(latents: &[Vec<f64>], order: &[usize]) -> Vec<Vec<f64>> {
        latents
            .iter()
            .map(|z| order.iter().map(|&i| z[i]).collect())
            .collect()
    }

    struct Data {
        train_f: Vec<Vec<f64>>,
        test_f: Vec<Vec<f64>>,
    }

    fn data(seed: u64) -> (Data, Rng) {
        let mut rng = Rng(seed);
        let train_f = factors(&mut rng, N);
        let test_f = factors(&mut rng, N);
        (Data { train_f, test_f }, rng)
    }

    struct All {
        mig: MigScore,
        dci: DciScore,
        sap: SapScore,
    }

    fn all(d: &Data, train_z: &[Vec<f64>], test_z: &[Vec<f64>], name: &str) -> All {
        let mig = mig(train_z, &d.train_f, &KINDS, DEFAULT_BINS).unwrap();
        let dci = dci(
            train_z,
            &d.train_f,
            test_z,
            &d.test_f,
            &KINDS,
            DEFAULT_LASSO_ALPHA,
        )
        .unwrap();
        let sap = sap(train_z, &d.train_f, test_z, &d.test_f, &KINDS).unwrap();
        println!(
            "{name}: MIG {:.3} {:.3?} | DCI D {:.3} C {:.3} R2 test {:.3} acc test {:.3} | \
             SAP {:.3} {:.3?}",
            mig.score,
            mig.per_factor,
            dci.disentanglement,
            dci.completeness,
            dci.r2_test.unwrap(),
            dci.accuracy_test.unwrap(),
            sap.score,
            sap.per_factor,
        );
        All { mig, dci, sap }
    }

    #[test]
    fn identity_encoder_scores_high() {
        let (d, mut rng) = data(1);
        let train_z = identity(&d.train_f, &mut rng);
        let test_z = identity(&d.test_f, &mut rng);
        let s = all(&d, &train_z, &test_z, "identity");
        assert!(s.mig.score > 0.9, "MIG {}", s.mig.score);
        assert!(s.mig.per_factor.iter().all(|&g| g > 0.9));
        assert_eq!(s.mig.top_latent, vec![0, 1, 2, 3, 4]);
        assert!(s.dci.disentanglement > 0.95, "D {}", s.dci.disentanglement);
        assert!(s.dci.completeness > 0.95, "C {}", s.dci.completeness);
        assert!(s.dci.r2_test.unwrap() > 0.99);
        assert!(s.dci.r2_train.unwrap() > 0.99);
        assert!(s.sap.score > 0.9, "SAP {}", s.sap.score);
        assert_eq!(s.sap.top_latent, vec![0, 1, 2, 3, 4]);
        // The id latent classifies the id perfectly along its own axis.
        assert!((s.sap.score_matrix[4][4] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn rotated_encoder_scores_low_on_the_mixed_factors() {
        let (d, mut rng) = data(2);
        let train_z = rotated(&d.train_f, &mut rng);
        let test_z = rotated(&d.test_f, &mut rng);
        let s = all(&d, &train_z, &test_z, "rotated");
        let (d2, mut rng2) = data(2);
        let identity = all(
            &d2,
            &identity(&d2.train_f, &mut rng2),
            &identity(&d2.test_f, &mut rng2),
            "identity (same seed)",
        );
        for factor in 0..2 {
            assert!(s.mig.per_factor[factor] < 0.1, "MIG {:?}", s.mig.per_factor);
            assert!(s.sap.per_factor[factor] < 0.1, "SAP {:?}", s.sap.per_factor);
        }
        for factor in 2..5 {
            assert!(s.mig.per_factor[factor] > 0.9);
            assert!(s.sap.per_factor[factor] > 0.8);
        }
        assert!(s.mig.score < identity.mig.score - 0.3);
        assert!(s.sap.score < identity.sap.score - 0.3);
        // Each mixed latent is equally important for both factors: 1 − log_5(2) ≈ 0.57.
        for latent in 0..2 {
            let d = s.dci.latent_disentanglement[latent];
            assert!((d - (1.0 - 2f64.ln() / 5f64.ln())).abs() < 0.05, "{d}");
        }
        assert!(s.dci.disentanglement < identity.dci.disentanglement - 0.1);
        assert!(s.dci.completeness < identity.dci.completeness - 0.1);
        // Still fully informative: the rotation is linear.
        assert!(s.dci.r2_test.unwrap() > 0.99);
    }

    #[test]
    fn rotation_of_two_factors_alone_has_no_disentanglement() {
        let mut rng = Rng(3);
        let f: Vec<Vec<f64>> = (0..N)
            .map(|_| vec![rng.range(-1.0, 1.0), rng.range(-1.0, 1.0)])
            .collect();
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let z: Vec<Vec<f64>> = f
            .iter()
            .map(|f| vec![s * (f[0] + f[1]), s * (f[0] - f[1])])
            .collect();
        let (train_f, test_f) = f.split_at(N / 2);
        let (train_z, test_z) = z.split_at(N / 2);
        let kinds = [Continuous; 2];
        let dci = dci(
            train_z,
            train_f,
            test_z,
            test_f,
            &kinds,
            DEFAULT_LASSO_ALPHA,
        )
        .unwrap();
        println!(
            "rotation of 2: DCI D {:.4} C {:.4} R2 {:.4}",
            dci.disentanglement,
            dci.completeness,
            dci.r2_test.unwrap()
        );
        assert!(dci.disentanglement < 0.02, "D {}", dci.disentanglement);
        assert!(dci.completeness < 0.02, "C {}", dci.completeness);
        assert!(dci.r2_test.unwrap() > 0.99);
        let mig = mig(&z, &f, &kinds, DEFAULT_BINS).unwrap();
        let sap = sap(train_z, train_f, test_z, test_f, &kinds).unwrap();
        println!("rotation of 2: MIG {:.4} SAP {:.4}", mig.score, sap.score);
        assert!(mig.score < 0.1 && sap.score < 0.05);
    }

    #[test]
    fn noise_encoder_scores_zero() {
        let (d, mut rng) = data(4);
        let train_z = noise(&mut rng, N, 6);
        let test_z = noise(&mut rng, N, 6);
        let s = all(&d, &train_z, &test_z, "noise");
        assert!(s.mig.score < 0.03, "MIG {}", s.mig.score);
        assert!(s.dci.r2_test.unwrap().abs() < 0.02);
        assert!(s.dci.r2_train.unwrap().abs() < 0.02);
        // Chance for 10 balanced classes is 0.1.
        assert!(s.dci.accuracy_test.unwrap() < 0.15);
        assert!(s.sap.score < 0.03, "SAP {}", s.sap.score);
    }

    #[test]
    fn permuted_identity_scores_the_same() {
        let (d, mut rng) = data(5);
        let train_z = identity(&d.train_f, &mut rng);
        let test_z = identity(&d.test_f, &mut rng);
        let order = [5, 3, 0, 4, 1, 2];
        let a = all(&d, &train_z, &test_z, "identity");
        let b = all(
            &d,
            &permute(&train_z, &order),
            &permute(&test_z, &order),
            "permuted",
        );
        assert!((a.mig.score - b.mig.score).abs() < 1e-12);
        assert!((a.sap.score - b.sap.score).abs() < 1e-12);
        assert!((a.dci.disentanglement - b.dci.disentanglement).abs() < 1e-6);
        assert!((a.dci.completeness - b.dci.completeness).abs() < 1e-6);
        assert!((a.dci.r2_test.unwrap() - b.dci.r2_test.unwrap()).abs() < 1e-6);
        // Latent 0 of the identity is latent 2 of the permutation.
        assert_eq!(b.mig.top_latent, vec![2, 4, 5, 1, 3]);
        assert_eq!(b.sap.top_latent, vec![2, 4, 5, 1, 3]);
    }

    #[test]
    fn perfect_encoder_of_azimuth_sine_and_cosine_has_capped_mig() {
        // Documents a limit of MIG with this project's factors (see the module documentation).
        let mut rng = Rng(6);
        let f: Vec<Vec<f64>> = (0..N)
            .map(|_| {
                let a = rng.range(0.0, std::f64::consts::TAU);
                vec![a.sin(), a.cos()]
            })
            .collect();
        let m = mig(&f, &f, &[Continuous; 2], DEFAULT_BINS).unwrap();
        println!("sin/cos identity: MIG {:.3} {:.3?}", m.score, m.per_factor);
        assert!(m.score < 0.6);
        // The id with more classes than bins: at most ln(20)/ln(100).
        let ids: Vec<Vec<f64>> = (0..N).map(|_| vec![rng.below(100) as f64]).collect();
        let z: Vec<Vec<f64>> = ids.iter().map(|id| vec![id[0], rng.normal()]).collect();
        let m = mig(&z, &ids, &[Discrete], DEFAULT_BINS).unwrap();
        println!("100 ids: MIG {:.3}", m.score);
        assert!(m.score <= 20f64.ln() / 100f64.ln() + 0.02);
    }

    #[test]
    fn histogram_matches_numpy() {
        // np.digitize(x, np.histogram(x, 5)[1][:-1]) - 1 for x = 0..=10.
        let x: Vec<f64> = (0..=10).map(f64::from).collect();
        assert_eq!(
            histogram_discretize(&x, 5),
            vec![0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 4]
        );
        assert_eq!(histogram_discretize(&[3.0, 3.0], 20), vec![10, 10]);
    }

    #[test]
    fn information_of_known_tables() {
        let a = [0, 1, 2, 3, 0, 1, 2, 3];
        assert!((mutual_info(&a, 4, &a, 4) - 4f64.ln()).abs() < 1e-12);
        assert!((entropy(&a, 4) - 4f64.ln()).abs() < 1e-12);
        let b = [0, 0, 0, 0, 1, 1, 1, 1];
        let c = [0, 1, 0, 1, 0, 1, 0, 1];
        assert!(mutual_info(&b, 2, &c, 2).abs() < 1e-12);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let good_z = vec![vec![0.0, 1.0], vec![1.0, 0.0], vec![2.0, 5.0]];
        let good_f = vec![vec![0.0], vec![1.0], vec![2.0]];
        let kinds = [Continuous];
        let empty: Vec<Vec<f64>> = Vec::new();
        let check = |result: Result<MigScore, MetricError>, expected: MetricError| {
            let error = result.unwrap_err();
            assert!(!error.to_string().is_empty());
            println!("{error}");
            assert_eq!(error, expected);
        };
        check(
            mig(&empty, &good_f, &kinds, 20),
            MetricError::Empty { what: "latents" },
        );
        let ragged = vec![vec![0.0, 1.0], vec![1.0], vec![2.0, 5.0]];
        check(
            mig(&ragged, &good_f, &kinds, 20),
            MetricError::Ragged {
                what: "latents",
                row: 1,
                expected: 2,
                found: 1,
            },
        );
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let mut z = good_z.clone();
            z[2][1] = bad;
            let error = mig(&z, &good_f, &kinds, 20).unwrap_err();
            assert!(matches!(
                error,
                MetricError::NonFinite {
                    what: "latents",
                    row: 2,
                    column: 1,
                    ..
                }
            ));
        }
        let one_latent = vec![vec![0.0], vec![1.0], vec![2.0]];
        check(
            mig(&one_latent, &good_f, &kinds, 20),
            MetricError::TooFewLatents {
                what: "latents",
                found: 1,
            },
        );
        check(
            mig(&good_z, &good_f[..2], &kinds, 20),
            MetricError::RowCountMismatch {
                latents: "latents",
                factors: "factors",
                latent_rows: 3,
                factor_rows: 2,
            },
        );
        check(
            mig(&good_z, &good_f, &[Continuous, Discrete], 20),
            MetricError::KindCount {
                kinds: 2,
                factors: 1,
            },
        );
        assert!(matches!(
            mig(&good_z, &good_f, &kinds, 1),
            Err(MetricError::InvalidParameter { name: "bins", .. })
        ));
        let constant = vec![vec![4.0], vec![4.0], vec![4.0]];
        for kind in [Continuous, Discrete] {
            check(
                mig(&good_z, &constant, &[kind], 20),
                MetricError::ConstantFactor {
                    what: "factors",
                    factor: 0,
                    value: 4.0,
                },
            );
            let sap_error = sap(&good_z, &constant, &good_z, &good_f, &[kind]).unwrap_err();
            assert!(matches!(
                sap_error,
                MetricError::ConstantFactor {
                    what: "train factors",
                    ..
                }
            ));
        }
        // DCI needs two factors, both varying in the train and the test set.
        let two_f = vec![vec![0.0, 1.0], vec![1.0, 3.0], vec![2.0, 2.0]];
        let two_k = [Continuous, Continuous];
        assert!(matches!(
            dci(&good_z, &good_f, &good_z, &good_f, &kinds, 0.01),
            Err(MetricError::TooFewFactors { needed: 2, .. })
        ));
        let half_constant = vec![vec![0.0, 1.0], vec![1.0, 1.0], vec![2.0, 1.0]];
        assert!(matches!(
            dci(&good_z, &half_constant, &good_z, &two_f, &two_k, 0.01),
            Err(MetricError::ConstantFactor {
                what: "train factors",
                factor: 1,
                ..
            })
        ));
        assert!(matches!(
            dci(&good_z, &two_f, &good_z, &half_constant, &two_k, 0.01),
            Err(MetricError::ConstantFactor {
                what: "test factors",
                factor: 1,
                ..
            })
        ));
        for alpha in [-1.0, f64::NAN] {
            assert!(matches!(
                dci(&good_z, &two_f, &good_z, &two_f, &two_k, alpha),
                Err(MetricError::InvalidParameter { name: "alpha", .. })
            ));
        }
        let three_z = vec![vec![0.0, 1.0, 2.0]; 3];
        assert!(matches!(
            dci(&good_z, &two_f, &three_z, &two_f, &two_k, 0.01),
            Err(MetricError::ColumnMismatch {
                what: "test latents",
                expected: 2,
                found: 3,
            })
        ));
        assert!(matches!(
            sap(&good_z, &good_f, &good_z, &empty, &kinds),
            Err(MetricError::Empty {
                what: "test factors"
            })
        ));
        let no_factors = vec![Vec::new(); 3];
        assert!(matches!(
            sap(&good_z, &no_factors, &good_z, &no_factors, &[]),
            Err(MetricError::TooFewFactors { found: 0, .. })
        ));
    }

    #[test]
    fn constant_latent_is_not_an_error() {
        // A collapsed latent dimension is a real outcome of training, not bad input.
        let mut rng = Rng(7);
        let f: Vec<Vec<f64>> = (0..N)
            .map(|_| vec![rng.range(0.0, 1.0), rng.range(0.0, 1.0)])
            .collect();
        let z: Vec<Vec<f64>> = f.iter().map(|f| vec![f[0], 0.0, f[1]]).collect();
        let kinds = [Continuous; 2];
        let m = mig(&z, &f, &kinds, 20).unwrap();
        let d = dci(&z, &f, &z, &f, &kinds, 0.01).unwrap();
        let s = sap(&z, &f, &z, &f, &kinds).unwrap();
        assert!(m.score > 0.9 && d.disentanglement > 0.95 && s.score > 0.9);
        assert_eq!(d.importance[1], vec![0.0, 0.0]);
    }
}
