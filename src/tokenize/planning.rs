//! Real driving data for `pwm tokenize` (`data.source = "nuscenes"` or `"navsim"`; the PWM
//! release's layouts are in `pwm_release.rs`): one planning sample per nuScenes keyframe or NAVSIM scene, as the frames its sequence needs
//! (history, current, future, packed one after another), its command, ego status, waypoints
//! and the scoring truth (docs/data/planning.md).
//!
//! A packed record holds `history_frames` history frames (oldest first), the current frame and
//! `future_frames` future frames, so fine-tuning reads it with strides 1 and its one
//! current frame at index `history_frames` (the shard meta `planning_sample` says so).
//! Samples without a full history and future are not eligible (counted); samples whose image
//! files are missing are skipped and counted, not fatal.

use crate::data::navsim::{NavsimConfig, NavsimDataset, NavsimScene};
use crate::data::nuscenes::{splits, EgoStatusSource, NuScenes, PlanningConfig};
use crate::data::planning_truth::{motion_caption, PlanningTruth, TruthBox};
use crate::world::geom::Pose2;
use crate::world::truth::{CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::path::PathBuf;
use tracing::{info, warn};

/// `[data.nuscenes]` of `pwm tokenize`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct NuscenesSource {
    /// The dataroot (holds `samples/`, `sweeps/`, `<version>/`).
    pub dataroot: PathBuf,
    /// Version folder: `v1.0-trainval`, `v1.0-mini`, … .
    pub version: String,
    /// Official split of that version (`train`, `val`, `mini_train`, …; `src/data/nuscenes/splits.json`),
    /// or `all` for every scene of the dataroot (generated data has no official split).
    pub split: String,
    /// Camera channel.
    pub channel: String,
    /// Take the ego status from the CAN bus expansion (`<dataroot>/can_bus/`) for the scenes
    /// that have it; `false` derives it from the ego poses everywhere.
    pub can_bus: bool,
}

impl Default for NuscenesSource {
    fn default() -> Self {
        Self { dataroot: PathBuf::from("data/nuscenes"), version: "v1.0-trainval".into(), split: "val".into(), channel: "CAM_FRONT".into(), can_bus: true }
    }
}

/// `[data.planning]`: which frames of the source a sample packs (strides in source frames:
/// nuScenes' 12 Hz camera chain, NAVSIM's 2 Hz log frames) and how many waypoints it plans.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SampleFrames {
    pub history_frames: usize,
    pub history_stride: usize,
    /// Future frames after the current one (the forecast's targets; the current frame is the
    /// seed of the future block, as `data.future_frames` of fine-tuning counts them).
    pub future_frames: usize,
    pub future_stride: usize,
    pub waypoints: usize,
}

impl SampleFrames {
    /// The paper's samples: nuScenes 11 history frames at 12 Hz, 11 future frames every 3rd,
    /// 6 waypoints; NAVSIM the 3 earlier history frames and 8 future frames at 2 Hz, 8 waypoints.
    pub fn default_for(source: &str) -> Self {
        match source {
            "navsim" => Self { history_frames: 3, history_stride: 1, future_frames: 8, future_stride: 1, waypoints: 8 },
            // The release lists 12 frames up to now and 12 after it.
            "pwm-nuscenes" => Self { history_frames: 11, history_stride: 1, future_frames: 11, future_stride: 1, waypoints: 6 },
            // The paper's loader reads 20 frames up to now and 10 after it, at 10 Hz.
            "pwm-navsim" => Self { history_frames: 19, history_stride: 1, future_frames: 10, future_stride: 1, waypoints: 8 },
            _ => Self { history_frames: 11, history_stride: 1, future_frames: 11, future_stride: 3, waypoints: 6 },
        }
    }

    /// Frames packed per record.
    pub fn packed(&self) -> usize {
        self.history_frames + 1 + self.future_frames
    }

    pub(super) fn validate(&self, file: &str) -> Result<()> {
        if self.history_frames == 0 || self.history_stride == 0 || self.future_stride == 0 || self.waypoints == 0 {
            bail!("config {file}: [data.planning] history_frames, history_stride, future_stride and waypoints must be ≥ 1, got {self:?}");
        }
        Ok(())
    }
}

/// One sample ready to be loaded and tokenised.
pub struct RealSample {
    /// The packed frames (see the module docs).
    pub frames: Vec<PathBuf>,
    pub command: u8,
    /// The ego vector of the style (13 nuScenes, 8 NAVSIM).
    pub ego_status: Vec<f32>,
    pub caption: String,
    pub truth: PlanningTruth,
}

/// The samples of a source, with what was left out.
pub struct RealSamples {
    pub samples: Vec<RealSample>,
    /// `nuscenes` or `navsim` (the planning style).
    pub style: &'static str,
    /// Where the ego status came from (written to the shard meta): one source for all samples,
    /// or `mixed` (nuScenes, some scenes with CAN bus data and some without).
    pub ego_status_source: &'static str,
    /// nuScenes: how many kept samples took each source (written to the shard meta).
    pub ego_status_counts: Option<EgoStatusCounts>,
    /// Source frame rate (Hz).
    pub fps: usize,
    /// Samples without a full history or future.
    pub incomplete: usize,
    /// Samples skipped because an image file is missing.
    pub missing_images: usize,
}

