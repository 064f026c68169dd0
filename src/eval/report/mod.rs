//! `report.md`, `results.json` and the all-category summary: the paper's tables with its own
//! numbers beside ours. [`paper`] holds the paper's figures, `category` writes one category's
//! report and `summary` the tables of all categories side by side.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};

use super::{CategoryResults, PredictionRow, Stat};
use crate::checkpoint::write_atomically;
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

/// Appends a one-step prediction table: MSE, SSIM and object MSE per row, with the paper's
/// numbers for `category` beside the models'.
fn prediction_table(md: &mut String, rows: &[PredictionRow], category: Category) {
    table(
        md,
        &["", "MSE", "SSIM", "object MSE", "paper SSIM", "paper MSE"],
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
    let json = serde_json::json!({
        "seconds": seconds,
        "categories": all.iter().map(|r| serde_json::json!({
            "category": r.category,
            "prediction": r.prediction.iter().map(|row| serde_json::json!({"name": row.name, "mse": row.mse, "ssim": row.ssim, "object_mse": row.object_mse})).collect::<Vec<_>>(),
            "nearby": r.nearby.iter().map(|row| serde_json::json!({"name": row.name, "mse": row.mse, "ssim": row.ssim, "object_mse": row.object_mse})).collect::<Vec<_>>(),
            "colour": r.colour.iter().map(|row| serde_json::json!({"name": row.name, "error": row.error, "ratio_to_constant_guess": row.ratio_to_constant_guess})).collect::<Vec<_>>(),
            "reaching": r.reaching.iter().map(|row| serde_json::json!({"name": row.name, "mse": row.mse, "angular_error": row.angular_error})).collect::<Vec<_>>(),
            "comparisons": r.comparisons,
            "disentanglement": r.disentanglement.iter().map(|(n, d)| (n.clone(), d.score)).collect::<std::collections::BTreeMap<_, _>>(),
        })).collect::<Vec<_>>(),
    });
    write_atomically(
        &out.join("summary.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    write_atomically(
        &out.join("summary.md"),
        summary::summary_markdown(all, seconds).as_bytes(),
    )?;
    Ok(())
}
