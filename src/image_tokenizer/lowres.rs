//! The low-resolution dynamic branch Q_l of PWM's context-guided tokenizer (docs/MODEL.md §5).
//!
//! Encoder: the MAGVIT-v2 encoder with self → cross → self attention to the Q_h encoder
//! features of the context frames inserted twice: after the downsample that reaches the latent
//! grid (8×14; context = Q_h's last-downsample output, 16×28×512) and after the mid block
//! (context = Q_h's mid output, 16×28×512). This pairing (k-th tap of Q_l ↔ k-th tap of Q_h) is the
//! public PWM code's `cond_features[att_idx - len(cross_att_blocks)]`. Then norm, swish, conv to
//! D = 13 channels; patchify 2×2 (8×14×13 → 4×7×52); MLP 52→512→512→13; `quant_conv`; LFQ →
//! 28 codes per frame.
//! Decoder: codebook entry → `post_quant_conv` → MLP 13→512→512→52 → unpatchify (8×14×13) →
//! MAGVIT-v2 decoder with self/cross/self attention after the mid block (context = Q_h decoder
//! mid, 16×28) and after the first upsample (16×28; context = Q_h decoder first upsample, 32×56).
//!
//! Key layout = the public PWM `Compressive_magvit_v2` minus its `context_vq_model.` part:
//! `dynamic_vq_model.encoder.*` (MAGVIT-v2 names plus `sf_att_blocks.{i}`, `cross_att_blocks.{i}`,
//! `post_sf_att_blocks.{i}`), `dynamic_vq_model.decoder.*` (same), `dy_quant_l_in.mlp.{0,3,6}`,
//! `dy_quant_l_out.mlp.{0,3,6}` (Linear, SiLU, Dropout, Linear, SiLU, Dropout, Linear; the
//! Dropout slots keep their indices even at p = 0).
//!
//! Shape legend: B batch (future frames), T context frames, C channels, D latent channels,
//! H/W latent grid (8×14), h/w code grid (4×7), N = h·w codes, P patch features p²·D.
use anyhow::{bail, Context, Result};
use tch::nn;
use tch::Tensor;

use super::blocks::{ContextAttention, CrossAttnSpec, NormSpec};
use super::config::{LowResConfig, MagvitConfig};
use super::context::{DecoderContext, EncoderContext};
use super::layers::Linear;
use super::lfq::{Lfq, LfqOutput};
use super::magvit::{Decoder, Encoder, Tap};

/// `Linear → SiLU → Dropout → Linear → SiLU → Dropout → Linear` (PWM's `MLP`, `num_layers = 2`).
#[derive(Debug)]
pub struct CompressionMlp {
    layers: [Linear; 3],
    dropout: f64,
}

impl CompressionMlp {
    /// `d_in → hidden → hidden → d_out` under `p` (= `dy_quant_l_{in,out}`).
    pub fn new(p: &nn::Path, d_in: i64, hidden: i64, d_out: i64, dropout: f64) -> Result<Self> {
        let m = p.sub("mlp");
        Ok(Self {
            layers: [Linear::new(&m.sub(0), d_in, hidden)?, Linear::new(&m.sub(3), hidden, hidden)?, Linear::new(&m.sub(6), hidden, d_out)?],
            dropout,
        })
    }

    /// `x_..P` → `[..., d_out]`.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut h = x.shallow_clone();
        for lin in &self.layers[..2] {
            h = lin.forward(&h)?.f_silu()?;
            if self.dropout > 0.0 {
                h = h.f_dropout(self.dropout, train)?;
            }
        }
        self.layers[2].forward(&h)
    }
}

/// `[B, D, H, W]` → rows `[B, (H/p)·(W/p), p·p·D]`, features ordered (row in patch, column in patch, channel).
pub fn patchify(x: &Tensor, p: i64) -> Result<Tensor> {
    let (b, d, h, w) = match x.size()[..] {
        [b, d, h, w] if h % p == 0 && w % p == 0 => (b, d, h, w),
        ref s => bail!("patchify by {p} needs [B, D, H, W] with H, W divisible by {p}, got {s:?}"),
    };
    Ok(x.f_view([b, d, h / p, p, w / p, p])?.f_permute([0, 2, 4, 3, 5, 1])?.f_reshape([b, (h / p) * (w / p), p * p * d])?)
}

