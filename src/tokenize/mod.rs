//! `pwm tokenize`: a dataset (the synthetic world, an OpenDV-layout root, a nuScenes dataroot or
//! a NAVSIM root) → token shards that pretraining and fine-tuning read by memory mapping
//! (docs/FORMATS.md, "Token shards"; the real planning records: docs/data/planning.md).
//!
//! Output directory:
//! - `index.json` + `shard-*.safetensors`: one `video_clips` record per clip with the context
//!   codes of every frame `[T, Nc]`, the dynamic codes `[T, Nd]`, the per-frame commands `[T]`
//!   and the captions (one line per frame);
//! - for the synthetic world, the planning truth of every frame (what fine-tuning trains on):
//!   `ego` `[T, 9]` = global x, y, yaw, ego-frame vx, vy, ax, ay, yaw rate, speed; `waypoints`
//!   `[T, W, 3]` (x, y, heading at 0.5 s steps in that frame's ego frame) and `waypoint_valid`
//!   `[T, W]`; the shard meta then holds the `synth` config, so evaluation can regenerate each
//!   scene's objects and map;
//! - for nuScenes and NAVSIM ([`planning`]), one packed planning sample per record: no `ego`
//!   rows but the dataset's own ego vector `ego_status` `[E]`, the waypoints of the one current
//!   frame, and the scoring truth as JSON text (`truth`); the shard meta `planning_sample` says
//!   where the current frame is and where the ego status came from;
//! - with the learned codec, each frame's dynamic codes are made with the context frames its
//!   training sequence carries (meta `dynamic_context`): for clips, the video sequence's context
//!   frames every `context_every` frames ([`crate::sequence::VideoSeqConfig::carried_context`]),
//!   for packed planning records the history and current context frames
//!   ([`crate::sequence::planning::carried_context`]);
//! - `tokenizer.json`: the text tokenizer (trained on the captions unless one is given);
//! - the shard index's `meta` records the vocabulary layout the codes and text ids belong to.

pub mod caption_corpus;
pub mod clip_source;
pub mod learned;
pub mod out_dir;
pub mod painter;
pub mod patch;
pub mod planning;
pub mod pwm_release;
pub mod text_corpus;

use crate::config::Config;
use crate::data::ego::EGO_FIELDS;
use crate::data::opendv::{load_opendv_clips, OpenDvConfig};
use clip_source::{ClipSource, RawClip, RealSource};
use crate::data::shards::{FieldSpec, FieldType, Record, ShardWriter, Value};
use crate::observe::Progress;
use crate::text_tokenizer::TextTokenizer;
use crate::vocab::{VocabConfig, VocabLayout, NUM_NAMED_SPECIALS};
use crate::world::{Resolution, SynthConfig};
use anyhow::{bail, Context, Result};
use image::RgbImage;
use patch::{PatchCodec, PatchCodecConfig};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tracing::info;

/// `[data.codec]`: which image tokenizer makes the codes.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CodecConfig {
    /// `patch` (the fixed mean-colour codec) or `learned` (a trained context-guided tokenizer).
    pub kind: String,
    /// Checkpoint of the learned tokenizer (`kind = "learned"`).
    pub checkpoint: String,
    /// Where the learned tokenizer encodes (`cpu`, `cuda`, `cuda:N`): the GPU demo's 2000
    /// scenes would spend minutes of its one GPU call encoding on the host's cores.
    pub device: crate::config::DeviceSetting,
    pub patch: PatchCodecConfig,
}

impl Default for CodecConfig {
    fn default() -> Self {
        Self { kind: "patch".into(), checkpoint: String::new(), device: crate::config::DeviceSetting::Cpu, patch: PatchCodecConfig::default() }
    }
}

