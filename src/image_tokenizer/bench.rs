//! The calls `pwm bench tokenizer` times, at both resolutions of the tokenizer (issue 8):
//!
//! - [`Branch::Low`] (128×224 at paper scale): what the world model's data path repeats per
//!   future frame. Encode = [`ContextTokenizer::encode_dynamic`] (image → 28 codes) and decode =
//!   [`ContextTokenizer::decode_dynamic`] (28 codes → image), both given already computed Q_h
//!   features of the frame's T = 2 context frames: those are computed once per clip, so they are
//!   set up here, outside the timed calls.
//! - [`Branch::High`] (256×448): the frozen Q_h on the context frames themselves. Encode =
//!   [`ContextTokenizer::encode_context`] (image → 448 codes plus the features Q_l reads),
//!   decode = [`ContextTokenizer::decode_context`] (448 codes → image).
//!
//! Weights are random and seeded (speed does not depend on them) and converted to the bench
//! dtype as the engine's mixed precision does (bf16 parameters; images arrive as fp32 and are
//! converted by the network). [`TokenizerBench::dump`] writes weights, inputs and outputs, so
//! the PyTorch reference (`benches/reference/tokenizer_reference.py selfcheck`) can show it
//! computes the same network.
use std::path::Path;

use anyhow::{bail, Context, Result};
use tch::{Device, Kind, Tensor};

use super::config::TokenizerConfig;
use super::context::{ContextTokenizer, DecoderContext, EncoderContext};

/// Seed of the weights and the random images.
pub const SEED: i64 = 0;

/// Key prefix of Q_h in a PWM tokenizer checkpoint (and in the dump).
const HIGH_PREFIX: &str = "context_vq_model.";

/// Which branch a measurement runs through.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Branch {
    /// Q_l, the low-resolution dynamic frames.
    Low,
    /// Q_h, the high-resolution context frames.
    High,
}

impl Branch {
    pub const ALL: [Branch; 2] = [Branch::Low, Branch::High];

    /// The name in the JSON lines and dump keys.
    pub fn name(self) -> &'static str {
        match self {
            Branch::Low => "low",
            Branch::High => "high",
        }
    }
}

/// A tokenizer with its bench inputs, ready for timed calls.
pub struct TokenizerBench {
    tok: ContextTokenizer,
    batch: i64,
    /// Q_h input `[B, 3, 256, 448]`.
    high_img: Tensor,
    /// Q_l input `[B, 3, 128, 224]`.
    low_img: Tensor,
    /// The T context images of every Q_l frame `[B·T, 3, 256, 448]` (kept for the dump).
    context_img: Tensor,
    enc_ctx: EncoderContext,
    dec_ctx: DecoderContext,
}

impl TokenizerBench {
    /// Builds the tokenizer of `cfg` with seeded random weights in `kind`, draws `batch` images
    /// per branch in [−1, 1] and precomputes the Q_h context of the Q_l frames.
    pub fn new(cfg: &TokenizerConfig, device: Device, kind: Kind, batch: i64) -> Result<Self> {
        if batch < 1 {
            bail!("bench needs batch >= 1 (got {batch})");
        }
        tch::manual_seed(SEED);
        let mut tok = ContextTokenizer::new(cfg, device)?;
        match kind {
            Kind::Float => {}
            Kind::BFloat16 => {
                tok.high_vs.bfloat16();
                tok.low_vs.bfloat16();
            }
            other => bail!("tokenizer bench: dtype {other:?} is not supported (fp32 or bf16)"),
        }
        let t = cfg.low.context_frames;
        let image = |n: i64, c: i64, [h, w]: [i64; 2]| -> Result<Tensor> {
            Ok(Tensor::f_rand([n, c, h, w], (Kind::Float, device))?.f_mul_scalar(2.0)?.f_sub_scalar(1.0)?)
        };
        tch::no_grad(|| {
            let high_img = image(batch, cfg.high.image_channels, cfg.high.image_size)?;
            let low_img = image(batch, cfg.low.arch.image_channels, cfg.low.arch.image_size)?;
            let context_img = image(batch * t, cfg.high.image_channels, cfg.high.image_size)?;
            let enc = tok.encode_context(&context_img)?;
            let enc_ctx = EncoderContext::group(&enc.features, t, 1)?;
            // The decoder context comes from the context CODES, as when decoding a forecast.
            let dec_ctx = DecoderContext::group(&tok.context_decoder_features(&enc.codes_BN)?, t, 1)?;
            Ok(Self { tok, batch, high_img, low_img, context_img, enc_ctx, dec_ctx })
        })
    }

    /// Images per call.
    pub fn batch(&self) -> i64 {
        self.batch
    }

    /// The configuration of the tokenizer.
    pub fn config(&self) -> &TokenizerConfig {
        self.tok.config()
    }

    /// Image `[h, w]` of a branch.
    pub fn image_size(&self, b: Branch) -> [i64; 2] {
        let cfg = self.config();
        match b {
            Branch::Low => cfg.low.arch.image_size,
            Branch::High => cfg.high.image_size,
        }
    }

