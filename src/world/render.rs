//! Frame rendering: sky gradient and ground by inverse projection (see `ground`), then object
//! shadows, then every box part (vehicles, pedestrians, cones, barriers, roadside buildings) as a
//! shaded cuboid, far to near (painter's algorithm, back faces culled). Resolution-generic: the
//! camera decides the size.

use super::agents::ObjectClass;
use super::camera::{Camera, CAMERA_MOUNT, NEAR_PLANE};
use super::geom::Pose2;
use super::ground::{mix, Footprint, Ground};
use super::raster::{clip_near, fill_polygon};
use super::sim::Simulation;
use super::style::{Rgb, Style};
use image::RgbImage;

/// Id written to the id buffer for unannotated scenery.
pub const SCENERY_ID: u32 = u32::MAX;
/// Ground beyond this forward distance (m) is pure fog.
const MAX_GROUND_DISTANCE: f64 = 3000.0;
/// Objects and scenery beyond this distance (m) are not drawn.
const MAX_OBJECT_DISTANCE: f64 = 400.0;

/// What to draw and return.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RenderOptions {
    /// Draw the annotated objects (tests render without them to compare).
    pub objects: bool,
    /// Also return the per-pixel id buffer (object id + 1, 0 = ground/sky, [`SCENERY_ID`]).
    pub ids: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions { objects: true, ids: false }
    }
}

/// A rendered frame.
pub struct Rendered {
    /// The image.
    pub image: RgbImage,
    /// Per-pixel id buffer (row-major), if requested.
    pub ids: Option<Vec<u32>>,
}

/// One cuboid to draw.
struct Part {
    /// Box-centre ground position, yaw, and vertical extent.
    pose: Pose2,
    /// Length, width.
    lw: [f64; 2],
    /// Bottom and top height.
    z: [f64; 2],
    color: Rgb,
    id: u32,
}

/// Per-scene renderer state (ground regions and style).
pub struct Renderer {
    ground: Ground,
    style: Style,
}

impl Renderer {
    /// Builds the renderer of a simulated scene.
    pub fn new(sim: &Simulation, style: Style) -> Self {
        Renderer { ground: Ground::new(&sim.map), style }
    }

    /// Renders frame `f` of `sim` through `cam`.
    pub fn render(&self, sim: &Simulation, f: usize, cam: &Camera, opts: RenderOptions) -> Rendered {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let ego = sim.ego[f].pose;
        let mut buf = vec![[0f32; 3]; w * h];
        let mut ids = opts.ids.then(|| vec![0u32; w * h]);
        self.sky_and_ground(&ego, cam, &mut buf);
        let mut parts = Vec::new();
        if opts.objects {
            for o in &sim.objects[f] {
                push_parts(&mut parts, o.class, o.pose, o.size, o.color, o.id as u32 + 1);
            }
            self.shadows(&ego, cam, &parts, &mut buf);
        }
        for s in &sim.scenery {
            parts.push(Part { pose: s.pose, lw: [s.size[0], s.size[1]], z: [0.0, s.size[2]], color: to_rgb(s.color), id: SCENERY_ID });
        }
        self.draw_parts(&ego, cam, &mut parts, &mut buf, ids.as_deref_mut());
        let k = self.style.exposure;
        let image = RgbImage::from_fn(cam.width, cam.height, |x, y| {
            let c = buf[y as usize * w + x as usize];
            image::Rgb(c.map(|v| ((v * k).clamp(0.0, 1.0) * 255.0 + 0.5) as u8))
        });
        Rendered { image, ids }
    }

