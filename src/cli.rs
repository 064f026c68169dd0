//! The `shapepose` command line: parses arguments and hands them to the library's jobs. It lives
//! in the library, not in `main.rs` (which only calls [`main`]), so that tests can hold other
//! artefacts to the real parser: [`check_arguments`] accepts exactly what the binary accepts (the
//! cluster manifests' container arguments, say).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

use anyhow::{Result, bail};
use clap::{Args, Parser, Subcommand};
use std::net::SocketAddr;

use crate::bench::{self, RenderBenchOptions, TrainBenchOptions};
use crate::camera::{DEFAULT_RADIUS, Viewpoint};
use crate::checkpoint::{Checkpoint, files};
use crate::config::TrainConfig;
use crate::eval::{EvalOptions, Protocol, TestObjects};
use crate::jobs::{self, MeshSource, Preferred, ReachJob, ViewChoice};
use crate::mesh::DEFAULT_TRIANGLE_BUDGET;
use crate::mesh::obj::{ObjOptions, UpAxis};
use crate::mesh::procedural::Category;
use crate::mesh::shapenet;
use crate::model::{ComputeDevice, ModelKind};
use crate::render::RenderSettings;
use crate::serve::connections::ConnectionLimits;
use crate::train::refit::RefitOptions;
use crate::train::{Overrides, ScheduleOverrides, TrainOptions};

/// Headless renderer, trainer and server for object-centric deep active inference models.
#[derive(Parser)]
#[command(name = "shapepose", version)]
struct Cli {
    /// Log lines as text (coloured only on a terminal) or as JSON objects, one per line.
    #[arg(long, global = true, default_value = "text")]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Command,
}

/// How log lines are written to stderr.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum LogFormat {
    /// Human-readable lines; colour only when stderr is a terminal.
    Text,
    /// One JSON object per line (with the request id and route for the server's lines).
    Json,
}

