//! Small raster plots for people: line charts of training curves and violin plots of latent
//! distributions, with a built-in 3×5 pixel font
//! for titles and axis values, written as PNG (no plotting or font dependency).

use image::{Rgb, RgbImage};

/// One line of a chart.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend label.
    pub label: String,
    /// Line colour.
    pub color: [u8; 3],
    /// `(x, y)` points, in order of x.
    pub points: Vec<(f64, f64)>,
}

/// A chart: a title, one or more series, and whether the y axis is logarithmic.
#[derive(Debug, Clone)]
pub struct Chart {
    /// Title drawn above the plot area.
    pub title: String,
    /// The lines.
    pub series: Vec<Series>,
    /// Log-scale y axis (values ≤ 0 are skipped).
    pub log_y: bool,
}

/// Distinct line colours.
pub const PALETTE: [[u8; 3]; 4] = [
    [31, 119, 180],
    [214, 39, 40],
    [44, 160, 44],
    [148, 103, 189],
];

const WIDTH: u32 = 420;
const HEIGHT: u32 = 260;
const MARGIN_LEFT: u32 = 52;
const MARGIN_RIGHT: u32 = 10;
const MARGIN_TOP: u32 = 26;
const MARGIN_BOTTOM: u32 = 22;
const SCALE: u32 = 2;

/// Charts laid out in a grid of `columns`, each 420×260 pixels.
pub fn chart_grid(charts: &[Chart], columns: usize) -> RgbImage {
    let columns = columns.max(1);
    let rows = charts.len().div_ceil(columns).max(1);
    let mut canvas = RgbImage::from_pixel(
        WIDTH * columns as u32,
        HEIGHT * rows as u32,
        Rgb([255, 255, 255]),
    );
    for (i, chart) in charts.iter().enumerate() {
        let x0 = (i % columns) as u32 * WIDTH;
        let y0 = (i / columns) as u32 * HEIGHT;
        draw_chart(&mut canvas, chart, x0, y0);
    }
    canvas
}

