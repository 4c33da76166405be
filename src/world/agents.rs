//! Traffic participants of the synthetic world: lane-bound vehicles driven by the Intelligent
//! Driver Model (IDM) with lane changes, pedestrians that wait at crossings and walk across when
//! the traffic lets them, and static roadside objects.
//!
//! Vehicles live in route coordinates (s along the reference line, d lateral, left positive);
//! their world pose comes from the map. `dir = −1` marks oncoming traffic.

use super::geom::{smoothstep, smoothstep_deriv, Pose2};
use super::map::RoadMap;
use serde::{Deserialize, Serialize};

/// IDM comfortable acceleration a (m/s²).
pub const IDM_A_COMFORT: f64 = 3.0;
/// IDM comfortable braking b (m/s²).
pub const IDM_B_COMFORT: f64 = 5.0;
/// IDM minimum spacing s0 (m).
pub const IDM_S0: f64 = 10.0;
/// IDM desired time gap T (s).
pub const IDM_TIME_GAP: f64 = 1.5;
/// IDM free-road exponent δ.
pub const IDM_EXPONENT: i32 = 4;
/// Strongest braking any vehicle applies (m/s²), the physical limit of the tyres.
pub const MAX_BRAKE: f64 = 9.0;
/// Lateral acceleration drivers accept in curves (m/s²).
pub const LATERAL_ACC_COMFORT: f64 = 2.5;

/// Object classes, with their nuScenes category names (metrics match classes by name prefix).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum ObjectClass {
    /// Passenger car (moving or parked).
    Car,
    /// Truck.
    Truck,
    /// Adult pedestrian.
    Pedestrian,
    /// Traffic cone.
    TrafficCone,
    /// Road barrier.
    Barrier,
}

impl ObjectClass {
    /// All classes in a fixed order (the category table order of the nuScenes export).
    pub const ALL: [ObjectClass; 5] =
        [ObjectClass::Car, ObjectClass::Truck, ObjectClass::Pedestrian, ObjectClass::TrafficCone, ObjectClass::Barrier];

    /// The nuScenes category name.
    pub fn nuscenes_name(self) -> &'static str {
        match self {
            ObjectClass::Car => "vehicle.car",
            ObjectClass::Truck => "vehicle.truck",
            ObjectClass::Pedestrian => "human.pedestrian.adult",
            ObjectClass::TrafficCone => "movable_object.trafficcone",
            ObjectClass::Barrier => "movable_object.barrier",
        }
    }

    /// A short English noun for captions.
    pub fn noun(self) -> &'static str {
        match self {
            ObjectClass::Car => "car",
            ObjectClass::Truck => "truck",
            ObjectClass::Pedestrian => "pedestrian",
            ObjectClass::TrafficCone => "traffic cone",
            ObjectClass::Barrier => "barrier",
        }
    }

    /// Whether the class is a vehicle.
    pub fn is_vehicle(self) -> bool {
        matches!(self, ObjectClass::Car | ObjectClass::Truck)
    }
}

/// IDM acceleration for speed `v`, desired speed `v0`, bumper-to-bumper `gap` to the leader and
/// closing speed `dv = v − v_leader` (no leader: `gap = ∞`).
pub fn idm_accel(v: f64, v0: f64, gap: f64, dv: f64) -> f64 {
    let free = 1.0 - (v / v0.max(0.1)).powi(IDM_EXPONENT);
    let interaction = if gap.is_finite() {
        let s_star = IDM_S0 + (v * IDM_TIME_GAP + v * dv / (2.0 * (IDM_A_COMFORT * IDM_B_COMFORT).sqrt())).max(0.0);
        (s_star / gap.max(0.1)).powi(2)
    } else {
        0.0
    };
    (IDM_A_COMFORT * (free - interaction)).clamp(-MAX_BRAKE, IDM_A_COMFORT)
}