/// `[data]` of `pwm tokenize`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TokenizeConfig {
    /// `synthetic` (generated in memory from `[data.synth]`) or `opendv` (an OpenDV-layout root).
    pub source: String,
    /// Output directory of the shards.
    pub out: PathBuf,
    /// Clips per shard file.
    pub records_per_shard: usize,
    /// Clips of a real source decoded at a time (memory against parallelism: src/tokenize/clip_source.rs).
    pub decode_chunk: usize,
    /// Text tokenizer to use (`tokenizer.json`); empty = train a word-level one on the captions.
    pub text_tokenizer: String,
    /// Words kept by the trained word-level tokenizer.
    pub max_text_words: usize,
    /// A high-resolution context frame every this many clip frames, as pretraining's
    /// `data.context_every` must then be (10 = once per second at 10 Hz); the learned codec
    /// encodes each frame with the context that the video sequence carries for it.
    pub context_every: usize,
    /// Resolutions the frames are tokenised at (context, dynamic).
    pub context_resolution: [u32; 2],
    pub dynamic_resolution: [u32; 2],
    pub codec: CodecConfig,
    pub synth: SynthConfig,
    pub opendv: Option<OpenDvConfig>,
    /// `data.source = "nuscenes"`: the dataroot, version and split.
    pub nuscenes: Option<planning::NuscenesSource>,
    /// `data.source = "navsim"`: the root, split and scene filter.
    pub navsim: Option<crate::data::navsim::NavsimConfig>,
    /// `data.source = "pwm-nuscenes"`: the PWM release's nuScenes files.
    pub pwm_nuscenes: Option<crate::data::pwm_nuscenes::PwmNuscenesSource>,
    /// `data.source = "pwm-navsim"`: the PWM release's 10 Hz frame lists (with `[data.navsim]`).
    pub pwm_navsim: Option<crate::data::pwm_navsim::PwmNavsimSource>,
    /// Frames and waypoints of a real planning sample (default: the paper's, per source).
    pub planning: Option<planning::SampleFrames>,
    /// Replace the shards of another dataset found in `out` (otherwise that is refused).
    pub replace: bool,
}

impl Default for TokenizeConfig {
    fn default() -> Self {
        Self {
            source: "synthetic".into(),
            out: PathBuf::from("checkpoints/shards/synthetic"),
            records_per_shard: 256,
            decode_chunk: clip_source::CHUNK_CLIPS,
            text_tokenizer: String::new(),
            max_text_words: 512,
            context_every: 10,
            context_resolution: [256, 448],
            dynamic_resolution: [128, 224],
            codec: CodecConfig::default(),
            synth: SynthConfig::default(),
            opendv: None,
            nuscenes: None,
            navsim: None,
            pwm_nuscenes: None,
            pwm_navsim: None,
            planning: None,
            replace: false,
        }
    }
}


/// The image codec of a tokenize job.
pub enum Codec {
    Patch(PatchCodec),
    Learned(learned::LearnedCodec),
}

impl Codec {
    fn new(cfg: &CodecConfig, file: &str) -> Result<Self> {
        match cfg.kind.as_str() {
            "patch" => Ok(Codec::Patch(PatchCodec::new(&cfg.patch)?)),
            "learned" if cfg.checkpoint.is_empty() => bail!("config {file}: data.codec.kind = \"learned\" needs data.codec.checkpoint (a stage-2 tokenizer run)"),
            "learned" => Ok(Codec::Learned(learned::LearnedCodec::load(Path::new(&cfg.checkpoint), crate::runtime::resolve_device(cfg.device, 0)?)?)),
            other => bail!("config {file}: key `data.codec.kind`: expected \"patch\" or \"learned\", got {other:?}"),
        }
    }

    pub fn codebook_size(&self) -> u32 {
        match self {
            Codec::Patch(p) => p.codebook_size(),
            Codec::Learned(l) => 1 << l.tok.config().high.latent_channels,
        }
    }

    fn dynamic_codebook_size(&self) -> u32 {
        match self {
            Codec::Patch(p) => p.codebook_size(),
            Codec::Learned(l) => 1 << l.tok.config().low.arch.latent_channels,
        }
    }

    /// Codes per context frame and per dynamic frame.
    fn tokens_per_frame(&self) -> (i64, i64) {
        match self {
            Codec::Patch(p) => {
                let ([cr, cc], [dr, dc]) = (p.cfg.context_grid, p.cfg.dynamic_grid);
                ((cr * cc) as i64, (dr * dc) as i64)
            }
            Codec::Learned(l) => {
                let c = l.tok.config();
                let [h, w] = c.high.latent_grid();
                (h * w, c.low.codes_per_frame())
            }
        }
    }

