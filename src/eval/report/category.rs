//! One category's `report.md`: the protocol, then the paper's experiments in its order.

use std::fmt::Write as _;

use super::paper::{PAPER_REACHING, paper, paper_parameters, paper_tolerance};
use super::{beats_cell, prediction_table, stat, table};
use crate::config::LrSchedule;
use crate::eval::claims::{REACH_REFERENCE, ReportTable, SIGNIFICANCE, paired};
use crate::eval::{CategoryResults, ModelRecipe};

/// The whole `report.md` of one category.
pub(super) fn category_markdown(r: &CategoryResults) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# {}: the paper's experiments\n", r.category);
    let _ = writeln!(
        md,
        "Written by `shapepose eval` in {:.0} s. Every number is in `results.json`; the same command with the same seed and checkpoints gives the same numbers.\n",
        r.seconds
    );
    protocol_section(&mut md, r);
    departures_section(&mut md, r);
    prediction_section(&mut md, r);
    colour_section(&mut md, r);
    reaching_section(&mut md, r);
    disentanglement_section(&mut md, r);
    swap_section(&mut md, r);
    md
}

/// The models, test objects, viewpoint ranges, experiment sizes and planner.
fn protocol_section(md: &mut String, r: &CategoryResults) {
    let p = &r.protocol;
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
    let names = match r.test_objects.as_slice() {
        [only] => only.clone(),
        [first, .., last] => format!("{first} … {last}"),
        [] => String::new(),
    };
    let _ = writeln!(
        md,
        "- test objects: {} ({names}), never seen in training",
        r.test_objects.len()
    );
    let g = &r.ranges;
    let _ = writeln!(
        md,
        "- viewpoints, actions and candidates: uniform azimuth {:?}°, elevation {:?}°, radius {:?} (the models' training ranges); an action is the move to a uniformly random next viewpoint, as in the paper",
        g.azimuth, g.elevation, g.radius
    );
    let _ = writeln!(
        md,
        "- one-step prediction: {} observations (object and both viewpoints drawn at random); reaching: {} tasks × {} candidates, multi-step reaching: {} steps × {} candidates; disentanglement: {}; seed {}\n",
        p.observations,
        p.meshes,
        p.candidates,
        p.reach_steps,
        p.reach_step_candidates,
        if r.test_objects.len() < 2 {
            "not run (one test object)".to_string()
        } else {
            format!("sets of {} views, 5 anchor groups", p.latent_views)
        },
        p.seed
    );

    let _ = writeln!(
        md,
        "- planner: the paper's rows score one uniform draw of candidates by the expected free energy in closed form (the expectation under the predicted belief, which the paper takes at its mean only); the `+ CEM` rows and the multi-step reach refine that draw with {} rounds of the cross-entropy method over the same budget, scoring {}, {}\n",
        p.refine_rounds,
        if p.samples == 0 {
            "by the closed form too".to_string()
        } else {
            format!("by Monte Carlo over {} latents per candidate", p.samples)
        },
        if p.anchor_width_deg > 0.0 {
            format!(
                "with the transition's predictions corrected by its error at staying put, weighted by exp(−(θ / {}°)²) at θ from the camera",
                p.anchor_width_deg
            )
        } else {
            "with the transition's predictions as they are".to_string()
        }
    );
}

