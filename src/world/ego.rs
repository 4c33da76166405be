//! The ego vehicle: a kinematic bicycle (rear-axle reference, like nuScenes/NAVSIM ego poses)
//! steered by pure pursuit along its route lane, with a cruise-speed plan, curve / turn speed
//! limits and IDM car following applied by the simulation.

use super::agents::{LaneChange, LATERAL_ACC_COMFORT};
use super::geom::Pose2;
use super::map::RoadMap;
use rand::Rng;

/// Ego box length (m), nuScenes' convention for the collision metric.
pub const EGO_LENGTH: f64 = 4.084;
/// Ego box width (m).
pub const EGO_WIDTH: f64 = 1.85;
/// Ego box height (m).
pub const EGO_HEIGHT: f64 = 1.56;
/// Wheelbase of the bicycle model (m).
pub const WHEELBASE: f64 = 2.7;
/// Distance from the rear axle (the pose reference) forward to the box centre (m).
pub const REAR_AXLE_TO_CENTER: f64 = 1.3;
/// Largest steering angle (rad).
const MAX_STEER: f64 = 0.6;
/// Braking used to slow down ahead of curves (m/s²).
const CURVE_BRAKE: f64 = 1.5;

/// The ego vehicle's state and intentions.
#[derive(Debug, Clone, PartialEq)]
pub struct Ego {
    /// Rear-axle pose (global).
    pub pose: Pose2,
    /// Speed (m/s, ≥ 0).
    pub v: f64,
    /// Longitudinal acceleration last applied (m/s²).
    pub a: f64,
    /// Yaw rate (rad/s).
    pub yaw_rate: f64,
    /// Route arc length of the rear axle.
    pub s: f64,
    /// Lateral offset of the rear axle from the reference line.
    pub d: f64,
    /// Lane the ego drives in (or is changing into).
    pub lane: usize,
    /// Active lane change, clocked by route arc length `s`.
    pub lc: Option<LaneChange>,
    /// Cruise plan: `(start time, target speed)`, sorted by time.
    pub plan: Vec<(f64, f64)>,
}

impl Ego {
    /// Places the ego at route arc length `s` in `lane` with speed `v` and draws a cruise plan
    /// of targets in `speeds` (min, max) covering the time span `(t0, t1)`.
    pub fn new<R: Rng>(rng: &mut R, map: &RoadMap, s: f64, lane: usize, v: f64, speeds: (f64, f64), (t0, t1): (f64, f64)) -> Self {
        let d = map.layout.center(lane);
        let (x, y) = map.point_at(s, d);
        let pose = Pose2::new(x, y, map.pose_at(s).yaw);
        let mut plan = vec![(t0, v)];
        let mut t = t0 + rng.gen_range(1.0..4.0);
        while t < t1 {
            plan.push((t, rng.gen_range(speeds.0..=speeds.1)));
            t += rng.gen_range(3.0..7.0);
        }
        Ego { pose, v, a: 0.0, yaw_rate: 0.0, s, d, lane, lc: None, plan }
    }

    /// Lateral offset the ego steers to at route arc length `s`.
    pub fn target_d(&self, map: &RoadMap, s: f64) -> f64 {
        match self.lc {
            Some(lc) => lc.offset(s),
            None => map.layout.center(self.lane),
        }
    }

    /// Route arc length of the front bumper.
    pub fn front(&self) -> f64 {
        self.s + REAR_AXLE_TO_CENTER + EGO_LENGTH / 2.0
    }

    /// Route arc length of the rear bumper.
    pub fn rear(&self) -> f64 {
        self.s + REAR_AXLE_TO_CENTER - EGO_LENGTH / 2.0
    }

    /// Desired speed at time `t`: the cruise plan, capped so that every curve within the next
    /// 60 m can be taken at the comfortable lateral acceleration after comfortable braking.
    pub fn desired_speed(&self, map: &RoadMap, t: f64) -> f64 {
        let idx = self.plan.partition_point(|&(ts, _)| ts <= t);
        let cruise = self.plan[idx.saturating_sub(1)].1;
        let mut v = cruise;
        let mut ahead = 0.0;
        while ahead <= 60.0 {
            let k = map.curvature_at(self.s + ahead).abs();
            if k > 1e-6 {
                let v_curve = (LATERAL_ACC_COMFORT / k).sqrt();
                v = v.min((v_curve * v_curve + 2.0 * CURVE_BRAKE * ahead).sqrt());
            }
            ahead += 2.0;
        }
        v
    }

    /// Pure-pursuit steering angle towards the lane target ahead.
    pub fn steering(&self, map: &RoadMap) -> f64 {
        let ld = (2.0 + 0.5 * self.v).clamp(4.0, 12.0);
        let st = self.s + ld;
        let (tx, ty) = map.point_at(st, self.target_d(map, st));
        let (lx, ly) = self.pose.to_local(tx, ty);
        let dist2 = (lx * lx + ly * ly).max(1.0);
        // Pure pursuit: curvature 2·y / L², steering = atan(wheelbase · curvature).
        (WHEELBASE * 2.0 * ly / dist2).atan().clamp(-MAX_STEER, MAX_STEER)
    }

    /// Integrates the bicycle one step with acceleration `a` and steering `delta`, then updates
    /// the route coordinates (and finishes a completed lane change).
    pub fn integrate(&mut self, map: &RoadMap, a: f64, delta: f64, dt: f64) {
        let v_new = (self.v + a * dt).max(0.0);
        self.a = (v_new - self.v) / dt;
        let v_mid = 0.5 * (self.v + v_new);
        self.yaw_rate = v_mid * delta.tan() / WHEELBASE;
        // Midpoint rule on the heading keeps the arc exact to second order.
        let yaw_mid = self.pose.yaw + 0.5 * self.yaw_rate * dt;
        self.pose.x += v_mid * yaw_mid.cos() * dt;
        self.pose.y += v_mid * yaw_mid.sin() * dt;
        self.pose.yaw += self.yaw_rate * dt;
        self.v = v_new;
        let (s, d) = map.project(self.pose.x, self.pose.y, self.s);
        self.s = s;
        self.d = d;
        if let Some(lc) = self.lc {
            if lc.done(self.s) {
                self.lc = None;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::geom::rng_for;
    use crate::world::map::{generate_map, MapParams};

    #[test]
    fn follows_its_lane_through_curves_and_turns() {
        for scene in 0..6 {
            let mut rng = rng_for(11, scene, "map");
            let params = MapParams { min_length: 500.0, intersection_prob: 0.5, crossing_prob: 0.0 };
            let map = generate_map(&mut rng, &params, 0.4);
            let lane = map.layout.n_lanes - 1;
            let mut ego = Ego::new(&mut rng, &map, 30.0, lane, 8.0, (6.0, 12.0), (0.0, 100.0));
            let dt = 0.025;
            let mut t = 0.0;
            while ego.s < map.length() - 60.0 {
                let v0 = ego.desired_speed(&map, t);
                let a = crate::world::agents::idm_accel(ego.v, v0, f64::INFINITY, 0.0);
                let delta = ego.steering(&map);
                ego.integrate(&map, a, delta, dt);
                t += dt;
                let err = (ego.d - map.layout.center(lane)).abs();
                assert!(err < 0.75, "scene {scene}: lateral error {err} at s {}", ego.s);
                assert!(t < 200.0);
            }
        }
    }
}
