//! Benchmarks that print the figures the issues ask for, one line per figure.

use std::fmt;
use std::time::{Duration, Instant};

use anyhow::{Result, bail};

use crate::camera::{ViewpointRanges, ViewpointSampler};
use crate::mesh::procedural::{self, Category};
use crate::render::{ImageBatch, MAX_VIEWS_PER_CALL, RenderSettings, Renderer, View, describe};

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
    /// The mesh drawn, for people.
    pub mesh: String,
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
    if let Some(&too_big) = options.batches.iter().find(|&&b| b > MAX_VIEWS_PER_CALL) {
        bail!("--batch {too_big} is too large; expected at most {MAX_VIEWS_PER_CALL} views");
    }
    if !(options.seconds.is_finite() && options.seconds > 0.0) {
        bail!(
            "--seconds must be a positive number, got {}",
            options.seconds
        );
    }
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
        mesh: options.mesh.name(),
        adapter: describe(renderer.adapter_info()),
        triangles: mesh.triangle_count(),
        results,
    })
}

impl fmt::Display for RenderBench {
    /// The adapter, then one line per batch size.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "adapter: {}", self.adapter)?;
        for r in &self.results {
            writeln!(
                f,
                "render {} ({} triangles) batch {:>4}: {:>8.1} views/s  {:>8.2} ms/batch  ({} batches)",
                self.mesh,
                self.triangles,
                r.batch,
                r.views_per_second,
                r.ms_per_batch,
                r.submissions
            )?;
        }
        Ok(())
    }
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
    /// The objective's chroma weight (`geco.chroma_weight`; 1: the paper's plain squared error).
    pub chroma_weight: f64,
    /// The weight of the images' `1 − SSIM` in the loss (`geco.ssim_weight`; 0: not computed, the
    /// paper's objective), so that the term's cost per step can be read off.
    pub ssim_weight: f64,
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
    /// What was measured.
    pub options: TrainBenchOptions,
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
    use crate::model::geco::{Geco, geco_loss};

    anyhow::ensure!(
        options.batch > 0 && options.steps > 0,
        "--batch and --steps must be at least 1"
    );
    let mut config = TrainConfig::for_category(Category::Can);
    config.train.batch_size = options.batch;
    config.geco.chroma_weight = options.chroma_weight;
    config.geco.ssim_weight = options.ssim_weight;
    config.validate()?;
    let (device, gpu) = options.device.open(true)?;
    device.seed(0);
    let objects = std::sync::Arc::new(crate::mesh::library::MeshLibrary::open(
        config.mesh_selection(),
    )?);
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
        let loss = geco_loss(
            &model.objective(&observations, &mut noise, config.geco.image_error()),
            &geco,
        );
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
        options: options.clone(),
        parameters,
        images_per_step: options.batch * M::KIND.images_per_sample(),
        forward,
        backward,
        optimizer: optimizer_times,
        step,
        threads: rayon_threads(),
    })
}

impl fmt::Display for TrainBench {
    /// What was run, each phase's median and mean, then steps and images per second.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let TrainBenchOptions {
            model,
            batch,
            steps,
            device,
            chroma_weight,
            ssim_weight,
            ..
        } = &self.options;
        writeln!(
            f,
            "train {model} batch {batch} chroma weight {chroma_weight} SSIM weight {ssim_weight} on {device:?} ({} threads, {} parameters, {} images/step):",
            self.threads, self.parameters, self.images_per_step
        )?;
        for (name, t) in [
            ("forward", self.forward),
            ("backward", self.backward),
            ("adam", self.optimizer),
            ("step", self.step),
        ] {
            writeln!(
                f,
                "  {name:<8} {:>8.1} ms median  {:>8.1} ms mean",
                t.median_ms, t.mean_ms
            )?;
        }
        writeln!(
            f,
            "  {:.1} steps/s, {:.0} images/s (median step, {steps} timed steps)",
            1e3 / self.step.median_ms,
            self.images_per_step as f64 * 1e3 / self.step.median_ms
        )
    }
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

/// Every layer's time in a step (`bench train --profile`).
#[derive(Debug, Clone)]
pub struct LayerProfile {
    /// Images per layer call: the step's.
    pub images: usize,
    /// Timed runs per layer (the figures are their medians).
    pub repeats: usize,
    /// Each layer, in the step's order.
    pub layers: Vec<LayerTime>,
}

