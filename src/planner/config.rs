//! Config sections of the planning fine-tuning schedule (docs/MODEL.md §7): `[data]` says which
//! frames and targets a sample holds, `[schedule]` the losses and the ablation switches,
//! `[schedule.heads]` the sizes of the planning heads around the transformer.

use crate::loss::DflConfig;
use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// The two sequence styles of the paper.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum PlanningStyle {
    /// 6 waypoints (x, y), 13-value ego status, answer text.
    Nuscenes,
    /// 8 waypoints (x, y, heading), 8-value ego vector, no text.
    Navsim,
}

impl PlanningStyle {
    /// Values per waypoint the action head predicts.
    pub fn waypoint_dim(self) -> usize {
        match self {
            PlanningStyle::Nuscenes => 2,
            PlanningStyle::Navsim => 3,
        }
    }

    /// Length of the ego-status vector fed to the ego MLP.
    pub fn ego_dim(self) -> usize {
        match self {
            PlanningStyle::Nuscenes => crate::data::ego::EGO_STATUS_13,
            PlanningStyle::Navsim => crate::data::ego::NAVSIM_EGO_8,
        }
    }
}

/// `[data]` of the fine-tuning schedule: which frames of a token-shard clip form a sample.
///
/// A sample is anchored at a "current" frame t of a clip: history frames t − k·history_stride
/// (k = history_frames … 1), the high-resolution context frames of the oldest history frame and
/// of t, the future block t, t + future_stride, …, t + future_frames·future_stride (t itself is
/// the input-only seed frame, see [`crate::sequence::planning`]), and the waypoints of frame t.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct FinetuneData {
    /// Token shards of `video_clips` with planning truth (`pwm tokenize` on the synthetic world).
    pub shards: PathBuf,
    pub style: PlanningStyle,
    pub history_frames: usize,
    pub history_stride: usize,
    /// Frames forecast after the current one (paper: 11 nuScenes, 10 NAVSIM), not counting the
    /// input-only seed frame that opens the future block; 0 switches forecasting off (no future
    /// block at all). They reach `future_frames · future_stride` frames ahead
    /// ([`FinetuneData::forecast_horizon_s`]).
    pub future_frames: usize,
    pub future_stride: usize,
    /// Waypoints planned (0.5 s apart): 6 nuScenes, 8 NAVSIM.
    pub waypoints: usize,
    /// `<|act|>` tokens closing the sequence (the last `waypoints` of them are action queries).
    pub num_act: usize,
    /// Clips held out (the last ones) for evaluation.
    pub eval_clips: usize,
    /// Batches prefetched.
    pub prefetch: usize,
    /// The system prompt (text).
    pub system_prompt: String,
}

impl Default for FinetuneData {
    fn default() -> Self {
        Self {
            shards: PathBuf::from("checkpoints/shards/synthetic"),
            style: PlanningStyle::Nuscenes,
            history_frames: 11,
            history_stride: 1,
            future_frames: 11,
            future_stride: 3,
            waypoints: 6,
            num_act: 7,
            eval_clips: 8,
            prefetch: 2,
            system_prompt: "You are an autonomous driving agent. Given the front camera history, the navigation command and the ego status, describe the scene, forecast the next frames and plan the trajectory.".into(),
        }
    }
}

impl FinetuneData {
    /// Frames after the current one that a sample reaches forward to.
    pub fn frames_after(&self) -> usize {
        self.future_frames * self.future_stride
    }

    /// Seconds from the current frame to the last forecast frame at `fps` frames per second.
    pub fn forecast_horizon_s(&self, fps: usize) -> f64 {
        self.frames_after() as f64 / fps.max(1) as f64
    }

    /// Frame offsets (from the current frame) of the future block, seed frame first; empty with
    /// forecasting off.
    pub fn future_offsets(&self) -> Vec<usize> {
        if self.future_frames == 0 {
            return Vec::new();
        }
        (0..=self.future_frames).map(|k| k * self.future_stride).collect()
    }

    /// Valid current frames of a clip of `frames` frames: every history and future frame must
    /// be inside the clip.
    pub fn current_range(&self, frames: usize) -> std::ops::Range<usize> {
        let lo = self.history_frames * self.history_stride.max(1);
        let hi = frames.saturating_sub(self.frames_after());
        lo..hi.max(lo)
    }

    pub fn validate(&self, file: &str, frames: usize, waypoints_in_shards: usize) -> Result<()> {
        if self.history_stride == 0 || (self.future_frames > 0 && self.future_stride == 0) {
            bail!("config {file}: data.history_stride and data.future_stride must be ≥ 1");
        }
        if self.current_range(frames).is_empty() {
            bail!(
                "config {file}: {} history frames × stride {} and {} future frames × stride {} do not fit in the shards' {frames}-frame clips",
                self.history_frames, self.history_stride, self.future_frames, self.future_stride
            );
        }
        if self.waypoints == 0 || self.waypoints > waypoints_in_shards {
            bail!("config {file}: data.waypoints = {} must be in 1..={waypoints_in_shards} (waypoints stored in the shards)", self.waypoints);
        }
        if self.num_act < self.waypoints {
            bail!("config {file}: data.num_act = {} must be at least data.waypoints = {}", self.num_act, self.waypoints);
        }
        Ok(())
    }
}

