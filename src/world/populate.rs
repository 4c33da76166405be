//! Populating a map: spawning lane vehicles, crossing pedestrians, static roadside objects and
//! unannotated scenery buildings, all from the scene's random streams.

use super::agents::{ObjectClass, PedPhase, Pedestrian, StaticObject, Vehicle};
use super::config::SynthConfig;
use super::geom::Pose2;
use super::map::RoadMap;
use rand::Rng;

/// Car body colours (sRGB).
const CAR_COLORS: [[u8; 3]; 10] = [
    [200, 30, 35],
    [30, 60, 160],
    [230, 230, 230],
    [25, 25, 28],
    [120, 124, 130],
    [190, 190, 195],
    [20, 110, 60],
    [230, 180, 30],
    [90, 40, 20],
    [60, 150, 200],
];
/// Truck colours.
const TRUCK_COLORS: [[u8; 3]; 4] = [[235, 235, 230], [70, 90, 140], [170, 50, 40], [220, 140, 40]];
/// Pedestrian clothing colours.
const PED_COLORS: [[u8; 3]; 5] = [[40, 40, 60], [180, 40, 40], [40, 120, 180], [220, 200, 60], [90, 90, 90]];

/// Distance helper: how far a point lies outside every paved surface (negative = on a road).
pub struct Clearance {
    pts: Vec<(f64, f64)>,
    map: RoadMap,
}

impl Clearance {
    /// Samples the route every 2 m.
    pub fn new(map: &RoadMap) -> Self {
        let mut pts = Vec::new();
        let mut s = 0.0;
        while s <= map.length() {
            let p = map.pose_at(s);
            pts.push((p.x, p.y));
            s += 2.0;
        }
        Clearance { pts, map: map.clone() }
    }

    /// Distance (m) from `(x, y)` to the nearest road edge, negative inside a road.
    pub fn outside(&self, x: f64, y: f64) -> f64 {
        let hw = self.map.layout.half_width();
        let mut best = f64::MAX;
        for &(px, py) in &self.pts {
            best = best.min((px - x).hypot(py - y) - hw);
        }
        for st in &self.map.stubs {
            best = best.min(strip_outside(st, hw, x, y));
        }
        for j in &self.map.junctions {
            best = best.min(strip_outside(&j.as_strip(), j.size / 2.0, x, y));
        }
        best
    }
}

fn strip_outside(st: &super::road::Strip, hw: f64, x: f64, y: f64) -> f64 {
    let (u, d) = st.project(x, y);
    let du = if u < 0.0 { -u } else if u > st.length { u - st.length } else { 0.0 };
    let dd = d.abs() - hw;
    if du > 0.0 {
        du.hypot(dd.max(0.0))
    } else {
        dd
    }
}

/// Whether route arc length `s` is within `margin` of a junction.
fn near_junction(map: &RoadMap, s: f64, margin: f64) -> bool {
    map.junctions.iter().any(|j| s > j.s_in - margin && s < j.s_out + margin)
}

/// Spawns lane vehicles over the whole route, leaving the ego's spot free.
pub fn spawn_vehicles<R: Rng>(rng: &mut R, cfg: &SynthConfig, map: &RoadMap, ego_s: f64, ego_lane: usize, speed_limit: f64, next_id: &mut usize) -> Vec<Vehicle> {
    let mut out = Vec::new();
    if cfg.vehicle_density <= 0.0 {
        return out;
    }
    let mean_gap = 100.0 / cfg.vehicle_density;
    for lane in 0..map.layout.n_lanes {
        let mut s = rng.gen_range(0.0..mean_gap);
        while s < map.length() {
            let ego_spot = lane == ego_lane && (s - ego_s).abs() < 25.0;
            let free = !ego_spot && !near_junction(map, s, 3.0);
            if free {
                let truck = rng.gen_bool(cfg.truck_fraction);
                let (class, size, color) = if truck {
                    let c = TRUCK_COLORS[rng.gen_range(0..TRUCK_COLORS.len())];
                    (ObjectClass::Truck, [rng.gen_range(7.0..10.0), rng.gen_range(2.3..2.6), rng.gen_range(2.8..3.6)], c)
                } else {
                    let c = CAR_COLORS[rng.gen_range(0..CAR_COLORS.len())];
                    (ObjectClass::Car, [rng.gen_range(4.2..4.9), rng.gen_range(1.75..1.95), rng.gen_range(1.45..1.7)], c)
                };
                let v0 = speed_limit * rng.gen_range(0.75..1.1) * if truck { 0.85 } else { 1.0 };
                out.push(Vehicle {
                    id: *next_id,
                    class,
                    size,
                    color,
                    s,
                    d: map.layout.center(lane),
                    dir: map.layout.direction(lane),
                    v: v0 * rng.gen_range(0.6..1.0),
                    a: 0.0,
                    v0,
                    odo: 0.0,
                    lane,
                    lc: None,
                    brake: None,
                    parked: false,
                });
                *next_id += 1;
            }
            let u: f64 = rng.gen_range(1e-6..1.0);
            s += (-u.ln() * mean_gap).max(20.0);
        }
    }
    out
}