    fn sky_and_ground(&self, ego: &Pose2, cam: &Camera, buf: &mut [Rgb]) {
        let st = &self.style;
        let w = cam.width as usize;
        let cam_h = CAMERA_MOUNT[2];
        let (cx0, cy0) = ego.to_parent(CAMERA_MOUNT[0], CAMERA_MOUNT[1]);
        let (fx_, fy_) = ego.forward();
        let (lx_, ly_) = ego.left();
        let r = 450.0;
        let mut frame_cands = Vec::new();
        self.ground.candidates([cx0 - r, cy0 - r, cx0 + r, cy0 + r], &mut frame_cands);
        let mut row_cands = Vec::new();
        for row in 0..cam.height as usize {
            let t = row as f64 + 0.5 - cam.cy;
            let line = &mut buf[row * w..(row + 1) * w];
            if t <= 0.0 {
                // Sky: gradient by elevation angle.
                let elev = (-t / cam.fy).atan();
                let k = ((elev / 0.5).clamp(0.0, 1.0) as f32).powf(0.7);
                line.fill(mix(st.sky_horizon, st.sky_top, k));
                continue;
            }
            let z = cam.fy * cam_h / t;
            if z > MAX_GROUND_DISTANCE {
                line.fill(st.fog);
                continue;
            }
            let world = |col: f64| {
                let xr = (col - cam.cx) * z / cam.fx;
                (cx0 + fx_ * z - lx_ * xr, cy0 + fy_ * z - ly_ * xr)
            };
            let (ax, ay) = world(0.0);
            let (bx, by) = world(cam.width as f64);
            let pad = 1.0;
            let bb = [ax.min(bx) - pad, ay.min(by) - pad, ax.max(bx) + pad, ay.max(by) + pad];
            row_cands.clear();
            row_cands.extend(frame_cands.iter().copied().filter(|&i| self.ground.intersects(i, bb)));
            let fp = Footprint { lateral: z / cam.fx, longitudinal: (z * z / (cam.fy * cam_h)).min(1e4), cam_yaw: ego.yaw };
            let fog = 1.0 - (-(z as f32) / st.fog_distance).exp();
            for (col, px) in line.iter_mut().enumerate() {
                let (x, y) = world(col as f64 + 0.5);
                let c = self.ground.shade(&row_cands, x, y, fp, st);
                *px = mix(c, st.fog, fog);
            }
        }
    }

    fn shadows(&self, ego: &Pose2, cam: &Camera, parts: &[Part], buf: &mut [Rgb]) {
        let sun = self.style.sun;
        let horiz = (sun[0].hypot(sun[1])).max(1e-6);
        for p in parts.iter().filter(|p| p.z[0] < 0.05) {
            let dist = (p.pose.x - ego.x).hypot(p.pose.y - ego.y);
            if dist > 80.0 {
                continue;
            }
            // Shadow footprint shifted away from the sun, longer for a low sun.
            let shift = (p.z[1] * 0.25 * horiz / sun[2].max(0.2)).min(2.0);
            let (sx, sy) = (-sun[0] / horiz * shift, -sun[1] / horiz * shift);
            let [l, wd] = [p.lw[0] + 0.3, p.lw[1] + 0.3];
            let quad: Vec<[f64; 3]> = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
                .iter()
                .map(|&(a, b)| {
                    let (x, y) = p.pose.to_parent(a * l / 2.0, b * wd / 2.0);
                    Camera::world_to_cam(ego, [x + sx, y + sy, 0.0])
                })
                .collect();
            let w = cam.width as usize;
            let pts = project_poly(cam, &quad);
            fill_polygon(&pts, cam.width, cam.height, |x, y| {
                let px = &mut buf[y as usize * w + x as usize];
                *px = px.map(|v| v * 0.55);
            });
        }
    }