/// A smooth lateral manoeuvre from offset `d0` to `d1` over `dist` metres of travel, starting
/// when the vehicle's odometer reads `odo0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LaneChange {
    /// Odometer at the start (m).
    pub odo0: f64,
    /// Length of the manoeuvre along the road (m).
    pub dist: f64,
    /// Start offset.
    pub d0: f64,
    /// End offset.
    pub d1: f64,
}

impl LaneChange {
    /// Lateral offset at odometer reading `odo`.
    pub fn offset(&self, odo: f64) -> f64 {
        self.d0 + (self.d1 - self.d0) * smoothstep((odo - self.odo0) / self.dist)
    }

    /// d(offset)/d(odometer).
    pub fn slope(&self, odo: f64) -> f64 {
        (self.d1 - self.d0) * smoothstep_deriv((odo - self.odo0) / self.dist) / self.dist
    }

    /// Whether the manoeuvre is over at `odo`.
    pub fn done(&self, odo: f64) -> bool {
        odo >= self.odo0 + self.dist
    }
}

/// A lane-bound vehicle (car or truck).
#[derive(Debug, Clone, PartialEq)]
pub struct Vehicle {
    /// Stable object id within the scene.
    pub id: usize,
    /// Car or truck.
    pub class: ObjectClass,
    /// Box length, width, height (m).
    pub size: [f64; 3],
    /// Body colour.
    pub color: [u8; 3],
    /// Route arc length of the box centre.
    pub s: f64,
    /// Lateral offset of the box centre.
    pub d: f64,
    /// Travel direction along the route (+1 with the ego, −1 oncoming).
    pub dir: f64,
    /// Speed along the lane (m/s, ≥ 0).
    pub v: f64,
    /// Last applied acceleration (m/s²).
    pub a: f64,
    /// Desired speed (m/s).
    pub v0: f64,
    /// Distance travelled (m), the clock of lane changes.
    pub odo: f64,
    /// Lane the vehicle is in or changing into.
    pub lane: usize,
    /// Active lane change.
    pub lc: Option<LaneChange>,
    /// Forced braking until scene time `.0` at `.1` m/s² (hard-braking event).
    pub brake: Option<(f64, f64)>,
    /// Whether the vehicle is parked (never moves).
    pub parked: bool,
}

impl Vehicle {
    /// Lateral offset the vehicle is heading to (lane-change target or current).
    pub fn target_d(&self) -> f64 {
        self.lc.map(|l| l.d1).unwrap_or(self.d)
    }

    /// Front-bumper arc length along its travel direction (signed by `dir`).
    pub fn front(&self) -> f64 {
        self.s + self.dir * self.size[0] / 2.0
    }

    /// World pose and velocity (vx, vy) of the box centre.
    pub fn world(&self, map: &RoadMap) -> (Pose2, [f64; 2]) {
        let p = map.pose_at(self.s);
        let (lx, ly) = p.left();
        let (fx, fy) = p.forward();
        let (x, y) = (p.x + lx * self.d, p.y + ly * self.d);
        let vd = self.lc.map(|l| l.slope(self.odo) * self.v).unwrap_or(0.0);
        let vl = self.dir * self.v;
        let (vx, vy) = (fx * vl + lx * vd, fy * vl + ly * vd);
        let base = if self.dir > 0.0 { p.yaw } else { p.yaw + std::f64::consts::PI };
        let yaw = base + (vd / self.v.max(0.5)).atan() * self.dir;
        (Pose2::new(x, y, yaw), [vx, vy])
    }

    /// Advances position along the lane by `dt` at the current speed and acceleration.
    pub fn integrate(&mut self, map: &RoadMap, dt: f64) {
        let v_new = (self.v + self.a * dt).max(0.0);
        let dist = 0.5 * (self.v + v_new) * dt;
        self.v = v_new;
        // Lanes off the reference line are shorter/longer in curves by (1 − κ d).
        let stretch = (1.0 - map.curvature_at(self.s) * self.d).max(0.2);
        self.s += self.dir * dist / stretch;
        self.odo += dist;
        if let Some(lc) = self.lc {
            self.d = lc.offset(self.odo);
            if lc.done(self.odo) {
                self.d = lc.d1;
                self.lc = None;
            }
        }
    }
}