#[derive(Subcommand)]
enum Command {
    /// The main job on the built-in procedural meshes: a contact sheet of every category, the
    /// shipped models' one-step predictions on unseen test instances, short training runs of the
    /// three models, and the paper's experiments on them and on the shipped models.
    Pipeline {
        /// Output folder.
        #[arg(long, default_value = "out/pipeline")]
        out: PathBuf,
        /// Seed of the viewpoints.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Folder of shipped models whose one-step predictions are drawn and evaluated too.
        #[arg(long, default_value = "models")]
        models: PathBuf,
        /// Optimisation steps of the short training runs the job makes and evaluates.
        #[arg(long, default_value_t = jobs::PipelineTraining::default().steps)]
        train_steps: u64,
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
    /// Fit a planner's transition to a trained VAE's or VAEsp's frozen encoder (a second, short
    /// stage after `train`; see docs/training.md): writes model.ckpt.
    Refit(RefitArgs),
    /// Print a run's (or shipped model's) category, model, step, parameters and last metrics.
    Info {
        /// Run folder (with checkpoint.ckpt or model.ckpt).
        dir: PathBuf,
    },
    /// The paper's experiments on test instances: writes report.md, results.json and figures.
    Eval(EvalArgs),
    /// Writes report.md, summary.md and their JSON again from the results.json files of an
    /// earlier `eval`, without evaluating: the figures stay, the tests against the references and
    /// the verdicts on the paper's claims are recomputed from them.
    Report {
        /// A category's report folder, or the folder of `eval --all` (one folder per category).
        #[arg(long, default_value = "reports")]
        reports: PathBuf,
    },
    /// One closed-loop reach toward a preferred view, in the renderer; prints the steps as JSON.
    Reach(ReachArgs),
    /// The predicted next latent belief (JSON) and imagined next view of one image and action.
    Predict(PredictArgs),
    /// The MSE and SSIM of two images (JSON).
    Compare {
        /// First image (PNG or JPEG).
        a: PathBuf,
        /// Second image.
        b: PathBuf,
    },
    /// A sheet of the same unseen test observations predicted by several models, to compare
    /// them by eye: rows input view, true next view, then each --run's one-step prediction;
    /// columns eval's first observations for the seed.
    Sheet(SheetArgs),
    /// Serve the models under a runs folder over HTTP (see docs/service.md).
    Serve(ServeArgs),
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
    #[arg(long, requires = "azimuth", allow_hyphen_values = true)]
    radius: Option<f32>,
    /// Also write depth_NNN.png: depth along the optical axis, 16-bit, 0.2 mm per unit (see
    /// poses.json).
    #[arg(long)]
    depth: bool,
    /// Also write mask_NNN.png: the object's silhouette (255) on 0.
    #[arg(long)]
    mask: bool,
    /// MSAA samples (4, or 1 for no anti-aliasing: about three times faster on lavapipe).
    #[arg(long, default_value_t = RenderSettings::default().msaa_samples)]
    msaa: u32,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct ServeArgs {
    /// Folder whose checkpoints are served (run folders a few levels deep; category and model are
    /// read from each checkpoint). Checkpoints that appear or change there are loaded live.
    #[arg(long, default_value = "models")]
    runs: PathBuf,
    /// Address to listen on (port 0 picks a free one).
    #[arg(long, default_value = "127.0.0.1:8080", value_parser = parse_socket_address)]
    addr: SocketAddr,
    /// cpu (burn flex) or wgpu.
    #[arg(long, default_value = "cpu")]
    device: ComputeDevice,
    /// Request bodies above this many bytes are refused (413).
    #[arg(long, default_value_t = crate::serve::DEFAULT_MAX_BODY_BYTES)]
    max_body_bytes: usize,
    /// Seconds before an unanswered request is answered 503.
    #[arg(long, default_value_t = 60.0)]
    request_timeout: f64,
    /// Seconds between checks of the runs folder for new or changed checkpoints.
    #[arg(long, default_value_t = 2.0)]
    reload_interval: f64,
    /// Requests that may wait for one model before 503.
    #[arg(long, default_value_t = crate::serve::worker::WorkerSettings::default().queue)]
    queue: usize,
    /// The most concurrent encode requests answered by one batch (1: no batching) [default: 32
    /// with --device wgpu; 1 on the CPU, where `bench serve` measured batching slower].
    #[arg(long)]
    max_batch: Option<usize>,
    /// /v1 requests answered at once; more are refused with 503 and Retry-After.
    #[arg(long, default_value_t = crate::serve::ServeOptions::default().max_in_flight)]
    max_in_flight: usize,
    /// Seconds a request's body may take to arrive (408 past it).
    #[arg(long, default_value_t = crate::serve::body::DEFAULT_BODY_TIMEOUT.as_secs_f64())]
    body_timeout: f64,
    /// Seconds a client has to send a request's headers; an idle kept-alive connection is closed
    /// after as long.
    #[arg(long, default_value_t = ConnectionLimits::default().header_read_timeout.as_secs_f64())]
    header_timeout: f64,
    /// Connections open at once; one more is closed as soon as it is accepted.
    #[arg(long, default_value_t = ConnectionLimits::default().max_connections)]
    max_connections: usize,
    /// Seconds a shutdown (SIGTERM) waits for requests in flight before it drops every
    /// connection; keep it below the pod's termination grace period.
    #[arg(long, default_value_t = ConnectionLimits::default().drain_timeout.as_secs_f64())]
    drain_timeout: f64,
    /// A file holding the bearer token every /v1 route then requires (at least 16 visible ASCII
    /// characters; a mounted secret). Health, readiness and metrics stay open.
    #[arg(long, env = "SHAPEPOSE_AUTH_TOKEN_FILE")]
    auth_token_file: Option<PathBuf>,
}

impl ServeArgs {
    fn options(&self) -> Result<crate::serve::ServeOptions> {
        let seconds = |name: &str, value: f64| {
            if value.is_finite() && value > 0.0 && value < 1e6 {
                Ok(std::time::Duration::from_secs_f64(value))
            } else {
                Err(anyhow::anyhow!(
                    "--{name} is {value}; expected a positive number of seconds"
                ))
            }
        };
        let max_batch = self.max_batch.unwrap_or(match self.device {
            ComputeDevice::Cpu => 1,
            ComputeDevice::Wgpu => crate::serve::worker::WorkerSettings::default().max_batch,
        });
        if max_batch == 0 || self.queue == 0 || self.max_in_flight == 0 || self.max_connections == 0
        {
            bail!("--max-batch, --queue, --max-in-flight and --max-connections must be at least 1");
        }
        let auth_token = self
            .auth_token_file
            .as_deref()
            .map(crate::serve::admission::AuthToken::from_file)
            .transpose()?;
        Ok(crate::serve::ServeOptions {
            runs: self.runs.clone(),
            address: self.addr,
            device: self.device,
            max_body_bytes: self.max_body_bytes,
            request_timeout: seconds("request-timeout", self.request_timeout)?,
            reload_interval: seconds("reload-interval", self.reload_interval)?,
            workers: crate::serve::worker::WorkerSettings {
                queue: self.queue,
                max_batch,
            },
            max_in_flight: self.max_in_flight,
            body_timeout: seconds("body-timeout", self.body_timeout)?,
            auth_token,
            connections: ConnectionLimits {
                header_read_timeout: seconds("header-timeout", self.header_timeout)?,
                max_connections: self.max_connections,
                drain_timeout: seconds("drain-timeout", self.drain_timeout)?,
            },
            ..crate::serve::ServeOptions::default()
        })
    }
}

#[derive(Args)]
struct TrainArgs {
    /// Configuration file, e.g. config/bottle.toml (with --resume: optional, and it must agree
    /// with the run's own configuration).
    #[arg(long, required_unless_present_any = ["resume", "job_index"])]
    config: Option<PathBuf>,
    /// Which model: vaesp, vae or gqn (with --resume: optional, read from the run's checkpoint).
    #[arg(long, required_unless_present_any = ["job_index", "resume"])]
    model: Option<ModelKind>,
    /// Train pair N (0–11) of the twelve (category, model) pairs, categories in the order bottle,
    /// bowl, can, mug and models vae, gqn, vaesp: the config is `--config-dir/<category>.toml`,
    /// the run folder `--runs/<category>-<model>` (a cluster's Indexed Job gives each pod its N).
    #[arg(long, conflicts_with_all = ["config", "model", "out"], requires = "runs")]
    job_index: Option<usize>,
    /// With --job-index: the folder of the category configs.
    #[arg(long, default_value = "config", requires = "job_index")]
    config_dir: PathBuf,
    /// With --job-index: the folder that holds every pair's run folder.
    #[arg(long, requires = "job_index")]
    runs: Option<PathBuf>,
    /// Total optimisation steps (overrides train.steps).
    #[arg(long)]
    steps: Option<u64>,
    /// Run folder [default: runs/<category>-<model>].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue the run in --out from its checkpoint, with its own configuration and model
    /// (starts fresh if there is none, given --model). Only --steps, --checkpoint-every,
    /// --log-every and --metrics-addr may change.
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
    /// Serve Prometheus metrics on this address while training, e.g. 127.0.0.1:9100 or
    /// localhost:9100.
    #[arg(long, value_parser = parse_socket_address)]
    metrics_addr: Option<SocketAddr>,
    /// Seed (overrides seed).
    #[arg(long)]
    seed: Option<u64>,
    /// Once the run has finished its steps, fit the planner's transition to its frozen encoder,
    /// as `shapepose refit --run` on the run folder does (the VAE and VAEsp; the GQN has no
    /// transition), unless its model.ckpt holds a whole refit already: a cluster's job then ends
    /// with the model the planner needs, and a rescheduled pod does not fit it twice.
    #[arg(long)]
    refit: bool,
    /// With --refit: the refit's optimisation steps.
    #[arg(long, default_value_t = RefitOptions::default().steps, requires = "refit")]
    refit_steps: u64,
}

#[derive(Args)]
#[command(group(clap::ArgGroup::new("which").required(true).args(["category", "all"])))]
struct EvalArgs {
    /// Category to evaluate (mug, bottle, bowl, can).
    #[arg(long)]
    category: Option<Category>,
    /// Evaluate all four categories and write a summary.
    #[arg(long)]
    all: bool,
    /// Folder of run folders (`<category>-<model>/`), e.g. the shipped models/.
    #[arg(long, default_value = "models")]
    runs: PathBuf,
    /// Output folder (with --all, one sub-folder per category and summary.md).
    #[arg(long)]
    out: PathBuf,
    /// Test observations of the one-step prediction experiment.
    #[arg(long, default_value_t = Protocol::default().observations)]
    observations: usize,
    /// Test meshes (tasks) of the reaching experiment.
    #[arg(long, default_value_t = Protocol::default().meshes)]
    meshes: usize,
    /// Candidate viewpoints per plan.
    #[arg(long, default_value_t = Protocol::default().candidates)]
    candidates: usize,
    /// Steps of the multi-step reach (0 skips it).
    #[arg(long, default_value_t = Protocol::default().reach_steps)]
    reach_steps: usize,
    /// Candidates per plan of the multi-step reach.
    #[arg(long, default_value_t = Protocol::default().reach_step_candidates)]
    reach_step_candidates: usize,
    /// Views per set of the disentanglement experiment.
    #[arg(long, default_value_t = Protocol::default().latent_views)]
    latent_views: usize,
    /// Rounds of cross-entropy refinement of the `+ CEM` reaching rows and the multi-step reach
    /// (0: neither refines, and there are no `+ CEM` rows).
    #[arg(long, default_value_t = Protocol::default().refine_rounds)]
    refine_rounds: usize,
    /// Latents drawn per candidate to estimate the `+ CEM` rows' and the multi-step reach's
    /// expected free energy by Monte Carlo (0: the closed form).
    #[arg(long, default_value_t = 0)]
    samples: usize,
    /// Degrees over which the `+ CEM` rows' and the multi-step reach's plans correct the
    /// transition's predictions near the camera by its error at staying put (0: no correction).
    #[arg(long, default_value_t = Protocol::default().anchor_width_deg)]
    anchor_width: f32,
    /// Candidates of the `vae (image space)` and `vaesp (image space)` reaching rows, which score
    /// by the GQN's criterion over the first this many of each task's candidates (0: no such rows).
    #[arg(long, default_value_t = Protocol::default().image_space_candidates)]
    image_space_candidates: usize,
    /// Seed of every draw.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Test objects from a folder of OBJ models (one per sub-folder) instead of the procedural
    /// test instances.
    #[arg(long)]
    test_meshes: Option<PathBuf>,
    /// Up axis of the test meshes: y (default) or z.
    #[arg(long, requires = "test_meshes")]
    up: Option<String>,
    /// cpu (burn flex) or wgpu.
    #[arg(long, default_value = "cpu")]
    device: ComputeDevice,
}

#[derive(Args)]
#[command(group(clap::ArgGroup::new("goal").required(true).args(["preferred", "preferred_image"])))]
struct ReachArgs {
    /// Run folder (or checkpoint file) of the model.
    #[arg(long)]
    run: PathBuf,
    /// Procedural category of the agent's object [default: the model's].
    #[arg(long, conflicts_with = "mesh")]
    category: Option<Category>,
    /// Procedural instance id of the agent's object [default: the first test instance].
    #[arg(long, conflicts_with = "mesh")]
    instance: Option<u64>,
    /// The agent's object from an .obj file or folder.
    #[arg(long)]
    mesh: Option<PathBuf>,
    /// Up axis of --mesh: y (default) or z.
    #[arg(long, requires = "mesh")]
    up: Option<String>,
    /// Start viewpoint AZ,EL[,R] (degrees, world units).
    #[arg(long, value_parser = parse_viewpoint, allow_hyphen_values = true)]
    start: Viewpoint,
    /// Preferred viewpoint AZ,EL[,R]; the preferred image is a render of it.
    #[arg(long, value_parser = parse_viewpoint, allow_hyphen_values = true)]
    preferred: Option<Viewpoint>,
    /// The preferred image shows this procedural instance instead of the agent's own object.
    #[arg(long, requires = "preferred", conflicts_with = "preferred_mesh")]
    preferred_instance: Option<u64>,
    /// The preferred image shows this mesh instead of the agent's own object.
    #[arg(long, requires = "preferred")]
    preferred_mesh: Option<PathBuf>,
    /// Up axis of --preferred-mesh.
    #[arg(long, requires = "preferred_mesh")]
    preferred_up: Option<String>,
    /// A preferred image file (PNG or JPEG, any size) instead of a rendered view.
    #[arg(long, conflicts_with_all = ["preferred_instance", "preferred_mesh"])]
    preferred_image: Option<PathBuf>,
    /// Closed-loop steps (plan, move, observe).
    #[arg(long, default_value_t = 1)]
    steps: usize,
    /// Candidate viewpoints per plan.
    #[arg(long, default_value_t = crate::agent::DEFAULT_CANDIDATES)]
    candidates: usize,
    /// Seed of the candidates.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    planner: PlannerArgs,
    /// Write the rendered and imagined views and a strip of the trajectory here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// cpu (burn flex) or wgpu.
    #[arg(long, default_value = "cpu")]
    device: ComputeDevice,
}

/// How a plan searches and scores its candidates (reach and bench plan).
#[derive(Args)]
struct PlannerArgs {
    /// Rounds of cross-entropy refinement after each plan's uniform draw of candidates (0: the
    /// paper's single uniform draw).
    #[arg(long, default_value_t = crate::agent::DEFAULT_REFINE_ROUNDS)]
    refine_rounds: usize,
    /// Latents drawn from each candidate's predicted belief to estimate its expected free energy
    /// by Monte Carlo (0: the closed form of the expectation).
    #[arg(long, default_value_t = 0)]
    samples: usize,
    /// Degrees over which each plan corrects the transition's predictions near the camera by its
    /// error at staying put (0: no correction, the paper's plan).
    #[arg(long, default_value_t = crate::agent::DEFAULT_ANCHOR_WIDTH_DEG)]
    anchor_width: f32,
}

#[derive(Args)]
#[command(group(clap::ArgGroup::new("motion").required(true).args(["action", "to"])))]
struct PredictArgs {
    /// Run folder (or checkpoint file) of the model.
    #[arg(long)]
    run: PathBuf,
    /// The current view (PNG or JPEG, any size).
    #[arg(long)]
    image: PathBuf,
    /// The 7-D action a1,…,a7 (next camera position in the current camera's frame, then the
    /// relative rotation quaternion x, y, z, w).
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        conflicts_with = "to"
    )]
    action: Option<Vec<f32>>,
    /// The current viewpoint AZ,EL[,R] [default: 0,0,1.6]; the GQN draws absolute poses.
    #[arg(long, value_parser = parse_viewpoint, allow_hyphen_values = true)]
    from: Option<Viewpoint>,
    /// The next viewpoint AZ,EL[,R]: the action is the move from --from to it.
    #[arg(long, value_parser = parse_viewpoint, allow_hyphen_values = true)]
    to: Option<Viewpoint>,
    /// Write the imagined next view to this PNG.
    #[arg(long)]
    out: Option<PathBuf>,
    /// cpu (burn flex) or wgpu.
    #[arg(long, default_value = "cpu")]
    device: ComputeDevice,
}

