//! `pwm forecast --checkpoint DIR`: future frames of held-out clips from a pretraining
//! checkpoint, as codes (JSON) and PNG strips (ground truth above, forecast below).

use crate::checkpoint::{resolve_checkpoint_dir, verify};
use crate::file_names::MANIFEST;
use crate::config::{command_options, Config};
use crate::data::shards::ShardDataset;
use crate::forecast::{forecast_len, forecast_with, Sampling};
use crate::model::{load_phi, Decoder, LoadOptions};
use crate::schedule::pretrain::PretrainData;
use crate::sequence::{VideoFrame, VideoSeqConfig};
use crate::tokenize::painter::FramePainter;
use crate::vocab::{VocabConfig, VocabLayout};
use anyhow::{bail, Context, Result};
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
    device: crate::config::DeviceSetting,
}

impl Default for ForecastOptions {
    fn default() -> Self {
        Self { history: 4, frames: 6, clips: 2, temperature: 0.0, out: String::new(), device: crate::config::DeviceSetting::Cpu }
    }
}

pub fn run(dir: &Path, sets: &[String]) -> Result<()> {
    let ckpt = resolve_checkpoint_dir(dir)?;
    let manifest = verify(&ckpt)?;
    let cfg = Config::from_toml_str(&manifest.config, &ckpt.join(MANIFEST), &[])?;
    if cfg.run.schedule != crate::config::Schedule::Pretrain {
        bail!("{}: a `{}` checkpoint; forecasting needs a pretraining checkpoint", ckpt.display(), cfg.run.schedule);
    }
    let opts: ForecastOptions = command_options("forecast", "pwm forecast", sets)?;
    let data: PretrainData = cfg.section("data")?;
    let ds = ShardDataset::open(&data.shards, true)?;
    let meta = &ds.index.meta;
    let vocab: VocabConfig = serde_json::from_value(meta["vocab"].clone())?;
    let layout = VocabLayout::new(&vocab)?;
    let codec = FramePainter::from_meta(meta)?;
    let seq = VideoSeqConfig {
        context_tokens: meta["context_tokens"].as_u64().unwrap_or(0) as usize,
        dynamic_tokens: meta["dynamic_tokens"].as_u64().unwrap_or(0) as usize,
        context_every: data.context_every,
    };
    let frames_per_clip = meta["frames"].as_u64().unwrap_or(0) as usize;
    if opts.history == 0 || opts.history + opts.frames > frames_per_clip {
        bail!("forecast.history + forecast.frames = {} must be at most the {frames_per_clip} frames of a clip", opts.history + opts.frames);
    }
    let device = crate::runtime::resolve_device(opts.device, 0)?;
    let loaded = load_phi(&ckpt, &LoadOptions { device, ..Default::default() })?;
    let out = if opts.out.is_empty() { dir.join("forecast") } else { PathBuf::from(&opts.out) };
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let sampling = if opts.temperature > 0.0 { Sampling::Temperature(opts.temperature) } else { Sampling::Greedy };
    let mut report = Vec::new();
    // One decoder for all clips (same history length, so the same cache size): its CUDA graph
    // is captured once.
    let mut decoder: Option<Decoder> = None;
    for clip in ds.len().saturating_sub(opts.clips as u64)..ds.len() {
        let rec = ds.get(clip)?;
        let (ctx, dynamic) = (rec["context"].ints()?, rec["dynamic"].ints()?);
        let codes = |v: &[i64], f: usize, n: usize| v[f * n..(f + 1) * n].iter().map(|&c| c as u32).collect::<Vec<u32>>();
        let ctx_at = seq.context_frames(opts.history);
        let history: Vec<VideoFrame> = (0..opts.history)
            .map(|f| VideoFrame { dynamic: codes(dynamic, f, seq.dynamic_tokens), context: ctx_at.contains(&f).then(|| codes(ctx, f, seq.context_tokens)) })
            .collect();
        let t0 = Instant::now();
        let needed = forecast_len(&layout, &seq, &history, opts.frames)?;
        if decoder.as_ref().is_none_or(|d| d.cache.max_len() < needed) {
            decoder = Some(Decoder::new(&loaded.model, needed)?);
        }
        let fc = forecast_with(decoder.as_mut().expect("made above"), &layout, &seq, &history, opts.frames, sampling)?;
        let secs = t0.elapsed().as_secs_f64();
        let truth: Vec<Vec<u32>> = (opts.history..opts.history + opts.frames).map(|f| codes(dynamic, f, seq.dynamic_tokens)).collect();
        let correct: usize = fc.frames.iter().flatten().zip(truth.iter().flatten()).filter(|(a, b)| a == b).count();
        let context: Vec<Vec<i64>> = (0..2).map(|f| ctx[f * seq.context_tokens..(f + 1) * seq.context_tokens].to_vec()).collect();
        let strip = codec.strip(&context, &truth, &fc.frames)?;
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

