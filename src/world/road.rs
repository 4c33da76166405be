//! Road primitives: a constant-curvature strip (straight or circular arc) with closed-form pose
//! evaluation and point projection, and the lane layout shared by all strips of a scene.
//!
//! A strip is parameterised by its local arc length `u ∈ [0, length]` along the reference line
//! (the road centre) and the signed lateral offset `d` (left positive). Closed forms keep both the
//! simulation (agents live in (s, d)) and per-pixel ground rendering cheap.

use super::geom::{wrap_angle, Pose2};

/// A straight (curvature 0) or circular-arc piece of reference line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Strip {
    /// Reference-line pose at `u = 0`.
    pub start: Pose2,
    /// Arc length (metres).
    pub length: f64,
    /// Signed curvature 1/R (positive turns left).
    pub curvature: f64,
}

const STRAIGHT_EPS: f64 = 1e-9;

impl Strip {
    /// Reference-line pose at local arc length `u` (extrapolates the same curve outside the range).
    pub fn pose_at(&self, u: f64) -> Pose2 {
        let p = self.start;
        let k = self.curvature;
        if k.abs() < STRAIGHT_EPS {
            let (c, s) = p.forward();
            return Pose2::new(p.x + c * u, p.y + s * u, p.yaw);
        }
        let yaw = p.yaw + k * u;
        Pose2::new(p.x + (yaw.sin() - p.yaw.sin()) / k, p.y - (yaw.cos() - p.yaw.cos()) / k, yaw)
    }

    /// Pose at the end of the strip.
    pub fn end(&self) -> Pose2 {
        self.pose_at(self.length)
    }

    /// Point at arc length `u` and lateral offset `d` (left positive).
    pub fn point_at(&self, u: f64, d: f64) -> (f64, f64) {
        let p = self.pose_at(u);
        let (lx, ly) = p.left();
        (p.x + lx * d, p.y + ly * d)
    }

    /// Projects a point onto the reference line: returns `(u, d)`; `u` may fall outside
    /// `[0, length]` (the caller decides whether the point belongs to this strip).
    pub fn project(&self, x: f64, y: f64) -> (f64, f64) {
        let k = self.curvature;
        if k.abs() < STRAIGHT_EPS {
            return self.start.to_local(x, y);
        }
        let r = 1.0 / k;
        let (lx, ly) = self.start.left();
        let (cx, cy) = (self.start.x + lx * r, self.start.y + ly * r);
        let (rx, ry) = (x - cx, y - cy);
        let dist = (rx * rx + ry * ry).sqrt();
        let phi = ry.atan2(rx);
        let phi0 = (self.start.y - cy).atan2(self.start.x - cx);
        let u = wrap_angle(phi - phi0) / k;
        let d = r - k.signum() * dist;
        (u, d)
    }

    /// Axis-aligned bounding box `[min_x, min_y, max_x, max_y]` of the strip widened by `half_width`.
    pub fn aabb(&self, half_width: f64) -> [f64; 4] {
        let mut b = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
        let n = ((self.length / 2.0).ceil() as usize).max(1);
        for i in 0..=n {
            let u = self.length * i as f64 / n as f64;
            for d in [-half_width, half_width] {
                let (x, y) = self.point_at(u, d);
                b = [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)];
            }
        }
        b
    }

    /// Polyline of the curve at lateral offset `d`, sampled about every `step` metres.
    pub fn polyline(&self, d: f64, step: f64) -> Vec<[f64; 2]> {
        let n = ((self.length / step).ceil() as usize).max(1);
        (0..=n)
            .map(|i| {
                let (x, y) = self.point_at(self.length * i as f64 / n as f64, d);
                [x, y]
            })
            .collect()
    }

    /// Closed polygon (counter-clockwise) of the band `d_right ≤ d ≤ d_left`.
    pub fn band_polygon(&self, d_right: f64, d_left: f64, step: f64) -> Vec<[f64; 2]> {
        let mut poly = self.polyline(d_right, step);
        let mut left = self.polyline(d_left, step);
        left.reverse();
        poly.extend(left);
        poly
    }

    /// Translates the strip.
    pub fn translate(&mut self, dx: f64, dy: f64) {
        self.start.x += dx;
        self.start.y += dy;
    }
}

/// Lanes of a road, numbered from the left edge: lane 0 is leftmost. With right-hand traffic the
/// `n_oncoming` leftmost lanes carry oncoming traffic (direction −1 along the reference line).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LaneLayout {
    /// Total number of lanes (2–3).
    pub n_lanes: usize,
    /// Number of oncoming lanes (0 or 1).
    pub n_oncoming: usize,
    /// Lane width (metres, 3.5–4).
    pub lane_width: f64,
}

impl LaneLayout {
    /// Half of the paved width.
    pub fn half_width(&self) -> f64 {
        self.n_lanes as f64 * self.lane_width / 2.0
    }

    /// Lateral offset of the centre of lane `i`.
    pub fn center(&self, i: usize) -> f64 {
        self.half_width() - (i as f64 + 0.5) * self.lane_width
    }

    /// +1 for lanes in the reference direction, −1 for oncoming lanes.
    pub fn direction(&self, i: usize) -> f64 {
        if i < self.n_oncoming {
            -1.0
        } else {
            1.0
        }
    }

    /// Lanes in the reference (ego) direction.
    pub fn forward_lanes(&self) -> std::ops::Range<usize> {
        self.n_oncoming..self.n_lanes
    }

    /// The lane whose band contains lateral offset `d` (clamped to the road).
    pub fn lane_of(&self, d: f64) -> usize {
        let i = ((self.half_width() - d) / self.lane_width).floor();
        (i.max(0.0) as usize).min(self.n_lanes - 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arc_pose_and_projection_agree() {
        for k in [0.0, 0.02, -0.05] {
            let s = Strip { start: Pose2::new(5.0, -3.0, 0.4), length: 30.0, curvature: k };
            for (u, d) in [(0.0, 0.0), (10.0, 2.5), (25.0, -3.0)] {
                let (x, y) = s.point_at(u, d);
                let (u2, d2) = s.project(x, y);
                assert!((u - u2).abs() < 1e-9 && (d - d2).abs() < 1e-9, "k={k} u={u} d={d} -> {u2} {d2}");
            }
            let e = s.end();
            assert!((e.yaw - (0.4 + k * 30.0)).abs() < 1e-12);
        }
    }

    #[test]
    fn arc_length_is_metric() {
        let s = Strip { start: Pose2::new(0.0, 0.0, 0.0), length: 20.0, curvature: 1.0 / 15.0 };
        let mut len = 0.0;
        let n = 2000;
        for i in 0..n {
            let a = s.pose_at(20.0 * i as f64 / n as f64);
            let b = s.pose_at(20.0 * (i + 1) as f64 / n as f64);
            len += ((b.x - a.x).powi(2) + (b.y - a.y).powi(2)).sqrt();
        }
        assert!((len - 20.0).abs() < 1e-6);
    }

    #[test]
    fn lanes() {
        let l = LaneLayout { n_lanes: 3, n_oncoming: 1, lane_width: 3.5 };
        assert_eq!(l.lane_of(l.center(0)), 0);
        assert_eq!(l.lane_of(l.center(2)), 2);
        assert_eq!(l.direction(0), -1.0);
        assert_eq!(l.forward_lanes(), 1..3);
    }
}
