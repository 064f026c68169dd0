//! End-to-end tests of the agent and evaluation stages on the shipped models, the real renderer
//! and the binary.

mod common;

use std::path::{Path, PathBuf};

use common::{failure, succeed};
use shapepose::agent::{Agent, PlanOptions};
use shapepose::camera::{Action, DEFAULT_RADIUS, Viewpoint, ViewpointSampler};
use shapepose::eval::{self, EvalOptions, Protocol, TestObjects, metrics};
use shapepose::mesh::procedural::{self, Category};
use shapepose::model::ComputeDevice;

fn shipped(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("models/paper")
        .join(name)
}

/// Puts the shipped can VAE's checkpoint into `runs/<folder>/model.ckpt` (the folder's name need
/// not match the model: the checkpoint's metadata decides).
fn place_can_vae(runs: &Path, folder: &str) {
    std::fs::create_dir_all(runs.join(folder)).unwrap();
    std::fs::copy(
        shipped("can-vae").join("model.ckpt"),
        runs.join(folder).join("model.ckpt"),
    )
    .unwrap();
}

#[test]
fn a_trained_agent_reaches_preferred_views_better_than_random_actions() {
    // Twelve tasks on unseen test cans: the preferred image shows another instance; the agent
    // plans one action over 2,000 candidates. Its reached view of its own object must be closer
    // to that object's view at the preferred viewpoint than a random candidate's, on average.
    let device = burn::prelude::Device::flex();
    let renderer = common::renderer();
    for model in ["can-vae", "can-vaesp"] {
        let agent = Agent::load(&shipped(model), &device).unwrap();
        let ranges = agent.config().data.viewpoint_ranges();
        let mut sampler = ViewpointSampler::new(ranges, 9).unwrap();
        let (mut planned, mut random) = (Vec::new(), Vec::new());
        for task in 0..12u64 {
            let own = renderer
                .upload(&procedural::instance(Category::Can, 1000 + task))
                .unwrap();
            let other = renderer
                .upload(&procedural::instance(Category::Can, 1020 + task))
                .unwrap();
            let (start, goal) = (sampler.sample(), sampler.sample());
            let preferred = renderer.render_poses(&other, &[goal.pose()]).unwrap();
            let target = renderer.render_poses(&own, &[goal.pose()]).unwrap();
            let observation = renderer.render_poses(&own, &[start.pose()]).unwrap();
            let options = PlanOptions {
                candidates: 2_000,
                seed: task,
                ..PlanOptions::default()
            };
            let plan = agent
                .plan(&observation, &start.pose(), &preferred, &options)
                .unwrap();
            let score = |v: &shapepose::camera::Viewpoint| {
                let reached = renderer.render_poses(&own, &[v.pose()]).unwrap();
                metrics::mse(reached.view(0), target.view(0))
            };
            planned.push(score(&plan.chosen.viewpoint));
            // A random candidate of the same set: the plan's 1,000th.
            let candidates = ViewpointSampler::new(ranges, task)
                .unwrap()
                .sample_many(2_000);
            random.push(score(&candidates[999]));
        }
        let (planned_mean, random_mean) =
            (metrics::mean_std(&planned).0, metrics::mean_std(&random).0);
        assert!(
            planned_mean < 0.8 * random_mean,
            "{model}: planned MSE {planned_mean:.4} vs random {random_mean:.4}"
        );
    }
}