/// Spawns the pedestrians waiting at each crossing.
pub fn spawn_pedestrians<R: Rng>(rng: &mut R, cfg: &SynthConfig, map: &RoadMap, next_id: &mut usize) -> Vec<Pedestrian> {
    let mut out = Vec::new();
    let edge = map.layout.half_width() + map.sidewalk * 0.5;
    for (ci, c) in map.crosswalks.iter().enumerate() {
        let n = poisson(rng, cfg.pedestrians_per_crossing).min(6);
        for _ in 0..n {
            let side = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
            let d_start = side * (edge + rng.gen_range(-0.3..0.3));
            out.push(Pedestrian {
                id: *next_id,
                crosswalk: ci,
                s: c.s + rng.gen_range(-c.half_depth..c.half_depth) * 0.8,
                d: d_start,
                d_start,
                speed: rng.gen_range(1.0..1.6),
                wait_until: rng.gen_range(-2.0..8.0),
                phase: PedPhase::Waiting,
                size: [rng.gen_range(0.5..0.7), rng.gen_range(0.5..0.7), rng.gen_range(1.6..1.9)],
                color: PED_COLORS[rng.gen_range(0..PED_COLORS.len())],
            });
            *next_id += 1;
        }
    }
    out
}

/// Places cones, barriers and parked cars on the sidewalks.
pub fn spawn_statics<R: Rng>(rng: &mut R, cfg: &SynthConfig, map: &RoadMap, clear: &Clearance, next_id: &mut usize) -> Vec<StaticObject> {
    let mut out = Vec::new();
    if cfg.static_density <= 0.0 {
        return out;
    }
    let hw = map.layout.half_width();
    let mean_gap = 100.0 / cfg.static_density;
    for side in [1.0, -1.0] {
        let mut s = rng.gen_range(0.0..mean_gap);
        while s < map.length() {
            let near_cw = map.crosswalks.iter().any(|c| (c.s - s).abs() < 6.0);
            if !near_junction(map, s, 8.0) && !near_cw {
                let r: f64 = rng.gen();
                let (class, size, color, lat): (ObjectClass, [f64; 3], [u8; 3], f64) = if r < 0.45 {
                    (ObjectClass::TrafficCone, [0.4, 0.4, rng.gen_range(0.6..0.9)], [240, 110, 20], rng.gen_range(0.3..0.8))
                } else if r < 0.75 {
                    (ObjectClass::Barrier, [rng.gen_range(1.5..2.5), 0.4, 1.0], [225, 225, 215], rng.gen_range(0.4..1.0))
                } else {
                    let c = CAR_COLORS[rng.gen_range(0..CAR_COLORS.len())];
                    (ObjectClass::Car, [rng.gen_range(4.2..4.8), 1.85, 1.55], c, 1.1)
                };
                let d = side * (hw + lat);
                let (x, y) = map.point_at(s, d);
                let pose = Pose2::new(x, y, map.pose_at(s).yaw);
                // Keep objects off every other road (stubs, later pieces in tight curves).
                if clear.outside(x, y) > -0.2 - (size[1] / 2.0).min(lat) {
                    out.push(StaticObject { id: *next_id, class, pose, size, color });
                    *next_id += 1;
                }
            }
            let u: f64 = rng.gen_range(1e-6..1.0);
            s += (-u.ln() * mean_gap).max(4.0);
        }
    }
    out
}

/// Places roadside buildings (scenery, not annotated) beyond the sidewalks.
pub fn spawn_scenery<R: Rng>(rng: &mut R, map: &RoadMap, clear: &Clearance) -> Vec<StaticObject> {
    let mut out = Vec::new();
    let base = map.layout.half_width() + map.sidewalk;
    let palette: [[u8; 3]; 3] = [
        [rng.gen_range(120..220), rng.gen_range(100..200), rng.gen_range(90..180)],
        [rng.gen_range(150..230), rng.gen_range(150..230), rng.gen_range(150..230)],
        [rng.gen_range(60..140), rng.gen_range(60..120), rng.gen_range(50..110)],
    ];
    for side in [1.0, -1.0] {
        let mut s = rng.gen_range(0.0..15.0);
        while s < map.length() + 40.0 {
            let len: f64 = rng.gen_range(6.0..20.0);
            let depth: f64 = rng.gen_range(6.0..15.0);
            let height: f64 = rng.gen_range(4.0..18.0);
            let lat = base + rng.gen_range(2.0..10.0) + depth / 2.0;
            let p = map.pose_at(s + len / 2.0);
            let (lx, ly) = p.left();
            let (x, y) = (p.x + lx * side * lat, p.y + ly * side * lat);
            let pose = Pose2::new(x, y, p.yaw);
            let corners_clear = [(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0), (0.0, 0.0)].iter().all(|&(a, b)| {
                let (cx, cy) = pose.to_parent(a * len / 2.0, b * depth / 2.0);
                clear.outside(cx, cy) > map.sidewalk + 1.0
            });
            if corners_clear && rng.gen_bool(0.8) {
                let c = palette[rng.gen_range(0..palette.len())];
                let j = rng.gen_range(-20i32..20);
                let color = c.map(|v| (v as i32 + j).clamp(0, 255) as u8);
                out.push(StaticObject { id: usize::MAX, class: ObjectClass::Barrier, pose, size: [len, depth, height], color });
            }
            s += len + rng.gen_range(2.0..12.0);
        }
    }
    out
}

/// Poisson sample by inversion (small means only).
fn poisson<R: Rng>(rng: &mut R, mean: f64) -> usize {
    let l = (-mean).exp();
    let (mut k, mut p) = (0usize, 1.0);
    loop {
        p *= rng.gen::<f64>();
        if p <= l || k > 50 {
            return k;
        }
        k += 1;
    }
}
