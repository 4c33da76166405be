//! The trained context-guided tokenizer as a codec for `pwm tokenize`, `pwm decode` and the
//! forecast strips: loaded from a stage-2 tokenizer run (its checkpoint holds Q_l as the model
//! and the frozen Q_h as extras under `context_vq_model.`).
//!
//! Each dynamic frame of a clip is encoded with the `context_frames` high-resolution frames that
//! the training sequence carries for it ([`LearnedCodec::encode_clip_carried`]; the rules are
//! `sequence::video::VideoSeqConfig::carried_context` and `sequence::planning::carried_context`),
//! so that pretraining and planning see codes made with the context they hold.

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

    /// Context codes of every frame [T, Nc] and dynamic codes [T, Nd] of a clip, dynamic frame
    /// `j` encoded with the high-resolution frames `contexts[j]` of the clip (`context_frames`
    /// of them: what the sequence carries for frame `j`).
    pub fn encode_clip_carried(&self, hi: &[RgbImage], lo: &[RgbImage], contexts: &[Vec<usize>]) -> Result<(Vec<i64>, Vec<i64>)> {
        let t = self.context_frames();
        if contexts.len() != lo.len() {
            bail!("{} context lists for a clip of {} dynamic frames", contexts.len(), lo.len());
        }
        if let Some((j, c)) = contexts.iter().enumerate().find(|(_, c)| c.len() != t || c.iter().any(|&k| k >= hi.len())) {
            bail!("frame {j}: context frames {c:?} must be {t} frames of the clip's {}", hi.len());
        }
        let device = self.tok.high_vs.device();
        tch::no_grad(|| {
            let hi_t = Tensor::stack(&hi.iter().map(to_tensor).collect::<Vec<_>>(), 0).to_device(device);
            let lo_t = Tensor::stack(&lo.iter().map(to_tensor).collect::<Vec<_>>(), 0).to_device(device);
            // Q_h encodes each image on its own (GroupNorm, no batch statistics), so the clip's
            // features are computed once and each frame's context rows are picked from them.
            let all = self.tok.encode_context(&hi_t)?;
            let rows: Vec<i64> = contexts.iter().flatten().map(|&k| k as i64).collect();
            let rows = Tensor::from_slice(&rows).to_device(device);
            let f = &all.features;
            let picked = crate::image_tokenizer::EncoderFeatures { last_down_BCHW: f.last_down_BCHW.index_select(0, &rows), mid_BCHW: f.mid_BCHW.index_select(0, &rows) };
            let ectx = EncoderContext::group(&picked, t as i64, 1)?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image_tokenizer::TokenizerConfig;
    use crate::sequence::VideoSeqConfig;

    fn noise(w: u32, h: u32, seed: u64) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            let v = crate::runtime::splitmix64(seed ^ ((y as u64) << 32 | x as u64));
            image::Rgb([v as u8, (v >> 8) as u8, (v >> 16) as u8])
        })
    }

    #[test]
    fn each_dynamic_frame_is_encoded_with_the_context_its_sequence_carries() {
        tch::manual_seed(4);
        let codec = LearnedCodec { tok: ContextTokenizer::new(&TokenizerConfig::tiny(), Device::Cpu).unwrap(), source: PathBuf::new() };
        let n = 12;
        let hi: Vec<RgbImage> = (0..n).map(|i| noise(64, 32, i)).collect();
        let lo: Vec<RgbImage> = (0..n).map(|i| noise(32, 16, 100 + i)).collect();
        let seq = VideoSeqConfig { context_every: 5, ..Default::default() };
        let carried: Vec<Vec<usize>> = (0..n as usize).map(|j| seq.carried_context(j, 2)).collect();
        let (_, dynamic) = codec.encode_clip_carried(&hi, &lo, &carried).unwrap();
        let per_frame = dynamic.len() / n as usize;
        // Frame by frame, with the carried context frames given explicitly.
        let explicit = |j: usize, ctx: &[usize]| -> Vec<i64> {
            tch::no_grad(|| {
                let c = Tensor::stack(&ctx.iter().map(|&k| to_tensor(&hi[k])).collect::<Vec<_>>(), 0);
                let enc = codec.tok.encode_context(&c).unwrap();
                let ectx = EncoderContext::group(&enc.features, ctx.len() as i64, 1).unwrap();
                Vec::<i64>::try_from(codec.tok.encode_dynamic(&to_tensor(&lo[j]).unsqueeze(0), &ectx).unwrap().reshape([-1])).unwrap()
            })
        };
        let mut differs = 0;
        for (j, ctx) in carried.iter().enumerate() {
            let got = &dynamic[j * per_frame..(j + 1) * per_frame];
            assert_eq!(got, explicit(j, ctx).as_slice(), "frame {j}: codes not made with its carried context {ctx:?}");
            differs += usize::from(got != explicit(j, &[0, 1]).as_slice());
        }
        // The context matters: the clip's first two frames (the old rule) give other codes.
        assert!(differs > 0, "no frame's codes depend on its context");
        let e = codec.encode_clip_carried(&hi, &lo, &carried[..3]).unwrap_err().to_string();
        assert!(e.contains("3 context lists"), "{e}");
        let e = codec.encode_clip_carried(&hi, &lo, &vec![vec![0, 99]; n as usize]).unwrap_err().to_string();
        assert!(e.contains("[0, 99]"), "{e}");
    }
}
