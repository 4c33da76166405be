//! Plane geometry for the PDM score: oriented boxes, the separating-axis test, point in polygon,
//! polylines with arc-length projection, and clipping to a strip (for the reference planner's
//! "is this object in my path" test).
//!
//! Everything is plain `f64` in the scene frame (x forward, y left, metres, yaw in radians,
//! counter-clockwise from +x). Points are `[x, y]`.

use anyhow::{bail, Result};

/// A point `[x, y]` in metres.
pub type P2 = [f64; 2];

/// Wraps an angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = 2.0 * std::f64::consts::PI;
    let mut w = (a + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI;
    if w <= -std::f64::consts::PI {
        w += two_pi;
    }
    w
}

/// Unwraps a heading sequence so consecutive values differ by less than π (numpy's `unwrap`).
pub fn unwrap_angles(angles: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(angles.len());
    for (i, &a) in angles.iter().enumerate() {
        if i == 0 {
            out.push(a);
        } else {
            let prev = out[i - 1];
            out.push(prev + wrap_angle(a - prev));
        }
    }
    out
}

/// Corners of an oriented box, in nuPlan's order: front-left, rear-left, rear-right,
/// front-right. Keeping that order matters: the front bumper is the segment corner 0 → corner 3.
pub fn box_corners(cx: f64, cy: f64, yaw: f64, length: f64, width: f64) -> [P2; 4] {
    let (s, c) = yaw.sin_cos();
    let (hl, hw) = (0.5 * length, 0.5 * width);
    let corner = |lon: f64, lat: f64| [cx + lon * c - lat * s, cy + lon * s + lat * c];
    [corner(hl, hw), corner(-hl, hw), corner(-hl, -hw), corner(hl, -hw)]
}

/// Mean of the vertices (the centroid of a box or any parallelogram).
pub fn vertex_centre(poly: &[P2]) -> P2 {
    let n = poly.len().max(1) as f64;
    let (sx, sy) = poly.iter().fold((0.0, 0.0), |(sx, sy), p| (sx + p[0], sy + p[1]));
    [sx / n, sy / n]
}

fn project_on_axis(poly: &[P2], axis: P2) -> (f64, f64) {
    poly.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
        let d = p[0] * axis[0] + p[1] * axis[1];
        (lo.min(d), hi.max(d))
    })
}

fn separated_along_edges_of(a: &[P2], b: &[P2]) -> bool {
    let n = a.len();
    (0..n).any(|i| {
        let p = a[i];
        let q = a[(i + 1) % n];
        let axis = [-(q[1] - p[1]), q[0] - p[0]];
        if axis[0] == 0.0 && axis[1] == 0.0 {
            return false;
        }
        let (alo, ahi) = project_on_axis(a, axis);
        let (blo, bhi) = project_on_axis(b, axis);
        ahi < blo || bhi < alo
    })
}

/// Separating-axis test for two convex polygons (either winding; a 2-point "polygon" is a
/// segment). Touching counts as intersecting, as in shapely's `intersects`.
pub fn convex_intersect(a: &[P2], b: &[P2]) -> bool {
    !(separated_along_edges_of(a, b) || separated_along_edges_of(b, a))
}

fn point_segment_distance(p: P2, a: P2, b: P2) -> f64 {
    let d = [b[0] - a[0], b[1] - a[1]];
    let len2 = d[0] * d[0] + d[1] * d[1];
    let t = if len2 > 0.0 { (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0) } else { 0.0 };
    (p[0] - a[0] - t * d[0]).hypot(p[1] - a[1] - t * d[1])
}

/// Distance between two convex polygons (0 when they intersect), like shapely's `distance`.
pub fn convex_distance(a: &[P2], b: &[P2]) -> f64 {
    if convex_intersect(a, b) {
        return 0.0;
    }
    let one_way = |p: &[P2], q: &[P2]| {
        p.iter()
            .flat_map(|&v| (0..q.len()).map(move |i| point_segment_distance(v, q[i], q[(i + 1) % q.len()])))
            .fold(f64::INFINITY, f64::min)
    };
    one_way(a, b).min(one_way(b, a))
}

/// Even–odd ray-casting test; works for any simple polygon (convex or not). Points exactly on
/// the boundary may land on either side, which does not matter for scoring.
pub fn point_in_polygon(pt: P2, poly: &[P2]) -> bool {
    let n = poly.len();
    let mut inside = false;
    let mut j = n - 1;
    for i in 0..n {
        let (pi, pj) = (poly[i], poly[j]);
        if (pi[1] > pt[1]) != (pj[1] > pt[1]) {
            let x_cross = pi[0] + (pt[1] - pi[1]) * (pj[0] - pi[0]) / (pj[1] - pi[1]);
            if pt[0] < x_cross {
                inside = !inside;
            }
        }
        j = i;
    }
    inside
}

