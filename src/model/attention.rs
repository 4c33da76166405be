//! Self-attention of a Phi block with Show-o's qk-layernorm (docs/MODEL.md §1):
//! q/k/v projections with bias → split heads → LayerNorm(head dim) on q and k (optional) →
//! partial RoPE → scaled dot-product attention with an additive mask → dense with bias.
//! With qk-LayerNorm, the norm and the rotary of q and k go through `qk_norm` (one fused kernel
//! on CUDA where `model.fused_kernels` is on).
//!
//! Scores go through `Tensor::scaled_dot_product_attention`; its CPU and CUDA kernels keep the
//! softmax statistics in fp32 for bf16/fp16 inputs (the `fp32 softmax` of the spec). With a
//! [`PrefixIndex`] (`model.attention = "prefix"`, a prefix-shaped batch, no cache) the same
//! attention runs without the mask: causal flash plus the frame spans' lookahead
//! (docs/ATTENTION.md). A fixed-shape decode step on CUDA can run the split-key kernel of
//! [`decode_attention`] over the cache instead of the masked SDPA (opt-in for now).
//!
//! Legend: B batch, L query tokens, K key tokens, D hidden, H heads, Dh head dim.

use crate::model::attention_probe;
use crate::model::config::PhiConfig;
use crate::model::kv_cache::KvCache;
use crate::model::prefix::PrefixIndex;
use crate::model::layers::{LayerNorm, Linear};
use crate::model::qk_norm;
use crate::runtime::decode_attention;
use crate::model::rotary::{self, RotaryAngles};
use anyhow::{bail, Result};
use tch::{nn, Tensor};

/// Attention weights of one block (HF names `self_attn.{q_proj,k_proj,v_proj,dense,q_layernorm,k_layernorm}`).
#[derive(Debug)]
pub struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    dense: Linear,
    qk_norm: Option<(LayerNorm, LayerNorm)>,
    layer: usize,
    heads: i64,
    head_dim: i64,
    rotary_dim: i64,
    fused: bool,
}

impl Attention {
    /// Creates the variables under `p` (= `model.layers.{i}.self_attn`).
    pub fn new(p: &nn::Path, cfg: &PhiConfig, layer: usize) -> Result<Self> {
        let (d, std) = (cfg.hidden_size, cfg.initializer_range);
        let hd = cfg.head_dim();
        let qk_norm = if cfg.qk_layernorm {
            Some((
                LayerNorm::new(&(p / "q_layernorm"), hd, cfg.layer_norm_eps)?,
                LayerNorm::new(&(p / "k_layernorm"), hd, cfg.layer_norm_eps)?,
            ))
        } else {
            None
        };
        Ok(Self {
            q_proj: Linear::new(&(p / "q_proj"), d, d, std)?,
            k_proj: Linear::new(&(p / "k_proj"), d, d, std)?,
            v_proj: Linear::new(&(p / "v_proj"), d, d, std)?,
            dense: Linear::new(&(p / "dense"), d, d, std)?,
            qk_norm,
            layer,
            heads: cfg.num_heads,
            head_dim: hd,
            rotary_dim: cfg.rotary_dim,
            fused: cfg.fused_kernels,
        })
    }

    /// `x_BLD` → heads `[B, H, L, Dh]`.
    fn split(&self, x_BLD: &Tensor) -> Result<Tensor> {
        let s = x_BLD.size();
        Ok(x_BLD.f_view([s[0], s[1], self.heads, self.head_dim])?.f_transpose(1, 2)?)
    }

    /// Attention over the normalised block input `h_BLD`.
    ///
    /// `mask`: additive `[B|1, 1, L, K]` in the activation dtype, or `None` for plain causal
    /// attention (only valid without a cache). With a cache, K = cached + L and the chunk's keys
    /// and values are appended to it. `prefix`: the batch's spans, used instead of the mask
    /// when there is no cache (a cached step always takes the mask).
    pub fn forward(&self, h_BLD: &Tensor, angles: &RotaryAngles, mask: Option<&Tensor>, prefix: Option<&PrefixIndex>, cache: Option<&mut KvCache>) -> Result<Tensor> {
        let (q_BLD, k_BLD) = (self.q_proj.forward(h_BLD)?, self.k_proj.forward(h_BLD)?);
        let v = self.split(&self.v_proj.forward(h_BLD)?)?;
        let (q_BHLDh, k_BHLDh) = match &self.qk_norm {
            Some((qn, kn)) => (
                qk_norm::apply(&q_BLD, qn, angles, self.heads, self.rotary_dim, self.fused)?,
                qk_norm::apply(&k_BLD, kn, angles, self.heads, self.rotary_dim, self.fused)?,
            ),
            None => (rotary::apply(&self.split(&q_BLD)?, angles, self.rotary_dim)?, rotary::apply(&self.split(&k_BLD)?, angles, self.rotary_dim)?),
        };
        let cached = cache.is_some();
        let (keys, values, prefix, fixed_end) = match cache {
            Some(c) => {
                let (k, v) = c.append(self.layer, &k_BHLDh, &v)?;
                (k, v, None, c.fixed_step_end().map(Tensor::shallow_clone))
            }
            None => (k_BHLDh, v, prefix, None),
        };
        if !cached && attention_probe::active() {
            if prefix.is_some() {
                bail!("attention layer {}: the attention probe reads the mask path; set model.attention = \"mask\"", self.layer);
            }
            attention_probe::observe(&q_BHLDh, &keys, mask)?;
        }
        let is_causal = mask.is_none();
        if is_causal && keys.size()[2] != q_BHLDh.size()[2] {
            bail!("attention layer {}: a KV-cache step needs an explicit mask", self.layer);
        }
        // scale None = 1/sqrt(Dh); dropout 0 (Phi-1.5 and PWM train without attention dropout).
        let o_BHLDh = match (prefix, fixed_end, mask) {
            (Some(p), _, _) => p.attend(&q_BHLDh, &keys, &values)?,
            // A fixed-shape decode step: its few rows against the whole cache, split by keys.
            (None, Some(end), Some(m)) if decode_attention::supported(&q_BHLDh) => {
                decode_attention::attend(&q_BHLDh, &keys, &values, m, &end, 1.0 / (self.head_dim as f64).sqrt())?
            }
            _ => Tensor::f_scaled_dot_product_attention(&q_BHLDh, &keys, &values, mask, 0.0, is_causal, None, false)?,
        };
        let s = h_BLD.size();
        let o_BLD = o_BHLDh.f_transpose(1, 2)?.f_reshape([s[0], s[1], s[2]])?;
        self.dense.forward(&o_BLD)
    }
}
