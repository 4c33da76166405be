//! Export of synthetic scenes in the OpenDV-YouTube layout: each scene is a "video"
//! `<out>/full_images/<channel>/<scene>/<9-digit frame index>.jpg` (context resolution), the
//! metadata list `<out>/OpenDV-YouTube.json`, and language annotations
//! `<out>/OpenDV-YouTube-Language/10hz_YouTube_{train,val}.json` with records
//! `{cmd, blip, folder, first_frame, last_frame}` (one per `annotation_frames` frames).
//!
//! OpenDV's 14 command classes, as pwm encodes them ([`OPENDV_COMMANDS`]); the reader maps them
//! to PWM's left / right / straight.

use super::config::SynthConfig;
use super::scene::generate_scene;
use super::truth::FrameTruth;
use super::writer::{write_jpeg, write_json};
use anyhow::{Context, Result};
use indicatif::ProgressBar;
use rayon::prelude::*;
use serde_json::{json, Value};
use std::path::Path;

/// The 14 OpenDV command classes (index = `cmd`).
pub const OPENDV_COMMANDS: [&str; 14] = [
    "go straight",
    "pass the intersection",
    "turn left",
    "turn right",
    "change lane to the left",
    "change lane to the right",
    "go left along the road",
    "go right along the road",
    "slow down",
    "speed up",
    "stop",
    "start moving",
    "wait",
    "other",
];

/// OpenDV command class of a frame, from its future waypoints (3 s) and speed.
pub fn opendv_command(t: &FrameTruth) -> u8 {
    let Some(k) = (0..t.waypoints.len().min(6)).rev().find(|&k| t.waypoint_valid[k]) else {
        return 13;
    };
    let [x, y, heading] = t.waypoints[k];
    let horizon = 0.5 * (k + 1) as f64;
    let mean_speed = x.hypot(y) / horizon;
    if heading > 0.8 {
        return 2;
    }
    if heading < -0.8 {
        return 3;
    }
    if y.abs() >= 2.0 && heading.abs() < 0.3 {
        return if y > 0.0 { 4 } else { 5 };
    }
    if y >= 2.0 {
        return 6;
    }
    if y <= -2.0 {
        return 7;
    }
    match (t.speed < 0.5, mean_speed < 0.5) {
        (true, true) => 12,
        (false, true) => 10,
        (true, false) => 11,
        _ if mean_speed > t.speed + 1.0 => 9,
        _ if mean_speed < t.speed - 1.0 => 8,
        _ => 0,
    }
}

/// Writes the export; returns the number of frames.
pub fn write(out: &Path, cfg: &SynthConfig, bar: &ProgressBar) -> Result<usize> {
    let o = &cfg.opendv;
    let lang_dir = out.join("OpenDV-YouTube-Language");
    std::fs::create_dir_all(&lang_dir).with_context(|| format!("creating {}", lang_dir.display()))?;
    let per_scene: Vec<(Value, Vec<Value>, bool)> = (0..cfg.scenes)
        .into_par_iter()
        .map(|i| -> Result<_> {
            let scene = generate_scene(cfg, i)?;
            let folder = format!("{}/{}", o.channel, scene.name);
            let dir = out.join("full_images").join(&folder);
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            for (f, frame) in scene.frames.iter().enumerate() {
                write_jpeg(&dir.join(format!("{f:09}.jpg")), &frame.hi, o.jpeg_quality)?;
            }
            let val = o.val_every > 0 && i % o.val_every == o.val_every - 1;
            let n = scene.frames.len();
            let meta = json!({"youtuber": o.channel, "videoid": scene.name, "link": "", "split": if val { "Val" } else { "Train" },
                "duration": n as f64 / cfg.fps as f64, "start_discard": 0, "end_discard": 0, "fps": cfg.fps, "length": n});
            let anns = (0..n)
                .step_by(o.annotation_frames)
                .map(|a| {
                    let last = (a + o.annotation_frames).min(n) - 1;
                    let t = &scene.frames[a].truth;
                    json!({"cmd": opendv_command(t), "blip": t.caption, "folder": folder,
                        "first_frame": format!("{a:09}.jpg"), "last_frame": format!("{last:09}.jpg")})
                })
                .collect();
            bar.inc(1);
            Ok((meta, anns, val))
        })
        .collect::<Result<_>>()?;
    let meta: Vec<&Value> = per_scene.iter().map(|(m, _, _)| m).collect();
    write_json(&out.join("OpenDV-YouTube.json"), &meta)?;
    for (split, want_val) in [("train", false), ("val", true)] {
        let anns: Vec<&Value> = per_scene.iter().filter(|(_, _, v)| *v == want_val).flat_map(|(_, a, _)| a.iter()).collect();
        write_json(&lang_dir.join(format!("10hz_YouTube_{split}.json")), &anns)?;
    }
    Ok(cfg.scenes * cfg.frames_per_scene)
}
