//! Benchmarks that print the figures the issues ask for, one line per figure.

use std::time::{Duration, Instant};

use anyhow::Result;

use crate::camera::{ViewpointRanges, ViewpointSampler};
use crate::mesh::procedural::{self, Category};
use crate::render::{ImageBatch, RenderSettings, Renderer, View, describe};

/// What `shapepose bench render` measures.
#[derive(Debug, Clone)]
pub struct RenderBenchOptions {
    /// Views per submission to measure, each its own figure.
    pub batches: Vec<usize>,
    /// The mesh to draw (a procedural instance, or a mesh from disk with its load options).
    pub mesh: crate::jobs::MeshSource,
    /// Measuring time per batch size (after one warm-up submission).
    pub seconds: f64,
    /// Renderer settings (MSAA, tiles per pass).
    pub settings: RenderSettings,
}

/// One measured figure.
#[derive(Debug, Clone)]
pub struct RenderBenchResult {
    /// Views per submission.
    pub batch: usize,
    /// Views rendered and read back per second.
    pub views_per_second: f64,
    /// Mean milliseconds per submission.
    pub ms_per_batch: f64,
    /// Submissions timed.
    pub submissions: usize,
}

/// A finished render benchmark: the figures and what they were measured on.
#[derive(Debug, Clone)]
pub struct RenderBench {
    /// The adapter, as `name (backend, type)`.
    pub adapter: String,
    /// Triangles of the mesh drawn.
    pub triangles: usize,
    /// One result per batch size.
    pub results: Vec<RenderBenchResult>,
}

/// Renders batches of seeded random views of one mesh for `seconds` per batch size and reports
/// views per second including read-back into host memory.
pub fn render(options: &RenderBenchOptions) -> Result<RenderBench> {
    let renderer = Renderer::new(options.settings)?;
    let mesh = options.mesh.load()?;
    let gpu_mesh = renderer.upload(&mesh)?;
    let mut results = Vec::new();
    for &batch in &options.batches {
        anyhow::ensure!(batch > 0, "batch sizes must be at least 1");
        let mut sampler = ViewpointSampler::new(ViewpointRanges::default(), batch as u64)?;
        let views: Vec<View<'_>> = sampler
            .sample_many(batch)
            .iter()
            .map(|v| View {
                mesh: &gpu_mesh,
                pose: v.pose(),
            })
            .collect();
        // As a trainer would: one reused output batch. The first submission warms up buffers and
        // atlas targets and is not timed.
        let mut images = ImageBatch::default();
        renderer.render_into(&views, &mut images)?;
        let budget = Duration::try_from_secs_f64(options.seconds).map_err(|_| {
            anyhow::anyhow!(
                "--seconds {} is not a usable duration; expected a positive number of seconds",
                options.seconds
            )
        })?;
        let started = Instant::now();
        let mut submissions = 0;
        while submissions < 3 || started.elapsed() < budget {
            renderer.render_into(&views, &mut images)?;
            std::hint::black_box(images.as_slice());
            submissions += 1;
        }
        let elapsed = started.elapsed().as_secs_f64();
        results.push(RenderBenchResult {
            batch,
            views_per_second: (submissions * batch) as f64 / elapsed,
            ms_per_batch: elapsed * 1e3 / submissions as f64,
            submissions,
        });
    }
    Ok(RenderBench {
        adapter: describe(renderer.adapter_info()),
        triangles: mesh.triangle_count(),
        results,
    })
}

/// What `shapepose bench train` measures.
#[derive(Debug, Clone)]
pub struct TrainBenchOptions {
    /// The model.
    pub model: crate::model::ModelKind,
    /// Samples per step.
    pub batch: usize,
    /// Timed steps (after `warmup` untimed ones).
    pub steps: usize,
    /// Untimed warm-up steps (allocator, autotuning).
    pub warmup: usize,
    /// Where the tensors live.
    pub device: crate::model::ComputeDevice,
}

/// Milliseconds of one phase of a step over the timed steps.
#[derive(Debug, Clone, Copy)]
pub struct PhaseTimes {
    /// Median over the timed steps.
    pub median_ms: f64,
    /// Mean over the timed steps.
    pub mean_ms: f64,
}

