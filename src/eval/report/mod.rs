//! `report.md`, `results.json` and the all-category summary: the paper's tables with its own
//! numbers beside ours. [`paper`] holds the paper's figures, `category` writes one category's
//! report and `summary` the tables of all categories side by side.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use super::claims::{BaselineTest, ReportTable, baseline_tests, failed_tests, paper_claims};
use super::{CategoryResults, ModelRecipe, PredictionRow, Stat};
use crate::checkpoint::write_atomically;
use crate::config::TrainConfig;
use crate::mesh::procedural::Category;
use paper::{PAPER_PREDICTION, paper};

mod category;
mod paper;
mod summary;

/// Appends a Markdown table: a header row, its rule, then one row per entry.
fn table(md: &mut String, header: &[&str], rows: impl IntoIterator<Item = Vec<String>>) {
    let _ = writeln!(md, "| {} |", header.join(" | "));
    let _ = writeln!(md, "|{}", " --- |".repeat(header.len()));
    for row in rows {
        let _ = writeln!(md, "| {} |", row.join(" | "));
    }
}

fn stat(s: &Stat, digits: usize) -> String {
    format!("{:.digits$} ± {:.digits$}", s.mean, s.std)
}

/// The flag of `model`'s row in `table`: `yes` where it beats every reference on every figure
/// tested, else what it does not beat, by how much and with which p-value; a dash for rows that
/// were not tested (the references themselves).
fn beats_cell(tests: &[BaselineTest], table: ReportTable, model: &str) -> String {
    if !tests.iter().any(|t| t.table == table && t.model == model) {
        return "—".into();
    }
    let failed = failed_tests(tests, table, model);
    if failed.is_empty() {
        return "yes".into();
    }
    let what: Vec<String> = failed
        .iter()
        .map(|t| {
            format!(
                "{} {} ({:+.4}, p = {:.1e})",
                t.reference,
                t.figure.name(),
                t.mean_difference,
                t.test.p_value
            )
        })
        .collect();
    format!("**no**: {}", what.join("; "))
}

/// Appends a one-step prediction table: MSE, SSIM and object MSE per row, with whether each model
/// beats the references and the paper's numbers for `category` beside the models'.
fn prediction_table(
    md: &mut String,
    rows: &[PredictionRow],
    category: Category,
    tests: &[BaselineTest],
    kind: ReportTable,
) {
    table(
        md,
        &[
            "",
            "MSE",
            "SSIM",
            "object MSE",
            "object SSIM",
            "beats both references",
            "paper SSIM",
            "paper MSE (other scale)",
        ],
        rows.iter().map(|row| {
            let (ps, pm) = paper(&PAPER_PREDICTION, &row.name, category)
                .map_or(("—".into(), "—".into()), |(m, s)| {
                    (format!("{s:.3}"), format!("{m:.3}"))
                });
            vec![
                row.name.clone(),
                stat(&row.mse, 4),
                stat(&row.ssim, 3),
                stat(&row.object_mse, 4),
                row.object_ssim.as_ref().map_or("—".into(), |s| stat(s, 3)),
                beats_cell(tests, kind, &row.name),
                ps,
                pm,
            ]
        }),
    );
}

/// Writes `report.md` and `results.json` of one category into `out`.
pub fn write_category(out: &Path, r: &CategoryResults) -> Result<()> {
    let json = serde_json::to_string_pretty(r).context("results serialise")?;
    write_atomically(&out.join("results.json"), json.as_bytes())?;
    write_atomically(
        &out.join("report.md"),
        category::category_markdown(r).as_bytes(),
    )?;
    Ok(())
}

