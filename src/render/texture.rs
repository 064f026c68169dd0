//! Diffuse textures on the GPU: RGBA8 with a full mip chain, so that labels seen small in a
//! 120×120 view are filtered rather than aliased.

use super::device::GpuContext;
use crate::mesh::Texture;

/// The format of every diffuse texture and of the render targets.
pub(super) const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;

/// Uploads an RGBA8 texture with a full mip chain (box-filtered on the CPU), so that labels seen
/// small in a 120×120 view are filtered rather than aliased.
///
/// Levels larger than the device allows are left out, so any texture uploads: the largest
/// remaining level becomes level 0.
pub(super) fn upload_texture(gpu: &GpuContext, texture: &Texture) -> wgpu::TextureView {
    let max_side = gpu.device.limits().max_texture_dimension_2d;
    let levels: Vec<Texture> = mip_chain(texture)
        .into_iter()
        .skip_while(|t| t.width > max_side || t.height > max_side)
        .collect();
    let handle = gpu.device.create_texture(&wgpu::TextureDescriptor {
        label: Some("diffuse texture"),
        size: wgpu::Extent3d {
            width: levels[0].width,
            height: levels[0].height,
            depth_or_array_layers: 1,
        },
        mip_level_count: levels.len() as u32,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: COLOR_FORMAT,
        usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    });
    for (level, mip) in levels.iter().enumerate() {
        gpu.queue.write_texture(
            wgpu::TexelCopyTextureInfo {
                texture: &handle,
                mip_level: level as u32,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            &mip.rgba,
            wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(mip.width * 4),
                rows_per_image: Some(mip.height),
            },
            wgpu::Extent3d {
                width: mip.width,
                height: mip.height,
                depth_or_array_layers: 1,
            },
        );
    }
    handle.create_view(&Default::default())
}

/// The texture and each half-size level below it, down to 1×1.
fn mip_chain(texture: &Texture) -> Vec<Texture> {
    let mut levels = vec![texture.clone()];
    while let Some(last) = levels.last().filter(|t| t.width > 1 || t.height > 1) {
        let (w, h) = ((last.width / 2).max(1), (last.height / 2).max(1));
        let mut rgba = Vec::with_capacity((w * h * 4) as usize);
        for y in 0..h {
            for x in 0..w {
                for c in 0..4 {
                    let mut sum = 0u32;
                    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        let sx = (2 * x + dx).min(last.width - 1);
                        let sy = (2 * y + dy).min(last.height - 1);
                        sum += u32::from(last.rgba[((sy * last.width + sx) * 4 + c) as usize]);
                    }
                    rgba.push(((sum + 2) / 4) as u8);
                }
            }
        }
        levels.push(Texture::new(w, h, rgba).expect("mip level size matches its bytes"));
    }
    levels
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mip_chain_halves_down_to_one_texel_and_averages() {
        let texture = Texture::new(
            4,
            2,
            [[0, 0, 0, 255], [255, 255, 255, 255]].repeat(4).concat(),
        )
        .unwrap();
        let levels = mip_chain(&texture);
        let sizes: Vec<(u32, u32)> = levels.iter().map(|t| (t.width, t.height)).collect();
        assert_eq!(sizes, [(4, 2), (2, 1), (1, 1)]);
        // Alternating black and white columns average to mid grey.
        assert_eq!(&levels[2].rgba, &[128, 128, 128, 255]);
    }
}
