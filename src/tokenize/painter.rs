//! Turning dynamic codes back into pictures with the codec a shard set was made with (the
//! patch codec or the learned tokenizer named in the shard meta): single frames and
//! ground-truth-above-forecast strips for `pwm forecast`, `pwm plan` and the demo report.

use super::patch::PatchCodec;
use super::CodecConfig;
use anyhow::{anyhow, Result};
use image::RgbImage;
use std::path::Path;

enum Codec {
    Patch(PatchCodec, [u32; 2]),
    Learned(super::learned::LearnedCodec),
}

/// Paints frames from codes.
pub struct FramePainter {
    codec: Codec,
    /// Height, width of a dynamic frame.
    pub dynamic_size: [u32; 2],
}

impl FramePainter {
    /// The painter of a shard set, from its index `meta` (`codec`, `dynamic_resolution`).
    pub fn from_meta(meta: &serde_json::Value) -> Result<Self> {
        let cfg: CodecConfig = serde_json::from_value(meta["codec"].clone()).map_err(|e| anyhow!("shard meta `codec`: {e}"))?;
        let codec = match cfg.kind.as_str() {
            "learned" => Codec::Learned(super::learned::LearnedCodec::load(Path::new(&cfg.checkpoint), tch::Device::Cpu)?),
            _ => Codec::Patch(PatchCodec::new(&cfg.patch)?, cfg.patch.dynamic_grid),
        };
        let size = meta["dynamic_resolution"].as_array().and_then(|a| Some([a.first()?.as_u64()? as u32, a.get(1)?.as_u64()? as u32]));
        Ok(Self { codec, dynamic_size: size.ok_or_else(|| anyhow!("shard meta has no `dynamic_resolution`"))? })
    }

    /// Dynamic frames from their codes; `context` holds the context-frame codes the learned
    /// decoder is conditioned on.
    pub fn frames(&self, context: &[Vec<i64>], codes: &[Vec<u32>]) -> Result<Vec<RgbImage>> {
        let [h, w] = self.dynamic_size;
        match &self.codec {
            Codec::Patch(p, grid) => codes.iter().map(|c| p.decode(c, *grid, w, h)).collect(),
            Codec::Learned(l) => {
                let t = l.context_frames();
                let rows: Vec<Vec<i64>> = codes.iter().map(|c| c.iter().map(|&x| x as i64).collect()).collect();
                l.decode_dynamic(&context[..t.min(context.len())], &rows)
            }
        }
    }

    /// Ground-truth frames (top row) above forecast frames (bottom row).
    pub fn strip(&self, context: &[Vec<i64>], truth: &[Vec<u32>], pred: &[Vec<u32>]) -> Result<RgbImage> {
        let [h, w] = self.dynamic_size;
        let n = truth.len().max(pred.len()) as u32;
        let mut img = RgbImage::new(w * n.max(1), h * 2 + 2);
        for (row, frames) in [truth, pred].iter().enumerate() {
            for (i, f) in self.frames(context, frames)?.iter().enumerate() {
                image::imageops::replace(&mut img, f, (i as u32 * w) as i64, (row as u32 * (h + 2)) as i64);
            }
        }
        Ok(img)
    }
}
