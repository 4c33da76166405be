//! The two-branch context-guided tokenizer: Q_h (frozen MAGVIT-v2) + Q_l (trainable, own codebook).
//!
//! Batching convention: a training sample has T context frames (high resolution) and F future
//! frames (low resolution). Context images are encoded once, as a flat batch of S·T images
//! ordered sample-major; [`EncoderContext::group`] / [`DecoderContext::group`] then arrange their
//! features as `[S·F, T, C, H, W]`, one row of T frames per future frame, without copying
//! (expand + reshape of a view). Future frames are a flat batch of S·F frames, sample-major.
//!
//! Each branch lives in its own `nn::VarStore` so the engine can re-point only Q_l's variables
//! into its flat buffer and optimiser. Q_h is frozen unless `train_high`, and then runs under
//! `no_grad` (it is Show-o's pretrained tokenizer; no gradient reaches it anyway).
//!
//! Shape legend: S samples, T context frames per sample, F future frames per sample,
//! B = S·F future frames, C channels, H/W spatial, N codes per frame.
use std::path::Path;

use anyhow::{bail, Context, Result};
use tch::{nn, Device, Tensor};

use super::config::TokenizerConfig;
use super::lfq::LfqOutput;
use super::lowres::{LowEncoding, LowResBranch};
use super::magvit::{DecoderFeatures, EncoderFeatures, MagvitV2};
use super::weights::{load_safetensors, LoadReport};

/// `[S·T, C, H, W]` → `[S·F, T, C, H, W]`: every one of a sample's F futures sees its T frames.
fn group(x: &Tensor, t: i64, f: i64) -> Result<Tensor> {
    let s = x.size();
    if s.len() != 4 || t < 1 || f < 1 || s[0] % t != 0 {
        bail!("context features {s:?} cannot be grouped into rows of {t} frames");
    }
    let n = s[0] / t;
    Ok(x.f_view([n, 1, t, s[1], s[2], s[3]])?.f_expand([n, f, t, s[1], s[2], s[3]], false)?.f_reshape([n * f, t, s[1], s[2], s[3]])?)
}

/// Q_h encoder features of the context frames, grouped per future frame (`[B, T, C, H, W]`).
#[derive(Debug)]
pub struct EncoderContext {
    /// Q_h last-downsample features (16×28×512 at paper scale).
    pub last_down_BTCHW: Tensor,
    /// Q_h mid-block features (16×28×512).
    pub mid_BTCHW: Tensor,
}

/// Q_h decoder features of the context frames, grouped per future frame.
#[derive(Debug)]
pub struct DecoderContext {
    /// Q_h decoder mid-block features (16×28×512).
    pub mid_BTCHW: Tensor,
    /// Q_h decoder first-upsample features (32×56×512).
    pub first_up_BTCHW: Tensor,
}

impl EncoderContext {
    /// Groups per-image features of S·T context images for S·F future frames.
    pub fn group(f: &EncoderFeatures, frames_per_sample: i64, futures_per_sample: i64) -> Result<Self> {
        Ok(Self {
            last_down_BTCHW: group(&f.last_down_BCHW, frames_per_sample, futures_per_sample)?,
            mid_BTCHW: group(&f.mid_BCHW, frames_per_sample, futures_per_sample)?,
        })
    }

    /// The same shapes filled with zeros (the "no context" ablation).
    pub fn zeroed(&self) -> Result<Self> {
        Ok(Self { last_down_BTCHW: self.last_down_BTCHW.f_zeros_like()?, mid_BTCHW: self.mid_BTCHW.f_zeros_like()? })
    }
}

impl DecoderContext {
    /// Groups per-image decoder features of S·T context images for S·F future frames.
    pub fn group(f: &DecoderFeatures, frames_per_sample: i64, futures_per_sample: i64) -> Result<Self> {
        Ok(Self {
            mid_BTCHW: group(&f.mid_BCHW, frames_per_sample, futures_per_sample)?,
            first_up_BTCHW: group(&f.first_up_BCHW, frames_per_sample, futures_per_sample)?,
        })
    }

    /// The same shapes filled with zeros (the "no context" ablation).
    pub fn zeroed(&self) -> Result<Self> {
        Ok(Self { mid_BTCHW: self.mid_BTCHW.f_zeros_like()?, first_up_BTCHW: self.first_up_BTCHW.f_zeros_like()? })
    }
}

