//! The `shapepose` command line: parses arguments and hands them to the library's jobs.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Result, bail};
use clap::{Args, Parser, Subcommand};
use std::net::SocketAddr;

use shapepose::bench::{self, RenderBenchOptions, TrainBenchOptions};
use shapepose::camera::{DEFAULT_RADIUS, Viewpoint};
use shapepose::config::TrainConfig;
use shapepose::jobs::{self, MeshSource, ViewChoice};
use shapepose::mesh::DEFAULT_TRIANGLE_BUDGET;
use shapepose::mesh::obj::{ObjOptions, UpAxis};
use shapepose::mesh::procedural::Category;
use shapepose::mesh::shapenet;
use shapepose::model::{ComputeDevice, ModelKind};
use shapepose::render::{MAX_VIEWS_PER_CALL, RenderSettings};
use shapepose::train::{Checkpoint, TrainOptions, files as train_files};

/// Headless renderer, trainer and server for object-centric deep active inference models.
#[derive(Parser)]
#[command(name = "shapepose", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The main job on the built-in procedural meshes: a contact sheet of every category, and the
    /// shipped models' one-step predictions on unseen test instances.
    Pipeline {
        /// Output folder.
        #[arg(long, default_value = "out/pipeline")]
        out: PathBuf,
        /// Seed of the viewpoints.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Folder of shipped models whose one-step predictions are drawn too.
        #[arg(long, default_value = "models")]
        models: PathBuf,
    },
    /// Render views of one mesh to PNG files, poses.json and sheet.png.
    Render(RenderArgs),
    /// List the model ids of a category in a ShapeNetCore v2 folder, one per line.
    List {
        /// Root of a ShapeNetCore v2 copy.
        #[arg(long)]
        shapenet: PathBuf,
        /// Category (mug, bottle, bowl, can).
        #[arg(long)]
        category: String,
    },
    /// Train a model on views rendered on demand (flags override the config file).
    Train(TrainArgs),
    /// Print a run's (or shipped model's) category, model, step, parameters and last metrics.
    Info {
        /// Run folder (with checkpoint.ckpt or model.ckpt).
        dir: PathBuf,
    },
    /// Measure performance.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
}

