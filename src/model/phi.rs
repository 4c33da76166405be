//! The whole transformer: token embedding → decoder blocks → final LayerNorm → lm_head (untied,
//! with bias). Variable names equal the Hugging Face keys (`model.embed_tokens.weight`,
//! `model.layers.{i}.…`, `model.final_layernorm.…`, `lm_head.{weight,bias}`), so a VarStore
//! built at the root path loads and saves HF / Show-o checkpoints by name.
//!
//! The forward is split so that schedules can (a) replace embeddings at chosen positions (command,
//! ego and action-query slots, docs/MODEL.md §7) between [`Phi::embed`] and [`Phi::forward_embeds`], and
//! (b) read final-LayerNorm hidden states at chosen positions (the action head) before
//! [`Phi::lm_head`].
//!
//! Legend: B batch, L tokens, Lk key tokens (cached + L), D hidden, V vocab.

use crate::model::block::{DecoderLayer, PackedGemms};
use crate::model::config::PhiConfig;
use crate::model::kv_cache::{ChunkAttention, KvCache};
use crate::model::layers::{LayerNorm, Linear};
use crate::model::prefix::PrefixIndex;
use crate::model::rotary::{self, RotaryAngles};
use crate::runtime::{fused_ops, greedy_head, param_gate};
use crate::sequence::mask::{additive_mask, masked_value, PrefixLayout};
use anyhow::{bail, Context, Result};
use tch::{nn, nn::Init, Kind, Tensor};

/// Phi-1.5 with optional qk-layernorm (Show-o / PWM).
#[derive(Debug)]
pub struct Phi {
    cfg: PhiConfig,
    embed_tokens: Tensor,
    layers: Vec<DecoderLayer>,
    final_layernorm: LayerNorm,
    lm_head: Linear,
}

