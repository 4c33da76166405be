//! Export of synthetic scenes in the NAVSIM / OpenScene layout (docs/data/navsim.md): each
//! scene becomes one log pickle `navsim_logs/<split>/<log>.pkl` (a list of frame dicts at 2 Hz
//! with numpy arrays, written by pwm's pickle writer as Python would), its CAM_F0 frames become
//! `sensor_blobs/<split>/<log>/CAM_F0/<token>.jpg`, and `scene_filters/<split>.yaml` is a NAVSIM
//! scene filter over the logs.
//!
//! Frames: every simulated frame 0.5 s apart, the truth-only tail included (so a default scene
//! of 40 frames + 4 s tail at 12 Hz gives 15 log frames, one more than a NAVSIM scene needs).
//! Conventions as OpenScene writes them: 16-hex-digit tokens; timestamps in µs; quaternions
//! (w, x, y, z); `gt_boxes` (x, y, z, l, w, h, yaw) in the frame's ego frame; `gt_velocity_3d`
//! in the lidar frame (here rotated like the ego frame); nuPlan category names. The lidar sits
//! at [`LIDAR_MOUNT`] without rotation. All 8 camera entries are written (NAVSIM's loader needs
//! every key) with nominal headings, but only CAM_F0 images exist. The driving command follows
//! OpenScene's rule on the synthetic route: the route's centre line 20 m ahead, ≥ 2 m to the
//! left ⇒ left, ≥ 2 m to the right ⇒ right, else forward.

use super::agents::ObjectClass;
use super::camera::{Camera, CAMERA_MOUNT};
use super::config::SynthConfig;
use super::geom::{quat_to_matrix, yaw_to_quat};
use super::nuscenes_export::timestamp_us;
use super::render::RenderOptions;
use super::scene::{scene_name, SceneSim};
use super::writer::write_jpeg;
use super::navsim_filter::SceneFilter;
use crate::io::pickle::{self, NdArray, Value};
use anyhow::{anyhow, Context, Result};
use indicatif::ProgressBar;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::Path;

/// Lidar position in the ego frame (m); its axes are the ego's.
pub const LIDAR_MOUNT: [f64; 3] = [1.5, 0.0, 1.8];
/// Route look-ahead (m) and lateral threshold (m) of the driving command (OpenScene's values).
pub const COMMAND_LOOKAHEAD_M: f64 = 20.0;
/// See [`COMMAND_LOOKAHEAD_M`].
pub const COMMAND_LATERAL_M: f64 = 2.0;
/// The eight nuPlan cameras and the nominal heading (degrees, left positive) written for each.
const CAMERAS: [(&str, f64); 8] =
    [("CAM_F0", 0.0), ("CAM_L0", 55.0), ("CAM_L1", 90.0), ("CAM_L2", 125.0), ("CAM_R0", -55.0), ("CAM_R1", -90.0), ("CAM_R2", -125.0), ("CAM_B0", 180.0)];

/// Options of the NAVSIM-layout exporter.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct NavsimExportConfig {
    /// Split folder under `navsim_logs/` and `sensor_blobs/`.
    pub split: String,
    /// JPEG quality (1–100) of the CAM_F0 frames.
    pub jpeg_quality: u8,
    /// Objects within this distance (m) of the ego are annotated.
    pub annotation_radius_m: f64,
    /// The scene filter lists every n-th scene token (1 = all), so that it actually filters.
    pub filter_every: usize,
}

impl Default for NavsimExportConfig {
    fn default() -> Self {
        NavsimExportConfig { split: "synthetic".into(), jpeg_quality: 90, annotation_radius_m: 50.0, filter_every: 2 }
    }
}

