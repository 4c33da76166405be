//! Planning samples from the PWM release's preprocessed layouts (`data.source = "pwm-nuscenes"`
//! and `"pwm-navsim"`; docs/data/pwm_release.md): the packed frames picked from the release's
//! frame lists, the rest as [`super::planning`] builds it for the official layouts. Strides of
//! `[data.planning]` count entries of the frame lists (nuScenes 12 Hz, NAVSIM 10 Hz).

use super::planning::{navsim_sample, report, RealSample, RealSamples, SampleFrames};
use crate::data::ego::EGO_STATUS_13;
use crate::data::navsim::{NavsimConfig, NavsimDataset};
use crate::data::planning_truth::{motion_caption, PlanningTruth};
use crate::data::pwm_navsim::PwmNavsimSource;
use crate::data::pwm_nuscenes::{PwmNuscenes, PwmNuscenesSource};
use anyhow::{bail, Result};
use std::path::PathBuf;

/// Outcome of picking a sample's packed frames from its lists.
enum Picked {
    Frames(Vec<PathBuf>),
    /// The lists are too short, or a picked entry is padding.
    Incomplete,
    /// A picked image file does not exist.
    Missing,
}

/// `history_frames` entries of `past` (stride `history_stride`, the last entry is the current
/// frame), the current one, and `future_frames` entries of `future` (stride `future_stride`).
fn pick(win: &SampleFrames, past: &[Option<PathBuf>], future: &[Option<PathBuf>]) -> Picked {
    let Some(now) = past.len().checked_sub(1) else { return Picked::Incomplete };
    let hist = (0..=win.history_frames).rev().map(|k| now.checked_sub(k * win.history_stride).and_then(|i| past[i].clone()));
    let fut = (1..=win.future_frames).map(|k| future.get(k * win.future_stride - 1).cloned().flatten());
    match hist.chain(fut).collect::<Option<Vec<PathBuf>>>() {
        None => Picked::Incomplete,
        Some(f) if f.iter().any(|p| !p.is_file()) => Picked::Missing,
        Some(f) => Picked::Frames(f),
    }
}

/// The samples of a split of the PWM release's nuScenes layout: its waypoints, mask, 13-value
/// ego status and command. The release carries no boxes, so the collision truth is empty.
pub fn pwm_nuscenes_samples(src: &PwmNuscenesSource, win: &SampleFrames, file: &str) -> Result<RealSamples> {
    win.validate(file)?;
    let ds = PwmNuscenes::load(src)?;
    let (mut samples, mut incomplete, mut missing_images) = (Vec::new(), 0, 0);
    for s in &ds.samples {
        if s.ego_status.len() != EGO_STATUS_13 || s.waypoints.len() < win.waypoints {
            bail!(
                "{}: token {}: field `ego_status` has {} values and `plan` {} waypoints (expected {EGO_STATUS_13} and at least [data.planning] waypoints = {})",
                src.root.join(crate::data::pwm_nuscenes::plan_file(&src.split)).display(), s.token, s.ego_status.len(), s.waypoints.len(), win.waypoints
            );
        }
        let frames = match pick(win, &s.prev, &s.next) {
            Picked::Frames(f) => f,
            Picked::Incomplete => { incomplete += 1; continue; }
            Picked::Missing => { missing_images += 1; continue; }
        };
        let gt = s.waypoints[..win.waypoints].to_vec();
        let mask = s.mask[..win.waypoints].to_vec();
        let ego13: Vec<f32> = s.ego_status.iter().map(|&v| v as f32).collect();
        let speed = s.ego_status[5];
        let caption = motion_caption(&s.description, speed, &gt, &mask, s.command);
        let boxes = vec![Vec::new(); gt.len() + 1];
        let truth = PlanningTruth { token: s.token.clone(), scene: s.scene.clone(), gt, mask, boxes, ego_status_13: ego13.clone(), command: s.command, speed, history_poses: vec![] };
        samples.push(RealSample { frames, command: s.command, ego_status: ego13, caption, truth });
    }
    report("pwm-nuscenes", samples.len(), incomplete, missing_images);
    Ok(RealSamples { samples, style: "nuscenes", ego_status_source: "pwm_release", ego_status_counts: None, fps: 12, incomplete, missing_images })
}

/// The NAVSIM scenes of `navsim` (logs and scene filter) with the frames of the release's 10 Hz
/// frame lists: ego vector, waypoints, command and agents from the logs, as the paper's loader.
pub fn pwm_navsim_samples(navsim: &NavsimConfig, src: &PwmNavsimSource, win: &SampleFrames, file: &str) -> Result<RealSamples> {
    win.validate(file)?;
    let cfg = NavsimConfig { future_waypoints: win.waypoints, verify_images: false, ..navsim.clone() };
    let ds = NavsimDataset::load(&cfg)?;
    let (mut samples, mut incomplete, mut missing_images) = (Vec::new(), 0, 0);
    for s in &ds.scenes {
        let lists = src.load(&s.token)?;
        match pick(win, &lists.past, &lists.future) {
            Picked::Frames(f) => samples.push(navsim_sample(s, f)),
            // A listed image that no blob split has is a missing file, not a short list.
            Picked::Incomplete if lists.past.len() > win.history_frames * win.history_stride && lists.future.len() >= win.future_frames * win.future_stride => missing_images += 1,
            Picked::Incomplete => incomplete += 1,
            Picked::Missing => missing_images += 1,
        }
    }
    report("pwm-navsim", samples.len(), incomplete, missing_images);
    Ok(RealSamples { samples, style: "navsim", ego_status_source: "navsim_log", ego_status_counts: None, fps: 10, incomplete, missing_images })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_are_picked_from_the_lists_ends() {
        let d = tempfile::tempdir().unwrap();
        let f = |n: usize| {
            let p = d.path().join(format!("{n}.jpg"));
            std::fs::write(&p, b"x").unwrap();
            Some(p)
        };
        let past: Vec<_> = (0..5).map(f).collect();
        let future: Vec<_> = (5..9).map(f).collect();
        let win = SampleFrames { history_frames: 2, history_stride: 2, future_frames: 2, future_stride: 2, waypoints: 1 };
        let Picked::Frames(got) = pick(&win, &past, &future) else { panic!("expected frames") };
        let names: Vec<_> = got.iter().map(|p| p.file_stem().unwrap().to_str().unwrap().to_string()).collect();
        assert_eq!(names, ["0", "2", "4", "6", "8"]);
        assert!(matches!(pick(&SampleFrames { history_frames: 3, ..win.clone() }, &past, &future), Picked::Incomplete));
        let mut padded = past.clone();
        padded[2] = None;
        assert!(matches!(pick(&win, &padded, &future), Picked::Incomplete));
        std::fs::remove_file(d.path().join("6.jpg")).unwrap();
        assert!(matches!(pick(&win, &past, &future), Picked::Missing));
        assert!(matches!(pick(&win, &[], &future), Picked::Incomplete));
    }
}
