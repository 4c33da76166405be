//! Scenes as NAVSIM agents see them: a window of `num_history_frames + num_future_frames`
//! consecutive log frames (2 Hz), the current frame being the last history frame. From it: the
//! future trajectory (x, y, heading at 0.5 s steps in the current ego frame, as NAVSIM's
//! `Scene.get_future_trajectory`), the 8-value ego vector of NAVSIM's ego-status features
//! (velocity, acceleration, one-hot command), the history poses (`AgentInput.ego_statuses`),
//! the CAM_F0 image paths, and the annotated agents of the current and future frames in the
//! current ego frame (for scoring).

use super::log::LogFrame;
use crate::world::geom::{wrap_angle, Pose2};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Length of [`NavsimScene::ego_vector`].
pub const EGO_VECTOR_DIM: usize = 8;
/// Names of the driving-command one-hot slots.
pub const COMMANDS: [&str; 4] = ["left", "forward", "right", "unknown"];

/// An annotated agent in the current ego frame.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct AgentBox {
    /// Track token (stable across frames).
    pub track_token: String,
    /// nuPlan category name.
    pub name: String,
    /// Box centre (m): x forward, y left, z up.
    pub center: [f64; 3],
    /// Length, width, height (m).
    pub size: [f64; 3],
    /// Heading relative to the current ego heading (rad).
    pub yaw: f64,
    /// Velocity (vx, vy) in the current ego frame (m/s).
    pub velocity: [f64; 2],
}

/// One NAVSIM scene.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct NavsimScene {
    /// Token of the current frame: the scene's name in NAVSIM (and in the scene filters).
    pub token: String,
    /// Log the scene comes from.
    pub log_name: String,
    /// `scene_token` of the current frame.
    pub scene_token: String,
    /// Map name.
    pub map_location: String,
    /// Timestamp of the current frame (µs).
    pub timestamp_us: i64,
    /// Tokens of every frame of the window, oldest first.
    pub frame_tokens: Vec<String>,
    /// CAM_F0 images of the history frames, oldest first, the current frame last (`None`
    /// where the log has no CAM_F0 entry).
    pub history_images: Vec<Option<PathBuf>>,
    /// CAM_F0 images of the future frames.
    pub future_images: Vec<Option<PathBuf>>,
    /// History ego poses (x, y, heading) in the current ego frame, oldest first, the current
    /// (0, 0, 0) last.
    pub history_poses: Vec<[f64; 3]>,
    /// Future waypoints (x, y, heading) 0.5 s apart in the current ego frame.
    pub waypoints: Vec<[f64; 3]>,
    /// Index of the one-hot driving command in [`COMMANDS`].
    pub command: usize,
    /// (vx, vy, ax, ay, left, forward, right, unknown) of the current frame.
    pub ego_vector: [f64; EGO_VECTOR_DIM],
    /// Annotated agents at the current frame and at each waypoint's frame, all in the current
    /// ego frame (empty lists where the log has no annotations).
    pub agents: Vec<Vec<AgentBox>>,
}

