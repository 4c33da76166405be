//! `pwm forecast --checkpoint DIR`: future frames of held-out clips from a pretraining
//! checkpoint, as codes (JSON) and PNG strips (ground truth above, forecast below).

use crate::checkpoint::{verify, CheckpointStore, MANIFEST};
use crate::config::{apply_override, Config};
use crate::data::shards::ShardDataset;
use crate::forecast::{forecast, Sampling};
use crate::model::{load_phi, LoadOptions};
use crate::schedule::pretrain::PretrainData;
use crate::sequence::{VideoFrame, VideoSeqConfig};
use crate::tokenize::patch::PatchCodec;
use crate::tokenize::CodecConfig;
use crate::vocab::{VocabConfig, VocabLayout};
use anyhow::{anyhow, bail, Context, Result};
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// `--set forecast.*` options.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct ForecastOptions {
    /// History frames given to the model.
    history: usize,
    /// Frames to forecast.
    frames: usize,
    /// Held-out clips to forecast (the last ones of the shards).
    clips: usize,
    /// 0 = greedy; otherwise the sampling temperature.
    temperature: f64,
    /// Output directory (default `<run dir>/forecast`).
    out: String,
    device: String,
}

impl Default for ForecastOptions {
    fn default() -> Self {
        Self { history: 4, frames: 6, clips: 2, temperature: 0.0, out: String::new(), device: "cpu".into() }
    }
}

fn checkpoint_dir(dir: &Path) -> Result<PathBuf> {
    if dir.join(MANIFEST).exists() {
        return Ok(dir.to_path_buf());
    }
    let store = CheckpointStore::new(dir, 2);
    store.list()?.first().map(|(_, d)| d.clone()).ok_or_else(|| anyhow!("{} holds no checkpoint (no manifest.json)", dir.display()))
}