impl fmt::Display for LayerProfile {
    /// One line per layer: forward and backward milliseconds and the share of the total.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "per layer at {} images (median of {}; forward / backward ms):",
            self.images, self.repeats
        )?;
        let total: f64 = self
            .layers
            .iter()
            .map(|l| l.forward_ms + l.backward_ms)
            .sum();
        for l in &self.layers {
            writeln!(
                f,
                "  {:<40} {:>7.1} / {:>7.1}  ({:>4.1}%)",
                l.name,
                l.forward_ms,
                l.backward_ms,
                100.0 * (l.forward_ms + l.backward_ms) / total
            )?;
        }
        Ok(())
    }
}

/// Times each convolution of the encoder and each block of the decoder (upsampling, convolution,
/// activation) alone, at the shapes a step runs them (`images` rows), so the largest share can be
/// found and attacked.
pub fn profile_layers(
    images: usize,
    device: crate::model::ComputeDevice,
    repeats: usize,
) -> Result<LayerProfile> {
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
    Ok(LayerProfile {
        images,
        repeats,
        layers: out,
    })
}

/// What one `bench plan` measured: seconds per plan step.
#[derive(Debug, Clone)]
pub struct PlanBench {
    /// The model planned with (untrained: weights do not change the cost).
    pub model: crate::model::ModelKind,
    /// How each plan drew and scored its candidates.
    pub options: crate::agent::PlanOptions,
    /// Timed plans.
    pub repeats: usize,
    /// Where the tensors lived.
    pub device: crate::model::ComputeDevice,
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
    let compute_device = device;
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
        model,
        options: *options,
        repeats,
        device: compute_device,
        median_seconds: median,
        min_seconds: times[0],
        candidates_per_second: options.candidates as f64 / median,
        threads: rayon::current_num_threads(),
    })
}

impl fmt::Display for PlanBench {
    /// One line: what was planned, the median and fastest plan, and candidates per second.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let crate::agent::PlanOptions {
            candidates,
            refine_rounds,
            samples,
            anchor_width_deg,
            ..
        } = self.options;
        writeln!(
            f,
            "plan {} over {candidates} candidates ({refine_rounds} refinement rounds, {samples} latent samples, correction within {anchor_width_deg}°) on {:?} ({} threads): {:.2} ms median, {:.2} ms min, {:.0} candidates/s ({} timed plans)",
            self.model,
            self.device,
            self.threads,
            self.median_seconds * 1e3,
            self.min_seconds * 1e3,
            self.candidates_per_second,
            self.repeats
        )
    }
}

/// How a mesh looks simplified to its triangle budget against unsimplified (`bench simplify`).
#[derive(Debug, Clone)]
pub struct SimplifyBench {
    /// The mesh file or folder.
    pub mesh: std::path::PathBuf,
    /// The triangle budget it was simplified to.
    pub budget: usize,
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
        mesh: path.to_path_buf(),
        budget,
        full_triangles: full.triangle_count(),
        simplified_triangles: simplified.triangle_count(),
        ssim,
        lost,
    })
}

impl SimplifyBench {
    /// The mean SSIM over the views.
    pub fn mean_ssim(&self) -> f64 {
        self.ssim.iter().sum::<f64>() / self.ssim.len() as f64
    }

    /// The worst view's SSIM.
    pub fn worst_ssim(&self) -> f64 {
        self.ssim.iter().copied().fold(f64::INFINITY, f64::min)
    }

    /// The worst view's share of lit pixels drawn black.
    pub fn most_lost(&self) -> f64 {
        self.lost.iter().copied().fold(0.0, f64::max)
    }

    /// Whether simplification passes its acceptance test: mean SSIM at least 0.95 and no view
    /// losing more than 1% of its lit pixels.
    pub fn keeps_its_look(&self) -> bool {
        self.mean_ssim() >= 0.95 && self.most_lost() <= 0.01
    }
}

impl fmt::Display for SimplifyBench {
    /// One line: triangles before and after, the mean and worst SSIM, the worst view's lit
    /// pixels lost, and the verdict.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "simplify {}: {} -> {} triangles (budget {}); SSIM mean {:.4}, min {:.4}; lit pixels lost at most {:.2}% ({})",
            self.mesh.display(),
            self.full_triangles,
            self.simplified_triangles,
            self.budget,
            self.mean_ssim(),
            self.worst_ssim(),
            100.0 * self.most_lost(),
            if self.keeps_its_look() {
                "keeps its look"
            } else {
                "CHANGES its look"
            }
        )
    }
}
