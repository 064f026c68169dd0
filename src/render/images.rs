//! Batches of rendered views in the trainer's layout, `[batch, 3, 120, 120]` `f32` in `[0, 1]`,
//! and their conversion to PNG files and contact sheets.

use std::path::Path;

use image::{Rgb, RgbImage};

use super::{IMAGE_SIZE, RenderError};

/// Number of `f32` values in one view: 3 channels of `IMAGE_SIZE × IMAGE_SIZE`.
pub const VIEW_LEN: usize = 3 * (IMAGE_SIZE * IMAGE_SIZE) as usize;

/// A batch of RGB views, planar: `[view][channel][row][column]`, row 0 at the top.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ImageBatch {
    data: Vec<f32>,
}

impl ImageBatch {
    /// Wraps planar `[batch, 3, 120, 120]` data; fails unless its length is a whole number of views
    /// and every value is a finite number in `[0, 1]`.
    pub fn from_planar(data: Vec<f32>) -> Result<Self, RenderError> {
        if !data.len().is_multiple_of(VIEW_LEN) {
            return Err(RenderError::BadImage(format!(
                "{} values is not a whole number of 3×{IMAGE_SIZE}×{IMAGE_SIZE} views",
                data.len()
            )));
        }
        if let Some(bad) = data.iter().find(|v| !(0.0..=1.0).contains(*v)) {
            return Err(RenderError::BadImage(format!(
                "pixel value {bad} is outside [0, 1]; expected finite values in [0, 1]"
            )));
        }
        Ok(Self { data })
    }

    /// Converts 8-bit RGB images of `IMAGE_SIZE × IMAGE_SIZE` into a batch.
    pub fn from_images(images: &[RgbImage]) -> Result<Self, RenderError> {
        let mut data = Vec::with_capacity(images.len() * VIEW_LEN);
        for (i, img) in images.iter().enumerate() {
            if img.dimensions() != (IMAGE_SIZE, IMAGE_SIZE) {
                return Err(RenderError::BadImage(format!(
                    "image {i} is {}×{}; expected {IMAGE_SIZE}×{IMAGE_SIZE}",
                    img.width(),
                    img.height()
                )));
            }
            for c in 0..3 {
                data.extend(img.pixels().map(|p| f32::from(p[c]) / 255.0));
            }
        }
        Ok(Self { data })
    }

    /// The renderer's access to the values, which it refills with whole views.
    pub(super) fn values_mut(&mut self) -> &mut Vec<f32> {
        &mut self.data
    }

    /// Number of views.
    pub fn len(&self) -> usize {
        self.data.len() / VIEW_LEN
    }

    /// Whether the batch has no views.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// All values, `[batch, 3, 120, 120]`.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    /// Consumes the batch, returning its values.
    pub fn into_vec(self) -> Vec<f32> {
        self.data
    }

    /// The values of view `i`, `[3, 120, 120]`.
    pub fn view(&self, i: usize) -> &[f32] {
        &self.data[i * VIEW_LEN..(i + 1) * VIEW_LEN]
    }

    /// The mean of the views, value by value, `[3, 120, 120]` (zeros for an empty batch).
    pub fn mean_view(&self) -> Vec<f32> {
        let mut mean = vec![0.0f32; VIEW_LEN];
        let n = self.len().max(1) as f32;
        for i in 0..self.len() {
            for (m, &v) in mean.iter_mut().zip(self.view(i)) {
                *m += v / n;
            }
        }
        mean
    }

    /// The RGB value of pixel `(x, y)` of view `i`.
    pub fn pixel(&self, i: usize, x: u32, y: u32) -> [f32; 3] {
        let plane = (IMAGE_SIZE * IMAGE_SIZE) as usize;
        let at = (y * IMAGE_SIZE + x) as usize;
        let v = self.view(i);
        [v[at], v[plane + at], v[2 * plane + at]]
    }

    /// View `i` as an 8-bit RGB image.
    pub fn to_image(&self, i: usize) -> RgbImage {
        RgbImage::from_fn(IMAGE_SIZE, IMAGE_SIZE, |x, y| {
            Rgb(self
                .pixel(i, x, y)
                .map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8))
        })
    }

    /// The views laid out left to right, top to bottom, `columns` to a row, with a 2-pixel grey
    /// gutter between them.
    pub fn contact_sheet(&self, columns: usize) -> RgbImage {
        contact_sheet(
            &(0..self.len())
                .map(|i| self.to_image(i))
                .collect::<Vec<_>>(),
            columns,
        )
    }
}

/// Lays out equally sized images in a grid, `columns` to a row, with a 2-pixel grey gutter.
pub fn contact_sheet(images: &[RgbImage], columns: usize) -> RgbImage {
    const GUTTER: u32 = 2;
    let Some(first) = images.first() else {
        return RgbImage::new(1, 1);
    };
    let (w, h) = first.dimensions();
    let columns = columns.clamp(1, images.len()) as u32;
    let rows = images.len().div_ceil(columns as usize) as u32;
    let mut sheet = RgbImage::from_pixel(
        columns * (w + GUTTER) + GUTTER,
        rows * (h + GUTTER) + GUTTER,
        Rgb([64, 64, 64]),
    );
    for (i, img) in images.iter().enumerate() {
        let (col, row) = (i as u32 % columns, i as u32 / columns);
        image::imageops::replace(
            &mut sheet,
            img,
            i64::from(GUTTER + col * (w + GUTTER)),
            i64::from(GUTTER + row * (h + GUTTER)),
        );
    }
    sheet
}