/// Inverse of [`patchify`]: rows `[B, h·w, p·p·D]` on a `grid` `[h, w]` → `[B, D, h·p, w·p]`.
pub fn unpatchify(rows: &Tensor, p: i64, grid: [i64; 2]) -> Result<Tensor> {
    let [h, w] = grid;
    let (b, f) = match rows.size()[..] {
        [b, n, f] if n == h * w && f % (p * p) == 0 => (b, f),
        ref s => bail!("unpatchify to {h}x{w} patches of {p}x{p} needs [B, {}, p·p·D], got {s:?}", h * w),
    };
    let d = f / (p * p);
    Ok(rows.f_view([b, h, w, p, p, d])?.f_permute([0, 5, 1, 3, 2, 4])?.f_reshape([b, d, h * p, w * p])?)
}

/// Result of [`LowResBranch::encode`].
#[derive(Debug)]
pub struct LowEncoding {
    /// Pre-quantisation latent (after the MLP and `quant_conv`), `[B, D, h, w]`.
    pub latent_BDhw: Tensor,
    /// Its quantisation: `codes_BN` has 28 codes per frame at paper scale.
    pub quant: LfqOutput,
}

/// Q_l: trainable, its own codebook, conditioned on Q_h features of the context frames.
#[derive(Debug)]
pub struct LowResBranch {
    /// `dynamic_vq_model.encoder` (MAGVIT-v2 part).
    pub encoder: Encoder,
    /// `dynamic_vq_model.decoder` (MAGVIT-v2 part).
    pub decoder: Decoder,
    enc_attn: [ContextAttention; 2],
    dec_attn: [ContextAttention; 2],
    quant_in: CompressionMlp,
    quant_out: CompressionMlp,
    /// The quantiser (no parameters).
    pub lfq: Lfq,
    cfg: LowResConfig,
}