#[derive(Args)]
#[command(group(clap::ArgGroup::new("loaded").args(["mesh", "shapenet"])))]
struct RenderArgs {
    /// Procedural category (mug, bottle, bowl, can); with --shapenet, the ShapeNet category.
    #[arg(long, conflicts_with = "mesh")]
    category: Option<String>,
    /// Procedural instance id (0–14 train, 1000–1049 test; any id works).
    #[arg(long)]
    instance: Option<u64>,
    /// An .obj file, or a folder whose .obj files are merged into one model.
    #[arg(long, conflicts_with_all = ["instance", "shapenet"])]
    mesh: Option<PathBuf>,
    /// Up axis of the OBJ file: y (default) or z.
    #[arg(long, requires = "loaded")]
    up: Option<String>,
    /// Root of a ShapeNetCore v2 copy.
    #[arg(long, requires = "model_id", conflicts_with = "instance")]
    shapenet: Option<PathBuf>,
    /// ShapeNet model id (its folder name), with --shapenet.
    #[arg(long, requires = "shapenet")]
    model_id: Option<String>,
    /// Loaded meshes with more triangles are simplified to about this many [default: 4000].
    #[arg(long, requires = "loaded")]
    triangle_budget: Option<usize>,
    /// Number of seeded random views.
    #[arg(long, default_value_t = 16, conflicts_with_all = ["azimuth", "elevation"])]
    views: usize,
    /// Seed of the random views.
    #[arg(long, default_value_t = 0, conflicts_with = "azimuth")]
    seed: u64,
    /// Azimuth of one given view, degrees (with --elevation).
    #[arg(long, requires = "elevation", allow_hyphen_values = true)]
    azimuth: Option<f32>,
    /// Elevation of one given view, degrees (with --azimuth).
    #[arg(long, requires = "azimuth", allow_hyphen_values = true)]
    elevation: Option<f32>,
    /// Camera distance of the given view.
    #[arg(long, requires = "azimuth")]
    radius: Option<f32>,
    /// MSAA samples (4, or 1 for no anti-aliasing: about three times faster on lavapipe).
    #[arg(long, default_value_t = RenderSettings::default().msaa_samples)]
    msaa: u32,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct TrainArgs {
    /// Configuration file, e.g. config/bottle.toml.
    #[arg(long)]
    config: PathBuf,
    /// Which model: vaesp, vae or gqn.
    #[arg(long)]
    model: ModelKind,
    /// Total optimisation steps (overrides train.steps).
    #[arg(long)]
    steps: Option<u64>,
    /// Run folder [default: runs/<category>-<model>].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue the run in --out from its checkpoint (starts fresh if there is none).
    #[arg(long)]
    resume: bool,
    /// Steps between checkpoints (overrides train.checkpoint_every).
    #[arg(long)]
    checkpoint_every: Option<u64>,
    /// Steps between log lines (overrides train.log_every).
    #[arg(long)]
    log_every: Option<u64>,
    /// Samples per step (overrides train.batch_size).
    #[arg(long)]
    batch: Option<usize>,
    /// cpu (burn flex) or wgpu.
    #[arg(long, default_value = "cpu")]
    device: ComputeDevice,
    /// Serve Prometheus metrics on this address while training, e.g. 127.0.0.1:9100.
    #[arg(long)]
    metrics_addr: Option<SocketAddr>,
    /// Seed (overrides seed).
    #[arg(long)]
    seed: Option<u64>,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Views per second (render + read-back) for each batch size.
    Render {
        /// Batch sizes, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "1,64,512")]
        batch: Vec<usize>,
        /// Category of the procedural mesh drawn.
        #[arg(long, default_value = "can")]
        category: String,
        /// Instance id of the mesh drawn.
        #[arg(long, default_value_t = 0)]
        instance: u64,
        /// Seconds of measurement per batch size.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        /// MSAA samples (4, or 1 for none).
        #[arg(long, default_value_t = RenderSettings::default().msaa_samples)]
        msaa: u32,
        /// At most tiles-per-side² views per render pass.
        #[arg(long, default_value_t = RenderSettings::default().tiles_per_side)]
        tiles_per_side: u32,
    },
    /// Milliseconds per optimisation step (forward, backward, Adam) and images per second.
    Train {
        /// Which model: vaesp, vae or gqn.
        #[arg(long, default_value = "vaesp")]
        model: ModelKind,
        /// Samples per step.
        #[arg(long, default_value_t = 32)]
        batch: usize,
        /// Timed steps.
        #[arg(long, default_value_t = 20)]
        steps: usize,
        /// Untimed warm-up steps.
        #[arg(long, default_value_t = 3)]
        warmup: usize,
        /// cpu (burn flex) or wgpu.
        #[arg(long, default_value = "cpu")]
        device: ComputeDevice,
        /// Also time every encoder and decoder layer alone, forward and backward.
        #[arg(long)]
        profile: bool,
    },
}

fn main() -> ExitCode {
    ensure_runtime_dir();
    retain_freed_memory();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,wgpu_core=warn,wgpu_hal=error,naga=warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// A training step allocates and frees a few hundred MB of activations and gradients (tensors of
/// up to 30 MB). glibc serves blocks above 128 KiB with fresh `mmap`s, and trims the heap top
/// back, so every step page-faulted all of it in again: about 14% of a VAEsp step on the CPU
/// (measured with `bench train`, 415 → 358 ms). Raising both thresholds keeps freed blocks for
/// reuse; the process's resident size stays at its peak, about what one step needs.
fn retain_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        const MMAP_THRESHOLD: libc::c_int = 32 << 20; // glibc's upper bound on 64-bit targets.
        const TRIM_THRESHOLD: libc::c_int = 1 << 30;
        // SAFETY: `mallopt` only sets allocator parameters; it is called before any thread starts.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
            libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
        }
    }
}

