//! The renderer on wgpu's GL backend (Mesa's llvmpipe), where `scripts/setup` installs it beside
//! the Vulkan one: every view of a batch must be drawn there too, with MSAA and without, and look
//! as it does on Vulkan. Its own test binary, because the backend is chosen by the process-wide
//! `WGPU_BACKEND` variable.

mod common;

use shapepose::camera::{ViewpointRanges, ViewpointSampler};
use shapepose::mesh::procedural::{self, Category};
use shapepose::render::{ImageBatch, RenderSettings, Renderer, View};

fn renders(r: &Renderer) -> ImageBatch {
    let mesh = r.upload(&procedural::instance(Category::Mug, 0)).unwrap();
    let mut sampler = ViewpointSampler::new(ViewpointRanges::default(), 9).unwrap();
    let views: Vec<View<'_>> = (0..20)
        .map(|_| View {
            mesh: &mesh,
            pose: sampler.sample().pose(),
        })
        .collect();
    r.render(&views).unwrap()
}

#[test]
fn the_gl_backend_draws_every_view_of_a_batch_as_vulkan_does() {
    let settings = |msaa_samples| RenderSettings {
        tiles_per_side: 2,
        msaa_samples,
        ..RenderSettings::default()
    };
    // SAFETY: the only test of this binary, and it sets the variable before opening any device.
    unsafe { std::env::set_var("WGPU_BACKEND", "gl") };
    let gl: Vec<Renderer> = [4, 1]
        .map(|msaa| Renderer::new(settings(msaa)).unwrap())
        .into_iter()
        .collect();
    for r in &gl {
        assert_eq!(
            r.adapter_info().backend,
            wgpu::Backend::Gl,
            "{:?}",
            r.adapter_info()
        );
        common::assert_batching_keeps_every_view(r);
    }
    let gl_views: Vec<ImageBatch> = gl.iter().map(renders).collect();
    // SAFETY: as above; every GL device is open, no other thread reads the environment.
    unsafe { std::env::remove_var("WGPU_BACKEND") };
    for (msaa, gl_batch) in [4, 1].into_iter().zip(&gl_views) {
        let vulkan = Renderer::new(settings(msaa)).unwrap();
        assert_eq!(vulkan.adapter_info().backend, wgpu::Backend::Vulkan);
        let vk_batch = renders(&vulkan);
        for i in 0..vk_batch.len() {
            let error = common::mse(gl_batch, i, &vk_batch, i);
            assert!(
                error < 1e-4,
                "msaa {msaa} view {i}: GL differs from Vulkan by MSE {error}"
            );
        }
    }
}