/// Writes `summary.md` and `summary.json`: the tables of every category side by side.
pub fn write_summary(out: &Path, all: &[CategoryResults], seconds: f64) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let claims = paper_claims(all);
    let json = serde_json::json!({
        "seconds": seconds,
        "claims": claims,
        "categories": all.iter().map(|r| serde_json::json!({
            "category": r.category,
            "prediction": r.prediction.iter().map(|row| serde_json::json!({"name": row.name, "mse": row.mse, "ssim": row.ssim, "object_mse": row.object_mse, "object_ssim": row.object_ssim})).collect::<Vec<_>>(),
            "nearby": r.nearby.iter().map(|row| serde_json::json!({"name": row.name, "mse": row.mse, "ssim": row.ssim, "object_mse": row.object_mse, "object_ssim": row.object_ssim})).collect::<Vec<_>>(),
            "colour": r.colour.iter().map(|row| serde_json::json!({"name": row.name, "error": row.error, "ratio_to_constant_guess": row.ratio_to_constant_guess})).collect::<Vec<_>>(),
            "reaching": r.reaching.iter().map(|row| serde_json::json!({"name": row.name, "mse": row.mse, "angular_error": row.angular_error})).collect::<Vec<_>>(),
            "comparisons": r.comparisons,
            "baseline_tests": r.baseline_tests,
            "disentanglement": r.disentanglement.iter().map(|(n, d)| (n.clone(), d.score)).collect::<std::collections::BTreeMap<_, _>>(),
        })).collect::<Vec<_>>(),
    });
    write_atomically(
        &out.join("summary.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    write_atomically(
        &out.join("summary.md"),
        summary::summary_markdown(all, &claims, seconds).as_bytes(),
    )?;
    Ok(())
}

/// Reads the `results.json` of a category's report folder, with the figures derived from its rows
/// recomputed and each model's recipe read from the `config.toml` beside its checkpoint where the
/// file lacks it.
pub fn read_category(folder: &Path) -> Result<CategoryResults> {
    let path = folder.join("results.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let mut r: CategoryResults = serde_json::from_str(&text).with_context(|| {
        format!(
            "{} is not the results.json of `shapepose eval`",
            path.display()
        )
    })?;
    r.baseline_tests = baseline_tests(&r);
    for (name, model) in &mut r.models {
        if model.recipe.is_some() {
            continue;
        }
        let config = model.checkpoint.with_file_name("config.toml");
        match TrainConfig::load(&config) {
            Ok(config) => model.recipe = Some(ModelRecipe::of(&config)),
            Err(e) => tracing::warn!("{}: the {name}'s recipe is unknown: {e}", path.display()),
        }
    }
    Ok(r)
}

/// What [`rewrite`] wrote.
#[derive(Debug)]
pub struct Rewritten {
    /// Each category written again, and its `report.md` (beside its `results.json`).
    pub reports: Vec<(Category, PathBuf)>,
    /// The `summary.md` written again (beside `summary.json`), where there were several
    /// categories.
    pub summary: Option<PathBuf>,
}

/// Writes the reports under `reports` again from their `results.json` files, without evaluating:
/// a category's folder (holding `results.json`) or the folder of `eval --all` (a folder per
/// category, and the summary when there are several). The figures are the files'; what is
/// derived from them (the tests against the references, the claims' verdicts) is recomputed.
pub fn rewrite(reports: &Path) -> Result<Rewritten> {
    if reports.join("results.json").is_file() {
        let r = read_category(reports)?;
        write_category(reports, &r)?;
        return Ok(Rewritten {
            reports: vec![(r.category, reports.join("report.md"))],
            summary: None,
        });
    }
    let mut all = Vec::new();
    let mut written = Vec::new();
    for category in Category::ALL {
        let folder = reports.join(category.name());
        if folder.join("results.json").is_file() {
            let r = read_category(&folder)?;
            write_category(&folder, &r)?;
            all.push(r);
            written.push((category, folder.join("report.md")));
        }
    }
    anyhow::ensure!(
        !all.is_empty(),
        "{} holds no results.json, neither of one category nor in a folder per category (<category>/results.json) as `shapepose eval --all` writes",
        reports.display()
    );
    let summary = (all.len() > 1).then(|| reports.join("summary.md"));
    if summary.is_some() {
        // The summary's time is the evaluation's, kept from the summary it replaces.
        let seconds = std::fs::read_to_string(reports.join("summary.json"))
            .ok()
            .and_then(|text| serde_json::from_str::<serde_json::Value>(&text).ok())
            .and_then(|json| json["seconds"].as_f64())
            .unwrap_or_else(|| all.iter().map(|r| r.seconds).sum());
        write_summary(reports, &all, seconds)?;
    }
    Ok(Rewritten {
        reports: written,
        summary,
    })
}
