//! The road graph of one scene: the ego's route as a chain of straight, arc (R 15–200 m) and
//! intersection pieces, side-road stubs at intersections, pedestrian crossings, and the queries
//! the simulation and renderer need (pose at route arc length `s`, projection, junction lookup).
//!
//! The route is one continuous reference line; intersections are square junction areas that the
//! route crosses straight or as a quarter-circle turn, with stubs on the sides not taken. The
//! route's heading stays within ±90° of its initial heading, so x (in the route's initial frame)
//! never decreases and the road cannot cross itself.

use super::geom::Pose2;
use super::road::{LaneLayout, Strip};
use rand::Rng;
use std::f64::consts::FRAC_PI_2;

/// What a route piece is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PieceKind {
    /// A straight piece.
    Straight,
    /// A circular arc.
    Arc,
    /// The path through an intersection (index into `RoadMap::junctions`).
    Junction(usize),
}

/// The manoeuvre the route makes at an intersection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Turn {
    /// Crosses straight.
    Straight,
    /// Turns left by 90°.
    Left,
    /// Turns right by 90°.
    Right,
}

/// One piece of the route; `s0` is the route arc length at its start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Piece {
    /// Straight, arc or junction path.
    pub kind: PieceKind,
    /// Geometry.
    pub strip: Strip,
    /// Route arc length at the start of the piece.
    pub s0: f64,
}

/// A square intersection area: local frame origin at the entry-edge midpoint, x along the entry
/// heading; it spans x ∈ [0, size], |y| ≤ size / 2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Junction {
    /// Entry-edge midpoint and entry heading.
    pub entry: Pose2,
    /// Side length (metres).
    pub size: f64,
    /// Route arc length where the route enters / leaves the square.
    pub s_in: f64,
    /// Route arc length where the route leaves the square.
    pub s_out: f64,
    /// The route's manoeuvre.
    pub turn: Turn,
}

impl Junction {
    /// The square as a straight strip of half-width `size / 2` (for rendering and polygons).
    pub fn as_strip(&self) -> Strip {
        Strip { start: self.entry, length: self.size, curvature: 0.0 }
    }
}

/// A pedestrian crossing across the route at arc length `s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crosswalk {
    /// Route arc length of the crossing's centre line.
    pub s: f64,
    /// Half of its extent along the road (metres).
    pub half_depth: f64,
}

/// The full map of one scene.
#[derive(Debug, Clone, PartialEq)]
pub struct RoadMap {
    /// Lane layout, shared by every road of the scene.
    pub layout: LaneLayout,
    /// Route pieces in order; `pieces[i+1].s0 = pieces[i].s0 + pieces[i].strip.length`.
    pub pieces: Vec<Piece>,
    /// Intersections along the route.
    pub junctions: Vec<Junction>,
    /// Side-road stubs (start at a junction edge, lead away from it).
    pub stubs: Vec<Strip>,
    /// Pedestrian crossings across the route.
    pub crosswalks: Vec<Crosswalk>,
    /// Width of the sidewalk beyond each road edge (metres).
    pub sidewalk: f64,
}

impl RoadMap {
    /// Total route length.
    pub fn length(&self) -> f64 {
        self.pieces.last().map(|p| p.s0 + p.strip.length).unwrap_or(0.0)
    }

    /// Index of the piece containing route arc length `s` (clamped to the route).
    pub fn piece_index(&self, s: f64) -> usize {
        match self.pieces.binary_search_by(|p| p.s0.partial_cmp(&s).unwrap_or(std::cmp::Ordering::Less)) {
            Ok(i) => i,
            Err(0) => 0,
            Err(i) => i - 1,
        }
    }

    /// Reference-line pose at route arc length `s` (extrapolated beyond the ends).
    pub fn pose_at(&self, s: f64) -> Pose2 {
        let p = &self.pieces[self.piece_index(s)];
        p.strip.pose_at(s - p.s0)
    }

    /// Signed curvature of the reference line at `s`.
    pub fn curvature_at(&self, s: f64) -> f64 {
        self.pieces[self.piece_index(s)].strip.curvature
    }

