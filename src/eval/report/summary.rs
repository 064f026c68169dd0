//! `summary.md`: the tables of every category side by side, one column per category and one row
//! per model or reference.

use std::fmt::Write as _;

use super::paper::{PAPER_PREDICTION, PAPER_REACHING, paper};
use super::table;
use crate::eval::CategoryResults;
use crate::eval::claims::{Claim, Figure, ReportTable, SIGNIFICANCE, failed_tests};

/// A cell where a category lacks the row.
const MISSING: &str = "—";

/// The mark of a cell whose model does not beat a reference it must beat.
const FLAG: &str = " †";

/// `FLAG` where `model` fails a test of `table` in `r` (on `figure` only, where given).
fn flag(
    r: &CategoryResults,
    table: ReportTable,
    model: &str,
    figure: Option<Figure>,
) -> &'static str {
    let failed = failed_tests(&r.baseline_tests, table, model);
    if failed.iter().any(|t| figure.is_none_or(|f| t.figure == f)) {
        FLAG
    } else {
        ""
    }
}

/// The summary as it is written: the categories it covers and the Markdown so far.
struct Summary<'a> {
    all: &'a [CategoryResults],
    md: String,
}

impl<'a> Summary<'a> {
    /// Appends a section: its title, then a table with one column per category.
    fn section(&mut self, title: &str, rows: Vec<(String, Vec<String>)>) {
        let categories: Vec<String> = self.all.iter().map(|r| r.category.to_string()).collect();
        let header: Vec<&str> = std::iter::once("")
            .chain(categories.iter().map(String::as_str))
            .collect();
        let _ = writeln!(self.md, "## {title}\n");
        table(
            &mut self.md,
            &header,
            rows.into_iter()
                .map(|(name, cells)| std::iter::once(name).chain(cells).collect()),
        );
        let _ = writeln!(self.md);
    }

    /// Appends a paragraph under the last section.
    fn note(&mut self, text: &str) {
        let _ = writeln!(self.md, "{text}\n");
    }

    /// The paper's claims, each with its figures, ours and the verdict.
    fn claims_section(&mut self, claims: &[Claim]) {
        let _ = writeln!(self.md, "## The paper's claims\n");
        table(
            &mut self.md,
            &[
                "claim (and the rule it is judged by)",
                "paper",
                "ours",
                "verdict",
            ],
            claims.iter().map(|c| {
                vec![
                    c.claim.clone(),
                    c.paper.clone(),
                    c.ours.clone(),
                    format!("**{}**", c.verdict.words()),
                ]
            }),
        );
        let _ = writeln!(self.md);
        self.note("*Reproduced*: our figures agree with the claim in every category it is about that was evaluated; *mixed*: in some; *not reproduced*: in none. Every test is a paired two-sided Wilcoxon signed-rank test over the same observations or tasks. The paper's figures are for its ShapeNet models; ours for the models in each `report.md`, whose departures from the paper's protocol that report lists.");
    }

    /// One row per name that any category's `rows_of` holds (in first-seen order), with one
    /// cell per category: the row of that name `format`ted (given the category), or a dash where
    /// the category lacks it.
    fn rows_by_name<T>(
        &self,
        rows_of: impl Fn(&CategoryResults) -> &[T],
        name_of: impl Fn(&T) -> &str,
        format: impl Fn(&CategoryResults, &T) -> String,
    ) -> Vec<(String, Vec<String>)> {
        let mut names: Vec<&str> = Vec::new();
        for row in self.all.iter().flat_map(&rows_of) {
            if !names.contains(&name_of(row)) {
                names.push(name_of(row));
            }
        }
        names
            .iter()
            .map(|&name| {
                let cells = self
                    .all
                    .iter()
                    .map(|r| {
                        rows_of(r)
                            .iter()
                            .find(|row| name_of(row) == name)
                            .map_or(MISSING.into(), |row| format(r, row))
                    })
                    .collect();
                (name.to_string(), cells)
            })
            .collect()
    }

    /// One row per model that any category evaluated, its cells `cell(category, model)`.
    fn rows_by_model(
        &self,
        cell: impl Fn(&CategoryResults, &str) -> String,
    ) -> Vec<(String, Vec<String>)> {
        let mut models: Vec<&str> = Vec::new();
        for name in self.all.iter().flat_map(|r| r.disentanglement.keys()) {
            if !models.contains(&name.as_str()) {
                models.push(name);
            }
        }
        models
            .iter()
            .map(|&m| (m.to_string(), self.all.iter().map(|r| cell(r, m)).collect()))
            .collect()
    }