/// Arguments of `shapepose refit`.
#[derive(Args)]
struct RefitArgs {
    /// The trained run folder: the refit starts from its checkpoint.ckpt (the joint training's
    /// last weights), else its model.ckpt.
    #[arg(long)]
    run: PathBuf,
    /// Folder for the refitted model.ckpt [default: the run folder, which needs its
    /// checkpoint.ckpt].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Optimisation steps.
    #[arg(long, default_value_t = RefitOptions::default().steps)]
    steps: u64,
    /// View pairs per step.
    #[arg(long, default_value_t = RefitOptions::default().batch_size)]
    batch: usize,
    /// Peak learning rate (cosine decay to zero).
    #[arg(long, default_value_t = RefitOptions::default().learning_rate)]
    learning_rate: f64,
    /// cpu (burn flex) or wgpu.
    #[arg(long, default_value = "cpu")]
    device: ComputeDevice,
}

/// Arguments of `shapepose sheet`.
#[derive(Args)]
struct SheetArgs {
    /// Category (mug, bottle, bowl, can) of the runs and of the test objects drawn.
    #[arg(long)]
    category: String,
    /// Run folder (or shipped model), one row each in the order given; repeat the flag.
    #[arg(long = "run", required = true)]
    runs: Vec<PathBuf>,
    /// Observations, one column each.
    #[arg(long, default_value_t = 8)]
    columns: usize,
    /// Nearby moves (within ±60° azimuth and ±30° elevation, eval's nearby row) instead of the
    /// paper's uniform ones.
    #[arg(long)]
    nearby: bool,
    /// Seed of the observations (eval's: the same seed gives eval's first observations).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The PNG to write.
    #[arg(long)]
    out: PathBuf,
    /// cpu (burn flex) or wgpu.
    #[arg(long, default_value = "cpu")]
    device: ComputeDevice,
}

