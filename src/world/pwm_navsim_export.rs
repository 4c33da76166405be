//! Export of synthetic scenes in the PWM release's NAVSIM layout (docs/data/pwm_release.md): the
//! NAVSIM / OpenScene export of [`super::navsim_export`] (log pickles, 2 Hz CAM_F0 blobs, scene
//! filter) plus the release's 10 Hz frame lists over its own image blobs:
//!
//! ```text
//! <out>/nuplan_img_logs/<split>/<frame token>.pkl    {"past_frame_info": {"CAM_F0": [{"filename_jpg"}]},
//!                                                      "future_frame_info": {"CAM_F0": [...]}}
//! <out>/nuplan_scene_blobs/10hz_<split>/<log>/CAM_F0/<frame:06>.jpg
//! ```
//!
//! One frame-list pickle per log frame (every token a scene filter may name): `past` is the
//! [`PAST_FRAMES`] simulated frames up to and including that frame (fewer at the scene start),
//! `future` the [`FUTURE_FRAMES`] after it (fewer at the end), at the simulation's frame rate
//! (10 Hz for the release's rate).

use super::config::SynthConfig;
use super::navsim_export::{self, log_name};
use super::render::RenderOptions;
use super::scene::SceneSim;
use super::writer::write_jpeg;
use crate::io::pickle::{self, Value};
use anyhow::{Context, Result};
use indicatif::ProgressBar;
use rayon::prelude::*;
use std::path::Path;

/// Frames in a past list (the current one included) and in a future list, as the paper reads.
pub const PAST_FRAMES: usize = 20;
/// See [`PAST_FRAMES`].
pub const FUTURE_FRAMES: usize = 10;
/// The camera the lists are written for.
pub const CAMERA: &str = "CAM_F0";

/// The blob split folder of a log split (`10hz_<split>`, as the release names them).
pub fn blob_split(split: &str) -> String {
    format!("10hz_{split}")
}

/// A frame-list pickle as the release has them.
pub fn save_frame_lists(path: &Path, camera: &str, past: &[String], future: &[String]) -> Result<()> {
    let entries = |names: &[String]| Value::List(names.iter().map(|n| Value::dict([("filename_jpg", Value::Str(n.clone()))])).collect());
    let view = |names: &[String]| Value::dict([(camera.to_string(), entries(names))]);
    pickle::save(path, &Value::dict([("past_frame_info", view(past)), ("future_frame_info", view(future))]))
}

/// Writes the whole export; returns the number of 10 Hz images written.
pub fn write(out: &Path, cfg: &SynthConfig, bar: &ProgressBar) -> Result<usize> {
    navsim_export::write(out, cfg, bar)?;
    let lists = out.join("nuplan_img_logs").join(&cfg.navsim.split);
    std::fs::create_dir_all(&lists).with_context(|| format!("creating {}", lists.display()))?;
    let per_scene: Vec<usize> = (0..cfg.scenes).into_par_iter().map(|i| write_scene(out, cfg, i)).collect::<Result<_>>()?;
    Ok(per_scene.iter().sum())
}

fn write_scene(out: &Path, cfg: &SynthConfig, i: usize) -> Result<usize> {
    let split = &cfg.navsim.split;
    let ss = SceneSim::new(cfg, i).with_context(|| format!("generating synthetic scene {i}"))?;
    let log = log_name(cfg.seed, i);
    let rel = format!("{log}/{CAMERA}");
    let dir = out.join("nuplan_scene_blobs").join(blob_split(split)).join(&rel);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let name = |f: usize| format!("{rel}/{f:06}.jpg");
    for f in 0..ss.len() {
        let image = ss.render(f, &ss.camera_hi, RenderOptions::default())?.image;
        write_jpeg(&out.join("nuplan_scene_blobs").join(blob_split(split)).join(name(f)), &image, cfg.navsim.jpeg_quality)?;
    }
    // Log frame k is simulated frame k · frames_per_waypoint (navsim_export's 2 Hz frames).
    for (k, f) in (0..ss.len()).step_by(cfg.frames_per_waypoint()).enumerate() {
        let past: Vec<String> = (f.saturating_sub(PAST_FRAMES - 1)..=f).map(name).collect();
        let future: Vec<String> = (f + 1..(f + 1 + FUTURE_FRAMES).min(ss.len())).map(name).collect();
        let token = navsim_export::frame_token(cfg.seed, i, k);
        save_frame_lists(&out.join("nuplan_img_logs").join(split).join(format!("{token}.pkl")), CAMERA, &past, &future)?;
    }
    Ok(ss.len())
}
