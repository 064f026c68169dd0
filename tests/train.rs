//! End-to-end tests of training: the real binary, the real renderer feeding burn's CPU backend,
//! checkpoints on disk, a kill in the middle of a run, and the live metrics endpoint.

mod common;

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::{failure, shapepose, succeed};
use shapepose::camera::Viewpoint;
use shapepose::checkpoint::Checkpoint;
use shapepose::config::TrainConfig;
use shapepose::data::{DataSource, Prefetcher, plan_batch};
use shapepose::mesh::Mesh;
use shapepose::mesh::library::{MeshFiles, MeshLibrary, Split};
use shapepose::mesh::obj::ObjOptions;
use shapepose::mesh::procedural::{Category, instance};
use shapepose::mesh::shapenet;
use shapepose::model::{ComputeDevice, ModelKind};
use shapepose::render::{ImageBatch, RenderSettings, Renderer, VIEW_LEN};
use shapepose::train::{StepMetrics, read_metrics};

fn config() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("config/can.toml")
        .display()
        .to_string()
}

/// Arguments of a small, fast training run of `model` into `out`.
fn small_run(model: &str, out: &Path, steps: u64) -> Vec<String> {
    let config = config();
    let steps = steps.to_string();
    let out = out.display().to_string();
    [
        "train",
        "--config",
        &config,
        "--model",
        model,
        "--batch",
        "4",
        "--steps",
        &steps,
        "--log-every",
        "5",
        "--checkpoint-every",
        "10",
        "--out",
        &out,
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

fn run(args: &[String]) -> std::process::Output {
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    succeed(&refs)
}

fn metrics(dir: &Path) -> Vec<StepMetrics> {
    read_metrics(&dir.join("metrics.jsonl")).expect("metrics.jsonl is readable")
}

#[test]
fn a_short_run_lowers_the_reconstruction_error_and_leaves_its_files() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    run(&small_run("vae", &out, 40));
    let records = metrics(&out);
    let steps: Vec<u64> = records.iter().map(|m| m.step).collect();
    assert_eq!(steps, (1..=8).map(|i| i * 5).collect::<Vec<_>>());
    let geco = TrainConfig::load(Path::new(&config())).unwrap().geco;
    let first = records[0].recon_mse;
    let last = records[records.len() - 1].recon_mse;
    assert!(
        last < 0.8 * first,
        "reconstruction MSE went from {first} to {last}"
    );
    for m in &records {
        // The constraint is the mean per-image SSE of the reconstructions and predictions minus
        // the tolerance, and the total KL is the sum of its two terms.
        let sse = 0.5 * (m.recon_mse + m.pred_mse) * VIEW_LEN as f64;
        assert!(
            (m.constraint - (sse - geco.tolerance)).abs() <= 1e-6 * sse,
            "step {}: constraint {} for a mean SSE of {sse}",
            m.step,
            m.constraint
        );
        assert!(
            (m.kl - (m.kl_prior + m.kl_transition)).abs() <= 1e-9 * m.kl.abs().max(1.0),
            "{m:?}"
        );
    }
    // At initialisation the error is far above the tolerance, so GECO raises λ from its initial
    // value, record after record, for as long as the error stays above it.
    assert!(records[0].constraint > 0.0, "{:?}", records[0]);
    let mut lambda = geco.lambda_init;
    for m in records.iter().take_while(|m| m.constraint > 0.0) {
        assert!(
            m.lambda > lambda,
            "step {}: λ {} did not rise from {lambda}",
            m.step,
            m.lambda
        );
        lambda = m.lambda;
    }
    // The first batch cannot be ready when the loop first asks for it (the render thread must
    // open its device and upload the meshes first), so some of the first steps' time is waiting.
    assert!(
        records[0].data_wait > 1e-3,
        "the first steps waited {} of their time for data",
        records[0].data_wait
    );
    for file in [
        "checkpoint.ckpt",
        "model.ckpt",
        "config.toml",
        "summary.json",
        "recon.png",
        "curves.png",
    ] {
        assert!(out.join(file).is_file(), "{file} missing");
    }
    let recon = image::open(out.join("recon.png")).unwrap();
    // Eight test samples in columns; input, reconstruction, true next view, prediction in rows
    // (tiles of 120 pixels with 2-pixel gutters).
    assert_eq!((recon.width(), recon.height()), (8 * 122 + 2, 4 * 122 + 2));

    let info = run(&["info".into(), out.display().to_string()]);
    let text = String::from_utf8_lossy(&info.stdout);
    for expected in [
        "category:   can",
        "model:      vae",
        "step:       40 of 40",
        "parameters: 267507",
    ] {
        assert!(text.contains(expected), "{expected} not in\n{text}");
    }
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn scrape(port: u16) -> Option<String> {
    let mut stream = TcpStream::connect(("127.0.0.1", port)).ok()?;
    write!(
        stream,
        "GET /metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut response = String::new();
    stream.read_to_string(&mut response).ok()?;
    Some(response)
}

/// The value of the sample `shapepose_train_<name>{...}` in a Prometheus scrape.
fn scraped(response: &str, name: &str) -> Option<f64> {
    let prefix = format!("shapepose_train_{name}{{");
    response
        .lines()
        .find(|l| l.starts_with(&prefix))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse::<f64>().ok())
}

/// The `(step, line)` records of a run's `metrics.jsonl`, as written (a torn last line skipped).
fn metric_lines(dir: &Path) -> Vec<(u64, String)> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .expect("metrics.jsonl is readable")
        .lines()
        .filter_map(|line| {
            let m: StepMetrics = serde_json::from_str(line).ok()?;
            Some((m.step, line.to_string()))
        })
        .collect()
}

/// A record's step and timing-independent values, as exact bits.
type CurvePoint = (u64, [u64; 8], [Option<u64>; 6]);

/// Every value of a record that does not depend on timing, as exact bits. The destructuring names
/// every field, so a field added to the records has to be placed on one side or the other.
fn curve_values(m: &StepMetrics) -> CurvePoint {
    let StepMetrics {
        step,
        loss,
        recon_mse,
        pred_mse,
        kl,
        kl_prior,
        kl_transition,
        lambda,
        constraint,
        steps_per_second: _,
        data_wait: _,
        elapsed_seconds: _,
        learning_rate,
        held_out_mse,
        held_out_kl,
        pose_disagreement,
        pose_contrast,
        structural_dissimilarity,
    } = *m;
    let values = [
        loss,
        recon_mse,
        pred_mse,
        kl,
        kl_prior,
        kl_transition,
        lambda,
        constraint,
    ];
    let optional = [
        learning_rate,
        held_out_mse,
        held_out_kl,
        pose_disagreement,
        pose_contrast,
        structural_dissimilarity,
    ]
    .map(|v| v.map(f64::to_bits));
    (step, values.map(f64::to_bits), optional)
}

#[test]
fn a_killed_run_resumes_where_its_checkpoint_left_it_with_the_same_curve() {
    // `small_run` logs every 5 steps and checkpoints every 10.
    const STEPS: u64 = 30;
    let dir = tempfile::tempdir().unwrap();
    let reference = dir.path().join("reference");
    run(&small_run("vaesp", &reference, STEPS));

    let killed = dir.path().join("killed");
    let port = free_port();
    let mut args = small_run("vaesp", &killed, STEPS);
    args.extend(["--metrics-addr".to_string(), format!("127.0.0.1:{port}")]);
    let mut child = Command::new(env!("CARGO_BIN_EXE_shapepose"))
        .args(&args)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Watch the run through its Prometheus endpoint, as a dashboard would, and kill it (SIGKILL)
    // as soon as it reports its first checkpoint: the counter moves only once the checkpoint of
    // step 10 is on disk, and 20 steps are left then.
    let deadline = Instant::now() + Duration::from_secs(300);
    let mut last = None;
    loop {
        assert!(
            Instant::now() < deadline,
            "no checkpoint reported in 300 s; last scrape {last:?}"
        );
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the run ended ({status}) before it was killed; last scrape {last:?}");
        }
        if let Some(response) = scrape(port) {
            let checkpoints = scraped(&response, "checkpoints_total");
            last = Some((scraped(&response, "step"), checkpoints));
            if checkpoints.is_some_and(|n| n >= 1.0) {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap();
    child.wait().unwrap();

    // The kill landed mid-run: nothing of a finished run is there, and the checkpoint holds a
    // step strictly between the start and the end, on the checkpoint interval.
    for file in ["model.ckpt", "summary.json", "recon.png"] {
        assert!(
            !killed.join(file).exists(),
            "{file} exists: the run had finished when it was killed"
        );
    }
    let checkpoint = Checkpoint::load(&killed.join("checkpoint.ckpt")).unwrap();
    let at = checkpoint.meta.step;
    assert!(
        0 < at && at < STEPS && at.is_multiple_of(10),
        "checkpoint of step {at}"
    );
    assert_eq!(checkpoint.meta.rng.next_step, at);
    let before = metric_lines(&killed);
    let kept: Vec<(u64, String)> = before.iter().filter(|(s, _)| *s <= at).cloned().collect();
    assert_eq!(
        kept.iter().map(|(s, _)| *s).collect::<Vec<_>>(),
        (1..=at / 5).map(|i| i * 5).collect::<Vec<_>>(),
        "the records up to the checkpoint were written before the kill"
    );

    let mut resume = small_run("vaesp", &killed, STEPS);
    resume.push("--resume".into());
    run(&resume);

    // The resumed run kept the records up to its checkpoint exactly as the killed process wrote
    // them, timings included (a run started over would have rewritten them), and logged the rest.
    let after = metric_lines(&killed);
    assert_eq!(
        after.get(..kept.len()),
        Some(&kept[..]),
        "the records up to step {at} were rewritten: the resumed run started over"
    );
    let (a, b) = (metrics(&reference), metrics(&killed));
    let steps = |r: &[StepMetrics]| r.iter().map(|m| m.step).collect::<Vec<_>>();
    assert_eq!(
        steps(&b),
        vec![5, 10, 15, 20, 25, 30],
        "no gaps, no duplicates"
    );
    assert_eq!(steps(&a), steps(&b));
    for (x, y) in a.iter().zip(&b) {
        // Same batches, same noise, same optimiser and GECO state: the same curve, bit for bit.
        assert_eq!(
            curve_values(x),
            curve_values(y),
            "step {}: the resumed run departs from the uninterrupted one\n{x:?}\n{y:?}",
            x.step
        );
    }
    // Training time adds up over the two processes rather than starting again from zero.
    for pair in b.windows(2) {
        assert!(
            pair[1].elapsed_seconds > pair[0].elapsed_seconds,
            "training time went from {} s at step {} to {} s at step {}",
            pair[0].elapsed_seconds,
            pair[0].step,
            pair[1].elapsed_seconds,
            pair[1].step
        );
    }
    let info = run(&["info".into(), killed.display().to_string()]);
    assert!(String::from_utf8_lossy(&info.stdout).contains("step:       30 of 30"));
}

#[test]
fn training_refuses_bad_configs_and_runs_it_would_overwrite() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(config()).unwrap();
    // An edit that did not match would leave a valid config, and a full-length run would start.
    let edit = |from: &str, to: &str| {
        let edited = text.replace(from, to);
        assert_ne!(edited, text, "{from:?} is not in {}", config());
        edited
    };
    let bad: PathBuf = dir.path().join("bad.toml");
    std::fs::write(&bad, edit("tolerance = 280.0", "tolerance = -5.0")).unwrap();
    let bad = bad.display().to_string();
    let out = dir.path().join("out").display().to_string();
    let error = failure(&["train", "--config", &bad, "--model", "vae", "--out", &out]);
    assert!(error.contains("geco.tolerance"), "{error}");

    let typo = dir.path().join("typo.toml");
    std::fs::write(&typo, edit("[train]\n", "[train]\nlearning_rat = 0.1\n")).unwrap();
    let error = failure(&[
        "train",
        "--config",
        &typo.display().to_string(),
        "--model",
        "vae",
        "--out",
        &out,
    ]);
    assert!(error.contains("learning_rat"), "{error}");

    let config = config();
    let missing = failure(&[
        "train",
        "--config",
        "no/such.toml",
        "--model",
        "vae",
        "--out",
        &out,
    ]);
    assert!(missing.contains("no/such.toml"), "{missing}");
    let unknown = shapepose(&[
        "train", "--config", &config, "--model", "vqvae", "--out", &out,
    ]);
    assert!(String::from_utf8_lossy(&unknown.stderr).contains("vqvae"));

    let run_dir = dir.path().join("run");
    run(&small_run("gqn", &run_dir, 5));
    let args = small_run("gqn", &run_dir, 5);
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let error = failure(&refs);
    assert!(error.contains("--resume"), "{error}");
    let error = failure(&["info", &dir.path().display().to_string()]);
    assert!(error.contains("checkpoint.ckpt"), "{error}");
}

#[test]
fn bench_train_prints_step_phases_and_images_per_second() {
    let out = succeed(&[
        "bench",
        "train",
        "--model",
        "gqn",
        "--batch",
        "2",
        "--steps",
        "2",
        "--warmup",
        "0",
        "--ssim-weight",
        "1000",
    ]);
    let text = String::from_utf8_lossy(&out.stdout);
    for expected in [
        "forward",
        "backward",
        "adam",
        "step",
        "images/s",
        "291779 parameters",
        "SSIM weight 1000",
    ] {
        assert!(text.contains(expected), "{expected} not in\n{text}");
    }
}

fn tensor_values<const D: usize>(t: burn::tensor::Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec().unwrap()
}

#[test]
fn a_prefetched_batch_holds_the_planned_instances_at_the_planned_viewpoints_in_order() {
    // The VAEsp's data, as a run of it would draw them, on mugs: the handle makes every
    // viewpoint of an instance look different.
    let mut config = TrainConfig::load(Path::new(&config())).unwrap();
    config.category = Category::Mug;
    config.train.batch_size = 3;
    let objects = Arc::new(MeshLibrary::open(config.mesh_selection()).unwrap());
    let source = DataSource::for_run(&config, ModelKind::Vaesp, objects);
    assert_prefetched_batches_match_their_plans(&source, &|id| instance(Category::Mug, id));
}

/// Writes mug models in the ShapeNetCore v2 layout under `root` (procedural mugs saved as OBJ
/// files, each normalised as ShapeNet's are) and returns their model ids.
fn write_shapenet_mugs(root: &Path, ids: &[&str], first_instance: u64) -> Vec<String> {
    ids.iter()
        .zip(first_instance..)
        .map(|(id, instance_id)| {
            let path = shapenet::model_path(root, Category::Mug, id);
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            common::write_obj(&instance(Category::Mug, instance_id), &path);
            id.to_string()
        })
        .collect()
}

/// A mug config whose objects are ShapeNet models under `root`.
fn shapenet_config(root: &Path, train_ids: &[String], test_ids: &[String]) -> TrainConfig {
    let mut config = TrainConfig::for_category(Category::Mug);
    config.data.train_instances = [0, train_ids.len() as u64];
    config.data.test_instances = [0, test_ids.len() as u64];
    config.data.meshes = Some(MeshFiles::ShapeNet {
        root: root.to_path_buf(),
        train_ids: train_ids.to_vec(),
        test_ids: test_ids.to_vec(),
        triangle_budget: shapepose::mesh::DEFAULT_TRIANGLE_BUDGET,
    });
    config.validate().unwrap();
    config
}

#[test]
fn a_run_configured_with_a_shapenet_folder_trains_on_those_models() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ShapeNetCore.v2");
    // Mugs 3–5 of the generator, saved as ShapeNet models: not the procedural ids 0–2 that a
    // run without [data.meshes] would draw.
    let train = write_shapenet_mugs(&root, &["m-a", "m-b", "m-c"], 3);
    let test = write_shapenet_mugs(&root, &["t-a", "t-b"], 1010);
    let mut config = shapenet_config(&root, &train, &test);
    config.train.batch_size = 3;
    let objects = Arc::new(MeshLibrary::open(config.mesh_selection()).unwrap());
    assert_eq!(objects.ids(Split::Train), [0, 3]);
    let names: Vec<String> = objects
        .named_meshes(Split::Test)
        .into_iter()
        .map(|(n, _)| n)
        .collect();
    assert_eq!(names, test);
    let source = DataSource::for_run(&config, ModelKind::Vaesp, objects);
    // The reference loads each model straight from its file.
    let from_disk = |id: u64| {
        shapenet::load_model(
            &root,
            Category::Mug,
            &train[id as usize],
            &ObjOptions::default(),
        )
        .unwrap()
    };
    assert_prefetched_batches_match_their_plans(&source, &from_disk);
    // And those are not the procedural instances of the same ids.
    let reference = common::renderer();
    let pose = [Viewpoint::new(30.0, 20.0, 1.6).unwrap().pose()];
    let disk = reference.upload(&from_disk(0)).unwrap();
    let procedural = reference.upload(&instance(Category::Mug, 0)).unwrap();
    assert!(!common::same_render(
        reference.render_poses(&disk, &pose).unwrap().view(0),
        reference.render_poses(&procedural, &pose).unwrap().view(0),
    ));
}

#[test]
fn train_and_eval_take_their_objects_from_the_configs_shapenet_folder() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ShapeNetCore.v2");
    let train = write_shapenet_mugs(&root, &["m-a", "m-b"], 3);
    let test = write_shapenet_mugs(&root, &["t-a", "t-b"], 1010);
    let config_path = dir.path().join("shapenet.toml");
    let write_config = |train_ids: &[String]| {
        let text = shapenet_config(&root, train_ids, &test).to_toml();
        std::fs::write(&config_path, text).unwrap();
    };
    let config_arg = config_path.display().to_string();
    let run_dir = dir.path().join("runs/mug-vae");
    let args = |out: &Path| -> Vec<String> {
        let mut args = small_run("vae", out, 4);
        args[2] = config_arg.clone();
        args
    };

    // A model id with no file is refused before anything trains, naming the file it expected.
    let missing = [train.clone(), vec!["gone".to_string()]].concat();
    write_config(&missing);
    let refs: Vec<String> = args(&run_dir);
    let err = failure(&refs.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(
        err.contains("no ShapeNet model 'gone'") && err.contains("model_normalized.obj"),
        "{err}"
    );
    assert!(!run_dir.join("model.ckpt").exists());

    write_config(&train);
    run(&args(&run_dir));
    let checkpoint = Checkpoint::load(&run_dir.join("model.ckpt")).unwrap();
    assert_eq!(checkpoint.meta.step, 4);
    assert!(matches!(
        checkpoint.meta.config.data.meshes,
        Some(MeshFiles::ShapeNet { .. })
    ));

    // The evaluation of that run draws the config's test models, and names them.
    let report = dir.path().join("report");
    let runs = dir.path().join("runs").display().to_string();
    let report_arg = report.display().to_string();
    succeed(&[
        "eval",
        "--category",
        "mug",
        "--runs",
        &runs,
        "--out",
        &report_arg,
        "--observations",
        "4",
        "--meshes",
        "2",
        "--candidates",
        "20",
        "--latent-views",
        "3",
    ]);
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report.join("results.json")).unwrap())
            .unwrap();
    assert_eq!(results["test_objects"], serde_json::json!(["t-a", "t-b"]));
}

