//! Readers of pretraining video clips: the OpenDV-YouTube layout (frames
//! `<root>/<frames_dir>/<channel>/<video id>/<9-digit index>.jpg`, metadata
//! `OpenDV-YouTube.json`, language annotations `{cmd, blip, folder, first_frame, last_frame}`),
//! and a plain "folder of videos as frame folders" layout (`<root>/<video>/*.{jpg,png}`).
//!
//! A clip is `clip_frames` frame paths `frame_step` apart; clips start every `clip_stride`
//! frames inside each annotation's frame range (minus the metadata's start/end discard).
//!
//! The defaults are the paper's pretraining sampling: frames extracted at 10 Hz, 24-frame clips,
//! one high-resolution context frame per second ([`OpenDvConfig::context_frames`]: clip frames
//! 0, 10, 20, what `sequence::video` carries with `context_every = 10`).
//!
//! Video files are not decoded: no well-kept pure-Rust crate decodes H.264 `.mp4` (the
//! maintained decoders bind a system FFmpeg or libopenh264), so the frames are extracted once
//! with ffmpeg as docs/data/opendv.md shows, and a video file where frames are expected is a
//! one-line error pointing there.

use crate::world::opendv_export::OPENDV_COMMANDS;
use crate::world::truth::{CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Where the OpenDV files are and how to cut clips.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct OpenDvConfig {
    /// Dataset root.
    pub root: PathBuf,
    /// Frame folder under the root (holds `<channel>/<video id>/`).
    pub frames_dir: String,
    /// Metadata file under the root (`""` = none: no discard windows).
    pub meta_file: String,
    /// Language-annotation file under the root.
    pub language_file: String,
    /// Frame rate of the extracted frames (Hz), to turn discard seconds into frames.
    pub fps: f64,
    /// Frames per clip.
    pub clip_frames: usize,
    /// Frames between the starts of consecutive clips.
    pub clip_stride: usize,
    /// Frames between consecutive clip frames.
    pub frame_step: usize,
    /// Check that the first and last frame of every clip exist.
    pub verify_files: bool,
    /// Seconds between the clip frames that enter at high resolution (paper: 1).
    pub context_every_s: f64,
}

impl Default for OpenDvConfig {
    fn default() -> Self {
        OpenDvConfig {
            root: PathBuf::from("data/opendv"),
            frames_dir: "full_images".into(),
            meta_file: "OpenDV-YouTube.json".into(),
            language_file: "OpenDV-YouTube-Language/10hz_YouTube_train.json".into(),
            fps: 10.0,
            clip_frames: 24,
            clip_stride: 24,
            frame_step: 1,
            verify_files: true,
            context_every_s: 1.0,
        }
    }
}

impl OpenDvConfig {
    /// Clip frames between two high-resolution context frames: `context_every_s` seconds of
    /// clip frames (`fps / frame_step` per second), at least 1.
    pub fn context_every(&self) -> usize {
        ((self.context_every_s * self.fps / self.frame_step.max(1) as f64).round() as usize).max(1)
    }

    /// Indices of the clip frames that carry a high-resolution context frame (0, 10, 20 for
    /// the defaults).
    pub fn context_frames(&self) -> Vec<usize> {
        (0..self.clip_frames).step_by(self.context_every()).collect()
    }
}

/// File extensions of video containers (frames must be extracted from them first).
const VIDEO_EXTENSIONS: [&str; 6] = ["mp4", "mkv", "webm", "mov", "avi", "m4v"];

fn is_video_file(p: &Path) -> bool {
    p.extension().and_then(|e| e.to_str()).is_some_and(|e| VIDEO_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
}

/// The error for a video file found where frame folders are expected.
fn video_file_error(video: &Path) -> anyhow::Error {
    anyhow::anyhow!(
        "{} is a video file; pwm reads frame folders, extract its frames first (ffmpeg -i <video> -vf fps=10 -q:v 2 <folder>/%09d.jpg, see docs/data/opendv.md)",
        video.display()
    )
}

/// A video file standing in for the frame folder `dir` (`<dir>.mp4`, …), if there is one.
fn video_instead_of(dir: &Path) -> Option<PathBuf> {
    VIDEO_EXTENSIONS.iter().map(|e| dir.with_extension(e)).find(|p| p.is_file())
}

/// A pretraining clip.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Clip {
    /// Video folder relative to the frame root (`<channel>/<video id>` or `<video>`).
    pub video: String,
    /// Frame paths in time order.
    pub frames: Vec<PathBuf>,
    /// Caption (OpenDV's `blip`; empty for plain folders).
    pub caption: String,
    /// OpenDV command class (0–13), if annotated.
    pub opendv_cmd: Option<u8>,
    /// PWM command (0 left, 1 right, 2 straight).
    pub command: u8,
}

/// Maps an OpenDV command class to PWM's three commands: turns, lane changes and curves to
/// their side, everything else straight.
pub fn pwm_command(opendv_cmd: u8) -> u8 {
    match opendv_cmd {
        2 | 4 | 6 => CMD_LEFT,
        3 | 5 | 7 => CMD_RIGHT,
        _ => CMD_STRAIGHT,
    }
}

fn frame_index(v: &Value, field: &str, rec: usize, file: &Path) -> Result<usize> {
    let parsed = match v.get(field) {
        Some(Value::Number(n)) => n.as_u64().map(|n| n as usize),
        Some(Value::String(s)) => s.split('.').next().and_then(|d| d.parse().ok()),
        _ => None,
    };
    parsed.with_context(|| format!("{}: record {rec}: field `{field}` must be a frame index or `<index>.jpg`, got {:?}", file.display(), v.get(field)))
}

/// Seconds from a number or an `HH:MM:SS` string.
fn seconds(v: Option<&Value>) -> Option<f64> {
    match v? {
        Value::Number(n) => n.as_f64(),
        Value::String(s) => s.split(':').try_fold(0.0, |acc, p| p.trim().parse::<f64>().ok().map(|x| acc * 60.0 + x)),
        _ => None,
    }
}

fn read_json_array(path: &Path) -> Result<Vec<Value>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let v: Value = serde_json::from_slice(&bytes).with_context(|| format!("{} is not valid JSON", path.display()))?;
    match v {
        Value::Array(a) => Ok(a),
        _ => bail!("{} must hold a JSON array", path.display()),
    }
}

