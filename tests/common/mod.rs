//! Helpers shared by the end-to-end tests: one renderer per settings for the whole test binary
//! (opening lavapipe and compiling pipelines once), and image comparisons.

#![allow(dead_code)] // each test binary uses its own subset

use std::sync::OnceLock;

use shapepose::render::{ImageBatch, RenderSettings, Renderer};

/// The renderer with default settings (lit, 4× MSAA).
pub fn renderer() -> &'static Renderer {
    static RENDERER: OnceLock<Renderer> = OnceLock::new();
    RENDERER.get_or_init(|| {
        Renderer::new(RenderSettings::default())
            .expect("a Vulkan adapter (lavapipe) should be installed: run scripts/setup")
    })
}

/// An unlit renderer: every covered pixel is its surface's colour, edges are coverage.
pub fn unlit_renderer() -> &'static Renderer {
    static RENDERER: OnceLock<Renderer> = OnceLock::new();
    RENDERER.get_or_init(|| {
        Renderer::new(RenderSettings::unlit())
            .expect("a Vulkan adapter (lavapipe) should be installed: run scripts/setup")
    })
}

/// Mean squared difference between view `i` of `a` and view `j` of `b`.
pub fn mse(a: &ImageBatch, i: usize, b: &ImageBatch, j: usize) -> f32 {
    let (x, y) = (a.view(i), b.view(j));
    x.iter().zip(y).map(|(p, q)| (p - q) * (p - q)).sum::<f32>() / x.len() as f32
}

/// Sum over pixels of the red channel of view `i`: with an unlit white object, its covered area in
/// pixels (edges count by their anti-aliased coverage).
pub fn coverage(batch: &ImageBatch, i: usize) -> f32 {
    let plane = batch.view(i).len() / 3;
    batch.view(i)[..plane].iter().sum()
}
