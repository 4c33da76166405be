//! Bird's-eye-view plots of one case: the ego at the origin with x (forward) pointing up and y
//! (left) pointing left, a grid every `grid_m` metres, the other objects' boxes now (solid) and
//! at the future waypoint times (faint), the ground-truth trajectory in green, the prediction in
//! red, and any further trajectories in their own colours.
//!
//! Drawn with the `image` crate and the world's own polygon filler rather than a plotting crate:
//! the picture is a handful of boxes and polylines in one fixed frame, a plotting crate would add
//! a font stack and a dependency tree for nothing, and pixels drawn here are deterministic.

use super::cases::EvalCase;
use crate::metrics::planning::Box2;
use crate::world::raster::fill_polygon;
use anyhow::{Context, Result};
use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Size and scale of a BEV plot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BevConfig {
    /// Image width and height in pixels.
    pub size_px: u32,
    /// Metres per pixel (0.25 shows 64 m across at 256 px).
    pub metres_per_px: f64,
    /// Grid spacing in metres.
    pub grid_m: f64,
    /// Where the ego sits, as a fraction of the height from the top (more room ahead than
    /// behind).
    pub ego_row: f64,
    /// Ego box length and width (m), drawn at the origin (rear axle), centred 1.3 m ahead.
    pub ego_size: [f64; 2],
}

impl Default for BevConfig {
    fn default() -> Self {
        Self { size_px: 256, metres_per_px: 0.25, grid_m: 5.0, ego_row: 0.7, ego_size: [4.084, 1.85] }
    }
}

/// A trajectory to draw, with its colour.
#[derive(Debug, Clone, PartialEq)]
pub struct BevTrajectory<'a> {
    /// Waypoints (x, y, heading) in the case's ego frame; the origin is drawn as its start.
    pub points: &'a [[f64; 3]],
    /// RGB colour.
    pub color: [u8; 3],
}

const BACKGROUND: [u8; 3] = [250, 250, 250];
const GRID: [u8; 3] = [222, 222, 222];
const OBJECT: [u8; 3] = [90, 90, 110];
const EGO: [u8; 3] = [40, 90, 220];
const GT: [u8; 3] = [20, 170, 60];
const PRED: [u8; 3] = [220, 30, 30];

struct Canvas<'c> {
    img: RgbImage,
    cfg: &'c BevConfig,
}

impl Canvas<'_> {
    /// Pixel coordinates (column, row) of an ego-frame point.
    fn px(&self, x: f64, y: f64) -> (f64, f64) {
        let s = self.cfg.size_px as f64;
        (0.5 * s - y / self.cfg.metres_per_px, self.cfg.ego_row * s - x / self.cfg.metres_per_px)
    }

    fn blend(&mut self, c: u32, r: u32, color: [u8; 3], alpha: f64) {
        if c < self.img.width() && r < self.img.height() {
            let p = self.img.get_pixel_mut(c, r);
            for (channel, &target) in p.0.iter_mut().zip(&color) {
                *channel = (*channel as f64 * (1.0 - alpha) + target as f64 * alpha).round() as u8;
            }
        }
    }

    fn fill_box(&mut self, b: &Box2, color: [u8; 3], alpha: f64) {
        let (c, s) = (b.yaw.cos(), b.yaw.sin());
        let (hl, hw) = (b.length / 2.0, b.width / 2.0);
        let pts: Vec<(f64, f64)> = [(hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw)]
            .iter()
            .map(|&(u, v)| self.px(b.x + c * u - s * v, b.y + s * u + c * v))
            .collect();
        let (w, h) = (self.img.width(), self.img.height());
        let mut hits = Vec::new();
        fill_polygon(&pts, w, h, |x, y| hits.push((x, y)));
        for (x, y) in hits {
            self.blend(x, y, color, alpha);
        }
    }

    /// A line of width ~2 px by dense sampling (simple, and exact enough at these sizes).
    fn line(&mut self, a: (f64, f64), b: (f64, f64), color: [u8; 3], alpha: f64) {
        let n = ((b.0 - a.0).hypot(b.1 - a.1).ceil() as usize * 2).max(1);
        let mut last = None;
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (x, y) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
            for (dx, dy) in [(0.0, 0.0), (0.5, 0.0), (0.0, 0.5), (0.5, 0.5)] {
                let p = ((x + dx - 0.25).floor(), (y + dy - 0.25).floor());
                if p.0 < 0.0 || p.1 < 0.0 || last == Some(p) {
                    continue;
                }
                last = Some(p);
                self.blend(p.0 as u32, p.1 as u32, color, alpha);
            }
        }
    }

    fn dot(&mut self, p: (f64, f64), color: [u8; 3]) {
        for dr in -1i64..=1 {
            for dc in -1i64..=1 {
                let (c, r) = (p.0.floor() as i64 + dc, p.1.floor() as i64 + dr);
                if c >= 0 && r >= 0 {
                    self.blend(c as u32, r as u32, color, 1.0);
                }
            }
        }
    }

    fn trajectory(&mut self, points: &[[f64; 3]], color: [u8; 3], mask: Option<&[bool]>) {
        let mut prev = self.px(0.0, 0.0);
        for (k, w) in points.iter().enumerate() {
            if mask.is_some_and(|m| !m.get(k).copied().unwrap_or(false)) {
                break;
            }
            let p = self.px(w[0], w[1]);
            self.line(prev, p, color, 1.0);
            self.dot(p, color);
            prev = p;
        }
    }
}

