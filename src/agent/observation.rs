//! Images from outside (files, HTTP bodies) turned into the models' observations: RGB,
//! 120×120, black background, `f32` in `[0, 1]`.

use std::path::Path;

use anyhow::{Context, Result, bail};
use image::imageops::FilterType;
use image::{DynamicImage, Rgb, RgbImage};

use crate::render::{IMAGE_SIZE, ImageBatch};

/// The largest image side accepted (in pixels). The models read 120×120, so no real input needs
/// more than a phone photo's downscaled copy; a larger image is refused from its header, before a
/// pixel is decoded, rather than decoded into hundreds of megabytes.
pub const MAX_IMAGE_SIDE: u32 = 2048;

/// The most memory one decode may allocate: a [`MAX_IMAGE_SIDE`]² image of 16-bit RGBA.
pub const MAX_DECODE_BYTES: u64 = (MAX_IMAGE_SIDE as u64).pow(2) * 8;

/// An observation from any decoded image: centre-cropped to a square, resized to 120×120,
/// transparent pixels composited on black (the renders' background), grey levels as RGB. Apart
/// from the image itself, only one copy of it at full size is made (in 8-bit RGB or RGBA), and
/// the crop and resize read that copy in place.
pub fn observation(image: DynamicImage) -> Result<ImageBatch> {
    let (width, height) = (image.width(), image.height());
    if width == 0 || height == 0 {
        bail!("the image is empty ({width}×{height}); expected an RGB or grey image");
    }
    check_side(width, height)?;
    let side = width.min(height);
    let (left, top) = ((width - side) / 2, (height - side) / 2);
    // `resize` copies a view that already has the models' size.
    let resized = if image.color().has_alpha() {
        // Composite on black first (premultiply in place), then resize: transparent pixels add
        // black, not their hidden colour, to the edges they are averaged into.
        let mut rgba = image.into_rgba8();
        for p in rgba.pixels_mut() {
            let alpha = u16::from(p[3]);
            for c in 0..3 {
                p[c] = ((u16::from(p[c]) * alpha + 127) / 255) as u8;
            }
        }
        let square = image::imageops::crop_imm(&rgba, left, top, side, side);
        let rgba = image::imageops::resize(&*square, IMAGE_SIZE, IMAGE_SIZE, FilterType::Triangle);
        RgbImage::from_fn(IMAGE_SIZE, IMAGE_SIZE, |x, y| {
            let p = rgba.get_pixel(x, y);
            Rgb([p[0], p[1], p[2]])
        })
    } else {
        let rgb = image.into_rgb8();
        let square = image::imageops::crop_imm(&rgb, left, top, side, side);
        image::imageops::resize(&*square, IMAGE_SIZE, IMAGE_SIZE, FilterType::Triangle)
    };
    Ok(ImageBatch::from_images(&[resized])?)
}

/// `Ok` for an image of at most [`MAX_IMAGE_SIDE`] pixels a side.
fn check_side(width: u32, height: u32) -> Result<()> {
    if width > MAX_IMAGE_SIDE || height > MAX_IMAGE_SIDE {
        bail!("the image is {width}×{height}; expected at most {MAX_IMAGE_SIDE} pixels a side");
    }
    Ok(())
}

/// An observation from encoded PNG or JPEG bytes (format detected from the content). The header
/// is read first: an image over [`MAX_IMAGE_SIDE`] is refused before any pixel is decoded, and so
/// is a JPEG that is cut short (no end-of-image marker) or whose compressed scan is too short to
/// hold the pixels its header claims.
pub fn observation_from_bytes(bytes: &[u8]) -> Result<ImageBatch> {
    let format = image::guess_format(bytes)
        .ok()
        .filter(|f| matches!(f, image::ImageFormat::Png | image::ImageFormat::Jpeg))
        .context("the data is not a PNG or JPEG image")?;
    let reader = || image::ImageReader::with_format(std::io::Cursor::new(bytes), format);
    let refused = |e: image::ImageError| match e {
        image::ImageError::Limits(_) => anyhow::anyhow!(
            "the image is too large to decode; expected at most {MAX_IMAGE_SIDE} pixels a side and {} MiB decoded",
            MAX_DECODE_BYTES >> 20
        ),
        e => anyhow::anyhow!("the {format:?} image cannot be decoded: {e}"),
    };
    // The header alone: no pixel is decoded yet.
    let (width, height) = reader().into_dimensions().map_err(refused)?;
    check_side(width, height)?;
    if format == image::ImageFormat::Jpeg {
        jpeg::check_complete(bytes, width, height)?;
    }
    let mut limited = reader();
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_DECODE_BYTES);
    limited.limits(limits);
    observation(limited.decode().map_err(refused)?)
}