/// Parses `AZ,EL` or `AZ,EL,R` (degrees, world units) into a checked viewpoint.
fn parse_viewpoint(text: &str) -> Result<Viewpoint, String> {
    let values: Vec<f32> = text
        .split(',')
        .map(|v| v.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("`{text}` is not AZ,EL or AZ,EL,R in numbers"))?;
    let (azimuth, elevation, radius) = match values[..] {
        [a, e] => (a, e, DEFAULT_RADIUS),
        [a, e, r] => (a, e, r),
        _ => {
            return Err(format!(
                "`{text}` has {} numbers; expected AZ,EL or AZ,EL,R",
                values.len()
            ));
        }
    };
    Viewpoint::new(azimuth, elevation, radius).map_err(|e| e.to_string())
}

#[derive(Subcommand)]
enum BenchCommand {
    /// How an OBJ mesh looks simplified to its triangle budget against unsimplified: SSIM and the
    /// share of lit pixels lost to black, over seeded views.
    Simplify {
        /// The .obj file (or folder of them).
        #[arg(long)]
        mesh: PathBuf,
        /// Up axis of the file: y (default) or z.
        #[arg(long, default_value = "y")]
        up: String,
        /// The triangle budget.
        #[arg(long, default_value_t = DEFAULT_TRIANGLE_BUDGET)]
        triangle_budget: usize,
        /// Views compared.
        #[arg(long, default_value_t = 8)]
        views: usize,
    },
    /// The server under load on loopback: encode throughput and latency (with and without
    /// batching), plan latency, and a mixed run with malformed requests (status counts, memory).
    Serve(crate::serve::load::LoadOptions),
    /// Hostile clients against the real server binary: decompression bombs, floods, slowloris,
    /// oversized and trickled bodies, abandoned plans, SIGTERM with unfinished headers (a table
    /// of answers, memory peaks and /healthz latency).
    Attack(crate::serve::attack::AttackOptions),
    /// Milliseconds per planning step over K candidate viewpoints (untrained weights).
    Plan {
        /// Which model: vaesp, vae or gqn.
        #[arg(long, default_value = "vaesp")]
        model: ModelKind,
        /// Candidate viewpoints per plan.
        #[arg(long, default_value_t = crate::agent::DEFAULT_CANDIDATES)]
        candidates: usize,
        /// Timed plans.
        #[arg(long, default_value_t = 20)]
        repeats: usize,
        #[command(flatten)]
        planner: PlannerArgs,
        /// cpu (burn flex) or wgpu.
        #[arg(long, default_value = "cpu")]
        device: ComputeDevice,
    },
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
        /// Draw this .obj file (or folder of them) instead of a procedural instance.
        #[arg(long)]
        mesh: Option<PathBuf>,
        /// Up axis of the OBJ file: y (default) or z.
        #[arg(long, requires = "mesh")]
        up: Option<String>,
        /// The OBJ mesh is simplified to about this many triangles.
        #[arg(long, requires = "mesh", default_value_t = DEFAULT_TRIANGLE_BUDGET)]
        triangle_budget: usize,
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
        /// The objective's chroma weight (`geco.chroma_weight`; 1: the paper's plain error).
        #[arg(long, default_value_t = 1.0)]
        chroma_weight: f64,
        /// The weight of the images' 1 − SSIM in the loss (`geco.ssim_weight`; 0: the paper's
        /// objective, the SSIM not computed).
        #[arg(long, default_value_t = 0.0)]
        ssim_weight: f64,
        /// Also time every encoder and decoder layer alone, forward and backward.
        #[arg(long)]
        profile: bool,
    },
}