pub fn run(dir: &Path, sets: &[String]) -> Result<()> {
    let ckpt = checkpoint_dir(dir)?;
    let manifest = verify(&ckpt)?;
    let cfg = Config::from_toml_str(&manifest.config, &ckpt.join(MANIFEST), &[])?;
    if cfg.run.schedule != "pretrain" {
        bail!("{}: a `{}` checkpoint; forecasting needs a pretraining checkpoint", ckpt.display(), cfg.run.schedule);
    }
    let mut table = toml::Table::new();
    for s in sets {
        let item = s.strip_prefix("forecast.").ok_or_else(|| anyhow!("--set {s}: pwm forecast takes forecast.* keys"))?;
        apply_override(&mut table, item).with_context(|| format!("--set {s}"))?;
    }
    let opts: ForecastOptions = serde_path_to_error::deserialize(toml::Value::Table(table)).map_err(|e| anyhow!("--set forecast.{}: {}", e.path(), e.inner()))?;
    let data: PretrainData = cfg.section("data")?;
    let ds = ShardDataset::open(&data.shards, true)?;
    let meta = &ds.index.meta;
    let vocab: VocabConfig = serde_json::from_value(meta["vocab"].clone())?;
    let layout = VocabLayout::new(&vocab)?;
    let codec_cfg: CodecConfig = serde_json::from_value(meta["codec"].clone())?;
    let codec = match codec_cfg.kind.as_str() {
        "learned" => Strips::Learned(crate::tokenize::learned::LearnedCodec::load(Path::new(&codec_cfg.checkpoint), tch::Device::Cpu)?),
        _ => Strips::Patch(PatchCodec::new(&codec_cfg.patch)?, codec_cfg.patch.dynamic_grid),
    };
    let seq = VideoSeqConfig {
        context_tokens: meta["context_tokens"].as_u64().unwrap_or(0) as usize,
        dynamic_tokens: meta["dynamic_tokens"].as_u64().unwrap_or(0) as usize,
        context_every: data.context_every,
    };
    let frames_per_clip = meta["frames"].as_u64().unwrap_or(0) as usize;
    if opts.history == 0 || opts.history + opts.frames > frames_per_clip {
        bail!("forecast.history + forecast.frames = {} must be at most the {frames_per_clip} frames of a clip", opts.history + opts.frames);
    }
    let device = crate::engine::runtime::select_device(&crate::config::RunConfig { device: opts.device.clone(), ..Default::default() }, 0)?;
    let loaded = load_phi(&ckpt, &LoadOptions { device, ..Default::default() })?;
    let out = if opts.out.is_empty() { dir.join("forecast") } else { PathBuf::from(&opts.out) };
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let [lh, lw] = meta["dynamic_resolution"].as_array().map(|a| [a[0].as_u64().unwrap_or(32) as u32, a[1].as_u64().unwrap_or(56) as u32]).unwrap_or([32, 56]);
    let sampling = if opts.temperature > 0.0 { Sampling::Temperature(opts.temperature) } else { Sampling::Greedy };
    let mut report = Vec::new();
    for clip in ds.len().saturating_sub(opts.clips as u64)..ds.len() {
        let rec = ds.get(clip)?;
        let (ctx, dynamic) = (rec["context"].ints()?, rec["dynamic"].ints()?);
        let codes = |v: &[i64], f: usize, n: usize| v[f * n..(f + 1) * n].iter().map(|&c| c as u32).collect::<Vec<u32>>();
        let ctx_at = seq.context_frames(opts.history);
        let history: Vec<VideoFrame> = (0..opts.history)
            .map(|f| VideoFrame { dynamic: codes(dynamic, f, seq.dynamic_tokens), context: ctx_at.contains(&f).then(|| codes(ctx, f, seq.context_tokens)) })
            .collect();
        let t0 = Instant::now();
        let fc = forecast(&loaded.model, &layout, &seq, &history, opts.frames, sampling)?;
        let secs = t0.elapsed().as_secs_f64();
        let truth: Vec<Vec<u32>> = (opts.history..opts.history + opts.frames).map(|f| codes(dynamic, f, seq.dynamic_tokens)).collect();
        let correct: usize = fc.frames.iter().flatten().zip(truth.iter().flatten()).filter(|(a, b)| a == b).count();
        let context: Vec<Vec<i64>> = (0..2).map(|f| ctx[f * seq.context_tokens..(f + 1) * seq.context_tokens].to_vec()).collect();
        let strip = codec.strip(lw, lh, &context, &truth, &fc.frames)?;
        let png = out.join(format!("clip-{clip:05}.png"));
        strip.save(&png).with_context(|| format!("cannot write {}", png.display()))?;
        report.push(serde_json::json!({
            "clip": clip, "png": png, "forecast": fc.frames, "truth": truth, "forward_calls": fc.forward_calls,
            "token_accuracy": correct as f64 / (opts.frames * seq.dynamic_tokens) as f64, "seconds": secs,
            "frames_per_s": opts.frames as f64 / secs,
        }));
    }
    let json = out.join("forecast.json");
    std::fs::write(&json, serde_json::to_vec_pretty(&report)?).with_context(|| format!("cannot write {}", json.display()))?;
    println!("forecast of {} clip(s) in {}", report.len(), out.display());
    Ok(())
}

/// How forecast codes become pictures: the codec the shards were made with.
enum Strips {
    Patch(PatchCodec, [u32; 2]),
    Learned(crate::tokenize::learned::LearnedCodec),
}

impl Strips {
    fn frames(&self, w: u32, h: u32, context: &[Vec<i64>], codes: &[Vec<u32>]) -> Result<Vec<RgbImage>> {
        match self {
            Strips::Patch(p, grid) => codes.iter().map(|c| p.decode(c, *grid, w, h)).collect(),
            Strips::Learned(l) => {
                let t = l.context_frames();
                let rows: Vec<Vec<i64>> = codes.iter().map(|c| c.iter().map(|&x| x as i64).collect()).collect();
                l.decode_dynamic(&context[..t.min(context.len())], &rows)
            }
        }
    }

    /// Ground-truth frames (top row) above forecast frames (bottom row).
    fn strip(&self, w: u32, h: u32, context: &[Vec<i64>], truth: &[Vec<u32>], pred: &[Vec<u32>]) -> Result<RgbImage> {
        let n = truth.len() as u32;
        let mut img = RgbImage::new(w * n, h * 2 + 2);
        for (row, frames) in [truth, pred].iter().enumerate() {
            for (i, f) in self.frames(w, h, context, frames)?.iter().enumerate() {
                image::imageops::replace(&mut img, f, (i as u32 * w) as i64, (row as u32 * (h + 2)) as i64);
            }
        }
        Ok(img)
    }
}