/// The sum of squared errors between a planar view and its closest colourless image (every pixel
/// replaced by the mean of its three channels): the least error of any model that draws no colour.
/// A GECO tolerance at or above it lets a model meet its constraint without drawing any colour.
pub fn colourless_sse(view: &[f32]) -> f64 {
    let plane = view.len() / 3;
    let (r, rest) = view.split_at(plane);
    let (g, b) = rest.split_at(plane);
    r.iter()
        .zip(g)
        .zip(b)
        .map(|((&r, &g), &b)| {
            let grey = (r + g + b) / 3.0;
            [r, g, b]
                .iter()
                .map(|&c| f64::from(c - grey).powi(2))
                .sum::<f64>()
        })
        .sum()
}

/// Writes an image as PNG, creating the parent folder.
pub fn save_png(image: &RgbImage, path: &Path) -> Result<(), RenderError> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)
            .map_err(|e| RenderError::Output(path.into(), e.to_string()))?;
    }
    image
        .save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| RenderError::Output(path.into(), e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mean_view_averages_value_by_value() {
        let ramp: Vec<f32> = (0..VIEW_LEN).map(|i| i as f32 / VIEW_LEN as f32).collect();
        let flipped: Vec<f32> = ramp.iter().map(|v| 1.0 - v).collect();
        let batch = ImageBatch::from_planar([ramp.clone(), flipped, ramp].concat()).unwrap();
        let mean = batch.mean_view();
        for (i, m) in mean.iter().enumerate() {
            let expected = (1.0 + i as f32 / VIEW_LEN as f32) / 3.0;
            assert!(
                (m - expected).abs() < 1e-6,
                "value {i}: {m} against {expected}"
            );
        }
        let empty = ImageBatch::from_planar(Vec::new()).unwrap();
        assert!(empty.mean_view().iter().all(|&m| m == 0.0));
    }

    #[test]
    fn image_round_trip_keeps_pixels_and_layout() {
        let img = RgbImage::from_fn(IMAGE_SIZE, IMAGE_SIZE, |x, y| {
            Rgb([x as u8, y as u8, (x + y) as u8])
        });
        let batch = ImageBatch::from_images(&[img.clone(), img.clone()]).unwrap();
        assert_eq!(batch.len(), 2);
        assert_eq!(batch.to_image(1), img);
        // Planar layout: red plane first, then green, then blue.
        let v = batch.view(0);
        let (x, y) = (7, 3);
        let at = (y * IMAGE_SIZE + x) as usize;
        let plane = (IMAGE_SIZE * IMAGE_SIZE) as usize;
        assert_eq!(v[at], 7.0 / 255.0);
        assert_eq!(v[plane + at], 3.0 / 255.0);
        assert_eq!(v[2 * plane + at], 10.0 / 255.0);
    }

    #[test]
    fn wrong_sizes_and_values_are_errors() {
        let err = ImageBatch::from_images(&[RgbImage::new(64, 64)]).unwrap_err();
        assert!(err.to_string().contains("64×64; expected 120×120"), "{err}");
        assert!(ImageBatch::from_planar(vec![0.0; VIEW_LEN + 1]).is_err());
        let mut data = vec![0.5; VIEW_LEN];
        data[10] = f32::NAN;
        let err = ImageBatch::from_planar(data).unwrap_err();
        assert!(err.to_string().contains("NaN"), "{err}");
    }

    #[test]
    fn a_grey_view_is_its_own_colourless_image_and_a_red_one_is_not() {
        let grey = ImageBatch::from_images(&[RgbImage::from_pixel(
            IMAGE_SIZE,
            IMAGE_SIZE,
            Rgb([90, 90, 90]),
        )])
        .unwrap();
        assert_eq!(colourless_sse(grey.view(0)), 0.0);
        // One pure red pixel: grey 1/3, errors (2/3)² + 2·(1/3)² = 2/3.
        let mut red = RgbImage::new(IMAGE_SIZE, IMAGE_SIZE);
        red.put_pixel(5, 9, Rgb([255, 0, 0]));
        let red = ImageBatch::from_images(&[red]).unwrap();
        assert!((colourless_sse(red.view(0)) - 2.0 / 3.0).abs() < 1e-6);
    }

    #[test]
    fn contact_sheet_places_views_in_a_grid() {
        let red = RgbImage::from_pixel(4, 4, Rgb([255, 0, 0]));
        let blue = RgbImage::from_pixel(4, 4, Rgb([0, 0, 255]));
        let sheet = contact_sheet(&[red.clone(), blue.clone(), red], 2);
        assert_eq!(sheet.dimensions(), (2 * 6 + 2, 2 * 6 + 2));
        assert_eq!(sheet.get_pixel(2, 2), &Rgb([255, 0, 0]));
        assert_eq!(sheet.get_pixel(8, 2), &Rgb([0, 0, 255]));
        assert_eq!(sheet.get_pixel(2, 8), &Rgb([255, 0, 0]));
        assert_eq!(sheet.get_pixel(8, 8), &Rgb([64, 64, 64]));
    }
}
