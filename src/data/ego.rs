//! The ego row of token shards (the `ego` field, [`EgoRow`]) and the ego-status vectors a
//! planner conditions on, computed from it or from the synthetic world's truth in exactly the
//! layout the dataset readers produce, so that a planner fine-tuned on the synthetic world, the
//! ego-status MLP baseline and the evaluation all see the same numbers.
//!
//! - [`ego_status_13`]: the nuScenes-style 13-vector of [`crate::data::nuscenes::planning`]:
//!   `[vx, vy, ax, ay, yaw_rate, speed, curvature = yaw_rate / max(speed, 0.5), hist_dx,
//!   hist_dy, hist_dyaw, cmd_left, cmd_right, cmd_straight]`, everything in the current ego frame
//!   (x forward, y left; m, m/s, m/s², rad, rad/s); `hist_*` is the pose 0.5 s earlier in the
//!   current frame (0 at a scene start); the command one-hot is in PWM order (left, right,
//!   straight).
//! - [`navsim_ego_8`]: NAVSIM's `ego_dynamic_state + driving_command` 8-vector: `[vx, vy, ax, ay,
//!   cmd_left, cmd_straight, cmd_right, cmd_unknown]` (NAVSIM's command order, which differs from
//!   PWM's).
//!
//! f32 because that is what goes into a tensor; the readers keep f64.

use crate::world::geom::Pose2;
use crate::world::truth::{FrameTruth, CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT};

/// Length of [`ego_status_13`] (equals `data::nuscenes::EGO_STATUS_DIM`).
pub const EGO_STATUS_13: usize = super::nuscenes::EGO_STATUS_DIM;
/// Length of [`navsim_ego_8`].
pub const NAVSIM_EGO_8: usize = 8;

/// Values per frame of the shards' `ego` field: the fields of [`EgoRow`], in its order.
pub const EGO_FIELDS: usize = 9;

/// The ego state a vector is computed from: global pose, ego-frame velocity and acceleration,
/// yaw rate and speed. The token shards store exactly these per frame ([`EGO_FIELDS`] values),
/// so fine-tuning and evaluation compute identical vectors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoRow {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub vx: f64,
    pub vy: f64,
    pub ax: f64,
    pub ay: f64,
    pub yaw_rate: f64,
    pub speed: f64,
}

impl EgoRow {
    /// The row of a frame's truth.
    pub fn from_truth(t: &FrameTruth) -> Self {
        let [x, y, yaw] = t.ego_pose;
        Self { x, y, yaw, vx: t.velocity[0], vy: t.velocity[1], ax: t.acceleration[0], ay: t.acceleration[1], yaw_rate: t.yaw_rate, speed: t.velocity[0].hypot(t.velocity[1]) }
    }

    /// The values stored in the shards' `ego` field, in its order.
    pub fn to_field(&self) -> [f32; EGO_FIELDS] {
        [self.x, self.y, self.yaw, self.vx, self.vy, self.ax, self.ay, self.yaw_rate, self.speed].map(|v| v as f32)
    }

    /// Row `f` of a flat `[T, EGO_FIELDS]` shard field.
    pub fn from_field(ego: &[f32], f: usize) -> Self {
        let n = EGO_FIELDS;
        let r: Vec<f64> = ego[f * n..(f + 1) * n].iter().map(|&v| v as f64).collect();
        Self { x: r[0], y: r[1], yaw: r[2], vx: r[3], vy: r[4], ax: r[5], ay: r[6], yaw_rate: r[7], speed: r[8] }
    }

    fn pose(&self) -> Pose2 {
        Pose2::new(self.x, self.y, self.yaw)
    }
}

