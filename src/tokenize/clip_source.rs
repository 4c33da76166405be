//! The clips a tokenize job encodes, loaded a chunk at a time.
//!
//! A real dataset does not fit in memory as decoded frames: nuScenes trainval's ~34k packed
//! planning records of 23 frames at 256×448 + 128×224 are about 340 GB of pixels. So the real
//! sources (nuScenes, NAVSIM, the PWM release's layouts, OpenDV) are listed first (paths, truth,
//! captions: small), and their frames are decoded [`CHUNK_CLIPS`] clips at a time, encoded and
//! written before the next chunk is read. The synthetic world is generated in memory as before:
//! it is the small embedded default and its captions come out of the same generation.

use super::planning::{EgoStatusCounts, RealSample, RealSamples, SampleFrames};
use crate::data::ego::EgoRow;
use crate::data::frame::{decode_rgb, resize_center_crop};
use crate::data::opendv::Clip;
use crate::world::{generate_scene, Resolution, SynthConfig};
use anyhow::{bail, Context, Result};
use image::RgbImage;
use rayon::prelude::*;
use std::path::Path;

/// Clips decoded per chunk by default (`data.decode_chunk`): enough to keep every core busy, small enough that a chunk of
/// paper-shape planning records (23 frames, about 0.4 MB of pixels each) stays under 1 GB.
pub const CHUNK_CLIPS: usize = 96;

/// Planning truth of a clip, one entry per frame.
#[derive(Default)]
pub(super) struct ClipTruth {
    pub ego: Vec<f32>,
    pub waypoints: Vec<f32>,
    pub valid: Vec<i64>,
}

/// A clip ready to be tokenised.
pub(super) struct RawClip {
    pub hi: Vec<RgbImage>,
    pub lo: Vec<RgbImage>,
    pub captions: Vec<String>,
    pub commands: Vec<i64>,
    pub truth: Option<ClipTruth>,
    /// A real planning sample's ego vector and scoring truth (JSON).
    pub real: Option<(Vec<f32>, String)>,
}

/// Where a real planning sample's frames and truth come from, and how they were cut.
pub(super) struct RealSource {
    pub style: &'static str,
    pub ego_status_source: &'static str,
    pub ego_status_counts: Option<EgoStatusCounts>,
    pub fps: usize,
    pub frames: SampleFrames,
    pub ego_dim: usize,
    pub incomplete: usize,
    pub missing_images: usize,
}

/// The clips of a tokenize job.
pub(super) enum ClipSource {
    /// Generated in memory (the synthetic world).
    Loaded(Vec<RawClip>),
    /// Real planning samples, decoded per chunk.
    Real { samples: Vec<RealSample>, frames: SampleFrames },
    /// OpenDV clips, decoded per chunk.
    OpenDv(Vec<Clip>),
}

impl ClipSource {
    /// The synthetic world's scenes, generated in parallel.
    pub fn synthetic(cfg: &SynthConfig, progress: bool) -> Result<Self> {
        let bar = crate::observe::Progress::new("generate", cfg.scenes as u64, progress);
        let clips = (0..cfg.scenes)
            .into_par_iter()
            .map(|i| {
                let c = synthetic_clip(cfg, i);
                bar.inc(1);
                c
            })
            .collect::<Result<Vec<_>>>()?;
        bar.finish();
        Ok(ClipSource::Loaded(clips))
    }

    /// Real planning samples and what the shard meta says about them.
    pub fn real(samples: RealSamples, frames: &SampleFrames) -> (Self, RealSource) {
        let ego_dim = samples.samples.first().map_or(0, |s| s.ego_status.len());
        let src = RealSource {
            style: samples.style,
            ego_status_source: samples.ego_status_source,
            ego_status_counts: samples.ego_status_counts.clone(),
            fps: samples.fps,
            frames: frames.clone(),
            ego_dim,
            incomplete: samples.incomplete,
            missing_images: samples.missing_images,
        };
        (ClipSource::Real { samples: samples.samples, frames: frames.clone() }, src)
    }

    pub fn len(&self) -> usize {
        match self {
            ClipSource::Loaded(c) => c.len(),
            ClipSource::Real { samples, .. } => samples.len(),
            ClipSource::OpenDv(c) => c.len(),
        }
    }

    /// Frames per clip, the same for every clip.
    pub fn frames(&self) -> Result<usize> {
        let counts: Vec<usize> = match self {
            ClipSource::Loaded(c) => c.iter().map(|c| c.hi.len()).collect(),
            ClipSource::Real { samples, .. } => samples.iter().map(|s| s.frames.len()).collect(),
            ClipSource::OpenDv(c) => c.iter().map(|c| c.frames.len()).collect(),
        };
        match counts.first() {
            Some(&n) if n > 0 && counts.iter().all(|&c| c == n) => Ok(n),
            _ => bail!("every clip must have the same, non-zero number of frames"),
        }
    }

