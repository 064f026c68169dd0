//! The offscreen `wgpu` renderer: many 120×120 views of uploaded meshes per submission, read back
//! straight into the trainer's `[batch, 3, 120, 120]` `f32` layout.
//!
//! Views are drawn as tiles of a render atlas (one viewport per view) in one render pass per
//! chunk, resolved from 4× MSAA and copied into one mappable buffer, so a whole batch costs one
//! submission and one read-back; the texels are then unpacked into planar floats on all cores.
//! The device, pipelines and uploaded meshes are created once and reused.
//!
//! ```no_run
//! use shapepose::camera::Viewpoint;
//! use shapepose::mesh::procedural::{instance, Category};
//! use shapepose::render::{RenderSettings, Renderer};
//!
//! let renderer = Renderer::new(RenderSettings::default())?;
//! let mug = renderer.upload(&instance(Category::Mug, 3))?;
//! let pose = Viewpoint::new(30.0, 20.0, 1.6)?.pose();
//! let images = renderer.render_poses(&mug, &[pose])?; // [1, 3, 120, 120]
//! assert_eq!(images.len(), 1);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod device;
mod images;
mod renderer;
mod texture;

use std::path::PathBuf;

use glam::Vec3;

pub use device::{ADAPTER_ENV, GpuContext, describe};
pub use images::{ImageBatch, VIEW_LEN, colourless_sse, contact_sheet, save_png};
pub use renderer::{GpuMesh, MAX_VIEWS_PER_CALL, Renderer, View};

/// Side of every rendered view, in pixels.
pub const IMAGE_SIZE: u32 = 120;

/// Lighting and quality knobs of the renderer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderSettings {
    /// Ambient light strength (a surface's colour times this where the light does not reach).
    pub ambient: f32,
    /// Diffuse (Lambert) light strength.
    pub diffuse: f32,
    /// Direction towards the light in the camera's frame (+X right, +Y up, +Z backwards): the
    /// light moves with the camera, so every view of an object is lit alike.
    pub light_direction: Vec3,
    /// Multisample anti-aliasing samples: 4, or 1 to turn it off.
    pub msaa_samples: u32,
    /// Views drawn per render pass are at most `tiles_per_side²`, laid out in a square atlas.
    pub tiles_per_side: u32,
    /// On a software rasteriser, at most this many devices render a batch in parallel (one per
    /// core); a real GPU always gets one.
    pub max_cpu_lanes: usize,
    /// What the views hold: shaded colour, or the depth of the surface (see [`RenderOutput`]).
    pub output: RenderOutput,
}

/// What a renderer draws into its views.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum RenderOutput {
    /// Shaded colour, `[3, 120, 120]` values in `[0, 1]`.
    #[default]
    Color,
    /// The depth of the nearest surface along the camera's optical axis (metres, camera space),
    /// packed into the three channels as a 24-bit fraction of the far plane (exact in 8-bit
    /// channels); [`decode_depth`] unpacks a view. Background is 0. Drawn with the same meshes,
    /// poses, culling and rasteriser as the colour views, without MSAA (`msaa_samples` must be 1):
    /// a pixel is the object exactly where a colour view without MSAA is not black.
    Depth,
}

/// The depth in metres of every pixel of a view rendered with [`RenderOutput::Depth`] (planar
/// `[3, 120, 120]` values in), row by row; 0 where no surface is.
pub fn decode_depth(view: &[f32]) -> Vec<f32> {
    let plane = view.len() / 3;
    let byte = |v: f32| (v * 255.0).round() as u32;
    (0..plane)
        .map(|p| {
            let units =
                (byte(view[p]) << 16) | (byte(view[plane + p]) << 8) | byte(view[2 * plane + p]);
            units as f32 / DEPTH_UNITS as f32 * crate::camera::FAR_PLANE
        })
        .collect()
}

/// The largest packed depth: the far plane.
pub(crate) const DEPTH_UNITS: u32 = (1 << 24) - 1;

impl Default for RenderSettings {
    fn default() -> Self {
        Self {
            ambient: 0.3,
            diffuse: 0.75,
            // Up and to the left of the camera, slightly in front of it.
            light_direction: Vec3::new(-0.4, 0.5, 1.0).normalize(),
            msaa_samples: 4,
            tiles_per_side: 8,
            max_cpu_lanes: 4,
            output: RenderOutput::Color,
        }
    }
}

impl RenderSettings {
    /// Flat, unlit shading: every covered pixel is its surface's colour, so rendered coverage can
    /// be compared with analytic areas.
    pub fn unlit() -> Self {
        Self {
            ambient: 1.0,
            diffuse: 0.0,
            ..Self::default()
        }
    }
}

/// What went wrong while rendering.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// No adapter could be opened.
    #[error("no usable graphics adapter: {0}")]
    NoAdapter(String),
    /// The settings or a request were out of range.
    #[error("invalid render request: {0}")]
    Invalid(String),
    /// An image had the wrong size or values.
    #[error("invalid image: {0}")]
    BadImage(String),
    /// The GPU failed to finish the work or hand back its results.
    #[error("GPU read-back failed: {0}")]
    ReadBack(String),
    /// The device reported an error (out of memory, or a request it could not carry out).
    #[error("the GPU reported an error: {0}")]
    Gpu(String),
    /// An output file could not be written.
    #[error("cannot write {0}: {1}")]
    Output(PathBuf, String),
}
