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
    /// The procedural mesh to draw.
    pub category: Category,
    /// Its instance id.
    pub instance: u64,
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
    let mesh = procedural::instance(options.category, options.instance);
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
