//! Self-attention of a Phi block with Show-o's qk-layernorm (docs/MODEL.md §1):
//! q/k/v projections with bias → split heads → LayerNorm(head dim) on q and k (optional) →
//! partial RoPE → scaled dot-product attention with an additive mask → dense with bias.
//! With qk-LayerNorm, the norm and the rotary of q and k go through `qk_norm` (one fused kernel
//! on CUDA where `model.fused_kernels` is on).
//!
//! For inference, [`Attention::pack_qkv`] moves the three projection weights side by side in
//! one buffer, so q, k and v come out of one GEMM (`[3D, D]`): at batch 1 a decode step reads
//! each weight once either way, and one launch over 25 MB streams at a higher bandwidth than
//! three over 8 MB. The packed path is taken only while the variables still sit that way
//! ([`Attention::packed_qkv`]), so anything that re-points them (an optimizer's flat buffer)
//! simply returns the layer to three GEMMs.
//!
//! Scores go through `Tensor::scaled_dot_product_attention`; its CPU and CUDA kernels keep the
//! softmax statistics in fp32 for bf16/fp16 inputs (the `fp32 softmax` of the spec). With a
//! [`PrefixIndex`] (`model.attention = "prefix"`, a prefix-shaped batch, no cache) the same
//! attention runs without the mask: causal flash plus the frame spans' lookahead
//! (docs/ATTENTION.md). A fixed-shape decode step on CUDA can run the split-key kernel of
//! [`decode_attention`] over the cache instead of the masked SDPA (steps of 2 rows or more).
//!
//! Legend: B batch, L query tokens, K key tokens, D hidden, H heads, Dh head dim.