/// Runs the command line of this process: `shapepose`'s `main`.
pub fn main() -> ExitCode {
    ensure_runtime_dir();
    let cli = Cli::parse();
    // The server hands freed memory back instead (see `serve`'s `trim_heap`): a burst of large
    // requests must not leave an idle server at its peak.
    if !matches!(cli.command, Command::Serve(_)) {
        retain_freed_memory();
    }
    if cli.command.opens_no_socket() {
        die_quietly_on_a_closed_pipe();
    }
    init_logging(cli.log_format);
    keep_default_device_on_the_cpu(&cli);
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Whether `arguments` (without the program name) are a command line the binary accepts; the
/// parser's message when not.
pub fn check_arguments<I, T>(arguments: I) -> Result<(), String>
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    let program = std::iter::once(std::ffi::OsString::from("shapepose"));
    Cli::try_parse_from(program.chain(arguments.into_iter().map(Into::into)))
        .map(|_| ())
        .map_err(|e| e.to_string())
}

/// Log lines on stderr: text, coloured only on a terminal (a container's or a pipe's log gets no
/// escape codes), or one JSON object per line with the current span's fields (the server's
/// request id and route).
fn init_logging(format: LogFormat) {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| "info,wgpu_core=warn,wgpu_hal=error,naga=warn".into());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Text => builder.with_ansi(std::io::stderr().is_terminal()).init(),
        LogFormat::Json => builder
            .json()
            .with_current_span(true)
            .with_span_list(false)
            .init(),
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

impl Command {
    /// Whether the command neither serves nor calls anything over a socket (`serve`, `bench
    /// serve` and `bench attack` do, and `train` serves its metrics), so that a closed socket
    /// cannot be what raises SIGPIPE in it.
    fn opens_no_socket(&self) -> bool {
        !matches!(
            self,
            Command::Serve(_)
                | Command::Train(_)
                | Command::Bench {
                    what: BenchCommand::Serve(_) | BenchCommand::Attack(_)
                }
        )
    }
}

/// `shapepose info run | head -1` must end as `ls | head -1` does, not with a panic: Rust ignores
/// SIGPIPE, so a print to a pipe whose reader is gone fails and `println!` panics on it. Commands
/// that open no socket take the default action back, the end that every Unix tool has there;
/// the others keep ignoring it, so that one client's closed connection cannot end a server or a
/// training run.
fn die_quietly_on_a_closed_pipe() {
    #[cfg(unix)]
    // SAFETY: restoring a signal's default disposition, before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// Mesa prints `error: XDG_RUNTIME_DIR is invalid` on every start of a process without a private
/// runtime folder (headless machines, containers, CI). Give it one, unless one is set already;
/// one that is set but missing (the container's `/tmp/runtime` on an emptyDir) is created.
fn ensure_runtime_dir() {
    if let Some(set) = std::env::var_os("XDG_RUNTIME_DIR") {
        let set = PathBuf::from(set);
        if !set.exists() {
            create_private_dir(&set);
        }
        return;
    }
    let user = std::env::var("USER").unwrap_or_else(|_| "default".into());
    let dir = std::env::temp_dir().join(format!("shapepose-runtime-{user}"));
    if create_private_dir(&dir) {
        // SAFETY: called first thing in `main`, before any other thread exists.
        unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
    }
}

/// Creates `dir` (and its parents) readable by this user only; whether it exists now.
fn create_private_dir(dir: &Path) -> bool {
    if std::fs::create_dir_all(dir).is_err() {
        return false;
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let _ = std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700));
    }
    true
}