/// Checks two prefetched VAEsp batches of `source` against independent renders of `mesh(id)` at
/// the planned viewpoints, block by block, and the tensors built from them.
fn assert_prefetched_batches_match_their_plans(source: &DataSource, mesh: &dyn Fn(u64) -> Mesh) {
    assert!(source.with_partner);
    // An independent renderer with the run's settings draws each planned view on its own.
    let reference = Renderer::new(RenderSettings {
        msaa_samples: source.msaa,
        ..RenderSettings::default()
    })
    .unwrap();
    let render = |id: u64, at: [Viewpoint; 2]| -> ImageBatch {
        let mesh = reference.upload(&mesh(id)).unwrap();
        reference
            .render_poses(&mesh, &at.map(|v| v.pose()))
            .unwrap()
    };
    let (device, _) = ComputeDevice::Cpu.open(false).unwrap();

    let first_step = 7;
    let mut prefetcher = Prefetcher::start(source.clone(), None, first_step, 2);
    for step in first_step..first_step + 2 {
        let (batch, _) = prefetcher.next_batch().unwrap();
        assert_eq!(batch.step, step);
        assert_eq!(batch.plans, plan_batch(source, step));
        assert_eq!(batch.len(), source.batch_size);
        let (partner_first, partner_next) = batch.partner.as_ref().expect("partner views");
        let blocks = [
            ("first", &batch.first),
            ("next", &batch.next),
            ("partner first", partner_first),
            ("partner next", partner_next),
        ];
        for block in &blocks {
            assert_eq!(block.1.len(), batch.len() * VIEW_LEN, "{}", block.0);
        }
        for (i, plan) in batch.plans.iter().enumerate() {
            let partner = plan.partner.expect("a VAEsp sample has a partner");
            assert_ne!(partner, plan.instance, "step {step} sample {i}");
            // What each block must hold: the instance at its first and next viewpoints, then
            // the partner at exactly the same two viewpoints.
            let own = render(plan.instance, [plan.first, plan.next]);
            let other = render(partner, [plan.first, plan.next]);
            let expected = [own.view(0), own.view(1), other.view(0), other.view(1)];
            for (k, (name, values)) in blocks.iter().enumerate() {
                let got = &values[i * VIEW_LEN..(i + 1) * VIEW_LEN];
                assert!(
                    common::same_render(got, expected[k]),
                    "step {step} sample {i}: the {name} view is not the planned render"
                );
                // The four renders all differ, so a block in another's place would be caught.
                for (j, other) in expected.iter().enumerate().filter(|(j, _)| *j != k) {
                    assert!(
                        !common::same_render(got, other),
                        "step {step} sample {i}: the {name} view looks like the {} one",
                        blocks[j].0
                    );
                }
            }
        }

        // The tensors the models get are those views and the planned poses, block for block.
        let observations = batch.to_observations(&device);
        let (first, next) = observations.partner.expect("partner tensors");
        let tensors = [observations.first, observations.next, first, next];
        for ((name, values), tensor) in blocks.iter().zip(tensors) {
            assert!(
                tensor_values(tensor) == **values,
                "step {step}: the {name} tensor is not the {name} block"
            );
        }
        let poses = |f: &dyn Fn(&shapepose::data::SamplePlan) -> [f32; 7]| -> Vec<f32> {
            batch.plans.iter().flat_map(f).collect()
        };
        assert_eq!(
            tensor_values(observations.first_pose),
            poses(&|p| p.first.pose().to_array())
        );
        assert_eq!(
            tensor_values(observations.next_pose),
            poses(&|p| p.next.pose().to_array())
        );
        assert_eq!(
            tensor_values(observations.action),
            poses(&|p| p.first.pose().action_to(&p.next.pose()).to_array())
        );
    }
}

