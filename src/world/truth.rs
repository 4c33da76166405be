//! Ground truth of the synthetic world: per-frame ego state, future waypoints, the navigation
//! command, object boxes and the caption; per-scene map polygons. Everything is serialisable; the
//! native writer stores it as JSON.
//!
//! Frames: global coordinates are the map's (x east-like, y north-like, metres); ego-frame values
//! have x forward, y left, origin at the rear axle on the ground (docs/METRICS.md §1).

use super::agents::ObjectClass;
use super::caption::caption;
use super::config::SynthConfig;
use super::geom::{wrap_angle, Pose2};
use super::map::RoadMap;
use super::sim::Simulation;
use serde::{Deserialize, Serialize};

/// PWM command encoding: turn left.
pub const CMD_LEFT: u8 = 0;
/// PWM command encoding: turn right.
pub const CMD_RIGHT: u8 = 1;
/// PWM command encoding: go straight.
pub const CMD_STRAIGHT: u8 = 2;
/// Lateral offset (m) of the last waypoint beyond which the command is a turn (docs/METRICS.md §1).
pub const COMMAND_THRESHOLD_M: f64 = 2.0;
/// The waypoint (1-based, 0.5 s apart) whose lateral offset defines the command: 6 = 3 s.
pub const COMMAND_WAYPOINT: usize = 6;

/// Command from the lateral offset `y_left` (ego frame, left positive) of the last future
/// waypoint: ≥ 2 m left ⇒ LEFT, ≥ 2 m right ⇒ RIGHT, else STRAIGHT (PWM encoding).
pub fn command_from_offset(y_left: f64) -> u8 {
    if y_left >= COMMAND_THRESHOLD_M {
        CMD_LEFT
    } else if y_left <= -COMMAND_THRESHOLD_M {
        CMD_RIGHT
    } else {
        CMD_STRAIGHT
    }
}

/// Command from masked waypoints `(x, y, …)`: uses waypoint [`COMMAND_WAYPOINT`] when valid,
/// else the last valid one, else STRAIGHT.
pub fn command_from_waypoints(wps: &[[f64; 3]], valid: &[bool]) -> u8 {
    let upto = COMMAND_WAYPOINT.min(wps.len());
    (0..upto).rev().find(|&k| valid[k]).map(|k| command_from_offset(wps[k][1])).unwrap_or(CMD_STRAIGHT)
}

/// One object's box at one frame.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BoxTruth {
    /// Stable object id within the scene.
    pub id: usize,
    /// Class.
    pub class: ObjectClass,
    /// nuScenes category name of the class.
    pub category: String,
    /// Global box (x, y, z of the centre, length, width, height, yaw).
    pub global: [f64; 7],
    /// The same box in the current ego frame.
    pub ego: [f64; 7],
    /// Global velocity (vx, vy).
    pub velocity: [f64; 2],
    /// Velocity in the ego frame (rotated only; the ego's own motion is not subtracted).
    pub velocity_ego: [f64; 2],
    /// Whether the object can move (false for cones, barriers, parked cars).
    pub dynamic: bool,
}

/// Ground truth of one frame.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FrameTruth {
    /// Frame index in the scene.
    pub index: usize,
    /// Scene time (s) from frame 0.
    pub time_s: f64,
    /// Global ego (rear-axle) pose: x, y, yaw.
    pub ego_pose: [f64; 3],
    /// Speed (m/s).
    pub speed: f64,
    /// Velocity in the ego frame (vx, vy); vy = 0 for the rear-axle bicycle reference.
    pub velocity: [f64; 2],
    /// Acceleration in the ego frame: longitudinal, lateral (= speed · yaw rate).
    pub acceleration: [f64; 2],
    /// Yaw rate (rad/s, counter-clockwise positive).
    pub yaw_rate: f64,
    /// Lane the ego is in (0 = leftmost).
    pub lane: usize,
    /// PWM command: 0 left, 1 right, 2 straight (from waypoint [`COMMAND_WAYPOINT`]).
    pub command: u8,
    /// Future waypoints at 0.5 s steps in the current ego frame: x, y, heading.
    pub waypoints: Vec<[f64; 3]>,
    /// Validity of each waypoint (false past the end of the simulation).
    pub waypoint_valid: Vec<bool>,
    /// Every object's box.
    pub objects: Vec<BoxTruth>,
    /// A sentence describing the scene and the ego's next move.
    pub caption: String,
}

/// A lane of one road piece.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LaneTruth {
    /// Id, `r<piece>_l<lane>` on the route or `s<stub>_l<lane>` on a side road.
    pub id: String,
    /// Lane index (0 = leftmost with respect to the piece's direction).
    pub lane_index: usize,
    /// +1 along the piece's direction, −1 oncoming.
    pub direction: i8,
    /// Lane polygon (global, counter-clockwise).
    pub polygon: Vec<[f64; 2]>,
    /// Centre line in the travel direction.
    pub centerline: Vec<[f64; 2]>,
}

/// A drivable-area polygon.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AreaTruth {
    /// Id (`road_<i>`, `junction_<i>`, `stub_<i>`).
    pub id: String,
    /// Polygon (global, counter-clockwise).
    pub polygon: Vec<[f64; 2]>,
}

/// The map of one scene.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MapTruth {
    /// Lanes per road (2–3).
    pub n_lanes: usize,
    /// Oncoming lanes (leftmost).
    pub n_oncoming: usize,
    /// Lane width (m).
    pub lane_width: f64,
    /// Lane polygons and centre lines.
    pub lanes: Vec<LaneTruth>,
    /// Drivable-area polygons (their union is the drivable area).
    pub drivable: Vec<AreaTruth>,
    /// Pedestrian-crossing polygons.
    pub crosswalks: Vec<Vec<[f64; 2]>>,
    /// The ego route's reference line (road centre), every 2 m.
    pub route: Vec<[f64; 2]>,
}