/// How many kept nuScenes samples took their ego status from each source.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct EgoStatusCounts {
    /// Samples whose status came from the CAN bus.
    pub can_bus: usize,
    /// Samples derived from the ego poses.
    pub ego_pose: usize,
    /// The scenes of those samples (no CAN pose file, a blacklisted scene, or no message
    /// within the tolerance), in scene order.
    pub ego_pose_scenes: Vec<String>,
}

impl EgoStatusCounts {
    fn add(&mut self, scene: &str, source: EgoStatusSource) {
        match source {
            EgoStatusSource::CanBus => self.can_bus += 1,
            EgoStatusSource::EgoPose => {
                self.ego_pose += 1;
                if self.ego_pose_scenes.last().is_none_or(|s| s != scene) {
                    self.ego_pose_scenes.push(scene.to_string());
                }
            }
        }
    }

    /// `can_bus`, `ego_pose` or `mixed`.
    pub fn source(&self) -> &'static str {
        match (self.can_bus, self.ego_pose) {
            (_, 0) if self.can_bus > 0 => EgoStatusSource::CanBus.name(),
            (0, _) => EgoStatusSource::EgoPose.name(),
            _ => "mixed",
        }
    }
}

fn onehot_pwm(command: u8) -> [f32; 3] {
    let o = |c| if command == c { 1.0 } else { 0.0 };
    [o(CMD_LEFT), o(CMD_RIGHT), o(CMD_STRAIGHT)]
}

/// The nuScenes samples of `src.split` (see the module docs).
pub fn nuscenes_samples(src: &NuscenesSource, win: &SampleFrames, file: &str) -> Result<RealSamples> {
    win.validate(file)?;
    let db = NuScenes::load(&src.dataroot, &src.version)?;
    let wanted: Option<HashSet<&str>> = match src.split.as_str() {
        "all" => None,
        split => {
            let names = splits::scene_names(&src.version, split).with_context(|| format!("config {file}: data.nuscenes.split"))?;
            let have: HashSet<&str> = db.scene.iter().map(|s| s.name.as_str()).collect();
            if let Some(n) = names.iter().find(|n| !have.contains(n.as_str())) {
                bail!(
                    "config {file}: data.nuscenes.split = {split:?} names {n}, which is not in {} ({} scenes; use split = \"all\" for a dataroot without the official scenes)",
                    src.dataroot.join(&src.version).join("scene.json").display(), db.scene.len()
                );
            }
            Some(names.iter().map(String::as_str).collect())
        }
    };
    let cfg = PlanningConfig {
        channel: src.channel.clone(),
        history_frames: win.history_frames,
        history_stride: win.history_stride,
        future_frames: win.future_frames,
        future_stride: win.future_stride,
        future_waypoints: win.waypoints,
        verify_files: false,
        can_bus: src.can_bus,
    };
    let (mut samples, mut incomplete, mut missing_images) = (Vec::new(), 0, 0);
    let mut counts = EgoStatusCounts::default();
    for s in db.planning_samples(&cfg)? {
        if wanted.as_ref().is_some_and(|w| !w.contains(s.scene.as_str())) {
            continue;
        }
        if !s.history_valid.iter().chain(&s.future_valid).all(|&v| v) {
            incomplete += 1;
            continue;
        }
        let frames: Vec<PathBuf> = s.history.iter().chain(std::iter::once(&s.frame)).chain(&s.future).cloned().collect();
        if frames.iter().any(|p| !p.is_file()) {
            missing_images += 1;
            continue;
        }
        let to_box = |b: &crate::data::nuscenes::EgoBox| TruthBox {
            id: b.instance_token.clone(), class: b.category.clone(), x: b.center[0], y: b.center[1], length: b.size[0], width: b.size[1], yaw: b.yaw, vx: 0.0, vy: 0.0,
        };
        let gt: Vec<[f64; 3]> = s.waypoints.iter().zip(&s.waypoint_yaw).map(|(w, &y)| [w[0], w[1], y]).collect();
        let ego13: Vec<f32> = s.ego_status.iter().map(|&v| v as f32).collect();
        let speed = s.ego_status[5];
        let caption = motion_caption(&s.description, speed, &gt, &s.waypoint_mask, s.command);
        let boxes = std::iter::once(&s.boxes).chain(&s.future_boxes).map(|v| v.iter().map(to_box).collect()).collect();
        let truth = PlanningTruth { token: s.token.clone(), scene: s.scene.clone(), gt, mask: s.waypoint_mask.clone(), boxes, ego_status_13: ego13.clone(), command: s.command, speed, history_poses: vec![] };
        counts.add(&s.scene, s.ego_status_source);
        samples.push(RealSample { frames, command: s.command, ego_status: ego13, caption, truth });
    }
    report("nuscenes", samples.len(), incomplete, missing_images);
    let source = counts.source();
    info!("nuscenes: ego status source {source}: {} samples from the CAN bus, {} from the ego poses", counts.can_bus, counts.ego_pose);
    if source == "mixed" {
        let names = &counts.ego_pose_scenes;
        let shown = names.iter().take(8).cloned().collect::<Vec<_>>().join(", ");
        warn!("nuscenes: {} scenes without CAN bus pose data use the pose-derived ego status: {shown}{}", names.len(), if names.len() > 8 { ", …" } else { "" });
    }
    Ok(RealSamples { samples, style: "nuscenes", ego_status_source: source, ego_status_counts: Some(counts), fps: 12, incomplete, missing_images })
}