/// `args` with the value after `flag` replaced by `value`.
fn with_value(mut args: Vec<String>, flag: &str, value: &str) -> Vec<String> {
    let at = args.iter().position(|a| a == flag).expect("flag present") + 1;
    args[at] = value.to_string();
    args
}

/// Starts the binary with `args`, its stderr written to `log` (read after it ends).
fn spawn(args: &[String], log: &Path) -> std::process::Child {
    spawn_program(env!("CARGO_BIN_EXE_shapepose"), &[], args, log)
}

fn spawn_program(
    program: &str,
    before: &[&str],
    args: &[String],
    log: &Path,
) -> std::process::Child {
    Command::new(program)
        .args(before)
        .args(args)
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .unwrap()
}

/// Waits until the run in `dir` has logged a record at or past `step`, failing if `child` ends.
fn wait_for_step(child: &mut std::process::Child, dir: &Path, step: u64) {
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        assert!(Instant::now() < deadline, "no step {step} in 300 s");
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the run ended ({status}) before step {step}");
        }
        let logged = read_metrics(&dir.join("metrics.jsonl"))
            .ok()
            .and_then(|r| r.last().map(|m| m.step));
        if logged.is_some_and(|s| s >= step) {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn send(pid: u32, signal: i32) {
    // SAFETY: `kill` has no memory effects; the pid is a child of this test.
    assert_eq!(
        unsafe { libc::kill(pid as i32, signal) },
        0,
        "kill({pid}, {signal})"
    );
}

/// Runs a command that must succeed, with its info log, and returns its output.
fn run_logged(args: &[String]) -> std::process::Output {
    let out = Command::new(env!("CARGO_BIN_EXE_shapepose"))
        .args(args)
        .env("RUST_LOG", "info")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Runs a command that must fail (see [`common::failure`]).
fn refused(args: &[String]) -> String {
    failure(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

fn steps_of(dir: &Path) -> Vec<u64> {
    metrics(dir).iter().map(|m| m.step).collect()
}

#[test]
fn sigint_and_sigterm_finish_the_step_checkpoint_it_and_the_run_resumes_from_there() {
    for (signal, name, code) in [
        (libc::SIGINT, "SIGINT", 130),
        (libc::SIGTERM, "SIGTERM", 143),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        // No periodic checkpoint before step 100,000: the only one can come from the signal.
        let args = with_value(
            small_run("vae", &out, 100_000),
            "--checkpoint-every",
            "100000",
        );
        let log = dir.path().join("stderr.log");
        let mut child = spawn(&args, &log);
        wait_for_step(&mut child, &out, 12);
        send(child.id(), signal);
        let status = child.wait().unwrap();
        let stderr = std::fs::read_to_string(&log).unwrap();
        assert_eq!(status.code(), Some(code), "{name}: {status}\n{stderr}");

        let at = Checkpoint::load(&out.join("checkpoint.ckpt"))
            .unwrap()
            .meta
            .step;
        assert!(
            (12..100_000).contains(&at),
            "{name}: checkpoint of step {at}"
        );
        assert!(
            stderr.contains(&format!("stopped by {name} at step {at} of 100000"))
                && stderr.contains("--resume"),
            "{stderr}"
        );
        assert!(!out.join("model.ckpt").exists());

        // The resumed run starts at that step: its records carry on after the last one written
        // before the signal, without a gap or a repeat, and it ends where asked.
        let before = steps_of(&out);
        let resume = [
            with_value(
                small_run("vae", &out, 100_000),
                "--steps",
                &(at + 7).to_string(),
            ),
            vec!["--resume".into()],
        ]
        .concat();
        let resumed = run_logged(&resume);
        // Loading the checkpoint for the CPU starts no wgpu runtime (whose GL probe logs an
        // EGL error on machines without a GL driver).
        assert!(
            !String::from_utf8_lossy(&resumed.stderr).contains("ERROR"),
            "{}",
            String::from_utf8_lossy(&resumed.stderr)
        );
        assert!(
            String::from_utf8_lossy(&resumed.stderr)
                .contains(&format!("resuming vae at step {at} from")),
            "{}",
            String::from_utf8_lossy(&resumed.stderr)
        );
        let after = steps_of(&out);
        assert_eq!(&after[..before.len()], &before[..]);
        assert!(after.windows(2).all(|w| w[0] < w[1]), "{after:?}");
        assert_eq!(*after.last().unwrap(), at + 7);
        assert_eq!(
            Checkpoint::load(&out.join("model.ckpt")).unwrap().meta.step,
            at + 7
        );
    }
}

/// `train --refit` ends a finished VAE run with its planner's transition fitted to the encoder;
/// resumed once finished, the run is not refitted again (its model.ckpt stays byte for byte); a
/// GQN, which has no transition, finishes unrefitted.
#[test]
fn train_with_refit_ends_with_the_planners_transition_fitted_once() {
    let dir = tempfile::tempdir().unwrap();
    let with_refit = |mut args: Vec<String>| {
        args.extend(["--refit", "--refit-steps", "2"].map(String::from));
        run(&args)
    };
    let refit_of = |out: &Path| {
        Checkpoint::load(&out.join("model.ckpt"))
            .unwrap()
            .meta
            .refit
    };

    let refit_line = |output: &std::process::Output| {
        String::from_utf8_lossy(&output.stdout).contains("\"refit\":")
    };

    let vae = dir.path().join("vae");
    assert!(refit_line(&with_refit(small_run("vae", &vae, 4))));
    let refit = refit_of(&vae).expect("the finished VAE is refitted");
    assert_eq!((refit.steps, refit.planned_steps), (2, None));
    let model = std::fs::read(vae.join("model.ckpt")).unwrap();
    let resume = ["train", "--resume", "--out", &vae.display().to_string()].map(String::from);
    assert!(!refit_line(&with_refit(resume.to_vec())));
    assert_eq!(std::fs::read(vae.join("model.ckpt")).unwrap(), model);

    let gqn = dir.path().join("gqn");
    assert!(!refit_line(&with_refit(small_run("gqn", &gqn, 2))));
    assert!(refit_of(&gqn).is_none());
}

/// SIGTERM stops a refit after its current step, which writes the transition fitted so far and
/// records the steps it took of those planned, unless that would replace a finished refit; the
/// exit code says which signal.
#[test]
fn a_refit_stopped_by_sigterm_writes_what_it_fitted_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let joint = dir.path().join("joint");
    std::fs::create_dir_all(&joint).unwrap();
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/paper/can-vaesp/model.ckpt");
    std::fs::copy(shipped, joint.join("model.ckpt")).unwrap();
    let refit_into = |out: &Path, steps: &str| {
        [
            "refit",
            "--run",
            &joint.display().to_string(),
            "--out",
            &out.display().to_string(),
            "--steps",
            steps,
            "--batch",
            "4",
        ]
        .map(String::from)
    };
    let stopped = |out: &Path| {
        let log = out.with_extension("log");
        let mut child = spawn(&refit_into(out, "100000"), &log);
        let deadline = Instant::now() + Duration::from_secs(300);
        // The first progress line comes after the first steps.
        while !std::fs::read_to_string(&log)
            .unwrap()
            .contains("refit: steps")
        {
            assert!(Instant::now() < deadline, "no refit step in 300 s");
            assert!(child.try_wait().unwrap().is_none(), "the refit ended early");
            std::thread::sleep(Duration::from_millis(50));
        }
        send(child.id(), libc::SIGTERM);
        let status = child.wait().unwrap();
        let stderr = std::fs::read_to_string(&log).unwrap();
        assert_eq!(status.code(), Some(143), "{status}\n{stderr}");
        stderr
    };
    let refit_of = |out: &Path| {
        Checkpoint::load(&out.join("model.ckpt"))
            .unwrap()
            .meta
            .refit
            .unwrap()
    };

    let partial = dir.path().join("partial");
    let stderr = stopped(&partial);
    assert!(
        stderr.contains("of 100000 steps; writing the transition"),
        "{stderr}"
    );
    let refit = refit_of(&partial);
    assert!((1..100_000).contains(&refit.steps), "{refit:?}");
    assert_eq!(refit.planned_steps, Some(100_000));

    // A finished refit is not replaced by a stopped one.
    let finished = dir.path().join("finished");
    run(&refit_into(&finished, "3"));
    let stderr = stopped(&finished);
    assert!(
        stderr.contains("holds a finished refit") && stderr.contains("nothing was written"),
        "{stderr}"
    );
    let refit = refit_of(&finished);
    assert_eq!((refit.steps, refit.planned_steps), (3, None));
}

#[test]
fn a_run_started_as_pid_1_of_a_new_pid_namespace_stops_on_sigterm() {
    // SAFETY: `geteuid` only reads the process's credentials.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("skipped: a new PID namespace needs root (CI runs as root)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let args = small_run("vae", &out, 100_000);
    let log = dir.path().join("stderr.log");
    let mut unshare = spawn_program(
        "unshare",
        &["--fork", "--pid", "--kill-child", "--"],
        &[
            vec![env!("CARGO_BIN_EXE_shapepose").to_string()],
            args.clone(),
        ]
        .concat(),
        &log,
    );
    wait_for_step(&mut unshare, &out, 8);
    // The trainer is the child of `unshare`, and PID 1 inside its namespace.
    let children =
        std::fs::read_to_string(format!("/proc/{0}/task/{0}/children", unshare.id())).unwrap();
    let trainer: u32 = children.split_whitespace().next().unwrap().parse().unwrap();
    let status = std::fs::read_to_string(format!("/proc/{trainer}/status")).unwrap();
    let ns_pid = status
        .lines()
        .find(|l| l.starts_with("NSpid:"))
        .and_then(|l| l.split_whitespace().last())
        .unwrap();
    assert_eq!(ns_pid, "1", "{status}");

    send(trainer, libc::SIGTERM);
    let deadline = Instant::now() + Duration::from_secs(60);
    let exit = loop {
        if let Some(exit) = unshare.try_wait().unwrap() {
            break exit;
        }
        assert!(Instant::now() < deadline, "PID 1 ignored SIGTERM for 60 s");
        std::thread::sleep(Duration::from_millis(20));
    };
    let stderr = std::fs::read_to_string(&log).unwrap();
    assert_eq!(exit.code(), Some(143), "{exit}\n{stderr}");
    assert!(stderr.contains("stopped by SIGTERM"), "{stderr}");
    assert!(out.join("checkpoint.ckpt").is_file());
}

#[test]
fn resume_continues_the_run_not_the_flags() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let first = small_run("vae", &out, 10);
    run(&first);
    let resume = |args: Vec<String>| [args, vec!["--resume".to_string()]].concat();

    // The config file's 6,000 steps do not stretch the run: it is finished at its own 10.
    let plain = vec![
        "train".to_string(),
        "--config".into(),
        config(),
        "--model".into(),
        "vae".into(),
        "--batch".into(),
        "4".into(),
        "--out".into(),
        out.display().to_string(),
        "--resume".into(),
    ];
    let again = run_logged(&plain);
    assert!(
        String::from_utf8_lossy(&again.stderr).contains("already finished at step 10"),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    assert_eq!(
        Checkpoint::load(&out.join("model.ckpt")).unwrap().meta.step,
        10
    );

    // A finish cut short after model.ckpt but before summary.json is not "finished": resuming
    // completes it.
    std::fs::remove_file(out.join("summary.json")).unwrap();
    let completed = run_logged(&plain);
    assert!(
        !String::from_utf8_lossy(&completed.stderr).contains("already finished"),
        "{}",
        String::from_utf8_lossy(&completed.stderr)
    );
    assert!(out.join("summary.json").is_file() && out.join("recon.png").is_file());

    // Another category, or another batch size, is another experiment: refused, naming the keys.
    let mug = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/mug.toml");
    let err = refused(&resume(with_value(
        first.clone(),
        "--config",
        &mug.display().to_string(),
    )));
    assert!(
        err.contains("category = \"mug\" (the run has \"can\")") && err.contains("geco.tolerance"),
        "{err}"
    );
    let err = refused(&resume(with_value(first.clone(), "--batch", "8")));
    assert!(
        err.contains("train.batch_size = 8 (the run has 4)"),
        "{err}"
    );

    // Fewer steps than the run has done is an error, not a "finished".
    let err = refused(&resume(with_value(first.clone(), "--steps", "5")));
    assert!(err.contains("is at step 10 but --steps 5"), "{err}");

    // More steps, with neither a config file nor --model: the run's own config and model, the
    // new length applied and logged, and the earlier finish's results replaced by the new one's.
    let out_arg = out.display().to_string();
    let longer =
        run_logged(&["train", "--out", &out_arg, "--resume", "--steps", "15"].map(String::from));
    assert!(
        String::from_utf8_lossy(&longer.stderr).contains("train.steps: 10 -> 15"),
        "{}",
        String::from_utf8_lossy(&longer.stderr)
    );
    assert_eq!(
        Checkpoint::load(&out.join("model.ckpt")).unwrap().meta.step,
        15
    );
    assert_eq!(
        Checkpoint::load(&out.join("model.ckpt"))
            .unwrap()
            .meta
            .model,
        ModelKind::Vae
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["step"], 15);
    // Without a checkpoint there is no model to read: --model is asked for.
    let empty = dir.path().join("empty").display().to_string();
    let err = refused(&["train", "--out", &empty, "--resume"].map(String::from));
    assert!(
        err.contains("holds no checkpoint.ckpt") && err.contains("pass --model"),
        "{err}"
    );
    assert_eq!(
        Checkpoint::load(&out.join("checkpoint.ckpt"))
            .unwrap()
            .meta
            .config
            .train
            .batch_size,
        4
    );

    // A folder with a finished model and no training checkpoint (what models/ ships) is neither
    // resumed nor overwritten.
    let shipped = dir.path().join("shipped");
    std::fs::create_dir_all(&shipped).unwrap();
    std::fs::copy(out.join("model.ckpt"), shipped.join("model.ckpt")).unwrap();
    for extra in [vec!["--resume".to_string()], vec![]] {
        let err = refused(&[small_run("vae", &shipped, 20), extra].concat());
        assert!(err.contains("holds a finished model"), "{err}");
    }
    let shipped_arg = shipped.display().to_string();
    let err = refused(&["train", "--out", &shipped_arg, "--resume"].map(String::from));
    assert!(
        err.contains("holds a finished model and no checkpoint.ckpt"),
        "{err}"
    );
    assert_eq!(
        Checkpoint::load(&shipped.join("model.ckpt"))
            .unwrap()
            .meta
            .step,
        15
    );
}

#[test]
fn a_second_job_on_a_run_folder_fails_at_once_and_a_killed_holder_releases_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let args = small_run("vae", &out, 100_000);
    let mut holder = spawn(&args, &dir.path().join("stderr.log"));
    wait_for_step(&mut holder, &out, 15);
    let started = Instant::now();
    let resume = [args.clone(), vec!["--resume".to_string()]].concat();
    let err = refused(&resume);
    assert!(
        err.contains("in use by another training job")
            && err.contains(&format!("process {}", holder.id())),
        "{err}"
    );
    assert!(started.elapsed() < Duration::from_secs(10));
    // Both jobs never wrote the log at once: its steps never repeat.
    holder.kill().unwrap();
    holder.wait().unwrap();
    let steps = steps_of(&out);
    assert!(steps.windows(2).all(|w| w[0] < w[1]), "{steps:?}");
    // SIGKILL released the lock: the run resumes at once.
    let at = Checkpoint::load(&out.join("checkpoint.ckpt"))
        .unwrap()
        .meta
        .step;
    run(&with_value(resume, "--steps", &(at + 5).to_string()));
}

#[test]
fn a_metrics_address_by_name_resolves_and_an_unwritable_run_file_is_named_as_what_it_is() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    run(&[
        small_run("vae", &out, 2),
        vec!["--metrics-addr".into(), "localhost:0".into()],
    ]
    .concat());
    assert!(out.join("model.ckpt").is_file());

    // A run folder whose config.toml cannot be written: the error names that file, and does not
    // call it a checkpoint.
    let blocked = dir.path().join("blocked");
    std::fs::create_dir_all(blocked.join("config.toml")).unwrap();
    let err = refused(&small_run("vae", &blocked, 2));
    assert!(
        err.contains("cannot write") && err.contains("config.toml") && !err.contains("checkpoint"),
        "{err}"
    );
}

#[test]
fn the_same_seed_gives_the_same_curve_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    // The default batch of 32: the size at which rayon split the kernels' gradient sums
    // differently from run to run before they were summed in a fixed order.
    let curves: Vec<Vec<CurvePoint>> = ["a", "b"]
        .iter()
        .map(|name| {
            let out = dir.path().join(name);
            let args = with_value(
                with_value(small_run("vae", &out, 10), "--batch", "32"),
                "--log-every",
                "1",
            );
            run(&args);
            metrics(&out).iter().map(curve_values).collect()
        })
        .collect();
    assert_eq!(curves[0].len(), 10);
    assert_eq!(curves[0], curves[1]);
}

