//! Planning samples from a nuScenes database (docs/MODEL.md §7): per keyframe, the history and future
//! camera frames of the full-rate chain, 6 future waypoints at the next keyframes (0.5 s apart)
//! in the current ego frame with a mask, the command, a 13-value ego status, and the boxes of
//! other objects in the current ego frame at the current and every future keyframe (for the
//! collision metric).
//!
//! Ego status (`EGO_STATUS_DIM = 13`, all in the current ego frame, x forward, y left):
//! `[vx, vy, ax, ay, yaw_rate, speed = |(vx, vy)|, curvature = yaw_rate / max(speed, 0.5),
//! hist_dx, hist_dy, hist_dyaw (pose of the previous keyframe, 0.5 s earlier; 0 at a scene
//! start), cmd_left, cmd_right, cmd_straight]`. The first five come from one of two sources
//! ([`EgoStatusSource`], per sample):
//!
//! - `can_bus` (when `PlanningConfig::can_bus` is on and the scene has a CAN bus pose file, see
//!   [`super::can_bus`]): the pose message the rule takes for the keyframe's ego-pose time,
//!   `vx, vy = vel[0..2]`, `ax, ay = accel[0..2]`, `yaw_rate = rotation_rate[2]`, turned into
//!   the keyframe's ego frame (the z components are dropped);
//! - `ego_pose` (otherwise, or when no message lies within the tolerance): derived from the ego
//!   poses of the full-rate camera chain by central differences (one-sided at the chain's ends).
//!
//! The history and command values are the same for both.
use super::{can_bus, NuScenes};
use crate::world::geom::{quat_to_yaw, wrap_angle, Pose2};
use crate::world::truth::{command_from_waypoints, CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Length of [`PlanningSample::ego_status`].
pub const EGO_STATUS_DIM: usize = 13;

/// What a planning sample contains.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PlanningConfig {
    /// Camera channel.
    pub channel: String,
    /// History frames before the current one (PWM: 11 ≈ 1 s at 12 Hz).
    pub history_frames: usize,
    /// Full-rate frames between history frames.
    pub history_stride: usize,
    /// Future frames after the current one (PWM: 11).
    pub future_frames: usize,
    /// Full-rate frames between future frames (3 at 12 Hz spans 2.75 s of the 3 s horizon;
    /// 1 takes consecutive frames).
    pub future_stride: usize,
    /// Future waypoints at the following keyframes (nuScenes: 6 = 3 s).
    pub future_waypoints: usize,
    /// Check that every referenced image file exists.
    pub verify_files: bool,
    /// Take the dynamic ego-status values from the CAN bus expansion where the scene has it.
    pub can_bus: bool,
}

/// Where a sample's `vx … yaw_rate` come from (see the module docs).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum EgoStatusSource {
    /// The CAN bus pose messages.
    CanBus,
    /// Differences of the camera chain's ego poses.
    #[default]
    EgoPose,
}

impl EgoStatusSource {
    /// The spelling in shard metas and logs.
    pub fn name(self) -> &'static str {
        match self {
            EgoStatusSource::CanBus => "can_bus",
            EgoStatusSource::EgoPose => "ego_pose",
        }
    }
}

/// The ego's motion at an instant, in its own frame then (x forward, y left).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoMotion {
    /// Velocity (m/s).
    pub velocity: [f64; 2],
    /// Acceleration (m/s²).
    pub acceleration: [f64; 2],
    /// Yaw rate (rad/s, counter-clockwise positive).
    pub yaw_rate: f64,
}

impl Default for PlanningConfig {
    fn default() -> Self {
        PlanningConfig {
            channel: "CAM_FRONT".into(),
            history_frames: 11,
            history_stride: 1,
            future_frames: 11,
            future_stride: 3,
            future_waypoints: 6,
            verify_files: true,
            can_bus: true,
        }
    }
}

/// A box in the current ego frame (x forward, y left, z up).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EgoBox {
    /// Instance (track) token.
    pub instance_token: String,
    /// Category name, e.g. `vehicle.car` (match classes by prefix).
    pub category: String,
    /// Centre (m).
    pub center: [f64; 3],
    /// Length, width, height (m) (note: nuScenes stores width, length, height).
    pub size: [f64; 3],
    /// Heading relative to the ego (rad).
    pub yaw: f64,
}