impl LowResBranch {
    /// Builds Q_l under `p`; `high` sizes the context grids (Q_h latent grid and twice it).
    pub fn new(p: &nn::Path, cfg: &LowResConfig, high: &MagvitConfig) -> Result<Self> {
        let a = &cfg.arch;
        let norm = NormSpec::of(a);
        let dyn_p = p.sub("dynamic_vq_model");
        let (ep, dp) = (dyn_p.sub("encoder"), dyn_p.sub("decoder"));
        let [lh, lw] = a.latent_grid();
        let [hh, hw] = high.latent_grid();
        let spec = |channels, query_grid, context_grid| CrossAttnSpec {
            channels,
            query_grid,
            context_grid,
            frames: cfg.context_frames,
            pos_init: cfg.context_pos_init,
            pos_peak_logit: cfg.context_pos_peak_logit,
        };
        let enc_attn = [
            ContextAttention::new(&ep, 0, norm, spec(a.encoder_last_down_channels(), [lh, lw], [hh, hw]))?,
            ContextAttention::new(&ep, 1, norm, spec(a.encoder_mid_channels(), [lh, lw], [hh, hw]))?,
        ];
        let dec_attn = [
            ContextAttention::new(&dp, 0, norm, spec(a.decoder_mid_channels(), [lh, lw], [hh, hw]))?,
            ContextAttention::new(&dp, 1, norm, spec(a.decoder_mid_channels(), [2 * lh, 2 * lw], [2 * hh, 2 * hw]))?,
        ];
        let d = a.latent_channels;
        let pf = cfg.patch_size * cfg.patch_size * d;
        Ok(Self {
            encoder: Encoder::new(&ep, a).context("building Q_l encoder")?,
            decoder: Decoder::new(&dp, a).context("building Q_l decoder")?,
            enc_attn,
            dec_attn,
            quant_in: CompressionMlp::new(&p.sub("dy_quant_l_in"), pf, cfg.mlp_hidden, d, cfg.mlp_dropout)?,
            quant_out: CompressionMlp::new(&p.sub("dy_quant_l_out"), d, cfg.mlp_hidden, pf, cfg.mlp_dropout)?,
            lfq: Lfq::new(d, a.lfq.clone()),
            cfg: cfg.clone(),
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &LowResConfig {
        &self.cfg
    }

    /// Encodes low-resolution frames `[B, 3, 128, 224]` in [−1, 1], each attending to its
    /// context `ctx` (B rows of T frames).
    pub fn encode(&self, img_BCHW: &Tensor, ctx: &EncoderContext, train: bool) -> Result<LowEncoding> {
        let [h, w] = self.cfg.arch.image_size;
        match img_BCHW.size()[..] {
            [_, c, hh, ww] if c == self.cfg.arch.image_channels && hh == h && ww == w => {}
            ref s => bail!("Q_l expects images [B, {}, {h}, {w}], got {s:?}", self.cfg.arch.image_channels),
        }
        let img = img_BCHW.f_to_kind(self.encoder.quant_conv.weight.kind())?;
        let z = self.encoder.forward_taps(&img, train, &mut |tap, x| match tap {
            Tap::EncoderLastDown => self.enc_attn[0].forward(&x, &ctx.last_down_BTCHW).context("Q_l encoder attention 0"),
            _ => self.enc_attn[1].forward(&x, &ctx.mid_BTCHW).context("Q_l encoder attention 1"),
        })?;
        let rows = self.quant_in.forward(&patchify(&z, self.cfg.patch_size)?, train)?; // [B, N, D]
        let [gh, gw] = self.cfg.code_grid();
        let (b, d) = (rows.size()[0], self.cfg.arch.latent_channels);
        let grid = rows.f_transpose(1, 2)?.f_reshape([b, d, gh, gw])?;
        let latent_BDhw = self.encoder.quant_conv.forward(&grid)?;
        let quant = self.lfq.forward(&latent_BDhw)?;
        Ok(LowEncoding { latent_BDhw, quant })
    }

    /// Decodes a quantised latent `[B, D, h, w]` (e.g. `LowEncoding::quant.zq_BDHW`) to frames.
    pub fn decode_latent(&self, zq_BDhw: &Tensor, ctx: &DecoderContext, train: bool) -> Result<Tensor> {
        let z = self.decoder.post_quant_conv.forward(zq_BDhw)?;
        let rows = self.quant_out.forward(&z.f_flatten(2, -1)?.f_transpose(1, 2)?, train)?; // [B, N, P]
        let latent = unpatchify(&rows, self.cfg.patch_size, self.cfg.code_grid())?;
        self.decoder.forward_taps(&latent, train, &mut |tap, x| match tap {
            Tap::DecoderMid => self.dec_attn[0].forward(&x, &ctx.mid_BTCHW).context("Q_l decoder attention 0"),
            _ => self.dec_attn[1].forward(&x, &ctx.first_up_BTCHW).context("Q_l decoder attention 1"),
        })
    }

    /// Decodes code ids `[B, N]` (N = 28 at paper scale) to frames.
    pub fn decode_codes(&self, codes_BN: &Tensor, ctx: &DecoderContext) -> Result<Tensor> {
        let zq = self.lfq.codebook_entry(codes_BN, self.cfg.code_grid())?;
        self.decode_latent(&zq.f_to_kind(self.decoder.post_quant_conv.weight.kind())?, ctx, false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn patchify_round_trip_and_layout() {
        let x = Tensor::arange(2 * 3 * 4 * 6, (Kind::Float, Device::Cpu)).view([2, 3, 4, 6]);
        let r = patchify(&x, 2).unwrap();
        assert_eq!(r.size(), vec![2, 6, 12]);
        // Patch 0 of image 0, feature (ph=0, pw=1, d=0) = x[0, 0, 0, 1].
        assert_eq!(r.double_value(&[0, 0, 3]), x.double_value(&[0, 0, 0, 1]));
        assert_eq!(r.double_value(&[0, 1, 3 * 2 + 1]), x.double_value(&[0, 1, 1, 2]));
        assert!(unpatchify(&r, 2, [2, 3]).unwrap().equal(&x));
        assert!(patchify(&x, 4).is_err());
    }
}
