//! What the figures of an evaluation say, as a sceptic reads them: every model row tested against
//! the trivial references it must beat, and the paper's claims with a verdict each.
//!
//! Both are derived from the per-sample values of [`CategoryResults`] alone, so `eval` computes
//! them and `shapepose report` recomputes them from a `results.json` without evaluating again.

use serde::{Deserialize, Serialize};

use super::metrics::{SignedRank, mean_std, wilcoxon_signed_rank};
use super::{CategoryResults, PredictionRow, ReachRow};
use crate::mesh::procedural::Category;

/// The significance level of every test here.
pub const SIGNIFICANCE: f64 = 0.05;

/// The one-step references a model must beat: repeating the current view, and the training
/// objects' mean image.
pub const ONE_STEP_REFERENCES: [&str; 2] = ["no motion", "mean training image"];

/// The reaching reference a planner must beat.
pub const REACH_REFERENCE: &str = "random";

/// The reaching rows that are references, not planners: [`REACH_REFERENCE`], the oracle (the
/// candidate whose true render is closest to the target) and the oracle that does not know the
/// azimuth (`TaskViews::references` in the evaluation).
pub const REACH_REFERENCES: [&str; 3] = [REACH_REFERENCE, "oracle", "oracle (azimuth unknown)"];

/// Which table of a category's report a test belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReportTable {
    /// Table 1: uniformly random next views.
    OneStep,
    /// Table 1 for nearby moves.
    Nearby,
    /// Table 2: reaching.
    Reaching,
}

/// A figure a test compares.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Figure {
    /// Structural similarity, higher is better.
    #[serde(rename = "SSIM")]
    Ssim,
    /// Mean squared error, lower is better.
    #[serde(rename = "MSE")]
    Mse,
}

impl Figure {
    /// Whether `difference` (model − reference) is an improvement.
    fn improves(self, difference: f64) -> bool {
        match self {
            Figure::Ssim => difference > 0.0,
            Figure::Mse => difference < 0.0,
        }
    }

    /// The figure's name in tables.
    pub fn name(self) -> &'static str {
        match self {
            Figure::Ssim => "SSIM",
            Figure::Mse => "MSE",
        }
    }
}

/// A model row tested against a reference row of the same table, paired over the same samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BaselineTest {
    /// The table both rows are in.
    pub table: ReportTable,
    /// The model row.
    pub model: String,
    /// The reference row.
    pub reference: String,
    /// The figure compared.
    pub figure: Figure,
    /// Mean of model − reference over the samples.
    pub mean_difference: f64,
    /// The paired two-sided Wilcoxon signed-rank test.
    pub test: SignedRank,
    /// Whether the model is better on this figure with p below [`SIGNIFICANCE`].
    pub beats: bool,
}

/// Tests `a` against `b` on paired `values`, `None` where the samples do not pair up.
pub(crate) fn paired(a: &[f64], b: &[f64]) -> Option<(f64, SignedRank)> {
    if a.len() != b.len() || a.is_empty() {
        return None;
    }
    let differences: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    Some((mean_std(&differences).0, wilcoxon_signed_rank(a, b)))
}

/// A model row against a reference row on one figure.
fn baseline_test(
    table: ReportTable,
    figure: Figure,
    (model, model_values): (&str, &[f64]),
    (reference, reference_values): (&str, &[f64]),
) -> Option<BaselineTest> {
    let (mean_difference, test) = paired(model_values, reference_values)?;
    Some(BaselineTest {
        table,
        model: model.to_string(),
        reference: reference.to_string(),
        figure,
        mean_difference,
        test,
        beats: figure.improves(mean_difference) && test.p_value < SIGNIFICANCE,
    })
}