#[test]
fn eval_writes_a_report_that_people_and_programs_can_read() {
    let out = tempfile::tempdir().unwrap();
    let options = EvalOptions {
        runs: Path::new(env!("CARGO_MANIFEST_DIR")).join("models/paper"),
        out: out.path().to_path_buf(),
        categories: vec![Category::Can],
        protocol: Protocol {
            observations: 12,
            meshes: 4,
            candidates: 64,
            reach_steps: 2,
            reach_step_candidates: 32,
            latent_views: 6,
            seed: 1,
            ..Protocol::default()
        },
        test_objects: TestObjects::FromConfig,
        device: ComputeDevice::Cpu,
    };
    let results = eval::evaluate(&options).unwrap();
    assert_eq!(results.len(), 1);
    // The summary `--all` writes: one column per category, the paper's numbers in brackets.
    eval::write_summary(out.path(), &results, 1.0).unwrap();
    let summary = std::fs::read_to_string(out.path().join("summary.md")).unwrap();
    assert!(summary.contains(" | can |"), "{summary}");
    assert!(
        summary.contains("(0.880)") && summary.contains("vaesp vs random"),
        "{summary}"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["categories"][0]["category"], "can");
    let text = std::fs::read_to_string(out.path().join("results.json")).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let rows = json["prediction"].as_array().unwrap();
    let names: Vec<&str> = rows.iter().map(|r| r["name"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        ["vae", "gqn", "vaesp", "no motion", "mean training image"]
    );
    for row in rows {
        assert_eq!(row["mse_values"].as_array().unwrap().len(), 12);
        assert_eq!(row["object_mse_values"].as_array().unwrap().len(), 12);
        let ssim = row["ssim"]["mean"].as_f64().unwrap();
        assert!(ssim > 0.0 && ssim < 1.0, "{row}");
        // The error concentrates on the object: over its silhouette it is larger than over the
        // whole, mostly black and mostly right, image (an all-true mask would make them equal, an
        // inverted one far smaller).
        let (whole, object) = (
            row["mse"]["mean"].as_f64().unwrap(),
            row["object_mse"]["mean"].as_f64().unwrap(),
        );
        assert!(
            object > 1.5 * whole,
            "{}: object {object}, whole {whole}",
            row["name"]
        );
    }
    let reach: Vec<&str> = json["reaching"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        reach,
        [
            "vae",
            "gqn",
            "vaesp",
            "vae + CEM",
            "vaesp + CEM",
            "vae (image space)",
            "vaesp (image space)",
            "vae (encoded views)",
            "vaesp (encoded views)",
            "random",
            "oracle",
            "oracle (azimuth unknown)"
        ]
    );
    // The nearby one-step rows: the same rows over moves of at most 60° azimuth and 30°
    // elevation, where repeating the current view is a harder reference to beat.
    let nearby = json["nearby"].as_array().unwrap();
    let nearby_names: Vec<&str> = nearby.iter().map(|r| r["name"].as_str().unwrap()).collect();
    assert_eq!(nearby_names, names);
    let ssim_of = |rows: &[serde_json::Value], name: &str| {
        rows.iter().find(|r| r["name"] == name).unwrap()["ssim"]["mean"]
            .as_f64()
            .unwrap()
    };
    assert!(ssim_of(nearby, "no motion") > ssim_of(rows, "no motion"));
    // Object colour: per model and the constant guess, whose ratio to itself is 1.
    let colour = json["colour"].as_array().unwrap();
    let colour_names: Vec<&str> = colour.iter().map(|r| r["name"].as_str().unwrap()).collect();
    assert_eq!(colour_names, ["vae", "gqn", "vaesp", "constant guess"]);
    let guess = colour.last().unwrap();
    assert_eq!(guess["ratio_to_constant_guess"].as_f64().unwrap(), 1.0);
    assert!(guess["error"]["mean"].as_f64().unwrap() > 0.01, "{guess}");
    // The oracle picks the best candidate by the true images: nothing over the same candidates
    // does better on any task.
    let values = |name: &str| -> Vec<f64> {
        let row = json["reaching"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["name"] == name)
            .unwrap();
        row["mse_values"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    let oracle = values("oracle");
    for name in [
        "vae",
        "gqn",
        "vaesp",
        "vae (image space)",
        "vaesp (encoded views)",
        "random",
    ] {
        // (Up to the rasteriser's rounding between a batch and a single view.)
        assert!(
            values(name)
                .iter()
                .zip(&oracle)
                .all(|(m, o)| *m >= o - 1e-5),
            "{name}"
        );
    }
    assert_eq!(json["multi_step"].as_array().unwrap().len(), 3);
    assert!(json["disentanglement"]["vaesp"]["slot_score"].is_number());
    // Same seed, same numbers.
    let again = tempfile::tempdir().unwrap();
    eval::evaluate(&EvalOptions {
        out: again.path().to_path_buf(),
        ..options
    })
    .unwrap();
    let strip = |text: &str| -> serde_json::Value {
        let mut v: serde_json::Value = serde_json::from_str(text).unwrap();
        v.as_object_mut().unwrap().remove("seconds");
        v.as_object_mut().unwrap().remove("plan_seconds");
        v
    };
    let second = std::fs::read_to_string(again.path().join("results.json")).unwrap();
    assert_eq!(strip(&text), strip(&second));
    let report = std::fs::read_to_string(out.path().join("report.md")).unwrap();
    for needle in [
        "Table 1",
        "Table 2",
        "Wilcoxon",
        "0.880",
        "swap-grid.png",
        "violin-vaesp.png",
        "## Departures from the paper",
        "paper: 280 for can; here: 280 (all models)",
        "beats both references",
        "on another scale",
        "object SSIM",
    ] {
        assert!(report.contains(needle), "report lacks {needle}");
    }
    // Every row scores each observation's object SSIM (the object is always in the frame), a
    // valid SSIM below the whole image's for the references: the object is where they differ.
    for row in json["prediction"].as_array().unwrap() {
        let object: Vec<f64> = serde_json::from_value(row["object_ssim_values"].clone()).unwrap();
        assert_eq!(object.len(), row["mse_values"].as_array().unwrap().len());
        assert!(
            object.iter().all(|s| (-1.0..=1.0).contains(s)),
            "{object:?}"
        );
        if row["name"] == "no motion" {
            assert!(row["object_ssim"]["mean"].as_f64() < row["ssim"]["mean"].as_f64());
        }
    }
    // Every model row is tested against both one-step references on SSIM and MSE in both
    // one-step tables, and every planner against random actions; no reference against itself.
    let tests = json["baseline_tests"].as_array().unwrap();
    assert_eq!(tests.len(), 3 * 2 * 2 * 2 + 9, "{tests:?}");
    assert!(
        tests
            .iter()
            .all(|t| t["model"] != "no motion" && t["model"] != "random")
    );
    assert_eq!(json["models"]["vaesp"]["recipe"]["tolerance"], 280.0);
    // The image-space rows' candidates are those there are (64 here, below the default 1,000).
    assert_eq!(json["protocol"]["image_space_candidates"], 64);
    // The claims, with a verdict each, lead the summary.
    let summary = std::fs::read_to_string(out.path().join("summary.md")).unwrap();
    assert!(summary.contains("## The paper's claims"), "{summary}");
    // `shapepose report` writes the same report from results.json alone.
    std::fs::remove_file(out.path().join("report.md")).unwrap();
    eval::rewrite(out.path()).unwrap();
    assert_eq!(
        std::fs::read_to_string(out.path().join("report.md")).unwrap(),
        report
    );
    // (Its numbers within a rounding of the last digit: serde_json parses floats to the nearest
    // double or next to it.)
    let rewritten = std::fs::read_to_string(out.path().join("results.json")).unwrap();
    assert_same_numbers(
        &serde_json::from_str(&rewritten).unwrap(),
        &json,
        "results.json",
    );
    for png in [
        "predictions.png",
        "reaching.png",
        "swap-grid.png",
        "violin-vae.png",
    ] {
        image::open(out.path().join(png)).unwrap();
    }
}

#[test]
fn reach_predict_and_compare_print_json() {
    let dir = tempfile::tempdir().unwrap();
    let run = shipped("can-vaesp");
    let run = run.to_str().unwrap();
    let strip = dir.path().join("reach");
    let out = succeed(&[
        "reach",
        "--run",
        run,
        "--instance",
        "1003",
        "--start",
        "-40,10",
        "--preferred",
        "120,45",
        "--preferred-instance",
        "1010",
        "--steps",
        "2",
        "--candidates",
        "500",
        "--out",
        strip.to_str().unwrap(),
    ]);
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let steps = json["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 2);
    // Each step's viewpoint is where its action takes the previous one, and its angular error is
    // that viewpoint's angle to the preferred one (120°, 45°).
    let viewpoint = |v: &serde_json::Value| {
        let number = |key: &str| v[key].as_f64().unwrap() as f32;
        Viewpoint::new(number("azimuth"), number("elevation"), number("radius")).unwrap()
    };
    let preferred = Viewpoint::new(120.0, 45.0, DEFAULT_RADIUS).unwrap();
    let mut previous = Viewpoint::new(-40.0, 10.0, DEFAULT_RADIUS).unwrap();
    for step in steps {
        let action: Vec<f32> = step["action"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a.as_f64().unwrap() as f32)
            .collect();
        let action = Action::from_array(action.try_into().unwrap()).unwrap();
        let reached = viewpoint(&step["viewpoint"]);
        assert!(
            previous
                .pose()
                .apply(&action)
                .approx_eq(&reached.pose(), 1e-3),
            "{step}"
        );
        let error = step["angular_error"].as_f64().unwrap();
        assert!(
            (error - eval::angular_error(&reached, &preferred)).abs() < 1e-3,
            "{step}"
        );
        let mse = step["mse"].as_f64().unwrap();
        assert!(
            mse.is_finite() && mse > 0.0,
            "another can's view differs: {step}"
        );
        previous = reached;
    }
    let trajectory = image::open(strip.join("trajectory.png")).unwrap();
    assert_eq!(trajectory.width(), 4 * 122 + 2); // four tiles and their gutters

    let view = strip.join("start.png");
    let imagined = dir.path().join("next.png");
    let out = succeed(&[
        "predict",
        "--run",
        run,
        "--image",
        view.to_str().unwrap(),
        "--from",
        "-40,10",
        "--to",
        "20,30",
        "--out",
        imagined.to_str().unwrap(),
    ]);
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["belief"]["mean"].as_array().unwrap().len(), 24);
    assert_eq!(json["layout"]["kind"], "shape_pose");
    let out = succeed(&["compare", view.to_str().unwrap(), view.to_str().unwrap()]);
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["mse"], 0.0);
    assert!((json["ssim"].as_f64().unwrap() - 1.0).abs() < 1e-9);
}

/// Rows `first..first + count` of a sheet of 122-pixel tiles (120 and a 2-pixel gutter).
fn sheet_rows(sheet: &image::RgbImage, first: u32, count: u32) -> image::RgbImage {
    let width = sheet.width();
    image::imageops::crop_imm(sheet, 0, first * 122, width, count * 122 + 2).to_image()
}

#[test]
fn a_sheet_draws_each_run_s_predictions_of_the_same_observations_in_the_order_given() {
    let dir = tempfile::tempdir().unwrap();
    let (vaesp, vae) = (shipped("can-vaesp"), shipped("can-vae"));
    let (vaesp, vae) = (vaesp.to_str().unwrap(), vae.to_str().unwrap());
    let sheet = |runs: &[&str], seed: &str, name: &str| {
        let out = dir.path().join(name);
        let mut args = vec![
            "sheet",
            "--category",
            "can",
            "--columns",
            "3",
            "--seed",
            seed,
        ];
        for run in runs {
            args.extend(["--run", run]);
        }
        args.extend(["--out", out.to_str().unwrap()]);
        succeed(&args);
        image::open(&out).unwrap().into_rgb8()
    };
    let both = sheet(&[vaesp, vae], "0", "both.png");
    // Rows: input, truth, the VAEsp, the VAE; three observations.
    assert_eq!(both.dimensions(), (3 * 122 + 2, 4 * 122 + 2));
    let vae_alone = sheet(&[vae], "0", "vae.png");
    assert_eq!(vae_alone.dimensions(), (3 * 122 + 2, 3 * 122 + 2));
    // The same seed draws the same observations, and each run's row is its own wherever it lies.
    assert_eq!(sheet_rows(&both, 0, 2), sheet_rows(&vae_alone, 0, 2));
    assert_eq!(sheet_rows(&both, 3, 1), sheet_rows(&vae_alone, 2, 1));
    let rows: Vec<_> = (0..4).map(|r| sheet_rows(&both, r, 1)).collect();
    for (a, b) in [(0, 1), (1, 2), (1, 3), (2, 3)] {
        assert_ne!(rows[a], rows[b], "rows {a} and {b} are the same picture");
    }
    let other_seed = sheet(&[vae], "1", "seed1.png");
    assert_ne!(sheet_rows(&other_seed, 0, 1), rows[0]);

    let out = dir.path().join("bad.png");
    let out = out.to_str().unwrap();
    let err = failure(&["sheet", "--category", "bottle", "--run", vae, "--out", out]);
    assert!(err.contains("holds a can model"), "{err}");
    let err = failure(&[
        "sheet",
        "--category",
        "can",
        "--run",
        vae,
        "--columns",
        "0",
        "--out",
        out,
    ]);
    assert!(err.contains("1 to 32 columns"), "{err}");
}

#[test]
fn bad_agent_inputs_are_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let run = shipped("can-vae");
    let run = run.to_str().unwrap();
    let not_image = dir.path().join("notes.png");
    std::fs::write(&not_image, b"these are not pixels").unwrap();
    let not_image = not_image.to_str().unwrap();
    let missing = dir.path().join("nowhere");
    let missing = missing.to_str().unwrap();
    let err = failure(&[
        "reach",
        "--run",
        missing,
        "--start",
        "0,0",
        "--preferred",
        "10,10",
    ]);
    assert!(err.contains("does not exist"), "{err}");
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let err = failure(&[
        "predict",
        "--run",
        empty.to_str().unwrap(),
        "--image",
        not_image,
        "--to",
        "1,1",
    ]);
    assert!(err.contains("holds no model.ckpt"), "{err}");
    let err = failure(&["predict", "--run", run, "--image", not_image, "--to", "1,1"]);
    assert!(err.contains("not a PNG or JPEG"), "{err}");
    let err = failure(&[
        "reach",
        "--run",
        run,
        "--start",
        "0,0",
        "--preferred-image",
        not_image,
    ]);
    assert!(err.contains("not a PNG or JPEG"), "{err}");
    let err = failure(&[
        "reach",
        "--run",
        run,
        "--start",
        "0,0",
        "--preferred",
        "5,5",
        "--candidates",
        "0",
    ]);
    assert!(err.contains("candidates must be between 1"), "{err}");
    let err = failure(&[
        "predict", "--run", run, "--image", not_image, "--action", "1,2,3",
    ]);
    assert!(err.contains("expected 7"), "{err}");
    let only_cans = dir.path().join("only-cans");
    place_can_vae(&only_cans, "can-vae");
    let err = failure(&[
        "eval",
        "--category",
        "mug",
        "--runs",
        only_cans.to_str().unwrap(),
        "--out",
        missing,
    ]);
    assert!(err.contains("holds no mug model"), "{err}");
    // A checkpoint of the wrong kind under a folder named for another: the metadata decides.
    let runs = dir.path().join("runs");
    place_can_vae(&runs, "can-vaesp");
    place_can_vae(&runs, "can-vae");
    let err = failure(&[
        "eval",
        "--category",
        "can",
        "--runs",
        runs.to_str().unwrap(),
        "--out",
        missing,
    ]);
    assert!(err.contains("both") && err.contains("vae"), "{err}");
    let huge = dir.path().join("huge.png");
    image::GrayImage::new(9000, 1).save(&huge).unwrap();
    let err = failure(&["compare", huge.to_str().unwrap(), huge.to_str().unwrap()]);
    assert!(err.contains("2048"), "{err}");
    let small = dir.path().join("small.png");
    image::RgbImage::new(7, 5).save(&small).unwrap();
    let out = succeed(&["compare", small.to_str().unwrap(), small.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("\"ssim\""));
}

#[test]
fn eval_takes_its_test_objects_from_a_folder_of_obj_models() {
    let dir = tempfile::tempdir().unwrap();
    let meshes = dir.path().join("meshes");
    for (i, id) in [1003u64, 1017, 1042].iter().enumerate() {
        let folder = meshes.join(format!("can-{i}"));
        std::fs::create_dir_all(&folder).unwrap();
        common::write_obj(
            &procedural::instance(Category::Can, *id),
            &folder.join("model.obj"),
        );
    }
    let runs = dir.path().join("runs");
    place_can_vae(&runs, "can-vae");
    let out = dir.path().join("report");
    succeed(&[
        "eval",
        "--category",
        "can",
        "--runs",
        runs.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--test-meshes",
        meshes.to_str().unwrap(),
        "--observations",
        "6",
        "--meshes",
        "3",
        "--candidates",
        "40",
        "--reach-steps",
        "0",
        "--latent-views",
        "4",
    ]);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    assert_eq!(
        json["test_objects"],
        serde_json::json!(["can-0", "can-1", "can-2"])
    );
    assert_eq!(json["prediction"][0]["name"], "vae");
    assert!(json["multi_step"].as_array().unwrap().is_empty());
    // A folder without OBJ models is an error before anything is computed.
    let empty = dir.path().join("none");
    std::fs::create_dir(&empty).unwrap();
    let err = failure(&[
        "eval",
        "--category",
        "can",
        "--runs",
        runs.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--test-meshes",
        empty.to_str().unwrap(),
    ]);
    assert!(err.contains("holds no OBJ models"), "{err}");
}

#[test]
fn the_closed_loop_closes_in_on_a_preferred_view_whose_truth_is_known() {
    // Scenes whose answer is known: the preferred image is the agent's own unseen test mug seen
    // from a known viewpoint. Each step plans from the posterior of the view just observed; over
    // four steps the reached view must come closer to the preferred one than the first step's,
    // and far closer than the start.
    let device = burn::prelude::Device::flex();
    let renderer = common::renderer();
    let agent = Agent::load(&shipped("mug-vaesp"), &device).unwrap();
    let ranges = agent.config().data.viewpoint_ranges();
    let mut sampler = ViewpointSampler::new(ranges, 21).unwrap();
    let (mut start_mse, mut first_mse, mut last_mse) = (Vec::new(), Vec::new(), Vec::new());
    let (mut first_angle, mut last_angle) = (Vec::new(), Vec::new());
    for task in 0..8u64 {
        let mesh = renderer
            .upload(&procedural::instance(Category::Mug, 1000 + task))
            .unwrap();
        let (start, goal) = (sampler.sample(), sampler.sample());
        let preferred = renderer.render_poses(&mesh, &[goal.pose()]).unwrap();
        let scene = shapepose::agent::Scene {
            renderer,
            mesh: &mesh,
        };
        let options = PlanOptions {
            candidates: 1_000,
            seed: task,
            ..PlanOptions::default()
        };
        let steps = agent.reach(&scene, start, &preferred, 4, &options).unwrap();
        let error =
            |view: &shapepose::render::ImageBatch| metrics::mse(view.view(0), preferred.view(0));
        let start_view = renderer.render_poses(&mesh, &[start.pose()]).unwrap();
        start_mse.push(error(&start_view));
        first_mse.push(error(&steps[0].observation));
        last_mse.push(error(&steps[3].observation));
        first_angle.push(eval::angular_error(&steps[0].viewpoint, &goal));
        last_angle.push(eval::angular_error(&steps[3].viewpoint, &goal));
    }
    let mean = |v: &[f64]| metrics::mean_std(v).0;
    let (start, first, last) = (mean(&start_mse), mean(&first_mse), mean(&last_mse));
    let (first_angle, last_angle) = (mean(&first_angle), mean(&last_angle));
    eprintln!(
        "closed loop MSE start {start:.4}, step 1 {first:.4}, step 4 {last:.4}; angle step 1 {first_angle:.1}°, step 4 {last_angle:.1}°"
    );
    assert!(last < first, "step 4 {last:.4} vs step 1 {first:.4}");
    assert!(last < 0.5 * start, "step 4 {last:.4} vs start {start:.4}");
    assert!(
        last_angle < first_angle,
        "{last_angle:.1}° vs {first_angle:.1}°"
    );
}

/// Asserts that two JSON documents are the same up to the last digit of their numbers.
fn assert_same_numbers(a: &serde_json::Value, b: &serde_json::Value, at: &str) {
    use serde_json::Value;
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!(
                (x - y).abs() <= 1e-12 * x.abs().max(y.abs()),
                "{at}: {x} vs {y}"
            );
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{at}");
            for (i, (x, y)) in x.iter().zip(y).enumerate() {
                assert_same_numbers(x, y, &format!("{at}[{i}]"));
            }
        }
        (Value::Object(x), Value::Object(y)) => {
            assert_eq!(
                x.keys().collect::<Vec<_>>(),
                y.keys().collect::<Vec<_>>(),
                "{at}"
            );
            for (k, v) in x {
                assert_same_numbers(v, &y[k], &format!("{at}.{k}"));
            }
        }
        _ => assert_eq!(a, b, "{at}"),
    }
}

