//! Where the tokenizer schedule's frames come from (`[[data.sources]]`, docs/data/opendv.md):
//! OpenDV-YouTube clips, nuScenes camera clips, plain frame folders or the synthetic world, each
//! with a weight, and the deterministic draw of a source per training sample.
//!
//! The draw: the sample at global stream position `pos` takes its source from
//! (run seed, `pos`) alone, then the next entry of that source's own shuffled epoch stream. The
//! per-source cursors are the only state (they go into the checkpoint), so a resumed run, on any
//! number of ranks, draws what the uninterrupted one would have. With one source every position
//! goes to it and its cursor equals the global one: the draws of a one-source run are those of
//! the single `data.source` it replaces.
//!
//! Real footage is listed, not loaded: at start a clip of a folder source (OpenDV, nuScenes,
//! frame folders) is its frame paths, and only the frames a draw picks are decoded, when it is
//! drawn ([`SceneFrames::hi`] / [`SceneFrames::lo`]), so a full-scale OpenDV folder needs no
//! memory for its frames. The synthetic world renders its scenes at start (it has no files).

use crate::data::frame::load_frame;
use crate::data::nuscenes::camera_clips::{nuscenes_camera_clips, NuscenesClipConfig};
use crate::data::opendv::{load_opendv_clips, load_video_folder_clips, Clip, OpenDvConfig};
use crate::data::sampler::EpochSampler;
use crate::runtime::splitmix64;
use crate::world::{generate_scene, SynthConfig};
use anyhow::{bail, Context, Result};
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::ops::Range;
use std::path::PathBuf;
use crate::world::Resolution;
use tch::{Kind, Tensor};

/// Source kinds, as `kind` spells them.
const KINDS: [&str; 4] = ["opendv", "nuscenes", "frames", "synthetic"];
/// Salt of the source draw, so that it is independent of the window draw of the same position.
const SOURCE_SALT: u64 = 0x50_75_72_63_65_4D_69_78;

/// `[data.sources.frames]`: a plain folder of frame folders (`<root>/<video>/*.{jpg,png}`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct FrameFolderConfig {
    pub root: PathBuf,
    /// Frames per clip (at least `data.window`).
    pub clip_frames: usize,
    /// Frames between the starts of consecutive clips of a video.
    pub clip_stride: usize,
    /// Frames between consecutive clip frames.
    pub frame_step: usize,
}

impl Default for FrameFolderConfig {
    fn default() -> Self {
        Self { root: PathBuf::from("data/frames"), clip_frames: 30, clip_stride: 30, frame_step: 1 }
    }
}

/// One `[[data.sources]]` entry.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TokenizerSource {
    /// `opendv`, `nuscenes`, `frames` or `synthetic` (the world of `[data.synth]`).
    pub kind: String,
    /// Label of its metrics (`<name>/low_psnr`, `draws/<name>`); empty = `kind`.
    pub name: String,
    /// Relative share of the training draws.
    pub weight: f64,
    /// Clips held out (the last ones of this source) as its fixed evaluation set.
    pub eval_clips: usize,
    pub opendv: Option<OpenDvConfig>,
    pub nuscenes: Option<NuscenesClipConfig>,
    pub frames: Option<FrameFolderConfig>,
}

impl Default for TokenizerSource {
    fn default() -> Self {
        Self { kind: "synthetic".into(), name: String::new(), weight: 1.0, eval_clips: 2, opendv: None, nuscenes: None, frames: None }
    }
}

impl TokenizerSource {
    pub fn label(&self) -> &str {
        if self.name.is_empty() { &self.kind } else { &self.name }
    }
}