/// Every way these models and this protocol depart from the paper's, model by model where they
/// differ.
fn departures_section(md: &mut String, r: &CategoryResults) {
    let _ = writeln!(
        md,
        "## Departures from the paper
"
    );
    let recipes: Vec<(&String, Option<&ModelRecipe>)> = r
        .models
        .iter()
        .map(|(name, m)| (name, m.recipe.as_ref()))
        .collect();
    // One description for all models where they agree, else one per model.
    let per_model = |describe: &dyn Fn(&ModelRecipe) -> String| {
        let described: Vec<(&String, String)> = recipes
            .iter()
            .map(|(name, recipe)| {
                let words = recipe.map_or("(not recorded)".into(), describe);
                (*name, words)
            })
            .collect();
        match described.as_slice() {
            [(_, first), rest @ ..] if rest.iter().all(|(_, w)| w == first) => {
                format!("{first} (all models)")
            }
            _ => described
                .iter()
                .map(|(name, words)| format!("{name} {words}"))
                .collect::<Vec<_>>()
                .join("; "),
        }
    };
    let _ = writeln!(
        md,
        "- **Meshes** — paper: 15 ShapeNet instances per category; here: {}, tested on the {} listed above, which no model saw. ShapeNet cannot be shipped; `eval --test-meshes` evaluates on real meshes.",
        per_model(&|recipe| if recipe.real_meshes {
            "real meshes ([data.meshes])".into()
        } else {
            format!(
                "procedural instances {}–{} ({})",
                recipe.train_instances[0],
                recipe.train_instances[1].saturating_sub(1),
                recipe.train_instances[1] - recipe.train_instances[0]
            )
        }),
        match r.test_objects.len() {
            1 => "test object".to_string(),
            n => format!("{n} test objects"),
        }
    );
    let tolerance = paper_tolerance(r.category);
    let _ = writeln!(
        md,
        "- **GECO tolerance** (sum of squared errors per image) — paper: {tolerance:.0} for {c}; here: {}. Where they differ, the `[geco]` comments of `config/{c}.toml` (the paper's protocol) and `config/general/{c}.toml` (the generalising recipe) say why.",
        per_model(&|recipe| if recipe.chroma_weight == 1.0 {
            format!("{:.0}", recipe.tolerance)
        } else {
            format!(
                "{:.0} with each pixel's chroma error counted {} times",
                recipe.tolerance, recipe.chroma_weight
            )
        }),
        c = r.category,
    );
    let parameters: Vec<String> = r
        .models
        .iter()
        .map(|(name, m)| match paper_parameters(name) {
            Some(theirs) => format!(
                "{name} {} ({:.0}% of the paper's {theirs})",
                m.parameters,
                100.0 * m.parameters as f64 / theirs as f64
            ),
            None => format!("{name} {}", m.parameters),
        })
        .collect();
    let _ = writeln!(
        md,
        "- **Parameters** — {}. The layers are those the paper's text describes; its decoder description is garbled (five widths for six layers) and its three counts cannot all hold for the one decoder the three models share, so the whole gap is in the decoder (docs/training.md).",
        parameters.join("; ")
    );
    let _ = writeln!(
        md,
        "- **Shape swap** — the VAEsp swaps the shape latents of two instances seen from the same viewpoint for every sample of every batch; the paper swaps them at random (which would halve the signal that separates the two latents)."
    );
    // The loss terms beyond the paper's, each named where a model weighs it.
    type Weight = fn(&ModelRecipe) -> f64;
    const POSE_PURPOSE: &str = "so that another instance's view of the preferred viewpoint encodes to the pose latent the agent's own object has there";
    for (name, weight, what, key, purpose) in [
        (
            "Pose agreement",
            (|r| r.pose_agreement) as Weight,
            "the symmetric KL between the pose beliefs of the two instances each sample shows from one viewpoint",
            "geco.pose_agreement",
            POSE_PURPOSE,
        ),
        (
            "Pose contrast",
            |r| r.pose_contrast,
            "the distance between the pose means of the two instances each sample shows from one viewpoint, over the distance between one instance's two viewpoints, in held pose widths",
            "geco.pose_contrast",
            POSE_PURPOSE,
        ),
        (
            "Structural dissimilarity",
            |r| r.ssim_weight,
            "the decoded images' mean 1 − SSIM",
            "geco.ssim_weight",
            "so that images keep the local contrast and structure that the squared error trades for blur",
        ),
    ] {
        if recipes
            .iter()
            .any(|(_, recipe)| recipe.is_some_and(|r| weight(r) != 0.0))
        {
            let _ = writeln!(
                md,
                "- **{name}** — paper: none; here: {}.",
                per_model(&|recipe| if weight(recipe) == 0.0 {
                    "none".into()
                } else {
                    format!(
                        "{what}, weighted {} in the loss (`{key}`), {purpose}",
                        weight(recipe)
                    )
                })
            );
        }
    }
    let _ = writeln!(
        md,
        "- **Training length** — paper: not stated; here: {}.",
        per_model(&|recipe| {
            let length = format!(
                "{} steps × {} samples, {} learning rate",
                recipe.steps,
                recipe.batch_size,
                match recipe.lr_schedule {
                    LrSchedule::Constant => "constant",
                    LrSchedule::Cosine => "cosine",
                }
            );
            match &recipe.init_from {
                None => length,
                Some(from) => format!(
                    "{length}, fine-tuned from the weights of `{}`{}",
                    from.checkpoint.display(),
                    from.step
                        .map_or(String::new(), |step| format!(" (step {step})"))
                ),
            }
        })
    );
    let refitted = recipes
        .iter()
        .any(|(_, recipe)| recipe.is_some_and(|r| r.refit.is_some()));
    if refitted {
        let _ = writeln!(
            md,
            "- **The planner's transition** — paper: the jointly trained transition; here: {}.",
            per_model(&|recipe| match &recipe.refit {
                None => "the jointly trained one (the GQN plans without one)".into(),
                Some(refit) => format!(
                    "a belief transition fitted to the frozen encoder after training (`shapepose refit`: {} steps × {} view pairs{}; held-out transition KL {:.0} → {:.0} nats), the jointly trained one still drawing the imagined views",
                    refit.steps,
                    refit.batch_size,
                    refit.planned_steps.map_or(String::new(), |planned| format!(
                        ", stopped by a signal of {planned} planned"
                    )),
                    refit.held_out_kl_before,
                    refit.held_out_kl_after
                ),
            })
        );
    }
    let _ = writeln!(
        md,
        "- **Seeds** — paper: none stated, one run per model; here: training seed {}, one run per model; this evaluation's seed {}.\n",
        per_model(&|recipe| recipe.seed.to_string()),
        r.protocol.seed
    );
}

