//! Ground and sky shading by inverse projection: every pixel below the horizon is intersected
//! with the flat ground plane, the world point is classified (road strip, junction, sidewalk,
//! verge) and shaded with lane markings, crossings, texture noise and distance fog.
//!
//! Markings are anti-aliased analytically: each pixel's footprint on the ground (lateral
//! `Z / fx`, longitudinal `Z² / (fy · h)`) is box-filtered against the marking intervals, which
//! keeps distant dashes from shimmering.

use super::geom::hash_noise;
use super::map::RoadMap;
use super::road::{LaneLayout, Strip};
use super::style::{Rgb, Style};

/// A paved region with its marking rules.
#[derive(Debug, Clone)]
struct Region {
    strip: Strip,
    half_width: f64,
    markings: bool,
    /// Route arc length at `u = 0` (phase of the dashes).
    s0: f64,
    /// Crossings on this region: (centre u, half depth).
    crosswalks: Vec<(f64, f64)>,
    /// AABB including the sidewalk.
    aabb: [f64; 4],
}

/// The ground model of one scene (built once, queried per pixel).
#[derive(Debug, Clone)]
pub struct Ground {
    regions: Vec<Region>,
    layout: LaneLayout,
    sidewalk: f64,
}

/// Per-pixel ground footprint and view heading, needed for anti-aliasing.
#[derive(Debug, Clone, Copy)]
pub struct Footprint {
    /// Ground size of the pixel across the view direction (m).
    pub lateral: f64,
    /// Ground size of the pixel along the view direction (m).
    pub longitudinal: f64,
    /// Camera heading (rad).
    pub cam_yaw: f64,
}

impl Ground {
    /// Builds the regions of a map: junction squares first (plain asphalt wins where they
    /// overlap the pieces through them), then route pieces, then stubs.
    pub fn new(map: &RoadMap) -> Self {
        let hw = map.layout.half_width();
        let pad = map.sidewalk + 1.0;
        let mut regions = Vec::new();
        for j in &map.junctions {
            let strip = j.as_strip();
            regions.push(Region { strip, half_width: j.size / 2.0, markings: false, s0: 0.0, crosswalks: vec![], aabb: strip.aabb(j.size / 2.0 + pad) });
        }
        for p in &map.pieces {
            let is_junction = matches!(p.kind, super::map::PieceKind::Junction(_));
            let crosswalks = map
                .crosswalks
                .iter()
                .filter(|c| c.s >= p.s0 - c.half_depth && c.s <= p.s0 + p.strip.length + c.half_depth)
                .map(|c| (c.s - p.s0, c.half_depth))
                .collect();
            regions.push(Region { strip: p.strip, half_width: hw, markings: !is_junction, s0: p.s0, crosswalks, aabb: p.strip.aabb(hw + pad) });
        }
        for s in &map.stubs {
            regions.push(Region { strip: *s, half_width: hw, markings: true, s0: 0.0, crosswalks: vec![], aabb: s.aabb(hw + pad) });
        }
        Ground { regions, layout: map.layout, sidewalk: map.sidewalk }
    }

    /// Indices of regions whose box intersects `[min_x, min_y, max_x, max_y]`.
    pub fn candidates(&self, b: [f64; 4], out: &mut Vec<usize>) {
        out.clear();
        out.extend((0..self.regions.len()).filter(|&i| self.intersects(i, b)));
    }

    /// Whether region `i`'s box intersects `b`.
    pub fn intersects(&self, i: usize, b: [f64; 4]) -> bool {
        let a = self.regions[i].aabb;
        a[0] <= b[2] && a[2] >= b[0] && a[1] <= b[3] && a[3] >= b[1]
    }

    /// Colour of the ground at world `(x, y)` given candidate regions.
    pub fn shade(&self, cands: &[usize], x: f64, y: f64, fp: Footprint, style: &Style) -> Rgb {
        let mut outside = f64::MAX;
        for &i in cands {
            let r = &self.regions[i];
            let (u, d) = r.strip.project(x, y);
            let du = if u < 0.0 { -u } else if u > r.strip.length { u - r.strip.length } else { 0.0 };
            let dd = d.abs() - r.half_width;
            if du == 0.0 && dd <= 0.0 {
                return self.road(r, (u, d), (x, y), fp, style);
            }
            let out = if du > 0.0 { du.hypot(dd.max(0.0)) } else { dd };
            outside = outside.min(out);
        }
        let fmax = fp.lateral.max(fp.longitudinal);
        if outside < self.sidewalk {
            // Concrete slabs: a faint 1.5 m grid plus grain.
            let g = (hash_noise((x / 1.5).floor() as i64, (y / 1.5).floor() as i64, style.salt) - 0.5) * 0.08;
            let grain = (hash_noise((x / 0.3).floor() as i64, (y / 0.3).floor() as i64, style.salt ^ 7) - 0.5) * 0.1 * attenuate(0.3, fmax);
            let k = (1.0 + g + grain) as f32;
            // A darker kerb line where the sidewalk meets the road.
            let kerb = if outside < 0.2 { 0.75 } else { 1.0 };
            return style.sidewalk.map(|c| c * k * kerb);
        }
        let patch = value_noise(x / 9.0, y / 9.0, style.salt ^ 11) as f32;
        let base = mix(style.verge, style.verge2, patch);
        let grain = (value_noise(x / 0.5, y / 0.5, style.salt ^ 13) - 0.5) * 0.3 * attenuate(0.5, fmax);
        let k = (1.0 + grain) as f32;
        base.map(|c| c * k)
    }

