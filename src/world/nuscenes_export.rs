//! Export of synthetic scenes in the nuScenes v1.0 layout: the 13 JSON tables under
//! `<out>/<version>/`, CAM_FRONT keyframes (at `keyframe_hz`, nuScenes: 2 Hz) as
//! `samples/CAM_FRONT/*.jpg`, the other frames as `sweeps/CAM_FRONT/*.jpg`, and one drivable-area
//! mask PNG per log under `maps/` (the devkit's `semantic_prior`, origin at global (0, 0)), and
//! the CAN bus expansion's `pose` messages (`can_bus/scene-NNNN_pose.json`, see [`can_pose_messages`];
//! scenes listed in `nuscenes.can_bus_missing_scenes` get none).
//!
//! Conventions written (as the devkit expects): tokens are 32 hex digits; timestamps in µs;
//! quaternions (w, x, y, z); `size = [width, length, height]`; translations global; ego poses
//! at the rear axle; `prev`/`next` empty strings at chain ends. One log, map and calibration per
//! scene. A sweep's `sample_token` names the nearest keyframe at or after it (else the last).

use super::agents::ObjectClass;
use super::camera::{Camera, CAMERA_MOUNT};
use super::config::SynthConfig;
use super::geom::{wrap_angle, yaw_to_quat, Pose2};
use super::raster::fill_polygon;
use super::scene::{generate_scene, Scene};
use super::writer::{write_jpeg, write_json};
use anyhow::{Context, Result};
use indicatif::ProgressBar;
use rayon::prelude::*;
use serde_json::{json, Value};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::Path;

/// The 13 table names, in the devkit's load order.
pub const TABLES: [&str; 13] = [
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
];
/// The camera channel written.
pub const CHANNEL: &str = "CAM_FRONT";
/// Attribute names written.
const ATTRIBUTES: [&str; 5] = ["vehicle.moving", "vehicle.stopped", "vehicle.parked", "pedestrian.moving", "pedestrian.standing"];
/// First scene's start time (µs); scenes start 1000 s apart.
const BASE_TIMESTAMP_US: u64 = 1_532_402_927_000_000;

/// A deterministic 32-hex-digit token.
pub fn token(seed: u64, what: &str) -> String {
    let mut h = Sha256::new();
    h.update(b"pwm-nuscenes");
    h.update(seed.to_le_bytes());
    h.update(what.as_bytes());
    h.finalize().iter().take(16).map(|b| format!("{b:02x}")).collect()
}

/// Timestamp (µs) of frame `f` of scene `index`.
pub fn timestamp_us(cfg: &SynthConfig, index: usize, f: usize) -> u64 {
    BASE_TIMESTAMP_US + index as u64 * 1_000_000_000 + (f as u64 * 1_000_000 + cfg.fps as u64 / 2) / cfg.fps as u64
}

/// Writes the whole export; returns the number of camera frames.
pub fn write(out: &Path, cfg: &SynthConfig, bar: &ProgressBar) -> Result<usize> {
    let version = &cfg.nuscenes.version;
    let can = if cfg.nuscenes.can_bus { Some(CAN_BUS_DIR) } else { None };
    for sub in ["samples/CAM_FRONT", "sweeps/CAM_FRONT", "maps", version.as_str()].into_iter().chain(can) {
        let d = out.join(sub);
        std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
    }
    let per_scene: Vec<BTreeMap<&'static str, Vec<Value>>> = (0..cfg.scenes)
        .into_par_iter()
        .map(|i| -> Result<_> {
            let scene = generate_scene(cfg, i)?;
            let t = scene_tables(out, cfg, &scene)?;
            if cfg.nuscenes.can_bus && !cfg.nuscenes.can_bus_missing_scenes.contains(&i) {
                let path = out.join(CAN_BUS_DIR).join(format!("{}_pose.json", scene.name));
                write_json(&path, &can_pose_messages(cfg, &scene))?;
            }
            bar.inc(1);
            Ok(t)
        })
        .collect::<Result<_>>()?;
    let mut tables: BTreeMap<&'static str, Vec<Value>> = TABLES.iter().map(|&t| (t, Vec::new())).collect();
    let seed = cfg.seed;
    for c in ObjectClass::ALL {
        let name = c.nuscenes_name();
        tables.get_mut("category").unwrap().push(json!({"token": token(seed, &format!("category {name}")), "name": name, "description": format!("synthetic {}", c.noun())}));
    }
    for a in ATTRIBUTES {
        tables.get_mut("attribute").unwrap().push(json!({"token": token(seed, &format!("attribute {a}")), "name": a, "description": a}));
    }
    for (tok, level) in [("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100")] {
        tables.get_mut("visibility").unwrap().push(json!({"token": tok, "level": level, "description": format!("visibility of whole object is {level}")}));
    }
    tables.get_mut("sensor").unwrap().push(json!({"token": token(seed, "sensor CAM_FRONT"), "channel": CHANNEL, "modality": "camera"}));
    for t in per_scene {
        for (name, rows) in t {
            tables.get_mut(name).unwrap().extend(rows);
        }
    }
    for (name, rows) in &tables {
        write_json(&out.join(version).join(format!("{name}.json")), rows)?;
    }
    Ok(cfg.scenes * cfg.frames_per_scene)
}

