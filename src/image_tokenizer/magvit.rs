//! MAGVIT-v2 encoder and decoder (Show-o's `VQGANEncoder` / `VQGANDecoder`) and the
//! high-resolution context branch Q_h built from them.
//!
//! Key layout (= Show-o's `pytorch_model.safetensors` of MAGVIT-v2): `encoder.conv_in`,
//! `encoder.down.{i}.block.{j}.{norm1,conv1,norm2,conv2,nin_shortcut}`, `encoder.down.{i}.downsample.conv`,
//! `encoder.mid.{block_1,attn_1,block_2}`, `encoder.norm_out`, `encoder.conv_out`, `encoder.quant_conv`;
//! `decoder.post_quant_conv`, `decoder.conv_in`, `decoder.mid.*`, `decoder.up.{i}.block.{j}.*`,
//! `decoder.up.{i}.upsample.conv`, `decoder.norm_out`, `decoder.conv_out` (each `.weight`/`.bias`).
//! `decoder.up.{i}` is indexed by resolution level (0 = full resolution) although it runs from
//! level L−1 down to 0, as in the PyTorch code. Show-o's `quantize.embedding` / `quantize.power_vals`
//! buffers are not parameters here (LFQ rebuilds them) and are skipped when loading.
//!
//! The encoder and decoder expose "taps" — the points where PWM's Q_l inserts context attention
//! and where Q_h's features are read: the encoder's last downsample output and mid-block output,
//! the decoder's mid-block output and first upsample output.
//!
//! Shape legend: B batch, C channels, D latent channels, H/W spatial, N codes per image.
use anyhow::{bail, Context, Result};
use tch::nn;
use tch::Tensor;

use super::blocks::{Downsample, MidBlock, NormSpec, ResnetBlock, Upsample};
use super::config::MagvitConfig;
use super::layers::{swish, Conv2d, GroupNorm};
use super::lfq::{Lfq, LfqOutput};

/// Where a tap sits in the encoder or decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tap {
    /// Encoder: output of the last downsample (the one that reaches the latent grid).
    EncoderLastDown,
    /// Encoder: output of the mid block.
    EncoderMid,
    /// Decoder: output of the mid block.
    DecoderMid,
    /// Decoder: output of the first upsample (twice the latent grid).
    DecoderFirstUp,
}

/// A function called at every tap with the activation there; it returns what the network
/// continues with (identity for Q_h, self/cross/self attention for Q_l).
pub type TapFn<'a> = dyn FnMut(Tap, Tensor) -> Result<Tensor> + 'a;

/// One resolution level: ResNet blocks, then an optional resampling.
#[derive(Debug)]
struct Level<R> {
    blocks: Vec<ResnetBlock>,
    resample: Option<R>,
}

/// MAGVIT-v2 encoder: image `[B, 3, H, W]` → pre-quantisation latent.
#[derive(Debug)]
pub struct Encoder {
    conv_in: Conv2d,
    down: Vec<Level<Downsample>>,
    mid: MidBlock,
    norm_out: GroupNorm,
    conv_out: Conv2d,
    /// 1×1 `quant_conv`; Q_h applies it right after `conv_out`, Q_l after the compression MLP.
    pub quant_conv: Conv2d,
}

impl Encoder {
    /// Builds the encoder under `p` (= `.../encoder`).
    pub fn new(p: &nn::Path, cfg: &MagvitConfig) -> Result<Self> {
        let norm = NormSpec::of(cfg);
        let ch = cfg.base_channels;
        let conv_in = Conv2d::new(&p.sub("conv_in"), cfg.image_channels, ch, 3, 1, 1, true)?;
        let mut c_in = ch;
        let mut down = Vec::new();
        let l = cfg.levels();
        for (i, (&mult, &n)) in cfg.encoder_channel_mult.iter().zip(&cfg.encoder_res_blocks).enumerate() {
            let c_out = ch * mult;
            let lp = p.sub("down").sub(i);
            let mut blocks = Vec::new();
            for j in 0..n {
                blocks.push(ResnetBlock::new(&lp.sub("block").sub(j), c_in, c_out, norm, cfg.dropout)?);
                c_in = c_out;
            }
            let resample = if i + 1 < l { Some(Downsample::new(&lp.sub("downsample"), c_in)?) } else { None };
            down.push(Level { blocks, resample });
        }
        Ok(Self {
            conv_in,
            down,
            mid: MidBlock::new(&p.sub("mid"), c_in, norm, cfg.dropout)?,
            norm_out: GroupNorm::new(&p.sub("norm_out"), cfg.norm_groups, c_in, cfg.norm_eps)?,
            conv_out: Conv2d::new(&p.sub("conv_out"), c_in, cfg.latent_channels, 3, 1, 1, true)?,
            quant_conv: Conv2d::new(&p.sub("quant_conv"), cfg.latent_channels, cfg.latent_channels, 1, 1, 0, true)?,
        })
    }