/// Table 1 and its nearby-move twin, with their sheets.
fn prediction_section(md: &mut String, r: &CategoryResults) {
    let c = r.category;
    let p = &r.protocol;
    let _ = writeln!(md, "## One-step prediction (Table 1)\n");
    prediction_table(
        md,
        &r.prediction,
        c,
        &r.baseline_tests,
        ReportTable::OneStep,
    );
    let _ = writeln!(
        md,
        "\nSSIM (docs/design.md: 11×11 Gaussian window, σ 1.5) is dominated by the black background at this framing: *no motion* — offering the current view as the next — already scores high, so a model's SSIM means something only by its margin over that row. *Beats both references*: whether the model's SSIM is higher and its MSE lower than both *no motion* and the *mean training image*, each by a paired two-sided Wilcoxon signed-rank test over the same observations at p < {significance}; where not, what it fails to beat, the mean difference (model − reference) and the p-value. The paper's MSE column is on another scale: it cannot be a per-pixel MSE of images in [0, 1] (it is 5–10× an all-black image's error), so compare its SSIM only. *Object MSE* is the error over the object's own pixels in the true next view (its silhouette from a depth render of the same pose), where the background cannot dilute it; *object SSIM* is the SSIM over the windows whose footprint holds a pixel of that silhouette, where the background's windows, which a faint haze costs much, cannot dominate it (— in results written before it existed).\n",
        significance = SIGNIFICANCE
    );
    let _ = writeln!(md, "![one-step predictions](predictions.png)\n");
    let _ = writeln!(
        md,
        "Columns: the first eight test observations. Rows: input view, true next view, then each model's prediction ({}); the nearby sheet below is laid out alike.\n",
        r.prediction
            .iter()
            .map(|p| p.name.as_str())
            .filter(|n| r.models.contains_key(*n))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let _ = writeln!(
        md,
        "### Nearby moves (not in the paper)\n\nThe same rows when the next viewpoint is within ±{}° azimuth and ±{}° elevation of the current one, the steps an agent takes, over {} other observations. *No motion* is a stronger reference here: a model must beat it too.\n",
        crate::eval::NEARBY_AZIMUTH,
        crate::eval::NEARBY_ELEVATION,
        p.observations
    );
    prediction_table(md, &r.nearby, c, &r.baseline_tests, ReportTable::Nearby);
    let _ = writeln!(
        md,
        "\n![nearby one-step predictions](predictions-nearby.png)\n"
    );
}

/// How well each model keeps an object's colour.
fn colour_section(md: &mut String, r: &CategoryResults) {
    let _ = writeln!(
        md,
        "### Object colour (not in the paper)\n\nEach model reconstructs the current view of the one-step observations (a prediction with no camera move); the error is the mean over red, green and blue of the difference between the mean colours over the true object's pixels. *constant guess*: the training objects' mean colour for every object.\n"
    );
    table(
        md,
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
}

/// Table 2, its paired tests, the closed loop, the plan times and the reaching sheet.
fn reaching_section(md: &mut String, r: &CategoryResults) {
    let c = r.category;
    let p = &r.protocol;
    let _ = writeln!(md, "## Reaching a preferred viewpoint (Table 2)\n");
    table(
        md,
        &[
            "",
            "MSE",
            "angular error (°)",
            "beats random",
            "paper MSE (other scale)",
        ],
        r.reaching.iter().map(|row| {
            let paper = paper(&PAPER_REACHING, &row.name, c)
                .map_or("—".into(), |(m, s)| format!("{m:.4} ± {s:.4}"));
            vec![
                row.name.clone(),
                stat(&row.mse, 4),
                stat(&row.angular_error, 1),
                beats_cell(&r.baseline_tests, ReportTable::Reaching, &row.name),
                paper,
            ]
        }),
    );
    reaching_scale_note(md, r);
    let _ = writeln!(
        md,
        "\nThe preferred image shows {}; the MSE is between renders of the agent's own object at the preferred and at the reached viewpoint. *random*: a uniformly random candidate; *oracle*: the candidate whose true render is closest to the target, the best any planner over the same candidates can do (the `+ CEM` rows draw candidates of their own after the first round, so they could beat it); *oracle (azimuth unknown)*: the candidate whose true render is closest on average to the agent's own object seen from the preferred elevation and radius at {} azimuths (its angle: the mean angle to those views), the best a planner over the same candidates can expect that knows everything but the azimuth.{} *Beats random*: a lower MSE than the random candidate by the paired test below at p < 0.05. The VAE and VAEsp score candidates in latent space (the expected negative log density of the predicted latent under the preferred image's posterior, over the VAEsp's pose latent only); the GQN, whose latent does not depend on the viewpoint, in image space (the likelihood of the preferred image under the view it decodes at the candidate pose).{}\n",
        preferred_object_text(r),
        crate::eval::AZIMUTH_BLIND_VIEWS,
        azimuth_blind_note(r),
        image_space_note(r.protocol.image_space_candidates)
    );
    let _ = writeln!(
        md,
        "Paired two-sided Wilcoxon signed-rank tests on the per-task MSE:\n"
    );
    table(
        md,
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
    multi_step_table(md, r);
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
        "Rows: the first four tasks. Columns: the preferred image ({}), the start view, then per model the reached view and the view the model imagined.\n",
        if r.test_objects.len() == 1 {
            "the agent's own object"
        } else {
            "another instance"
        }
    );
}

/// What the oracle that does not know the azimuth bounds: planners that read the pose off another
/// object's view, on objects of revolution whose marks sit at a random azimuth per instance;
/// nothing where the preferred image shows the agent's own object.
fn azimuth_blind_note(r: &CategoryResults) -> &'static str {
    if r.test_objects.len() == 1 {
        " Here the preferred image shows the agent's own object, marks included, so that row bounds nothing."
    } else {
        " On objects of revolution whose marks sit at a random azimuth on each instance (bottles and cans: a label's logo), another object's view says nothing of where the agent's own marks will be, so no planner that reads the pose from another object's view beats that row on average, while the oracle, which renders the agent's own object, can; on plain ones (bowls) the two oracles agree, and on mugs, whose handle gives the azimuth away, it bounds nothing."
    }
}

/// What the reaching tasks' preferred images show: another test instance, or, where the test set
/// holds one object (a real category with one scan), the agent's own object, which leaves out the
/// gap between two instances' pose latents that the other tasks measure too.
fn preferred_object_text(r: &CategoryResults) -> &'static str {
    if r.test_objects.len() == 1 {
        "the agent's own object, the only test object (so these tasks, unlike those of a test set of several objects, do not ask the encoder to place two instances' poses alike)"
    } else {
        "a different test instance"
    }
}

