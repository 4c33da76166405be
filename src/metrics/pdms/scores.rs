//! The geometric sub-scores on simulated ego states: NC (no at-fault collision), DAC (drivable
//! area compliance), TTC (time to collision within bound) and raw progress, following NAVSIM
//! v1.1's `PDMScorer`.
//!
//! - Objects overlapping the ego at t = 0 are ignored by NC and TTC at every step (docs/METRICS.md;
//!   NAVSIM's planner does this, its scorer starts from an empty list).
//! - NC, per step and object: collision type in NAVSIM's order — ego stopped (≤
//!   `ego_stopped_speed`) → not at fault; object stopped (static objects always; agents by the
//!   speed of their first recorded state, as NAVSIM's `unique_objects` keeps the first one) → at
//!   fault; object centre behind the ego (> `behind_angle_deg` from the rear axle) → not at
//!   fault; ego front bumper (corner FL–FR segment) touches it → at fault; else lateral → at
//!   fault only while the ego straddles lanes or is off-road. A not-at-fault contact exempts the
//!   object from later NC checks.
//! - "Straddles lanes": corners lie in more than one lane id and no lane id holds all four.
//!   "Off-road": some corner lies in no drivable polygon. "In an intersection": the rear axle
//!   lies in an intersection polygon.
//! - TTC, per step with the ego moving (≥ `ttc_stopped_speed`) and look-ahead Δ: the ego box
//!   moves Δ·speed along its heading; objects are taken at step k + Δ/dt (or moved from step k at
//!   constant velocity, see `ttc_constant_velocity_objects`). An overlap counts if the object
//!   centre is ahead of the (unmoved) rear axle (< `ahead_angle_deg`), or not behind it while
//!   the ego is in an intersection, straddles lanes or is off-road; any other overlap exempts
//!   that object from later TTC checks.

use std::collections::HashSet;

use super::config::{PdmConfig, VehicleParams};
use super::geometry::{box_corners, convex_intersect, point_in_polygon, relative_angle, Polyline, P2};
use super::scene::{ObjectState, PdmScene, TrackedObject};
use super::tracker::EgoState;

/// Ego footprint along the simulation.
pub struct EgoFootprints {
    /// Box corners per step, FL, RL, RR, FR.
    pub corners: Vec<[P2; 4]>,
    /// Box centre per step.
    pub centres: Vec<P2>,
    /// Rear-axle position and heading per step.
    pub rear: Vec<(P2, f64)>,
    /// Speed per step, m/s.
    pub speed: Vec<f64>,
    /// Radius of the ego's bounding circle around its centre (cheap pre-test).
    pub radius: f64,
}

impl EgoFootprints {
    /// Footprints of `states` for the vehicle `v`.
    pub fn new(states: &[EgoState], v: &VehicleParams) -> Self {
        let mut f = EgoFootprints {
            corners: Vec::new(),
            centres: Vec::new(),
            rear: Vec::new(),
            speed: Vec::new(),
            radius: 0.5 * v.length.hypot(v.width),
        };
        for s in states {
            let (sh, ch) = s.heading.sin_cos();
            let c = [s.x + v.rear_axle_to_center * ch, s.y + v.rear_axle_to_center * sh];
            f.corners.push(box_corners(c[0], c[1], s.heading, v.length, v.width));
            f.centres.push(c);
            f.rear.push(([s.x, s.y], s.heading));
            f.speed.push(s.speed());
        }
        f
    }
}

/// Where the ego is at each step.
pub struct EgoAreas {
    /// Corners spread over several lanes with no single lane holding all four.
    pub multiple_lanes: Vec<bool>,
    /// Some corner outside every drivable polygon.
    pub off_road: Vec<bool>,
    /// Rear axle inside an intersection polygon.
    pub in_intersection: Vec<bool>,
}

impl EgoAreas {
    /// Classifies every step of `ego` against the scene's map polygons.
    pub fn new(scene: &PdmScene, ego: &EgoFootprints) -> Self {
        let mut lane_ids: Vec<&str> = scene.lanes.iter().map(|l| l.id.as_str()).collect();
        lane_ids.sort_unstable();
        lane_ids.dedup();
        let mut areas = EgoAreas { multiple_lanes: vec![], off_road: vec![], in_intersection: vec![] };
        for (corners, (rear, _)) in ego.corners.iter().zip(&ego.rear) {
            // per lane id: how many corners it holds
            let held: Vec<usize> = lane_ids
                .iter()
                .map(|id| {
                    corners
                        .iter()
                        .filter(|&&c| scene.lanes.iter().any(|l| l.id == *id && point_in_polygon(c, &l.polygon)))
                        .count()
                })
                .collect();
            let touched = held.iter().filter(|&&n| n > 0).count();
            areas.multiple_lanes.push(touched > 1 && held.iter().all(|&n| n != 4));
            let on_road = corners
                .iter()
                .filter(|&&c| scene.drivable_area.iter().any(|p| point_in_polygon(c, p)))
                .count();
            areas.off_road.push(on_road < 4);
            areas.in_intersection.push(scene.intersections.iter().any(|p| point_in_polygon(*rear, p)));
        }
        areas
    }
}

/// DAC: 0 if at any step a corner leaves the drivable area, else 1.
pub fn drivable_area_compliance(areas: &EgoAreas) -> f64 {
    if areas.off_road.iter().any(|&b| b) {
        0.0
    } else {
        1.0
    }
}