/// Every model row of Table 1 (random and nearby moves) against both one-step references on SSIM
/// and MSE, and every planner of Table 2 against random actions on MSE.
pub fn baseline_tests(r: &CategoryResults) -> Vec<BaselineTest> {
    let mut tests = Vec::new();
    for (table, rows) in [
        (ReportTable::OneStep, &r.prediction),
        (ReportTable::Nearby, &r.nearby),
    ] {
        let is_reference = |row: &&PredictionRow| ONE_STEP_REFERENCES.contains(&row.name.as_str());
        for model in rows.iter().filter(|row| !is_reference(row)) {
            for reference in rows.iter().filter(is_reference) {
                for (figure, of) in [
                    (
                        Figure::Ssim,
                        (|p: &PredictionRow| &p.ssim_values) as fn(&_) -> &_,
                    ),
                    (Figure::Mse, |p: &PredictionRow| &p.mse_values),
                ] {
                    tests.extend(baseline_test(
                        table,
                        figure,
                        (&model.name, of(model)),
                        (&reference.name, of(reference)),
                    ));
                }
            }
        }
    }
    if let Some(random) = r.reaching.iter().find(|row| row.name == REACH_REFERENCE) {
        for planner in r.reaching.iter().filter(|row| is_planner(row)) {
            tests.extend(baseline_test(
                ReportTable::Reaching,
                Figure::Mse,
                (&planner.name, &planner.mse_values),
                (&random.name, &random.mse_values),
            ));
        }
    }
    tests
}

/// Whether a reaching row is a planner (not one of the [`REACH_REFERENCES`]).
pub fn is_planner(row: &ReachRow) -> bool {
    !REACH_REFERENCES.contains(&row.name.as_str())
}

/// The tests of `model` in `table` that it does not pass, for a flag beside its row: empty when
/// it beats every reference on every figure.
pub fn failed_tests<'a>(
    tests: &'a [BaselineTest],
    table: ReportTable,
    model: &str,
) -> Vec<&'a BaselineTest> {
    tests
        .iter()
        .filter(|t| t.table == table && t.model == model && !t.beats)
        .collect()
}

/// A claim's verdict on our figures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// Our figures bear the claim out in every category it is about, significance included.
    Reproduced,
    /// In some, or only without the significance the claim asks for.
    Mixed,
    /// They point the other way in every category.
    NotReproduced,
    /// None of the categories the claim is about was evaluated.
    Untested,
}

/// How a claim fares in one category (or on one measure).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Outcome {
    /// Our figures bear it out, significance included where the claim asks for it.
    Held,
    /// They point the claim's way, but without the significance it asks for.
    Partly,
    /// They point the other way.
    Failed,
}

impl Outcome {
    /// `Held` where `better` holds with `p` below [`SIGNIFICANCE`], `Partly` where it holds
    /// without, `Failed` where it does not.
    fn of(better: bool, p: f64) -> Self {
        Self::significantly(better, p < SIGNIFICANCE)
    }

    /// `Held` where `better` holds and is `significant`, `Partly` where it holds without,
    /// `Failed` where it does not.
    fn significantly(better: bool, significant: bool) -> Self {
        match (better, significant) {
            (true, true) => Outcome::Held,
            (true, false) => Outcome::Partly,
            (false, _) => Outcome::Failed,
        }
    }

    /// `Held` or `Failed`, for claims that do not ask for significance.
    fn holds(holds: bool) -> Self {
        if holds {
            Outcome::Held
        } else {
            Outcome::Failed
        }
    }
}

impl Verdict {
    /// The verdict of a claim from its outcomes per category: reproduced where every one held,
    /// not reproduced where every one failed, else mixed.
    fn of(outcomes: &[Outcome]) -> Self {
        if outcomes.is_empty() {
            Verdict::Untested
        } else if outcomes.iter().all(|&o| o == Outcome::Held) {
            Verdict::Reproduced
        } else if outcomes.iter().all(|&o| o == Outcome::Failed) {
            Verdict::NotReproduced
        } else {
            Verdict::Mixed
        }
    }

    /// The verdict in words, as the tables print it.
    pub fn words(self) -> &'static str {
        match self {
            Verdict::Reproduced => "reproduced",
            Verdict::Mixed => "mixed",
            Verdict::NotReproduced => "not reproduced",
            Verdict::Untested => "untested",
        }
    }
}

/// One of the paper's claims, its figures and ours, and whether ours bear it out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Claim {
    /// The claim, and the rule by which our figures are judged.
    pub claim: String,
    /// The paper's figures behind it.
    pub paper: String,
    /// Our figures, per category.
    pub ours: String,
    /// The verdict.
    pub verdict: Verdict,
}

/// The results of `category` among `all`, if it was evaluated.
fn results_of(all: &[CategoryResults], category: Category) -> Option<&CategoryResults> {
    all.iter().find(|r| r.category == category)
}