impl NavsimExportConfig {
    /// Range checks (called by [`SynthConfig::validate`]).
    pub fn validate(&self) -> Result<()> {
        if !(1..=100).contains(&self.jpeg_quality) {
            anyhow::bail!("synth.navsim.jpeg_quality = {} must lie in 1..=100", self.jpeg_quality);
        }
        if self.filter_every == 0 {
            anyhow::bail!("synth.navsim.filter_every must be at least 1");
        }
        if self.split.is_empty() || self.split.contains(['/', '\\']) {
            anyhow::bail!("synth.navsim.split = {:?} must be a plain folder name", self.split);
        }
        Ok(())
    }
}

/// A deterministic 16-hex-digit token (the length of OpenScene's).
pub fn token(seed: u64, what: &str) -> String {
    let mut h = Sha256::new();
    h.update(b"pwm-navsim");
    h.update(seed.to_le_bytes());
    h.update(what.as_bytes());
    h.finalize().iter().take(8).map(|b| format!("{b:02x}")).collect()
}

/// Token of log frame `k` of scene `index`.
pub fn frame_token(seed: u64, index: usize, k: usize) -> String {
    token(seed, &format!("frame {index} {k}"))
}

/// Log name of scene `index`.
pub fn log_name(seed: u64, index: usize) -> String {
    format!("pwm-synth-{seed}-{index:04}")
}

