//! The input of the PDM score: one scene in the current ego frame, and its validation.
//!
//! Frame: the ego's REAR AXLE at t = 0 is the origin, x forward, y left, metres; yaw in radians,
//! counter-clockwise from +x. Every position, polygon, heading and velocity of the scene is in
//! this one frame (object velocities are NOT in the object's own body frame).

use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};

use super::geometry::P2;

/// The ego's dynamic state at t = 0 (its pose is the origin by definition of the frame).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct InitialEgoState {
    /// Longitudinal velocity of the rear axle, m/s. The bicycle model starts from this speed.
    pub velocity_x: f64,
    /// Lateral velocity of the rear axle, m/s. Only enters the t = 0 state (a kinematic
    /// bicycle has no lateral slip at the rear axle) and the constant-velocity baseline's speed.
    #[serde(default)]
    pub velocity_y: f64,
    /// Longitudinal acceleration, m/s² (the initial value of the lagged acceleration).
    #[serde(default)]
    pub acceleration_x: f64,
    /// Lateral acceleration, m/s² (t = 0 state only, enters the comfort filters).
    #[serde(default)]
    pub acceleration_y: f64,
    /// Yaw rate, rad/s (t = 0 state only).
    #[serde(default)]
    pub yaw_rate: f64,
    /// Front-wheel steering angle in radians, if known. `None` starts the bicycle model at 0,
    /// which is what NAVSIM does (its ego status carries no steering angle).
    #[serde(default)]
    pub steering_angle: Option<f64>,
}

/// A lane polygon. Several polygons may share an id (a lane cut into pieces); the
/// "straddles several lanes" rule counts distinct ids.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LanePolygon {
    /// Lane identifier.
    pub id: String,
    /// Outline, ≥ 3 vertices, not closed (the last vertex is not a copy of the first).
    pub polygon: Vec<P2>,
}

/// Object category, which decides the NC penalty (agents 0, static 0.5).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ObjectClass {
    /// Cars, trucks, buses …
    Vehicle,
    /// People on foot.
    Pedestrian,
    /// Bicycles and their riders.
    Bicycle,
    /// Anything that does not move (cones, barriers, generic objects); its velocity is taken
    /// as 0 whatever the state says.
    Static,
}

impl ObjectClass {
    /// Agents (vehicle, pedestrian, bicycle) can move; static objects cannot.
    pub fn is_agent(self) -> bool {
        !matches!(self, ObjectClass::Static)
    }
}

/// An object's box and velocity at one simulation step.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ObjectState {
    /// Box centre x, metres.
    pub x: f64,
    /// Box centre y, metres.
    pub y: f64,
    /// Box heading, radians.
    pub yaw: f64,
    /// Box length along its heading, metres.
    pub length: f64,
    /// Box width, metres.
    pub width: f64,
    /// Velocity x in the scene frame, m/s.
    #[serde(default)]
    pub velocity_x: f64,
    /// Velocity y in the scene frame, m/s.
    #[serde(default)]
    pub velocity_y: f64,
}

/// One object over the simulated horizon.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrackedObject {
    /// Identifier, only used in error messages.
    pub id: String,
    /// Category.
    pub class: ObjectClass,
    /// One entry per simulation step t = 0, 0.1, … : at least the 41 of 0 … 4.0 s; NAVSIM's TTC
    /// looks up to 0.9 s further, so 50 entries (to 4.9 s) reproduce it exactly, and with fewer
    /// the last entry is extrapolated at constant velocity. `None` where the object is not
    /// present (not yet seen, or gone).
    pub states: Vec<Option<ObjectState>>,
}

impl TrackedObject {
    /// Speed of the first recorded state (zero for static objects): NAVSIM decides "stopped
    /// track" from the first occurrence of an object.
    pub fn first_speed(&self) -> f64 {
        match (self.class.is_agent(), self.states.iter().flatten().next()) {
            (true, Some(s)) => s.velocity_x.hypot(s.velocity_y),
            _ => 0.0,
        }
    }

    /// Velocity at step `k` (zero for static objects and absent steps).
    pub fn velocity(&self, k: usize) -> P2 {
        match (self.class.is_agent(), self.states.get(k).copied().flatten()) {
            (true, Some(s)) => [s.velocity_x, s.velocity_y],
            _ => [0.0, 0.0],
        }
    }
}