use crate::model::attention_probe;
use crate::model::config::PhiConfig;
use crate::model::kv_cache::KvCache;
use crate::model::prefix::PrefixIndex;
use crate::model::layers::{LayerNorm, Linear};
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

    /// The q|k|v weight `[3D, D]` and bias `[3D]` as views of one buffer each, where the three
    /// projections' variables lie back to back in memory (as [`Self::pack_qkv`] leaves them).
    pub fn packed_qkv(&self) -> Option<(Tensor, Tensor)> {
        let lins = [&self.q_proj, &self.k_proj, &self.v_proj];
        let w = back_to_back(&lins.map(|l| &l.weight))?;
        let b = back_to_back(&lins.map(|l| &l.bias))?;
        Some((w, b))
    }

    /// Re-points the q, k and v projection variables into one weight and one bias buffer
    /// (values unchanged), for inference. Refuses variables that are views into a larger
    /// buffer, such as an optimizer's flat parameter buffer: moving them out would leave the
    /// optimizer updating a copy.
    pub fn pack_qkv(&self) -> Result<()> {
        if self.packed_qkv().is_some() {
            return Ok(());
        }
        let lins = [&self.q_proj, &self.k_proj, &self.v_proj];
        for (name, l) in ["q_proj", "k_proj", "v_proj"].iter().zip(lins) {
            if !spans_its_storage(&l.weight) || !spans_its_storage(&l.bias) {
                bail!("attention layer {}: {name} is a view into a larger buffer (an optimizer's flat buffer?); pack q/k/v only on an inference model", self.layer);
            }
        }
        tch::no_grad(|| -> Result<()> {
            let w = Tensor::f_cat(&lins.map(|l| &l.weight), 0)?;
            let b = Tensor::f_cat(&lins.map(|l| &l.bias), 0)?;
            let (rows, n) = (self.q_proj.weight.size()[0], self.q_proj.bias.size()[0]);
            for (i, l) in lins.iter().enumerate() {
                l.weight.shallow_clone().set_data(&w.f_narrow(0, i as i64 * rows, rows)?);
                l.bias.shallow_clone().set_data(&b.f_narrow(0, i as i64 * n, n)?);
            }
            Ok(())
        })?;
        if self.packed_qkv().is_none() {
            bail!("attention layer {}: q/k/v packing did not take", self.layer);
        }
        Ok(())
    }

    /// [`Self::packed_qkv`] where no gradient is being recorded: the stacked view would route
    /// every gradient to the q variable alone, so with autograd on (grad mode and trainable
    /// weights: the view then requires grad) the three GEMMs run.
    fn packed_for_inference(&self) -> Option<(Tensor, Tensor)> {
        self.packed_qkv().filter(|(w, b)| !w.requires_grad() && !b.requires_grad())
    }

    /// The q, k, v projections of `h_BLD`, `[B, L, D]` each: one GEMM with the `packed` weights
    /// ([`Self::packed_for_inference`]; strided views of its `[B, L, 3D]` output), else three.
    fn project_qkv(&self, h_BLD: &Tensor, packed: Option<(Tensor, Tensor)>) -> Result<(Tensor, Tensor, Tensor)> {
        match packed {
            Some((w, b)) => {
                let qkv = h_BLD.f_linear(&w, Some(&b))?;
                let d = self.q_proj.weight.size()[0];
                Ok((qkv.f_narrow(2, 0, d)?, qkv.f_narrow(2, d, d)?, qkv.f_narrow(2, 2 * d, d)?))
            }
            None => Ok((self.q_proj.forward(h_BLD)?, self.k_proj.forward(h_BLD)?, self.v_proj.forward(h_BLD)?)),
        }
    }

    /// A fixed-shape decode step with packed projections, qk-LayerNorm and the fused kernels
    /// (opt-in for now, [`fused_ops::qkv_decode_enabled`]):
    /// the packed GEMM, then one kernel for q and for the chunk's keys and values written into
    /// the cache (`fused_ops::qkv_decode`). Returns q, the layer's whole key and value buffers
    /// and the step's end column, or `None` where the composition runs instead.
    fn fused_decode_step(&self, h_BLD: &Tensor, angles: &RotaryAngles, cache: &KvCache, packed: Option<&(Tensor, Tensor)>) -> Result<Option<(Tensor, Tensor, Tensor, Tensor)>> {
        let (Some((qn, kn)), Some(end)) = (&self.qk_norm, cache.fixed_step_end()) else { return Ok(None) };
        let Some((w, b)) = packed.filter(|_| self.fused && fused_ops::qkv_decode_enabled()) else { return Ok(None) };
        let Some((pos_T, k_cache, v_cache)) = cache.fixed_step_slots(self.layer) else { return Ok(None) };
        if angles.cos.kind() != h_BLD.kind() || !fused_ops::fused_available(h_BLD.device()) || !k_cache.is_contiguous() || !v_cache.is_contiguous() {
            return Ok(None);
        }
        let qkv = h_BLD.f_linear(w, Some(b))?;
        if !fused_ops::qkv_decode_supported(&qkv, self.head_dim) {
            return Ok(None);
        }
        let q = fused_ops::qkv_decode(&fused_ops::DecodeQkv {
            qkv: &qkv,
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
    /// when there is no cache (a cached step always takes the mask).
    pub fn forward(&self, h_BLD: &Tensor, angles: &RotaryAngles, mask: Option<&Tensor>, prefix: Option<&PrefixIndex>, cache: Option<&mut KvCache>) -> Result<Tensor> {
        let cached = cache.is_some();
        let packed = self.packed_for_inference();
        let fused_step = match cache.as_deref() {
            Some(c) => self.fused_decode_step(h_BLD, angles, c, packed.as_ref())?,
            None => None,
        };
        let (q_BHLDh, keys, values, prefix, fixed_end) = match fused_step {
            Some((q, k, v, end)) => (q, k, v, None, Some(end)),
            None => {
                let (q_BLD, k_BLD, v_BLD) = self.project_qkv(h_BLD, packed)?;
                let v = self.split(&v_BLD)?;
                let (q_BHLDh, k_BHLDh) = match &self.qk_norm {
                    Some((qn, kn)) => (
                        qk_norm::apply(&q_BLD, qn, angles, self.heads, self.rotary_dim, self.fused)?,
                        qk_norm::apply(&k_BLD, kn, angles, self.heads, self.rotary_dim, self.fused)?,
                    ),
                    None => (rotary::apply(&self.split(&q_BLD)?, angles, self.rotary_dim)?, rotary::apply(&self.split(&k_BLD)?, angles, self.rotary_dim)?),
                };
                match cache {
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
                decode_attention::attend(&q_BHLDh, &keys, &values, m, &end, 1.0 / (self.head_dim as f64).sqrt())?
            }
            _ => Tensor::f_scaled_dot_product_attention(&q_BHLDh, &keys, &values, mask, 0.0, is_causal, None, false)?,
        };
        let s = h_BLD.size();
        let o_BLD = o_BHLDh.f_transpose(1, 2)?.f_reshape([s[0], s[1], s[2]])?;
        self.dense.forward(&o_BLD)
    }
}

/// One tensor viewing `parts` stacked along dim 0, when they are contiguous, of one kind, device
/// and trailing shape, and each starts where the previous one ends in the same storage.
fn back_to_back(parts: &[&Tensor; 3]) -> Option<Tensor> {
    let first = parts[0];
    let (size, kind, device) = (first.size(), first.kind(), first.device());
    let bytes = first.numel() * kind.elt_size_in_bytes();
    for (i, t) in parts.iter().enumerate() {
        if !t.is_contiguous() || t.size() != size || t.kind() != kind || t.device() != device {
            return None;
        }
        if t.data_ptr() as usize != first.data_ptr() as usize + i * bytes {
            return None;
        }
    }
    // Adjacent addresses may still be three allocations of one caching-allocator segment: the
    // view below then runs past the first one's storage, which `as_strided` refuses (None).
    let mut stacked = size.clone();
    stacked[0] *= 3;
    let mut strides = first.stride();
    if strides.is_empty() {
        return None;
    }
    strides[0] = size[1..].iter().product::<i64>().max(1);
    first.f_as_strided(stacked, strides, None).ok()
}

/// Whether `t` is its storage's only content: it starts at the storage's first element and the
/// storage holds nothing past its end. (tch has no storage accessors; a view at storage offset
/// 0 gives the storage's base address, and `as_strided` refuses views past the storage's end.)
fn spans_its_storage(t: &Tensor) -> bool {
    let Ok(base) = t.f_as_strided([1], [1], Some(0)) else { return false };
    let n = t.numel() as i64;
    t.is_contiguous() && base.data_ptr() == t.data_ptr() && t.f_as_strided([n + 1], [1], Some(0)).is_err()
}
