//! Self-attention of a Phi block with Show-o's qk-layernorm (docs/MODEL.md §1):
//! q/k/v projections with bias → split heads → LayerNorm(head dim) on q and k (optional) →
//! partial RoPE → scaled dot-product attention with an additive mask → dense with bias.
//! With qk-LayerNorm, the norm and the rotary of q and k go through `qk_norm` (one fused kernel
//! on CUDA where `model.fused_kernels` is on).
//!
//! For inference, the block packs the q, k and v projection weights side by side in one buffer
//! (`model::packing`, with the MLP's fc1 after them), so q, k and v come out of one GEMM: the
//! packed path is taken only while the variables still sit that way ([`Attention::packed_qkv`])
//! and no gradient is recorded, so anything that re-points them (an optimizer's flat buffer)
//! simply returns the layer to three GEMMs.
//!
//! Scores go through `Tensor::scaled_dot_product_attention`; its CPU and CUDA kernels keep the
//! softmax statistics in fp32 for bf16/fp16 inputs (the `fp32 softmax` of the spec). With a
//! [`PrefixIndex`] (`model.attention = "prefix"` or `"bounded"`, a prefix-shaped batch, no
//! cache or an empty one: a prefill) the same attention runs without the mask: causal flash
//! plus the frame spans' lookahead, or the per-row key bounds (docs/ATTENTION.md). A
//! fixed-shape decode step on CUDA can run the split-key kernel of [`decode_attention`] over
//! the cache instead of the masked SDPA (steps of 2 rows or more).
//!
//! Legend: B batch, L query tokens, K key tokens, D hidden, H heads, Dh head dim.