/// burn's optimiser restores its state on `Device::default()`, which with the wgpu backend compiled
/// in is the wgpu device: resuming a CPU run started a wgpu runtime, whose GL probe logged an EGL
/// `ERROR` on machines without a GL driver. A job that trains on the CPU (`train --device cpu`, and
/// `pipeline`, whose training resumes its runs) pins burn's default to its CPU backend (unless
/// `BURN_DEVICE` says otherwise).
fn keep_default_device_on_the_cpu(cli: &Cli) {
    let on_cpu = match &cli.command {
        Command::Train(args) => args.device == ComputeDevice::Cpu,
        Command::Refit(args) => args.device == ComputeDevice::Cpu,
        Command::Pipeline { .. } => true,
        Command::Serve(args) => args.device == ComputeDevice::Cpu,
        _ => false,
    };
    if on_cpu && std::env::var_os("BURN_DEVICE").is_none() {
        // SAFETY: called in `main` before any thread is started.
        unsafe { std::env::set_var("BURN_DEVICE", "flex") };
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Pipeline {
            out,
            seed,
            models,
            train_steps,
        } => pipeline(&out, seed, &models, train_steps)?,
        Command::Render(args) => render(args)?,
        Command::List { shapenet, category } => list(&shapenet, &category)?,
        Command::Train(args) => return train(args),
        Command::Eval(args) => eval(args)?,
        Command::Report { reports } => report(&reports)?,
        Command::Reach(args) => reach(args)?,
        Command::Predict(args) => predict(args)?,
        Command::Compare { a, b } => {
            let (mse, ssim) = jobs::compare(&a, &b)?;
            println!("{}", serde_json::json!({ "mse": mse, "ssim": ssim }));
        }
        Command::Refit(args) => {
            let interrupt = stop_on_signals()?;
            return refit(RefitOptions {
                run: args.run,
                out: args.out,
                steps: args.steps,
                batch_size: args.batch,
                learning_rate: args.learning_rate,
                device: args.device,
                interrupt: Some(interrupt),
            });
        }
        Command::Sheet(args) => {
            let sheet = crate::eval::comparison_sheet(&crate::eval::SheetOptions {
                runs: args.runs,
                category: args.category.parse()?,
                columns: args.columns,
                nearby: args.nearby,
                seed: args.seed,
                device: args.device,
            })?;
            crate::render::save_png(&sheet, &args.out)?;
            println!("{}", args.out.display());
        }
        Command::Info { dir } => info(&dir)?,
        Command::Serve(args) => crate::serve::serve(
            args.options()?,
            crate::serve::termination_signal(),
            |_, _| {},
        )?,
        Command::Bench { what } => run_bench(what)?,
    }
    Ok(ExitCode::SUCCESS)
}

/// The main job: renders, then trains and evaluates (see [`jobs::pipeline`]), printing what it
/// wrote.
fn pipeline(out: &Path, seed: u64, models: &Path, train_steps: u64) -> Result<()> {
    for path in jobs::pipeline(out, seed, models)? {
        println!("wrote {}", path.display());
    }
    let plan = jobs::PipelineTraining {
        steps: train_steps,
        ..Default::default()
    };
    for report in jobs::pipeline_train_and_evaluate(out, models, &plan)? {
        println!("report: {}", report.display());
    }
    Ok(())
}

/// Prints the model ids of `category` in a ShapeNetCore v2 copy.
fn list(shapenet: &Path, category: &str) -> Result<()> {
    let ids = shapenet::list_models(shapenet, category.parse()?)?;
    if ids.is_empty() {
        bail!(
            "no {category} models under {}: expected <synset>/<id>/models/model_normalized.obj",
            shapenet.display()
        );
    }
    for id in ids {
        println!("{id}");
    }
    Ok(())
}

/// Runs one benchmark and prints its figures (each report's own `Display`).
fn run_bench(what: BenchCommand) -> Result<()> {
    match what {
        BenchCommand::Plan {
            model,
            candidates,
            repeats,
            planner,
            device,
        } => {
            let options = crate::agent::PlanOptions {
                candidates,
                refine_rounds: planner.refine_rounds,
                samples: planner.samples,
                anchor_width_deg: planner.anchor_width,
                ..Default::default()
            };
            print!("{}", bench::plan(model, &options, repeats, device)?);
        }
        BenchCommand::Serve(options) => print!("{}", crate::serve::load::run(&options)?),
        BenchCommand::Attack(options) => print!("{}", crate::serve::attack::run(&options)?),
        BenchCommand::Simplify {
            mesh,
            up,
            triangle_budget,
            views,
        } => print!(
            "{}",
            bench::simplify(&mesh, up.parse::<UpAxis>()?, triangle_budget, views)?
        ),
        BenchCommand::Train {
            model,
            batch,
            steps,
            warmup,
            device,
            chroma_weight,
            ssim_weight,
            profile,
        } => {
            let report = bench::train(&TrainBenchOptions {
                model,
                batch,
                steps,
                warmup,
                device,
                chroma_weight,
                ssim_weight,
            })?;
            print!("{report}");
            if profile {
                print!(
                    "{}",
                    bench::profile_layers(report.images_per_step, device, 5)?
                );
            }
        }
        BenchCommand::Render {
            batch,
            category,
            instance,
            mesh,
            up,
            triangle_budget,
            seconds,
            msaa,
            tiles_per_side,
        } => {
            let source = match mesh {
                Some(path) => mesh_source(path, up.as_deref(), triangle_budget)?,
                None => MeshSource::Procedural {
                    category: category.parse()?,
                    instance,
                },
            };
            let options = RenderBenchOptions {
                batches: batch,
                mesh: source,
                seconds,
                settings: RenderSettings {
                    msaa_samples: msaa,
                    tiles_per_side,
                    ..RenderSettings::default()
                },
            };
            print!("{}", bench::render(&options)?);
        }
    }
    Ok(())
}

/// `HOST:PORT` with HOST an IP address or a name the system resolves (`localhost:9100`).
fn parse_socket_address(text: &str) -> Result<SocketAddr, String> {
    use std::net::ToSocketAddrs;
    text.to_socket_addrs()
        .map_err(|e| {
            format!("cannot resolve '{text}' ({e}); expected HOST:PORT, e.g. 127.0.0.1:9100")
        })?
        .next()
        .ok_or_else(|| format!("'{text}' resolves to no address; expected HOST:PORT"))
}

/// The (category, model) pair of `--job-index`, in the documented order.
fn job_pair(index: usize) -> Result<(Category, ModelKind)> {
    const CATEGORIES: [Category; 4] = [
        Category::Bottle,
        Category::Bowl,
        Category::Can,
        Category::Mug,
    ];
    const MODELS: [ModelKind; 3] = [ModelKind::Vae, ModelKind::Gqn, ModelKind::Vaesp];
    if index >= CATEGORIES.len() * MODELS.len() {
        bail!("--job-index is {index}; expected 0 to 11 (four categories times three models)");
    }
    Ok((
        CATEGORIES[index / MODELS.len()],
        MODELS[index % MODELS.len()],
    ))
}

