//! Export of synthetic scenes in the PWM release's preprocessed nuScenes layout (the files the
//! paper's code reads; docs/data/planning.md, "PWM release layouts"):
//!
//! ```text
//! <out>/CAM_FRONT_<split>_imgs_path.json     sample token → {"prev": [12 entries], "next": [≤ 12 paths]}
//! <out>/ominidrive/plan_<split>_filter_w_ego_w_cmd_1s_to_19s.json
//!                                            [[[turn, turn, turn, {plan, plan_mask, ego_status, plan_command, scene_name, id}, {token}]], …]
//! <out>/samples/CAM_FRONT/<scene>__<frame>.jpg
//! ```
//!
//! One sample per keyframe (every `fps / nuscenes.keyframe_hz` frames). `prev` holds the 12
//! frames up to and including the current one (oldest first), with `-100` where the scene has
//! no such frame; `next` the frames after it, at most 12, cut short at the scene end (both
//! kinds of gap, so the reader meets both). Each record is nested as the paper's loader reads
//! it: `record[0][1]["a"]` the scene description, `[-3]["a"]` the action, `[-2]` the planning
//! fields, `[-1]["token"]`. `plan` is `(1, 6, 2)`: the first 6 waypoints (0.5 s apart) in the
//! LiDAR-style frame the published planners use (x right, y forward), `plan_mask` `(1, 6, 2)`,
//! `ego_status` the 13-value vector of `data::ego::ego_status_13` and `plan_command` in the
//! UniAD / VAD numbering (0 right, 1 left, 2 forward).

use super::config::SynthConfig;
use super::geom::Pose2;
use super::scene::{generate_scene, Scene};
use super::truth::{FrameTruth, CMD_LEFT, CMD_RIGHT};
use super::writer::{write_jpeg, write_json};
use anyhow::{Context, Result};
use indicatif::ProgressBar;
use rayon::prelude::*;
use serde_json::{json, Value};
use std::path::Path;

/// The split name the export writes.
pub const SPLIT: &str = "val";
/// Frames listed in `prev` and in `next`.
pub const LISTED_FRAMES: usize = 12;
/// Waypoints per plan.
pub const PLAN_WAYPOINTS: usize = 6;
/// The release's padding for a missing frame.
pub const MISSING_FRAME: i64 = -100;

/// `CAM_FRONT_<split>_imgs_path.json` of a split.
pub fn images_file(split: &str) -> String {
    format!("CAM_FRONT_{split}_imgs_path.json")
}

/// `ominidrive/plan_<split>_filter_w_ego_w_cmd_1s_to_19s.json` of a split.
pub fn plan_file(split: &str) -> String {
    format!("ominidrive/plan_{split}_filter_w_ego_w_cmd_1s_to_19s.json")
}

/// The sample token of keyframe `f` of scene `index`.
pub fn sample_token(seed: u64, index: usize, f: usize) -> String {
    super::nuscenes_export::token(seed, &format!("pwm sample {index} {f}"))
}

/// Writes the whole export; returns the number of camera frames.
pub fn write(out: &Path, cfg: &SynthConfig, bar: &ProgressBar) -> Result<usize> {
    for sub in ["samples/CAM_FRONT", "ominidrive"] {
        let d = out.join(sub);
        std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
    }
    let per_scene: Vec<Vec<(String, Value, Value)>> = (0..cfg.scenes)
        .into_par_iter()
        .map(|i| -> Result<_> {
            let scene = generate_scene(cfg, i)?;
            let s = scene_samples(out, cfg, &scene)?;
            bar.inc(1);
            Ok(s)
        })
        .collect::<Result<_>>()?;
    let mut images = serde_json::Map::new();
    let mut plans = Vec::new();
    for (token, frames, plan) in per_scene.into_iter().flatten() {
        images.insert(token, frames);
        plans.push(plan);
    }
    for (id, p) in plans.iter_mut().enumerate() {
        p[0][3]["id"] = json!(id);
    }
    write_json(&out.join(images_file(SPLIT)), &images)?;
    write_json(&out.join(plan_file(SPLIT)), &plans)?;
    Ok(cfg.scenes * cfg.frames_per_scene)
}