/// Which text the answer block holds.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum TextTask {
    /// No answer block.
    None,
    /// The scene description (road, light, other road users).
    Scene,
    /// The ego's next move ("the ego vehicle slows down and keeps straight").
    Action,
}

/// `[schedule]` of the fine-tuning schedule: loss weights and the paper's ablation switches.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct FinetuneSchedule {
    /// Loss weights (nuScenes 0.1 / 0.3 / 1.0; NAVSIM 0 / 0.3 / 1.0).
    pub weight_text: f64,
    pub weight_video: f64,
    pub weight_traj: f64,
    /// Feed the ego status (ego slot + MLP) or not.
    pub ego_status: bool,
    /// Dynamic Focal Loss on the future frames; false = plain cross-entropy (α = β = 1).
    pub dfl: bool,
    pub text_task: TextTask,
    /// Greedy answer tokens generated at inference at most.
    pub max_answer_tokens: usize,
    #[serde(rename = "dfl_weights")]
    pub dfl_cfg: DflConfig,
    /// Widths of the planning heads.
    pub heads: HeadsConfig,
}

impl Default for FinetuneSchedule {
    fn default() -> Self {
        Self {
            weight_text: 0.1,
            weight_video: 0.3,
            weight_traj: 1.0,
            ego_status: true,
            dfl: true,
            text_task: TextTask::Scene,
            max_answer_tokens: 30,
            dfl_cfg: DflConfig::default(),
            heads: HeadsConfig::default(),
        }
    }
}

impl FinetuneSchedule {
    /// Loss and DFL weights finite and not negative.
    pub fn validate(&self, file: &str) -> Result<()> {
        for (key, w) in [
            ("schedule.weight_text", self.weight_text),
            ("schedule.weight_video", self.weight_video),
            ("schedule.weight_traj", self.weight_traj),
            ("schedule.dfl_weights.alpha_changed", self.dfl_cfg.alpha_changed),
            ("schedule.dfl_weights.beta_static", self.dfl_cfg.beta_static),
        ] {
            crate::config::limits::check_weight(file, key, w)?;
        }
        Ok(())
    }

    /// The frame-loss weights in force: DFL's, or α = β = 1 (plain CE) with DFL off.
    pub fn frame_loss(&self) -> DflConfig {
        if self.dfl {
            self.dfl_cfg.clone()
        } else {
            DflConfig { alpha_changed: 1.0, beta_static: 1.0, ..self.dfl_cfg.clone() }
        }
    }
}

/// `[schedule.heads]`: widths of the planning heads (docs/MODEL.md §7: 1024).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct HeadsConfig {
    /// Hidden width of the ego MLP (n → hidden SiLU → D).
    pub ego_hidden: i64,
    /// Hidden width of the action head (D → hidden SiLU → hidden → out).
    pub action_hidden: i64,
    /// Metres per unit of the action head's output. Waypoints reach tens of metres while a
    /// freshly initialised head outputs values near 0: a scale of ~10 puts the targets at O(1)
    /// for the optimiser (1.0 = the raw head of the paper's code).
    pub output_scale: f64,
    /// Typical magnitude of each ego-status value; the ego MLP sees value / scale, so that
    /// speeds of 10 m/s and yaw rates of 0.1 rad/s reach it at similar sizes. Empty = the
    /// physical scales of the style ([`default_ego_scale`]).
    pub ego_input_scale: Vec<f64>,
}

/// Typical magnitudes of the ego-status values of a style (see
/// [`crate::data::ego`] for the layouts): m/s, m/s², rad/s, 1/m, m, rad, one-hots 1.
pub fn default_ego_scale(style: PlanningStyle) -> Vec<f64> {
    match style {
        PlanningStyle::Nuscenes => vec![10.0, 1.0, 2.0, 2.0, 0.2, 10.0, 0.05, 5.0, 0.5, 0.1, 1.0, 1.0, 1.0],
        PlanningStyle::Navsim => vec![10.0, 1.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0],
    }
}

impl Default for HeadsConfig {
    fn default() -> Self {
        Self { ego_hidden: 1024, action_hidden: 1024, output_scale: 1.0, ego_input_scale: Vec::new() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn future_frames_count_forecasts_after_the_seed_frame() {
        let d = FinetuneData { history_frames: 2, history_stride: 3, future_frames: 2, future_stride: 3, ..FinetuneData::default() };
        assert_eq!(d.future_offsets(), vec![0, 3, 6], "seed frame, then 2 forecast frames");
        assert_eq!(d.frames_after(), 6);
        // 20-frame clips: the history needs 6 frames before t, the future 6 after.
        assert_eq!(d.current_range(20), 6..14);
        let off = FinetuneData { future_frames: 0, ..d.clone() };
        assert!(off.future_offsets().is_empty() && off.frames_after() == 0);
        assert_eq!(off.current_range(20), 6..20);
        // The paper's nuScenes block: 11 forecasts 3 frames apart at 12 Hz end 2.75 s ahead.
        let paper = FinetuneData::default();
        assert_eq!((paper.future_offsets().len(), paper.forecast_horizon_s(12)), (12, 2.75));
        let e = FinetuneData { future_stride: 0, ..d }.validate("f.toml", 20, 8).unwrap_err().to_string();
        assert!(e.contains("future_stride"), "{e}");
    }
}