/// Builds the map truth.
pub fn map_truth(map: &RoadMap) -> MapTruth {
    let l = map.layout;
    let hw = l.half_width();
    let step = 2.0;
    let mut lanes = Vec::new();
    let mut drivable = Vec::new();
    let all: Vec<(String, super::road::Strip, bool)> = map
        .pieces
        .iter()
        .enumerate()
        .map(|(i, p)| (format!("r{i}"), p.strip, true))
        .chain(map.stubs.iter().enumerate().map(|(i, s)| (format!("s{i}"), *s, false)))
        .collect();
    for (name, strip, on_route) in &all {
        for i in 0..l.n_lanes {
            let c = l.center(i);
            let dir = l.direction(i);
            let mut centerline = strip.polyline(c, step);
            if dir < 0.0 {
                centerline.reverse();
            }
            lanes.push(LaneTruth {
                id: format!("{name}_l{i}"),
                lane_index: i,
                direction: dir as i8,
                polygon: strip.band_polygon(c - l.lane_width / 2.0, c + l.lane_width / 2.0, step),
                centerline,
            });
        }
        let kind = if *on_route { "road" } else { "stub" };
        drivable.push(AreaTruth { id: format!("{kind}_{}", &name[1..]), polygon: strip.band_polygon(-hw, hw, step) });
    }
    for (i, j) in map.junctions.iter().enumerate() {
        let s = j.as_strip();
        drivable.push(AreaTruth { id: format!("junction_{i}"), polygon: s.band_polygon(-j.size / 2.0, j.size / 2.0, j.size) });
    }
    let crosswalks = map
        .crosswalks
        .iter()
        .map(|c| {
            let p = map.pieces[map.piece_index(c.s)];
            let st = super::road::Strip { start: p.strip.pose_at(c.s - c.half_depth - p.s0), length: 2.0 * c.half_depth, curvature: 0.0 };
            st.band_polygon(-hw, hw, 2.0 * c.half_depth)
        })
        .collect();
    let mut route = Vec::new();
    let mut s = 0.0;
    while s <= map.length() {
        let p = map.pose_at(s);
        route.push([p.x, p.y]);
        s += step;
    }
    MapTruth { n_lanes: l.n_lanes, n_oncoming: l.n_oncoming, lane_width: l.lane_width, lanes, drivable, crosswalks, route }
}

/// Box `(x, y, z, l, w, h, yaw)` of a pose and size in the frame of `ego`.
pub fn box_in_frame(ego: &Pose2, pose: &Pose2, size: [f64; 3]) -> [f64; 7] {
    let r = ego.relative(pose);
    [r.x, r.y, size[2] / 2.0, size[0], size[1], size[2], r.yaw]
}

/// Ground truth of frame `f` of a simulation.
pub fn frame_truth(cfg: &SynthConfig, sim: &Simulation, f: usize) -> FrameTruth {
    let e = &sim.ego[f];
    let step = cfg.frames_per_waypoint();
    let mut waypoints = Vec::with_capacity(cfg.future_waypoints);
    let mut valid = Vec::with_capacity(cfg.future_waypoints);
    for k in 1..=cfg.future_waypoints {
        match sim.ego.get(f + k * step) {
            Some(later) => {
                let r = e.pose.relative(&later.pose);
                waypoints.push([r.x, r.y, r.yaw]);
                valid.push(true);
            }
            None => {
                waypoints.push([0.0; 3]);
                valid.push(false);
            }
        }
    }
    let objects = sim.objects[f]
        .iter()
        .map(|o| {
            let (c, s) = (e.pose.yaw.cos(), e.pose.yaw.sin());
            let [vx, vy] = o.velocity;
            BoxTruth {
                id: o.id,
                class: o.class,
                category: o.class.nuscenes_name().to_string(),
                global: [o.pose.x, o.pose.y, o.size[2] / 2.0, o.size[0], o.size[1], o.size[2], wrap_angle(o.pose.yaw)],
                ego: box_in_frame(&e.pose, &o.pose, o.size),
                velocity: o.velocity,
                velocity_ego: [c * vx + s * vy, -s * vx + c * vy],
                dynamic: o.dynamic,
            }
        })
        .collect();
    FrameTruth {
        index: f,
        time_s: f as f64 / cfg.fps as f64,
        ego_pose: [e.pose.x, e.pose.y, wrap_angle(e.pose.yaw)],
        speed: e.speed,
        velocity: [e.speed, 0.0],
        acceleration: [e.accel, e.speed * e.yaw_rate],
        yaw_rate: e.yaw_rate,
        lane: e.lane,
        command: command_from_waypoints(&waypoints, &valid),
        waypoints,
        waypoint_valid: valid,
        objects,
        caption: caption(cfg, sim, f),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn command_rule() {
        assert_eq!(command_from_offset(2.0), CMD_LEFT);
        assert_eq!(command_from_offset(-2.5), CMD_RIGHT);
        assert_eq!(command_from_offset(1.9), CMD_STRAIGHT);
        let wps = vec![[1.0, 0.0, 0.0], [2.0, 3.0, 0.0], [0.0; 3]];
        assert_eq!(command_from_waypoints(&wps, &[true, true, false]), CMD_LEFT);
        assert_eq!(command_from_waypoints(&wps, &[false, false, false]), CMD_STRAIGHT);
    }
}
