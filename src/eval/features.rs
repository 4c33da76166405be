//! The ego-status vectors a planner conditions on, computed from the synthetic world's truth in
//! exactly the layout the dataset readers produce, so that a planner fine-tuned on the synthetic
//! world, the ego-status MLP baseline and the evaluation all see the same numbers.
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
pub const EGO_STATUS_13: usize = crate::data::nuscenes::EGO_STATUS_DIM;
/// Length of [`navsim_ego_8`].
pub const NAVSIM_EGO_8: usize = 8;

/// The nuScenes-style ego status of frame `now` (see the module docs). `half_second_ago` is
/// the truth of the frame 0.5 s earlier (`None` at a scene start, which zeroes `hist_*`, as the
/// nuScenes reader does for a scene's first keyframe).
pub fn ego_status_13(now: &FrameTruth, half_second_ago: Option<&FrameTruth>) -> [f32; EGO_STATUS_13] {
    let [vx, vy] = now.velocity;
    let [ax, ay] = now.acceleration;
    let speed = vx.hypot(vy);
    let pose = |t: &FrameTruth| Pose2::new(t.ego_pose[0], t.ego_pose[1], t.ego_pose[2]);
    let hist = half_second_ago.map(|p| pose(now).relative(&pose(p))).unwrap_or_default();
    let onehot = |c: u8| if now.command == c { 1.0 } else { 0.0 };
    let v = [
        vx,
        vy,
        ax,
        ay,
        now.yaw_rate,
        speed,
        now.yaw_rate / speed.max(0.5),
        hist.x,
        hist.y,
        hist.yaw,
        onehot(CMD_LEFT),
        onehot(CMD_RIGHT),
        onehot(CMD_STRAIGHT),
    ];
    v.map(|x| x as f32)
}

/// NAVSIM's 8-value ego status of frame `now`: velocity, acceleration, command one-hot (left,
/// straight, right, unknown). The synthetic world always knows its command, so `unknown` is 0.
pub fn navsim_ego_8(now: &FrameTruth) -> [f32; NAVSIM_EGO_8] {
    let onehot = |c: u8| if now.command == c { 1.0 } else { 0.0 };
    let [vx, vy] = now.velocity;
    let [ax, ay] = now.acceleration;
    [vx, vy, ax, ay, onehot(CMD_LEFT), onehot(CMD_STRAIGHT), onehot(CMD_RIGHT), 0.0].map(|x| x as f32)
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
}
