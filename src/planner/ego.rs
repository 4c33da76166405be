//! Ego-status vectors fed to the ego MLP (MODEL.md §7), computed from the per-frame `ego` field
//! of the token shards ([`crate::tokenize::EGO_FIELDS`]: global x, y, yaw, ego-frame vx, vy,
//! ax, ay, yaw rate, speed) and the PWM command (0 left, 1 right, 2 straight).
//!
//! - nuScenes style, 13 values (the layout of [`crate::data::nuscenes::planning`]): vx, vy, ax,
//!   ay, yaw rate, speed, curvature = yaw rate / max(speed, 0.5), the pose of the frame 0.5 s
//!   earlier in the current ego frame (dx, dy, dyaw; zeros at a clip start), command one-hot
//!   (left, right, straight).
//! - NAVSIM style, 8 values: vx, vy, ax, ay, driving command one-hot in NAVSIM's order
//!   (left, straight, right, unknown).

use crate::world::geom::wrap_angle;

pub const NUSCENES_EGO_DIM: usize = 13;
pub const NAVSIM_EGO_DIM: usize = 8;

/// One frame's row of the `ego` shard field.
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
    /// Row `f` of a flat `[T, 9]` field.
    pub fn from_field(ego: &[f32], f: usize) -> Self {
        let r: Vec<f64> = ego[f * crate::tokenize::EGO_FIELDS..(f + 1) * crate::tokenize::EGO_FIELDS].iter().map(|&v| v as f64).collect();
        Self { x: r[0], y: r[1], yaw: r[2], vx: r[3], vy: r[4], ax: r[5], ay: r[6], yaw_rate: r[7], speed: r[8] }
    }

    /// The pose of `other` in this row's ego frame: dx, dy, dyaw.
    pub fn relative(&self, other: &EgoRow) -> [f64; 3] {
        let (dx, dy) = (other.x - self.x, other.y - self.y);
        let (c, s) = (self.yaw.cos(), self.yaw.sin());
        [c * dx + s * dy, -s * dx + c * dy, wrap_angle(other.yaw - self.yaw)]
    }
}

/// The 13-value nuScenes-style ego status; `earlier` is the frame 0.5 s before, if in the clip.
pub fn nuscenes_ego_status(now: &EgoRow, earlier: Option<&EgoRow>, command: u8) -> Vec<f32> {
    let hist = earlier.map(|e| now.relative(e)).unwrap_or([0.0; 3]);
    let mut v = vec![now.vx, now.vy, now.ax, now.ay, now.yaw_rate, now.speed, now.yaw_rate / now.speed.max(0.5), hist[0], hist[1], hist[2]];
    v.extend((0..3u8).map(|c| f64::from(c == command)));
    v.into_iter().map(|x| x as f32).collect()
}

/// The 8-value NAVSIM-style ego vector.
pub fn navsim_ego_status(now: &EgoRow, command: u8) -> Vec<f32> {
    // PWM commands 0 left, 1 right, 2 straight → NAVSIM slots left 0, straight 1, right 2.
    let slot = match command {
        0 => 0,
        1 => 2,
        2 => 1,
        _ => 3,
    };
    let mut v = vec![now.vx, now.vy, now.ax, now.ay];
    v.extend((0..4).map(|c| f64::from(c == slot)));
    v.into_iter().map(|x| x as f32).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(x: f64, y: f64, yaw: f64, speed: f64) -> EgoRow {
        EgoRow { x, y, yaw, vx: speed, vy: 0.0, ax: 0.5, ay: 0.1, yaw_rate: 0.2, speed }
    }

    #[test]
    fn nuscenes_vector_layout() {
        let now = row(10.0, 5.0, std::f64::consts::FRAC_PI_2, 4.0);
        let before = row(10.0, 3.0, std::f64::consts::FRAC_PI_2, 4.0);
        let v = nuscenes_ego_status(&now, Some(&before), 1);
        assert_eq!(v.len(), NUSCENES_EGO_DIM);
        assert!((v[6] - 0.05).abs() < 1e-6, "curvature = yaw rate / speed");
        // 2 m behind, heading north: dx = −2 in the ego frame.
        assert!((v[7] + 2.0).abs() < 1e-5 && v[8].abs() < 1e-5 && v[9].abs() < 1e-6);
        assert_eq!(&v[10..], &[0.0, 1.0, 0.0]);
        assert_eq!(&nuscenes_ego_status(&now, None, 2)[7..], &[0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn navsim_command_order() {
        let now = row(0.0, 0.0, 0.0, 3.0);
        assert_eq!(&navsim_ego_status(&now, 1)[4..], &[0.0, 0.0, 1.0, 0.0]);
        assert_eq!(&navsim_ego_status(&now, 2)[4..], &[0.0, 1.0, 0.0, 0.0]);
        assert_eq!(navsim_ego_status(&now, 0).len(), NAVSIM_EGO_DIM);
    }
}
