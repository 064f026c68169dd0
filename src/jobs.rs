//! The command-line jobs: rendering views of one mesh to a folder, and the main pipeline job.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, ensure};
use serde::Serialize;

use crate::camera::{Viewpoint, ViewpointRanges, ViewpointSampler};
use crate::mesh::Mesh;
use crate::mesh::obj::{self, ObjOptions};
use crate::mesh::procedural::{self, Category, Split};
use crate::mesh::shapenet;
use crate::progress::ProgressLog;
use crate::render::{
    GpuMesh, ImageBatch, RenderSettings, Renderer, View, contact_sheet, describe, save_png,
};

/// Where a mesh comes from.
#[derive(Debug, Clone)]
pub enum MeshSource {
    /// A procedural instance.
    Procedural {
        /// Its category.
        category: Category,
        /// Its instance id.
        instance: u64,
    },
    /// An `.obj` file or a folder of them.
    Obj {
        /// The file or folder.
        path: PathBuf,
        /// How to load it.
        options: ObjOptions,
    },
    /// A model in a ShapeNetCore v2 folder.
    ShapeNet {
        /// The ShapeNet root folder.
        root: PathBuf,
        /// Its category.
        category: Category,
        /// The model's id (its folder name).
        model_id: String,
        /// How to load it.
        options: ObjOptions,
    },
}

impl MeshSource {
    /// The mesh for people: its path, `<category> instance <id>` or `<category> <model id>`.
    pub fn name(&self) -> String {
        match self {
            MeshSource::Procedural { category, instance } => {
                format!("{category} instance {instance}")
            }
            MeshSource::Obj { path, .. } => path.display().to_string(),
            MeshSource::ShapeNet {
                category, model_id, ..
            } => format!("{category} {model_id}"),
        }
    }

    /// Loads or generates the mesh.
    pub fn load(&self) -> Result<Mesh> {
        Ok(match self {
            MeshSource::Procedural { category, instance } => {
                procedural::instance(*category, *instance)
            }
            MeshSource::Obj { path, options } => obj::load(path, options)?,
            MeshSource::ShapeNet {
                root,
                category,
                model_id,
                options,
            } => shapenet::load_model(root, *category, model_id, options)?,
        })
    }
}

/// Which views to render.
#[derive(Debug, Clone, Copy)]
pub enum ViewChoice {
    /// `count` seeded random viewpoints from the default ranges.
    Random {
        /// How many.
        count: usize,
        /// The sampler's seed.
        seed: u64,
    },
    /// One given viewpoint.
    Given(Viewpoint),
}

/// One rendered view as written to `poses.json`.
#[derive(Debug, Serialize)]
struct ViewRecord {
    file: String,
    azimuth: f32,
    elevation: f32,
    radius: f32,
    /// `[x, y, z, qx, qy, qz, qw]`.
    pose: [f32; 7],
}

impl MeshSource {
    /// Where the mesh came from and how it was loaded, for `poses.json`.
    fn describe(&self) -> serde_json::Value {
        match self {
            MeshSource::Procedural { category, instance } => serde_json::json!({
                "source": "procedural", "category": category, "instance": instance,
            }),
            MeshSource::Obj { path, options } => serde_json::json!({
                "source": "obj", "path": path, "up": options.up,
                "triangle_budget": options.triangle_budget,
            }),
            MeshSource::ShapeNet {
                root,
                category,
                model_id,
                options,
            } => serde_json::json!({
                "source": "shapenet", "root": root, "category": category, "model_id": model_id,
                "up": options.up, "triangle_budget": options.triangle_budget,
            }),
        }
    }
}

/// The pinhole intrinsics of every view, for `poses.json`: image size, vertical field of view,
/// the 3×3 matrix in pixels (pixel `(0, 0)` is the top-left pixel's top-left corner, so the
/// principal point is at the image centre), clip planes and the axis convention.
fn intrinsics() -> serde_json::Value {
    let pixels = crate::render::IMAGE_SIZE;
    let size = f64::from(pixels);
    let fov = f64::from(crate::camera::FIELD_OF_VIEW_DEG);
    let focal = 0.5 * size / (0.5 * fov.to_radians()).tan();
    let centre = 0.5 * size;
    serde_json::json!({
        "width": pixels, "height": pixels, "vertical_fov_deg": fov,
        "fx": focal, "fy": focal, "cx": centre, "cy": centre,
        "matrix": [[focal, 0.0, centre], [0.0, focal, centre], [0.0, 0.0, 1.0]],
        "near": crate::camera::NEAR_PLANE, "far": crate::camera::FAR_PLANE,
        "axes": "camera looks down -Z with +Y up and +X right (docs/design.md); image rows run down",
    })
}