/// The CAN bus folder (the reader's `data::nuscenes::can_bus::CAN_BUS_DIR`, a layer above).
const CAN_BUS_DIR: &str = "can_bus";
/// Rate of the CAN bus pose messages (Hz), the real expansion's.
const CAN_POSE_HZ: u64 = 50;

/// A scene's CAN bus `pose` messages: every 1/50 s from the first frame's timestamp to the last
/// rendered frame's, from the world's truth (`pos` = the ego pose at z = 0, `orientation` its
/// yaw quaternion, `vel` / `accel` the ego-frame velocity and acceleration, `rotation_rate`
/// (0, 0, yaw rate); z components 0). Between two frames the truth is interpolated linearly
/// (the heading along the shorter arc); keyframes at 2 Hz fall on the 50 Hz grid, so the message
/// at a keyframe is that frame's truth itself.
pub fn can_pose_messages(cfg: &SynthConfig, scene: &Scene) -> Vec<Value> {
    let times: Vec<u64> = (0..scene.frames.len()).map(|f| timestamp_us(cfg, scene.index, f)).collect();
    let (Some(&first), Some(&last)) = (times.first(), times.last()) else { return Vec::new() };
    let step = 1_000_000 / CAN_POSE_HZ;
    (0..=(last - first) / step)
        .map(|k| {
            let utime = first + k * step;
            let f = times.partition_point(|&t| t <= utime) - 1;
            let a = &scene.frames[f].truth;
            let b = &scene.frames[(f + 1).min(times.len() - 1)].truth;
            let w = if f + 1 < times.len() { (utime - times[f]) as f64 / (times[f + 1] - times[f]) as f64 } else { 0.0 };
            let lerp = |x: f64, y: f64| x + w * (y - x);
            let yaw = a.ego_pose[2] + w * wrap_angle(b.ego_pose[2] - a.ego_pose[2]);
            json!({"utime": utime, "pos": [lerp(a.ego_pose[0], b.ego_pose[0]), lerp(a.ego_pose[1], b.ego_pose[1]), 0.0],
                "orientation": yaw_to_quat(yaw),
                "vel": [lerp(a.velocity[0], b.velocity[0]), lerp(a.velocity[1], b.velocity[1]), 0.0],
                "accel": [lerp(a.acceleration[0], b.acceleration[0]), lerp(a.acceleration[1], b.acceleration[1]), 0.0],
                "rotation_rate": [0.0, 0.0, lerp(a.yaw_rate, b.yaw_rate)]})
        })
        .collect()
}

/// Visibility token: in view and near ⇒ "4", in view ⇒ "3", out of the camera view ⇒ "1".
fn visibility(cam: &Camera, ego: &Pose2, b: &[f64; 7]) -> &'static str {
    let in_view = cam
        .project_world(ego, [b[0], b[1], b[2]])
        .is_some_and(|(u, v)| u >= 0.0 && v >= 0.0 && u < cam.width as f64 && v < cam.height as f64);
    let d = (b[0] - ego.x).hypot(b[1] - ego.y);
    match (in_view, d < 40.0) {
        (true, true) => "4",
        (true, false) => "3",
        _ => "1",
    }
}