/// Per video id: the first and one-past-last usable frame from the metadata discard windows.
fn discard_windows(cfg: &OpenDvConfig) -> Result<HashMap<String, (usize, Option<usize>)>> {
    let mut out = HashMap::new();
    if cfg.meta_file.is_empty() {
        return Ok(out);
    }
    let path = cfg.root.join(&cfg.meta_file);
    for (i, m) in read_json_array(&path)?.iter().enumerate() {
        let id = m
            .get("videoid")
            .or_else(|| m.get("video_id"))
            .and_then(|v| v.as_str())
            .with_context(|| format!("{}: record {i} has no string field `videoid`", path.display()))?;
        let start = seconds(m.get("start_discard")).unwrap_or(0.0);
        let end = seconds(m.get("end_discard")).unwrap_or(0.0);
        let last = seconds(m.get("duration")).map(|d| ((d - end) * cfg.fps).floor().max(0.0) as usize);
        out.insert(id.to_string(), ((start * cfg.fps).ceil() as usize, last));
    }
    Ok(out)
}

/// Clips of an OpenDV-YouTube-layout dataset.
pub fn load_opendv_clips(cfg: &OpenDvConfig) -> Result<Vec<Clip>> {
    if cfg.clip_frames == 0 || cfg.clip_stride == 0 || cfg.frame_step == 0 {
        bail!("opendv.clip_frames, clip_stride and frame_step must all be at least 1");
    }
    let windows = discard_windows(cfg)?;
    let path = cfg.root.join(&cfg.language_file);
    let mut clips = Vec::new();
    for (i, a) in read_json_array(&path)?.iter().enumerate() {
        let folder = a
            .get("folder")
            .and_then(|v| v.as_str())
            .with_context(|| format!("{}: record {i} has no string field `folder`", path.display()))?;
        let cmd = a.get("cmd").and_then(|v| v.as_u64()).filter(|&c| (c as usize) < OPENDV_COMMANDS.len());
        let cmd = cmd.with_context(|| format!("{}: record {i}: `cmd` must be an integer 0..=13, got {:?}", path.display(), a.get("cmd")))? as u8;
        let caption = a.get("blip").and_then(|v| v.as_str()).unwrap_or_default().to_string();
        let mut first = frame_index(a, "first_frame", i, &path)?;
        let mut last = frame_index(a, "last_frame", i, &path)?;
        let video_id = folder.rsplit('/').next().unwrap_or(folder);
        if let Some(&(lo, hi)) = windows.get(video_id) {
            first = first.max(lo);
            if let Some(hi) = hi {
                last = last.min(hi.saturating_sub(1));
            }
        }
        let span = (cfg.clip_frames - 1) * cfg.frame_step;
        let dir = cfg.root.join(&cfg.frames_dir).join(folder);
        let mut start = first;
        while start + span <= last {
            let frames: Vec<PathBuf> = (0..cfg.clip_frames).map(|j| dir.join(format!("{:09}.jpg", start + j * cfg.frame_step))).collect();
            if cfg.verify_files {
                for p in [&frames[0], &frames[frames.len() - 1]] {
                    if let (false, Some(v)) = (dir.is_dir(), video_instead_of(&dir)) {
                        return Err(video_file_error(&v));
                    }
                    if !p.is_file() {
                        bail!("frame {} of annotation {i} in {} is missing", p.display(), path.display());
                    }
                }
            }
            clips.push(Clip { video: folder.to_string(), frames, caption: caption.clone(), opendv_cmd: Some(cmd), command: pwm_command(cmd) });
            start += cfg.clip_stride;
        }
    }
    Ok(clips)
}