    /// Runs everything up to and including `conv_out` (NOT `quant_conv`), calling `tap` at
    /// [`Tap::EncoderLastDown`] and [`Tap::EncoderMid`]. Returns `[B, D, H/f, W/f]`.
    pub fn forward_taps(&self, x: &Tensor, train: bool, tap: &mut TapFn<'_>) -> Result<Tensor> {
        let mut h = self.conv_in.forward(x)?;
        let last = self.down.len() - 1;
        for (i, level) in self.down.iter().enumerate() {
            for b in &level.blocks {
                h = b.forward(&h, train)?;
            }
            if let Some(ds) = &level.resample {
                h = ds.forward(&h)?;
                if i + 1 == last {
                    h = tap(Tap::EncoderLastDown, h)?;
                }
            }
        }
        h = self.mid.forward(&h, train)?;
        h = tap(Tap::EncoderMid, h)?;
        self.conv_out.forward(&swish(&self.norm_out.forward(&h)?)?)
    }
}

/// MAGVIT-v2 decoder: latent → image `[B, 3, H, W]`.
#[derive(Debug)]
pub struct Decoder {
    /// 1×1 `post_quant_conv`; Q_h applies it first, Q_l before the decompression MLP.
    pub post_quant_conv: Conv2d,
    conv_in: Conv2d,
    mid: MidBlock,
    /// Indexed by level, 0 = full resolution (run in reverse).
    up: Vec<Level<Upsample>>,
    norm_out: GroupNorm,
    conv_out: Conv2d,
}

impl Decoder {
    /// Builds the decoder under `p` (= `.../decoder`).
    pub fn new(p: &nn::Path, cfg: &MagvitConfig) -> Result<Self> {
        let norm = NormSpec::of(cfg);
        let ch = cfg.base_channels;
        let l = cfg.levels();
        let mut c_in = cfg.decoder_mid_channels();
        let conv_in = Conv2d::new(&p.sub("conv_in"), cfg.latent_channels, c_in, 3, 1, 1, true)?;
        let mid = MidBlock::new(&p.sub("mid"), c_in, norm, cfg.dropout)?;
        let mut up: Vec<Level<Upsample>> = Vec::with_capacity(l);
        for i in (0..l).rev() {
            let c_out = ch * cfg.decoder_channel_mult[i];
            let lp = p.sub("up").sub(i);
            let mut blocks = Vec::new();
            for j in 0..cfg.decoder_res_blocks[i] {
                blocks.push(ResnetBlock::new(&lp.sub("block").sub(j), c_in, c_out, norm, cfg.dropout)?);
                c_in = c_out;
            }
            let resample = if i != 0 { Some(Upsample::new(&lp.sub("upsample"), c_in)?) } else { None };
            up.push(Level { blocks, resample });
        }
        up.reverse();
        Ok(Self {
            post_quant_conv: Conv2d::new(&p.sub("post_quant_conv"), cfg.latent_channels, cfg.latent_channels, 1, 1, 0, true)?,
            conv_in,
            mid,
            up,
            norm_out: GroupNorm::new(&p.sub("norm_out"), cfg.norm_groups, c_in, cfg.norm_eps)?,
            conv_out: Conv2d::new(&p.sub("conv_out"), c_in, cfg.image_channels, 3, 1, 1, true)?,
        })
    }

    /// Runs from `conv_in` (NOT `post_quant_conv`) to the image, calling `tap` at
    /// [`Tap::DecoderMid`] and [`Tap::DecoderFirstUp`].
    pub fn forward_taps(&self, z: &Tensor, train: bool, tap: &mut TapFn<'_>) -> Result<Tensor> {
        let mut h = self.conv_in.forward(z)?;
        h = self.mid.forward(&h, train)?;
        h = tap(Tap::DecoderMid, h)?;
        let top = self.up.len() - 1;
        for (i, level) in self.up.iter().enumerate().rev() {
            for b in &level.blocks {
                h = b.forward(&h, train)?;
            }
            if let Some(us) = &level.resample {
                h = us.forward(&h)?;
                if i == top {
                    h = tap(Tap::DecoderFirstUp, h)?;
                }
            }
        }
        self.conv_out.forward(&swish(&self.norm_out.forward(&h)?)?)
    }

