//! `report.md`, `results.json` and the all-category summary: the paper's tables with its own
//! numbers beside ours.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};

use super::{CategoryResults, Stat};
use crate::checkpoint::write_atomically;
use crate::mesh::procedural::Category;

/// The paper's Table 1 (one-step prediction): per model, (MSE, SSIM) means for bottle, bowl, can,
/// mug. Its MSE column is on another scale than a per-pixel mean (0.47–0.71 for images in [0, 1]
/// cannot be a per-pixel MSE of these renders), so only its SSIM is comparable.
const PAPER_PREDICTION: [(&str, [(f64, f64); 4]); 3] = [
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
const PAPER_REACHING: [(&str, [(f64, f64); 4]); 3] = [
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

fn paper<'a>(
    table: &'a [(&str, [(f64, f64); 4]); 3],
    model: &str,
    category: Category,
) -> Option<&'a (f64, f64)> {
    table
        .iter()
        .find(|(m, _)| *m == model)
        .map(|(_, values)| &values[column(category)])
}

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
fn prediction_table(md: &mut String, rows: &[super::PredictionRow], category: Category) {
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
    write_atomically(&out.join("report.md"), category_markdown(r).as_bytes())?;
    Ok(())
}

fn category_markdown(r: &CategoryResults) -> String {
    let c = r.category;
    let p = &r.protocol;
    let mut md = String::new();
    let _ = writeln!(md, "# {c}: the paper's experiments\n");
    let _ = writeln!(
        md,
        "Written by `shapepose eval` in {:.0} s. Every number is in `results.json`; the same command with the same seed and checkpoints gives the same numbers.\n",
        r.seconds
    );
    let _ = writeln!(md, "## Protocol\n");
    let _ = writeln!(md, "- models (checkpoint, training step, parameters):");
    for (name, m) in &r.models {
        let _ = writeln!(
            md,
            "  - {name}: `{}`, step {}, {} parameters",
            m.checkpoint.display(),
            m.step,
            m.parameters
        );
    }
    let _ = writeln!(
        md,
        "- test objects: {} ({} … {}), never seen in training",
        r.test_objects.len(),
        r.test_objects.first().map_or("", String::as_str),
        r.test_objects.last().map_or("", String::as_str)
    );
    let g = &r.ranges;
    let _ = writeln!(
        md,
        "- viewpoints, actions and candidates: uniform azimuth {:?}°, elevation {:?}°, radius {:?} (the models' training ranges); an action is the move to a uniformly random next viewpoint, as in the paper",
        g.azimuth, g.elevation, g.radius
    );
    let _ = writeln!(
        md,
        "- one-step prediction: {} observations (object and both viewpoints drawn at random); reaching: {} tasks × {} candidates, multi-step reaching: {} steps × {} candidates; disentanglement: sets of {} views, 5 anchor groups; seed {}\n",
        p.observations,
        p.meshes,
        p.candidates,
        p.reach_steps,
        p.reach_step_candidates,
        p.latent_views,
        p.seed
    );

    let _ = writeln!(
        md,
        "- planner: the paper's rows score one uniform draw of candidates by the expected free energy in closed form (the expectation under the predicted belief, which the paper takes at its mean only); the `+ CEM` rows and the multi-step reach refine that draw with {} rounds of the cross-entropy method over the same budget, scoring {}\n",
        p.refine_rounds,
        if p.samples == 0 {
            "by the closed form too".to_string()
        } else {
            format!("by Monte Carlo over {} latents per candidate", p.samples)
        }
    );

    let _ = writeln!(md, "## One-step prediction (Table 1)\n");
    prediction_table(&mut md, &r.prediction, c);
    let _ = writeln!(
        md,
        "\nSSIM (docs/design.md: 11×11 Gaussian window, σ 1.5) is dominated by the black background at this framing: *no motion* — offering the current view as the next — already scores high, so a model's SSIM means something only by its margin over that row. The paper's MSE column cannot be a per-pixel MSE of images in [0, 1] (it is 5–10× an all-black image's error); compare its SSIM only. *Object MSE* is the error over the object's own pixels in the true next view (its silhouette from a depth render of the same pose), where the background cannot dilute it.\n"
    );
    let _ = writeln!(md, "![one-step predictions](predictions.png)\n");
    let _ = writeln!(
        md,
        "### Nearby moves (not in the paper)\n\nThe same rows when the next viewpoint is within ±{}° azimuth and ±{}° elevation of the current one, the steps an agent takes, over {} other observations. *No motion* is a stronger reference here: a model must beat it too.\n",
        super::NEARBY_AZIMUTH,
        super::NEARBY_ELEVATION,
        p.observations
    );
    prediction_table(&mut md, &r.nearby, c);
    let _ = writeln!(
        md,
        "\n![nearby one-step predictions](predictions-nearby.png)\n"
    );
    let _ = writeln!(
        md,
        "### Object colour (not in the paper)\n\nEach model reconstructs the current view of the one-step observations (a prediction with no camera move); the error is the mean over red, green and blue of the difference between the mean colours over the true object's pixels. *constant guess*: the training objects' mean colour for every object.\n"
    );
    table(
        &mut md,
        &["", "colour error", "ratio to constant guess"],
        r.colour.iter().map(|row| {
            vec![
                row.name.clone(),
                stat(&row.error, 4),
                format!("{:.2}", row.ratio_to_constant_guess),
            ]
        }),
    );
    let _ = writeln!(md);
    let _ = writeln!(
        md,
        "Columns: the first eight test observations. Rows: input view, true next view, then each model's prediction ({}).\n",
        r.prediction
            .iter()
            .map(|p| p.name.as_str())
            .filter(|n| r.models.contains_key(*n))
            .collect::<Vec<_>>()
            .join(", ")
    );

    let _ = writeln!(md, "## Reaching a preferred viewpoint (Table 2)\n");
    table(
        &mut md,
        &["", "MSE", "angular error (°)", "paper MSE"],
        r.reaching.iter().map(|row| {
            let paper = paper(&PAPER_REACHING, &row.name, c)
                .map_or("—".into(), |(m, s)| format!("{m:.4} ± {s:.4}"));
            vec![
                row.name.clone(),
                stat(&row.mse, 4),
                stat(&row.angular_error, 1),
                paper,
            ]
        }),
    );
    let _ = writeln!(
        md,
        "\nThe preferred image shows a different test instance; the MSE is between renders of the agent's own object at the preferred and at the reached viewpoint. *random*: a uniformly random candidate; *oracle*: the candidate whose true render is closest to the target, the best any planner over the same candidates can do (the `+ CEM` rows draw candidates of their own after the first round, so they could beat it). The VAE and VAEsp score candidates in latent space (the expected negative log density of the predicted latent under the preferred image's posterior, over the VAEsp's pose latent only); the GQN, whose latent does not depend on the viewpoint, in image space (the likelihood of the preferred image under the view it decodes at the candidate pose).\n"
    );
    let _ = writeln!(
        md,
        "Paired two-sided Wilcoxon signed-rank tests on the per-task MSE:\n"
    );
    table(
        &mut md,
        &["a", "b", "mean MSE a − b", "W", "n", "p"],
        r.comparisons.iter().map(|cmp| {
            let exact = if cmp.test.exact { " (exact)" } else { "" };
            vec![
                cmp.a.clone(),
                cmp.b.clone(),
                format!("{:+.4}", cmp.mean_difference),
                cmp.test.statistic.to_string(),
                cmp.test.n.to_string(),
                format!("{:.2e}{exact}", cmp.test.p_value),
            ]
        }),
    );
    if !r.multi_step.is_empty() {
        let _ = writeln!(
            md,
            "\nMulti-step reaching (not in the paper): MSE after each step of a closed loop (plan, move, observe):\n"
        );
        let steps: Vec<String> = (1..=r.multi_step[0].mse.len())
            .map(|s| format!("step {s}"))
            .collect();
        let header: Vec<&str> = std::iter::once("")
            .chain(steps.iter().map(String::as_str))
            .collect();
        table(
            &mut md,
            &header,
            r.multi_step.iter().map(|m| {
                std::iter::once(m.name.clone())
                    .chain(
                        m.mse
                            .iter()
                            .zip(&m.angular_error)
                            .map(|(e, a)| format!("{:.4} ({:.0}°)", e.mean, a.mean)),
                    )
                    .collect()
            }),
        );
    }
    let _ = writeln!(
        md,
        "\nPlanning time, median per plan over {} candidates on this machine's CPU: {}.\n",
        p.candidates,
        r.plan_seconds
            .iter()
            .map(|(n, s)| format!("{n} {:.1} ms", s * 1e3))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let _ = writeln!(md, "![reaching](reaching.png)\n");
    let _ = writeln!(
        md,
        "Rows: the first four tasks. Columns: the preferred image (another instance), the start view, then per model the reached view and the view the model imagined.\n"
    );

    let _ = writeln!(md, "## Disentanglement (Figure 3, appendix)\n");
    table(
        &mut md,
        &["", "score", "VAEsp slot score"],
        r.disentanglement.iter().map(|(name, d)| {
            let slot = d.slot_score.map_or("—".into(), |s| format!("{s:.3}"));
            vec![name.clone(), format!("{:.3}", d.score), slot]
        }),
    );
    let _ = writeln!(
        md,
        "\nScore: for each latent dimension, the share of its variance due to pose (variance over one shape from {n} poses) against shape (over {n} shapes from one pose), averaged over 5 anchors; `Σ_d w_d |2·share_d − 1|` with `w_d` the dimension's share of the total variance. 1: every dimension varies with the pose alone or with the shape alone; 0: every dimension with both equally. The VAEsp slot score asks in addition that its pose columns carry the pose and its shape columns the shape (1), not the reverse (−1).\n",
        n = p.latent_views
    );
    factor_metrics_markdown(&mut md, r);
    for name in r.disentanglement.keys() {
        let _ = writeln!(md, "![{name} violins](violin-{name}.png)\n");
    }
    if r.models.contains_key("vaesp") {
        let _ = writeln!(md, "## Shape–pose swap (Figure 5)\n");
        let _ = writeln!(md, "![swap grid](swap-grid.png)\n");
        let _ = writeln!(
            md,
            "Top row: the views whose pose latent each column takes; left column: the instances whose shape latent each row takes; inside: the VAEsp's decoding of that shape in that pose.\n"
        );
    }
    md
}

/// The table of the field's ground-truth-factor metrics per model, with what each measures.
fn factor_metrics_markdown(md: &mut String, r: &CategoryResults) {
    let Some(first) = r.factor_scores.values().next() else {
        return;
    };
    let _ = writeln!(md, "### Against the true factors (MIG, DCI, SAP)\n");
    let optional = |v: Option<f64>| v.map_or("—".into(), |v| format!("{v:.3}"));
    table(
        md,
        &[
            "",
            "MIG",
            "DCI disentanglement",
            "DCI completeness",
            "DCI informativeness (R²)",
            "object accuracy",
            "SAP",
        ],
        r.factor_scores.iter().map(|(name, f)| {
            vec![
                name.clone(),
                format!("{:.3}", f.mig),
                format!("{:.3}", f.dci_disentanglement),
                format!("{:.3}", f.dci_completeness),
                optional(f.dci_informativeness_r2),
                optional(f.dci_object_accuracy),
                format!("{:.3}", f.sap),
            ]
        }),
    );
    let _ = writeln!(md);
    let mut header = vec![String::from("MIG / SAP per factor")];
    header.extend(first.factors.iter().cloned());
    let header: Vec<&str> = header.iter().map(String::as_str).collect();
    table(
        md,
        &header,
        r.factor_scores.iter().map(|(name, f)| {
            let mut row = vec![name.clone()];
            row.extend(
                f.mig_per_factor
                    .iter()
                    .zip(&f.sap_per_factor)
                    .map(|(m, s)| format!("{m:.2} / {s:.2}")),
            );
            row
        }),
    );
    let _ = writeln!(
        md,
        "\nThe field's metrics, with the definitions of disentanglement_lib (Locatello et al. 2019), on the posterior means of {} random views of the test objects, each view's true factors known: the azimuth as its sine and cosine, the elevation, the radius (continuous; each discretised into 20 bins for MIG) and the object (discrete). MIG (Chen et al. 2018): per factor, the gap in mutual information between the two latent dimensions most informative of it, over the factor's entropy; 1 when one dimension alone carries each factor. DCI (Eastwood & Williams 2018): importances of the dimensions for predicting each factor, here from lasso regressions (the library's gradient-boosted trees are not reimplemented); disentanglement is 1 when each dimension matters for one factor, completeness when each factor rests on one dimension, informativeness how well the factors are predicted (test-set R² of the continuous factors; the object's linear classification accuracy). SAP (Kumar et al. 2018): per factor, the gap between the two dimensions that predict it best on their own. Two ceilings hold for a perfect encoder too: the azimuth's sine and cosine depend on each other (MIG at most about 0.46 each), and with more objects than bins the object's MIG is at most ln 20 / ln objects. The score above measures another thing: how each dimension divides its variance between pose and shape, without naming the factors.\n",
        first.views
    );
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
        summary_markdown(all, seconds).as_bytes(),
    )?;
    Ok(())
}