    /// Codes per image of a branch (28 and 448 at paper scale).
    pub fn codes_per_image(&self, b: Branch) -> i64 {
        let cfg = self.config();
        match b {
            Branch::Low => cfg.low.codes_per_frame(),
            Branch::High => {
                let [h, w] = cfg.high.latent_grid();
                h * w
            }
        }
    }

    /// Parameters of a branch.
    pub fn params(&self, b: Branch) -> i64 {
        let vs = match b {
            Branch::Low => &self.tok.low_vs,
            Branch::High => &self.tok.high_vs,
        };
        vs.variables().values().map(|v| v.numel() as i64).sum()
    }

    /// Image → codes `[B, N]` (autograd off).
    pub fn encode(&self, b: Branch) -> Result<Tensor> {
        tch::no_grad(|| match b {
            Branch::Low => self.tok.encode_dynamic(&self.low_img, &self.enc_ctx),
            Branch::High => Ok(self.tok.encode_context(&self.high_img)?.codes_BN),
        })
    }

    /// Codes `[B, N]` → images `[B, 3, h, w]` (autograd off).
    pub fn decode(&self, b: Branch, codes_BN: &Tensor) -> Result<Tensor> {
        tch::no_grad(|| match b {
            Branch::Low => self.tok.decode_dynamic(codes_BN, &self.dec_ctx),
            Branch::High => self.tok.decode_context(codes_BN),
        })
    }

    /// Writes `dir/config.json` (the [`TokenizerConfig`]) and `dir/tokenizer.safetensors`: every
    /// weight in the PWM checkpoint layout (Q_h under `context_vq_model.`, Q_l under its own
    /// names) and, per branch, `io.<branch>.image`, `io.<branch>.codes`, `io.<branch>.decoded`
    /// (the decode of those codes), plus `io.low.context_image` (the context frames of the Q_l
    /// images, in rows of T).
    pub fn dump(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        std::fs::write(dir.join("config.json"), serde_json::to_string_pretty(self.config())?)?;
        let mut named: Vec<(String, Tensor)> = Vec::new();
        for (prefix, vs) in [(HIGH_PREFIX, &self.tok.high_vs), ("", &self.tok.low_vs)] {
            named.extend(vs.variables().into_iter().map(|(k, v)| (format!("{prefix}{k}"), v)));
        }
        for b in Branch::ALL {
            let codes = self.encode(b)?;
            let decoded = self.decode(b, &codes)?;
            let img = match b {
                Branch::Low => &self.low_img,
                Branch::High => &self.high_img,
            };
            named.push((format!("io.{}.image", b.name()), img.shallow_clone()));
            named.push((format!("io.{}.codes", b.name()), codes));
            named.push((format!("io.{}.decoded", b.name()), decoded));
        }
        named.push(("io.low.context_image".into(), self.context_img.shallow_clone()));
        let named: Vec<(String, Tensor)> =
            named.into_iter().map(|(k, v)| Ok((k, v.f_to_device(Device::Cpu)?.f_contiguous()?))).collect::<Result<_>>()?;
        let path = dir.join("tokenizer.safetensors");
        let refs: Vec<(&str, &Tensor)> = named.iter().map(|(k, v)| (k.as_str(), v)).collect();
        Tensor::write_safetensors(&refs, &path).with_context(|| format!("writing {}", path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiny_bench_calls_and_dump() {
        let b = TokenizerBench::new(&TokenizerConfig::tiny(), Device::Cpu, Kind::Float, 2).unwrap();
        for br in Branch::ALL {
            let codes = b.encode(br).unwrap();
            assert_eq!(codes.size(), vec![2, b.codes_per_image(br)]);
            let [h, w] = b.image_size(br);
            assert_eq!(b.decode(br, &codes).unwrap().size(), vec![2, 3, h, w]);
            assert!(b.params(br) > 0);
        }
        let dir = tempfile::tempdir().unwrap();
        b.dump(dir.path()).unwrap();
        let named = Tensor::read_safetensors(dir.path().join("tokenizer.safetensors")).unwrap();
        let has = |k: &str| named.iter().any(|(n, _)| n == k);
        assert!(has("context_vq_model.encoder.conv_in.weight") && has("dy_quant_l_in.mlp.0.weight") && has("io.low.context_image"));
        let cfg: TokenizerConfig = serde_json::from_slice(&std::fs::read(dir.path().join("config.json")).unwrap()).unwrap();
        assert_eq!(&cfg, b.config());
        // bf16 weights take the fp32 images; other dtypes and empty batches are errors.
        let bf = TokenizerBench::new(&TokenizerConfig::tiny(), Device::Cpu, Kind::BFloat16, 1).unwrap();
        assert_eq!(bf.decode(Branch::Low, &bf.encode(Branch::Low).unwrap()).unwrap().kind(), Kind::BFloat16);
        assert!(TokenizerBench::new(&TokenizerConfig::tiny(), Device::Cpu, Kind::Half, 1).is_err());
        assert!(TokenizerBench::new(&TokenizerConfig::tiny(), Device::Cpu, Kind::Float, 0).is_err());
    }
}
