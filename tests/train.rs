//! End-to-end tests of training: the real binary, the real renderer feeding burn's CPU backend,
//! checkpoints on disk, a kill in the middle of a run, and the live metrics endpoint.

mod common;

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{failure, shapepose, succeed};
use shapepose::camera::Viewpoint;
use shapepose::config::TrainConfig;
use shapepose::data::{DataSource, Prefetcher, plan_batch};
use shapepose::mesh::procedural::{Category, instance};
use shapepose::model::{ComputeDevice, ModelKind};
use shapepose::render::{ImageBatch, RenderSettings, Renderer, VIEW_LEN};
use shapepose::train::{Checkpoint, StepMetrics, read_metrics};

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
    write!(stream, "GET /metrics HTTP/1.1\r\nHost: localhost\r\n\r\n").ok()?;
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

/// Every value of a record that does not depend on timing, as exact bits. The destructuring names
/// every field, so a field added to the records has to be placed on one side or the other.
fn curve_values(m: &StepMetrics) -> (u64, [u64; 8]) {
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
    (step, values.map(f64::to_bits))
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
        "bench", "train", "--model", "gqn", "--batch", "2", "--steps", "2", "--warmup", "0",
    ]);
    let text = String::from_utf8_lossy(&out.stdout);
    for expected in [
        "forward",
        "backward",
        "adam",
        "step",
        "images/s",
        "291779 parameters",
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
    let config = TrainConfig::load(Path::new(&config())).unwrap();
    let source = DataSource {
        category: Category::Mug,
        batch_size: 3,
        ..DataSource::for_run(&config, ModelKind::Vaesp)
    };
    assert!(source.with_partner);
    // An independent renderer with the run's settings draws each planned view on its own.
    let reference = Renderer::new(RenderSettings {
        msaa_samples: source.msaa,
        ..RenderSettings::default()
    })
    .unwrap();
    let render = |id: u64, at: [Viewpoint; 2]| -> ImageBatch {
        let mesh = reference.upload(&instance(source.category, id)).unwrap();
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
        assert_eq!(batch.plans, plan_batch(&source, step));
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
