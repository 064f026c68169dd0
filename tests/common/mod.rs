//! Helpers shared by the end-to-end tests: one renderer per settings for the whole test binary
//! (opening lavapipe and compiling pipelines once), and image comparisons.

#![allow(dead_code)] // each test binary uses its own subset

use std::process::{Command, Output};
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

/// Runs the `shapepose` binary with `args` (warnings only in its log).
pub fn shapepose(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_shapepose"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("the shapepose binary runs")
}

/// Runs a command that must succeed and returns its output.
pub fn succeed(args: &[&str]) -> Output {
    let out = shapepose(args);
    assert!(
        out.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Runs a command that must fail and returns its error line, checking that it is one line that
/// says `error:` and no panic or backtrace.
pub fn failure(args: &[&str]) -> String {
    let out = shapepose(args);
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        !out.status.success(),
        "{args:?} should fail; stderr: {stderr}"
    );
    assert!(
        !stderr.contains("panicked") && !stderr.contains("backtrace"),
        "{args:?} panicked: {stderr}"
    );
    let errors: Vec<&str> = stderr
        .lines()
        .filter(|l| l.starts_with("error: ") && !l.contains("XDG_RUNTIME_DIR"))
        .collect();
    assert_eq!(
        errors.len(),
        1,
        "{args:?}: expected one error line in {stderr}"
    );
    errors[0].to_string()
}

/// How view `a` differs from view `b`: the number of values that differ and the largest difference.
pub fn render_difference(a: &[f32], b: &[f32]) -> (usize, f32) {
    let differing = a.iter().zip(b).filter(|(x, y)| x != y).count();
    let largest = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max);
    (differing, largest)
}

/// Whether two views are the same render: equal but for a few values one 8-bit step apart (where a
/// view lands in the render atlas moves its pixel grid by whole pixels, which can flip the rounding
/// of a few edge samples).
pub fn same_render(a: &[f32], b: &[f32]) -> bool {
    let (differing, largest) = render_difference(a, b);
    differing <= 32 && largest <= 1.0 / 255.0 + 1e-6
}

/// Writes `mesh` as a plain OBJ file (positions and triangles; no materials, so it renders grey).
pub fn write_obj(mesh: &shapepose::mesh::Mesh, path: &std::path::Path) {
    let mut text = String::new();
    for v in mesh.vertices() {
        let [x, y, z] = v.position;
        text.push_str(&format!("v {x} {y} {z}\n"));
    }
    for t in mesh.indices().chunks(3) {
        text.push_str(&format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1));
    }
    std::fs::write(path, text).unwrap();
}

/// Renders 39 views of the four categories (several passes, partly filled atlases, every lane) as
/// one batch and each alone, and asserts that batching changes no view; also that reusing an
/// output batch of another size gives the same result.
pub fn assert_batching_keeps_every_view(r: &Renderer) {
    use shapepose::camera::{ViewpointRanges, ViewpointSampler};
    use shapepose::mesh::procedural::{self, Category};
    use shapepose::render::View;
    let meshes: Vec<_> = Category::ALL
        .iter()
        .map(|&c| r.upload(&procedural::instance(c, 1)).unwrap())
        .collect();
    let mut sampler = ViewpointSampler::new(ViewpointRanges::default(), 3).unwrap();
    // Enough views that a software rasteriser splits them across its lanes (devices), and a count
    // that leaves partly filled atlases.
    let views: Vec<View<'_>> = (0..39)
        .map(|i| View {
            mesh: &meshes[i % meshes.len()],
            pose: sampler.sample().pose(),
        })
        .collect();
    let batch = r.render(&views).unwrap();
    assert_eq!(batch.len(), views.len());
    // Where in the atlas a view lands moves its pixel grid by whole pixels, which can flip the
    // rounding of a few edge samples: allow a handful of values one 8-bit step apart, nothing more.
    for (i, view) in views.iter().enumerate() {
        let alone = r.render(std::slice::from_ref(view)).unwrap();
        let (a, b) = (batch.view(i), alone.view(0));
        // Each view draws its object (a few thousand lit values at this framing).
        let lit = b.iter().filter(|&&v| v > 0.0).count();
        assert!(
            lit > 1000,
            "view {i} alone is (nearly) black: {lit} lit values"
        );
        let (differing, largest) = render_difference(a, b);
        assert!(
            same_render(a, b),
            "view {i} differs when batched: {differing} values, by up to {largest}"
        );
    }
    let mut reused = ImageBatch::default();
    r.render_into(&views[..3], &mut reused).unwrap();
    r.render_into(&views, &mut reused).unwrap();
    assert_eq!(reused, batch);
}