    fn patch_clip(p: &PatchCodec, hi: &[RgbImage], lo: &[RgbImage]) -> Result<(Vec<i64>, Vec<i64>)> {
        let (mut ctx, mut dynamic) = (Vec::new(), Vec::new());
        for (h, l) in hi.iter().zip(lo) {
            ctx.extend(p.encode(h, p.cfg.context_grid)?.into_iter().map(i64::from));
            dynamic.extend(p.encode(l, p.cfg.dynamic_grid)?.into_iter().map(i64::from));
        }
        Ok((ctx, dynamic))
    }
}

/// Runs the tokenize job of `cfg` (its `[data]` section is a [`TokenizeConfig`]).
pub fn run(cfg: &Config) -> Result<PathBuf> {
    let tc: TokenizeConfig = cfg.section("data")?;
    let file = cfg.source.display().to_string();
    let codec = Codec::new(&tc.codec, &file)?;
    if tc.context_every == 0 {
        bail!("config {file}: key `data.context_every` must be at least 1, got 0");
    }
    if tc.decode_chunk == 0 {
        bail!("config {file}: key `data.decode_chunk` must be at least 1, got 0");
    }
    if let Codec::Learned(l) = &codec {
        let c = l.tok.config();
        let want = [c.high.image_size, c.low.arch.image_size].map(|[h, w]| [h as u32, w as u32]);
        if [tc.context_resolution, tc.dynamic_resolution] != want {
            bail!("config {file}: data.context_resolution / dynamic_resolution must be the tokenizer's image sizes {want:?} (from {})", l.source.display());
        }
    }
    let res = |r: [u32; 2]| Resolution { height: r[0], width: r[1] };
    let (hi, lo) = (res(tc.context_resolution), res(tc.dynamic_resolution));

    // 1. Clips: the synthetic world in memory, real sources as lists whose frames are decoded
    //    chunk by chunk in step 3 (clip_source.rs says why).
    let mut real: Option<RealSource> = None;
    let frames_of = |source: &str| tc.planning.clone().unwrap_or_else(|| planning::SampleFrames::default_for(source));
    let mut real_source = |samples: planning::RealSamples, frames: &planning::SampleFrames| {
        let (clips, src) = ClipSource::real(samples, frames);
        real = Some(src);
        clips
    };
    let clips: ClipSource = match tc.source.as_str() {
        "synthetic" => {
            let mut synth = tc.synth.clone();
            synth.hi = hi;
            synth.lo = lo;
            synth.validate().with_context(|| format!("config {file}: [data.synth]"))?;
            ClipSource::synthetic(&synth, cfg.logging.progress)?
        }
        "opendv" => {
            let Some(o) = &tc.opendv else { bail!("config {file}: data.source = \"opendv\" needs a [data.opendv] section") };
            if o.context_every() != tc.context_every {
                bail!("config {file}: key `data.context_every` = {} differs from the {} frames of [data.opendv]'s context_every_s = {} s at {} Hz / frame_step {}", tc.context_every, o.context_every(), o.context_every_s, o.fps, o.frame_step);
            }
            ClipSource::OpenDv(load_opendv_clips(o)?)
        }
        "nuscenes" => {
            let Some(n) = &tc.nuscenes else { bail!("config {file}: data.source = \"nuscenes\" needs a [data.nuscenes] section (dataroot, version, split)") };
            let frames = frames_of("nuscenes");
            real_source(planning::nuscenes_samples(n, &frames, &file)?, &frames)
        }
        "navsim" => {
            let Some(n) = &tc.navsim else { bail!("config {file}: data.source = \"navsim\" needs a [data.navsim] section (root, split, scene_filter)") };
            let frames = frames_of("navsim");
            real_source(planning::navsim_samples(n, &frames, &file)?, &frames)
        }
        "pwm-nuscenes" => {
            let Some(n) = &tc.pwm_nuscenes else { bail!("config {file}: data.source = \"pwm-nuscenes\" needs a [data.pwm_nuscenes] section (root, split)") };
            let frames = frames_of("pwm-nuscenes");
            real_source(pwm_release::pwm_nuscenes_samples(n, &frames, &file)?, &frames)
        }
        "pwm-navsim" => {
            let (Some(n), Some(p)) = (&tc.navsim, &tc.pwm_navsim) else {
                bail!("config {file}: data.source = \"pwm-navsim\" needs a [data.navsim] section (root, split, scene_filter: the logs) and a [data.pwm_navsim] section (frame_logs, blobs: the 10 Hz frame lists)")
            };
            let frames = frames_of("pwm-navsim");
            real_source(pwm_release::pwm_navsim_samples(n, p, &frames, &file)?, &frames)
        }
        other => bail!("config {file}: key `data.source`: expected \"synthetic\", \"opendv\", \"nuscenes\", \"navsim\", \"pwm-nuscenes\" or \"pwm-navsim\", got {other:?}"),
    };
    if clips.len() == 0 && real.is_some() {
        bail!("config {file}: data.source = {:?} gave no planning sample with a full history, future and every image", tc.source);
    }
    let frames = clips.frames()?;

    // 2. Text tokenizer and the vocabulary layout the ids belong to.
    let text = if tc.text_tokenizer.is_empty() {
        TextTokenizer::train_word_level(clips.captions(), tc.max_text_words)?
    } else {
        TextTokenizer::load(Path::new(&tc.text_tokenizer))?
    };
    let vocab = VocabConfig {
        text_vocab_size: text.vocab_size(),
        sot_eot_id: text.eot_id(),
        num_specials: NUM_NAMED_SPECIALS,
        context_codebook_size: codec.codebook_size(),
        dynamic_codebook_size: codec.dynamic_codebook_size(),
        showo_compat_ids: false,
    };
    let layout = VocabLayout::new(&vocab)?;

    // 3. Codes, in parallel over clips, written in clip order.
    let (nc, nd) = codec.tokens_per_frame();
    let t = frames as i64;
    let mut fields = vec![
        FieldSpec { name: "context".into(), dtype: FieldType::I16, shape: vec![t, nc] },
        FieldSpec { name: "dynamic".into(), dtype: FieldType::I16, shape: vec![t, nd] },
        FieldSpec { name: "command".into(), dtype: FieldType::I16, shape: vec![t] },
        FieldSpec { name: "captions".into(), dtype: FieldType::Text, shape: vec![] },
    ];
    let with_truth = clips.with_truth();
    let w = match &real {
        Some(r) => r.frames.waypoints as i64,
        None => tc.synth.future_waypoints as i64,
    };
    if with_truth && real.is_none() {
        fields.push(FieldSpec { name: "ego".into(), dtype: FieldType::F32, shape: vec![t, EGO_FIELDS as i64] });
    }
    if with_truth {
        fields.push(FieldSpec { name: "waypoints".into(), dtype: FieldType::F32, shape: vec![t, w, 3] });
        fields.push(FieldSpec { name: "waypoint_valid".into(), dtype: FieldType::I16, shape: vec![t, w] });
    }
    if let Some(r) = &real {
        fields.push(FieldSpec { name: "ego_status".into(), dtype: FieldType::F32, shape: vec![r.ego_dim as i64] });
        fields.push(FieldSpec { name: "truth".into(), dtype: FieldType::Text, shape: vec![] });
    }
    let mut synth_used = tc.synth.clone();
    synth_used.hi = hi;
    synth_used.lo = lo;
    let mut meta = serde_json::json!({
        "vocab": vocab,
        "vocab_total": layout.total(),
        "context_tokens": nc, "dynamic_tokens": nd, "frames": t,
        "context_resolution": tc.context_resolution, "dynamic_resolution": tc.dynamic_resolution,
        "codec": tc.codec, "source": tc.source, "fps": tc.synth.fps, "context_every": tc.context_every,
        "code_version": crate::code_version(),
    });
    match &real {
        Some(r) => {
            meta["fps"] = serde_json::json!(r.fps);
            meta["future_waypoints"] = serde_json::json!(w);
            meta["planning_sample"] = serde_json::json!({
                "style": r.style, "current_frame": r.frames.history_frames, "frames": r.frames,
                "ego_status_source": r.ego_status_source, "ego_status_dim": r.ego_dim,
                "incomplete_samples": r.incomplete, "missing_image_samples": r.missing_images,
                "ego_status_counts": r.ego_status_counts,
                "source_config": match tc.source.as_str() {
                    "nuscenes" => serde_json::to_value(&tc.nuscenes)?,
                    "pwm-nuscenes" => serde_json::to_value(&tc.pwm_nuscenes)?,
                    "pwm-navsim" => serde_json::json!({ "navsim": tc.navsim, "pwm_navsim": tc.pwm_navsim }),
                    _ => serde_json::to_value(&tc.navsim)?,
                },
            });
        }
        None if with_truth => {
            meta["synth"] = serde_json::to_value(&synth_used)?;
            meta["future_waypoints"] = serde_json::json!(w);
        }
        None => {}
    }
    // The context frames each dynamic frame is encoded with: those its sequence carries.
    let t_ctx = match &codec { Codec::Learned(l) => l.context_frames(), Codec::Patch(_) => 0 };
    let carried: Vec<Vec<usize>> = match &real {
        Some(r) => (0..frames).map(|j| crate::sequence::planning::carried_context(0, r.frames.history_frames, j, t_ctx)).collect(),
        None => {
            let seq = crate::sequence::VideoSeqConfig { context_every: tc.context_every, ..Default::default() };
            (0..frames).map(|j| seq.carried_context(j, t_ctx)).collect()
        }
    };
    if let Codec::Learned(_) = codec {
        meta["dynamic_context"] = serde_json::json!(if real.is_some() { crate::data::clips::CARRIED_PLANNING } else { crate::data::clips::CARRIED_VIDEO });
    }
    out_dir::check_out_dir(&tc.out, "video_clips", &fields, &meta, tc.replace, &file)?;
    let record = |c: &RawClip, ctx: Vec<i64>, dynamic: Vec<i64>| -> Result<Record> {
        let mut r = Record::from([
            ("context".into(), Value::Int(ctx)),
            ("dynamic".into(), Value::Int(dynamic)),
            ("command".into(), Value::Int(c.commands.clone())),
            ("captions".into(), Value::Text(c.captions.join("\n"))),
        ]);
        if let (true, Some(truth)) = (with_truth, &c.truth) {
            if c.real.is_none() {
                r.insert("ego".into(), Value::Float(truth.ego.clone()));
            }
            r.insert("waypoints".into(), Value::Float(truth.waypoints.clone()));
            r.insert("waypoint_valid".into(), Value::Int(truth.valid.clone()));
        }
        if let Some((ego, truth)) = &c.real {
            r.insert("ego_status".into(), Value::Float(ego.clone()));
            r.insert("truth".into(), Value::Text(truth.clone()));
        }
        Ok(r)
    };
    // Shards go to a staging folder and move into `data.out` only once every clip is encoded,
    // so a bad image met halfway leaves the dataset already there intact.
    let staging = tc.out.join(out_dir::STAGING);
    if staging.exists() {
        std::fs::remove_dir_all(&staging).with_context(|| format!("cannot remove the unfinished {}", staging.display()))?;
    }
    let mut writer = ShardWriter::create(&staging, "video_clips", fields, meta, tc.records_per_shard)?;
    let n_clips = clips.len();
    let bar = Progress::new("tokenize", n_clips as u64, cfg.logging.progress);
    clips.for_each_chunk(tc.decode_chunk, hi, lo, |chunk: Vec<RawClip>| {
        // The learned codec runs libtorch's own intra-op threads; the patch codec is plain Rust.
        let encoded: Vec<Record> = match &codec {
            Codec::Patch(p) => chunk
                .par_iter()
                .map(|c| -> Result<Record> {
                    let (ctx, dynamic) = Codec::patch_clip(p, &c.hi, &c.lo)?;
                    record(c, ctx, dynamic)
                })
                .collect::<Result<_>>()?,
            Codec::Learned(l) => chunk
                .iter()
                .map(|c| {
                    let (ctx, dynamic) = l.encode_clip_carried(&c.hi, &c.lo, &carried)?;
                    record(c, ctx, dynamic)
                })
                .collect::<Result<_>>()?,
        };
        bar.inc(encoded.len() as u64);
        encoded.into_iter().try_for_each(|r| writer.push(r))
    })?;
    bar.finish();
    let index = writer.finish()?;
    out_dir::commit_staged(&staging, &tc.out, &index)?;
    text.save(&tc.out.join(crate::file_names::TEXT_TOKENIZER))?;
    info!("tokenized {n_clips} clips of {frames} frames into {} shard(s) in {}", index.shards.len(), tc.out.display());
    Ok(tc.out)
}
