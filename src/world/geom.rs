//! Small 2-D/3-D geometry helpers shared by the synthetic world, its exporters and the readers:
//! planar poses, frame transforms, yaw ⇄ quaternion (w, x, y, z) conversions, interpolation and
//! deterministic per-purpose random streams.
//!
//! Conventions (docs/METRICS.md §1): the ego frame has x forward, y left, z up (metres); yaw is
//! counter-clockwise from the global x axis (radians).

use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};
use std::f64::consts::PI;

/// A planar pose: position and heading (yaw) in some parent frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose2 {
    /// x position (metres).
    pub x: f64,
    /// y position (metres).
    pub y: f64,
    /// Heading, counter-clockwise from the parent x axis (radians).
    pub yaw: f64,
}

impl Pose2 {
    /// A pose from its components.
    pub fn new(x: f64, y: f64, yaw: f64) -> Self {
        Self { x, y, yaw }
    }

    /// Unit vector along the heading.
    pub fn forward(&self) -> (f64, f64) {
        (self.yaw.cos(), self.yaw.sin())
    }

    /// Unit vector 90° to the left of the heading.
    pub fn left(&self) -> (f64, f64) {
        (-self.yaw.sin(), self.yaw.cos())
    }

    /// Maps a point given in this pose's local frame (x forward, y left) to the parent frame.
    pub fn to_parent(&self, lx: f64, ly: f64) -> (f64, f64) {
        let (c, s) = (self.yaw.cos(), self.yaw.sin());
        (self.x + c * lx - s * ly, self.y + s * lx + c * ly)
    }

    /// Maps a parent-frame point into this pose's local frame (x forward, y left).
    pub fn to_local(&self, px: f64, py: f64) -> (f64, f64) {
        let (c, s) = (self.yaw.cos(), self.yaw.sin());
        let (dx, dy) = (px - self.x, py - self.y);
        (c * dx + s * dy, -s * dx + c * dy)
    }

    /// Expresses `other` (a parent-frame pose) in this pose's local frame.
    pub fn relative(&self, other: &Pose2) -> Pose2 {
        let (x, y) = self.to_local(other.x, other.y);
        Pose2::new(x, y, wrap_angle(other.yaw - self.yaw))
    }
}

/// Wraps an angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let mut r = a % (2.0 * PI);
    if r <= -PI {
        r += 2.0 * PI;
    } else if r > PI {
        r -= 2.0 * PI;
    }
    r
}

/// Quaternion (w, x, y, z) of a rotation by `yaw` about the z axis.
pub fn yaw_to_quat(yaw: f64) -> [f64; 4] {
    [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]
}

/// Yaw (rotation about z) of a unit quaternion (w, x, y, z), as the heading of the rotated x axis
/// projected on the ground plane. Works for quaternions with small roll/pitch as in real logs.
pub fn quat_to_yaw(q: [f64; 4]) -> f64 {
    let [w, x, y, z] = q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// Rotation matrix (row-major) of a unit quaternion (w, x, y, z).
pub fn quat_to_matrix(q: [f64; 4]) -> [[f64; 3]; 3] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt().max(1e-12);
    let [w, x, y, z] = [q[0] / n, q[1] / n, q[2] / n, q[3] / n];
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// Unit quaternion (w, x, y, z) of a proper rotation matrix (row-major), Shepperd's method;
/// the sign is chosen so that w ≥ 0.
pub fn matrix_to_quat(m: [[f64; 3]; 3]) -> [f64; 4] {
    let tr = m[0][0] + m[1][1] + m[2][2];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
        [(m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s]
    } else if m[1][1] > m[2][2] {
        let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
        [(m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s]
    } else {
        let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
        [(m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s]
    };
    if q[0] < 0.0 {
        [-q[0], -q[1], -q[2], -q[3]]
    } else {
        q
    }
}

/// Smooth 0→1 ramp (cubic Hermite) of `t` clamped to [0, 1].
pub fn smoothstep(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Derivative of [`smoothstep`] with respect to `t` (0 outside [0, 1]).
pub fn smoothstep_deriv(t: f64) -> f64 {
    if !(0.0..=1.0).contains(&t) {
        return 0.0;
    }
    6.0 * t * (1.0 - t)
}

/// Linear interpolation.
pub fn lerp(a: f64, b: f64, t: f64) -> f64 {
    a + (b - a) * t
}

/// A deterministic random stream for one purpose (`"map"`, `"agents"`, …) of one scene of one
/// dataset seed. Separate streams keep, e.g., the map of a scene unchanged when only the agent
/// density changes.
pub fn rng_for(seed: u64, scene: usize, purpose: &str) -> ChaCha8Rng {
    let mut h = Sha256::new();
    h.update(seed.to_le_bytes());
    h.update((scene as u64).to_le_bytes());
    h.update(purpose.as_bytes());
    let digest = h.finalize();
    let mut key = [0u8; 32];
    key.copy_from_slice(&digest);
    ChaCha8Rng::from_seed(key)
}

/// Cheap deterministic hash noise in [0, 1) of an integer lattice cell (used for ground texture,
/// so texture is fixed to the world and moves consistently with the camera).
pub fn hash_noise(ix: i64, iy: i64, salt: u64) -> f64 {
    let mut h = (ix as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (iy as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ salt.wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_round_trip() {
        let p = Pose2::new(3.0, -2.0, 0.7);
        let (lx, ly) = p.to_local(10.0, 5.0);
        let (x, y) = p.to_parent(lx, ly);
        assert!((x - 10.0).abs() < 1e-12 && (y - 5.0).abs() < 1e-12);
        let q = Pose2::new(4.0, -1.0, 0.9);
        let r = p.relative(&q);
        let (bx, by) = p.to_parent(r.x, r.y);
        assert!((bx - 4.0).abs() < 1e-12 && (by + 1.0).abs() < 1e-12);
        assert!((r.yaw - 0.2).abs() < 1e-12);
    }

    #[test]
    fn quaternion_conversions() {
        for yaw in [-3.0, -1.0, 0.0, 0.5, 2.9] {
            let q = yaw_to_quat(yaw);
            assert!((quat_to_yaw(q) - yaw).abs() < 1e-12);
            let m = quat_to_matrix(q);
            let q2 = matrix_to_quat(m);
            assert!((quat_to_yaw(q2) - yaw).abs() < 1e-9);
        }
        // Camera (x right, y down, z forward) to ego (x forward, y left, z up): the nuScenes
        // CAM_FRONT calibration is close to (0.5, -0.5, 0.5, -0.5).
        let m = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]];
        let q = matrix_to_quat(m);
        for (a, b) in q.iter().zip([0.5, -0.5, 0.5, -0.5]) {
            assert!((a - b).abs() < 1e-12, "{q:?}");
        }
        let back = quat_to_matrix(q);
        for i in 0..3 {
            for j in 0..3 {
                assert!((back[i][j] - m[i][j]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn wrap() {
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-12);
        assert!((wrap_angle(2.0 * PI + 0.1) - 0.1).abs() < 1e-12);
    }
}