/// One planning sample (one keyframe).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PlanningSample {
    /// Sample token.
    pub token: String,
    /// Scene name.
    pub scene: String,
    /// Scene description (the synthetic export stores its caption here).
    pub description: String,
    /// Keyframe timestamp (µs).
    pub timestamp_us: u64,
    /// Current frame.
    pub frame: PathBuf,
    /// History frames, oldest first (padded with the earliest frame at a scene start).
    pub history: Vec<PathBuf>,
    /// Which history entries are real frames.
    pub history_valid: Vec<bool>,
    /// Future frames (padded with the last frame at a scene end).
    pub future: Vec<PathBuf>,
    /// Which future entries are real frames.
    pub future_valid: Vec<bool>,
    /// Future waypoints (x, y) in the current ego frame (0 where masked).
    pub waypoints: Vec<[f64; 2]>,
    /// Heading of each waypoint's ego pose relative to the current one (rad; 0 where masked).
    pub waypoint_yaw: Vec<f64>,
    /// Waypoint mask (false past the end of the scene).
    pub waypoint_mask: Vec<bool>,
    /// PWM command: 0 left, 1 right, 2 straight.
    pub command: u8,
    /// Ego status, see the module docs.
    pub ego_status: [f64; EGO_STATUS_DIM],
    /// Where its dynamic values come from.
    #[serde(default)]
    pub ego_status_source: EgoStatusSource,
    /// Global ego pose (x, y, yaw).
    pub ego_pose: [f64; 3],
    /// Boxes of other objects now.
    pub boxes: Vec<EgoBox>,
    /// Boxes of other objects at each future keyframe (empty where masked), in the current frame.
    pub future_boxes: Vec<Vec<EgoBox>>,
}

impl NuScenes {
    /// Boxes of sample `s` expressed in the frame `ego`.
    pub fn boxes_in_frame(&self, s: usize, ego: &Pose2) -> Vec<EgoBox> {
        self.sample_anns[s]
            .iter()
            .map(|&a| {
                let r = &self.sample_annotation[a];
                let (x, y) = ego.to_local(r.translation[0], r.translation[1]);
                EgoBox {
                    instance_token: r.instance_token.clone(),
                    category: self.annotation_category[a].clone(),
                    center: [x, y, r.translation[2]],
                    size: [r.size[1], r.size[0], r.size[2]],
                    yaw: wrap_angle(quat_to_yaw(r.rotation) - ego.yaw),
                }
            })
            .collect()
    }

    /// All planning samples of all scenes, in scene then time order.
    pub fn planning_samples(&self, cfg: &PlanningConfig) -> Result<Vec<PlanningSample>> {
        let mut out = Vec::new();
        for scene in &self.scene {
            self.scene_planning_samples(scene, cfg, &mut out).with_context(|| format!("building planning samples of scene {}", scene.name))?;
        }
        Ok(out)
    }

    fn scene_planning_samples(&self, scene: &super::tables::Scene, cfg: &PlanningConfig, out: &mut Vec<PlanningSample>) -> Result<()> {
        let samples = self.scene_samples(scene)?;
        let chain = self.scene_channel_chain(scene, &cfg.channel)?;
        let poses: Vec<(Pose2, u64)> = chain.iter().map(|&sd| self.ego_pose_of(sd)).collect::<Result<_>>()?;
        if cfg.verify_files {
            for &sd in &chain {
                let p = self.file_path(sd);
                if !p.is_file() {
                    bail!("image {} of sample_data {} is missing", p.display(), self.sample_data[sd].token);
                }
            }
        }
        let pos_of = |sd: usize| chain.iter().position(|&c| c == sd);
        let can = if cfg.can_bus { can_bus::load_pose(&self.dataroot, &scene.name)? } else { None };
        for (k, &s) in samples.iter().enumerate() {
            let sample = &self.sample[s];
            let key = *self.sample_keyframes[s]
                .get(&cfg.channel)
                .with_context(|| format!("sample {} has no {} keyframe", sample.token, cfg.channel))?;
            let pos = pos_of(key).with_context(|| format!("keyframe {} is not on the {} chain", self.sample_data[key].token, cfg.channel))?;
            let (ego, _) = poses[pos];
            let (history, history_valid): (Vec<_>, Vec<_>) = (1..=cfg.history_frames)
                .rev()
                .map(|j| {
                    let back = j * cfg.history_stride;
                    (self.file_path(chain[pos.saturating_sub(back)]), pos >= back)
                })
                .unzip();
            let (future, future_valid): (Vec<_>, Vec<_>) = (1..=cfg.future_frames)
                .map(|j| {
                    let p = pos + j * cfg.future_stride;
                    (self.file_path(chain[p.min(chain.len() - 1)]), p < chain.len())
                })
                .unzip();
            let mut waypoints = Vec::with_capacity(cfg.future_waypoints);
            let mut mask = Vec::with_capacity(cfg.future_waypoints);
            let mut future_boxes = Vec::with_capacity(cfg.future_waypoints);
            for j in 1..=cfg.future_waypoints {
                match samples.get(k + j) {
                    Some(&fs) => {
                        let fkey = *self.sample_keyframes[fs]
                            .get(&cfg.channel)
                            .with_context(|| format!("sample {} has no {} keyframe", self.sample[fs].token, cfg.channel))?;
                        let (p, _) = self.ego_pose_of(fkey)?;
                        let r = ego.relative(&p);
                        waypoints.push([r.x, r.y, r.yaw]);
                        mask.push(true);
                        future_boxes.push(self.boxes_in_frame(fs, &ego));
                    }
                    None => {
                        waypoints.push([0.0; 3]);
                        mask.push(false);
                        future_boxes.push(Vec::new());
                    }
                }
            }
            let command = command_from_waypoints(&waypoints, &mask);
            let prev_key = k.checked_sub(1).and_then(|pk| self.sample_keyframes[samples[pk]].get(&cfg.channel).copied());
            let hist = match prev_key {
                Some(pk) => Some(ego.relative(&self.ego_pose_of(pk)?.0)),
                None => None,
            };
            // The keyframe's instant is its ego pose's, the frame the whole sample is expressed in.
            let (motion, source) = match can.as_deref().and_then(|ms| can_bus::motion_at(ms, poses[pos].1)) {
                Some(m) => (m, EgoStatusSource::CanBus),
                None => (pose_motion(&poses, pos), EgoStatusSource::EgoPose),
            };
            out.push(PlanningSample {
                token: sample.token.clone(),
                scene: scene.name.clone(),
                description: scene.description.clone(),
                timestamp_us: sample.timestamp,
                frame: self.file_path(key),
                history,
                history_valid,
                future,
                future_valid,
                waypoints: waypoints.iter().map(|w| [w[0], w[1]]).collect(),
                waypoint_yaw: waypoints.iter().map(|w| w[2]).collect(),
                waypoint_mask: mask,
                command,
                ego_status: ego_status(&motion, hist, command),
                ego_status_source: source,
                ego_pose: [ego.x, ego.y, ego.yaw],
                boxes: self.boxes_in_frame(s, &ego),
                future_boxes,
            });
        }
        Ok(())
    }
}