/// Per-view images `render` writes beside the colour views, from a depth render of the same poses.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ExtraOutputs {
    /// `depth_NNN.png`: 16-bit depth along the optical axis, [`DEPTH_METRES_PER_UNIT`] per unit.
    pub depth: bool,
    /// `mask_NNN.png`: 8-bit silhouette, 255 on the object.
    pub mask: bool,
}

/// Metres per unit of a `depth_NNN.png` (0.2 mm; 65,535 units reach 13.1 m, past the far plane).
pub const DEPTH_METRES_PER_UNIT: f64 = 0.0002;

/// What [`render_to_folder`] wrote.
#[derive(Debug)]
pub struct RenderReport {
    /// The adapter it ran on.
    pub adapter: String,
    /// Views written.
    pub views: usize,
    /// Triangles of the mesh.
    pub triangles: usize,
    /// Seconds spent rendering and reading back (excluding PNG encoding).
    pub render_seconds: f64,
}

/// Views rendered and written per step of [`render_to_folder`]; each step logs progress.
const RENDER_STEP: usize = 256;

/// Views shown in `sheet.png` at most (a sheet of thousands of views helps nobody).
pub const SHEET_MAX_VIEWS: usize = 64;

impl ViewChoice {
    /// The viewpoints this choice names, in order.
    fn viewpoints(self) -> Result<Vec<Viewpoint>> {
        Ok(match self {
            ViewChoice::Random { count, seed } => {
                ViewpointSampler::new(ViewpointRanges::default(), seed)?.sample_many(count)
            }
            ViewChoice::Given(v) => vec![v],
        })
    }

    /// The sampler's seed of random views, for `poses.json`.
    fn seed(self) -> Option<u64> {
        match self {
            ViewChoice::Random { seed, .. } => Some(seed),
            ViewChoice::Given(_) => None,
        }
    }
}

/// The depth renders behind `depth_NNN.png` and `mask_NNN.png`: a second, single-sample renderer
/// drawing depth, with the mesh uploaded to it; absent when neither is asked for.
struct DepthPass {
    renderer: Renderer,
    mesh: GpuMesh,
}

impl DepthPass {
    /// The depth pass `extras` needs, if any, with the colour renders' `settings`.
    fn new(settings: RenderSettings, extras: ExtraOutputs, mesh: &Mesh) -> Result<Option<Self>> {
        if !(extras.depth || extras.mask) {
            return Ok(None);
        }
        let renderer = Renderer::new(RenderSettings {
            msaa_samples: 1,
            output: crate::render::RenderOutput::Depth,
            ..settings
        })?;
        let mesh = renderer.upload(mesh)?;
        Ok(Some(Self { renderer, mesh }))
    }
}

/// Makes `out` ready for a new render: creates it, removes the views and `poses.json` of an
/// earlier one (until this render writes its own, no `poses.json` describes files that are gone).
fn prepare_folder(out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let removed = remove_earlier_views(out)?;
    match std::fs::remove_file(out.join("poses.json")) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            return Err(e).with_context(|| format!("cannot remove {}/poses.json", out.display()));
        }
        _ => {}
    }
    if removed > 0 {
        tracing::info!(
            "removed {removed} view_*.png of an earlier render from {}",
            out.display()
        );
    }
    Ok(())
}

/// Writes the files of rendered views as they come, and keeps their records and the sheet's
/// first views.
struct ViewWriter<'a> {
    out: &'a Path,
    extras: ExtraOutputs,
    /// Digits of the file numbers (at least three; enough for the last view).
    digits: usize,
    records: Vec<ViewRecord>,
    sheet: Vec<image::RgbImage>,
}

impl<'a> ViewWriter<'a> {
    fn new(out: &'a Path, extras: ExtraOutputs, views: usize) -> Self {
        Self {
            out,
            extras,
            digits: views.saturating_sub(1).to_string().len().max(3),
            records: Vec::with_capacity(views),
            sheet: Vec::new(),
        }
    }