    /// Whether every clip carries planning truth (waypoints).
    pub fn with_truth(&self) -> bool {
        match self {
            ClipSource::Loaded(c) => c.iter().all(|c| c.truth.is_some()),
            ClipSource::Real { .. } => true,
            ClipSource::OpenDv(_) => false,
        }
    }

    /// Every frame's caption, in clip order (what a word-level text tokenizer is trained on).
    pub fn captions(&self) -> Vec<&str> {
        match self {
            ClipSource::Loaded(c) => c.iter().flat_map(|c| c.captions.iter().map(String::as_str)).collect(),
            ClipSource::Real { samples, .. } => samples.iter().flat_map(|s| std::iter::repeat_n(s.caption.as_str(), s.frames.len())).collect(),
            ClipSource::OpenDv(c) => c.iter().flat_map(|c| std::iter::repeat_n(c.caption.as_str(), c.frames.len())).collect(),
        }
    }

    /// Hands the clips to `f` in order, `chunk` at a time, decoding the frames of real sources
    /// at the context (`hi`) and dynamic (`lo`) resolutions just before.
    pub fn for_each_chunk(self, chunk: usize, hi: Resolution, lo: Resolution, mut f: impl FnMut(Vec<RawClip>) -> Result<()>) -> Result<()> {
        match self {
            ClipSource::Loaded(mut clips) => {
                while !clips.is_empty() {
                    let rest = clips.split_off(chunk.min(clips.len()));
                    f(std::mem::replace(&mut clips, rest))?;
                }
                Ok(())
            }
            ClipSource::Real { samples, frames } => {
                for part in samples.chunks(chunk) {
                    f(part.par_iter().map(|s| real_clip(s, &frames, hi, lo)).collect::<Result<_>>()?)?;
                }
                Ok(())
            }
            ClipSource::OpenDv(clips) => {
                for part in clips.chunks(chunk) {
                    f(part.par_iter().map(|c| opendv_clip(c, hi, lo)).collect::<Result<_>>()?)?;
                }
                Ok(())
            }
        }
    }
}

/// One image at both resolutions, decoded once (decoding, not resizing, is most of the cost of
/// reading a camera frame, and every frame is needed at both).
fn load_both(path: &Path, hi: Resolution, lo: Resolution) -> Result<(RgbImage, RgbImage)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading image {}", path.display()))?;
    let img = decode_rgb(&bytes, &format!("image {}", path.display()))?;
    Ok((resize_center_crop(&img, hi), resize_center_crop(&img, lo)))
}

fn real_clip(s: &RealSample, frames: &SampleFrames, hi: Resolution, lo: Resolution) -> Result<RawClip> {
    let (t, h, w) = (frames.packed(), frames.history_frames, frames.waypoints);
    let mut clip = RawClip { hi: vec![], lo: vec![], captions: vec![s.caption.clone(); t], commands: vec![s.command as i64; t], truth: None, real: None };
    for p in &s.frames {
        let (a, b) = load_both(p, hi, lo)?;
        clip.hi.push(a);
        clip.lo.push(b);
    }
    // Waypoints per frame as the synthetic shards hold them; only the current frame's exist.
    let mut truth = ClipTruth { ego: vec![], waypoints: vec![0.0; t * w * 3], valid: vec![0; t * w] };
    for (k, (g, &m)) in s.truth.gt.iter().zip(&s.truth.mask).enumerate().take(w) {
        truth.waypoints[(h * w + k) * 3..(h * w + k) * 3 + 3].copy_from_slice(&g.map(|v| v as f32));
        truth.valid[h * w + k] = m as i64;
    }
    clip.truth = Some(truth);
    clip.real = Some((s.ego_status.clone(), serde_json::to_string(&s.truth)?));
    Ok(clip)
}

fn synthetic_clip(cfg: &SynthConfig, index: usize) -> Result<RawClip> {
    let scene = generate_scene(cfg, index)?;
    let mut clip = RawClip { hi: vec![], lo: vec![], captions: vec![], commands: vec![], truth: Some(ClipTruth::default()), real: None };
    for f in scene.frames {
        let t = &f.truth;
        let truth = clip.truth.as_mut().expect("synthetic clips carry truth");
        truth.ego.extend(EgoRow::from_truth(t).to_field());
        truth.waypoints.extend(t.waypoints.iter().flatten().map(|&v| v as f32));
        truth.valid.extend(t.waypoint_valid.iter().map(|&v| v as i64));
        clip.hi.push(f.hi);
        clip.lo.push(f.lo);
        clip.captions.push(f.truth.caption);
        clip.commands.push(f.truth.command as i64);
    }
    Ok(clip)
}

fn opendv_clip(clip: &Clip, hi: Resolution, lo: Resolution) -> Result<RawClip> {
    let mut out = RawClip { hi: vec![], lo: vec![], captions: vec![], commands: vec![], truth: None, real: None };
    for p in &clip.frames {
        let (a, b) = load_both(p, hi, lo)?;
        out.hi.push(a);
        out.lo.push(b);
        out.captions.push(clip.caption.clone());
        out.commands.push(clip.command as i64);
    }
    Ok(out)
}