use crate::model::attention_probe;
use crate::model::config::PhiConfig;
use crate::model::kv_cache::KvCache;
use crate::model::prefix::PrefixIndex;
use crate::model::layers::{LayerNorm, Linear};
use crate::model::packing;
use crate::model::qk_norm;
use crate::runtime::{decode_attention, fused_ops};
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

    /// The q, k and v projections, in packing order (`DecoderLayer::pack_for_inference` stacks
    /// them with the MLP's fc1, which reads the same input).
    pub fn input_projections(&self) -> [&Linear; 3] {
        [&self.q_proj, &self.k_proj, &self.v_proj]
    }

    /// The q|k|v weight `[3D, D]` and bias `[3D]` as views of one buffer each, where the three
    /// projections' variables lie back to back in memory (as packing leaves them).
    pub fn packed_qkv(&self) -> Option<(Tensor, Tensor)> {
        packing::stacked_linears(&self.input_projections())
    }

    /// The projections of `h_BLD`: one q|k|v GEMM with packed weights where no gradient is
    /// being recorded (`packing::for_inference`), else three.
    pub fn project(&self, h_BLD: &Tensor) -> Result<Projection> {
        match packing::for_inference(&self.input_projections()) {
            Some((w, b)) => Ok(Projection::Packed(h_BLD.f_linear(&w, Some(&b))?)),
            None => Ok(Projection::Separate(self.q_proj.forward(h_BLD)?, self.k_proj.forward(h_BLD)?, self.v_proj.forward(h_BLD)?)),
        }
    }

    /// A fixed-shape decode step with a packed projection `qkv_BL3D`, qk-LayerNorm and the
    /// fused kernels (on unless `PWM_DECODE_QKV=0`, [`fused_ops::qkv_decode_enabled`]): one kernel for q and
    /// for the chunk's keys and values written into the cache (`fused_ops::qkv_decode`).
    /// Returns q, the layer's whole key and value buffers and the step's end column, or `None`
    /// where the composition runs instead. `gelu`: the MLP's GELU the same launch also writes
    /// (`DecodeQkv::gelu`), done exactly when this returns `Some`.
    fn fused_decode_step(&self, qkv_BL3D: &Tensor, angles: &RotaryAngles, cache: &KvCache, gelu: Option<(&Tensor, &Tensor)>) -> Result<Option<(Tensor, Tensor, Tensor, Tensor)>> {
        let (Some((qn, kn)), Some(end)) = (&self.qk_norm, cache.fixed_step_end()) else { return Ok(None) };
        if !self.fused || !fused_ops::qkv_decode_enabled() {
            return Ok(None);
        }
        let Some((pos_T, k_cache, v_cache)) = cache.fixed_step_slots(self.layer) else { return Ok(None) };
        let declined = if angles.cos.kind() != qkv_BL3D.kind() {
            Some(format!("rotary angles in {:?}, projection in {:?}", angles.cos.kind(), qkv_BL3D.kind()))
        } else if !k_cache.is_contiguous() || !v_cache.is_contiguous() {
            Some("the KV cache is not contiguous".to_string())
        } else if !fused_ops::qkv_decode_supported(qkv_BL3D, self.head_dim) {
            Some(format!("projection {:?} {:?} strides {:?}, head dim {}", qkv_BL3D.size(), qkv_BL3D.kind(), qkv_BL3D.stride(), self.head_dim))
        } else {
            None
        };
        if let Some(why) = declined {
            // Say once (at debug level) why the kernel does not run: the composition is correct,
            // only slower.
            static SAID: std::sync::Once = std::sync::Once::new();
            SAID.call_once(|| tracing::debug!("fused decode q/k/v not taken ({why}): the composition runs"));
            return Ok(None);
        }
        let q = fused_ops::qkv_decode(&fused_ops::DecodeQkv {
            qkv: qkv_BL3D,
            q_norm: (&qn.weight, &qn.bias),
            k_norm: (&kn.weight, &kn.bias),
            eps: qn.eps(),
            cos: &angles.cos,
            sin: &angles.sin,
            heads: self.heads,
            rotary_dim: self.rotary_dim,
            positions: &pos_T,
            k_cache: &k_cache,
            v_cache: &v_cache,
            gelu,
        })?;
        Ok(Some((q, k_cache, v_cache, end.shallow_clone())))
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
    /// when there is no cache or the cache was empty (a prefill); a later cached step always
    /// takes the mask.
    pub fn forward(&self, h_BLD: &Tensor, angles: &RotaryAngles, mask: Option<&Tensor>, prefix: Option<&PrefixIndex>, cache: Option<&mut KvCache>) -> Result<Tensor> {
        self.attend(self.project(h_BLD)?, angles, mask, prefix, cache)
    }

    /// [`Self::forward`] from the input's projections ([`Self::project`], or the q|k|v columns
    /// of a block's packed input GEMM).
    pub fn attend(&self, projection: Projection, angles: &RotaryAngles, mask: Option<&Tensor>, prefix: Option<&PrefixIndex>, cache: Option<&mut KvCache>) -> Result<Tensor> {
        self.dense.forward(&self.attend_heads(projection, angles, mask, prefix, cache, None)?.0)
    }

    /// The output projection (`dense`), which a packed block runs in one GEMM with the MLP's
    /// fc2 (`DecoderLayer::pack_for_inference`).
    pub fn output_projection(&self) -> &Linear {
        &self.dense
    }

    /// [`Self::attend`] without the output projection: the heads side by side, `[B, L, D]`,
    /// and whether the MLP's GELU that `into` offers was done alongside. With `into` the heads
    /// are written into `into.heads` and returned as that tensor: the decode kernel writes them
    /// directly, other paths copy once.
    pub fn attend_heads(&self, projection: Projection, angles: &RotaryAngles, mask: Option<&Tensor>, prefix: Option<&PrefixIndex>, cache: Option<&mut KvCache>, into: Option<HeadsInto>) -> Result<(Tensor, bool)> {
        let cached = cache.is_some();
        let (batch, len) = projection.batch_and_len();
        let fused_step = match (&projection, cache.as_deref()) {
            (Projection::Packed(qkv), Some(c)) => self.fused_decode_step(qkv, angles, c, into.as_ref().and_then(|i| i.gelu))?,
            _ => None,
        };
        let gelu_done = fused_step.is_some() && into.as_ref().is_some_and(|i| i.gelu.is_some());
        let dest_BLD = into.as_ref().map(|i| i.heads);
        let (q_BHLDh, keys, values, prefix, fixed_end) = match fused_step {
            Some((q, k, v, end)) => (q, k, v, None, Some(end)),
            None => {
                let (q_BLD, k_BLD, v_BLD) = projection.into_parts(self.heads * self.head_dim)?;
                let v = self.split(&v_BLD)?;
                let (q_BHLDh, k_BHLDh) = match &self.qk_norm {
                    Some((qn, kn)) => (
                        qk_norm::apply(&q_BLD, qn, angles, self.heads, self.rotary_dim, self.fused)?,
                        qk_norm::apply(&k_BLD, kn, angles, self.heads, self.rotary_dim, self.fused)?,
                    ),
                    None => (rotary::apply(&self.split(&q_BLD)?, angles, self.rotary_dim)?, rotary::apply(&self.split(&k_BLD)?, angles, self.rotary_dim)?),
                };
                match cache {
                    // A prefill with spans: the chunk's own keys are all the cache holds.
                    Some(c) if prefix.is_some() => {
                        let _cached_views = c.append(self.layer, &k_BHLDh, &v)?;
                        (q_BHLDh, k_BHLDh, v, prefix, None)
                    }
                    Some(c) => {
                        let (k, v) = c.append(self.layer, &k_BHLDh, &v)?;
                        (q_BHLDh, k, v, None, c.fixed_step_end().map(Tensor::shallow_clone))
                    }
                    None => (q_BHLDh, k_BHLDh, v, prefix, None),
                }
            }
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
            (None, Some(end), Some(m)) if decode_attention::preferred(&q_BHLDh) => {
                let scale = 1.0 / (self.head_dim as f64).sqrt();
                if let Some(dest) = dest_BLD {
                    decode_attention::attend_into(&q_BHLDh, &keys, &values, m, &end, scale, dest)?;
                    return Ok((dest.shallow_clone(), gelu_done));
                }
                decode_attention::attend(&q_BHLDh, &keys, &values, m, &end, scale)?
            }
            _ => Tensor::f_scaled_dot_product_attention(&q_BHLDh, &keys, &values, mask, 0.0, is_causal, None, false)?,
        };
        let o_BLHDh = o_BHLDh.f_transpose(1, 2)?;
        match dest_BLD {
            // One copy kernel, straight from the heads' layout (a reshape first could copy too).
            Some(dest) => {
                dest.f_view([batch, len, self.heads, self.head_dim])?.f_copy_(&o_BLHDh)?;
                Ok((dest.shallow_clone(), gelu_done))
            }
            None => Ok((o_BLHDh.f_reshape([batch, len, self.heads * self.head_dim])?, gelu_done)),
        }
    }
}