/// The nuScenes-style ego status (see the module docs) of a row with command `command`;
/// `half_second_ago` is the row 0.5 s earlier (`None` at a scene start, which zeroes `hist_*`,
/// as the nuScenes reader does for a scene's first keyframe).
pub fn ego_status_13_of(now: &EgoRow, half_second_ago: Option<&EgoRow>, command: u8) -> [f32; EGO_STATUS_13] {
    let hist = half_second_ago.map(|p| now.pose().relative(&p.pose())).unwrap_or_default();
    let onehot = |c: u8| if command == c { 1.0 } else { 0.0 };
    let v = [
        now.vx,
        now.vy,
        now.ax,
        now.ay,
        now.yaw_rate,
        now.speed,
        now.yaw_rate / now.speed.max(0.5),
        hist.x,
        hist.y,
        hist.yaw,
        onehot(CMD_LEFT),
        onehot(CMD_RIGHT),
        onehot(CMD_STRAIGHT),
    ];
    v.map(|x| x as f32)
}

/// NAVSIM's 8-value ego status of a row: velocity, acceleration, command one-hot (left,
/// straight, right, unknown). The synthetic world always knows its command, so `unknown` is 0.
pub fn navsim_ego_8_of(now: &EgoRow, command: u8) -> [f32; NAVSIM_EGO_8] {
    let onehot = |c: u8| if command == c { 1.0 } else { 0.0 };
    [now.vx, now.vy, now.ax, now.ay, onehot(CMD_LEFT), onehot(CMD_STRAIGHT), onehot(CMD_RIGHT), 0.0].map(|x| x as f32)
}

/// [`ego_status_13_of`] on frame truths.
pub fn ego_status_13(now: &FrameTruth, half_second_ago: Option<&FrameTruth>) -> [f32; EGO_STATUS_13] {
    ego_status_13_of(&EgoRow::from_truth(now), half_second_ago.map(EgoRow::from_truth).as_ref(), now.command)
}

/// [`navsim_ego_8_of`] on a frame truth.
pub fn navsim_ego_8(now: &FrameTruth) -> [f32; NAVSIM_EGO_8] {
    navsim_ego_8_of(&EgoRow::from_truth(now), now.command)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{SceneSim, SynthConfig};

    #[test]
    fn features_follow_the_truth_and_their_layouts() {
        let cfg = SynthConfig { scenes: 1, frames_per_scene: 24, ..Default::default() };
        let sim = SceneSim::new(&cfg, 0).unwrap();
        let (t0, t6) = (sim.truth(&cfg, 0).unwrap(), sim.truth(&cfg, 6).unwrap());
        let s = ego_status_13(&t6, Some(&t0));
        assert!((s[5] as f64 - t6.speed).abs() < 1e-4);
        // the ego moved forward over the last 0.5 s, so the old pose lies behind it
        assert!(s[7] < -0.5 * 0.5 * cfg.ego_speed_min as f32, "hist_dx {}", s[7]);
        assert_eq!(s[10..13].iter().sum::<f32>(), 1.0);
        assert_eq!(s[10 + t6.command as usize], 1.0, "PWM order: left, right, straight");
        let first = ego_status_13(&t0, None);
        assert_eq!(&first[7..10], &[0.0, 0.0, 0.0]);
        let n = navsim_ego_8(&t6);
        assert_eq!(&n[..4], &s[..4]);
        let navsim_slot = match t6.command {
            CMD_LEFT => 4,
            CMD_STRAIGHT => 5,
            _ => 6,
        };
        assert_eq!(n[navsim_slot], 1.0);
        assert_eq!(n[4..].iter().sum::<f32>(), 1.0);
    }

    #[test]
    fn shard_rows_give_the_same_vectors_as_the_truth() {
        let cfg = SynthConfig { scenes: 1, frames_per_scene: 24, ..Default::default() };
        let sim = SceneSim::new(&cfg, 0).unwrap();
        let (t0, t6) = (sim.truth(&cfg, 0).unwrap(), sim.truth(&cfg, 6).unwrap());
        let field: Vec<f32> = [&t0, &t6].iter().flat_map(|t| EgoRow::from_truth(t).to_field()).collect();
        let (r0, r6) = (EgoRow::from_field(&field, 0), EgoRow::from_field(&field, 1));
        let (a, b) = (ego_status_13(&t6, Some(&t0)), ego_status_13_of(&r6, Some(&r0), t6.command));
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-3), "{a:?} vs {b:?}");
        assert_eq!(navsim_ego_8(&t6), navsim_ego_8_of(&r6, t6.command));
    }
}