/// The sources of a config: `[[data.sources]]`, or the one `data.source` of older configs
/// (`legacy_*`: its kind, OpenDV section and held-out scenes).
pub fn resolve(sources: &[TokenizerSource], legacy_kind: &str, legacy_opendv: &Option<OpenDvConfig>, legacy_eval: usize, file: &str) -> Result<Vec<TokenizerSource>> {
    let list = if sources.is_empty() {
        if !matches!(legacy_kind, "synthetic" | "opendv") {
            bail!("config {file}: key `data.source`: expected \"synthetic\" or \"opendv\" (other kinds go in [[data.sources]]), got {legacy_kind:?}");
        }
        if legacy_kind == "opendv" && legacy_opendv.is_none() {
            bail!("config {file}: data.source = \"opendv\" needs a [data.opendv] section");
        }
        vec![TokenizerSource { kind: legacy_kind.into(), eval_clips: legacy_eval, opendv: legacy_opendv.clone(), ..Default::default() }]
    } else {
        if legacy_kind != "synthetic" || legacy_opendv.is_some() {
            bail!("config {file}: give either `data.source` / [data.opendv] or [[data.sources]], not both (the sources list replaces them)");
        }
        sources.to_vec()
    };
    let mut seen = std::collections::BTreeSet::new();
    for (i, s) in list.iter().enumerate() {
        let at = format!("config {file}: data.sources[{i}]");
        if !KINDS.contains(&s.kind.as_str()) {
            bail!("{at}: key `kind`: expected one of {KINDS:?}, got {:?}", s.kind);
        }
        if !(s.weight >= 0.0 && s.weight.is_finite()) {
            bail!("{at}: key `weight`: must be a finite number ≥ 0, got {}", s.weight);
        }
        if !seen.insert(s.label().to_string()) {
            bail!("{at}: name {:?} is used twice (set `name` to tell the sources apart)", s.label());
        }
        let needs = match s.kind.as_str() {
            "opendv" => s.opendv.is_none().then_some("opendv"),
            "nuscenes" => s.nuscenes.is_none().then_some("nuscenes"),
            "frames" => s.frames.is_none().then_some("frames"),
            _ => None,
        };
        if let Some(section) = needs {
            bail!("{at}: kind = {:?} needs a [data.sources.{section}] section", s.kind);
        }
    }
    if list.iter().all(|s| s.weight == 0.0) {
        bail!("config {file}: data.sources: every weight is 0, nothing to draw");
    }
    Ok(list)
}

/// Frames of one clip, handed over as tensors in [−1, 1], [3, H, W], at either resolution.
pub enum SceneFrames {
    /// Rendered at start (the synthetic world).
    Decoded { hi: Vec<Tensor>, lo: Vec<Tensor> },
    /// Frame files, decoded (resized and centre-cropped) when a frame is asked for.
    Files { paths: Vec<PathBuf>, hi: Resolution, lo: Resolution },
}