    fn road(&self, r: &Region, (u, d): (f64, f64), (x, y): (f64, f64), fp: Footprint, style: &Style) -> Rgb {
        let heading = r.strip.start.yaw + r.strip.curvature * u;
        let phi = heading - fp.cam_yaw;
        let (c, s) = (phi.cos().abs(), phi.sin().abs());
        let f_d = (fp.lateral * c + fp.longitudinal * s).max(1e-3);
        let f_s = (fp.longitudinal * c + fp.lateral * s).max(1e-3);
        let fmax = fp.lateral.max(fp.longitudinal);
        let patch = (value_noise(x / 6.0, y / 6.0, style.salt ^ 3) - 0.5) * 0.12;
        let grain = (value_noise(x / 0.35, y / 0.35, style.salt ^ 5) - 0.5) * 0.14 * attenuate(0.35, fmax);
        let k = (1.0 + patch + grain) as f32;
        let mut col = style.asphalt.map(|v| v * k);
        if !r.markings {
            return col;
        }
        let l = &self.layout;
        let hw = r.half_width;
        let (mut white, mut yellow) = (0.0f64, 0.0f64);
        for kb in 0..=l.n_lanes {
            let dk = hw - kb as f64 * l.lane_width;
            if kb == 0 || kb == l.n_lanes {
                let c0 = if kb == 0 { dk - 0.3 } else { dk + 0.3 };
                white = white.max(interval_cov(d, f_d, c0, 0.15));
            } else if kb == l.n_oncoming {
                yellow = yellow.max(interval_cov(d, f_d, dk - 0.15, 0.12)).max(interval_cov(d, f_d, dk + 0.15, 0.12));
            } else {
                let lat = interval_cov(d, f_d, dk, 0.15);
                if lat > 0.0 {
                    white = white.max(lat * periodic_cov(r.s0 + u, f_s, 9.0, 3.0));
                }
            }
        }
        for &(uc, hd) in &r.crosswalks {
            let along = interval_cov(u, f_s, uc, 2.0 * hd);
            if along > 0.0 && d.abs() < hw - 0.4 {
                white = white.max(along * periodic_cov(d + hw, f_d, 1.0, 0.5));
            }
        }
        col = mix(col, style.yellow, yellow as f32);
        mix(col, style.white, white as f32)
    }
}

/// Fraction of the pixel interval `[x − f/2, x + f/2]` covered by `[c − w/2, c + w/2]`.
fn interval_cov(x: f64, f: f64, c: f64, w: f64) -> f64 {
    let lo = (x - f / 2.0).max(c - w / 2.0);
    let hi = (x + f / 2.0).min(c + w / 2.0);
    ((hi - lo) / f).clamp(0.0, 1.0)
}

/// Fraction of `[x − f/2, x + f/2]` covered by a pattern that is on for `on` of every `period`.
fn periodic_cov(x: f64, f: f64, period: f64, on: f64) -> f64 {
    let big = |t: f64| (t / period).floor() * on + (t.rem_euclid(period)).min(on);
    ((big(x + f / 2.0) - big(x - f / 2.0)) / f).clamp(0.0, 1.0)
}

/// Texture contrast left at footprint `f` for a feature of size `cell`.
fn attenuate(cell: f64, f: f64) -> f64 {
    (cell / f.max(1e-6)).min(1.0)
}

/// Bilinear value noise in [0, 1).
fn value_noise(x: f64, y: f64, salt: u64) -> f64 {
    let (ix, iy) = (x.floor(), y.floor());
    let (fx, fy) = (x - ix, y - iy);
    let (ix, iy) = (ix as i64, iy as i64);
    let h = |a: i64, b: i64| hash_noise(a, b, salt);
    let top = h(ix, iy) * (1.0 - fx) + h(ix + 1, iy) * fx;
    let bot = h(ix, iy + 1) * (1.0 - fx) + h(ix + 1, iy + 1) * fx;
    top * (1.0 - fy) + bot * fy
}

/// Linear blend of two colours.
pub fn mix(a: Rgb, b: Rgb, t: f32) -> Rgb {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coverage_helpers() {
        assert!((interval_cov(0.0, 0.1, 0.0, 1.0) - 1.0).abs() < 1e-9);
        assert!((interval_cov(0.0, 2.0, 0.0, 1.0) - 0.5).abs() < 1e-12);
        assert_eq!(interval_cov(5.0, 0.1, 0.0, 1.0), 0.0);
        // A footprint of many periods sees the duty cycle.
        assert!((periodic_cov(3.3, 900.0, 9.0, 3.0) - 1.0 / 3.0).abs() < 1e-3);
        assert!((periodic_cov(1.0, 0.01, 9.0, 3.0) - 1.0).abs() < 1e-9);
        assert!(periodic_cov(5.0, 0.01, 9.0, 3.0).abs() < 1e-9);
    }
}