/// The model of the run in `out` that `train --resume` continues without `--model`: the one its
/// training checkpoint names.
fn resumed_model(out: &Path) -> Result<ModelKind> {
    let checkpoint = out.join(crate::checkpoint::files::CHECKPOINT);
    if !checkpoint.is_file() {
        let name = crate::checkpoint::files::CHECKPOINT;
        if out.join(crate::checkpoint::files::MODEL).is_file() {
            bail!(
                "{} holds a finished model and no {name}: there is no run to resume",
                out.display()
            );
        }
        bail!(
            "{} holds no {name}, so there is no model to read; pass --model (vaesp, vae or gqn) \
             to start the run",
            out.display()
        );
    }
    Ok(crate::checkpoint::Checkpoint::load(&checkpoint)?.meta.model)
}

fn train(args: TrainArgs) -> Result<ExitCode> {
    let (config_file, model, out) = match (args.job_index, &args.runs) {
        (Some(index), Some(runs)) => {
            let (category, model) = job_pair(index)?;
            let name = category.name();
            (
                Some(args.config_dir.join(format!("{name}.toml"))),
                model,
                Some(runs.join(format!("{name}-{model}"))),
            )
        }
        _ => {
            let model = match (args.model, &args.out) {
                (Some(model), _) => model,
                (None, Some(out)) if args.resume => resumed_model(out)?,
                (None, _) => bail!("--model is required (vaesp, vae or gqn)"),
            };
            (args.config, model, args.out)
        }
    };
    let config = config_file.as_deref().map(TrainConfig::load).transpose()?;
    let out = match (out, &config) {
        (Some(out), _) => out,
        (None, Some(config)) => PathBuf::from(format!("runs/{}-{}", config.category, model)),
        (None, None) => anyhow::bail!("--resume without --config needs --out, the run folder"),
    };
    let interrupt = stop_on_signals()?;
    let summary = crate::train::train(&TrainOptions {
        config,
        overrides: Overrides {
            schedule: ScheduleOverrides {
                steps: args.steps,
                checkpoint_every: args.checkpoint_every,
                log_every: args.log_every,
            },
            batch: args.batch,
            seed: args.seed,
        },
        model,
        out,
        resume: args.resume,
        device: args.device,
        metrics_addr: args.metrics_addr,
        interrupt: Some(interrupt.clone()),
    })?;
    println!(
        "{} steps; run folder {}",
        summary.step,
        summary.out.display()
    );
    if let Some(signal) = summary.interrupted_by {
        // The shell's convention for a process ended by signal N.
        return Ok(ExitCode::from(128 + signal as u8));
    }
    if !args.refit {
        return Ok(ExitCode::SUCCESS);
    }
    if model == ModelKind::Gqn {
        tracing::info!(
            "{}: a GQN has no transition to refit",
            summary.out.display()
        );
        return Ok(ExitCode::SUCCESS);
    }
    if let Some(record) = whole_refit(&summary.out)? {
        tracing::info!(
            "{}: its model.ckpt is refitted already ({} steps); not refitting again",
            summary.out.display(),
            record.steps
        );
        return Ok(ExitCode::SUCCESS);
    }
    refit(RefitOptions {
        run: summary.out,
        steps: args.refit_steps,
        device: args.device,
        interrupt: Some(interrupt),
        ..RefitOptions::default()
    })
}

/// The record of the refit in the run folder `run`'s model.ckpt, where it holds one that took all
/// its planned steps.
fn whole_refit(run: &Path) -> Result<Option<crate::checkpoint::RefitRecord>> {
    let model = run.join(crate::checkpoint::files::MODEL);
    if !model.is_file() {
        return Ok(None);
    }
    let refit = crate::checkpoint::Checkpoint::load(&model)?.meta.refit;
    Ok(refit.filter(|record| record.planned_steps.is_none()))
}

/// Runs a refit and prints its record as JSON; a signal that stopped it (before or after it
/// wrote) is the exit code, 128 + the signal.
fn refit(options: RefitOptions) -> Result<ExitCode> {
    let interrupt = options.interrupt.clone();
    let summary = match crate::train::refit::refit(&options) {
        Ok(summary) => summary,
        // A signal that ended the refit before it could write is still the exit code.
        Err(error) => match crate::train::signal_received(interrupt.as_ref()) {
            None => return Err(error),
            Some(signal) => {
                eprintln!("Error: {error:#}");
                return Ok(ExitCode::from(128 + signal as u8));
            }
        },
    };
    println!(
        "{}",
        serde_json::json!({
            "model": summary.model,
            "refit": summary.record,
        })
    );
    Ok(match summary.interrupted_by {
        // The shell's convention for a process ended by signal N.
        Some(signal) => ExitCode::from(128 + signal as u8),
        None => ExitCode::SUCCESS,
    })
}

/// Makes SIGINT and SIGTERM stop training gracefully: the first sets the returned flag to the
/// signal's number (the trainer finishes its step, checkpoints and returns); a second one ends the
/// process at once with the shell's status for it (130 or 143). Handlers are installed, not left
/// to the default action, so this also holds when the process is PID 1 of a container, which the
/// kernel gives no default signal handling.
fn stop_on_signals() -> Result<Arc<AtomicI32>> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    let interrupt = Arc::new(AtomicI32::new(0));
    let seen = Arc::new(AtomicBool::new(false));
    for signal in [SIGINT, SIGTERM] {
        // Registered first, so it sees `seen` as the previous signal left it.
        signal_hook::flag::register_conditional_shutdown(signal, 128 + signal, seen.clone())?;
        signal_hook::flag::register(signal, seen.clone())?;
        let flag = interrupt.clone();
        // SAFETY: the action only stores to an atomic, which is async-signal-safe.
        unsafe {
            signal_hook::low_level::register(signal, move || flag.store(signal, Ordering::SeqCst))
        }?;
    }
    Ok(interrupt)
}