fn draw_chart(canvas: &mut RgbImage, chart: &Chart, x0: u32, y0: u32) {
    let transform = |y: f64| if chart.log_y { y.log10() } else { y };
    let points: Vec<(f64, f64)> = chart
        .series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .filter(|&(x, y)| x.is_finite() && y.is_finite() && (!chart.log_y || y > 0.0))
        .map(|(x, y)| (x, transform(y)))
        .collect();
    draw_text(canvas, &chart.title, x0 + MARGIN_LEFT, y0 + 6, [0, 0, 0]);
    let (left, top) = (x0 + MARGIN_LEFT, y0 + MARGIN_TOP);
    let (w, h) = (
        WIDTH - MARGIN_LEFT - MARGIN_RIGHT,
        HEIGHT - MARGIN_TOP - MARGIN_BOTTOM,
    );
    let grey = [190, 190, 190];
    for i in 0..=w {
        put(canvas, left + i, top + h, grey);
        put(canvas, left + i, top, grey);
    }
    for j in 0..=h {
        put(canvas, left, top + j, grey);
        put(canvas, left + w, top + j, grey);
    }
    if points.is_empty() {
        draw_text(canvas, "no data", left + 8, top + 8, [120, 120, 120]);
        return;
    }
    let (mut xmin, mut xmax, mut ymin, mut ymax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in &points {
        xmin = xmin.min(x);
        xmax = xmax.max(x);
        ymin = ymin.min(y);
        ymax = ymax.max(y);
    }
    if xmax <= xmin {
        xmax = xmin + 1.0;
    }
    if ymax <= ymin {
        ymax = ymin + 1.0;
    }
    let to_px = |x: f64, y: f64| {
        let px = left as f64 + (x - xmin) / (xmax - xmin) * w as f64;
        let py = top as f64 + (1.0 - (y - ymin) / (ymax - ymin)) * h as f64;
        (px, py)
    };
    let label = |v: f64| {
        if chart.log_y {
            format_value(10f64.powf(v))
        } else {
            format_value(v)
        }
    };
    for (value, y) in [(ymax, top), (ymin, top + h - 10)] {
        let text = label(value);
        let width = text_width(&text);
        draw_text(
            canvas,
            &text,
            left.saturating_sub(width + 4),
            y,
            [80, 80, 80],
        );
    }
    draw_text(canvas, &format_value(xmin), left, top + h + 6, [80, 80, 80]);
    let end = format_value(xmax);
    draw_text(
        canvas,
        &end,
        left + w - text_width(&end),
        top + h + 6,
        [80, 80, 80],
    );
    let mut legend_x = left + w;
    for series in chart.series.iter().rev() {
        legend_x -= text_width(&series.label) + 16;
        for i in 0..10 {
            put(canvas, legend_x + i, y0 + 10, series.color);
            put(canvas, legend_x + i, y0 + 11, series.color);
        }
        draw_text(canvas, &series.label, legend_x + 12, y0 + 6, series.color);
    }
    for series in &chart.series {
        let mut previous: Option<(f64, f64)> = None;
        for &(x, y) in &series.points {
            if !(x.is_finite() && y.is_finite()) || (chart.log_y && y <= 0.0) {
                previous = None;
                continue;
            }
            let p = to_px(x, transform(y));
            if let Some(q) = previous {
                draw_line(canvas, q, p, series.color);
            }
            previous = Some(p);
        }
    }
}

/// A compact label for an axis value: 3 significant digits, exponent form for extremes.
pub fn format_value(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-2..1e5).contains(&a) {
        format!("{v:.1e}")
    } else if a >= 100.0 || a == 0.0 {
        format!("{v:.0}")
    } else if a >= 10.0 {
        format!("{v:.1}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

fn put(canvas: &mut RgbImage, x: u32, y: u32, color: [u8; 3]) {
    if x < canvas.width() && y < canvas.height() {
        canvas.put_pixel(x, y, Rgb(color));
    }
}

fn draw_line(canvas: &mut RgbImage, (x0, y0): (f64, f64), (x1, y1): (f64, f64), color: [u8; 3]) {
    let steps = (x1 - x0).abs().max((y1 - y0).abs()).ceil().max(1.0) as u32;
    for i in 0..=steps {
        let t = i as f64 / steps as f64;
        let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
        put(canvas, x.round() as u32, y.round() as u32, color);
    }
}

/// Split violin plots: for each latent dimension, the distribution of two samples side by side
/// (left half the first set, right half the second), e.g. a fixed shape seen from many poses
/// against many shapes seen from a fixed pose.
#[derive(Debug, Clone)]
pub struct ViolinChart {
    /// Title drawn above the plot area.
    pub title: String,
    /// The two sets' legend labels and colours.
    pub sets: [(String, [u8; 3]); 2],
    /// Per dimension, the values of the two sets.
    pub dims: Vec<[Vec<f64>; 2]>,
}

/// Draws a [`ViolinChart`]: 28 pixels per dimension, densities by a Gaussian kernel with
/// Silverman's bandwidth, each half scaled to its own peak.
pub fn violin_chart(chart: &ViolinChart) -> RgbImage {
    const COLUMN: u32 = 28;
    const PLOT_HEIGHT: u32 = 200;
    let width = MARGIN_LEFT + MARGIN_RIGHT + COLUMN * chart.dims.len().max(1) as u32;
    let height = MARGIN_TOP + PLOT_HEIGHT + 2 * MARGIN_BOTTOM;
    let mut canvas = RgbImage::from_pixel(width, height, Rgb([255, 255, 255]));
    draw_text(&mut canvas, &chart.title, MARGIN_LEFT, 6, [0, 0, 0]);
    let values = chart
        .dims
        .iter()
        .flatten()
        .flatten()
        .copied()
        .filter(|v| v.is_finite());
    let (lo, hi) = values.fold((f64::MAX, f64::MIN), |(lo, hi), v| (lo.min(v), hi.max(v)));
    let (lo, hi) = if lo < hi {
        (lo, hi)
    } else {
        (lo - 1.0, lo + 1.0)
    };
    let top = MARGIN_TOP;
    let grey = [190, 190, 190];
    for x in MARGIN_LEFT..width - MARGIN_RIGHT {
        put(&mut canvas, x, top, grey);
        put(&mut canvas, x, top + PLOT_HEIGHT, grey);
    }
    draw_text(&mut canvas, &format_value(hi), 2, top, [80, 80, 80]);
    draw_text(
        &mut canvas,
        &format_value(lo),
        2,
        top + PLOT_HEIGHT - 10,
        [80, 80, 80],
    );
    for (d, sets) in chart.dims.iter().enumerate() {
        let centre = MARGIN_LEFT + d as u32 * COLUMN + COLUMN / 2;
        for (side, (samples, (_, color))) in sets.iter().zip(&chart.sets).enumerate() {
            let density = kernel_density(samples, lo, hi, PLOT_HEIGHT as usize);
            let peak = density.iter().copied().fold(0.0, f64::max);
            if peak <= 0.0 {
                continue;
            }
            for (row, value) in density.iter().enumerate() {
                let half = (value / peak * (COLUMN / 2 - 2) as f64).round() as u32;
                let y = top + PLOT_HEIGHT - row as u32;
                for k in 0..half {
                    let x = if side == 0 {
                        centre - 1 - k
                    } else {
                        centre + k
                    };
                    put(&mut canvas, x, y, *color);
                }
            }
        }
        let label = d.to_string();
        let x = centre.saturating_sub(text_width(&label) / 2);
        draw_text(&mut canvas, &label, x, top + PLOT_HEIGHT + 6, [0, 0, 0]);
    }
    let mut x = MARGIN_LEFT;
    for (label, color) in &chart.sets {
        let y = top + PLOT_HEIGHT + MARGIN_BOTTOM + 4;
        for dx in 0..10 {
            for dy in 0..8 {
                put(&mut canvas, x + dx, y + dy, *color);
            }
        }
        draw_text(&mut canvas, label, x + 14, y, [0, 0, 0]);
        x += 14 + text_width(label) + 16;
    }
    canvas
}

/// Gaussian kernel density of `samples` at `rows` levels spanning `[lo, hi]` (bottom first).
fn kernel_density(samples: &[f64], lo: f64, hi: f64, rows: usize) -> Vec<f64> {
    let finite: Vec<f64> = samples.iter().copied().filter(|v| v.is_finite()).collect();
    if finite.is_empty() {
        return vec![0.0; rows];
    }
    let n = finite.len() as f64;
    let mean = finite.iter().sum::<f64>() / n;
    let sd = (finite.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    // Silverman's rule, floored at one row so that a constant sample still shows as a line.
    let bandwidth = (1.06 * sd * n.powf(-0.2)).max((hi - lo) / rows as f64);
    (0..rows)
        .map(|row| {
            let level = lo + (row as f64 + 0.5) / rows as f64 * (hi - lo);
            finite
                .iter()
                .map(|v| (-0.5 * ((level - v) / bandwidth).powi(2)).exp())
                .sum::<f64>()
        })
        .collect()
}

/// Width in pixels of `text` in the built-in font.
pub fn text_width(text: &str) -> u32 {
    text.chars().count() as u32 * 4 * SCALE
}

/// Draws `text` with its top-left corner at `(x, y)`, 3×5 glyphs scaled ×2.
pub fn draw_text(canvas: &mut RgbImage, text: &str, x: u32, y: u32, color: [u8; 3]) {
    for (i, c) in text.chars().enumerate() {
        let rows = glyph(c);
        let gx = x + i as u32 * 4 * SCALE;
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..3 {
                if bits & (0b100 >> col) != 0 {
                    for dy in 0..SCALE {
                        for dx in 0..SCALE {
                            put(
                                canvas,
                                gx + col * SCALE + dx,
                                y + r as u32 * SCALE + dy,
                                color,
                            );
                        }
                    }
                }
            }
        }
    }
}

/// The 3×5 glyph of `c` (rows top to bottom, bit 2 = left column); unknown characters draw as a
/// box.
fn glyph(c: char) -> [u8; 5] {
    match c.to_ascii_lowercase() {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 3, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 2, 2, 2],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        'a' => [2, 5, 7, 5, 5],
        'b' => [6, 5, 6, 5, 6],
        'c' => [3, 4, 4, 4, 3],
        'd' => [6, 5, 5, 5, 6],
        'e' => [7, 4, 6, 4, 7],
        'f' => [7, 4, 6, 4, 4],
        'g' => [3, 4, 5, 5, 3],
        'h' => [5, 5, 7, 5, 5],
        'i' => [7, 2, 2, 2, 7],
        'j' => [1, 1, 1, 5, 2],
        'k' => [5, 5, 6, 5, 5],
        'l' => [4, 4, 4, 4, 7],
        'm' => [5, 7, 7, 5, 5],
        'n' => [6, 5, 5, 5, 5],
        'o' => [2, 5, 5, 5, 2],
        'p' => [6, 5, 6, 4, 4],
        'q' => [2, 5, 5, 6, 3],
        'r' => [6, 5, 6, 5, 5],
        's' => [3, 4, 2, 1, 6],
        't' => [7, 2, 2, 2, 2],
        'u' => [5, 5, 5, 5, 7],
        'v' => [5, 5, 5, 5, 2],
        'w' => [5, 5, 7, 7, 5],
        'x' => [5, 5, 2, 5, 5],
        'y' => [5, 5, 2, 2, 2],
        'z' => [7, 1, 2, 4, 7],
        '.' => [0, 0, 0, 0, 2],
        ',' => [0, 0, 0, 2, 4],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        '_' => [0, 0, 0, 0, 7],
        ':' => [0, 2, 0, 2, 0],
        '/' => [1, 1, 2, 4, 4],
        '(' => [1, 2, 2, 2, 1],
        ')' => [4, 2, 2, 2, 4],
        '=' => [0, 7, 0, 7, 0],
        '%' => [5, 1, 2, 4, 5],
        ' ' => [0, 0, 0, 0, 0],
        _ => [7, 5, 5, 5, 7],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_format_compactly() {
        assert_eq!(format_value(1234.0), "1234");
        assert_eq!(format_value(0.01234), "0.012");
        assert_eq!(format_value(2.5e-4), "2.5e-4");
        assert_eq!(format_value(0.0), "0");
    }

    #[test]
    fn chart_draws_each_series_in_its_colour() {
        let chart = Chart {
            title: "loss".into(),
            series: vec![
                Series {
                    label: "a".into(),
                    color: PALETTE[0],
                    points: vec![(0.0, 1.0), (10.0, 2.0)],
                },
                Series {
                    label: "b".into(),
                    color: PALETTE[1],
                    points: vec![(0.0, 2.0), (10.0, f64::NAN), (20.0, 1.0)],
                },
            ],
            log_y: false,
        };
        let image = chart_grid(&[chart.clone(), chart], 2);
        assert_eq!(image.dimensions(), (2 * WIDTH, HEIGHT));
        for color in [PALETTE[0], PALETTE[1]] {
            let count = image.pixels().filter(|p| p.0 == color).count();
            assert!(count > 100, "{color:?}: {count}");
        }
    }

    #[test]
    fn violins_are_as_tall_as_their_spread() {
        // Set 0 is nearly constant, set 1 spans the whole range: set 1's violin must be far
        // taller, and each half stays on its own side of the column's centre.
        let (blue, orange) = ([31, 119, 180], [255, 127, 14]);
        let chart = ViolinChart {
            title: "t".into(),
            sets: [("pose".into(), blue), ("shape".into(), orange)],
            dims: vec![[
                (0..50).map(|i| 1.0 + 1e-3 * f64::from(i)).collect(),
                (0..50).map(|i| -3.0 + 0.12 * f64::from(i)).collect(),
            ]],
        };
        let image = violin_chart(&chart);
        let extent = |color: [u8; 3]| {
            let ys: Vec<u32> = image
                .enumerate_pixels()
                .filter(|(_, y, p)| p.0 == color && *y < MARGIN_TOP + 201)
                .map(|(_, y, _)| y)
                .collect();
            let xs: Vec<u32> = image
                .enumerate_pixels()
                .filter(|(_, y, p)| p.0 == color && *y < MARGIN_TOP + 201)
                .map(|(x, _, _)| x)
                .collect();
            (
                ys.iter().max().unwrap() - ys.iter().min().unwrap(),
                *xs.iter().min().unwrap(),
                *xs.iter().max().unwrap(),
            )
        };
        let (narrow, _, blue_right) = extent(blue);
        let (wide, orange_left, _) = extent(orange);
        assert!(wide > 4 * narrow.max(1), "{wide} vs {narrow}");
        assert!(blue_right < orange_left, "{blue_right} {orange_left}");
    }
}