    /// World point at route arc length `s` and lateral offset `d`.
    pub fn point_at(&self, s: f64, d: f64) -> (f64, f64) {
        let p = &self.pieces[self.piece_index(s)];
        p.strip.point_at(s - p.s0, d)
    }

    /// Projects a world point onto the route near `s_hint` (searching pieces overlapping
    /// `[s_hint − 15, s_hint + 25]`): returns `(s, d)`.
    pub fn project(&self, x: f64, y: f64, s_hint: f64) -> (f64, f64) {
        let (lo, hi) = (self.piece_index(s_hint - 15.0), self.piece_index(s_hint + 25.0));
        let last = self.pieces.len() - 1;
        let mut best: Option<(f64, f64, f64)> = None;
        for i in lo..=hi {
            let p = &self.pieces[i];
            let (u, d) = p.strip.project(x, y);
            // Clamp inside the piece, except at the route ends where extrapolation is valid.
            let u_min = if i == 0 { f64::MIN } else { 0.0 };
            let u_max = if i == last { f64::MAX } else { p.strip.length };
            let uc = u.clamp(u_min, u_max);
            let err = (u - uc).abs() + d.abs() * 1e-3;
            if best.is_none_or(|b| err < b.2) {
                best = Some((p.s0 + uc, d, err));
            }
        }
        let (s, d, _) = best.expect("route has at least one piece");
        (s, d)
    }

    /// The junction the route is inside at `s`, if any.
    pub fn junction_at(&self, s: f64) -> Option<&Junction> {
        self.junctions.iter().find(|j| s >= j.s_in && s <= j.s_out)
    }

    /// The first junction whose exit lies after `s`.
    pub fn next_junction(&self, s: f64) -> Option<&Junction> {
        self.junctions.iter().find(|j| j.s_out > s)
    }

    /// Translates the whole map.
    pub fn translate(&mut self, dx: f64, dy: f64) {
        for p in &mut self.pieces {
            p.strip.translate(dx, dy);
        }
        for j in &mut self.junctions {
            j.entry.x += dx;
            j.entry.y += dy;
        }
        for s in &mut self.stubs {
            s.translate(dx, dy);
        }
    }

    /// Bounding box `[min_x, min_y, max_x, max_y]` of all paved surfaces plus sidewalks.
    pub fn aabb(&self) -> [f64; 4] {
        let hw = self.layout.half_width() + self.sidewalk;
        let mut boxes: Vec<[f64; 4]> = self.pieces.iter().map(|p| p.strip.aabb(hw)).collect();
        boxes.extend(self.stubs.iter().map(|s| s.aabb(hw)));
        boxes.extend(self.junctions.iter().map(|j| j.as_strip().aabb(j.size / 2.0 + self.sidewalk)));
        boxes.iter().fold([f64::MAX, f64::MAX, f64::MIN, f64::MIN], |a, b| {
            [a[0].min(b[0]), a[1].min(b[1]), a[2].max(b[2]), a[3].max(b[3])]
        })
    }
}

/// Parameters of map generation drawn from the scene config.
pub struct MapParams {
    /// Minimum route length to generate (metres).
    pub min_length: f64,
    /// Probability that a new piece is an intersection.
    pub intersection_prob: f64,
    /// Probability of a crossing per straight piece / intersection entry.
    pub crossing_prob: f64,
}