/// Where a pedestrian is in its crossing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PedPhase {
    /// Standing at the kerb until the road is clear.
    Waiting,
    /// Walking across.
    Crossing,
    /// Arrived on the other side, standing.
    Done,
}

/// A pedestrian bound to a crossing.
#[derive(Debug, Clone, PartialEq)]
pub struct Pedestrian {
    /// Stable object id within the scene.
    pub id: usize,
    /// Index of its crossing in `RoadMap::crosswalks`.
    pub crosswalk: usize,
    /// Route arc length.
    pub s: f64,
    /// Lateral offset (walks from `d_start` to `−d_start`).
    pub d: f64,
    /// Starting lateral offset (on a sidewalk).
    pub d_start: f64,
    /// Walking speed (m/s).
    pub speed: f64,
    /// Earliest scene time at which it steps onto the road.
    pub wait_until: f64,
    /// Phase of the crossing.
    pub phase: PedPhase,
    /// Box length, width, height.
    pub size: [f64; 3],
    /// Clothing colour.
    pub color: [u8; 3],
}

impl Pedestrian {
    /// Signed lateral walking velocity.
    pub fn lateral_velocity(&self) -> f64 {
        if self.phase == PedPhase::Crossing {
            -self.d_start.signum() * self.speed
        } else {
            0.0
        }
    }

    /// World pose (facing its walking direction across the road) and velocity.
    pub fn world(&self, map: &RoadMap) -> (Pose2, [f64; 2]) {
        let p = map.pose_at(self.s);
        let (lx, ly) = p.left();
        let (x, y) = (p.x + lx * self.d, p.y + ly * self.d);
        let side = -self.d_start.signum();
        let yaw = p.yaw + side * std::f64::consts::FRAC_PI_2;
        let vd = self.lateral_velocity();
        (Pose2::new(x, y, yaw), [lx * vd, ly * vd])
    }

    /// Whether the pedestrian is on (or about to step onto) the carriageway.
    pub fn blocks_road(&self, half_width: f64) -> bool {
        self.phase == PedPhase::Crossing && self.d.abs() < half_width + 1.0
    }
}

/// A static roadside object (cone, barrier) or scenery.
#[derive(Debug, Clone, PartialEq)]
pub struct StaticObject {
    /// Stable object id within the scene.
    pub id: usize,
    /// Class.
    pub class: ObjectClass,
    /// World pose of the box centre (on the ground).
    pub pose: Pose2,
    /// Length, width, height.
    pub size: [f64; 3],
    /// Colour.
    pub color: [u8; 3],
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idm_limits() {
        // Free road at desired speed: no acceleration.
        assert!(idm_accel(10.0, 10.0, f64::INFINITY, 0.0).abs() < 1e-12);
        // Standing start: comfortable acceleration.
        assert!((idm_accel(0.0, 10.0, f64::INFINITY, 0.0) - IDM_A_COMFORT).abs() < 1e-12);
        // Closing fast on a near obstacle: hard braking, bounded.
        let a = idm_accel(15.0, 15.0, 5.0, 15.0);
        assert_eq!(a, -MAX_BRAKE);
        // Equilibrium gap s0 + vT keeps a steady follower nearly steady (v << v0).
        let a = idm_accel(2.0, 30.0, IDM_S0 + 2.0 * IDM_TIME_GAP, 0.0);
        assert!(a.abs() < 0.01, "{a}");
    }

    #[test]
    fn lane_change_profile() {
        let lc = LaneChange { odo0: 10.0, dist: 20.0, d0: 0.0, d1: 3.5 };
        assert_eq!(lc.offset(0.0), 0.0);
        assert!((lc.offset(20.0) - 1.75).abs() < 1e-12);
        assert_eq!(lc.offset(40.0), 3.5);
        assert!(lc.slope(20.0) > 0.0 && lc.done(30.0));
    }
}