/// Angle in radians (in [0, π]) between the heading `yaw` at `from` and the direction from
/// `from` to `to` (nuPlan's `is_agent_ahead` / `is_agent_behind` use this with 30° / 150°).
pub fn relative_angle(from: P2, yaw: f64, to: P2) -> f64 {
    let d = [to[0] - from[0], to[1] - from[1]];
    let norm = d[0].hypot(d[1]);
    if norm < 1e-9 {
        return 0.0; // coincident centres: treat as "ahead", the conservative choice for TTC
    }
    let cos = (d[0] * yaw.cos() + d[1] * yaw.sin()) / norm;
    cos.clamp(-1.0, 1.0).acos()
}

/// A polyline with cumulative arc length; used for the route centre line and the reference
/// planner's (laterally offset) paths.
#[derive(Debug, Clone)]
pub struct Polyline {
    pts: Vec<P2>,
    /// Arc length at each vertex (`cum[0] = 0`).
    cum: Vec<f64>,
    /// Heading of each segment, unwrapped along the line.
    seg_heading: Vec<f64>,
}

impl Polyline {
    /// Builds a polyline, dropping repeated vertices (closer than 1 mm). Needs ≥ 2 distinct points.
    pub fn new(points: &[P2]) -> Result<Self> {
        let mut pts: Vec<P2> = Vec::with_capacity(points.len());
        for &p in points {
            if !(p[0].is_finite() && p[1].is_finite()) {
                bail!("polyline point {p:?} is not finite");
            }
            match pts.last() {
                Some(l) if (p[0] - l[0]).hypot(p[1] - l[1]) < 1e-3 => {}
                _ => pts.push(p),
            }
        }
        if pts.len() < 2 {
            bail!("polyline needs at least 2 distinct points, got {}", pts.len());
        }
        let mut cum = vec![0.0];
        let mut seg_heading = Vec::with_capacity(pts.len() - 1);
        for w in pts.windows(2) {
            let (dx, dy) = (w[1][0] - w[0][0], w[1][1] - w[0][1]);
            cum.push(cum.last().copied().unwrap_or(0.0) + dx.hypot(dy));
            seg_heading.push(dy.atan2(dx));
        }
        let seg_heading = unwrap_angles(&seg_heading);
        Ok(Self { pts, cum, seg_heading })
    }

    /// Total arc length in metres.
    pub fn length(&self) -> f64 {
        *self.cum.last().unwrap_or(&0.0)
    }

    /// Projects `pt` onto the line: returns (arc length of the nearest point, signed lateral
    /// offset, left positive). With `clamp`, the arc length stays in [0, length] like shapely's
    /// `project` (used for EP); without, the first and last segments are extended (used to put
    /// object corners into path coordinates near the ends).
    pub fn project(&self, pt: P2, clamp: bool) -> (f64, f64) {
        let nseg = self.pts.len() - 1;
        let mut best = (f64::INFINITY, 0.0, 0.0); // (distance², s, lateral)
        for i in 0..nseg {
            let (a, b) = (self.pts[i], self.pts[i + 1]);
            let d = [b[0] - a[0], b[1] - a[1]];
            let len = self.cum[i + 1] - self.cum[i];
            let rel = [pt[0] - a[0], pt[1] - a[1]];
            let mut t = (rel[0] * d[0] + rel[1] * d[1]) / (len * len);
            let lo = if !clamp && i == 0 { f64::NEG_INFINITY } else { 0.0 };
            let hi = if !clamp && i == nseg - 1 { f64::INFINITY } else { 1.0 };
            t = t.clamp(lo, hi);
            let q = [a[0] + t * d[0], a[1] + t * d[1]];
            let dist2 = (pt[0] - q[0]).powi(2) + (pt[1] - q[1]).powi(2);
            if dist2 < best.0 {
                let lateral = (d[0] * rel[1] - d[1] * rel[0]) / len;
                best = (dist2, self.cum[i] + t * len, lateral);
            }
        }
        (best.1, best.2)
    }

