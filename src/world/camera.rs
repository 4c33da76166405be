//! The front camera: nuScenes CAM_FRONT intrinsics resized and centre-cropped to the render
//! size (PWM's own preprocessing), mounted 1.7 m ahead of the rear axle and 1.5 m up, looking
//! straight forward.
//!
//! Frames: ego (x forward, y left, z up, rear axle on the ground); camera (x right, y down,
//! z forward), as nuScenes' camera convention.

use super::config::Resolution;
use super::geom::{matrix_to_quat, Pose2};

/// nuScenes CAM_FRONT image width.
pub const NUSC_WIDTH: f64 = 1600.0;
/// nuScenes CAM_FRONT image height.
pub const NUSC_HEIGHT: f64 = 900.0;
/// nuScenes CAM_FRONT focal length (pixels, fx = fy).
pub const NUSC_F: f64 = 1266.417;
/// nuScenes CAM_FRONT principal point x.
pub const NUSC_CX: f64 = 816.267;
/// nuScenes CAM_FRONT principal point y.
pub const NUSC_CY: f64 = 491.507;
/// Camera position in the ego frame (m).
pub const CAMERA_MOUNT: [f64; 3] = [1.7, 0.0, 1.5];
/// Nearest depth drawn (m).
pub const NEAR_PLANE: f64 = 0.3;

/// Scale and crop offsets that map a `src_w × src_h` image onto `dst` by resizing so that the
/// destination is covered, then cropping the centre: returns `(scale, crop_x, crop_y)`.
pub fn resize_crop_params(src_w: f64, src_h: f64, dst: Resolution) -> (f64, f64, f64) {
    let scale = (dst.width as f64 / src_w).max(dst.height as f64 / src_h);
    let crop_x = (src_w * scale - dst.width as f64) / 2.0;
    let crop_y = (src_h * scale - dst.height as f64) / 2.0;
    (scale, crop_x, crop_y)
}

/// A pinhole camera at a render resolution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Focal length x (pixels).
    pub fx: f64,
    /// Focal length y (pixels).
    pub fy: f64,
    /// Principal point x (pixels, from the left edge).
    pub cx: f64,
    /// Principal point y (pixels, from the top edge).
    pub cy: f64,
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
}

impl Camera {
    /// nuScenes CAM_FRONT intrinsics resized + centre-cropped to `res`.
    pub fn for_resolution(res: Resolution) -> Self {
        let (scale, ox, oy) = resize_crop_params(NUSC_WIDTH, NUSC_HEIGHT, res);
        Camera {
            fx: NUSC_F * scale,
            fy: NUSC_F * scale,
            cx: NUSC_CX * scale - ox,
            cy: NUSC_CY * scale - oy,
            width: res.width,
            height: res.height,
        }
    }

    /// The 3 × 3 intrinsic matrix (row-major), as nuScenes' `camera_intrinsic`.
    pub fn intrinsic(&self) -> [[f64; 3]; 3] {
        [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]]
    }

    /// Rotation camera → ego as a (w, x, y, z) quaternion (≈ (0.5, −0.5, 0.5, −0.5)).
    pub fn rotation_quat() -> [f64; 4] {
        matrix_to_quat([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    }

    /// Ego-frame point → camera-frame point.
    pub fn ego_to_cam(p: [f64; 3]) -> [f64; 3] {
        [-(p[1] - CAMERA_MOUNT[1]), -(p[2] - CAMERA_MOUNT[2]), p[0] - CAMERA_MOUNT[0]]
    }

    /// World point → camera-frame point, for an ego at `ego` (rear axle on the ground).
    pub fn world_to_cam(ego: &Pose2, p: [f64; 3]) -> [f64; 3] {
        let (x, y) = ego.to_local(p[0], p[1]);
        Self::ego_to_cam([x, y, p[2]])
    }

    /// Pixel coordinates of a camera-frame point in front of the near plane.
    pub fn project(&self, c: [f64; 3]) -> Option<(f64, f64)> {
        if c[2] < NEAR_PLANE {
            return None;
        }
        Some((self.fx * c[0] / c[2] + self.cx, self.fy * c[1] / c[2] + self.cy))
    }

    /// Pixel of a world point seen from an ego at `ego`, if it is in front of the camera.
    pub fn project_world(&self, ego: &Pose2, p: [f64; 3]) -> Option<(f64, f64)> {
        self.project(Self::world_to_cam(ego, p))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pwm_crop_intrinsics() {
        let c = Camera::for_resolution(Resolution { height: 256, width: 448 });
        // 900 → 256 sets the scale (0.2844); the 455-pixel-wide resize is cropped to 448.
        assert!((c.fx - 1266.417 * 256.0 / 900.0).abs() < 1e-9);
        assert!((c.cy - 491.507 * 256.0 / 900.0).abs() < 1e-9);
        assert!((c.cx - (816.267 * 256.0 / 900.0 - (1600.0 * 256.0 / 900.0 - 448.0) / 2.0)).abs() < 1e-9);
        let lo = Camera::for_resolution(Resolution { height: 128, width: 224 });
        assert!((lo.fx * 2.0 - c.fx).abs() < 1e-9);
    }

    #[test]
    fn projection_of_a_point_ahead() {
        let c = Camera::for_resolution(Resolution { height: 256, width: 448 });
        let ego = Pose2::new(10.0, 5.0, 0.5);
        // A point 20 m ahead of the camera on the ground, straight ahead.
        let (x, y) = ego.to_parent(CAMERA_MOUNT[0] + 20.0, 0.0);
        let (u, v) = c.project_world(&ego, [x, y, 0.0]).unwrap();
        assert!((u - c.cx).abs() < 1e-9);
        assert!((v - (c.cy + c.fy * 1.5 / 20.0)).abs() < 1e-9);
        // A point to the left projects left of the principal point.
        let (x, y) = ego.to_parent(20.0, 3.0);
        assert!(c.project_world(&ego, [x, y, 1.5]).unwrap().0 < c.cx);
    }
}