impl Phi {
    /// Creates all variables under `p` (normally the VarStore root) with the HF init
    /// (normal(0, initializer_range) weights, zero biases, unit LayerNorms).
    pub fn new(p: &nn::Path, cfg: &PhiConfig) -> Result<Self> {
        cfg.validate()?;
        let m = p / "model";
        let embed_tokens = (&m / "embed_tokens")
            .f_var("weight", &[cfg.vocab_size, cfg.hidden_size], Init::Randn { mean: 0.0, stdev: cfg.initializer_range })
            .context("creating model.embed_tokens.weight")?;
        let layers_p = &m / "layers";
        let layers = (0..cfg.num_layers as usize)
            .map(|i| DecoderLayer::new(&(&layers_p / i), cfg, i))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            embed_tokens,
            layers,
            final_layernorm: LayerNorm::new(&(&m / "final_layernorm"), cfg.hidden_size, cfg.layer_norm_eps)?,
            lm_head: Linear::new(&(p / "lm_head"), cfg.hidden_size, cfg.vocab_size, cfg.initializer_range)?,
        })
    }

    /// Puts every layer's q, k, v and fc1 weights back to back in memory, so each layer runs
    /// the four projections of its input as one GEMM, and its dense and fc2 weights side by
    /// side, so the two output projections run as one (docs/ATTENTION.md, "Decode attention").
    /// For inference models only (the loaders and the inference benchmarks call it after
    /// loading and casting): it re-points the variables, and refuses ones that live in an
    /// optimizer's flat buffer.
    pub fn pack_for_inference(&self) -> Result<()> {
        self.layers.iter().try_for_each(DecoderLayer::pack_for_inference)
    }

    /// Whether every layer projects q, k and v with one GEMM ([`Self::pack_for_inference`]).
    pub fn qkv_packed(&self) -> bool {
        self.layers.iter().all(DecoderLayer::qkv_packed)
    }

    /// Whether every layer's q|k|v|fc1 weights form one buffer ([`Self::pack_for_inference`]).
    pub fn inputs_packed(&self) -> bool {
        self.layers.iter().all(|l| l.packed_inputs().is_some())
    }

    /// Which packed GEMMs every layer's forward runs in the current grad mode
    /// ([`DecoderLayer::runs_packed_gemms`]).
    pub fn runs_packed_gemms(&self) -> PackedGemms {
        let layers: Vec<PackedGemms> = self.layers.iter().map(DecoderLayer::runs_packed_gemms).collect();
        PackedGemms { qkv: layers.iter().all(|l| l.qkv), inputs: layers.iter().all(|l| l.inputs), outputs: layers.iter().all(|l| l.outputs) }
    }

    /// Whether every layer's dense and fc2 weights lie side by side ([`Self::pack_for_inference`]).
    pub fn outputs_packed(&self) -> bool {
        self.layers.iter().all(|l| l.packed_outputs().is_some())
    }

    /// The configuration the model was built with.
    pub fn config(&self) -> &PhiConfig {
        &self.cfg
    }

    /// Kind of the parameters (activations follow it).
    pub fn kind(&self) -> Kind {
        self.embed_tokens.kind()
    }

    /// Device of the parameters.
    pub fn device(&self) -> tch::Device {
        self.embed_tokens.device()
    }

    /// Token embeddings: int64 `ids_BL` → `x_BLD`. Out-of-range ids are an error on the CPU (on
    /// CUDA a device-side assert: validate untrusted ids first, as `pwm logits` does).
    pub fn embed(&self, ids_BL: &Tensor) -> Result<Tensor> {
        Tensor::f_embedding(&self.embed_tokens, ids_BL, -1, false, false)
            .with_context(|| format!("embedding ids of shape {:?} (vocab {})", ids_BL.size(), self.cfg.vocab_size))
    }

    /// Runs the blocks on embeddings `x_BLD` and returns the final-LayerNorm hidden states `h_BLD`.
    ///
    /// - `mask`: `None` = causal. Otherwise bool (true = attend) or additive float, shaped
    ///   `[B|1, 1, L, Lk]`, converted to the activation dtype. With a cache, Lk = cached + L.
    /// - `positions`: int64 `[L]` or `[B, L]`; default `offset .. offset + L` with offset = cached length.
    /// - `cache`: appends this chunk's keys/values and advances it. An explicit mask then covers
    ///   the cached columns too; pad flags of the chunk are only recorded by [`Self::forward_chunk`]
    ///   / [`KvCache::prepare_chunk`], so prefer those when the chunk holds `[PAD]`.
    pub fn forward_embeds(&self, x_BLD: &Tensor, mask: Option<&Tensor>, positions: Option<&Tensor>, cache: Option<&mut KvCache>) -> Result<Tensor> {
        self.run(x_BLD, mask, None, positions, cache)
    }

    /// [`Self::forward_embeds`] of a collated batch without a cache (training): `mask` is the
    /// batch's block mask and `prefix` its spans, when collation found them. With
    /// `model.attention = "prefix"` and a build that has the shim, attention then runs from the
    /// spans (docs/ATTENTION.md) and the mask is not read; otherwise it runs the mask.
    pub fn forward_batch(&self, x_BLD: &Tensor, mask: &Tensor, prefix: Option<&PrefixLayout>) -> Result<Tensor> {
        self.run(x_BLD, Some(mask), prefix, None, None)
    }

    /// A prefill: `x_BLD` (a collated batch's embeddings) into the empty `cache`, with the
    /// batch's block mask and its spans when collation found them. With spans and a kernel for
    /// them (`model.attention`, as in training) the chunk attends through that kernel over its
    /// own keys, which are all the cache holds, and the mask is not read; otherwise through the
    /// mask. Keys and values go into the cache either way.
    /// `PWM_PREFILL_SPANS=0` always takes the mask (the benchmarks' A/B).
    pub fn prefill_batch(&self, x_BLD: &Tensor, mask: &Tensor, prefix: Option<&PrefixLayout>, cache: &mut KvCache) -> Result<Tensor> {
        if cache.len() != 0 {
            bail!("prefill_batch: the KV cache already holds {} positions (reset it first)", cache.len());
        }
        let prefix = prefix.filter(|_| prefill_spans_enabled());
        self.run(x_BLD, Some(mask), prefix, None, Some(cache))
    }

    /// Whether [`Self::prefill_batch`] of a batch with spans attends through them here.
    pub fn prefills_through_spans(&self) -> bool {
        prefill_spans_enabled() && PrefixIndex::available(&self.cfg, self.kind(), self.embed_tokens.device())
    }

    fn run(&self, x_BLD: &Tensor, mask: Option<&Tensor>, prefix: Option<&PrefixLayout>, positions: Option<&Tensor>, mut cache: Option<&mut KvCache>) -> Result<Tensor> {
        let s = x_BLD.size();
        if s.len() != 3 || s[2] != self.cfg.hidden_size {
            bail!("forward_embeds: expected [B, L, {}] embeddings, got {s:?}", self.cfg.hidden_size);
        }
        let (b, l) = (s[0], s[1]);
        let offset = cache.as_ref().map_or(0, |c| c.len());
        if let Some(c) = cache.as_ref() {
            c.check_room(l)?;
            if c.batch() != b {
                bail!("forward_embeds: batch {b} but the KV cache was made for {}", c.batch());
            }
        }
        if offset + l > self.cfg.max_position_embeddings {
            bail!("sequence of {} positions exceeds model.max_position_embeddings = {}", offset + l, self.cfg.max_position_embeddings);
        }
        let lk = offset + l;
        let x = x_BLD.f_to_kind(self.kind())?;
        // Spans describe the whole key range only for a chunk that starts the sequence.
        let prefix = match offset {
            0 => PrefixIndex::for_model(&self.cfg, prefix, b, l, self.kind(), x.device())?,
            _ => None,
        };
        let mask = match (mask, cache.as_deref_mut()) {
            // The prefix path never reads the mask: skip its [B, 1, L, L] float copy.
            (Some(_), _) if prefix.is_some() => None,
            (Some(m), _) => Some(self.normalise_mask(m, b, l, lk)?),
            // A cached step without a mask is a causal chunk; SDPA's is_causal cannot express it
            // (it aligns the triangle top-left), so the mask is built explicitly.
            (None, Some(c)) => Some(c.prepare_chunk(l, ChunkAttention::Causal, None)?),
            (None, None) => None,
        };
        let positions = match positions {
            Some(p) => p.shallow_clone(),
            None => Tensor::f_arange_start(offset, offset + l, (Kind::Int64, x.device()))?,
        };
        let angles = rotary::angles(&positions, self.cfg.rotary_dim, self.cfg.rope_theta, x.kind())?;
        let h = self.blocks(&x, &angles, mask.as_ref(), prefix.as_ref(), cache.as_deref_mut())?;
        if let Some(c) = cache {
            c.advance(l)?;
        }
        Ok(h)
    }

    /// The decoder layers then the final LayerNorm over `x_BLD`. With the fused residual norm
    /// (`fused_ops::residual_norm_enabled`, fused kernels), each block's residual sum and the
    /// next LayerNorm run as one kernel where no gradient is recorded
    /// ([`DecoderLayer::forward_normed`]); otherwise each block normalises its own input.
    fn blocks(&self, x_BLD: &Tensor, angles: &RotaryAngles, mask: Option<&Tensor>, prefix: Option<&PrefixIndex>, mut cache: Option<&mut KvCache>) -> Result<Tensor> {
        let chained = self.cfg.fused_kernels && fused_ops::residual_norm_enabled() && fused_ops::fused_available(x_BLD.device()) && !self.layers.is_empty();
        // An optimizer step may still be writing later layers' weights beside this forward
        // (optim::pipeline): each layer waits for its own.
        param_gate::wait_stage(1)?;
        if !chained {
            let mut x = x_BLD.shallow_clone();
            for (i, layer) in self.layers.iter().enumerate() {
                param_gate::before_layer(i)?;
                x = layer.forward(&x, angles, mask, prefix, cache.as_deref_mut())?;
            }
            param_gate::join()?;
            return self.final_layernorm.forward(&x);
        }
        let (mut x, mut h) = (x_BLD.shallow_clone(), self.layers[0].input_norm().forward(x_BLD)?);
        for (i, layer) in self.layers.iter().enumerate() {
            param_gate::before_layer(i)?;
            let next_norm = self.layers.get(i + 1).map_or(&self.final_layernorm, DecoderLayer::input_norm);
            (x, h) = layer.forward_normed(&x, &h, next_norm, angles, mask, prefix, cache.as_deref_mut())?;
        }
        param_gate::join()?;
        Ok(h)
    }

    /// Appends one chunk (`x_BTD`) to `cache` with the chunk rows attending as `attn`
    /// (bidirectional for a whole image frame), recording `pad_BT`; returns `h_BTD`.
    pub fn forward_chunk(&self, x_BTD: &Tensor, cache: &mut KvCache, attn: ChunkAttention, pad_BT: Option<&Tensor>) -> Result<Tensor> {
        let mask = cache.prepare_chunk(x_BTD.size()[1], attn, pad_BT)?;
        self.forward_embeds(x_BTD, Some(&mask), None, Some(cache))
    }

    /// One fixed-shape step over `cache` (see [`crate::model::decode`]): the chunk `x_BTD` goes
    /// at the cache's device-side length and attends over the whole capacity as `attn`; the cache
    /// is not advanced (the caller commits with `cache.advance` once the step ran). Only device
    /// work is issued, so the step can be captured as a CUDA graph. Call
    /// `cache.sync_len_tensor()` before each run.
    pub fn forward_fixed(&self, x_BTD: &Tensor, cache: &mut KvCache, attn: ChunkAttention) -> Result<Tensor> {
        let (pos_T, mask) = cache.begin_fixed_step(x_BTD.size()[1], attn)?;
        let blocks = |cache: &mut KvCache| -> Result<Tensor> {
            let angles = rotary::angles(&pos_T, self.cfg.rotary_dim, self.cfg.rope_theta, self.kind())?;
            self.blocks(&x_BTD.f_to_kind(self.kind())?, &angles, Some(&mask), None, Some(cache))
        };
        let h = blocks(cache);
        cache.end_fixed_step();
        h
    }

    /// `h_BLD` → logits `[B, L, V]` (in the parameter dtype).
    pub fn lm_head(&self, h_BLD: &Tensor) -> Result<Tensor> {
        self.lm_head.forward(h_BLD)
    }

    /// Logits of vocabulary ids `lo .. lo + n` only, `[B, L, n]`: the head's rows are a contiguous
    /// slice, so decoding reads just the part of the head it samples from.
    pub fn lm_head_columns(&self, h_BLD: &Tensor, lo: i64, n: i64) -> Result<Tensor> {
        let w = self.lm_head.weight.f_narrow(0, lo, n)?;
        let b = self.lm_head.bias.f_narrow(0, lo, n)?;
        Ok(h_BLD.f_linear(&w, Some(&b))?)
    }

    /// The greedy choice among vocabulary ids `lo .. lo + n` for hidden states `h_BLD`:
    /// `lo + argmax` of [`Self::lm_head_columns`], int64 `[B, L]`. One row a sample (a text
    /// token) on CUDA in bf16 runs the greedy-head kernel, which never writes the logits
    /// (`runtime::greedy_head`).
    pub fn greedy_ids(&self, h_BLD: &Tensor, lo: i64, n: i64) -> Result<Tensor> {
        let s = h_BLD.size();
        if s.len() == 3 && s[1] == 1 {
            let (h_BD, w) = (h_BLD.f_select(1, 0)?, self.lm_head.weight.f_narrow(0, lo, n)?);
            if greedy_head::supported(&h_BD, &w) {
                return Ok(greedy_head::next_ids(&h_BD, &w, &self.lm_head.bias.f_narrow(0, lo, n)?, lo)?.f_unsqueeze(1)?);
            }
        }
        Ok(self.lm_head_columns(h_BLD, lo, n)?.f_argmax(2, false)?.f_add_scalar(lo)?)
    }

    /// ids → logits with an optional mask (see [`Self::forward_embeds`]); no cache.
    pub fn forward(&self, ids_BL: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let x = self.embed(ids_BL)?;
        let h = self.forward_embeds(&x, mask, None, None)?;
        self.lm_head(&h)
    }

    /// Checks a user mask's shape and converts it to an additive mask in the activation dtype.
    fn normalise_mask(&self, m: &Tensor, b: i64, l: i64, lk: i64) -> Result<Tensor> {
        let s = m.size();
        let ok = s.len() == 4 && (s[0] == b || s[0] == 1) && s[1] == 1 && s[2] == l && s[3] == lk;
        if !ok {
            bail!("attention mask must be [{b} or 1, 1, {l}, {lk}], got {s:?}");
        }
        let m = m.f_to_device(self.embed_tokens.device())?;
        match m.kind() {
            Kind::Bool => additive_mask(&m, self.kind()),
            // Clamp first: fp32's most negative value would round to -inf in bf16/fp16.
            Kind::Float | Kind::Double | Kind::BFloat16 | Kind::Half => {
                Ok(m.f_clamp_min(masked_value(self.kind())?)?.f_to_kind(self.kind())?)
            }
            k => bail!("attention mask must be bool or float, got {k:?}"),
        }
    }
}