/// An object's box at step `k`: corners, centre and bounding radius. Past the end of the
/// recorded states, the last one is extrapolated at constant velocity.
fn object_box(obj: &TrackedObject, k: usize, dt: f64) -> Option<([P2; 4], P2, f64)> {
    let n = obj.states.len();
    let (s, extra) = if k < n { (obj.states[k]?, 0.0) } else { (obj.states[n - 1]?, (k + 1 - n) as f64 * dt) };
    let v = obj.velocity(k.min(n - 1));
    moved_box(&s, v, extra)
}

fn moved_box(s: &ObjectState, v: P2, dt_ahead: f64) -> Option<([P2; 4], P2, f64)> {
    let c = [s.x + v[0] * dt_ahead, s.y + v[1] * dt_ahead];
    let radius = 0.5 * s.length.hypot(s.width);
    Some((box_corners(c[0], c[1], s.yaw, s.length, s.width), c, radius))
}

fn ego_box_hits(ego_corners: &[P2; 4], ego_centre: P2, ego_radius: f64, obj: &([P2; 4], P2, f64)) -> bool {
    let (corners, centre, radius) = obj;
    let d = (centre[0] - ego_centre[0]).hypot(centre[1] - ego_centre[1]);
    d <= ego_radius + radius && convex_intersect(ego_corners, corners)
}

/// Indices of objects that overlap the ego at t = 0 (never scored).
pub fn initially_overlapping(objects: &[TrackedObject], ego: &EgoFootprints) -> HashSet<usize> {
    objects
        .iter()
        .enumerate()
        .filter(|(_, obj)| {
            object_box(obj, 0, 0.0).is_some_and(|b| ego_box_hits(&ego.corners[0], ego.centres[0], ego.radius, &b))
        })
        .map(|(i, _)| i)
        .collect()
}

/// NC: 1, or the smallest penalty of the at-fault collisions.
pub fn no_at_fault_collision(
    objects: &[TrackedObject],
    ego: &EgoFootprints,
    areas: &EgoAreas,
    ignored: &HashSet<usize>,
    cfg: &PdmConfig,
) -> f64 {
    let sc = &cfg.scoring;
    let dt = cfg.tracker.sim_dt_s;
    let mut exempt = ignored.clone();
    let mut nc: f64 = 1.0;
    for k in 0..ego.corners.len() {
        for (i, obj) in objects.iter().enumerate() {
            if exempt.contains(&i) {
                continue;
            }
            let Some(b) = object_box(obj, k, dt) else { continue };
            if !ego_box_hits(&ego.corners[k], ego.centres[k], ego.radius, &b) {
                continue;
            }
            let (obj_corners, obj_centre, _) = b;
            let (rear, heading) = ego.rear[k];
            let front_bumper = [ego.corners[k][0], ego.corners[k][3]];
            let object_stopped = !obj.class.is_agent() || obj.first_speed() <= sc.object_stopped_speed;
            let at_fault = if ego.speed[k] <= sc.ego_stopped_speed {
                false
            } else if object_stopped {
                true
            } else if relative_angle(rear, heading, obj_centre) > sc.behind_angle_deg.to_radians() {
                false
            } else if convex_intersect(&front_bumper, &obj_corners) {
                true
            } else {
                areas.multiple_lanes[k] || areas.off_road[k]
            };
            if at_fault {
                let score = if obj.class.is_agent() { 0.0 } else { sc.static_collision_score };
                nc = nc.min(score);
            } else {
                exempt.insert(i);
            }
        }
    }
    nc
}

/// TTC: 0 if any projected overlap counts (see the module doc), else 1.
pub fn time_to_collision(
    objects: &[TrackedObject],
    ego: &EgoFootprints,
    areas: &EgoAreas,
    ignored: &HashSet<usize>,
    cfg: &PdmConfig,
) -> f64 {
    let sc = &cfg.scoring;
    let dt = cfg.tracker.sim_dt_s;
    let (ahead, behind) = (sc.ahead_angle_deg.to_radians(), sc.behind_angle_deg.to_radians());
    let mut exempt = ignored.clone();
    for k in 0..ego.corners.len() {
        if ego.speed[k] < sc.ttc_stopped_speed {
            continue;
        }
        let wide_check = areas.in_intersection[k] || areas.multiple_lanes[k] || areas.off_road[k];
        let (rear, heading) = ego.rear[k];
        for &dt_ahead in &sc.ttc_horizons_s {
            let shift = [ego.speed[k] * heading.cos() * dt_ahead, ego.speed[k] * heading.sin() * dt_ahead];
            let moved = ego.corners[k].map(|c| [c[0] + shift[0], c[1] + shift[1]]);
            let centre = [ego.centres[k][0] + shift[0], ego.centres[k][1] + shift[1]];
            let future = k + (dt_ahead / dt).round() as usize;
            for (i, obj) in objects.iter().enumerate() {
                if exempt.contains(&i) {
                    continue;
                }
                let b = if sc.ttc_constant_velocity_objects {
                    obj.states.get(k).copied().flatten().and_then(|s| moved_box(&s, obj.velocity(k), dt_ahead))
                } else {
                    object_box(obj, future, dt)
                };
                let Some(b) = b else { continue };
                if !ego_box_hits(&moved, centre, ego.radius, &b) {
                    continue;
                }
                let angle = relative_angle(rear, heading, b.1);
                if angle < ahead || (wide_check && angle <= behind) {
                    return 0.0;
                }
                exempt.insert(i);
            }
        }
    }
    1.0
}

/// Raw progress: arc length of the final minus the initial box centre along the route centre
/// line (shapely-style clamped projection), floored at 0.
pub fn raw_progress(centerline: &Polyline, ego: &EgoFootprints) -> f64 {
    let (Some(first), Some(last)) = (ego.centres.first(), ego.centres.last()) else { return 0.0 };
    (centerline.project(*last, true).0 - centerline.project(*first, true).0).max(0.0)
}