/// Clips of a plain folder of videos: every sub-folder of `root` is a video whose frames are
/// its `*.jpg` / `*.jpeg` / `*.png` files in name order.
pub fn load_video_folder_clips(root: &Path, clip_frames: usize, clip_stride: usize, frame_step: usize) -> Result<Vec<Clip>> {
    if clip_frames == 0 || clip_stride == 0 || frame_step == 0 {
        bail!("clip_frames, clip_stride and frame_step must all be at least 1");
    }
    let entries: Vec<PathBuf> = std::fs::read_dir(root)
        .with_context(|| format!("listing video folders in {}", root.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    if let Some(v) = entries.iter().find(|p| is_video_file(p)) {
        return Err(video_file_error(v));
    }
    let mut videos: Vec<PathBuf> = entries.into_iter().filter(|p| p.is_dir()).collect();
    videos.sort();
    let mut clips = Vec::new();
    for v in videos {
        let files: Vec<PathBuf> = std::fs::read_dir(&v).with_context(|| format!("listing frames in {}", v.display()))?.filter_map(|e| e.ok().map(|e| e.path())).collect();
        if let Some(f) = files.iter().find(|p| is_video_file(p)) {
            return Err(video_file_error(f));
        }
        let mut frames: Vec<PathBuf> = files
            .into_iter()
            .filter(|p| p.extension().and_then(|e| e.to_str()).is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "jpg" | "jpeg" | "png")))
            .collect();
        frames.sort();
        let name = v.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
        let span = (clip_frames - 1) * frame_step;
        let mut start = 0;
        while start + span < frames.len() {
            let f = (0..clip_frames).map(|j| frames[start + j * frame_step].clone()).collect();
            clips.push(Clip { video: name.clone(), frames: f, caption: String::new(), opendv_cmd: None, command: CMD_STRAIGHT });
            start += clip_stride;
        }
    }
    Ok(clips)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parsing_helpers() {
        assert_eq!(seconds(Some(&Value::String("01:02:03".into()))), Some(3723.0));
        assert_eq!(seconds(Some(&serde_json::json!(12.5))), Some(12.5));
        let v = serde_json::json!({"a": "000000123.jpg", "b": 7, "c": true});
        assert_eq!(frame_index(&v, "a", 0, Path::new("x")).unwrap(), 123);
        assert_eq!(frame_index(&v, "b", 0, Path::new("x")).unwrap(), 7);
        assert!(frame_index(&v, "c", 0, Path::new("x")).unwrap_err().to_string().contains("`c`"));
        assert_eq!(pwm_command(2), CMD_LEFT);
        assert_eq!(pwm_command(7), CMD_RIGHT);
        assert_eq!(pwm_command(0), CMD_STRAIGHT);
    }

    #[test]
    fn defaults_are_the_papers_pretraining_sampling() {
        let c = OpenDvConfig::default();
        assert_eq!((c.fps, c.clip_frames, c.frame_step), (10.0, 24, 1), "10 Hz, 24-frame clips");
        assert_eq!(c.context_frames(), vec![0, 10, 20], "one context frame per second");
        // Frames taken every 2nd at 10 Hz are 5 per second: context every 5th clip frame.
        assert_eq!(OpenDvConfig { frame_step: 2, ..c.clone() }.context_frames(), vec![0, 5, 10, 15, 20]);
        assert_eq!(OpenDvConfig { fps: 30.0, clip_frames: 61, ..c }.context_frames(), vec![0, 30, 60]);
    }

    #[test]
    fn a_video_file_where_frames_belong_names_the_extraction_doc() {
        let dir = tempfile::tempdir().unwrap();
        let video = dir.path().join("drive").join("clip.mp4");
        std::fs::create_dir_all(video.parent().unwrap()).unwrap();
        std::fs::write(&video, b"not decoded").unwrap();
        let e = load_video_folder_clips(dir.path(), 4, 4, 1).unwrap_err().to_string();
        assert!(e.contains("clip.mp4") && e.contains("docs/data/opendv.md") && e.contains("ffmpeg"), "{e}");
        // In the OpenDV layout: `<channel>/<video id>.mp4` instead of its frame folder.
        let root = dir.path().join("opendv");
        std::fs::create_dir_all(root.join("full_images/ch")).unwrap();
        std::fs::write(root.join("full_images/ch/vid.mp4"), b"x").unwrap();
        std::fs::create_dir_all(root.join("OpenDV-YouTube-Language")).unwrap();
        let ann = serde_json::json!([{"cmd": 0, "blip": "", "folder": "ch/vid", "first_frame": "000000000.jpg", "last_frame": "000000099.jpg"}]);
        std::fs::write(root.join("OpenDV-YouTube-Language/10hz_YouTube_train.json"), ann.to_string()).unwrap();
        let cfg = OpenDvConfig { root: root.clone(), meta_file: String::new(), ..Default::default() };
        let e = load_opendv_clips(&cfg).unwrap_err().to_string();
        assert!(e.contains("vid.mp4") && e.contains("docs/data/opendv.md"), "{e}");
    }
}
