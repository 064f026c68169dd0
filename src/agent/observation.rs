//! Images from outside (files, HTTP bodies) turned into the models' observations: RGB,
//! 120×120, black background, `f32` in `[0, 1]`.

use std::path::Path;

use anyhow::{Context, Result, bail};
use image::imageops::FilterType;
use image::{DynamicImage, Rgb, RgbImage};

use crate::render::{IMAGE_SIZE, ImageBatch};

/// The largest image side accepted (in pixels): larger images are refused rather than decoded
/// into gigabytes of memory.
pub const MAX_IMAGE_SIDE: u32 = 8192;

/// The most memory one decode may allocate (an 8192×8192 RGBA8 image; a 16-bit one that large
/// is refused).
pub const MAX_DECODE_BYTES: u64 = 256 << 20;

/// An observation from any decoded image: centre-cropped to a square, resized to 120×120,
/// transparent pixels composited on black (the renders' background), grey levels as RGB.
pub fn observation(image: &DynamicImage) -> Result<ImageBatch> {
    let (width, height) = (image.width(), image.height());
    if width == 0 || height == 0 {
        bail!("the image is empty ({width}×{height}); expected an RGB or grey image");
    }
    if width > MAX_IMAGE_SIDE || height > MAX_IMAGE_SIDE {
        bail!("the image is {width}×{height}; expected at most {MAX_IMAGE_SIDE} pixels a side");
    }
    let side = width.min(height);
    let square = image.crop_imm((width - side) / 2, (height - side) / 2, side, side);
    let rgba = square.to_rgba8();
    let on_black = RgbImage::from_fn(side, side, |x, y| {
        let p = rgba.get_pixel(x, y);
        let alpha = u16::from(p[3]);
        Rgb([0, 1, 2].map(|c| ((u16::from(p[c]) * alpha + 127) / 255) as u8))
    });
    let resized = if side == IMAGE_SIZE {
        on_black
    } else {
        image::imageops::resize(&on_black, IMAGE_SIZE, IMAGE_SIZE, FilterType::Triangle)
    };
    Ok(ImageBatch::from_images(&[resized])?)
}

/// An observation from encoded PNG or JPEG bytes (format detected from the content).
pub fn observation_from_bytes(bytes: &[u8]) -> Result<ImageBatch> {
    let format = image::guess_format(bytes)
        .ok()
        .filter(|f| matches!(f, image::ImageFormat::Png | image::ImageFormat::Jpeg))
        .context("the data is not a PNG or JPEG image")?;
    let mut reader = image::ImageReader::with_format(std::io::Cursor::new(bytes), format);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_DECODE_BYTES);
    reader.limits(limits);
    let decoded = reader.decode().map_err(|e| match e {
        image::ImageError::Limits(_) => anyhow::anyhow!(
            "the image is too large to decode; expected at most {MAX_IMAGE_SIDE} pixels a side and {} MiB decoded",
            MAX_DECODE_BYTES >> 20
        ),
        e => anyhow::anyhow!("the {format:?} image cannot be decoded: {e}"),
    })?;
    observation(&decoded)
}

/// An observation from a PNG or JPEG file.
pub fn load_observation(path: &Path) -> Result<ImageBatch> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    observation_from_bytes(&bytes).with_context(|| format!("{} is not usable", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{GrayImage, Luma, Rgba, RgbaImage};

    fn encode_png(image: &DynamicImage) -> Vec<u8> {
        let mut bytes = Vec::new();
        image
            .write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Png,
            )
            .unwrap();
        bytes
    }

    #[test]
    fn wide_rgba_images_are_cropped_to_their_centre_and_composited_on_black() {
        // 360×240: the left and right 60 columns are red and must be cropped away; the centre
        // square is half-transparent white, which on black is mid grey.
        let image = RgbaImage::from_fn(360, 240, |x, _| {
            if (60..300).contains(&x) {
                Rgba([255, 255, 255, 128])
            } else {
                Rgba([255, 0, 0, 255])
            }
        });
        let batch = observation_from_bytes(&encode_png(&DynamicImage::ImageRgba8(image))).unwrap();
        assert_eq!(batch.len(), 1);
        for (x, y) in [(0, 0), (119, 119), (60, 60)] {
            let [r, g, b] = batch.pixel(0, x, y);
            assert!((r - 0.5).abs() < 0.01 && (g - r).abs() < 1e-6 && (b - r).abs() < 1e-6);
        }
    }

    #[test]
    fn grey_images_become_rgb() {
        let image = GrayImage::from_pixel(120, 120, Luma([51]));
        let batch = observation(&DynamicImage::ImageLuma8(image)).unwrap();
        assert_eq!(batch.pixel(0, 7, 9), [0.2; 3]);
    }

    #[test]
    fn non_images_and_oversized_images_are_errors() {
        let err = observation_from_bytes(b"not an image at all").unwrap_err();
        assert!(err.to_string().contains("not a PNG or JPEG"), "{err}");
        let mut png = encode_png(&DynamicImage::ImageRgb8(RgbImage::new(4, 4)));
        png.truncate(png.len() / 2);
        assert!(observation_from_bytes(&png).is_err());
        let huge = DynamicImage::ImageLuma8(GrayImage::new(MAX_IMAGE_SIDE + 1, 1));
        let err = observation(&huge).unwrap_err().to_string();
        assert!(err.contains("at most 8192"), "{err}");
    }
}
