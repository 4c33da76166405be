//! Camera clips of a nuScenes dataroot for the image tokenizer: each scene's full-rate chain of
//! one channel (keyframes and sweeps, ~12 Hz on CAM_FRONT) resampled to `hz` by timestamp and
//! cut into clips of `clip_frames` frames.
//!
//! Why resample: the paper's tokenizer windows are 30 frames of 10 Hz video (3 s). nuScenes'
//! camera runs at ~12 Hz, and no integer frame step reaches 10 Hz (step 2 would halve it to 6
//! Hz), so for each tick of a `hz` grid starting at the chain's first frame the reader takes the
//! chain frame nearest in time (never the same frame twice). At 12 Hz → 10 Hz every frame lands
//! within ±42 ms of its tick and a 30-frame window spans 3 s as in the paper. `hz = 0` keeps
//! every frame of the chain.

use super::NuScenes;
use crate::data::opendv::Clip;
use crate::world::truth::CMD_STRAIGHT;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::path::PathBuf;

/// `[data.sources.nuscenes]` of the tokenizer schedule.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct NuscenesClipConfig {
    /// The dataroot (holds `samples/`, `sweeps/`, `<version>/`).
    pub dataroot: PathBuf,
    /// Version folder: `v1.0-trainval`, `v1.0-mini`, … .
    pub version: String,
    /// Official split of that version (`train`, `mini_train`, …) or `all` (every scene).
    pub split: String,
    /// Camera channel.
    pub channel: String,
    /// Frame rate the chain is resampled to (Hz); 0 = every frame of the chain.
    pub hz: f64,
    /// Frames per clip (at least the tokenizer's `data.window`).
    pub clip_frames: usize,
    /// Frames between the starts of consecutive clips of a scene.
    pub clip_stride: usize,
}

impl Default for NuscenesClipConfig {
    fn default() -> Self {
        Self { dataroot: PathBuf::from("data/nuscenes"), version: "v1.0-trainval".into(), split: "train".into(), channel: "CAM_FRONT".into(), hz: 10.0, clip_frames: 30, clip_stride: 30 }
    }
}

/// Indices into `timestamps_us` (increasing) of the frames nearest to a `hz` grid that starts at
/// the first frame; no index twice. `hz = 0` keeps them all.
pub fn resample(timestamps_us: &[u64], hz: f64) -> Vec<usize> {
    let Some(&t0) = timestamps_us.first() else { return Vec::new() };
    if hz <= 0.0 {
        return (0..timestamps_us.len()).collect();
    }
    let tick_us = 1e6 / hz;
    let end = *timestamps_us.last().expect("non-empty") as f64;
    let (mut out, mut j) = (Vec::new(), 0usize);
    let mut k = 0u64;
    loop {
        let t = t0 as f64 + k as f64 * tick_us;
        if t > end + tick_us / 2.0 {
            break;
        }
        while j + 1 < timestamps_us.len() && (timestamps_us[j + 1] as f64 - t).abs() <= (timestamps_us[j] as f64 - t).abs() {
            j += 1;
        }
        if out.last() != Some(&j) && (timestamps_us[j] as f64 - t).abs() <= tick_us / 2.0 {
            out.push(j);
        }
        k += 1;
    }
    out
}

/// The camera clips of `cfg` (`what` names the config key in errors).
pub fn nuscenes_camera_clips(cfg: &NuscenesClipConfig, what: &str) -> Result<Vec<Clip>> {
    if cfg.clip_frames == 0 || cfg.clip_stride == 0 {
        bail!("{what}: clip_frames and clip_stride must be at least 1, got {} and {}", cfg.clip_frames, cfg.clip_stride);
    }
    if !(cfg.hz >= 0.0 && cfg.hz.is_finite()) {
        bail!("{what}: hz must be 0 (every frame) or a positive frame rate, got {}", cfg.hz);
    }
    let db = NuScenes::load(&cfg.dataroot, &cfg.version).with_context(|| format!("{what}: dataroot {}", cfg.dataroot.display()))?;
    let wanted: Option<HashSet<&str>> = match cfg.split.as_str() {
        "all" => None,
        split => Some(super::splits::scene_names(&cfg.version, split).with_context(|| format!("{what}: split"))?.iter().map(String::as_str).collect()),
    };
    let mut clips = Vec::new();
    for scene in db.scene.iter().filter(|s| wanted.as_ref().is_none_or(|w| w.contains(s.name.as_str()))) {
        let chain = db.scene_channel_chain(scene, &cfg.channel)?;
        let stamps: Vec<u64> = chain.iter().map(|&i| db.sample_data[i].timestamp).collect();
        if stamps.windows(2).any(|w| w[1] <= w[0]) {
            bail!("{what}: the {} chain of scene {} is not in increasing timestamp order", cfg.channel, scene.name);
        }
        let frames: Vec<PathBuf> = resample(&stamps, cfg.hz).into_iter().map(|k| db.file_path(chain[k])).collect();
        let mut start = 0;
        while start + cfg.clip_frames <= frames.len() {
            let f = frames[start..start + cfg.clip_frames].to_vec();
            if let Some(p) = f.iter().find(|p| !p.is_file()) {
                bail!("{what}: scene {}: image {} is missing", scene.name, p.display());
            }
            clips.push(Clip { video: scene.name.clone(), frames: f, caption: String::new(), opendv_cmd: None, command: CMD_STRAIGHT });
            start += cfg.clip_stride;
        }
    }
    Ok(clips)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn twelve_hertz_resampled_to_ten_keeps_ticks_within_half_a_tick() {
        // A 12 Hz chain with a little jitter, 4 s long.
        let stamps: Vec<u64> = (0..49u64).map(|i| 1_000_000 + i * 83_333 + (i % 3) * 700).collect();
        let picked = resample(&stamps, 10.0);
        assert_eq!(picked.len(), 41, "0 s .. 4 s at 10 Hz");
        assert!(picked.windows(2).all(|w| w[0] < w[1]));
        for (k, &i) in picked.iter().enumerate() {
            let err = stamps[i] as f64 - (1_000_000.0 + k as f64 * 100_000.0);
            assert!(err.abs() <= 43_500.0, "tick {k}: frame {i} is {err} µs off");
        }
        assert_eq!(resample(&stamps, 0.0).len(), stamps.len());
        // Resampling to the chain's own rate keeps every frame.
        assert_eq!(resample(&stamps, 12.0), (0..49).collect::<Vec<_>>());
        assert!(resample(&[], 10.0).is_empty());
    }
}