/// Mesa prints `error: XDG_RUNTIME_DIR is invalid` on every start of a process without a private
/// runtime folder (headless machines, containers, CI). Give it one, unless one is set already.
fn ensure_runtime_dir() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_some() {
        return;
    }
    let user = std::env::var("USER").unwrap_or_else(|_| "default".into());
    let dir = std::env::temp_dir().join(format!("shapepose-runtime-{user}"));
    if std::fs::create_dir_all(&dir).is_ok() {
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
        }
        // SAFETY: called first thing in `main`, before any other thread exists.
        unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Pipeline { out, seed, models } => {
            for path in jobs::pipeline(&out, seed, &models)? {
                println!("wrote {}", path.display());
            }
        }
        Command::Render(args) => render(args)?,
        Command::List { shapenet, category } => {
            let ids = shapenet::list_models(&shapenet, category.parse()?)?;
            if ids.is_empty() {
                bail!(
                    "no {category} models under {}: expected <synset>/<id>/models/model_normalized.obj",
                    shapenet.display()
                );
            }
            for id in ids {
                println!("{id}");
            }
        }
        Command::Train(args) => train(args)?,
        Command::Info { dir } => info(&dir)?,
        Command::Bench {
            what:
                BenchCommand::Train {
                    model,
                    batch,
                    steps,
                    warmup,
                    device,
                    profile,
                },
        } => {
            let report = bench::train(&TrainBenchOptions {
                model,
                batch,
                steps,
                warmup,
                device,
            })?;
            println!(
                "train {model} batch {batch} on {device:?} ({} threads, {} parameters, {} images/step):",
                report.threads, report.parameters, report.images_per_step
            );
            for (name, t) in [
                ("forward", report.forward),
                ("backward", report.backward),
                ("adam", report.optimizer),
                ("step", report.step),
            ] {
                println!(
                    "  {name:<8} {:>8.1} ms median  {:>8.1} ms mean",
                    t.median_ms, t.mean_ms
                );
            }
            println!(
                "  {:.1} steps/s, {:.0} images/s (median step, {steps} timed steps)",
                1e3 / report.step.median_ms,
                report.images_per_step as f64 * 1e3 / report.step.median_ms
            );
            if profile {
                println!(
                    "per layer at {} images (median of 5; forward / backward ms):",
                    report.images_per_step
                );
                let layers = bench::profile_layers(report.images_per_step, device, 5)?;
                let total: f64 = layers.iter().map(|l| l.forward_ms + l.backward_ms).sum();
                for l in &layers {
                    println!(
                        "  {:<40} {:>7.1} / {:>7.1}  ({:>4.1}%)",
                        l.name,
                        l.forward_ms,
                        l.backward_ms,
                        100.0 * (l.forward_ms + l.backward_ms) / total
                    );
                }
            }
        }
        Command::Bench {
            what:
                BenchCommand::Render {
                    batch,
                    category,
                    instance,
                    seconds,
                    msaa,
                    tiles_per_side,
                },
        } => {
            if let Some(&too_big) = batch.iter().find(|&&b| b > MAX_VIEWS_PER_CALL) {
                bail!(
                    "--batch {too_big} is too large; expected at most {MAX_VIEWS_PER_CALL} views"
                );
            }
            if !(seconds.is_finite() && seconds > 0.0) {
                bail!("--seconds must be a positive number, got {seconds}");
            }
            let options = RenderBenchOptions {
                batches: batch,
                category: category.parse()?,
                instance,
                seconds,
                settings: RenderSettings {
                    msaa_samples: msaa,
                    tiles_per_side,
                    ..RenderSettings::default()
                },
            };
            let report = bench::render(&options)?;
            println!("adapter: {}", report.adapter);
            for r in &report.results {
                println!(
                    "render {category} instance {instance} ({} triangles) batch {:>4}: {:>8.1} views/s  {:>8.2} ms/batch  ({} batches)",
                    report.triangles, r.batch, r.views_per_second, r.ms_per_batch, r.submissions
                );
            }
        }
    }
    Ok(())
}