#[test]
fn a_run_scores_a_held_out_batch_keeps_the_best_checkpoint_and_follows_its_schedule() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(config()).unwrap();
    let edited = text
        .replace("held_out_every = 250", "held_out_every = 5")
        .replace("log_every = 10", "log_every = 5")
        .replace("lr_schedule = \"constant\"", "lr_schedule = \"cosine\"")
        .replace("warmup_steps = 0", "warmup_steps = 4");
    assert_eq!(
        edited.matches("= 5\n").count(),
        2,
        "held_out_every and log_every edits"
    );
    assert!(edited.contains("cosine") && edited.contains("warmup_steps = 4"));
    let path = dir.path().join("held-out.toml");
    std::fs::write(&path, edited).unwrap();
    let out = dir.path().join("run");
    let args = with_value(
        small_run("vae", &out, 20),
        "--config",
        &path.display().to_string(),
    );
    run(&args);

    let records = metrics(&out);
    let config = Checkpoint::load(&out.join("checkpoint.ckpt"))
        .unwrap()
        .meta
        .config;
    let scored: Vec<(u64, f64)> = records
        .iter()
        .filter_map(|m| m.held_out_mse.map(|v| (m.step, v)))
        .collect();
    assert_eq!(
        scored.iter().map(|s| s.0).collect::<Vec<_>>(),
        [5, 10, 15, 20]
    );
    for m in &records {
        // Each record names the rate of its step's update, from the configured schedule.
        assert_eq!(
            m.learning_rate,
            Some(config.train.learning_rate_at(m.step - 1)),
            "step {}",
            m.step
        );
        assert_eq!(m.held_out_kl.is_some(), m.held_out_mse.is_some());
    }
    // best.ckpt holds the weights of the lowest held-out error, and scoring them again on the
    // held-out batch gives exactly the logged number.
    let (best_step, best_mse) = scored
        .iter()
        .copied()
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    let best = Checkpoint::load(&out.join("best.ckpt")).unwrap().meta;
    assert_eq!(best.step, best_step);
    assert_eq!(best.best_held_out.map(|b| b.step), Some(best_step));
    let device = burn::prelude::Device::flex();
    let (model, _) =
        shapepose::checkpoint::load_model::<shapepose::model::Vae>(&out.join("best.ckpt"), &device)
            .unwrap();
    let objects = Arc::new(MeshLibrary::open(config.mesh_selection()).unwrap());
    let batch =
        shapepose::train::HeldOutBatch::render(&config, ModelKind::Vae, objects, None, &device)
            .unwrap();
    assert_eq!(batch.evaluate(&model).unwrap().mse, best_mse);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["best_held_out"]["step"], best_step);

    // A cosine schedule decays to the run's own length: a resume may not stretch it.
    let longer = with_value(args.clone(), "--steps", "30");
    let err = refused(&[longer, vec!["--resume".into()]].concat());
    assert!(
        err.contains("cosine") && err.contains("--steps 30"),
        "{err}"
    );
}