/// The paired reaching test of `a` against `b`: their mean MSEs and the p-value.
fn reach_test(r: &CategoryResults, a: &str, b: &str) -> Option<(f64, f64, f64)> {
    let row = |name: &str| r.reaching.iter().find(|row| row.name == name);
    let (a, b) = (row(a)?, row(b)?);
    let (_, test) = paired(&a.mse_values, &b.mse_values)?;
    Some((a.mse.mean, b.mse.mean, test.p_value))
}

/// The paired one-step SSIM test of `a` against `b`: their mean SSIMs and the p-value.
fn ssim_test(r: &CategoryResults, a: &str, b: &str) -> Option<(f64, f64, f64)> {
    let row = |name: &str| r.prediction.iter().find(|row| row.name == name);
    let (a, b) = (row(a)?, row(b)?);
    let (_, test) = paired(&a.ssim_values, &b.ssim_values)?;
    Some((a.ssim.mean, b.ssim.mean, test.p_value))
}

/// Judges a claim about `categories`: `judge` gives, per evaluated category with the rows it
/// needs, how the claim fares there and our figures in words.
fn judge_claim(
    all: &[CategoryResults],
    categories: &[Category],
    claim: &str,
    paper: &str,
    judge: impl Fn(&CategoryResults) -> Option<(Outcome, String)>,
) -> Claim {
    let judged: Vec<(Category, Outcome, String)> = categories
        .iter()
        .filter_map(|&c| {
            let (held, words) = judge(results_of(all, c)?)?;
            Some((c, held, words))
        })
        .collect();
    let outcomes: Vec<Outcome> = judged.iter().map(|(_, outcome, _)| *outcome).collect();
    let ours = in_words(judged.iter().map(|(c, _, words)| format!("{c}: {words}")));
    Claim {
        claim: claim.to_string(),
        paper: paper.to_string(),
        ours,
        verdict: Verdict::of(&outcomes),
    }
}

/// Our figures of a claim, part by part, or that none was evaluated.
fn in_words(parts: impl Iterator<Item = String>) -> String {
    let parts: Vec<String> = parts.collect();
    if parts.is_empty() {
        "not evaluated".into()
    } else {
        parts.join("; ")
    }
}

/// `0.0061 vs 0.0070, p = 2.5e-1`.
fn versus((a, b, p): (f64, f64, f64), digits: usize) -> String {
    format!("{a:.digits$} vs {b:.digits$}, p = {p:.1e}")
}

