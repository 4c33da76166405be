//! The trained context-guided tokenizer as a codec for `pwm tokenize`, `pwm decode` and the
//! forecast strips: loaded from a stage-2 tokenizer run (its checkpoint holds Q_l as the model
//! and the frozen Q_h as extras under `context_vq_model.`).
//!
//! A clip is tokenised with the first `context_frames` frames of the clip as the context of
//! every frame (PWM conditions each frame on two high-resolution frames of its clip).

use crate::checkpoint::{verify, CheckpointStore};
use crate::file_names::MANIFEST;
use crate::config::Config;
use crate::image_tokenizer::{ContextTokenizer, DecoderContext, EncoderContext, TokenizerConfig};
use anyhow::{anyhow, bail, Context, Result};
use image::RgbImage;
use std::path::{Path, PathBuf};
use tch::{Device, Kind, Tensor};

/// A trained tokenizer ready to encode and decode frames.
pub struct LearnedCodec {
    pub tok: ContextTokenizer,
    pub source: PathBuf,
}

fn newest_checkpoint(dir: &Path) -> Result<PathBuf> {
    if dir.join(MANIFEST).exists() {
        return Ok(dir.to_path_buf());
    }
    CheckpointStore::new(dir, 2).list()?.first().map(|(_, d)| d.clone()).ok_or_else(|| anyhow!("{} holds no checkpoint", dir.display()))
}

fn to_tensor(img: &RgbImage) -> Tensor {
    let (w, h) = img.dimensions();
    Tensor::from_slice(img.as_raw()).view([h as i64, w as i64, 3]).permute([2, 0, 1]).to_kind(Kind::Float) / 127.5 - 1.0
}

/// [3, H, W] in [−1, 1] → RGB image.
pub fn to_image(t: &Tensor) -> Result<RgbImage> {
    let t = ((t.clamp(-1.0, 1.0) + 1.0) * 127.5).round().to_kind(Kind::Uint8).permute([1, 2, 0]).contiguous();
    let (h, w) = (t.size()[0] as u32, t.size()[1] as u32);
    let bytes: Vec<u8> = Vec::try_from(t.view([-1]))?;
    RgbImage::from_raw(w, h, bytes).ok_or_else(|| anyhow!("bad image buffer"))
}

impl LearnedCodec {
    /// Loads the tokenizer of a stage-2 run or checkpoint directory.
    pub fn load(dir: &Path, device: Device) -> Result<Self> {
        let ckpt = newest_checkpoint(dir)?;
        let m = verify(&ckpt)?;
        let cfg = Config::from_toml_str(&m.config, &ckpt.join(MANIFEST), &[])?;
        if cfg.run.schedule != crate::config::Schedule::Tokenizer {
            bail!("{}: a `{}` checkpoint, not a tokenizer", ckpt.display(), cfg.run.schedule);
        }
        let tcfg: TokenizerConfig = cfg.section("tokenizer")?;
        if tcfg.train_high {
            bail!("{}: a stage-1 (Q_h only) tokenizer checkpoint; use the stage-2 run (tokenizer.train_high = false)", ckpt.display());
        }
        let mut tok = ContextTokenizer::new(&tcfg, device)?;
        tok.load_high(&ckpt.join(crate::file_names::EXTRA_FILE), "context_vq_model.").context("loading Q_h")?;
        tok.load_low(&ckpt.join(crate::file_names::MODEL_FILE), "").context("loading Q_l")?;
        Ok(Self { tok, source: ckpt })
    }

    pub fn context_frames(&self) -> usize {
        self.tok.config().low.context_frames as usize
    }

    /// Context codes of every frame [T, Nc] and dynamic codes [T, Nd] of a clip.
    pub fn encode_clip(&self, hi: &[RgbImage], lo: &[RgbImage]) -> Result<(Vec<i64>, Vec<i64>)> {
        let t = self.context_frames();
        if hi.len() < t {
            bail!("a clip of {} frames has fewer than the {t} context frames the tokenizer needs", hi.len());
        }
        let device = self.tok.high_vs.device();
        tch::no_grad(|| {
            let hi_t = Tensor::stack(&hi.iter().map(to_tensor).collect::<Vec<_>>(), 0).to_device(device);
            let lo_t = Tensor::stack(&lo.iter().map(to_tensor).collect::<Vec<_>>(), 0).to_device(device);
            let all = self.tok.encode_context(&hi_t)?;
            let ctx = self.tok.encode_context(&hi_t.narrow(0, 0, t as i64))?;
            let ectx = EncoderContext::group(&ctx.features, t as i64, lo.len() as i64)?;
            let dynamic = self.tok.encode_dynamic(&lo_t, &ectx)?;
            Ok((Vec::<i64>::try_from(all.codes_BN.reshape([-1]))?, Vec::<i64>::try_from(dynamic.reshape([-1]))?))
        })
    }

    /// Context codes of high-resolution images, `[N · Nc]` (the captioning corpus's images go
    /// through Q_h alone, as Show-o's captioning layout takes them).
    pub fn encode_images(&self, hi: &[RgbImage]) -> Result<Vec<i64>> {
        let device = self.tok.high_vs.device();
        tch::no_grad(|| {
            let t = Tensor::stack(&hi.iter().map(to_tensor).collect::<Vec<_>>(), 0).to_device(device);
            Ok(Vec::<i64>::try_from(self.tok.encode_context(&t)?.codes_BN.reshape([-1]))?)
        })
    }

    /// Low-resolution frames of dynamic codes [F, Nd] given the clip's context codes [T, Nc].
    pub fn decode_dynamic(&self, context_codes: &[Vec<i64>], dynamic: &[Vec<i64>]) -> Result<Vec<RgbImage>> {
        let t = self.context_frames();
        if context_codes.len() != t {
            bail!("decoding needs {t} context frames' codes, got {}", context_codes.len());
        }
        let device = self.tok.high_vs.device();
        let rows = |v: &[Vec<i64>]| Tensor::stack(&v.iter().map(|r| Tensor::from_slice(r)).collect::<Vec<_>>(), 0).to_device(device);
        tch::no_grad(|| {
            let feats = self.tok.context_decoder_features(&rows(context_codes))?;
            let dctx = DecoderContext::group(&feats, t as i64, dynamic.len() as i64)?;
            let imgs = self.tok.decode_dynamic(&rows(dynamic), &dctx)?;
            (0..dynamic.len() as i64).map(|i| to_image(&imgs.get(i).to_device(Device::Cpu))).collect()
        })
    }
}