/// A finished training benchmark.
#[derive(Debug, Clone)]
pub struct TrainBench {
    /// Trainable parameters.
    pub parameters: usize,
    /// Images through the encoder per step (2 or 4 per sample).
    pub images_per_step: usize,
    /// Forward pass: objective and loss, read back.
    pub forward: PhaseTimes,
    /// Backward pass.
    pub backward: PhaseTimes,
    /// Adam update.
    pub optimizer: PhaseTimes,
    /// The whole step.
    pub step: PhaseTimes,
    /// Rayon threads of the CPU backend.
    pub threads: usize,
}

/// Times optimisation steps of a model on one fixed rendered batch (so the figure is the
/// optimiser's alone; the trainer renders concurrently).
pub fn train(options: &TrainBenchOptions) -> Result<TrainBench> {
    use crate::model::{Gqn, ModelKind, Vae, Vaesp};
    match options.model {
        ModelKind::Vae => train_steps::<Vae>(options),
        ModelKind::Gqn => train_steps::<Gqn>(options),
        ModelKind::Vaesp => train_steps::<Vaesp>(options),
    }
}

fn train_steps<M: crate::model::GenerativeModel>(
    options: &TrainBenchOptions,
) -> Result<TrainBench> {
    use burn::optim::{AdamConfig, GradientsParams};

    use crate::config::TrainConfig;
    use crate::data::{BatchRenderer, DataSource, plan_batch};
    use crate::model::Noise;
    use crate::train::{Geco, geco_loss};

    anyhow::ensure!(
        options.batch > 0 && options.steps > 0,
        "--batch and --steps must be at least 1"
    );
    let mut config = TrainConfig::for_category(Category::Can);
    config.train.batch_size = options.batch;
    let (device, gpu) = options.device.open(true)?;
    device.seed(0);
    let objects = std::sync::Arc::new(crate::mesh::library::MeshLibrary::open(&config)?);
    let source = DataSource::for_run(&config, M::KIND, objects);
    let batch = BatchRenderer::new(&source, gpu)?.render(0, plan_batch(&source, 0))?;
    let mut model = M::init(&config.model, &device);
    let parameters = model.num_params();
    let mut optimizer = AdamConfig::new().with_epsilon(1e-8).init();
    let geco = Geco::new(&config.geco);
    let mut times = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
    for i in 0..options.warmup + options.steps {
        // The trainer moves each rendered batch into its tensors; the copy this loop needs to
        // reuse one batch is made before the clock starts.
        let step_batch = batch.clone();
        let start = Instant::now();
        let observations = step_batch.into_observations(&device);
        let mut noise = Noise::for_step(0, i as u64, &device);
        let loss = geco_loss(&model.objective(&observations, &mut noise), &geco);
        let value: Vec<f32> = loss
            .clone()
            .detach()
            .into_data()
            .try_into_vec()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        anyhow::ensure!(value[0].is_finite(), "the loss is {} at step {i}", value[0]);
        let forward = start.elapsed();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        let backward = start.elapsed();
        model = optimizer.step(1e-3, model, grads);
        // Make the update finish (asynchronous backends) before stopping the clock.
        device.sync().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let total = start.elapsed();
        if i >= options.warmup {
            times[0].push(forward);
            times[1].push(backward - forward);
            times[2].push(total - backward);
            times[3].push(total);
        }
    }
    let [forward, backward, optimizer_times, step] = times.map(|t| phase(&t));
    Ok(TrainBench {
        parameters,
        images_per_step: options.batch * M::KIND.images_per_sample(),
        forward,
        backward,
        optimizer: optimizer_times,
        step,
        threads: rayon_threads(),
    })
}

fn phase(times: &[Duration]) -> PhaseTimes {
    let mut ms: Vec<f64> = times.iter().map(|d| d.as_secs_f64() * 1e3).collect();
    ms.sort_by(f64::total_cmp);
    PhaseTimes {
        median_ms: ms[ms.len() / 2],
        mean_ms: ms.iter().sum::<f64>() / ms.len() as f64,
    }
}

/// Threads of the CPU backend's pool (rayon's global pool: `RAYON_NUM_THREADS` or one per core).
fn rayon_threads() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// The time of one layer of the step, forward and backward, measured alone at the step's shapes.
#[derive(Debug, Clone)]
pub struct LayerTime {
    /// What the layer is, with its shapes.
    pub name: String,
    /// Forward milliseconds (median).
    pub forward_ms: f64,
    /// Backward milliseconds (median): gradients of the weights and of the input (but for the
    /// encoder's first layer, whose input is the image, as in a training step).
    pub backward_ms: f64,
}