/// The BEV plot of `case` with the ground truth (masked waypoints left out), `pred` and `extra`.
pub fn render_bev(case: &EvalCase, pred: Option<&[[f64; 3]]>, extra: &[BevTrajectory<'_>], cfg: &BevConfig) -> RgbImage {
    let n = cfg.size_px.max(16);
    let mut cv = Canvas { img: RgbImage::from_pixel(n, n, Rgb(BACKGROUND)), cfg };
    let half = n as f64 * cfg.metres_per_px;
    if cfg.grid_m > 0.0 && cfg.metres_per_px > 0.0 {
        let k = (half / cfg.grid_m).ceil() as i64 + 1;
        for i in -k..=k {
            let m = i as f64 * cfg.grid_m;
            let (a, b) = (cv.px(m, -half), cv.px(m, half));
            cv.line(a, b, GRID, 1.0);
            let (a, b) = (cv.px(-half, m), cv.px(half, m));
            cv.line(a, b, GRID, 1.0);
        }
    }
    for boxes in &case.objects {
        for b in boxes {
            cv.fill_box(b, OBJECT, 0.12);
        }
    }
    for b in &case.current_objects {
        cv.fill_box(b, OBJECT, 0.85);
    }
    let ego = Box2 { x: 1.3, y: 0.0, length: cfg.ego_size[0], width: cfg.ego_size[1], yaw: 0.0, class: "ego".into() };
    cv.fill_box(&ego, EGO, 0.9);
    cv.trajectory(&case.gt, GT, Some(&case.mask));
    for t in extra {
        cv.trajectory(t.points, t.color, None);
    }
    if let Some(p) = pred {
        cv.trajectory(p, PRED, None);
    }
    cv.img
}

/// Writes a BEV plot as PNG.
pub fn save_bev(path: &Path, img: &RgbImage) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    crate::world::writer::write_png(path, img)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trajectories_and_boxes_land_where_the_frame_says() {
        let cfg = BevConfig::default();
        let car = Box2 { x: 10.0, y: 5.0, length: 4.0, width: 2.0, yaw: 0.0, class: "vehicle.car".into() };
        let case = EvalCase {
            token: "t".into(),
            scene: 0,
            frame: 0,
            gt: (1..=6).map(|k| [2.5 * k as f64, 0.0, 0.0]).collect(),
            mask: vec![true; 6],
            objects: vec![vec![car.clone()]; 6],
            current_objects: vec![car],
            ego_status: vec![0.0; 13],
            command: 2,
            pdm: None,
        };
        let pred: Vec<[f64; 3]> = (1..=6).map(|k| [2.5 * k as f64, -2.0 * k as f64 / 6.0, 0.0]).collect();
        let img = render_bev(&case, Some(&pred), &[], &cfg);
        assert_eq!(img.dimensions(), (256, 256));
        // x = 15 m forward is 60 px above the ego row (179.2); y = 0 is the centre column
        assert_eq!(img.get_pixel(128, 119).0, GT, "ground truth straight up");
        // prediction ends 2 m to the right: 8 px right of the centre
        assert_eq!(img.get_pixel(136, 119).0, PRED);
        // the car 10 m ahead, 5 m left: column 108, row 139
        let p = img.get_pixel(108, 139).0;
        assert!(p[0] < 120 && p[2] > p[0], "car pixel {p:?}");
        // grid line at x = 5 m (row 159.2), away from everything else
        assert_eq!(img.get_pixel(20, 159).0, GRID);
        assert_eq!(img.get_pixel(20, 150).0, BACKGROUND);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bev/case.png");
        save_bev(&path, &img).unwrap();
        assert_eq!(image::open(&path).unwrap().to_rgb8(), img);
    }
}