/// Writes `mesh` as `<dir>/<name>.obj`, painted one colour `rgb` through `<name>.mtl`.
fn write_painted_obj(mesh: &Mesh, dir: &Path, name: &str, rgb: [f32; 3]) {
    std::fs::create_dir_all(dir).unwrap();
    let mut text = format!("mtllib {name}.mtl\nusemtl paint\n");
    for v in mesh.vertices() {
        let [x, y, z] = v.position;
        text.push_str(&format!("v {x} {y} {z}\n"));
    }
    for t in mesh.indices().chunks(3) {
        text.push_str(&format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1));
    }
    std::fs::write(dir.join(format!("{name}.obj")), text).unwrap();
    let [r, g, b] = rgb;
    std::fs::write(
        dir.join(format!("{name}.mtl")),
        format!("newmtl paint\nKd {r} {g} {b}\n"),
    )
    .unwrap();
}

#[test]
fn a_model_trained_on_a_red_and_a_blue_can_paints_unseen_cans_their_own_colours() {
    // The evaluation's colour row must tell a model that keeps an object's colour from one that
    // paints every object alike. Trained on one can shape painted red and painted blue, a VAE must
    // reconstruct an unseen can shape, painted red or blue, with well under half the colour error
    // of the constant guess (both colours' mean for every object) — a constant-colour decoder,
    // which that row is, fails the same bar.
    let dir = tempfile::tempdir().unwrap();
    let (red, blue) = ([0.85, 0.1, 0.1], [0.1, 0.2, 0.85]);
    for (folder, shape) in [("train", 0), ("test", 1003)] {
        let mesh = instance(Category::Can, shape);
        let folder = dir.path().join(folder);
        write_painted_obj(&mesh, &folder, "blue", blue);
        write_painted_obj(&mesh, &folder, "red", red);
    }
    let mut config = TrainConfig::for_category(Category::Can);
    config.data.train_instances = [0, 2];
    config.data.test_instances = [0, 2];
    config.data.meshes = Some(MeshFiles::Folders {
        train: dir.path().join("train"),
        test: dir.path().join("test"),
        up: Default::default(),
        triangle_budget: shapepose::mesh::DEFAULT_TRIANGLE_BUDGET,
    });
    config.validate().unwrap();
    let config_path = dir.path().join("painted.toml");
    std::fs::write(&config_path, config.to_toml()).unwrap();
    let run_dir = dir.path().join("runs/can-vae");
    let mut args = small_run("vae", &run_dir, 800);
    args[2] = config_path.display().to_string();
    run(&with_value(args, "--batch", "8"));

    let report = dir.path().join("report");
    let results = shapepose::eval::evaluate(&shapepose::eval::EvalOptions {
        runs: dir.path().join("runs"),
        out: report,
        categories: vec![Category::Can],
        protocol: shapepose::eval::Protocol {
            observations: 24,
            meshes: 2,
            candidates: 16,
            reach_steps: 0,
            latent_views: 3,
            ..Default::default()
        },
        test_objects: shapepose::eval::TestObjects::FromConfig,
        device: ComputeDevice::Cpu,
    })
    .unwrap();
    let colour = &results[0].colour;
    let row = |name: &str| colour.iter().find(|r| r.name == name).unwrap();
    let (model, guess) = (row("vae"), row("constant guess"));
    eprintln!(
        "colour error: vae {:.4} ({:.2}x), constant guess {:.4}",
        model.error.mean, model.ratio_to_constant_guess, guess.error.mean
    );
    assert!(
        guess.error.mean > 0.05,
        "red and blue are far apart: {guess:?}"
    );
    assert!(
        model.ratio_to_constant_guess < 0.5,
        "the model's colours are no better than one guess for all: {model:?}"
    );
}