/// Writes one scene's images and map mask, and returns its table rows.
fn scene_tables(out: &Path, cfg: &SynthConfig, scene: &Scene) -> Result<BTreeMap<&'static str, Vec<Value>>> {
    let seed = cfg.seed;
    let i = scene.index;
    let tok = |what: String| token(seed, &what);
    let mut t: BTreeMap<&'static str, Vec<Value>> = BTreeMap::new();
    let log_token = tok(format!("log {i}"));
    let calib_token = tok(format!("calib {i}"));
    let map_token = tok(format!("map {i}"));
    let logfile = format!("pwm-synth-{seed}-{i:04}");
    t.entry("log").or_default().push(json!({"token": log_token, "logfile": logfile, "vehicle": "pwm-ego",
        "date_captured": "2018-07-24", "location": "pwm-synthetic"}));
    let map_file = format!("maps/{map_token}.png");
    write_map_mask(&out.join(&map_file), scene, cfg.nuscenes.map_resolution_m)?;
    t.entry("map").or_default().push(json!({"token": map_token, "log_tokens": [log_token], "category": "semantic_prior", "filename": map_file}));
    let cam = scene.camera_hi;
    t.entry("calibrated_sensor").or_default().push(json!({"token": calib_token, "sensor_token": token(seed, "sensor CAM_FRONT"),
        "translation": CAMERA_MOUNT, "rotation": Camera::rotation_quat(), "camera_intrinsic": cam.intrinsic()}));

    let n = scene.frames.len();
    let every = (cfg.fps / cfg.nuscenes.keyframe_hz) as usize;
    let keyframes: Vec<usize> = (0..n).step_by(every).collect();
    let sample_tok = |k: usize| tok(format!("sample {i} {k}"));
    let sd_tok = |f: usize| tok(format!("sd {i} {f}"));
    let or_empty = |c: bool, s: String| if c { s } else { String::new() };
    for (k, &f) in keyframes.iter().enumerate() {
        t.entry("sample").or_default().push(json!({"token": sample_tok(k), "timestamp": timestamp_us(cfg, i, f),
            "prev": or_empty(k > 0, sample_tok(k.wrapping_sub(1))), "next": or_empty(k + 1 < keyframes.len(), sample_tok(k + 1)),
            "scene_token": tok(format!("scene {i}"))}));
    }
    for (f, frame) in scene.frames.iter().enumerate() {
        let ts = timestamp_us(cfg, i, f);
        let key = f % every == 0;
        let folder = if key { "samples" } else { "sweeps" };
        let filename = format!("{folder}/{CHANNEL}/{logfile}__{CHANNEL}__{ts}.jpg");
        write_jpeg(&out.join(&filename), &frame.hi, cfg.nuscenes.jpeg_quality)?;
        let [x, y, yaw] = frame.truth.ego_pose;
        let ego_tok = tok(format!("ego {i} {f}"));
        t.entry("ego_pose").or_default().push(json!({"token": ego_tok, "timestamp": ts, "translation": [x, y, 0.0], "rotation": yaw_to_quat(yaw)}));
        let k = (f.div_ceil(every)).min(keyframes.len() - 1);
        t.entry("sample_data").or_default().push(json!({"token": sd_tok(f), "sample_token": sample_tok(k), "ego_pose_token": ego_tok,
            "calibrated_sensor_token": calib_token, "timestamp": ts, "fileformat": "jpg", "is_key_frame": key,
            "height": cam.height, "width": cam.width, "filename": filename,
            "prev": or_empty(f > 0, sd_tok(f.wrapping_sub(1))), "next": or_empty(f + 1 < n, sd_tok(f + 1))}));
    }
    // Annotations at keyframes, linked per instance.
    let mut per_instance: BTreeMap<usize, Vec<(usize, Value)>> = BTreeMap::new();
    let radius = cfg.nuscenes.annotation_radius_m;
    for (k, &f) in keyframes.iter().enumerate() {
        let truth = &scene.frames[f].truth;
        let ego = Pose2::new(truth.ego_pose[0], truth.ego_pose[1], truth.ego_pose[2]);
        for b in &truth.objects {
            let g = b.global;
            let dist = (g[0] - ego.x).hypot(g[1] - ego.y);
            if dist > radius {
                continue;
            }
            let speed = b.velocity[0].hypot(b.velocity[1]);
            let attr = match (b.class, b.dynamic, speed > 0.3) {
                (ObjectClass::Pedestrian, _, true) => Some("pedestrian.moving"),
                (ObjectClass::Pedestrian, _, false) => Some("pedestrian.standing"),
                (c, false, _) if c.is_vehicle() => Some("vehicle.parked"),
                (c, true, true) if c.is_vehicle() => Some("vehicle.moving"),
                (c, true, false) if c.is_vehicle() => Some("vehicle.stopped"),
                _ => None,
            };
            let attrs: Vec<String> = attr.into_iter().map(|a| token(seed, &format!("attribute {a}"))).collect();
            // Proxy for lidar returns: grows with the visible area, falls with distance squared.
            let pts = (4000.0 * g[3] * g[5] / dist.max(1.0).powi(2)).round().max(1.0) as u64;
            let row = json!({"token": tok(format!("ann {i} {k} {}", b.id)), "sample_token": sample_tok(k),
                "instance_token": tok(format!("inst {i} {}", b.id)), "visibility_token": visibility(&cam, &ego, &g),
                "attribute_tokens": attrs, "translation": [g[0], g[1], g[2]], "size": [g[4], g[3], g[5]],
                "rotation": yaw_to_quat(g[6]), "num_lidar_pts": pts, "num_radar_pts": 0, "velocity_xy": b.velocity,
                "category": b.category});
            per_instance.entry(b.id).or_default().push((k, row));
        }
    }
    for (id, mut anns) in per_instance {
        let category = anns[0].1["category"].as_str().unwrap_or_default().to_string();
        let toks: Vec<String> = anns.iter().map(|(_, r)| r["token"].as_str().unwrap_or_default().to_string()).collect();
        for (j, (_, row)) in anns.iter_mut().enumerate() {
            let obj = row.as_object_mut().expect("annotation rows are objects");
            obj.remove("category");
            obj.remove("velocity_xy");
            obj.insert("prev".into(), json!(if j > 0 { toks[j - 1].clone() } else { String::new() }));
            obj.insert("next".into(), json!(toks.get(j + 1).cloned().unwrap_or_default()));
        }
        t.entry("instance").or_default().push(json!({"token": tok(format!("inst {i} {id}")), "category_token": token(seed, &format!("category {category}")),
            "nbr_annotations": toks.len(), "first_annotation_token": toks[0], "last_annotation_token": toks[toks.len() - 1]}));
        t.entry("sample_annotation").or_default().extend(anns.into_iter().map(|(_, r)| r));
    }
    t.entry("scene").or_default().push(json!({"token": tok(format!("scene {i}")), "log_token": log_token, "nbr_samples": keyframes.len(),
        "first_sample_token": sample_tok(0), "last_sample_token": sample_tok(keyframes.len() - 1), "name": scene.name,
        "description": scene.frames[0].truth.caption}));
    Ok(t)
}

/// Rasterises the drivable area (255 inside) at `res` metres per pixel, origin at global (0, 0),
/// row 0 at the top (the devkit's `MapMask` convention).
fn write_map_mask(path: &Path, scene: &Scene, res: f64) -> Result<()> {
    let (mut max_x, mut max_y) = (0.0f64, 0.0f64);
    for a in &scene.map.drivable {
        for p in &a.polygon {
            max_x = max_x.max(p[0]);
            max_y = max_y.max(p[1]);
        }
    }
    let (w, h) = (((max_x + 50.0) / res).ceil() as u32, ((max_y + 50.0) / res).ceil() as u32);
    let mut img = image::GrayImage::new(w, h);
    for a in &scene.map.drivable {
        let pts: Vec<(f64, f64)> = a.polygon.iter().map(|p| (p[0] / res, h as f64 - p[1] / res)).collect();
        fill_polygon(&pts, w, h, |x, y| img.put_pixel(x, y, image::Luma([255])));
    }
    img.save(path).with_context(|| format!("writing map mask {}", path.display()))
}