/// Heading of a (w, x, y, z) quaternion as pyquaternion's `yaw_pitch_roll[0]` computes it
/// (normalised first), which is what NAVSIM uses for the ego pose.
pub fn quaternion_yaw(q: [f64; 4]) -> f64 {
    let n = (q.iter().map(|v| v * v).sum::<f64>()).sqrt().max(1e-300);
    let [w, x, y, z] = q.map(|v| v / n);
    (2.0 * (w * z - x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// Rotation matrix (row-major) of a (w, x, y, z) quaternion (normalised first).
fn rotation(q: [f64; 4]) -> [[f64; 3]; 3] {
    let n = (q.iter().map(|v| v * v).sum::<f64>()).sqrt().max(1e-300);
    let [w, x, y, z] = q.map(|v| v / n);
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// The global SE(2) ego pose of a frame.
pub fn ego_pose(f: &LogFrame) -> Pose2 {
    Pose2::new(f.ego_translation[0], f.ego_translation[1], quaternion_yaw(f.ego_rotation))
}

/// `pose` in the frame of `origin`: NAVSIM's `convert_absolute_to_relative_se2_array`.
fn relative(origin: &Pose2, pose: &Pose2) -> [f64; 3] {
    let (x, y) = origin.to_local(pose.x, pose.y);
    [x, y, wrap_angle(pose.yaw - origin.yaw)]
}

/// Builds the scene whose window is `frames` (already cut to the scene length). `blobs` is
/// `sensor_blobs/<split>`; `future_waypoints` ≤ the window's future frames.
pub fn build_scene(frames: &[LogFrame], num_history: usize, future_waypoints: usize, blobs: &Path) -> NavsimScene {
    let current = &frames[num_history - 1];
    let origin = ego_pose(current);
    let image = |f: &LogFrame| f.cam_f0.as_ref().map(|p| blobs.join(p));
    let waypoints = frames[num_history..num_history + future_waypoints].iter().map(|f| relative(&origin, &ego_pose(f))).collect();
    let history_poses = frames[..num_history].iter().map(|f| relative(&origin, &ego_pose(f))).collect();
    let command = current.driving_command.iter().position(|&c| c == 1.0).unwrap_or(3);
    let [vx, vy, ax, ay] = current.ego_dynamic_state;
    let c = current.driving_command;
    let agent_frames = &frames[num_history - 1..num_history + future_waypoints];
    NavsimScene {
        token: current.token.clone(),
        log_name: current.log_name.clone(),
        scene_token: current.scene_token.clone(),
        map_location: current.map_location.clone(),
        timestamp_us: current.timestamp_us,
        frame_tokens: frames.iter().map(|f| f.token.clone()).collect(),
        history_images: frames[..num_history].iter().map(image).collect(),
        future_images: frames[num_history..].iter().map(image).collect(),
        history_poses,
        waypoints,
        command,
        ego_vector: [vx, vy, ax, ay, c[0], c[1], c[2], c[3]],
        agents: agent_frames.iter().map(|f| agents_in(&origin, f)).collect(),
    }
}

/// A frame's annotated boxes moved from that frame's ego frame into the frame of `origin`.
fn agents_in(origin: &Pose2, f: &LogFrame) -> Vec<AgentBox> {
    let Some(anns) = &f.annotations else { return Vec::new() };
    let pose = ego_pose(f);
    let turn = wrap_angle(pose.yaw - origin.yaw);
    let (ct, st) = (turn.cos(), turn.sin());
    let l2e = rotation(f.lidar2ego_rotation);
    (0..anns.boxes.len())
        .map(|i| {
            let [x, y, z, l, w, h, yaw] = anns.boxes[i];
            let (gx, gy) = pose.to_parent(x, y);
            let (cx, cy) = origin.to_local(gx, gy);
            let v = anns.velocity_3d[i];
            let ego_v: Vec<f64> = (0..2).map(|r| (0..3).map(|k| l2e[r][k] * v[k]).sum()).collect();
            AgentBox {
                track_token: anns.track_tokens[i].clone(),
                name: anns.names[i].clone(),
                center: [cx, cy, z],
                size: [l, w, h],
                yaw: wrap_angle(yaw + turn),
                velocity: [ct * ego_v[0] - st * ego_v[1], st * ego_v[0] + ct * ego_v[1]],
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaw_follows_pyquaternion() {
        let q = crate::world::geom::yaw_to_quat(0.7);
        assert!((quaternion_yaw(q) - 0.7).abs() < 1e-12);
        // Not normalised: the same heading.
        assert!((quaternion_yaw(q.map(|v| v * 3.0)) - 0.7).abs() < 1e-12);
        // pyquaternion's formula has `w z - x y` (with roll and pitch this differs from `+`).
        let q = [0.9, 0.1, 0.2, 0.3];
        let n = (0.81f64 + 0.01 + 0.04 + 0.09).sqrt();
        let [w, x, y, z] = q.map(|v| v / n);
        assert!((quaternion_yaw(q) - (2.0 * (w * z - x * y)).atan2(1.0 - 2.0 * (y * y + z * z))).abs() < 1e-15);
    }

    #[test]
    fn relative_poses_rotate_into_the_origin_frame() {
        let origin = Pose2::new(10.0, 5.0, std::f64::consts::FRAC_PI_2);
        let r = relative(&origin, &Pose2::new(10.0, 8.0, std::f64::consts::PI));
        assert!((r[0] - 3.0).abs() < 1e-12 && r[1].abs() < 1e-12 && (r[2] - std::f64::consts::FRAC_PI_2).abs() < 1e-12, "{r:?}");
    }
}