/// Writes a scene's frames; returns per keyframe its token, frame lists and plan record.
fn scene_samples(out: &Path, cfg: &SynthConfig, scene: &Scene) -> Result<Vec<(String, Value, Value)>> {
    let path = |f: usize| format!("samples/CAM_FRONT/{}__{f:04}.jpg", scene.name);
    for (f, frame) in scene.frames.iter().enumerate() {
        write_jpeg(&out.join(path(f)), &frame.hi, cfg.nuscenes.jpeg_quality)?;
    }
    let n = scene.frames.len() as i64;
    let listed = |f: i64| if (0..n).contains(&f) { json!(path(f as usize)) } else { json!(MISSING_FRAME) };
    let every = (cfg.fps / cfg.nuscenes.keyframe_hz) as usize;
    let half = (cfg.fps / 2) as usize;
    let l = LISTED_FRAMES as i64;
    let mut samples = Vec::new();
    for f in (0..scene.frames.len()).step_by(every) {
        let t = &scene.frames[f].truth;
        let fi = f as i64;
        let frames = json!({
            "prev": (fi - l + 1..=fi).map(listed).collect::<Vec<_>>(),
            "next": (fi + 1..=(fi + l).min(n - 1)).map(listed).collect::<Vec<_>>(),
        });
        let take = PLAN_WAYPOINTS.min(t.waypoints.len());
        let valid = |k: usize| t.waypoint_valid[k] && k < take;
        let plan: Vec<[f64; 2]> = (0..PLAN_WAYPOINTS).map(|k| if valid(k) { [-t.waypoints[k][1], t.waypoints[k][0]] } else { [0.0, 0.0] }).collect();
        let mask: Vec<[u8; 2]> = (0..PLAN_WAYPOINTS).map(|k| [valid(k) as u8; 2]).collect();
        let ego = ego_status_13(t, f.checked_sub(half).map(|p| &scene.frames[p].truth));
        let command = match t.command {
            CMD_RIGHT => 0,
            CMD_LEFT => 1,
            _ => 2,
        };
        let token = sample_token(cfg.seed, scene.index, f);
        let fields = json!({"plan": [plan], "plan_mask": [mask], "ego_status": ego, "plan_command": command, "scene_name": scene.name, "id": 0});
        let turns = json!([
            {"q": "What is in front of the vehicle?", "a": "A road."},
            {"q": "Summarize what the image shows.", "a": format!("Synthetic {} scene.", scene.name)},
            {"q": "What should be the next move?", "a": "Keep driving."},
            fields,
            {"token": token},
        ]);
        samples.push((token, frames, json!([turns])));
    }
    Ok(samples)
}

/// The 13-value ego status in the layout of `data::ego::ego_status_13` (which sits a layer
/// above the world, so it cannot be called from here; tests/real_planning.rs checks that both agree).
fn ego_status_13(now: &FrameTruth, before: Option<&FrameTruth>) -> [f64; 13] {
    let pose = |t: &FrameTruth| Pose2::new(t.ego_pose[0], t.ego_pose[1], t.ego_pose[2]);
    let hist = before.map(|b| pose(now).relative(&pose(b))).unwrap_or_default();
    let [vx, vy] = now.velocity;
    let speed = vx.hypot(vy);
    let c = |k: u8| if now.command == k { 1.0 } else { 0.0 };
    [vx, vy, now.acceleration[0], now.acceleration[1], now.yaw_rate, speed, now.yaw_rate / speed.max(0.5), hist.x, hist.y, hist.yaw, c(CMD_LEFT), c(CMD_RIGHT), c(super::truth::CMD_STRAIGHT)]
}