    /// Writes view `k` of a rendered step: its colour image, depth and mask where asked for, and
    /// its record.
    fn write(
        &mut self,
        viewpoint: &Viewpoint,
        colour: &ImageBatch,
        depths: Option<&ImageBatch>,
        k: usize,
    ) -> Result<()> {
        let (index, digits) = (self.records.len(), self.digits);
        let file = format!("view_{index:0digits$}.png");
        let image = colour.to_image(k);
        save_png(&image, &self.out.join(&file))?;
        if let Some(depths) = depths {
            write_depth_and_mask(depths.view(k), self.extras, self.out, index, digits)?;
        }
        if self.sheet.len() < SHEET_MAX_VIEWS {
            self.sheet.push(image);
        }
        self.records.push(ViewRecord {
            file,
            azimuth: viewpoint.azimuth,
            elevation: viewpoint.elevation,
            radius: viewpoint.radius,
            pose: viewpoint.pose().to_array(),
        });
        Ok(())
    }
}

/// `poses.json`: the intrinsics, the mesh, the render settings, what the depth and mask files
/// hold, and every view's record.
fn poses_description(
    source: &MeshSource,
    mesh: &Mesh,
    views: ViewChoice,
    settings: RenderSettings,
    extras: ExtraOutputs,
    records: &[ViewRecord],
) -> serde_json::Value {
    serde_json::json!({
        "intrinsics": intrinsics(),
        "mesh": source.describe(),
        "triangles": mesh.triangle_count(),
        "views_seed": views.seed(),
        "render": {
            "msaa_samples": settings.msaa_samples,
            "ambient": settings.ambient,
            "diffuse": settings.diffuse,
            "light_direction_camera": settings.light_direction.to_array(),
        },
        "depth": extras.depth.then(|| serde_json::json!({
            "files": "depth_NNN.png, beside view_NNN.png",
            "format": "16-bit grey PNG",
            "metres_per_unit": DEPTH_METRES_PER_UNIT,
            "measures": "depth along the camera's optical axis (camera-space -z), metres",
            "background": 0,
            "antialiased": false,
        })),
        "mask": extras.mask.then(|| serde_json::json!({
            "files": "mask_NNN.png, beside view_NNN.png",
            "format": "8-bit grey PNG",
            "object": 255,
            "background": 0,
            "antialiased": false,
        })),
        "views": records,
    })
}

/// Renders `views` of `source` into `out`: `view_000.png`, … (120×120 RGB), `poses.json` and a
/// contact sheet `sheet.png` of the first [`SHEET_MAX_VIEWS`] views. Long runs log progress with
/// rate and ETA.
pub fn render_to_folder(
    source: &MeshSource,
    views: ViewChoice,
    settings: RenderSettings,
    extras: ExtraOutputs,
    out: &Path,
) -> Result<RenderReport> {
    let mesh = source.load()?;
    let viewpoints = views.viewpoints()?;
    let renderer = Renderer::new(settings)?;
    let gpu_mesh = renderer.upload(&mesh)?;
    let depth_pass = DepthPass::new(settings, extras, &mesh)?;
    prepare_folder(out)?;
    let mut writer = ViewWriter::new(out, extras, viewpoints.len());
    let mut batch = ImageBatch::default();
    let mut render_seconds = 0.0;
    let mut progress = (viewpoints.len() > RENDER_STEP)
        .then(|| ProgressLog::new("render: views", viewpoints.len()));
    for chunk in viewpoints.chunks(RENDER_STEP) {
        let poses: Vec<_> = chunk.iter().map(Viewpoint::pose).collect();
        let views: Vec<View<'_>> = poses
            .iter()
            .map(|&pose| View {
                mesh: &gpu_mesh,
                pose,
            })
            .collect();
        let render_started = Instant::now();
        renderer.render_into(&views, &mut batch)?;
        let depths = depth_pass
            .as_ref()
            .map(|pass| pass.renderer.render_poses(&pass.mesh, &poses))
            .transpose()?;
        render_seconds += render_started.elapsed().as_secs_f64();
        for (k, viewpoint) in chunk.iter().enumerate() {
            writer.write(viewpoint, &batch, depths.as_ref(), k)?;
        }
        if let Some(progress) = &mut progress {
            progress.tick(writer.records.len());
        }
    }
    let description = poses_description(source, &mesh, views, settings, extras, &writer.records);
    let json = serde_json::to_string_pretty(&description)?;
    std::fs::write(out.join("poses.json"), json + "\n")
        .with_context(|| format!("cannot write {}", out.join("poses.json").display()))?;
    save_png(
        &contact_sheet(&writer.sheet, sheet_columns(writer.sheet.len())),
        &out.join("sheet.png"),
    )?;
    Ok(RenderReport {
        adapter: describe(renderer.adapter_info()),
        views: writer.records.len(),
        triangles: mesh.triangle_count(),
        render_seconds,
    })
}