    /// Point and heading at arc length `s`: linear along the segment, with that segment's
    /// heading (exact on sparse lines with long straight pieces; on the dense centre lines of
    /// real maps the heading steps at vertices are tiny). Beyond the ends the first/last
    /// segment is extended in a straight line.
    pub fn pose_at(&self, s: f64) -> [f64; 3] {
        let n = self.pts.len();
        let i = match self.cum.iter().position(|&c| c > s) {
            Some(0) => 0,
            Some(k) => k - 1,
            None => n - 2,
        }
        .min(n - 2);
        let len = self.cum[i + 1] - self.cum[i];
        let t = (s - self.cum[i]) / len;
        let (a, b) = (self.pts[i], self.pts[i + 1]);
        let x = a[0] + t * (b[0] - a[0]);
        let y = a[1] + t * (b[1] - a[1]);
        let h = self.seg_heading[i];
        [x, y, h]
    }

    /// The parallel line `offset` metres to the left (vertices moved along the bisector normals,
    /// mitred, so straight pieces stay exactly `offset` away).
    pub fn offset(&self, offset: f64) -> Result<Polyline> {
        if offset == 0.0 {
            return Ok(self.clone());
        }
        let n = self.pts.len();
        let pts: Vec<P2> = (0..n)
            .map(|i| {
                let h_prev = self.seg_heading[i.saturating_sub(1).min(n - 2)];
                let h_next = self.seg_heading[i.min(n - 2)];
                let h = 0.5 * (h_prev + h_next);
                // mitre: the bisector normal must be longer to keep both sides at `offset`
                let miter = 1.0 / (0.5 * (h_next - h_prev)).cos().max(0.5);
                let p = self.pts[i];
                [p[0] - offset * miter * h.sin(), p[1] + offset * miter * h.cos()]
            })
            .collect();
        Polyline::new(&pts)
    }

    /// Pose at arc length `s` shifted `offset` metres to the left of the line (normal to the
    /// interpolated heading).
    pub fn offset_pose_at(&self, s: f64, offset: f64) -> [f64; 3] {
        let [x, y, h] = self.pose_at(s);
        [x - offset * h.sin(), y + offset * h.cos(), h]
    }
}