/// Times each convolution of the encoder and each block of the decoder (upsampling, convolution,
/// activation) alone, at the shapes a step runs them (`images` rows), so the largest share can be
/// found and attacked.
pub fn profile_layers(
    images: usize,
    device: crate::model::ComputeDevice,
    repeats: usize,
) -> Result<Vec<LayerTime>> {
    use burn::nn::conv::Conv2dConfig;
    use burn::nn::{LeakyReluConfig, PaddingConfig2d};
    use burn::prelude::*;
    use burn::tensor::Distribution;

    use crate::model::encoder_sizes;
    use crate::model::kernels::{conv3x3_leaky_relu, resize_conv3x3};

    let (device, _) = device.open(true)?;
    let channels = [3usize, 4, 8, 16, 32, 64, 128];
    let sizes = encoder_sizes(120, 6);
    let activation = LeakyReluConfig::new().init();
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    // The encoder's first layer reads the image, which needs no gradient (as in a step).
    let time = |name: String,
                shape: [usize; 4],
                input_gradient: bool,
                layer: &dyn Fn(Tensor<4>) -> Tensor<4>|
     -> Result<LayerTime> {
        let mut forward = Vec::new();
        let mut backward = Vec::new();
        for i in 0..repeats + 1 {
            let x = Tensor::<4>::random(shape, Distribution::Default, &device);
            let x = if input_gradient { x.require_grad() } else { x };
            device.sync().map_err(|e| anyhow::anyhow!("{e:?}"))?;
            let start = Instant::now();
            let y = layer(x.clone());
            device.sync().map_err(|e| anyhow::anyhow!("{e:?}"))?;
            let mid = Instant::now();
            let grads = y.sum().backward();
            let _ = x.grad(&grads);
            device.sync().map_err(|e| anyhow::anyhow!("{e:?}"))?;
            if i > 0 {
                forward.push((mid - start).as_secs_f64() * 1e3);
                backward.push(mid.elapsed().as_secs_f64() * 1e3);
            }
        }
        Ok(LayerTime {
            name,
            forward_ms: median(forward),
            backward_ms: median(backward),
        })
    };
    let mut out = Vec::new();
    let mut side = 120;
    for k in 0..6 {
        let conv = Conv2dConfig::new([channels[k], channels[k + 1]], [3, 3])
            .with_stride([2, 2])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init(&device);
        let name = format!(
            "encoder conv {}: {}→{} @ {side}→{}",
            k + 1,
            channels[k],
            channels[k + 1],
            sizes[k]
        );
        out.push(time(
            name,
            [images, channels[k], side, side],
            k > 0,
            &|x| conv3x3_leaky_relu(&conv, x, &activation),
        )?);
        side = sizes[k];
    }
    let mut up: Vec<usize> = sizes.iter().rev().skip(1).copied().collect();
    up.push(120);
    let mut side = 2;
    for (k, &to) in up.iter().enumerate() {
        // The decoder mirrors the encoder's channels and ends on three (RGB); all but the last
        // block carry the LeakyReLU. A block is timed whole, as the model runs it (fused on the
        // CPU, see `kernels::resize_conv3x3`).
        let (cin, cout) = (channels[6 - k], if k == 5 { 3 } else { channels[5 - k] });
        let conv = Conv2dConfig::new([cin, cout], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init(&device);
        let name = format!("decoder block {}: {cin}→{cout} @ {side}→{to}", k + 1);
        let activation = (k < 5).then_some(&activation);
        out.push(time(name, [images, cin, side, side], true, &|x| {
            resize_conv3x3(&conv, x, [to, to], activation)
        })?);
        side = to;
    }
    Ok(out)
}

/// What one `bench plan` measured: seconds per plan step.
#[derive(Debug, Clone)]
pub struct PlanBench {
    /// Median seconds of one plan (encode both images, score every candidate, imagine the
    /// chosen view).
    pub median_seconds: f64,
    /// Fastest plan, seconds.
    pub min_seconds: f64,
    /// Candidates scored per second at the median.
    pub candidates_per_second: f64,
    /// Threads of the CPU pool.
    pub threads: usize,
}

/// Times `repeats` plans of an untrained `model` over `candidates` viewpoints (weights do not
/// change the cost), after one untimed plan.
pub fn plan(
    model: crate::model::ModelKind,
    options: &crate::agent::PlanOptions,
    repeats: usize,
    device: crate::model::ComputeDevice,
) -> Result<PlanBench> {
    anyhow::ensure!(repeats >= 1, "--repeats must be at least 1");
    let (device, _) = device.open(false)?;
    let config = crate::config::TrainConfig::for_category(Category::Can);
    let agent = crate::agent::Agent::untrained(model, config, 0, &device);
    let renderer = Renderer::new(RenderSettings::default())?;
    let mesh = renderer.upload(&procedural::instance(Category::Can, 1000))?;
    let mut sampler = ViewpointSampler::new(ViewpointRanges::default(), 1)?;
    let (start, goal) = (sampler.sample().pose(), sampler.sample().pose());
    let observation = renderer.render_poses(&mesh, &[start])?;
    let preferred = renderer.render_poses(&mesh, &[goal])?;
    agent.plan(&observation, &start, &preferred, options)?;
    let mut times: Vec<f64> = (0..repeats)
        .map(|i| {
            let options = crate::agent::PlanOptions {
                seed: i as u64,
                ..*options
            };
            agent
                .plan(&observation, &start, &preferred, &options)
                .map(|p| p.seconds)
        })
        .collect::<Result<_>>()?;
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    Ok(PlanBench {
        median_seconds: median,
        min_seconds: times[0],
        candidates_per_second: options.candidates as f64 / median,
        threads: rayon::current_num_threads(),
    })
}

/// How a mesh looks simplified to its triangle budget against unsimplified (`bench simplify`).
#[derive(Debug, Clone)]
pub struct SimplifyBench {
    /// Triangles of the unsimplified mesh.
    pub full_triangles: usize,
    /// Triangles after simplification.
    pub simplified_triangles: usize,
    /// Per view, docs/design.md's SSIM between the two renders.
    pub ssim: Vec<f64>,
    /// Per view, the share of the full render's lit pixels that the simplified one draws black.
    pub lost: Vec<f64>,
}

/// Renders `views` seeded viewpoints of the mesh at `path` simplified to `budget` triangles and
/// unsimplified, and compares them view by view (the acceptance test of simplification: mean SSIM
/// at least 0.95, no view losing more than 1% of its lit pixels to black).
pub fn simplify(
    path: &std::path::Path,
    up: crate::mesh::obj::UpAxis,
    budget: usize,
    views: usize,
) -> Result<SimplifyBench> {
    use crate::mesh::obj::{self, ObjOptions};
    anyhow::ensure!(views > 0, "--views must be at least 1");
    let load = |triangle_budget| {
        obj::load(
            path,
            &ObjOptions {
                up,
                triangle_budget,
            },
        )
    };
    let (full, simplified) = (load(usize::MAX)?, load(budget)?);
    let renderer = Renderer::new(RenderSettings::default())?;
    let poses: Vec<_> = ViewpointSampler::new(ViewpointRanges::default(), 3)?
        .sample_many(views)
        .iter()
        .map(|v| v.pose())
        .collect();
    let a = renderer.render_poses(&renderer.upload(&full)?, &poses)?;
    let b = renderer.render_poses(&renderer.upload(&simplified)?, &poses)?;
    let (mut ssim, mut lost) = (Vec::new(), Vec::new());
    for i in 0..views {
        let (x, y) = (a.view(i), b.view(i));
        ssim.push(crate::eval::metrics::view_ssim(x, y));
        let plane = x.len() / 3;
        let lit = |v: &[f32], p: usize, floor: f32| (0..3).any(|c| v[c * plane + p] > floor);
        let full_lit = (0..plane).filter(|&p| lit(x, p, 0.02)).count();
        let dropped = (0..plane)
            .filter(|&p| lit(x, p, 0.02) && !lit(y, p, 0.0))
            .count();
        lost.push(dropped as f64 / full_lit.max(1) as f64);
    }
    Ok(SimplifyBench {
        full_triangles: full.triangle_count(),
        simplified_triangles: simplified.triangle_count(),
        ssim,
        lost,
    })
}