/// Writes `depth_NNN.png` and/or `mask_NNN.png` of view `index` from its depth render.
fn write_depth_and_mask(
    depth_view: &[f32],
    extras: ExtraOutputs,
    out: &Path,
    index: usize,
    digits: usize,
) -> Result<()> {
    let side = crate::render::IMAGE_SIZE;
    let depth = crate::render::decode_depth(depth_view);
    if extras.depth {
        let units: Vec<u16> = depth
            .iter()
            .map(|&z| (f64::from(z) / DEPTH_METRES_PER_UNIT).round().min(65_535.0) as u16)
            .collect();
        let path = out.join(format!("depth_{index:0digits$}.png"));
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(side, side, units)
            .expect("one value per pixel")
            .save(&path)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    if extras.mask {
        let mask: Vec<u8> = depth
            .iter()
            .map(|&z| if z > 0.0 { 255 } else { 0 })
            .collect();
        let path = out.join(format!("mask_{index:0digits$}.png"));
        image::GrayImage::from_raw(side, side, mask)
            .expect("one value per pixel")
            .save(&path)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// Removes the `view_*.png`, `depth_*.png` and `mask_*.png` files in `folder` (those a render
/// writes), so that `poses.json` and
/// the files beside it always describe the same render; returns how many there were.
fn remove_earlier_views(folder: &Path) -> Result<usize> {
    let mut removed = 0;
    for entry in
        std::fs::read_dir(folder).with_context(|| format!("cannot list {}", folder.display()))?
    {
        let path = entry?.path();
        let name = path.file_name().unwrap_or_default().to_string_lossy();
        let owned = ["view_", "depth_", "mask_"]
            .iter()
            .any(|p| name.starts_with(p));
        if owned && name.ends_with(".png") && path.is_file() {
            std::fs::remove_file(&path)
                .with_context(|| format!("cannot remove {}", path.display()))?;
            removed += 1;
        }
    }
    Ok(removed)
}

fn sheet_columns(views: usize) -> usize {
    (views as f64).sqrt().ceil() as usize
}

/// Instances per category in the pipeline's contact sheets (rows), and views of each (columns).
const SHEET_INSTANCES: usize = 4;
const SHEET_VIEWS: usize = 6;

/// The main job on the built-in default: for every category, renders training instances from
/// several seeded viewpoints into `out/<category>.png` (instances in rows, views in columns); then,
/// for every shipped model under `models`, draws its reconstructions and one-step predictions of
/// unseen test instances into `out/<category>-<model>-recon.png` (mesh → renderer → model).
pub fn pipeline(out: &Path, seed: u64, models: &Path) -> Result<Vec<PathBuf>> {
    let renderer = Renderer::new(RenderSettings::default())?;
    tracing::info!(adapter = %describe(renderer.adapter_info()), "pipeline: rendering contact sheets");
    // Every instance is shown from the same viewpoints, so columns compare like with like.
    let poses: Vec<_> = ViewpointSampler::new(ViewpointRanges::default(), seed)?
        .sample_many(SHEET_VIEWS)
        .iter()
        .map(Viewpoint::pose)
        .collect();
    let mut written = Vec::new();
    for category in Category::ALL {
        let started = Instant::now();
        let mut images = Vec::new();
        let mut triangles = 0;
        for id in Split::Train.instance_ids().take(SHEET_INSTANCES) {
            let mesh = procedural::instance(category, id);
            triangles += mesh.triangle_count();
            let gpu_mesh = renderer.upload(&mesh)?;
            let batch: ImageBatch = renderer.render_poses(&gpu_mesh, &poses)?;
            images.extend((0..batch.len()).map(|i| batch.to_image(i)));
        }
        let path = out.join(format!("{category}.png"));
        save_png(&contact_sheet(&images, SHEET_VIEWS), &path)?;
        tracing::info!(
            %category,
            instances = SHEET_INSTANCES,
            views = images.len(),
            mean_triangles = triangles / SHEET_INSTANCES,
            seconds = format!("{:.2}", started.elapsed().as_secs_f64()),
            path = %path.display(),
            "wrote contact sheet"
        );
        written.push(path);
    }
    written.extend(pretrained_pictures(out, models)?);
    Ok(written)
}

/// What the main job trains and evaluates after its pictures: short runs of the three models on
/// one category, then the paper's experiments on them and on the shipped models, at a reduced
/// protocol that finishes in minutes on two CPU cores.
#[derive(Debug, Clone, Copy)]
pub struct PipelineTraining {
    /// The category trained and evaluated.
    pub category: Category,
    /// Optimisation steps of each short run.
    pub steps: u64,
    /// Samples per step.
    pub batch: usize,
    /// The evaluation protocol.
    pub protocol: crate::eval::Protocol,
}

impl Default for PipelineTraining {
    fn default() -> Self {
        Self {
            category: Category::Can,
            steps: 150,
            batch: 16,
            protocol: crate::eval::Protocol {
                observations: 100,
                meshes: 10,
                candidates: 2_000,
                reach_steps: 3,
                reach_step_candidates: 500,
                latent_views: 30,
                ..crate::eval::Protocol::default()
            },
        }
    }
}

/// The rest of the main job: trains the three models briefly into `out/runs/` (resuming, so a
/// second run of the job reuses them), evaluates them into `out/report-trained/` and the shipped
/// models under `models` into `out/report-shipped/`, and returns the reports written.
pub fn pipeline_train_and_evaluate(
    out: &Path,
    models: &Path,
    plan: &PipelineTraining,
) -> Result<Vec<PathBuf>> {
    let runs = out.join("runs");
    for model in crate::model::ModelKind::ALL {
        // The experiment (batch, intervals of logs and held-out scores) does not depend on the
        // length, which goes in as a schedule override: a rerun with another --train-steps
        // resumes the same runs for longer.
        let mut config = crate::config::TrainConfig::for_category(plan.category);
        config.train.batch_size = plan.batch;
        config.train.log_every = 5;
        config.train.held_out_every = 50;
        let overrides = crate::train::Overrides {
            schedule: crate::train::ScheduleOverrides {
                steps: Some(plan.steps),
                checkpoint_every: Some(plan.steps.div_ceil(2).max(1)),
                log_every: None,
            },
            ..Default::default()
        };
        let summary = crate::train::train(&crate::train::TrainOptions {
            config: Some(config),
            overrides,
            model,
            out: runs.join(format!("{}-{model}", plan.category)),
            resume: true,
            device: crate::model::ComputeDevice::Cpu,
            metrics_addr: None,
            interrupt: None,
        })?;
        tracing::info!(
            "pipeline: {model} trained to step {} in {}",
            summary.step,
            summary.out.display()
        );
    }
    let mut reports = Vec::new();
    let sources = [
        (runs, "report-trained"),
        (models.to_path_buf(), "report-shipped"),
    ];
    for (runs, name) in sources {
        let has_models =
            crate::eval::find_models(&runs, plan.category).is_ok_and(|m| !m.is_empty());
        if name == "report-shipped" && !has_models {
            tracing::warn!(
                "no shipped {} models under {}: skipping their evaluation",
                plan.category,
                runs.display()
            );
            continue;
        }
        let report = out.join(name);
        crate::eval::evaluate(&crate::eval::EvalOptions {
            runs,
            out: report.clone(),
            categories: vec![plan.category],
            protocol: plan.protocol,
            test_objects: crate::eval::TestObjects::FromConfig,
            device: crate::model::ComputeDevice::Cpu,
        })?;
        reports.push(report.join("report.md"));
    }
    Ok(reports)
}

/// For every shipped model under `models` (`<category>-<model>/model.ckpt`), one-step predictions
/// on unseen test instances: `<category>-<model>-recon.png` in `out`.
fn pretrained_pictures(out: &Path, models: &Path) -> Result<Vec<PathBuf>> {
    let mut folders: Vec<PathBuf> = std::fs::read_dir(models)
        .with_context(|| {
            format!(
                "cannot read the models folder {} (the pipeline draws and evaluates the shipped \
                 models; pass --models with a folder of them)",
                models.display()
            )
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join(crate::checkpoint::files::MODEL).is_file())
        .collect();
    ensure!(
        !folders.is_empty(),
        "the models folder {} holds no model folders (<name>/model.ckpt); expected the shipped \
         models/ or a folder of them",
        models.display()
    );
    folders.sort();
    let mut written = Vec::new();
    for folder in folders {
        let started = Instant::now();
        let checkpoint = folder.join(crate::checkpoint::files::MODEL);
        let sheet = crate::train::checkpoint_sheet(&checkpoint, 8)?;
        let name = folder
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .to_string();
        let path = out.join(format!("{name}-recon.png"));
        save_png(&sheet, &path)?;
        tracing::info!(
            model = %name,
            seconds = format!("{:.2}", started.elapsed().as_secs_f64()),
            path = %path.display(),
            "wrote test inputs, reconstructions, next views and one-step predictions"
        );
        written.push(path);
    }
    Ok(written)
}

/// The preferred observation of a reach: a render of an object at a viewpoint, or an image file.
#[derive(Debug, Clone)]
pub enum Preferred {
    /// A render at `viewpoint` of `object` (`None`: the agent's own object).
    View {
        /// The preferred viewpoint.
        viewpoint: Viewpoint,
        /// The object shown (another instance or mesh), if not the agent's own.
        object: Option<MeshSource>,
    },
    /// A PNG or JPEG file (any size; cropped and resized to 120×120).
    Image(PathBuf),
}

/// What `shapepose reach` does.
#[derive(Debug, Clone)]
pub struct ReachJob {
    /// Run folder or checkpoint of the model.
    pub run: PathBuf,
    /// The agent's object (the environment).
    pub object: MeshSource,
    /// Where the camera starts.
    pub start: Viewpoint,
    /// What the agent prefers to see.
    pub preferred: Preferred,
    /// Closed-loop steps.
    pub steps: usize,
    /// Candidates per plan.
    pub candidates: usize,
    /// Seed of the candidates.
    pub seed: u64,
    /// Rounds of cross-entropy refinement per plan (0: the paper's uniform draw).
    pub refine_rounds: usize,
    /// Monte Carlo latents per candidate (0: the closed-form expected free energy).
    pub samples: usize,
    /// Angular width of each plan's local correction of the transition, degrees
    /// ([`PlanOptions::anchor_width_deg`](crate::agent::PlanOptions::anchor_width_deg)).
    pub anchor_width_deg: f32,
    /// Folder for the rendered and imagined views and a strip of the trajectory.
    pub out: Option<PathBuf>,
    /// Where the model runs.
    pub device: crate::model::ComputeDevice,
}

/// One step of a reach as the command prints it.
#[derive(Debug, Clone, Serialize)]
pub struct ReachStepReport {
    /// The executed action (7-D).
    pub action: [f32; 7],
    /// The viewpoint reached.
    pub viewpoint: Viewpoint,
    /// The chosen candidate's expected free energy.
    pub efe: f32,
    /// MSE between the reached view and the agent's own object at the preferred viewpoint
    /// (`None` for a preferred image, whose viewpoint is unknown).
    pub mse: Option<f64>,
    /// Angle between the reached and the preferred camera directions, degrees (`None` likewise).
    pub angular_error: Option<f64>,
}

/// Runs one closed-loop reach in the renderer and reports every step.
pub fn reach(job: &ReachJob) -> Result<Vec<ReachStepReport>> {
    anyhow::ensure!(
        (1..=1000).contains(&job.steps),
        "--steps must be from 1 to 1000, got {}",
        job.steps
    );
    let (device, _) = job.device.open(false)?;
    let agent = crate::agent::Agent::load(&job.run, &device)?;
    let renderer = Renderer::new(RenderSettings {
        msaa_samples: agent.config().data.msaa,
        ..RenderSettings::default()
    })?;
    let own = renderer.upload(&job.object.load()?)?;
    let (preferred, target, preferred_viewpoint) = match &job.preferred {
        Preferred::View { viewpoint, object } => {
            let other = object.as_ref().map(|o| o.load()).transpose()?;
            let other = other.as_ref().map(|m| renderer.upload(m)).transpose()?;
            let target = renderer.render_poses(&own, &[viewpoint.pose()])?;
            let preferred = match &other {
                Some(mesh) => renderer.render_poses(mesh, &[viewpoint.pose()])?,
                None => target.clone(),
            };
            (preferred, Some(target), Some(*viewpoint))
        }
        Preferred::Image(path) => (
            crate::agent::observation::load_observation(path)?,
            None,
            None,
        ),
    };
    let scene = crate::agent::Scene {
        renderer: &renderer,
        mesh: &own,
    };
    let options = crate::agent::PlanOptions {
        candidates: job.candidates,
        seed: job.seed,
        refine_rounds: job.refine_rounds,
        samples: job.samples,
        anchor_width_deg: job.anchor_width_deg,
        ..Default::default()
    };
    let trajectory = agent.reach(&scene, job.start, &preferred, job.steps, &options)?;
    let reports = trajectory
        .iter()
        .map(|step| ReachStepReport {
            action: step.action.to_array(),
            viewpoint: step.viewpoint,
            efe: step.efe,
            mse: target
                .as_ref()
                .map(|t| crate::eval::metrics::mse(step.observation.view(0), t.view(0))),
            angular_error: preferred_viewpoint
                .map(|p| crate::eval::angular_error(&step.viewpoint, &p)),
        })
        .collect();
    if let Some(out) = &job.out {
        std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
        let start = scene.observe(&[job.start.pose()])?;
        save_png(&preferred.to_image(0), &out.join("preferred.png"))?;
        save_png(&start.to_image(0), &out.join("start.png"))?;
        // The strip: top row preferred, start, then each reached view; bottom row what the
        // model imagined for each step (under the reached view).
        let mut top = vec![preferred.to_image(0), start.to_image(0)];
        let mut bottom = vec![blank(), blank()];
        for (i, step) in trajectory.iter().enumerate() {
            save_png(
                &step.observation.to_image(0),
                &out.join(format!("step_{i:03}_reached.png")),
            )?;
            save_png(
                &step.imagined.to_image(0),
                &out.join(format!("step_{i:03}_imagined.png")),
            )?;
            top.push(step.observation.to_image(0));
            bottom.push(step.imagined.to_image(0));
        }
        let columns = top.len();
        top.extend(bottom);
        save_png(&contact_sheet(&top, columns), &out.join("trajectory.png"))?;
    }
    Ok(reports)
}

fn blank() -> image::RgbImage {
    image::RgbImage::new(crate::render::IMAGE_SIZE, crate::render::IMAGE_SIZE)
}

/// What `shapepose predict` prints: the predicted belief over the next latent.
#[derive(Debug, Clone, Serialize)]
pub struct PredictReport {
    /// Which model predicted.
    pub model: crate::model::ModelKind,
    /// What the latent's columns mean.
    pub layout: crate::model::LatentLayout,
    /// The action applied (7-D).
    pub action: [f32; 7],
    /// The predicted belief over the next latent.
    pub belief: crate::agent::Belief,
}

/// Predicts the belief after `action` from the view in `image` (taken at `current`), and writes
/// the imagined next view to `out` if given.
pub fn predict(
    run: &Path,
    image: &Path,
    current: &crate::camera::Pose,
    action: &crate::camera::Action,
    out: Option<&Path>,
    device: crate::model::ComputeDevice,
) -> Result<PredictReport> {
    let (device, _) = device.open(false)?;
    let agent = crate::agent::Agent::load(run, &device)?;
    let observation = crate::agent::observation::load_observation(image)?;
    let prediction = agent.predict(&observation, current, action)?;
    if let Some(out) = out {
        if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("cannot create {}", parent.display()))?;
        }
        save_png(&prediction.image.to_image(0), out)?;
    }
    Ok(PredictReport {
        model: agent.kind(),
        layout: agent.layout(),
        action: action.to_array(),
        belief: prediction.belief,
    })
}

/// The MSE and SSIM (docs/design.md's definition) of two image files, after the models' preparation
/// (centre crop, 120×120, black background).
pub fn compare(a: &Path, b: &Path) -> Result<(f64, f64)> {
    let (a, b) = (
        crate::agent::observation::load_observation(a)?,
        crate::agent::observation::load_observation(b)?,
    );
    Ok((
        crate::eval::metrics::mse(a.view(0), b.view(0)),
        crate::eval::metrics::ssim(a.view(0), b.view(0)),
    ))
}