/// One summary row per name that any category's `rows_of` holds (in first-seen order), with one
/// cell per category: the row of that name `format`ted, or a dash where the category lacks it.
fn rows_by_name<T>(
    all: &[CategoryResults],
    rows_of: impl Fn(&CategoryResults) -> &[T],
    name_of: impl Fn(&T) -> &str,
    format: impl Fn(&T) -> String,
) -> Vec<(String, Vec<String>)> {
    let mut names: Vec<&str> = Vec::new();
    for row in all.iter().flat_map(&rows_of) {
        if !names.contains(&name_of(row)) {
            names.push(name_of(row));
        }
    }
    names
        .iter()
        .map(|&name| {
            let cells = all
                .iter()
                .map(|r| {
                    rows_of(r)
                        .iter()
                        .find(|row| name_of(row) == name)
                        .map_or("—".into(), &format)
                })
                .collect();
            (name.to_string(), cells)
        })
        .collect()
}

fn summary_markdown(all: &[CategoryResults], seconds: f64) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# Summary of the paper's experiments\n");
    let _ = writeln!(
        md,
        "Written by `shapepose eval --all` in {:.0} s; each category's `report.md` has the protocol, the figures and the significance tests.\n",
        seconds
    );
    let header: Vec<String> = all.iter().map(|r| r.category.to_string()).collect();
    let header: Vec<&str> = std::iter::once("")
        .chain(header.iter().map(String::as_str))
        .collect();
    let section = |md: &mut String, title: &str, rows: Vec<(String, Vec<String>)>| {
        let _ = writeln!(md, "## {title}\n");
        table(
            md,
            &header,
            rows.into_iter()
                .map(|(name, cells)| std::iter::once(name).chain(cells).collect()),
        );
        let _ = writeln!(md);
    };
    let names = |rows: Vec<Vec<String>>| -> Vec<String> {
        let mut names: Vec<String> = Vec::new();
        for row in rows.into_iter().flatten() {
            if !names.contains(&row) {
                names.push(row);
            }
        }
        names
    };
    let prediction_names = names(
        all.iter()
            .map(|r| r.prediction.iter().map(|p| p.name.clone()).collect())
            .collect(),
    );
    let cell = |r: &CategoryResults, name: &str, f: &dyn Fn(&super::PredictionRow) -> String| {
        r.prediction
            .iter()
            .find(|p| p.name == name)
            .map_or("—".into(), f)
    };
    section(
        &mut md,
        "One-step SSIM (paper in brackets)",
        prediction_names
            .iter()
            .map(|n| {
                (
                    n.clone(),
                    all.iter()
                        .map(|r| {
                            let paper = paper(&PAPER_PREDICTION, n, r.category)
                                .map_or(String::new(), |(_, s)| format!(" ({s:.3})"));
                            cell(r, n, &|p| format!("{:.3}{paper}", p.ssim.mean))
                        })
                        .collect(),
                )
            })
            .collect(),
    );
    section(
        &mut md,
        "One-step MSE",
        prediction_names
            .iter()
            .map(|n| {
                (
                    n.clone(),
                    all.iter()
                        .map(|r| cell(r, n, &|p| format!("{:.4}", p.mse.mean)))
                        .collect(),
                )
            })
            .collect(),
    );
    section(
        &mut md,
        "One-step MSE on the object's own pixels",
        prediction_names
            .iter()
            .map(|n| {
                (
                    n.clone(),
                    all.iter()
                        .map(|r| cell(r, n, &|p| format!("{:.4}", p.object_mse.mean)))
                        .collect(),
                )
            })
            .collect(),
    );
    section(
        &mut md,
        "Nearby moves (next view within ±60° azimuth, ±30° elevation): one-step SSIM / MSE",
        rows_by_name(
            all,
            |r| &r.nearby,
            |p| &p.name,
            |p| format!("{:.3} / {:.4}", p.ssim.mean, p.mse.mean),
        ),
    );
    section(
        &mut md,
        "Object colour error of reconstructions (ratio to the constant guess)",
        rows_by_name(
            all,
            |r| &r.colour,
            |p| &p.name,
            |p| format!("{:.4} ({:.2}×)", p.error.mean, p.ratio_to_constant_guess),
        ),
    );
    let reach_names = names(
        all.iter()
            .map(|r| r.reaching.iter().map(|p| p.name.clone()).collect())
            .collect(),
    );
    section(
        &mut md,
        "Reaching MSE (paper in brackets)",
        reach_names
            .iter()
            .map(|n| {
                (
                    n.clone(),
                    all.iter()
                        .map(|r| {
                            let paper = paper(&PAPER_REACHING, n, r.category)
                                .map_or(String::new(), |(m, _)| format!(" ({m:.4})"));
                            r.reaching
                                .iter()
                                .find(|p| &p.name == n)
                                .map_or("—".into(), |p| format!("{:.4}{paper}", p.mse.mean))
                        })
                        .collect(),
                )
            })
            .collect(),
    );
    section(
        &mut md,
        "Reaching: p-value of VAEsp against random (Wilcoxon)",
        vec![(
            "vaesp vs random".into(),
            all.iter()
                .map(|r| {
                    r.comparisons
                        .iter()
                        .find(|c| c.a == "vaesp" && c.b == "random")
                        .map_or("—".into(), |c| format!("{:.1e}", c.test.p_value))
                })
                .collect(),
        )],
    );
    let model_names = names(
        all.iter()
            .map(|r| r.disentanglement.keys().cloned().collect())
            .collect(),
    );
    let per_model =
        |md: &mut String, title: &str, cell: &dyn Fn(&CategoryResults, &str) -> String| {
            let rows = model_names
                .iter()
                .map(|n| (n.clone(), all.iter().map(|r| cell(r, n)).collect()))
                .collect();
            section(md, title, rows);
        };
    per_model(&mut md, "Disentanglement score", &|r, n| {
        r.disentanglement
            .get(n)
            .map_or("—".into(), |d| format!("{:.3}", d.score))
    });
    per_model(
        &mut md,
        "Against the true factors: MIG / DCI disentanglement / SAP",
        &|r, n| {
            r.factor_scores.get(n).map_or("—".into(), |f| {
                format!("{:.3} / {:.3} / {:.3}", f.mig, f.dci_disentanglement, f.sap)
            })
        },
    );
    md
}