    fn draw_parts(&self, ego: &Pose2, cam: &Camera, parts: &mut [Part], buf: &mut [Rgb], mut ids: Option<&mut [u32]>) {
        let (camx, camy) = ego.to_parent(CAMERA_MOUNT[0], CAMERA_MOUNT[1]);
        let cam_pos = [camx, camy, CAMERA_MOUNT[2]];
        let dist = |p: &Part| (p.pose.x - camx).hypot(p.pose.y - camy);
        parts.sort_by(|a, b| dist(b).partial_cmp(&dist(a)).unwrap_or(std::cmp::Ordering::Equal));
        let st = &self.style;
        let w = cam.width as usize;
        for p in parts.iter() {
            let d = dist(p);
            if d > MAX_OBJECT_DISTANCE {
                continue;
            }
            let (c, s) = (p.pose.yaw.cos(), p.pose.yaw.sin());
            let [l, wd] = [p.lw[0] / 2.0, p.lw[1] / 2.0];
            let corner = |a: f64, b: f64, z: f64| {
                let (x, y) = p.pose.to_parent(a * l, b * wd);
                [x, y, z]
            };
            let (z0, z1) = (p.z[0], p.z[1]);
            // (outward normal, four corners) of the five faces that can face an above-ground camera.
            let faces: [([f64; 3], [[f64; 3]; 4]); 5] = [
                ([c, s, 0.0], [corner(1.0, -1.0, z0), corner(1.0, 1.0, z0), corner(1.0, 1.0, z1), corner(1.0, -1.0, z1)]),
                ([-c, -s, 0.0], [corner(-1.0, 1.0, z0), corner(-1.0, -1.0, z0), corner(-1.0, -1.0, z1), corner(-1.0, 1.0, z1)]),
                ([-s, c, 0.0], [corner(1.0, 1.0, z0), corner(-1.0, 1.0, z0), corner(-1.0, 1.0, z1), corner(1.0, 1.0, z1)]),
                ([s, -c, 0.0], [corner(-1.0, -1.0, z0), corner(1.0, -1.0, z0), corner(1.0, -1.0, z1), corner(-1.0, -1.0, z1)]),
                ([0.0, 0.0, 1.0], [corner(-1.0, -1.0, z1), corner(1.0, -1.0, z1), corner(1.0, 1.0, z1), corner(-1.0, 1.0, z1)]),
            ];
            let fog = 1.0 - (-(d as f32) / st.fog_distance).exp();
            for (n, quad) in faces.iter() {
                let fc = [0, 1, 2].map(|k| quad.iter().map(|q| q[k]).sum::<f64>() / 4.0);
                let to_cam = [cam_pos[0] - fc[0], cam_pos[1] - fc[1], cam_pos[2] - fc[2]];
                if n[0] * to_cam[0] + n[1] * to_cam[1] + n[2] * to_cam[2] <= 0.0 {
                    continue;
                }
                let lambert = (n[0] * st.sun[0] + n[1] * st.sun[1] + n[2] * st.sun[2]).max(0.0) as f32;
                let k = st.ambient + st.diffuse * lambert + if n[2] > 0.5 { 0.08 } else { 0.0 };
                let col = mix(p.color.map(|v| v * k), st.fog, fog);
                let cam_quad: Vec<[f64; 3]> = quad.iter().map(|q| Camera::world_to_cam(ego, *q)).collect();
                let pts = project_poly(cam, &cam_quad);
                let id = p.id;
                fill_polygon(&pts, cam.width, cam.height, |x, y| {
                    let i = y as usize * w + x as usize;
                    buf[i] = col;
                    if let Some(ids) = ids.as_deref_mut() {
                        ids[i] = id;
                    }
                });
            }
        }
    }
}

/// Near-clips a camera-space polygon and projects it to pixels.
fn project_poly(cam: &Camera, poly: &[[f64; 3]]) -> Vec<(f64, f64)> {
    clip_near(poly, NEAR_PLANE).into_iter().filter_map(|c| cam.project(c)).collect()
}

fn to_rgb(c: [u8; 3]) -> Rgb {
    c.map(|v| v as f32 / 255.0)
}

/// Splits an object's box into the cuboids that make it look like its class (the annotated box
/// is their bounding box, and its centre always lies inside the largest part).
fn push_parts(parts: &mut Vec<Part>, class: ObjectClass, pose: Pose2, size: [f64; 3], color: [u8; 3], id: u32) {
    let [l, w, h] = size;
    let base = to_rgb(color);
    let shifted = |dx: f64| {
        let (x, y) = pose.to_parent(dx, 0.0);
        Pose2::new(x, y, pose.yaw)
    };
    match class {
        ObjectClass::Car => {
            parts.push(Part { pose, lw: [l, w], z: [0.0, 0.58 * h], color: base, id });
            let glass = mix(base, [0.12, 0.14, 0.18], 0.7);
            parts.push(Part { pose: shifted(-0.05 * l), lw: [0.55 * l, 0.88 * w], z: [0.58 * h, h], color: glass, id });
        }
        ObjectClass::Truck => {
            let cargo = 0.72 * l;
            parts.push(Part { pose: shifted(-l / 2.0 + cargo / 2.0), lw: [cargo, w], z: [0.0, h], color: base, id });
            let cab = l - cargo - 0.2;
            let cab_col = mix(base, [0.2, 0.2, 0.25], 0.35);
            parts.push(Part { pose: shifted(l / 2.0 - cab / 2.0), lw: [cab, 0.95 * w], z: [0.0, 0.8 * h], color: cab_col, id });
        }
        ObjectClass::Pedestrian => {
            parts.push(Part { pose, lw: [0.6 * l, 0.8 * w], z: [0.0, 0.45 * h], color: [0.15, 0.15, 0.2], id });
            parts.push(Part { pose, lw: [l, w], z: [0.45 * h, 0.86 * h], color: base, id });
            parts.push(Part { pose, lw: [0.45 * l, 0.45 * w], z: [0.86 * h, h], color: [0.85, 0.68, 0.55], id });
        }
        ObjectClass::TrafficCone | ObjectClass::Barrier => {
            parts.push(Part { pose, lw: [l, w], z: [0.0, h], color: base, id });
        }
    }
}