/// Structural checks of JPEG data that the decoder does not make: it fills a missing tail with
/// grey and answers a full-size image for a file cut anywhere after its header.
mod jpeg {
    use anyhow::{Result, bail};

    /// The fewest compressed bits a block of 8×8 samples can take in a valid scan is about one
    /// (a progressive DC scan, with optimised Huffman tables); a scan with fewer bytes than the
    /// luma blocks divided by this cannot hold the image.
    const MIN_BLOCKS_PER_SCAN_BYTE: u64 = 16;

    /// `Ok` when `bytes` end with the end-of-image marker (trailing zero padding allowed) and the
    /// data from the first scan on is long enough for a `width`×`height` image.
    pub fn check_complete(bytes: &[u8], width: u32, height: u32) -> Result<()> {
        let end = bytes.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
        if !bytes[..end].ends_with(&[0xFF, 0xD9]) {
            bail!(
                "the JPEG image is truncated: its data does not end with the end-of-image marker"
            );
        }
        let Some(scan) = first_scan(bytes) else {
            bail!("the JPEG image has no scan (start-of-scan marker) before its end");
        };
        let blocks = u64::from(width.div_ceil(8)) * u64::from(height.div_ceil(8));
        let scan_bytes = (end - scan) as u64;
        let needed = blocks / MIN_BLOCKS_PER_SCAN_BYTE;
        if scan_bytes < needed {
            bail!(
                "the JPEG image is truncated: {width}×{height} pixels need at least {needed} bytes of compressed scan, it has {scan_bytes}"
            );
        }
        Ok(())
    }

    /// The offset of the first start-of-scan marker, walking the marker segments from the
    /// start-of-image.
    fn first_scan(bytes: &[u8]) -> Option<usize> {
        let mut at = 2;
        loop {
            while *bytes.get(at)? == 0xFF && *bytes.get(at + 1)? == 0xFF {
                at += 1;
            }
            if *bytes.get(at)? != 0xFF {
                return None;
            }
            let marker = *bytes.get(at + 1)?;
            match marker {
                0xDA => return Some(at),
                // Markers without a length.
                0x01 | 0xD0..=0xD7 => at += 2,
                0xD9 => return None,
                _ => {
                    let length = u16::from_be_bytes([*bytes.get(at + 2)?, *bytes.get(at + 3)?]);
                    at += 2 + usize::from(length);
                }
            }
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        fn jpeg(width: u32, height: u32, quality: u8) -> Vec<u8> {
            let image = image::RgbImage::from_fn(width, height, |x, y| {
                image::Rgb([(x * 7 % 256) as u8, (y * 3 % 256) as u8, 90])
            });
            let mut bytes = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality)
                .encode_image(&image)
                .unwrap();
            bytes
        }

        #[test]
        fn whole_jpegs_pass_and_cut_ones_are_refused() {
            let whole = jpeg(256, 200, 80);
            check_complete(&whole, 256, 200).unwrap();
            let mut padded = whole.clone();
            padded.extend_from_slice(&[0, 0, 0]);
            check_complete(&padded, 256, 200).unwrap();
            let cut = &whole[..whole.len() * 2 / 3];
            let err = check_complete(cut, 256, 200).unwrap_err().to_string();
            assert!(err.contains("end-of-image"), "{err}");
            // A header that claims far more pixels than the scan can hold: a flat 64² image's
            // few hundred bytes cannot be 2048².
            let flat = image::RgbImage::from_pixel(64, 64, image::Rgb([128, 128, 128]));
            let mut small = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut small, 50)
                .encode_image(&flat)
                .unwrap();
            check_complete(&small, 64, 64).unwrap();
            let err = check_complete(&small, 2048, 2048).unwrap_err().to_string();
            assert!(err.contains("need at least"), "{err}");
            // The smallest valid JPEG of a flat colour still passes.
            let flat = image::RgbImage::from_pixel(2048, 2048, image::Rgb([128, 128, 128]));
            let mut bytes = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 10)
                .encode_image(&flat)
                .unwrap();
            check_complete(&bytes, 2048, 2048).unwrap();
        }
    }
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
        let batch = observation(DynamicImage::ImageLuma8(image)).unwrap();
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
        let err = observation(huge).unwrap_err().to_string();
        assert!(err.contains("at most 2048"), "{err}");
        // Refused from the header: an 8192² PNG of zeros is 33 KB of deflate, 256 MiB decoded.
        let bomb = encode_png(&DynamicImage::ImageLuma8(GrayImage::new(8192, 8192)));
        let err = observation_from_bytes(&bomb).unwrap_err().to_string();
        assert!(err.contains("8192×8192") && err.contains("2048"), "{err}");
    }
}