/// Global velocity at chain position `p` by central (one-sided at the ends) differences.
fn velocity(poses: &[(Pose2, u64)], p: usize) -> ([f64; 2], f64) {
    if poses.len() < 2 {
        return ([0.0; 2], 0.0);
    }
    let (a, b) = (p.saturating_sub(1), (p + 1).min(poses.len() - 1));
    let dt = (poses[b].1 as f64 - poses[a].1 as f64) * 1e-6;
    if dt <= 0.0 {
        return ([0.0; 2], 0.0);
    }
    let v = [(poses[b].0.x - poses[a].0.x) / dt, (poses[b].0.y - poses[a].0.y) / dt];
    (v, wrap_angle(poses[b].0.yaw - poses[a].0.yaw) / dt)
}

/// The ego motion at chain position `p` from the poses alone (see the module docs).
fn pose_motion(poses: &[(Pose2, u64)], p: usize) -> EgoMotion {
    let ego = poses[p].0;
    let to_ego = |v: [f64; 2]| {
        let (c, s) = (ego.yaw.cos(), ego.yaw.sin());
        [c * v[0] + s * v[1], -s * v[0] + c * v[1]]
    };
    let (v, yaw_rate) = velocity(poses, p);
    let (a_idx, b_idx) = (p.saturating_sub(1), (p + 1).min(poses.len() - 1));
    let dt = (poses[b_idx].1 as f64 - poses[a_idx].1 as f64) * 1e-6;
    let acc = if dt > 0.0 {
        let (va, _) = velocity(poses, a_idx);
        let (vb, _) = velocity(poses, b_idx);
        [(vb[0] - va[0]) / dt, (vb[1] - va[1]) / dt]
    } else {
        [0.0; 2]
    };
    EgoMotion { velocity: to_ego(v), acceleration: to_ego(acc), yaw_rate }
}

/// The 13-value ego status (see the module docs).
fn ego_status(m: &EgoMotion, hist: Option<Pose2>, command: u8) -> [f64; EGO_STATUS_DIM] {
    let ([vx, vy], [ax, ay], yaw_rate) = (m.velocity, m.acceleration, m.yaw_rate);
    let speed = vx.hypot(vy);
    let h = hist.unwrap_or_default();
    let onehot = |c: u8| if command == c { 1.0 } else { 0.0 };
    [vx, vy, ax, ay, yaw_rate, speed, yaw_rate / speed.max(0.5), h.x, h.y, h.yaw, onehot(CMD_LEFT), onehot(CMD_RIGHT), onehot(CMD_STRAIGHT)]
}