    /// Table 1's SSIM (with the paper's), MSE and object MSE; then the nearby moves and the
    /// object colour.
    fn prediction_sections(&mut self) {
        let rows = self.rows_by_name(
            |r| &r.prediction,
            |p| &p.name,
            |r, p| {
                let paper = paper(&PAPER_PREDICTION, &p.name, r.category)
                    .map_or(String::new(), |(_, s)| format!(" ({s:.3})"));
                let flag = flag(r, ReportTable::OneStep, &p.name, Some(Figure::Ssim));
                format!("{:.3}{flag}{paper}", p.ssim.mean)
            },
        );
        self.section("One-step SSIM (paper in brackets)", rows);
        let rows = self.rows_by_name(
            |r| &r.prediction,
            |p| &p.name,
            |r, p| {
                let flag = flag(r, ReportTable::OneStep, &p.name, Some(Figure::Mse));
                format!("{:.4}{flag}", p.mse.mean)
            },
        );
        self.section("One-step MSE", rows);
        self.note(&format!("† the model does not beat *no motion* or the *mean training image* on this figure (paired Wilcoxon, p < {SIGNIFICANCE}); its `report.md` says which, by how much and with which p-value. The paper's one-step MSE is on another scale (0.47–0.71), so it is left out."));
        let rows = self.rows_by_name(
            |r| &r.prediction,
            |p| &p.name,
            |_, p| format!("{:.4}", p.object_mse.mean),
        );
        self.section("One-step MSE on the object's own pixels", rows);
        let rows = self.rows_by_name(
            |r| &r.nearby,
            |p| &p.name,
            |r, p| {
                let flag = flag(r, ReportTable::Nearby, &p.name, None);
                format!("{:.3} / {:.4}{flag}", p.ssim.mean, p.mse.mean)
            },
        );
        self.section(
            "Nearby moves (next view within ±60° azimuth, ±30° elevation): one-step SSIM / MSE",
            rows,
        );
        let rows = self.rows_by_name(
            |r| &r.colour,
            |p| &p.name,
            |_, p| format!("{:.4} ({:.2}×)", p.error.mean, p.ratio_to_constant_guess),
        );
        self.section(
            "Object colour error of reconstructions (ratio to the constant guess)",
            rows,
        );
    }

    /// Table 2's MSE (with the paper's) and the VAEsp's test against random actions.
    fn reaching_sections(&mut self) {
        let rows = self.rows_by_name(
            |r| &r.reaching,
            |p| &p.name,
            |r, p| {
                let paper = paper(&PAPER_REACHING, &p.name, r.category)
                    .map_or(String::new(), |(m, _)| format!(" ({m:.4})"));
                let flag = flag(r, ReportTable::Reaching, &p.name, None);
                format!("{:.4}{flag}{paper}", p.mse.mean)
            },
        );
        self.section("Reaching MSE (paper in brackets)", rows);
        self.note("† the planner does not beat a random candidate (paired Wilcoxon, p < 0.05). The paper's reach MSE (0.049–0.125) is on another scale than ours: it lies above even our random candidates' error, so only the orderings of the rows compare, not the values.");
        let p_values = self
            .all
            .iter()
            .map(|r| {
                r.comparisons
                    .iter()
                    .find(|c| c.a == "vaesp" && c.b == "random")
                    .map_or(MISSING.into(), |c| format!("{:.1e}", c.test.p_value))
            })
            .collect();
        self.section(
            "Reaching: p-value of VAEsp against random (Wilcoxon)",
            vec![("vaesp vs random".into(), p_values)],
        );
    }

    /// The disentanglement score and the field's metrics per model.
    fn disentanglement_sections(&mut self) {
        let rows = self.rows_by_model(|r, n| {
            r.disentanglement
                .get(n)
                .map_or(MISSING.into(), |d| format!("{:.3}", d.score))
        });
        self.section("Disentanglement score", rows);
        let rows = self.rows_by_model(|r, n| {
            r.factor_scores.get(n).map_or(MISSING.into(), |f| {
                format!("{:.3} / {:.3} / {:.3}", f.mig, f.dci_disentanglement, f.sap)
            })
        });
        self.section(
            "Against the true factors: MIG / DCI disentanglement / SAP",
            rows,
        );
    }
}

/// The whole `summary.md` of the categories `all`, evaluated in `seconds`.
pub(super) fn summary_markdown(all: &[CategoryResults], claims: &[Claim], seconds: f64) -> String {
    let mut summary = Summary {
        all,
        md: String::new(),
    };
    let _ = writeln!(summary.md, "# Summary of the paper's experiments\n");
    let _ = writeln!(
        summary.md,
        "Written by `shapepose eval --all` in {seconds:.0} s; each category's `report.md` has the protocol, the figures and the significance tests.\n",
    );
    summary.claims_section(claims);
    summary.prediction_sections();
    summary.reaching_sections();
    summary.disentanglement_sections();
    summary.md
}