    /// Only the two tap activations (mid, first upsample), stopping there: what Q_l needs from
    /// Q_h's decoder, without the full-resolution levels that dominate the decoder's cost.
    pub fn tap_features(&self, z: &Tensor, train: bool) -> Result<DecoderFeatures> {
        let mid = self.mid.forward(&self.conv_in.forward(z)?, train)?;
        let top = self.up.last().context("decoder has no levels")?;
        let mut h = mid.shallow_clone();
        for b in &top.blocks {
            h = b.forward(&h, train)?;
        }
        let us = top.resample.as_ref().context("decoder never upsamples (needs at least 2 levels)")?;
        Ok(DecoderFeatures { mid_BCHW: mid, first_up_BCHW: us.forward(&h)? })
    }
}

/// Q_h encoder features read by Q_l's encoder cross-attention, per image `[B, C, h, w]`.
#[derive(Debug)]
pub struct EncoderFeatures {
    /// Output of the last downsample (16×28×512 at paper scale).
    pub last_down_BCHW: Tensor,
    /// Output of the mid block (16×28×512).
    pub mid_BCHW: Tensor,
}

/// Q_h decoder features read by Q_l's decoder cross-attention, per image.
#[derive(Debug)]
pub struct DecoderFeatures {
    /// Output of the mid block (16×28×512).
    pub mid_BCHW: Tensor,
    /// Output of the first upsample (32×56×512).
    pub first_up_BCHW: Tensor,
}

/// Result of [`MagvitV2::encode`].
#[derive(Debug)]
pub struct HighEncoding {
    /// Pre-quantisation latent (after `quant_conv`), `[B, D, h, w]`.
    pub latent_BDHW: Tensor,
    /// Quantisation of the latent (codes, straight-through latent, LFQ losses).
    pub quant: LfqOutput,
    /// Features for Q_l's encoder.
    pub features: EncoderFeatures,
}

/// Show-o's MAGVIT-v2, used as the high-resolution context branch Q_h.
#[derive(Debug)]
pub struct MagvitV2 {
    /// The encoder (`encoder.*`).
    pub encoder: Encoder,
    /// The decoder (`decoder.*`).
    pub decoder: Decoder,
    /// The quantiser (no parameters).
    pub lfq: Lfq,
    cfg: MagvitConfig,
}

/// Takes a tap's activation, keeps a shallow handle, passes it on unchanged.
fn keep(slot: &mut Option<Tensor>, h: Tensor) -> Result<Tensor> {
    *slot = Some(h.shallow_clone());
    Ok(h)
}