/// The paper's claims (its sections 4.1–4.3), each judged on `all` by a rule stated in the claim.
pub fn paper_claims(all: &[CategoryResults]) -> Vec<Claim> {
    use Category::{Bottle, Bowl, Can, Mug};
    let lower = |(a, b, p): (f64, f64, f64)| Outcome::of(a < b, p);
    let mut claims = vec![
        judge_claim(
            all,
            &[Bottle, Can],
            "The VAEsp reaches better than the GQN on bottles and cans (lower mean reach MSE, paired Wilcoxon p < 0.05; lower without significance counts as mixed)",
            "bottle p = 0.009, can p = 0.001 (0.0557 vs 0.0833, 0.0487 vs 0.0806); on par on bowls and mugs",
            |r| {
                let t = reach_test(r, "vaesp", "gqn")?;
                Some((lower(t), versus(t, 4)))
            },
        ),
        judge_claim(
            all,
            &[Bottle, Can],
            "The VAEsp reaches better than the VAE on bottles and cans, though not significantly (lower mean reach MSE)",
            "0.0557 vs 0.0698 (p = 0.167), 0.0487 vs 0.0608 (p = 0.220)",
            |r| {
                let t = reach_test(r, "vaesp", "vae")?;
                Some((Outcome::holds(t.0 < t.1), versus(t, 4)))
            },
        ),
        judge_claim(
            all,
            &[Bottle, Can, Mug],
            "The disentangled model reaches best: the VAEsp's mean reach MSE is the lowest of the three models (significantly below both others; lowest without significance counts as mixed)",
            "lowest on bottle, can and mug; on bowl the VAE's is 0.0004 lower",
            |r| {
                let means: Vec<(&str, f64)> = ["vae", "gqn", "vaesp"]
                    .iter()
                    .filter_map(|&m| {
                        let row = r.reaching.iter().find(|row| row.name == m)?;
                        Some((m, row.mse.mean))
                    })
                    .collect();
                let vaesp = means.iter().find(|(m, _)| *m == "vaesp")?.1;
                (means.len() == 3).then(|| {
                    let (best, _) = means
                        .iter()
                        .min_by(|a, b| a.1.total_cmp(&b.1))
                        .expect("three rows");
                    let tests: Vec<(f64, f64, f64)> = ["vae", "gqn"]
                        .iter()
                        .filter_map(|other| reach_test(r, "vaesp", other))
                        .collect();
                    let p = |other: &str| {
                        reach_test(r, "vaesp", other).map_or("—".into(), |t| format!("{:.1e}", t.2))
                    };
                    let significant = tests.iter().all(|t| t.2 < SIGNIFICANCE);
                    (
                        Outcome::significantly(*best == "vaesp", significant),
                        format!(
                            "best {best}, VAEsp {vaesp:.4} (p = {} against the VAE, {} against the GQN)",
                            p("vae"),
                            p("gqn")
                        ),
                    )
                })
            },
        ),
    ];
    claims.push(judge_claim(
        all,
        &[Bottle, Can],
        "One-step prediction: the VAEsp's SSIM is above the VAE's and the GQN's on bottles and cans (paired Wilcoxon p < 0.05 against each; above one of them only, or without significance, counts as mixed)",
        "bottle 0.854 vs 0.828, 0.748; can 0.880 vs 0.844, 0.868",
        |r| {
            let vae = ssim_test(r, "vaesp", "vae")?;
            let gqn = ssim_test(r, "vaesp", "gqn")?;
            let above = |(a, b, p): (f64, f64, f64)| Outcome::of(a > b, p);
            let outcome = match (above(vae), above(gqn)) {
                (Outcome::Held, Outcome::Held) => Outcome::Held,
                (Outcome::Failed, Outcome::Failed) => Outcome::Failed,
                _ => Outcome::Partly,
            };
            Some((
                outcome,
                format!("{} (VAE); {} (GQN)", versus(vae, 3), versus(gqn, 3)),
            ))
        },
    ));
    claims.push(judge_claim(
        all,
        &[Bowl],
        "One-step prediction: on bowls the VAEsp's SSIM is on par with the VAE's (no significant difference, or within 0.01)",
        "0.902 vs 0.907",
        |r| {
            let t = ssim_test(r, "vaesp", "vae")?;
            Some((
                Outcome::holds((t.0 - t.1).abs() < 0.01 || t.2 >= SIGNIFICANCE),
                versus(t, 3),
            ))
        },
    ));
    claims.push(judge_claim(
        all,
        &[Mug],
        "One-step prediction: on mugs the VAEsp's SSIM is below the VAE's (p < 0.05; below without significance counts as mixed)",
        "0.814 vs 0.874",
        |r| {
            let t = ssim_test(r, "vaesp", "vae")?;
            Some((Outcome::of(t.0 < t.1, t.2), versus(t, 3)))
        },
    ));
    claims.push(disentanglement_claim(all));
    claims
}