impl SceneFrames {
    pub fn len(&self) -> usize {
        match self {
            Self::Decoded { hi, .. } => hi.len(),
            Self::Files { paths, .. } => paths.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Frame `i` at the context (high) resolution.
    pub fn hi(&self, i: usize) -> Result<Tensor> {
        self.frame(i, true)
    }

    /// Frame `i` at the dynamic (low) resolution.
    pub fn lo(&self, i: usize) -> Result<Tensor> {
        self.frame(i, false)
    }

    fn frame(&self, i: usize, high: bool) -> Result<Tensor> {
        match self {
            Self::Decoded { hi, lo } => Ok((if high { hi } else { lo })[i].shallow_clone()),
            Self::Files { paths, hi, lo } => Ok(to_tensor(&load_frame(&paths[i], if high { *hi } else { *lo })?)),
        }
    }
}

pub fn to_tensor(img: &RgbImage) -> Tensor {
    let (w, h) = img.dimensions();
    Tensor::from_slice(img.as_raw()).view([h as i64, w as i64, 3]).permute([2, 0, 1]).to_kind(Kind::Float) / 127.5 - 1.0
}

/// A loaded source: its clips are `train` then `eval` of the flat clip list.
#[derive(Debug, Clone)]
pub struct LoadedSource {
    pub name: String,
    pub weight: f64,
    pub train: Range<usize>,
    pub eval: Range<usize>,
}

fn clip_frames(clips: Vec<Clip>, synth: &SynthConfig) -> Vec<SceneFrames> {
    clips.into_iter().map(|c| SceneFrames::Files { paths: c.frames, hi: synth.hi, lo: synth.lo }).collect()
}

/// The clips of one source (`synth` gives the frame sizes and the synthetic world).
fn load_one(s: &TokenizerSource, synth: &SynthConfig, at: &str) -> Result<Vec<SceneFrames>> {
    let clips = match s.kind.as_str() {
        "synthetic" => {
            return (0..synth.scenes)
                .map(|i| -> Result<SceneFrames> {
                    let sc = generate_scene(synth, i)?;
                    Ok(SceneFrames::Decoded { hi: sc.frames.iter().map(|f| to_tensor(&f.hi)).collect(), lo: sc.frames.iter().map(|f| to_tensor(&f.lo)).collect() })
                })
                .collect()
        }
        "opendv" => load_opendv_clips(s.opendv.as_ref().expect("resolve checked")).with_context(|| format!("{at}.opendv"))?,
        "nuscenes" => nuscenes_camera_clips(s.nuscenes.as_ref().expect("resolve checked"), &format!("{at}.nuscenes"))?,
        _ => {
            let f = s.frames.as_ref().expect("resolve checked");
            load_video_folder_clips(&f.root, f.clip_frames, f.clip_stride, f.frame_step).with_context(|| format!("{at}.frames"))?
        }
    };
    Ok(clip_frames(clips, synth))
}

/// Loads every source into one clip list; each source must leave a training clip after its
/// `eval_clips` and hold clips of at least `window` frames.
pub fn load(sources: &[TokenizerSource], synth: &SynthConfig, window: usize, file: &str) -> Result<(Vec<SceneFrames>, Vec<LoadedSource>)> {
    let (mut all, mut loaded) = (Vec::new(), Vec::new());
    for (i, s) in sources.iter().enumerate() {
        let at = format!("config {file}: data.sources[{i}] ({})", s.label());
        let clips = load_one(s, synth, &at)?;
        let shortest = clips.iter().map(SceneFrames::len).min().unwrap_or(0);
        if clips.is_empty() {
            bail!("{at}: no clip (check its root and clip_frames)");
        }
        if window > shortest {
            bail!("{at}: key `data.window` = {window} does not fit the {shortest} frames of its shortest clip (raise the source's clip_frames)");
        }
        if s.eval_clips >= clips.len() {
            bail!("{at}: key `eval_clips` = {} leaves no training clip of {}", s.eval_clips, clips.len());
        }
        let lo = all.len();
        let split = lo + clips.len() - s.eval_clips;
        all.extend(clips);
        loaded.push(LoadedSource { name: s.label().to_string(), weight: s.weight, train: lo..split, eval: split..all.len() });
    }
    Ok((all, loaded))
}

/// The weighted draw of sources and clips (see the module docs).
pub struct SourceMix {
    seed: u64,
    /// Weights normalised to sum to 1.
    weights: Vec<f64>,
    samplers: Vec<EpochSampler>,
    offsets: Vec<usize>,
}

impl SourceMix {
    pub fn new(sources: &[LoadedSource], seed: u64) -> Self {
        let total: f64 = sources.iter().map(|s| s.weight).sum();
        let weights = sources.iter().map(|s| s.weight / total).collect();
        // Source 0 shuffles with the run seed itself: a one-source run draws as before the mix.
        let samplers = sources.iter().enumerate().map(|(k, s)| EpochSampler::new(s.train.len() as u64, seed.wrapping_add(k as u64), true)).collect();
        Self { seed, weights, samplers, offsets: sources.iter().map(|s| s.train.start).collect() }
    }

    pub fn sources(&self) -> usize {
        self.samplers.len()
    }

    /// The source of global stream position `pos`.
    pub fn source_at(&self, pos: u64) -> usize {
        if self.weights.len() == 1 {
            return 0;
        }
        let u = (splitmix64(self.seed ^ SOURCE_SALT ^ pos) >> 11) as f64 / (1u64 << 53) as f64;
        let mut acc = 0.0;
        for (k, &w) in self.weights.iter().enumerate() {
            acc += w;
            if w > 0.0 && u < acc {
                return k;
            }
        }
        // Rounding left u at or above the sum: the last source with a weight takes it.
        self.weights.iter().rposition(|&w| w > 0.0).unwrap_or(0)
    }

    /// The clips (flat indices) of positions `first..first + b`, in a step that starts at
    /// global `cursor` and spans `width` positions (all ranks); advances `cursors` (one per
    /// source) past the whole step.
    pub fn step(&mut self, cursors: &mut [u64], cursor: u64, width: usize, first: u64, b: usize) -> Vec<usize> {
        let mut taken = vec![0u64; self.sources()];
        let mut out = Vec::with_capacity(b);
        for pos in cursor..cursor + width as u64 {
            let k = self.source_at(pos);
            if (first..first + b as u64).contains(&pos) {
                out.push(self.offsets[k] + self.samplers[k].at(cursors[k] + taken[k]) as usize);
            }
            taken[k] += 1;
        }
        for (c, t) in cursors.iter_mut().zip(taken) {
            *c += t;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn src(name: &str, weight: f64, n: usize) -> LoadedSource {
        LoadedSource { name: name.into(), weight, train: 0..n, eval: n..n }
    }

    #[test]
    fn folder_frames_are_decoded_only_when_drawn() {
        let d = tempfile::tempdir().unwrap();
        let res = |height, width| Resolution { height, width };
        for (video, bad) in [("a", None), ("b", Some(2))] {
            std::fs::create_dir_all(d.path().join(video)).unwrap();
            for i in 0..4 {
                let p = d.path().join(format!("{video}/{i:09}.png"));
                if Some(i) == bad {
                    std::fs::write(&p, b"not a png").unwrap();
                } else {
                    image::RgbImage::from_pixel(16, 12, image::Rgb([i as u8 * 60, 0, 0])).save(&p).unwrap();
                }
            }
        }
        let source = TokenizerSource { kind: "frames".into(), eval_clips: 1, frames: Some(FrameFolderConfig { root: d.path().into(), clip_frames: 4, clip_stride: 4, frame_step: 1 }), ..Default::default() };
        let synth = SynthConfig { hi: res(8, 12), lo: res(4, 6), ..SynthConfig::default() };
        // The undecodable frame does not stop loading: nothing is decoded yet.
        let (clips, _) = load(&[source], &synth, 4, "t.toml").unwrap();
        assert_eq!(clips.iter().map(SceneFrames::len).collect::<Vec<_>>(), [4, 4]);
        assert!(matches!(clips[0], SceneFrames::Files { .. }), "folder clips are listed, not decoded");
        assert_eq!(clips[0].hi(3).unwrap().size(), [3, 8, 12]);
        assert_eq!(clips[1].lo(1).unwrap().size(), [3, 4, 6]);
        // Red channel of frame 3 (180) in [-1, 1].
        assert!((clips[0].lo(3).unwrap().double_value(&[0, 0, 0]) - (180.0 / 127.5 - 1.0)).abs() < 1e-4);
        let e = clips[1].hi(2).unwrap_err().to_string();
        assert!(e.contains("000000002.png"), "drawing the bad frame names it: {e}");
    }

    #[test]
    fn one_source_draws_as_the_plain_epoch_sampler() {
        let mut mix = SourceMix::new(&[src("a", 1.0, 7)], 11);
        let mut plain = EpochSampler::new(7, 11, true);
        let mut cursors = vec![0];
        for step in 0..6u64 {
            let got = mix.step(&mut cursors, step * 4, 4, step * 4 + 2, 2);
            assert_eq!(got, plain.rank_batch(step * 4, 1, 2).iter().map(|&i| i as usize).collect::<Vec<_>>());
        }
        assert_eq!(cursors, vec![24]);
    }

    #[test]
    fn sources_follow_their_weights_and_ranks_agree_with_one_rank() {
        let sources = [LoadedSource { train: 0..5, ..src("a", 3.0, 5) }, LoadedSource { train: 5..9, ..src("b", 1.0, 4) }, LoadedSource { train: 9..12, ..src("c", 0.0, 3) }];
        let mix = SourceMix::new(&sources, 3);
        let n = 4000u64;
        let counts = (0..n).fold([0u64; 3], |mut c, p| { c[mix.source_at(p)] += 1; c });
        assert_eq!(counts[2], 0, "weight 0 is never drawn");
        assert!((counts[0] as f64 / n as f64 - 0.75).abs() < 0.03, "{counts:?}");
        // Two ranks of batch 2 draw, together, what one rank of batch 4 draws.
        let (mut one, mut two) = (SourceMix::new(&sources, 3), SourceMix::new(&sources, 3));
        let (mut c1, mut c2) = (vec![0; 3], vec![0; 3]);
        for step in 0..10u64 {
            let all = one.step(&mut c1, step * 4, 4, step * 4, 4);
            let mut r0 = c2.clone();
            let mut parts = two.step(&mut r0, step * 4, 4, step * 4, 2);
            parts.extend(two.step(&mut c2, step * 4, 4, step * 4 + 2, 2));
            assert_eq!(r0, c2, "every rank advances the cursors alike");
            assert_eq!(all, parts);
            assert!(all.iter().all(|&i| i < 9), "clips of the drawn sources only: {all:?}");
        }
        assert_eq!(c1.iter().sum::<u64>(), 40);
    }
}
