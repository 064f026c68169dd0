//! The command-line jobs: rendering views of one mesh to a folder, and the main pipeline job.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use serde::Serialize;

use crate::camera::{Viewpoint, ViewpointRanges, ViewpointSampler};
use crate::mesh::Mesh;
use crate::mesh::obj::{self, ObjOptions};
use crate::mesh::procedural::{self, Category, Split};
use crate::mesh::shapenet;
use crate::render::{
    ImageBatch, RenderSettings, Renderer, View, contact_sheet, describe, save_png,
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

/// Renders `views` of `source` into `out`: `view_000.png`, … (120×120 RGB), `poses.json` and a
/// contact sheet `sheet.png` of the first [`SHEET_MAX_VIEWS`] views. Long runs log progress with
/// rate and ETA.
pub fn render_to_folder(
    source: &MeshSource,
    views: ViewChoice,
    settings: RenderSettings,
    out: &Path,
) -> Result<RenderReport> {
    let mesh = source.load()?;
    let viewpoints = match views {
        ViewChoice::Random { count, seed } => {
            ViewpointSampler::new(ViewpointRanges::default(), seed)?.sample_many(count)
        }
        ViewChoice::Given(v) => vec![v],
    };
    let renderer = Renderer::new(settings)?;
    let gpu_mesh = renderer.upload(&mesh)?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let digits = (viewpoints.len().saturating_sub(1))
        .to_string()
        .len()
        .max(3);
    let mut records = Vec::with_capacity(viewpoints.len());
    let mut sheet = Vec::new();
    let mut batch = ImageBatch::default();
    let mut render_seconds = 0.0;
    let started = Instant::now();
    for (step, chunk) in viewpoints.chunks(RENDER_STEP).enumerate() {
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
        render_seconds += render_started.elapsed().as_secs_f64();
        for (k, (viewpoint, pose)) in chunk.iter().zip(&poses).enumerate() {
            let index = step * RENDER_STEP + k;
            let file = format!("view_{index:0digits$}.png");
            let image = batch.to_image(k);
            save_png(&image, &out.join(&file))?;
            if sheet.len() < SHEET_MAX_VIEWS {
                sheet.push(image);
            }
            records.push(ViewRecord {
                file,
                azimuth: viewpoint.azimuth,
                elevation: viewpoint.elevation,
                radius: viewpoint.radius,
                pose: pose.to_array(),
            });
        }
        if viewpoints.len() > RENDER_STEP {
            let done = records.len();
            let rate = done as f64 / started.elapsed().as_secs_f64();
            let eta = (viewpoints.len() - done) as f64 / rate;
            tracing::info!(
                "rendered {done}/{} views, {rate:.0} views/s written, ETA {eta:.0} s",
                viewpoints.len()
            );
        }
    }
    let json = serde_json::to_string_pretty(&records)?;
    std::fs::write(out.join("poses.json"), json + "\n")
        .with_context(|| format!("cannot write {}", out.join("poses.json").display()))?;
    save_png(
        &contact_sheet(&sheet, sheet_columns(sheet.len())),
        &out.join("sheet.png"),
    )?;
    Ok(RenderReport {
        adapter: describe(renderer.adapter_info()),
        views: records.len(),
        triangles: mesh.triangle_count(),
        render_seconds,
    })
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

/// For every shipped model under `models` (`<category>-<model>/model.ckpt`), one-step predictions
/// on unseen test instances: `<category>-<model>-recon.png` in `out`.
fn pretrained_pictures(out: &Path, models: &Path) -> Result<Vec<PathBuf>> {
    let mut folders: Vec<PathBuf> = match std::fs::read_dir(models) {
        Ok(entries) => entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join(crate::train::files::MODEL).is_file())
            .collect(),
        Err(_) => {
            tracing::warn!(
                "no {} folder: skipping the pretrained models' predictions",
                models.display()
            );
            return Ok(Vec::new());
        }
    };
    folders.sort();
    let mut written = Vec::new();
    for folder in folders {
        let started = Instant::now();
        let checkpoint = folder.join(crate::train::files::MODEL);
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
