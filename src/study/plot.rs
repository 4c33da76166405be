//! Small PNG charts for the study: points with 95 % error bars joined by a line, per series.
//!
//! Written here on the `image` crate pwm already uses rather than a plotting crate: a line chart
//! with error bars is a hundred lines, while `plotters` would add a font stack and many crates to
//! a build that runs on two cores. Axis ticks are labelled with a built-in 3 × 5 digit font; the
//! chart's title and axis names go into the Markdown next to the image.

use anyhow::{Context, Result};
use image::{Rgb, RgbImage};
use std::path::Path;

/// One series: (x, mean, lo, hi) points and its colour.
pub struct Series {
    pub points: Vec<(f64, f64, f64, f64)>,
    pub color: [u8; 3],
}

const W: u32 = 480;
const H: u32 = 320;
const MARGIN: u32 = 40;
const BLACK: Rgb<u8> = Rgb([0, 0, 0]);
const GREY: Rgb<u8> = Rgb([200, 200, 200]);

/// 3 × 5 glyphs of the tick labels, one row per u8 (3 low bits, left = 4).
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        _ => return None,
    })
}

/// Draws `text` with its top-left corner at (x, y), each font pixel 2 × 2.
fn text(img: &mut RgbImage, x: i64, y: i64, s: &str) {
    for (i, c) in s.chars().enumerate() {
        let Some(g) = glyph(c) else { continue };
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits >> (2 - col) & 1 == 1 {
                    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        put(img, x + i as i64 * 8 + col * 2 + dx, y + row as i64 * 2 + dy, BLACK);
                    }
                }
            }
        }
    }
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// A line from a to b (Bresenham).
fn line(img: &mut RgbImage, a: (i64, i64), b: (i64, i64), c: Rgb<u8>) {
    let (mut x, mut y) = a;
    let (dx, dy) = ((b.0 - a.0).abs(), -(b.1 - a.1).abs());
    let (sx, sy) = (if a.0 < b.0 { 1 } else { -1 }, if a.1 < b.1 { 1 } else { -1 });
    let mut err = dx + dy;
    loop {
        put(img, x, y, c);
        if (x, y) == b {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

/// Renders the series on common axes (ranges from the data, padded by 10 %).
pub fn render(series: &[Series]) -> RgbImage {
    let mut img = RgbImage::from_pixel(W, H, Rgb([255, 255, 255]));
    let pts = series.iter().flat_map(|s| s.points.iter()).filter(|p| p.0.is_finite() && p.2.is_finite() && p.3.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, _, lo, hi) in pts {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(lo), y1.max(hi));
    }
    if x0 > x1 {
        return img;
    }
    let pad = |a: f64, b: f64| if b - a < 1e-12 { (a - 1.0, b + 1.0) } else { (a - 0.1 * (b - a), b + 0.1 * (b - a)) };
    let ((x0, x1), (y0, y1)) = (pad(x0, x1), pad(y0, y1));
    let (l, r, t, b) = (MARGIN as f64 + 20.0, (W - MARGIN / 2) as f64, (MARGIN / 2) as f64, (H - MARGIN) as f64);
    let px = |x: f64| (l + (x - x0) / (x1 - x0) * (r - l)).round() as i64;
    let py = |y: f64| (b - (y - y0) / (y1 - y0) * (b - t)).round() as i64;
    for k in 0..=4 {
        let (yv, xv) = (y0 + (y1 - y0) * k as f64 / 4.0, x0 + (x1 - x0) * k as f64 / 4.0);
        line(&mut img, (l as i64, py(yv)), (r as i64, py(yv)), GREY);
        text(&mut img, 2, py(yv) - 5, &format!("{yv:.2}"));
        text(&mut img, px(xv) - 12, b as i64 + 8, &format!("{xv:.1}"));
    }
    line(&mut img, (l as i64, t as i64), (l as i64, b as i64), BLACK);
    line(&mut img, (l as i64, b as i64), (r as i64, b as i64), BLACK);
    for s in series {
        let c = Rgb(s.color);
        let ok: Vec<_> = s.points.iter().filter(|p| p.1.is_finite()).collect();
        for w in ok.windows(2) {
            line(&mut img, (px(w[0].0), py(w[0].1)), (px(w[1].0), py(w[1].1)), c);
        }
        for &&(x, m, lo, hi) in &ok {
            line(&mut img, (px(x), py(lo)), (px(x), py(hi)), c);
            line(&mut img, (px(x) - 4, py(lo)), (px(x) + 4, py(lo)), c);
            line(&mut img, (px(x) - 4, py(hi)), (px(x) + 4, py(hi)), c);
            for d in -2..=2 {
                line(&mut img, (px(x) - 2, py(m) + d), (px(x) + 2, py(m) + d), c);
            }
        }
    }
    img
}

/// Renders and writes a PNG.
pub fn save(path: &Path, series: &[Series]) -> Result<()> {
    render(series).save(path).with_context(|| format!("cannot write {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_and_error_bars_land_where_the_data_says() {
        let s = Series { points: vec![(0.0, 1.0, 0.8, 1.2), (10.0, 2.0, 1.5, 2.5)], color: [255, 0, 0] };
        let img = render(&[s]);
        let red: Vec<(u32, u32)> = img.enumerate_pixels().filter(|(_, _, p)| p.0 == [255, 0, 0]).map(|(x, y, _)| (x, y)).collect();
        assert!(!red.is_empty());
        // The second point (larger x, larger y) is right of and above the first.
        let (minx, maxx) = (red.iter().map(|p| p.0).min().unwrap(), red.iter().map(|p| p.0).max().unwrap());
        let top_at_right = red.iter().filter(|p| p.0 + 10 > maxx).map(|p| p.1).min().unwrap();
        let top_at_left = red.iter().filter(|p| p.0 < minx + 10).map(|p| p.1).min().unwrap();
        assert!(maxx - minx > W / 2 && top_at_right < top_at_left, "{minx} {maxx} {top_at_left} {top_at_right}");
        // Tick labels are drawn (black pixels left of the axis).
        assert!(img.enumerate_pixels().any(|(x, _, p)| x < 20 && p.0 == [0, 0, 0]));
        // No finite data: a blank chart, no panic.
        let blank = render(&[Series { points: vec![(f64::NAN, 1.0, 1.0, 1.0)], color: [0, 0, 255] }]);
        assert!(blank.pixels().all(|p| p.0 == [255, 255, 255]));
    }
}