/// One scene to score.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PdmScene {
    /// Ego dynamics at t = 0.
    pub ego: InitialEgoState,
    /// Drivable-area polygons (lanes, lane connectors, intersections, car parks …). Every ego
    /// corner must lie in one of them at every step (DAC). They may overlap.
    pub drivable_area: Vec<Vec<P2>>,
    /// Lane polygons for the "straddles several lanes" rule (NC lateral hits, TTC). May be
    /// empty, which disables that rule.
    #[serde(default)]
    pub lanes: Vec<LanePolygon>,
    /// Intersection polygons: while the ego's rear axle is inside one, TTC also counts objects
    /// that are not behind. May be empty.
    #[serde(default)]
    pub intersections: Vec<Vec<P2>>,
    /// Route centre line (≥ 2 distinct points, in driving order): EP measures progress along it
    /// and the reference planner follows it.
    pub route_centerline: Vec<P2>,
    /// Speed limit on the route, m/s (the reference planner's top target speed).
    pub speed_limit_mps: f64,
    /// Other objects.
    #[serde(default)]
    pub objects: Vec<TrackedObject>,
}

fn check_polygon(poly: &[P2], what: &str) -> Result<()> {
    ensure!(poly.len() >= 3, "{what}: a polygon needs ≥ 3 vertices, got {}", poly.len());
    if let Some(p) = poly.iter().find(|p| !(p[0].is_finite() && p[1].is_finite())) {
        bail!("{what}: vertex {p:?} is not finite");
    }
    Ok(())
}

impl PdmScene {
    /// Checks sizes and finiteness; `num_states` is the number of simulated states (41).
    pub fn validate(&self, num_states: usize) -> Result<()> {
        let e = &self.ego;
        let ego_vals = [e.velocity_x, e.velocity_y, e.acceleration_x, e.acceleration_y, e.yaw_rate];
        ensure!(
            ego_vals.iter().all(|v| v.is_finite()) && e.steering_angle.is_none_or(f64::is_finite),
            "PdmScene.ego has a non-finite value: {e:?}"
        );
        ensure!(!self.drivable_area.is_empty(), "PdmScene.drivable_area is empty");
        for (i, p) in self.drivable_area.iter().enumerate() {
            check_polygon(p, &format!("PdmScene.drivable_area[{i}]"))?;
        }
        for (i, l) in self.lanes.iter().enumerate() {
            check_polygon(&l.polygon, &format!("PdmScene.lanes[{i}] (id {})", l.id))?;
        }
        for (i, p) in self.intersections.iter().enumerate() {
            check_polygon(p, &format!("PdmScene.intersections[{i}]"))?;
        }
        ensure!(
            self.speed_limit_mps.is_finite() && self.speed_limit_mps > 0.0,
            "PdmScene.speed_limit_mps must be finite and > 0, got {}",
            self.speed_limit_mps
        );
        for (i, obj) in self.objects.iter().enumerate() {
            ensure!(
                obj.states.len() >= num_states,
                "PdmScene.objects[{i}] (id {}) has {} states, expected at least {num_states} (one per \
                 simulation step from t = 0)",
                obj.id,
                obj.states.len()
            );
            for (k, s) in obj.states.iter().enumerate() {
                let Some(s) = s else { continue };
                let vals = [s.x, s.y, s.yaw, s.length, s.width, s.velocity_x, s.velocity_y];
                ensure!(
                    vals.iter().all(|v| v.is_finite()) && s.length > 0.0 && s.width > 0.0,
                    "PdmScene.objects[{i}] (id {}) step {k}: non-finite value or non-positive \
                     size in {s:?}",
                    obj.id
                );
            }
        }
        super::geometry::Polyline::new(&self.route_centerline)
            .context("PdmScene.route_centerline")?;
        Ok(())
    }

    /// The objects as a planner at t = 0 would forecast them: every object present at step 0
    /// moves on at its step-0 velocity (static objects stay); objects absent at t = 0 are
    /// unknown to it and left out of every step.
    pub fn constant_velocity_forecast(&self, num_states: usize, dt: f64) -> Vec<TrackedObject> {
        self.objects
            .iter()
            .filter_map(|obj| {
                let s0 = obj.states.first().copied().flatten()?;
                let v = obj.velocity(0);
                let states = (0..num_states)
                    .map(|k| {
                        let t = k as f64 * dt;
                        Some(ObjectState { x: s0.x + v[0] * t, y: s0.y + v[1] * t, ..s0 })
                    })
                    .collect();
                Some(TrackedObject { id: obj.id.clone(), class: obj.class, states })
            })
            .collect()
    }
}