/// Result of [`ContextTokenizer::encode_context`], per context image.
#[derive(Debug)]
pub struct ContextEncoding {
    /// Q_h codes `[S·T, 448]`.
    pub codes_BN: Tensor,
    /// Quantised latent `[S·T, 13, 16, 28]` (what Q_h's decoder reads).
    pub zq_BDHW: Tensor,
    /// Encoder features for Q_l's encoder (group them with [`EncoderContext::group`]).
    pub features: EncoderFeatures,
}

/// Everything one tokenizer training step needs from the forward pass.
#[derive(Debug)]
pub struct TrainForward {
    /// Reconstructed future frames `[S·F, 3, 128, 224]`.
    pub recon_BCHW: Tensor,
    /// Q_l quantisation of the future frames (codes and the LFQ losses to add).
    pub low: LfqOutput,
    /// Q_h codes of the context frames `[S·T, 448]`.
    pub context_codes_BN: Tensor,
}

/// PWM's tokenizer: `high` = Q_h, `low` = Q_l, each with its own VarStore.
#[derive(Debug)]
pub struct ContextTokenizer {
    /// Q_h (Show-o MAGVIT-v2 layout: `encoder.*`, `decoder.*`).
    pub high: MagvitV2,
    /// Q_l (PWM layout: `dynamic_vq_model.*`, `dy_quant_l_in.*`, `dy_quant_l_out.*`).
    pub low: LowResBranch,
    /// Q_h variables (frozen unless `train_high`).
    pub high_vs: nn::VarStore,
    /// Q_l variables: give these to the optimiser.
    pub low_vs: nn::VarStore,
    cfg: TokenizerConfig,
}