fn train(args: TrainArgs) -> Result<()> {
    let mut config = TrainConfig::load(&args.config)?;
    if let Some(steps) = args.steps {
        config.train.steps = steps;
    }
    if let Some(every) = args.checkpoint_every {
        config.train.checkpoint_every = every;
    }
    if let Some(every) = args.log_every {
        config.train.log_every = every;
    }
    if let Some(batch) = args.batch {
        config.train.batch_size = batch;
    }
    if let Some(seed) = args.seed {
        config.seed = seed;
    }
    config.validate()?;
    let out = args
        .out
        .unwrap_or_else(|| PathBuf::from(format!("runs/{}-{}", config.category, args.model)));
    let summary = shapepose::train::train(&TrainOptions {
        config,
        model: args.model,
        out,
        resume: args.resume,
        device: args.device,
        metrics_addr: args.metrics_addr,
        stop_after: None,
    })?;
    println!(
        "{} steps; run folder {}",
        summary.step,
        summary.out.display()
    );
    Ok(())
}

fn info(dir: &std::path::Path) -> Result<()> {
    let path = [train_files::CHECKPOINT, train_files::MODEL]
        .iter()
        .map(|name| dir.join(name))
        .find(|p| p.exists())
        .ok_or_else(|| {
            anyhow::anyhow!(
                "{} holds no {} or {}; expected a run folder or a shipped model folder",
                dir.display(),
                train_files::CHECKPOINT,
                train_files::MODEL
            )
        })?;
    let meta = Checkpoint::load(&path)?.meta;
    let paper = meta.model.paper_parameter_count();
    println!("run:        {}", dir.display());
    println!("category:   {}", meta.config.category);
    println!("model:      {}", meta.model);
    println!("step:       {} of {}", meta.step, meta.config.train.steps);
    println!(
        "parameters: {} (paper: {paper}, {:.1}%)",
        meta.parameters,
        100.0 * meta.parameters as f64 / paper as f64
    );
    println!(
        "trained:    {}",
        shapepose::train::format_duration(meta.train_seconds)
    );
    println!("lambda:     {:.4}", meta.geco.lambda);
    match meta.last_metrics {
        Some(metrics) => println!("last:       {metrics}"),
        None => println!("last:       no metrics logged yet"),
    }
    Ok(())
}

/// The most views one `render` run writes (each is a PNG file).
const MAX_VIEWS: usize = 1_000_000;

fn render(args: RenderArgs) -> Result<()> {
    let triangle_budget = args.triangle_budget.unwrap_or(DEFAULT_TRIANGLE_BUDGET);
    if triangle_budget == 0 {
        bail!("--triangle-budget must be at least 1");
    }
    let options = ObjOptions {
        up: args.up.as_deref().unwrap_or("y").parse::<UpAxis>()?,
        triangle_budget,
    };
    let source = match (&args.mesh, &args.shapenet) {
        (Some(path), None) => MeshSource::Obj {
            path: path.clone(),
            options,
        },
        (None, Some(root)) => MeshSource::ShapeNet {
            root: root.clone(),
            category: required_category(&args)?,
            model_id: args.model_id.clone().unwrap_or_default(),
            options,
        },
        _ => MeshSource::Procedural {
            category: required_category(&args)?,
            instance: args.instance.unwrap_or(0),
        },
    };
    let views = match (args.azimuth, args.elevation) {
        (Some(azimuth), Some(elevation)) => ViewChoice::Given(Viewpoint::new(
            azimuth,
            elevation,
            args.radius.unwrap_or(DEFAULT_RADIUS),
        )?),
        _ => {
            if !(1..=MAX_VIEWS).contains(&args.views) {
                bail!("--views must be from 1 to {MAX_VIEWS}, got {}", args.views);
            }
            ViewChoice::Random {
                count: args.views,
                seed: args.seed,
            }
        }
    };
    let settings = RenderSettings {
        msaa_samples: args.msaa,
        ..RenderSettings::default()
    };
    let report = jobs::render_to_folder(&source, views, settings, &args.out)?;
    println!(
        "rendered {} views of a {}-triangle mesh in {:.3} s on {}; wrote {}",
        report.views,
        report.triangles,
        report.render_seconds,
        report.adapter,
        args.out.display()
    );
    Ok(())
}

fn required_category(args: &RenderArgs) -> Result<Category> {
    match &args.category {
        Some(name) => Ok(name.parse()?),
        None => bail!("--category is required (mug, bottle, bowl or can) unless --mesh is given"),
    }
}