/// Clips the polygon `poly_sd` (vertices in path coordinates `[s, d]`) to the strip
/// |d| ≤ `half_width` and returns the (smallest, largest) s of what is left, or `None` if
/// nothing is (Sutherland–Hodgman against the two half-planes).
pub fn s_range_in_strip(poly_sd: &[P2], half_width: f64) -> Option<(f64, f64)> {
    let clip = |poly: Vec<P2>, sign: f64| -> Vec<P2> {
        // keep sign·d ≤ half_width
        let inside = |p: &P2| sign * p[1] <= half_width;
        let mut out = Vec::with_capacity(poly.len() + 2);
        for i in 0..poly.len() {
            let (cur, nxt) = (poly[i], poly[(i + 1) % poly.len()]);
            let (ci, ni) = (inside(&cur), inside(&nxt));
            if ci {
                out.push(cur);
            }
            if ci != ni {
                let target = sign * half_width;
                let t = (target - cur[1]) / (nxt[1] - cur[1]);
                out.push([cur[0] + t * (nxt[0] - cur[0]), target]);
            }
        }
        out
    };
    let clipped = clip(clip(poly_sd.to_vec(), 1.0), -1.0);
    let lo = clipped.iter().map(|p| p[0]).reduce(f64::min)?;
    let hi = clipped.iter().map(|p| p[0]).reduce(f64::max)?;
    Some((lo, hi))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sat_detects_overlap_and_separation() {
        let a = box_corners(0.0, 0.0, 0.0, 4.0, 2.0);
        let touching = box_corners(4.0, 0.0, 0.0, 4.0, 2.0);
        let apart = box_corners(4.1, 0.0, 0.0, 4.0, 2.0);
        let rotated = box_corners(3.0, 0.0, std::f64::consts::FRAC_PI_4, 2.0, 2.0);
        assert!(convex_intersect(&a, &touching));
        assert!(!convex_intersect(&a, &apart));
        assert!(convex_intersect(&a, &rotated));
        // a diagonal box beyond a square's corner: the axis-aligned extents overlap, only the
        // diagonal box's own axis separates them
        let square = box_corners(0.0, 0.0, 0.0, 4.0, 4.0);
        let diag = box_corners(3.5, 3.5, std::f64::consts::FRAC_PI_4, 4.0, 0.5);
        assert!(!convex_intersect(&square, &diag));
        let diag_closer = box_corners(3.3, 3.3, std::f64::consts::FRAC_PI_4, 4.0, 0.5);
        assert!(convex_intersect(&square, &diag_closer));
        // a segment (front bumper) against a box
        assert!(convex_intersect(&[[1.0, -3.0], [1.0, 3.0]], &a));
        assert!(!convex_intersect(&[[2.5, -3.0], [2.5, 3.0]], &a));
    }

    #[test]
    fn corner_order_is_fl_rl_rr_fr() {
        let c = box_corners(1.0, 0.0, 0.0, 4.0, 2.0);
        assert_eq!(c, [[3.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [3.0, -1.0]]);
    }

    #[test]
    fn point_in_nonconvex_polygon() {
        let l_shape = [[0.0, 0.0], [4.0, 0.0], [4.0, 1.0], [1.0, 1.0], [1.0, 4.0], [0.0, 4.0]];
        assert!(point_in_polygon([0.5, 3.0], &l_shape));
        assert!(point_in_polygon([3.0, 0.5], &l_shape));
        assert!(!point_in_polygon([3.0, 3.0], &l_shape));
    }

    #[test]
    fn polyline_projection_and_offsets() {
        let line = Polyline::new(&[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]).unwrap();
        assert!((line.length() - 20.0).abs() < 1e-12);
        let (s, d) = line.project([5.0, 1.0], true);
        assert!((s - 5.0).abs() < 1e-12 && (d - 1.0).abs() < 1e-12);
        let (s, d) = line.project([11.0, 5.0], true);
        assert!((s - 15.0).abs() < 1e-12 && (d + 1.0).abs() < 1e-12);
        assert_eq!(line.project([-3.0, 0.0], true).0, 0.0);
        assert!((line.project([-3.0, 0.0], false).0 + 3.0).abs() < 1e-12);
        let p = line.offset_pose_at(5.0, 1.0);
        assert!((p[0] - 5.0).abs() < 1e-12 && (p[1] - 1.0).abs() < 1e-12);
        assert!((line.pose_at(10.5)[2] - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert_eq!(line.pose_at(9.5)[2], 0.0);
        assert!(Polyline::new(&[[0.0, 0.0], [0.0, 0.0]]).is_err());
    }

    #[test]
    fn strip_clipping() {
        // a box spanning s ∈ [10, 14], d ∈ [0.5, 2.5]: inside a half-width 1.0 strip from s = 10
        let b = [[14.0, 2.5], [10.0, 2.5], [10.0, 0.5], [14.0, 0.5]];
        assert_eq!(s_range_in_strip(&b, 1.0), Some((10.0, 14.0)));
        assert_eq!(s_range_in_strip(&b, 0.4), None);
        // a diamond touching the strip only at its lower tip region
        let diamond = [[12.0, 0.0], [14.0, 2.0], [12.0, 4.0], [10.0, 2.0]];
        let (lo, hi) = s_range_in_strip(&diamond, 1.0).unwrap();
        assert!((lo - 11.0).abs() < 1e-12 && (hi - 13.0).abs() < 1e-12);
    }

    #[test]
    fn polygon_distance_and_offset_lines() {
        let a = box_corners(0.0, 0.0, 0.0, 4.0, 2.0);
        assert!((convex_distance(&a, &box_corners(7.0, 0.0, 0.0, 4.0, 2.0)) - 3.0).abs() < 1e-12);
        assert_eq!(convex_distance(&a, &box_corners(1.0, 0.5, 0.3, 4.0, 2.0)), 0.0);
        // an L-shaped line offset to the left by 1: the inner corner moves to (9, 1)
        let line = Polyline::new(&[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]).unwrap();
        let left = line.offset(1.0).unwrap();
        let (s, d) = line.project(left.pose_at(5.0)[..2].try_into().unwrap(), true);
        assert!((d - 1.0).abs() < 1e-12 && (s - 5.0).abs() < 1e-12);
        assert!((left.length() - 18.0).abs() < 1e-9);
        let right = line.offset(-1.0).unwrap();
        assert!((right.length() - 22.0).abs() < 1e-9);
    }

    #[test]
    fn angles() {
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        let u = unwrap_angles(&[3.0, -3.0, 3.1]);
        assert!((u[1] - (2.0 * std::f64::consts::PI - 3.0)).abs() < 1e-12);
        assert!(relative_angle([0.0, 0.0], 0.0, [-5.0, 0.1]) > 150f64.to_radians());
        assert!(relative_angle([0.0, 0.0], 0.0, [5.0, 1.0]) < 30f64.to_radians());
    }
}