impl MagvitV2 {
    /// Builds Q_h under `p`; variable names are `encoder.*` / `decoder.*` below `p`.
    pub fn new(p: &nn::Path, cfg: &MagvitConfig) -> Result<Self> {
        cfg.validate("magvit")?;
        Ok(Self {
            encoder: Encoder::new(&p.sub("encoder"), cfg).context("building MAGVIT-v2 encoder")?,
            decoder: Decoder::new(&p.sub("decoder"), cfg).context("building MAGVIT-v2 decoder")?,
            lfq: Lfq::new(cfg.latent_channels, cfg.lfq.clone()),
            cfg: cfg.clone(),
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &MagvitConfig {
        &self.cfg
    }

    /// Checks `img_BCHW` against the configured image size.
    fn check_image(&self, img: &Tensor) -> Result<()> {
        let [h, w] = self.cfg.image_size;
        match img.size()[..] {
            [_, c, hh, ww] if c == self.cfg.image_channels && hh == h && ww == w => Ok(()),
            ref s => bail!("Q_h expects images [B, {}, {h}, {w}], got {s:?}", self.cfg.image_channels),
        }
    }

    /// Encodes images in [−1, 1] to latent, codes and the features Q_l attends to (computed in
    /// the dtype of the parameters).
    pub fn encode(&self, img_BCHW: &Tensor, train: bool) -> Result<HighEncoding> {
        self.check_image(img_BCHW)?;
        // Images arrive as fp32 from the data path; compute in the parameters' dtype (bf16 runs).
        let img = img_BCHW.f_to_kind(self.encoder.quant_conv.weight.kind())?;
        let (mut down, mut mid) = (None, None);
        let h = self.encoder.forward_taps(&img, train, &mut |t, h| match t {
            Tap::EncoderLastDown => keep(&mut down, h),
            _ => keep(&mut mid, h),
        })?;
        let latent_BDHW = self.encoder.quant_conv.forward(&h)?;
        let quant = self.lfq.forward(&latent_BDHW)?;
        let features = EncoderFeatures {
            last_down_BCHW: down.context("encoder never reached its last downsample")?,
            mid_BCHW: mid.context("encoder mid tap missing")?,
        };
        Ok(HighEncoding { latent_BDHW, quant, features })
    }

    /// Decodes a quantised latent `[B, D, h, w]` to images and the features Q_l's decoder attends to.
    pub fn decode_latent(&self, zq_BDHW: &Tensor, train: bool) -> Result<(Tensor, DecoderFeatures)> {
        let (mut mid, mut up) = (None, None);
        let z = self.decoder.post_quant_conv.forward(zq_BDHW)?;
        let img = self.decoder.forward_taps(&z, train, &mut |t, h| match t {
            Tap::DecoderMid => keep(&mut mid, h),
            _ => keep(&mut up, h),
        })?;
        let feats = DecoderFeatures {
            mid_BCHW: mid.context("decoder mid tap missing")?,
            first_up_BCHW: up.context("decoder never upsampled (needs at least 2 levels)")?,
        };
        Ok((img, feats))
    }

    /// The decoder features Q_l attends to, without decoding the image (cheaper).
    pub fn decoder_features(&self, zq_BDHW: &Tensor, train: bool) -> Result<DecoderFeatures> {
        self.decoder.tap_features(&self.decoder.post_quant_conv.forward(zq_BDHW)?, train)
    }

    /// Decodes code ids `[B, N]` (N = h·w of the configured latent grid) to images and features.
    pub fn decode_codes(&self, codes_BN: &Tensor) -> Result<(Tensor, DecoderFeatures)> {
        let zq = self.lfq.codebook_entry(codes_BN, self.cfg.latent_grid())?;
        self.decode_latent(&zq.f_to_kind(self.decoder.post_quant_conv.weight.kind())?, false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image_tokenizer::config::TokenizerConfig;
    use tch::{Device, Kind};

    #[test]
    fn tiny_shapes_and_key_names() {
        let cfg = TokenizerConfig::tiny().high;
        let vs = nn::VarStore::new(Device::Cpu);
        let m = MagvitV2::new(&vs.root(), &cfg).unwrap();
        let names = vs.variables();
        for k in ["encoder.conv_in.weight", "encoder.down.0.block.0.norm1.weight", "encoder.down.1.block.0.nin_shortcut.weight",
            "encoder.down.0.downsample.conv.weight", "encoder.mid.attn_1.proj_out.bias", "encoder.quant_conv.weight",
            "decoder.post_quant_conv.weight", "decoder.up.2.block.0.conv2.bias", "decoder.up.1.upsample.conv.weight",
            "decoder.conv_out.weight"] {
            assert!(names.contains_key(k), "missing {k}");
        }
        assert!(!names.contains_key("decoder.up.0.upsample.conv.weight"));
        let x = Tensor::rand([2, 3, 32, 64], (Kind::Float, Device::Cpu)) * 2 - 1;
        let enc = m.encode(&x, false).unwrap();
        assert_eq!(enc.latent_BDHW.size(), vec![2, 6, 8, 16]);
        assert_eq!(enc.quant.codes_BN.size(), vec![2, 128]);
        assert_eq!(enc.features.last_down_BCHW.size(), vec![2, 16, 8, 16]);
        let (img, f) = m.decode_codes(&enc.quant.codes_BN).unwrap();
        assert_eq!(img.size(), vec![2, 3, 32, 64]);
        assert_eq!(f.first_up_BCHW.size(), vec![2, 16, 16, 32]);
        let zq = m.lfq.codebook_entry(&enc.quant.codes_BN, [8, 16]).unwrap();
        let g = m.decoder_features(&zq, false).unwrap();
        assert!(g.mid_BCHW.allclose(&f.mid_BCHW, 1e-6, 1e-6, false));
        assert!(g.first_up_BCHW.allclose(&f.first_up_BCHW, 1e-6, 1e-6, false));
        assert!(m.encode(&Tensor::zeros([1, 3, 32, 32], (Kind::Float, Device::Cpu)), false).is_err());
    }
}