impl ContextTokenizer {
    /// Builds both branches with fresh weights on `device`.
    pub fn new(cfg: &TokenizerConfig, device: Device) -> Result<Self> {
        cfg.validate()?;
        let mut high_vs = nn::VarStore::new(device);
        let low_vs = nn::VarStore::new(device);
        let high = MagvitV2::new(&high_vs.root(), &cfg.high).context("building Q_h")?;
        let low = LowResBranch::new(&low_vs.root(), &cfg.low, &cfg.high).context("building Q_l")?;
        if !cfg.train_high {
            high_vs.freeze();
        }
        Ok(Self { high, low, high_vs, low_vs, cfg: cfg.clone() })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &TokenizerConfig {
        &self.cfg
    }

    /// Loads Q_h from a safetensors file; `prefix` is `""` for Show-o's MAGVIT-v2 file and
    /// `"context_vq_model."` for a full PWM tokenizer checkpoint.
    pub fn load_high(&mut self, path: &Path, prefix: &str) -> Result<LoadReport> {
        load_safetensors(&self.high_vs, path, prefix)
    }

    /// Loads Q_l from a safetensors file whose keys are `prefix` + Q_l's names (`""` for a PWM
    /// tokenizer checkpoint, whose Q_l keys are `dynamic_vq_model.*` and `dy_quant_l_*`).
    pub fn load_low(&mut self, path: &Path, prefix: &str) -> Result<LoadReport> {
        load_safetensors(&self.low_vs, path, prefix)
    }

    /// Runs `f` with autograd off when Q_h is frozen.
    fn high_mode<T>(&self, f: impl FnOnce() -> Result<T>) -> Result<T> {
        if self.cfg.train_high {
            f()
        } else {
            tch::no_grad(f)
        }
    }

    /// Encodes high-resolution context images `[S·T, 3, 256, 448]` in [−1, 1]: codes `[S·T, 448]`
    /// plus what Q_l needs.
    pub fn encode_context(&self, img_hi_BCHW: &Tensor) -> Result<ContextEncoding> {
        self.high_mode(|| {
            let e = self.high.encode(img_hi_BCHW, false)?;
            Ok(ContextEncoding { codes_BN: e.quant.codes_BN, zq_BDHW: e.quant.zq_BDHW, features: e.features })
        })
    }

    /// Decodes Q_h codes `[B, 448]` to images `[B, 3, 256, 448]`.
    pub fn decode_context(&self, codes_BN: &Tensor) -> Result<Tensor> {
        Ok(self.decode_context_features(codes_BN)?.0)
    }

    /// Decodes Q_h codes to images and the decoder features Q_l's decoder attends to (group
    /// them with [`DecoderContext::group`]).
    pub fn decode_context_features(&self, codes_BN: &Tensor) -> Result<(Tensor, DecoderFeatures)> {
        self.high_mode(|| self.high.decode_codes(codes_BN))
    }

    /// Only the Q_h decoder features of context codes (no image): cheaper when the context
    /// frames themselves need not be shown.
    pub fn context_decoder_features(&self, codes_BN: &Tensor) -> Result<DecoderFeatures> {
        self.high_mode(|| {
            let zq = self.high.lfq.codebook_entry(codes_BN, self.cfg.high.latent_grid())?;
            self.high.decoder_features(&zq.f_to_kind(self.high.decoder.post_quant_conv.weight.kind())?, false)
        })
    }

    /// Q_l codes `[B, 28]` of low-resolution frames `[B, 3, 128, 224]` given their context.
    pub fn encode_dynamic(&self, img_lo_BCHW: &Tensor, ctx: &EncoderContext) -> Result<Tensor> {
        Ok(self.low.encode(img_lo_BCHW, ctx, false)?.quant.codes_BN)
    }

    /// Full Q_l encoding (latent, straight-through quantised latent, LFQ losses) for training.
    pub fn encode_dynamic_full(&self, img_lo_BCHW: &Tensor, ctx: &EncoderContext, train: bool) -> Result<LowEncoding> {
        self.low.encode(img_lo_BCHW, ctx, train)
    }

    /// Decodes Q_l codes `[B, 28]` to frames `[B, 3, 128, 224]` given their context.
    pub fn decode_dynamic(&self, codes_BN: &Tensor, ctx: &DecoderContext) -> Result<Tensor> {
        self.low.decode_codes(codes_BN, ctx)
    }

    /// One training forward pass: context images `[S·T, 3, H, W]` (sample-major) and future
    /// frames `[S·F, 3, h, w]` (sample-major) → reconstructions and Q_l's LFQ output.
    /// `zero_context` replaces every context feature by zeros (the ablation).
    pub fn forward_train(&self, ctx_img_BCHW: &Tensor, future_img_BCHW: &Tensor, train: bool, zero_context: bool) -> Result<TrainForward> {
        let t = self.cfg.low.context_frames;
        let (n_ctx, n_fut) = (ctx_img_BCHW.size()[0], future_img_BCHW.size()[0]);
        if n_ctx % t != 0 || n_ctx == 0 || n_fut % (n_ctx / t) != 0 {
            bail!("{n_ctx} context images and {n_fut} future frames do not form samples of {t} context frames");
        }
        let f = n_fut / (n_ctx / t);
        let ctx = self.encode_context(ctx_img_BCHW)?;
        // Q_h's decoder reads the quantised context latent, as in the public PWM forward.
        let dec_feats = self.high_mode(|| self.high.decoder_features(&ctx.zq_BDHW, false))?;
        let mut enc_ctx = EncoderContext::group(&ctx.features, t, f)?;
        let mut dec_ctx = DecoderContext::group(&dec_feats, t, f)?;
        if zero_context {
            enc_ctx = enc_ctx.zeroed()?;
            dec_ctx = dec_ctx.zeroed()?;
        }
        let low = self.low.encode(future_img_BCHW, &enc_ctx, train)?;
        let recon_BCHW = self.low.decode_latent(&low.quant.zq_BDHW, &dec_ctx, train)?;
        Ok(TrainForward { recon_BCHW, low: low.quant, context_codes_BN: ctx.codes_BN })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    #[test]
    fn tiny_round_trip_shapes_and_separate_varstores() {
        let cfg = TokenizerConfig::tiny();
        let tok = ContextTokenizer::new(&cfg, Device::Cpu).unwrap();
        assert!(tok.high_vs.trainable_variables().iter().all(|v| !v.requires_grad()));
        assert!(tok.low_vs.trainable_variables().iter().all(|v| v.requires_grad()));
        assert!(tok.low_vs.variables().contains_key("dynamic_vq_model.encoder.cross_att_blocks.1.kv_pos_emb"));
        assert!(tok.low_vs.variables().contains_key("dy_quant_l_out.mlp.6.weight"));
        let opts = (Kind::Float, Device::Cpu);
        // 2 samples × 2 context frames, 3 futures each.
        let ctx_img = Tensor::rand([4, 3, 32, 64], opts) * 2 - 1;
        let fut = Tensor::rand([6, 3, 16, 32], opts) * 2 - 1;
        let out = tok.forward_train(&ctx_img, &fut, true, false).unwrap();
        assert_eq!(out.recon_BCHW.size(), vec![6, 3, 16, 32]);
        assert_eq!(out.low.codes_BN.size(), vec![6, 8]);
        assert_eq!(out.context_codes_BN.size(), vec![4, 128]);
        // Gradients reach Q_l only.
        (out.recon_BCHW.abs().mean(Kind::Float) + &out.low.commit_loss + &out.low.entropy_loss).backward();
        assert!(tok.low_vs.trainable_variables().iter().all(|v| v.grad().defined()));

        let enc = tok.encode_context(&ctx_img).unwrap();
        let ectx = EncoderContext::group(&enc.features, 2, 3).unwrap();
        assert_eq!(ectx.mid_BTCHW.size(), vec![6, 2, 16, 8, 16]);
        // Row 4 (sample 1, future 1) holds context images 2 and 3.
        assert!(ectx.mid_BTCHW.get(4).get(1).equal(&enc.features.mid_BCHW.get(3)));
        let codes = tok.encode_dynamic(&fut, &ectx).unwrap();
        let (_, dfeat) = tok.decode_context_features(&enc.codes_BN).unwrap();
        let dctx = DecoderContext::group(&dfeat, 2, 3).unwrap();
        let img = tok.decode_dynamic(&codes, &dctx).unwrap();
        assert_eq!(img.size(), vec![6, 3, 16, 32]);
        assert_eq!(tok.decode_context(&enc.codes_BN).unwrap().size(), vec![4, 3, 32, 64]);
        // Wrong context shape is an error.
        assert!(tok.encode_dynamic(&fut.narrow(0, 0, 5), &ectx).is_err());
    }

    #[test]
    fn bf16_parameters_take_fp32_images() {
        // The engine's mixed precision converts parameters to bf16 with set_data; images stay fp32.
        let mut tok = ContextTokenizer::new(&TokenizerConfig::tiny(), Device::Cpu).unwrap();
        tok.high_vs.bfloat16();
        tok.low_vs.bfloat16();
        let opts = (Kind::Float, Device::Cpu);
        let out = tok.forward_train(&Tensor::rand([2, 3, 32, 64], opts), &Tensor::rand([1, 3, 16, 32], opts), true, false).unwrap();
        assert_eq!(out.recon_BCHW.kind(), Kind::BFloat16);
        assert_eq!(out.low.commit_loss.kind(), Kind::Float);
        assert_eq!(out.low.codes_BN.size(), vec![1, 8]);
    }

    /// Paper scale: Q_h 256×448 → 448 codes, Q_l 128×224 → 28 codes, one sample with two
    /// context frames and one future frame, no autograd. About 20 s on 2 idle CPU cores (the
    /// slowest test here; 207.6 M parameters, ~0.8 GB).
    #[test]
    fn paper_scale_forward_gives_448_and_28_codes() {
        let cfg = TokenizerConfig::paper();
        let tok = ContextTokenizer::new(&cfg, Device::Cpu).unwrap();
        let n_params: i64 = tok.high_vs.variables().values().chain(tok.low_vs.variables().values()).map(|v| v.numel() as i64).sum();
        let start = std::time::Instant::now();
        let opts = (Kind::Float, Device::Cpu);
        let out = tch::no_grad(|| {
            let ctx_img = Tensor::rand([2, 3, 256, 448], opts) * 2 - 1;
            let fut = Tensor::rand([1, 3, 128, 224], opts) * 2 - 1;
            tok.forward_train(&ctx_img, &fut, false, false)
        })
        .unwrap();
        eprintln!("paper-scale forward: {:.1} s, {} parameters", start.elapsed().as_secs_f64(), n_params);
        assert_eq!(out.context_codes_BN.size(), vec![2, 448]);
        assert_eq!(out.low.codes_BN.size(), vec![1, 28]);
        assert_eq!(out.recon_BCHW.size(), vec![1, 3, 128, 224]);
    }
}