pub(super) fn report(source: &str, kept: usize, incomplete: usize, missing: usize) {
    info!("{source}: {kept} planning samples ({incomplete} without a full history and future left out)");
    if missing > 0 {
        warn!("{source}: skipped {missing} samples whose image files are missing");
    }
}

/// PWM's command of a NAVSIM one-hot slot (left, forward, right, unknown → straight).
fn pwm_command(navsim: usize) -> u8 {
    match navsim {
        0 => CMD_LEFT,
        2 => CMD_RIGHT,
        _ => CMD_STRAIGHT,
    }
}

/// The NAVSIM scenes of `cfg` (see the module docs).
pub fn navsim_samples(cfg: &NavsimConfig, win: &SampleFrames, file: &str) -> Result<RealSamples> {
    win.validate(file)?;
    let filter = cfg.filter()?;
    let cfg = NavsimConfig { future_waypoints: win.waypoints, verify_images: false, ..cfg.clone() };
    let h = filter.num_history_frames;
    if win.history_frames * win.history_stride >= h {
        bail!("config {file}: [data.planning] {} history frames × stride {} reach past the scene filter's {h} history frames (the current one included)", win.history_frames, win.history_stride);
    }
    if win.future_frames * win.future_stride > filter.num_future_frames {
        bail!("config {file}: [data.planning] {} future frames × stride {} reach past the scene filter's {} future frames", win.future_frames, win.future_stride, filter.num_future_frames);
    }
    let ds = NavsimDataset::load(&cfg)?;
    let (mut samples, mut missing_images) = (Vec::new(), 0);
    for s in &ds.scenes {
        let hist = (1..=win.history_frames).rev().map(|k| s.history_images[h - 1 - k * win.history_stride].clone());
        let fut = (1..=win.future_frames).map(|k| s.future_images[k * win.future_stride - 1].clone());
        let frames: Option<Vec<PathBuf>> = hist.chain(std::iter::once(s.history_images[h - 1].clone())).chain(fut).collect();
        match frames {
            Some(f) if f.iter().all(|p| p.is_file()) => samples.push(navsim_sample(s, f)),
            _ => missing_images += 1,
        }
    }
    report("navsim", samples.len(), 0, missing_images);
    Ok(RealSamples { samples, style: "navsim", ego_status_source: "navsim_log", ego_status_counts: None, fps: 2, incomplete: 0, missing_images })
}

pub(super) fn navsim_sample(s: &NavsimScene, frames: Vec<PathBuf>) -> RealSample {
    let command = pwm_command(s.command);
    let [vx, vy, ax, ay, ..] = s.ego_vector;
    let speed = vx.hypot(vy);
    // The pose 0.5 s earlier is the previous 2 Hz frame; the yaw rate is its heading change.
    let prev = s.history_poses.len().checked_sub(2).map(|i| s.history_poses[i]);
    let hist = prev.map(|p| Pose2::new(p[0], p[1], p[2])).unwrap_or_default();
    let yaw_rate = prev.map_or(0.0, |p| -p[2] / 0.5);
    let oh = onehot_pwm(command);
    let ego13 = [vx, vy, ax, ay, yaw_rate, speed, yaw_rate / speed.max(0.5), hist.x, hist.y, hist.yaw].iter().map(|&v| v as f32).chain(oh).collect();
    let to_box = |a: &crate::data::navsim::AgentBox| TruthBox {
        id: a.track_token.clone(), class: a.name.clone(), x: a.center[0], y: a.center[1], length: a.size[0], width: a.size[1], yaw: a.yaw, vx: a.velocity[0], vy: a.velocity[1],
    };
    let mask = vec![true; s.waypoints.len()];
    let caption = motion_caption(&format!("Driving in {}", s.map_location), speed, &s.waypoints, &mask, command);
    let truth = PlanningTruth {
        token: s.token.clone(),
        scene: s.log_name.clone(),
        gt: s.waypoints.clone(),
        mask,
        boxes: s.agents.iter().map(|v| v.iter().map(to_box).collect()).collect(),
        ego_status_13: ego13,
        command,
        speed,
        history_poses: s.history_poses[..s.history_poses.len() - 1].to_vec(),
    };
    RealSample { frames, command, ego_status: s.ego_vector.iter().map(|&v| v as f32).collect(), caption, truth }
}