#[test]
fn a_refit_fits_the_planner_s_transition_and_leaves_the_imagined_views_as_they_were() {
    let dir = tempfile::tempdir().unwrap();
    let joint = dir.path().join("joint");
    std::fs::create_dir_all(&joint).unwrap();
    std::fs::copy(
        shipped("can-vaesp").join("model.ckpt"),
        joint.join("model.ckpt"),
    )
    .unwrap();
    let path = |p: &Path| p.to_str().unwrap().to_string();
    // In place, a folder without its training checkpoint would lose its only joint weights.
    let err = failure(&["refit", "--run", &path(&joint)]);
    assert!(err.contains("pass --out"), "{err}");
    let refit = dir.path().join("runs").join("can-vaesp");
    let out = succeed(&[
        "refit",
        "--run",
        &path(&joint),
        "--out",
        &path(&refit),
        "--steps",
        "40",
        "--batch",
        "32",
    ]);
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let (before, after) = (
        json["refit"]["held_out_kl_before"].as_f64().unwrap(),
        json["refit"]["held_out_kl_after"].as_f64().unwrap(),
    );
    assert!(
        after < before,
        "held-out transition KL {before:.2} -> {after:.2}"
    );

    // The planner's belief moves; the encoder and the imagined view do not.
    let device = burn::prelude::Device::flex();
    let (old, new) = (
        Agent::load(&joint, &device).unwrap(),
        Agent::load(&refit, &device).unwrap(),
    );
    assert_eq!(new.meta().refit.unwrap().steps, 40);
    let renderer = common::renderer();
    let can = renderer
        .upload(&procedural::instance(Category::Can, 1004))
        .unwrap();
    let start = Viewpoint::new(-30.0, 20.0, DEFAULT_RADIUS).unwrap();
    let next = Viewpoint::new(50.0, 40.0, DEFAULT_RADIUS).unwrap();
    let view = renderer.render_poses(&can, &[start.pose()]).unwrap();
    let action = start.pose().action_to(&next.pose());
    assert_eq!(old.encode(&view).unwrap(), new.encode(&view).unwrap());
    let (a, b) = (
        old.predict(&view, &start.pose(), &action).unwrap(),
        new.predict(&view, &start.pose(), &action).unwrap(),
    );
    assert_eq!(a.image.as_slice(), b.image.as_slice());
    assert_ne!(a.belief.mean, b.belief.mean);

    // The evaluation says how the model plans.
    let report = dir.path().join("report");
    eval::evaluate(&EvalOptions {
        runs: dir.path().join("runs"),
        out: report.clone(),
        categories: vec![Category::Can],
        protocol: Protocol {
            observations: 4,
            meshes: 2,
            candidates: 16,
            reach_steps: 0,
            latent_views: 4,
            refine_rounds: 0,
            image_space_candidates: 8,
            ..Protocol::default()
        },
        test_objects: TestObjects::FromConfig,
        device: ComputeDevice::Cpu,
    })
    .unwrap();
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report.join("results.json")).unwrap())
            .unwrap();
    assert_eq!(results["models"]["vaesp"]["recipe"]["refit"]["steps"], 40);
    let text = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(
        text.contains("a belief transition fitted to the frozen encoder"),
        "{text}"
    );

    // A refit starts from joint weights, and the GQN has no transition.
    let err = failure(&["refit", "--run", &path(&refit)]);
    assert!(err.contains("refitted already"), "{err}");
    let err = failure(&[
        "refit",
        "--run",
        &path(&shipped("can-gqn")),
        "--out",
        &path(&dir.path().join("gqn")),
    ]);
    assert!(err.contains("GQN"), "{err}");
}