/// Generates a random map; the route starts at the origin heading `yaw0`, then the map is
/// translated so that its bounding box starts at (50, 50) (nuScenes-style positive global
/// coordinates, which the devkit's map masks assume).
pub fn generate_map<R: Rng>(rng: &mut R, params: &MapParams, yaw0: f64) -> RoadMap {
    let n_lanes = if rng.gen_bool(0.5) { 2 } else { 3 };
    let n_oncoming = if rng.gen_bool(if n_lanes == 2 { 0.5 } else { 0.3 }) { 1 } else { 0 };
    let layout = LaneLayout { n_lanes, n_oncoming, lane_width: rng.gen_range(3.5..=4.0) };
    let hw = layout.half_width();
    let mut map = RoadMap {
        layout,
        pieces: Vec::new(),
        junctions: Vec::new(),
        stubs: Vec::new(),
        crosswalks: Vec::new(),
        sidewalk: rng.gen_range(2.0..4.0),
    };
    let mut pose = Pose2::new(0.0, 0.0, yaw0);
    let mut s = 0.0;
    let mut rel = 0.0f64; // heading relative to yaw0
    let mut last_was_junction = true; // the first piece is never a junction
    let push = |map: &mut RoadMap, kind, strip: Strip, s: &mut f64, pose: &mut Pose2| {
        map.pieces.push(Piece { kind, strip, s0: *s });
        *s += strip.length;
        *pose = strip.end();
    };
    // A long first straight gives the ego room to start and agents room behind it.
    let first = Strip { start: pose, length: rng.gen_range(40.0..70.0), curvature: 0.0 };
    push(&mut map, PieceKind::Straight, first, &mut s, &mut pose);
    while s < params.min_length {
        let r: f64 = rng.gen();
        if !last_was_junction && r < params.intersection_prob {
            let size = 2.0 * hw + 2.0 * rng.gen_range(6.0..10.0);
            let mut options = vec![Turn::Straight];
            if rel + FRAC_PI_2 <= FRAC_PI_2 + 1e-9 {
                options.push(Turn::Left);
            }
            if rel - FRAC_PI_2 >= -FRAC_PI_2 - 1e-9 {
                options.push(Turn::Right);
            }
            let turn = options[rng.gen_range(0..options.len())];
            let (length, curvature, dh) = match turn {
                Turn::Straight => (size, 0.0, 0.0),
                Turn::Left => (FRAC_PI_2 * size / 2.0, 2.0 / size, FRAC_PI_2),
                Turn::Right => (FRAC_PI_2 * size / 2.0, -2.0 / size, -FRAC_PI_2),
            };
            if rng.gen_bool(params.crossing_prob) {
                map.crosswalks.push(Crosswalk { s: s - 3.0, half_depth: 1.5 });
            }
            let j = Junction { entry: pose, size, s_in: s, s_out: s + length, turn };
            map.junctions.push(j);
            let strip = Strip { start: pose, length, curvature };
            let kind = PieceKind::Junction(map.junctions.len() - 1);
            push(&mut map, kind, strip, &mut s, &mut pose);
            rel += dh;
            last_was_junction = true;
            // A short straight after every junction keeps crossings and stubs apart.
            let strip = Strip { start: pose, length: rng.gen_range(20.0..60.0), curvature: 0.0 };
            push(&mut map, PieceKind::Straight, strip, &mut s, &mut pose);
        } else if rng.gen_bool(0.5) {
            let radius: f64 = rng.gen_range(15.0f64.max(hw + 6.0)..200.0);
            let mut angle = rng.gen_range(0.25..FRAC_PI_2).min(120.0 / radius);
            let mut sign = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
            if (rel + sign * angle).abs() > FRAC_PI_2 {
                sign = -sign;
            }
            angle = angle.min(FRAC_PI_2 - sign * rel);
            let strip = Strip { start: pose, length: radius * angle, curvature: sign / radius };
            push(&mut map, PieceKind::Arc, strip, &mut s, &mut pose);
            rel += sign * angle;
            last_was_junction = false;
        } else {
            let length = rng.gen_range(20.0..80.0);
            if rng.gen_bool(params.crossing_prob) && length > 25.0 {
                map.crosswalks.push(Crosswalk { s: s + rng.gen_range(10.0..length - 10.0), half_depth: 1.5 });
            }
            let strip = Strip { start: pose, length, curvature: 0.0 };
            push(&mut map, PieceKind::Straight, strip, &mut s, &mut pose);
            last_was_junction = false;
        }
    }
    add_stubs(rng, &mut map);
    let b = map.aabb();
    map.translate(50.0 - b[0], 50.0 - b[1]);
    map
}