/// Replaces the rows of `x_BLD` at positions `pos_BN` (int64, per sample) with `values_BND`,
/// out of place so gradients reach both `x` and `values` (command / ego slots, action queries).
pub fn replace_positions(x_BLD: &Tensor, pos_BN: &Tensor, values_BND: &Tensor) -> Result<Tensor> {
    let (xs, ps, vs) = (x_BLD.size(), pos_BN.size(), values_BND.size());
    if xs.len() != 3 || ps.len() != 2 || vs != [ps[0], ps[1], xs[2]] || ps[0] != xs[0] {
        bail!("replace_positions: x {xs:?}, positions {ps:?} and values {vs:?} do not fit ([B,L,D], [B,N], [B,N,D])");
    }
    let idx_BND = pos_BN.f_unsqueeze(-1)?.f_expand([ps[0], ps[1], xs[2]], false)?;
    Ok(x_BLD.f_scatter(1, &idx_BND, &values_BND.f_to_kind(x_BLD.kind())?)?)
}

/// Reads the rows of `h_BLD` at positions `pos_BN` (int64) → `[B, N, D]` (e.g. the action head's
/// inputs at the action-query positions).
pub fn gather_positions(h_BLD: &Tensor, pos_BN: &Tensor) -> Result<Tensor> {
    let (hs, ps) = (h_BLD.size(), pos_BN.size());
    if hs.len() != 3 || ps.len() != 2 || ps[0] != hs[0] {
        bail!("gather_positions: h {hs:?} and positions {ps:?} do not fit ([B,L,D], [B,N])");
    }
    let idx_BND = pos_BN.f_unsqueeze(-1)?.f_expand([ps[0], ps[1], hs[2]], false)?;
    Ok(h_BLD.f_gather(1, &idx_BND, false)?)
}

/// The `PWM_PREFILL_SPANS` switch (default on) of [`Phi::prefill_batch`].
fn prefill_spans_enabled() -> bool {
    crate::runtime::env_switch("PWM_PREFILL_SPANS", true)
}