/// The score, slot score and field's metrics per model, and the violin plots.
fn disentanglement_section(md: &mut String, r: &CategoryResults) {
    let _ = writeln!(md, "## Disentanglement (Figure 3, appendix)\n");
    if r.test_objects.len() < 2 {
        let _ = writeln!(
            md,
            "Not measured: the test set holds one object, and separating shape from pose needs views of two.\n"
        );
        return;
    }
    table(
        md,
        &["", "score", "VAEsp slot score"],
        r.disentanglement.iter().map(|(name, d)| {
            let slot = d.slot_score.map_or("—".into(), |s| format!("{s:.3}"));
            vec![name.clone(), format!("{:.3}", d.score), slot]
        }),
    );
    let _ = writeln!(
        md,
        "\nScore: for each latent dimension, the share of its variance due to pose (variance over one shape from {n} poses) against shape (over {n} shapes from one pose), averaged over 5 anchors; `Σ_d w_d |2·share_d − 1|` with `w_d` the dimension's share of the total variance. 1: every dimension varies with the pose alone or with the shape alone; 0: every dimension with both equally. The VAEsp slot score asks in addition that its pose columns carry the pose and its shape columns the shape (1), not the reverse (−1).\n",
        n = r.protocol.latent_views
    );
    factor_metrics_markdown(md, r);
    for name in r.disentanglement.keys() {
        let _ = writeln!(md, "![{name} violins](violin-{name}.png)\n");
    }
}