/// Where a packed block takes [`Attention::attend_heads`]'s output: the leading columns of its
/// output GEMM's input, and the MLP's GELU, which a decode step's fused q/k/v kernel can write
/// in the same launch.
pub struct HeadsInto<'a> {
    /// `[B, L, D]`, last dim contiguous.
    pub heads: &'a Tensor,
    /// fc1's output and where its GELU goes, `[B, L, F]` each.
    pub gelu: Option<(&'a Tensor, &'a Tensor)>,
}

/// A block input's q, k and v projections, `[B, L, D]` each.
pub enum Projection {
    /// One GEMM's output whose first 3D columns are q|k|v (`[B, L, 3D]`, or the leading
    /// columns of a wider packed GEMM): strided views, no copies.
    Packed(Tensor),
    /// Three GEMMs' outputs.
    Separate(Tensor, Tensor, Tensor),
}

impl Projection {
    fn batch_and_len(&self) -> (i64, i64) {
        let s = match self {
            Projection::Packed(t) | Projection::Separate(t, _, _) => t.size(),
        };
        (s[0], s[1])
    }

    /// q, k and v, `[B, L, width]` each.
    fn into_parts(self, width: i64) -> Result<(Tensor, Tensor, Tensor)> {
        match self {
            Projection::Packed(t) => Ok((t.f_narrow(2, 0, width)?, t.f_narrow(2, width, width)?, t.f_narrow(2, 2 * width, width)?)),
            Projection::Separate(q, k, v) => Ok((q, k, v)),
        }
    }
}