/// Writes the export; returns the number of CAM_F0 images written.
pub fn write(out: &Path, cfg: &SynthConfig, bar: &ProgressBar) -> Result<usize> {
    let n = &cfg.navsim;
    let logs_dir = out.join("navsim_logs").join(&n.split);
    let filters_dir = out.join("scene_filters");
    for d in [&logs_dir, &filters_dir] {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let per_log: Vec<Vec<String>> = (0..cfg.scenes)
        .into_par_iter()
        .map(|i| -> Result<_> {
            let tokens = write_log(out, cfg, i)?;
            bar.inc(1);
            Ok(tokens)
        })
        .collect::<Result<_>>()?;
    let frames = per_log.iter().map(Vec::len).sum();
    let mut filter = SceneFilter { frame_interval: Some(1), ..SceneFilter::default() };
    let (h, total) = (filter.num_history_frames, filter.num_frames());
    let scene_tokens: Vec<String> =
        per_log.iter().flat_map(|t| t.windows(total).map(|w| w[h - 1].clone())).step_by(n.filter_every).collect();
    filter.log_names = Some((0..cfg.scenes).map(|i| log_name(cfg.seed, i)).collect());
    filter.tokens = Some(scene_tokens);
    let path = filters_dir.join(format!("{}.yaml", n.split));
    std::fs::write(&path, filter.to_yaml()).with_context(|| format!("writing scene filter {}", path.display()))?;
    Ok(frames)
}

fn f64s(shape: &[usize], values: &[f64]) -> Value {
    Value::Array(NdArray::from_f64(shape.to_vec(), values).expect("shape matches the values"))
}

fn floats(values: &[f64]) -> Value {
    Value::List(values.iter().map(|&v| Value::Float(v)).collect())
}

fn text(s: impl Into<String>) -> Value {
    Value::Str(s.into())
}

fn matrix4(r: [[f64; 3]; 3], t: [f64; 3]) -> [[f64; 4]; 4] {
    let mut m = [[0.0; 4]; 4];
    for i in 0..3 {
        m[i][..3].copy_from_slice(&r[i]);
        m[i][3] = t[i];
    }
    m[3][3] = 1.0;
    m
}

fn matmul4(a: &[[f64; 4]; 4], b: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    let mut m = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            m[i][j] = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

fn array4(m: &[[f64; 4]; 4]) -> Value {
    f64s(&[4, 4], &m.concat())
}

/// nuPlan's category name of a synthetic class.
fn nuplan_name(c: ObjectClass) -> &'static str {
    match c {
        ObjectClass::Car | ObjectClass::Truck => "vehicle",
        ObjectClass::Pedestrian => "pedestrian",
        ObjectClass::TrafficCone => "traffic_cone",
        ObjectClass::Barrier => "barrier",
    }
}

/// One-hot (left, forward, right, unknown) from the route ahead of progress `s`.
fn driving_command(ss: &SceneSim, s: f64) -> [i64; 4] {
    let map = &ss.sim.map;
    let here = map.pose_at(s);
    let ahead = map.pose_at((s + COMMAND_LOOKAHEAD_M).min(map.length()));
    let (_, lateral) = here.to_local(ahead.x, ahead.y);
    if lateral >= COMMAND_LATERAL_M {
        [1, 0, 0, 0]
    } else if lateral <= -COMMAND_LATERAL_M {
        [0, 0, 1, 0]
    } else {
        [0, 1, 0, 0]
    }
}

/// The `cams` dict: every camera's calibration, CAM_F0's data path pointing at a real image.
fn cameras(log: &str, tok: &str, cam: &Camera) -> Value {
    let cam_to_ego = quat_to_matrix(Camera::rotation_quat());
    let intrinsic = cam.intrinsic();
    Value::dict(CAMERAS.map(|(name, yaw_deg)| {
        let (c, s) = (yaw_deg.to_radians().cos(), yaw_deg.to_radians().sin());
        let turn = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
        let rot: Vec<f64> = (0..3).flat_map(|i| (0..3).map(move |j| (0..3).map(|k| turn[i][k] * cam_to_ego[k][j]).sum::<f64>())).collect();
        let mount = [c * CAMERA_MOUNT[0] - s * CAMERA_MOUNT[1], s * CAMERA_MOUNT[0] + c * CAMERA_MOUNT[1], CAMERA_MOUNT[2]];
        let translation: Vec<f64> = (0..3).map(|i| mount[i] - LIDAR_MOUNT[i]).collect();
        let entry = Value::dict([
            ("data_path", text(format!("{log}/{name}/{tok}.jpg"))),
            ("sensor2lidar_rotation", f64s(&[3, 3], &rot)),
            ("sensor2lidar_translation", f64s(&[3], &translation)),
            ("cam_intrinsic", f64s(&[3, 3], &intrinsic.concat())),
            ("distortion", f64s(&[5], &[0.0; 5])),
        ]);
        (name, entry)
    }))
}

/// Writes scene `i` as one log (pickle + CAM_F0 JPEGs); returns its frame tokens in order.
fn write_log(out: &Path, cfg: &SynthConfig, i: usize) -> Result<Vec<String>> {
    let n = &cfg.navsim;
    let seed = cfg.seed;
    let ss = SceneSim::new(cfg, i).with_context(|| format!("generating synthetic scene {i}"))?;
    let log = log_name(seed, i);
    let img_dir = out.join("sensor_blobs").join(&n.split).join(&log).join("CAM_F0");
    std::fs::create_dir_all(&img_dir).with_context(|| format!("creating {}", img_dir.display()))?;
    let sim_frames: Vec<usize> = (0..ss.len()).step_by(cfg.frames_per_waypoint()).collect();
    let tokens: Vec<String> = (0..sim_frames.len()).map(|k| frame_token(seed, i, k)).collect();
    let scene_token = token(seed, &format!("scene {i}"));
    let roadblocks = Value::List((0..ss.sim.map.pieces.len()).map(|p| text(format!("{}", 1000 * (i + 1) + p))).collect());
    let lidar2ego = matrix4(quat_to_matrix([1.0, 0.0, 0.0, 0.0]), LIDAR_MOUNT);
    let mut frames = Vec::with_capacity(sim_frames.len());
    for (k, &f) in sim_frames.iter().enumerate() {
        let truth = ss.truth(cfg, f)?;
        let tok = &tokens[k];
        let image = ss.render(f, &ss.camera_hi, RenderOptions::default())?.image;
        write_jpeg(&img_dir.join(format!("{tok}.jpg")), &image, n.jpeg_quality)?;
        let [x, y, yaw] = truth.ego_pose;
        let q = yaw_to_quat(yaw);
        let ego2global = matrix4(quat_to_matrix(q), [x, y, 0.0]);
        let [vx, vy] = truth.velocity;
        let [ax, ay] = truth.acceleration;
        let can_bus = [x, y, 0.0, q[0], q[1], q[2], q[3], ax, ay, 0.0, vx, vy, 0.0, 0.0, 0.0, truth.yaw_rate, 0.0, 0.0];
        let ego = super::geom::Pose2::new(x, y, yaw);
        let near: Vec<_> = truth.objects.iter().filter(|b| (b.global[0] - ego.x).hypot(b.global[1] - ego.y) <= n.annotation_radius_m).collect();
        let boxes: Vec<f64> = near.iter().flat_map(|b| b.ego).collect();
        let velocity: Vec<f64> = near.iter().flat_map(|b| [b.velocity_ego[0], b.velocity_ego[1], 0.0]).collect();
        let names: Vec<&str> = near.iter().map(|b| nuplan_name(b.class)).collect();
        let anns = Value::dict([
            ("gt_boxes", f64s(&[near.len(), 7], &boxes)),
            // `numpy.array([])` is float64, as in real logs without boxes.
            ("gt_names", if names.is_empty() { f64s(&[0], &[]) } else { Value::Array(NdArray::from_strings(&names)) }),
            ("gt_velocity_3d", f64s(&[near.len(), 3], &velocity)),
            ("instance_tokens", Value::List(near.iter().map(|b| text(token(seed, &format!("instance {i} {k} {}", b.id)))).collect())),
            ("track_tokens", Value::List(near.iter().map(|b| text(token(seed, &format!("track {i} {}", b.id)))).collect())),
        ]);
        let neighbour = |j: Option<usize>| j.and_then(|j| tokens.get(j)).map_or(Value::None, |t| text(t.clone()));
        let command = driving_command(&ss, ss.sim.ego[f].s);
        frames.push(Value::dict([
            ("token", text(tok.clone())),
            ("frame_idx", Value::Int(k as i64)),
            ("timestamp", Value::Int(timestamp_us(cfg, i, f) as i64)),
            ("log_name", text(log.clone())),
            ("log_token", text(token(seed, &format!("log {i}")))),
            ("scene_name", text(format!("log-{i:04}-{}", scene_name(i)))),
            ("scene_token", text(scene_token.clone())),
            ("map_location", text("pwm-synthetic")),
            ("roadblock_ids", roadblocks.clone()),
            ("vehicle_name", text("pwm-ego")),
            ("can_bus", f64s(&[18], &can_bus)),
            ("lidar_path", text(format!("{log}/MergedPointCloud/{tok}.pcd"))),
            ("lidar2ego_translation", f64s(&[3], &LIDAR_MOUNT)),
            ("lidar2ego_rotation", floats(&[1.0, 0.0, 0.0, 0.0])),
            ("ego2global_translation", f64s(&[3], &can_bus[..3])),
            ("ego2global_rotation", f64s(&[4], &can_bus[3..7])),
            ("ego_dynamic_state", floats(&[vx, vy, ax, ay])),
            ("traffic_lights", Value::List(Vec::new())),
            ("driving_command", Value::Array(NdArray::from_i64(vec![4], &command).map_err(|e| anyhow!(e))?)),
            ("cams", cameras(&log, tok, &ss.camera_hi)),
            ("sample_prev", neighbour(k.checked_sub(1))),
            ("sample_next", neighbour(Some(k + 1))),
            ("ego2global", array4(&ego2global)),
            ("lidar2ego", array4(&lidar2ego)),
            ("lidar2global", array4(&matmul4(&ego2global, &lidar2ego))),
            ("anns", anns),
        ]));
    }
    pickle::save(&out.join("navsim_logs").join(&n.split).join(format!("{log}.pkl")), &Value::List(frames))?;
    Ok(tokens)
}