/// The VAEsp's swap grid, where the category has a VAEsp and the test set two objects to swap.
fn swap_section(md: &mut String, r: &CategoryResults) {
    if r.models.contains_key("vaesp") && r.test_objects.len() >= 2 {
        let _ = writeln!(md, "## Shape–pose swap (Figure 5)\n");
        let _ = writeln!(md, "![swap grid](swap-grid.png)\n");
        let _ = writeln!(
            md,
            "Top row: the views whose pose latent each column takes; left column: the instances whose shape latent each row takes; inside: the VAEsp's decoding of that shape in that pose.\n"
        );
    }
}

/// What the `(image space)` reaching rows are, where the protocol had them.
fn image_space_note(candidates: usize) -> String {
    if candidates == 0 {
        return String::new();
    }
    format!(
        " The `(image space)` rows score the VAE and VAEsp by the GQN's criterion (the view each imagines after the candidate's action) over the first {candidates} of the same candidates, so that they separate what the model does from what the criterion does. The `(encoded views)` rows score the same {candidates} candidates by the model's own latent criterion, but with each candidate's belief the posterior of the agent's object rendered there instead of the transition's prediction: what a transition that predicted the encoder's belief exactly would reach. The gap from the model's row to it is the transition's; the gap from it to the oracle is the encoder's (the preferred image's pose latent is not the one the agent's own object has there)."
    )
}

/// Where Table 2's MSE scale differs from ours: the paper's figures for this category against our
/// random baseline.
fn reaching_scale_note(md: &mut String, r: &CategoryResults) {
    let papers: Vec<f64> = ["vae", "gqn", "vaesp"]
        .iter()
        .filter_map(|m| paper(&PAPER_REACHING, m, r.category).map(|(mse, _)| *mse))
        .collect();
    let random = r.reaching.iter().find(|row| row.name == REACH_REFERENCE);
    let (Some(random), Some(lo), Some(hi)) = (
        random,
        papers.iter().copied().reduce(f64::min),
        papers.iter().copied().reduce(f64::max),
    ) else {
        return;
    };
    let _ = writeln!(
        md,
        "
The paper's reach MSE is on another scale than ours: for {} it is {lo:.4}–{hi:.4}, {:.1}–{:.1}× the error of a random candidate here ({:.4}). Only the orderings of the rows compare, not the values.",
        r.category,
        lo / random.mse.mean,
        hi / random.mse.mean,
        random.mse.mean
    );
}

/// The closed loop's MSE and angle after each step, where the protocol ran it.
fn multi_step_table(md: &mut String, r: &CategoryResults) {
    if r.multi_step.is_empty() {
        return;
    }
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
        md,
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
    closing_in(md, r);
}