/// Rewrites the reports under `reports` from their results and says what it wrote.
fn report(reports: &Path) -> Result<()> {
    let written = crate::eval::rewrite(reports)?;
    for path in written
        .reports
        .iter()
        .map(|(_, path)| path)
        .chain(&written.summary)
    {
        println!("wrote {}", path.display());
    }
    Ok(())
}

fn eval(args: EvalArgs) -> Result<()> {
    let test_objects = match args.test_meshes {
        Some(path) => TestObjects::Folder {
            path,
            options: ObjOptions {
                up: args.up.as_deref().unwrap_or("y").parse::<UpAxis>()?,
                triangle_budget: DEFAULT_TRIANGLE_BUDGET,
            },
        },
        None => TestObjects::FromConfig,
    };
    let categories = match args.category {
        Some(c) => vec![c],
        None => Category::ALL.to_vec(),
    };
    let results = crate::eval::evaluate(&EvalOptions {
        runs: args.runs,
        out: args.out.clone(),
        categories,
        protocol: Protocol {
            observations: args.observations,
            meshes: args.meshes,
            candidates: args.candidates,
            reach_steps: args.reach_steps,
            reach_step_candidates: args.reach_step_candidates,
            latent_views: args.latent_views,
            refine_rounds: args.refine_rounds,
            samples: args.samples,
            anchor_width_deg: args.anchor_width,
            image_space_candidates: args.image_space_candidates,
            seed: args.seed,
        },
        test_objects,
        device: args.device,
    })?;
    let seconds: f64 = results.iter().map(|r| r.seconds).sum();
    println!(
        "{}",
        serde_json::json!({ "report": args.out, "categories": results.len(), "seconds": seconds })
    );
    Ok(())
}

fn mesh_source(path: PathBuf, up: Option<&str>, triangle_budget: usize) -> Result<MeshSource> {
    Ok(MeshSource::Obj {
        path,
        options: ObjOptions {
            up: up.unwrap_or("y").parse::<UpAxis>()?,
            triangle_budget,
        },
    })
}

fn reach(args: ReachArgs) -> Result<()> {
    let checkpoint = crate::agent::checkpoint_file(&args.run)?;
    let meta = Checkpoint::load(&checkpoint)?.meta;
    let category = args.category.unwrap_or(meta.config.category);
    let object = match args.mesh {
        Some(path) => mesh_source(path, args.up.as_deref(), DEFAULT_TRIANGLE_BUDGET)?,
        None => MeshSource::Procedural {
            category,
            instance: args.instance.unwrap_or(meta.config.data.test_instances[0]),
        },
    };
    let preferred = match (args.preferred, args.preferred_image) {
        (Some(viewpoint), None) => Preferred::View {
            viewpoint,
            object: match (args.preferred_instance, args.preferred_mesh) {
                (Some(instance), _) => Some(MeshSource::Procedural { category, instance }),
                (None, Some(path)) => Some(mesh_source(
                    path,
                    args.preferred_up.as_deref(),
                    DEFAULT_TRIANGLE_BUDGET,
                )?),
                (None, None) => None,
            },
        },
        (None, Some(path)) => Preferred::Image(path),
        _ => bail!("give either --preferred AZ,EL or --preferred-image PNG"),
    };
    let steps = jobs::reach(&ReachJob {
        run: checkpoint,
        object,
        start: args.start,
        preferred,
        steps: args.steps,
        candidates: args.candidates,
        seed: args.seed,
        refine_rounds: args.planner.refine_rounds,
        samples: args.planner.samples,
        anchor_width_deg: args.planner.anchor_width,
        out: args.out,
        device: args.device,
    })?;
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({ "steps": steps }))?
    );
    Ok(())
}

fn predict(args: PredictArgs) -> Result<()> {
    let from = args
        .from
        .unwrap_or(Viewpoint::new(0.0, 0.0, DEFAULT_RADIUS)?);
    let current = from.pose();
    let action = match (args.action, args.to) {
        (Some(values), None) => {
            let values: [f32; 7] = values.as_slice().try_into().map_err(|_| {
                anyhow::anyhow!(
                    "--action has {} numbers; expected 7 (x, y, z, qx, qy, qz, qw)",
                    values.len()
                )
            })?;
            crate::camera::Action::from_array(values)?
        }
        (None, Some(to)) => current.action_to(&to.pose()),
        _ => bail!("give either --action a1,…,a7 or --to AZ,EL[,R]"),
    };
    let report = jobs::predict(
        &args.run,
        &args.image,
        &current,
        &action,
        args.out.as_deref(),
        args.device,
    )?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

fn info(dir: &Path) -> Result<()> {
    // The training checkpoint first: it is where a run stands now.
    let path = crate::checkpoint::find_checkpoint(dir, [files::CHECKPOINT, files::MODEL])?;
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
        crate::progress::format_duration(meta.train_seconds)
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
    let extras = jobs::ExtraOutputs {
        depth: args.depth,
        mask: args.mask,
    };
    let report = jobs::render_to_folder(&source, views, settings, extras, &args.out)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn job_indices_cover_the_twelve_pairs_once() {
        let mut pairs: Vec<String> = (0..12)
            .map(|i| {
                let (category, model) = job_pair(i).unwrap();
                format!("{}-{model}", category.name())
            })
            .collect();
        assert_eq!(pairs[0], "bottle-vae");
        assert_eq!(pairs[11], "mug-vaesp");
        pairs.sort();
        pairs.dedup();
        assert_eq!(pairs.len(), 12);
        assert!(job_pair(12).is_err());
    }
}