/// Adds side-road stubs on the junction sides the route does not use, shortened where they would
/// come near another part of the road.
fn add_stubs<R: Rng>(rng: &mut R, map: &mut RoadMap) {
    let hw = map.layout.half_width();
    let clearance = 2.0 * hw + 2.0 * map.sidewalk + 2.0;
    let route_pts: Vec<(f64, f64, f64)> = map
        .pieces
        .iter()
        .flat_map(|p| {
            let n = ((p.strip.length / 2.0).ceil() as usize).max(1);
            (0..=n).map(move |i| {
                let u = p.strip.length * i as f64 / n as f64;
                let q = p.strip.pose_at(u);
                (q.x, q.y, p.s0 + u)
            })
        })
        .collect();
    for j in map.junctions.clone() {
        let e = j.entry;
        let half = j.size / 2.0;
        let sides: Vec<(f64, f64, f64)> = match j.turn {
            Turn::Straight => vec![(half, half, FRAC_PI_2), (half, -half, -FRAC_PI_2)],
            Turn::Left => vec![(j.size, 0.0, 0.0), (half, -half, -FRAC_PI_2)],
            Turn::Right => vec![(j.size, 0.0, 0.0), (half, half, FRAC_PI_2)],
        };
        for (lx, ly, dyaw) in sides {
            let (x, y) = e.to_parent(lx, ly);
            let start = Pose2::new(x, y, e.yaw + dyaw);
            let mut length: f64 = rng.gen_range(25.0..50.0);
            let strip = Strip { start, length, curvature: 0.0 };
            let mut u = 2.0;
            while u <= length {
                let (px, py) = strip.point_at(u, 0.0);
                let near_route = route_pts.iter().any(|&(rx, ry, rs)| {
                    (rs < j.s_in - 5.0 || rs > j.s_out + 5.0) && (rx - px).hypot(ry - py) < clearance
                });
                let near_stub = map.stubs.iter().any(|o| {
                    let (ou, od) = o.project(px, py);
                    ou > -clearance && ou < o.length + clearance && od.abs() < clearance
                });
                if near_route || near_stub {
                    length = (u - clearance).max(0.0);
                    break;
                }
                u += 2.0;
            }
            if length > 5.0 {
                map.stubs.push(Strip { start, length, curvature: 0.0 });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::geom::rng_for;

    fn params() -> MapParams {
        MapParams { min_length: 600.0, intersection_prob: 0.4, crossing_prob: 0.5 }
    }

    #[test]
    fn route_is_continuous_and_bounded() {
        for scene in 0..20 {
            let mut rng = rng_for(7, scene, "map");
            let m = generate_map(&mut rng, &params(), 0.3 * scene as f64);
            assert!(m.length() >= 600.0);
            for w in m.pieces.windows(2) {
                let a = w[0].strip.end();
                let b = w[1].strip.start;
                assert!((a.x - b.x).abs() < 1e-6 && (a.y - b.y).abs() < 1e-6);
                assert!((a.yaw - b.yaw).abs() < 1e-9);
                assert!((w[0].s0 + w[0].strip.length - w[1].s0).abs() < 1e-9);
            }
            let b = m.aabb();
            assert!((b[0] - 50.0).abs() < 1e-6 && (b[1] - 50.0).abs() < 1e-6);
            for p in &m.pieces {
                if let PieceKind::Arc = p.kind {
                    let r = 1.0 / p.strip.curvature.abs();
                    assert!((15.0..=200.0).contains(&r), "radius {r}");
                }
            }
        }
    }

    #[test]
    fn projection_inverts_point_at() {
        let mut rng = rng_for(3, 1, "map");
        let m = generate_map(&mut rng, &params(), 1.0);
        let mut s = 0.5;
        while s < m.length() - 1.0 {
            let (x, y) = m.point_at(s, 1.3);
            let (s2, d2) = m.project(x, y, s + 3.0);
            assert!((s - s2).abs() < 1e-6 && (d2 - 1.3).abs() < 1e-6, "s={s} -> {s2} {d2}");
            s += 3.7;
        }
    }
}