/// Whether each model's closed loop ends nearer the goal than its first step took it: the last
/// step's per-task MSE against the first's, by a paired two-sided Wilcoxon test (results written
/// before the per-task values were kept have none, and get no line).
fn closing_in(md: &mut String, r: &CategoryResults) {
    let tests: Vec<String> = r
        .multi_step
        .iter()
        .filter_map(|m| {
            let (first, last) = (m.mse_values.first()?, m.mse_values.last()?);
            if m.mse_values.len() < 2 {
                return None;
            }
            let (mean_difference, test) = paired(last, first)?;
            let lower = last.iter().zip(first).filter(|(l, f)| l < f).count();
            let higher = last.iter().zip(first).filter(|(l, f)| l > f).count();
            Some(format!(
                "{} {mean_difference:+.4}, lower on {lower} and higher on {higher} of {} tasks, p = {:.2e}",
                m.name,
                last.len(),
                test.p_value
            ))
        })
        .collect();
    if !tests.is_empty() {
        let _ = writeln!(
            md,
            "\nThe last step against the first (MSE, paired two-sided Wilcoxon over the tasks): {}.",
            tests.join("; ")
        );
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TrainConfig;
    use crate::eval::{InitFrom, ModelEntry, MultiStep, Stat};
    use crate::mesh::procedural::Category;

    /// A fine-tune's recipe names its source and its pose agreement among the departures; a
    /// recipe without either says nothing of them.
    #[test]
    fn departures_name_a_fine_tune_and_its_pose_agreement() {
        let mut results = crate::eval::tests::results_with(&[]);
        let entry = |recipe: ModelRecipe| ModelEntry {
            checkpoint: "run/model.ckpt".into(),
            step: 3000,
            parameters: 1,
            recipe: Some(recipe),
        };
        let plain = ModelRecipe::of(&TrainConfig::for_category(Category::Bottle));
        results.models.insert("vae".into(), entry(plain.clone()));
        let mut md = String::new();
        departures_section(&mut md, &results);
        assert!(!md.contains("Pose agreement"), "{md}");
        assert!(!md.contains("fine-tuned"), "{md}");

        let tuned = ModelRecipe {
            pose_agreement: 100.0,
            init_from: Some(InitFrom {
                checkpoint: "models/bottle-vaesp/checkpoint.ckpt".into(),
                step: Some(16_000),
            }),
            ..plain
        };
        results.models.insert("vaesp".into(), entry(tuned));
        let mut md = String::new();
        departures_section(&mut md, &results);
        for needle in [
            "**Pose agreement** — paper: none; here: vae none; vaesp the symmetric KL",
            "weighted 100 in the loss",
            "fine-tuned from the weights of `models/bottle-vaesp/checkpoint.ckpt` (step 16000)",
        ] {
            assert!(md.contains(needle), "lacks {needle}: {md}");
        }
    }

    /// The closed loop's line tests its last step against its first on the per-task values: a
    /// loop that lowered every task's error is lower on all ten, at the exact p of ten same-sign
    /// differences (2 / 2^10); results without per-task values get no line.
    #[test]
    fn the_closed_loop_is_tested_last_step_against_first() {
        let mut results = crate::eval::tests::results_with(&[]);
        // Distinct differences (0.0002 t for task t), so that no ties make the test inexact.
        let first: Vec<f64> = (1..=10).map(|t| 0.01 + 0.001 * f64::from(t)).collect();
        let last: Vec<f64> = (1..=10).map(|t| first[t - 1] - 0.0002 * t as f64).collect();
        let steps = [first, vec![0.0; 10], last];
        results.multi_step = vec![MultiStep {
            name: "vaesp".into(),
            mse: steps.iter().map(|v| Stat::of(v)).collect(),
            angular_error: steps.iter().map(|v| Stat::of(v)).collect(),
            mse_values: steps.to_vec(),
            angular_values: steps.to_vec(),
        }];
        let mut md = String::new();
        multi_step_table(&mut md, &results);
        let needle = "vaesp -0.0011, lower on 10 and higher on 0 of 10 tasks, p = 1.95e-3.";
        assert!(md.contains(needle), "lacks {needle}: {md}");
        results.multi_step[0].mse_values.clear();
        let mut md = String::new();
        multi_step_table(&mut md, &results);
        assert!(
            md.contains("| vaesp |") && !md.contains("The last step"),
            "{md}"
        );
    }

    /// A test set of one object (a real category with one scan) says that its reaching tasks show
    /// the agent its own object and that the disentanglement and swap, which need two objects,
    /// were not measured; a test set of two says neither.
    #[test]
    fn a_single_test_object_is_named_and_its_missing_experiments_explained() {
        let mut results = crate::eval::tests::results_with(&[]);
        results
            .models
            .insert("vaesp".into(), crate::eval::tests::model_entry());
        results.test_objects = vec!["ycb_025_mug".into()];
        let md = category_markdown(&results);
        for needle in [
            "- test objects: 1 (ycb_025_mug), never seen",
            "The preferred image shows the agent's own object, the only test object",
            "Columns: the preferred image (the agent's own object)",
            "Not measured: the test set holds one object",
        ] {
            assert!(md.contains(needle), "lacks {needle}: {md}");
        }
        assert!(!md.contains("swap-grid.png"), "{md}");

        results.test_objects = vec!["ycb_002".into(), "ycb_005".into()];
        let md = category_markdown(&results);
        for needle in [
            "- test objects: 2 (ycb_002 … ycb_005)",
            "The preferred image shows a different test instance",
            "swap-grid.png",
        ] {
            assert!(md.contains(needle), "lacks {needle}: {md}");
        }
        assert!(!md.contains("Not measured"), "{md}");
    }
}