/// Figure 3's reading: the VAEsp's latent is more disentangled for bottles than for mugs, judged
/// by both the score and MIG (where they were computed).
fn disentanglement_claim(all: &[CategoryResults]) -> Claim {
    let vaesp = |c: Category| {
        let r = results_of(all, c)?;
        let score = r.disentanglement.get("vaesp")?.score;
        Some((score, r.factor_scores.get("vaesp").map(|f| f.mig)))
    };
    let measures: Vec<(&str, f64, f64)> = match (vaesp(Category::Bottle), vaesp(Category::Mug)) {
        (Some((bottle, bottle_mig)), Some((mug, mug_mig))) => {
            let mut m = vec![("score", bottle, mug)];
            if let (Some(b), Some(m2)) = (bottle_mig, mug_mig) {
                m.push(("MIG", b, m2));
            }
            m
        }
        _ => Vec::new(),
    };
    let outcomes: Vec<Outcome> = measures
        .iter()
        .map(|(_, b, m)| Outcome::holds(b > m))
        .collect();
    Claim {
        claim: "The VAEsp's latent is more disentangled for bottles than for mugs (disentanglement score and MIG, bottle above mug)".into(),
        paper: "Figure 3's violins: bottle dimensions vary with pose or shape alone, mug dimensions with both".into(),
        ours: in_words(
            measures
                .iter()
                .map(|(name, b, m)| format!("{name} bottle {b:.3} vs mug {m:.3}")),
        ),
        verdict: Verdict::of(&outcomes),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::tests::results_with;

    #[test]
    fn verdicts_weigh_the_outcomes_of_every_category() {
        use Outcome::{Failed, Held, Partly};
        assert_eq!(Verdict::of(&[Held, Held]), Verdict::Reproduced);
        assert_eq!(Verdict::of(&[Held, Failed]), Verdict::Mixed);
        assert_eq!(Verdict::of(&[Partly]), Verdict::Mixed);
        assert_eq!(
            Verdict::of(&[Failed, Failed, Failed]),
            Verdict::NotReproduced
        );
        assert_eq!(Verdict::of(&[]), Verdict::Untested);
        assert_eq!(Outcome::of(true, 0.01), Held);
        assert_eq!(Outcome::of(true, 0.2), Partly);
        assert_eq!(Outcome::of(false, 0.01), Failed);
    }

    #[test]
    fn a_model_that_only_ties_no_motion_is_flagged_and_one_that_beats_it_is_not() {
        // 30 paired observations: "good" is better than no motion on every one; "tie" is no
        // motion plus symmetric noise; the mean training image is worse than all.
        let n = 30;
        let base: Vec<f64> = (0..n).map(|i| 0.5 + 0.01 * i as f64).collect();
        let good: Vec<f64> = base.iter().map(|v| v + 0.05).collect();
        let tie: Vec<f64> = base
            .iter()
            .enumerate()
            .map(|(i, v)| v + if i % 2 == 0 { 0.01 } else { -0.01 } * (1.0 + i as f64 / n as f64))
            .collect();
        let worse: Vec<f64> = base.iter().map(|v| v - 0.1).collect();
        // SSIM: higher is better; MSE mirrors it (lower is better).
        let r = results_with(&[
            ("good", &good),
            ("tie", &tie),
            ("no motion", &base),
            ("mean training image", &worse),
        ]);
        let tests = baseline_tests(&r);
        // 2 models × 2 references × 2 figures, in both one-step tables.
        assert_eq!(
            tests
                .iter()
                .filter(|t| t.table == ReportTable::OneStep)
                .count(),
            8
        );
        assert!(failed_tests(&tests, ReportTable::OneStep, "good").is_empty());
        let failed = failed_tests(&tests, ReportTable::OneStep, "tie");
        assert!(!failed.is_empty());
        assert!(
            failed.iter().all(|t| t.reference == "no motion"),
            "the tie beats the worse mean image: {failed:?}"
        );
        let ssim = failed.iter().find(|t| t.figure == Figure::Ssim).unwrap();
        assert!(ssim.test.p_value > SIGNIFICANCE, "{ssim:?}");
    }

    #[test]
    fn the_claims_name_the_paper_and_judge_our_rows() {
        // Reaching: the VAEsp lowest everywhere and far below the GQN; SSIM the reverse of the
        // paper's bottle claim.
        let n = 30;
        let seq = |offset: f64| -> Vec<f64> { (0..n).map(|i| offset + 0.001 * i as f64).collect() };
        let mut r = results_with(&[
            ("vaesp", &seq(0.70)),
            ("vae", &seq(0.80)),
            ("gqn", &seq(0.85)),
        ]);
        r.category = Category::Bottle;
        for (name, offset) in [("vaesp", 0.01), ("vae", 0.02), ("gqn", 0.03)] {
            let values = seq(offset);
            r.reaching.push(crate::eval::ReachRow {
                name: name.into(),
                mse: crate::eval::Stat::of(&values),
                angular_error: crate::eval::Stat::of(&values),
                mse_values: values.clone(),
                angular_values: values,
            });
        }
        let claims = paper_claims(std::slice::from_ref(&r));
        let verdict = |prefix: &str| {
            claims
                .iter()
                .find(|c| c.claim.starts_with(prefix))
                .unwrap_or_else(|| panic!("no claim {prefix}"))
                .verdict
        };
        assert_eq!(
            verdict("The VAEsp reaches better than the GQN"),
            Verdict::Reproduced
        );
        assert_eq!(
            verdict("The disentangled model reaches best"),
            Verdict::Reproduced
        );
        assert_eq!(
            verdict("One-step prediction: the VAEsp's SSIM is above"),
            Verdict::NotReproduced
        );
        // Only bottles were evaluated: the bowl and mug claims are untested, and the cans of the
        // first claim are left out of its count.
        assert_eq!(verdict("One-step prediction: on bowls"), Verdict::Untested);
        assert!(claims[0].ours.starts_with("bottle: 0.0245 vs 0.0445"));
    }
}
