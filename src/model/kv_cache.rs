//! Preallocated key/value cache for incremental decoding (docs/MODEL.md §7: text token by token, then
//! each future frame of 30 tokens in ONE step).
//!
//! Keys and values of every layer live in buffers of `max_len` positions allocated once; a forward
//! step appends a chunk of T tokens at positions `len .. len + T` and attends over `0 .. len + T`.
//! The cache also remembers which cached positions were `[PAD]`, so later chunks keep those columns
//! hidden. Masks for chunks come from the one mask rule in [`crate::sequence::mask`].
//!
//! Use it under `tch::no_grad`: appending copies into the buffers in place.
//!
//! Fixed-shape steps (for CUDA graphs, see [`crate::model::decode`]) use the cache differently:
//! the filled length is also kept as a device tensor, the chunk is written at device-side
//! positions, and attention reads the whole capacity with the unfilled columns masked, so the
//! shapes and buffer addresses of a step never change.
//!
//! Legend: B batch, H heads, M max_len, Dh head dim, T chunk length, K = len + T key columns.

use crate::model::config::PhiConfig;
use crate::sequence::mask::{additive_mask, visibility_mask, visibility_mask_at};
use anyhow::{bail, Context, Result};
use tch::{Device, Kind, Tensor};

/// How the rows of a chunk appended to the cache attend to each other.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkAttention {
    /// Each row sees the cache and the rows before it (text, action tokens).
    Causal,
    /// Each row sees the cache and the whole chunk (an image frame fed in one step).
    Bidirectional,
}

/// Per-layer key/value buffers plus the filled length.
#[derive(Debug)]
pub struct KvCache {
    k_BHMDh: Vec<Tensor>,
    v_BHMDh: Vec<Tensor>,
    key_pad_BM: Tensor,
    /// `len` as an int64 scalar on the device, for fixed-shape steps ([`Self::sync_len_tensor`]).
    len_t: Tensor,
    /// Set during a fixed-shape step: the positions `[T]` the chunk is written at, and the
    /// first column no row of the chunk sees (`len_t + T`, an int64 scalar on the device).
    fixed_step: Option<(Tensor, Tensor)>,
    len: i64,
    max_len: i64,
    batch: i64,
    kind: Kind,
}

impl KvCache {
    /// Allocates buffers for `batch` sequences of up to `max_len` tokens, in `kind` on `device`
    /// (use the model's parameter kind).
    pub fn new(cfg: &PhiConfig, batch: i64, max_len: i64, kind: Kind, device: Device) -> Result<Self> {
        if batch <= 0 || max_len <= 0 {
            bail!("KvCache: batch ({batch}) and max_len ({max_len}) must be > 0");
        }
        if max_len > cfg.max_position_embeddings {
            bail!("KvCache: max_len {max_len} exceeds model.max_position_embeddings = {}", cfg.max_position_embeddings);
        }
        let shape = [batch, cfg.num_heads, max_len, cfg.head_dim()];
        let mut k = Vec::with_capacity(cfg.num_layers as usize);
        let mut v = Vec::with_capacity(cfg.num_layers as usize);
        for layer in 0..cfg.num_layers {
            k.push(Tensor::f_zeros(shape, (kind, device)).with_context(|| format!("allocating KV cache layer {layer}"))?);
            v.push(Tensor::f_zeros(shape, (kind, device))?);
        }
        let key_pad_BM = Tensor::f_zeros([batch, max_len], (Kind::Bool, device))?;
        let len_t = Tensor::f_zeros([], (Kind::Int64, device))?;
        Ok(Self { k_BHMDh: k, v_BHMDh: v, key_pad_BM, len_t, fixed_step: None, len: 0, max_len, batch, kind })
    }

    /// Number of cached positions.
    pub fn len(&self) -> i64 {
        self.len
    }
    /// True when nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Capacity in positions.
    pub fn max_len(&self) -> i64 {
        self.max_len
    }
    /// Batch size the buffers were made for.
    pub fn batch(&self) -> i64 {
        self.batch
    }
    /// Forgets everything (buffers are reused; pad flags are cleared, since a prefill through
    /// `forward_embeds` with its own mask does not record them).
    pub fn reset(&mut self) -> Result<()> {
        self.len = 0;
        let _ = self.key_pad_BM.f_fill_(0)?;
        Ok(())
    }
    /// Drops cached positions beyond `len` (e.g. to re-run a step).
    pub fn truncate(&mut self, len: i64) -> Result<()> {
        if len < 0 || len > self.len {
            bail!("KvCache::truncate({len}) outside 0..={}", self.len);
        }
        self.len = len;
        Ok(())
    }

    /// Records the pad flags of the next `t` positions and returns the additive mask
    /// `[B, 1, t, len + t]` (in the cache's kind) for a chunk attending as `attn`.
    /// `pad_BT`: optional bool `[B, t]`, true where the new token is `[PAD]`.
    pub fn prepare_chunk(&mut self, t: i64, attn: ChunkAttention, pad_BT: Option<&Tensor>) -> Result<Tensor> {
        self.check_room(t)?;
        let dev = self.key_pad_BM.device();
        let mut slot = self.key_pad_BM.f_narrow(1, self.len, t)?;
        match pad_BT {
            Some(p) => {
                if p.size() != [self.batch, t] {
                    bail!("KvCache: chunk pad flags must be [{}, {t}], got {:?}", self.batch, p.size());
                }
                slot.f_copy_(&p.f_to_kind(Kind::Bool)?.f_to_device(dev)?)?;
            }
            None => {
                let _ = slot.f_fill_(0)?;
            }
        }
        let k = self.len + t;
        let horizon_T = match attn {
            ChunkAttention::Causal => Tensor::f_arange_start(self.len + 1, k + 1, (Kind::Int64, dev))?,
            ChunkAttention::Bidirectional => Tensor::f_full([t], k, (Kind::Int64, dev))?,
        };
        let horizon_BT = horizon_T.f_unsqueeze(0)?.f_expand([self.batch, t], false)?;
        let mask = visibility_mask(&horizon_BT, &self.key_pad_BM.f_narrow(1, 0, k)?, self.len)?;
        additive_mask(&mask, self.kind)
    }

    /// Errors when `t` more positions do not fit.
    pub fn check_room(&self, t: i64) -> Result<()> {
        if t <= 0 || self.len + t > self.max_len {
            bail!("KvCache: cannot append {t} positions to {} cached (capacity {})", self.len, self.max_len);
        }
        Ok(())
    }

    /// Writes the chunk's keys/values of `layer` at `len .. len + T` and returns views of all
    /// `len + T` cached keys and values. Called by attention; [`Self::advance`] commits the chunk.
    /// During a fixed-shape step the chunk goes to the step's device-side positions instead, and
    /// the whole buffers (all `max_len` columns) come back.
    pub fn append(&mut self, layer: usize, k_BHTDh: &Tensor, v_BHTDh: &Tensor) -> Result<(Tensor, Tensor)> {
        if let Some((pos_T, _)) = &self.fixed_step {
            let kb = self.k_BHMDh.get_mut(layer).with_context(|| format!("KvCache has no layer {layer}"))?;
            let _ = kb.f_index_copy_(2, pos_T, k_BHTDh)?;
            let vb = &mut self.v_BHMDh[layer];
            let _ = vb.f_index_copy_(2, pos_T, v_BHTDh)?;
            return Ok((self.k_BHMDh[layer].shallow_clone(), self.v_BHMDh[layer].shallow_clone()));
        }
        let t = k_BHTDh.size()[2];
        self.check_room(t)?;
        let kb = self.k_BHMDh.get_mut(layer).with_context(|| format!("KvCache has no layer {layer}"))?;
        kb.f_narrow(2, self.len, t)?.f_copy_(k_BHTDh)?;
        let keys = kb.f_narrow(2, 0, self.len + t)?;
        let vb = &mut self.v_BHMDh[layer];
        vb.f_narrow(2, self.len, t)?.f_copy_(v_BHTDh)?;
        let values = vb.f_narrow(2, 0, self.len + t)?;
        Ok((keys, values))
    }

    /// Commits `t` appended positions (after every layer has appended them).
    pub fn advance(&mut self, t: i64) -> Result<()> {
        self.check_room(t)?;
        self.len += t;
        Ok(())
    }

    /// Copies the host-side length into the device scalar that fixed-shape steps read (one
    /// tiny kernel, issued before each step outside any graph).
    pub fn sync_len_tensor(&mut self) -> Result<()> {
        let _ = self.len_t.f_fill_(self.len)?;
        Ok(())
    }

    /// Starts a fixed-shape step of `t` rows attending as `attn`: the chunk's positions
    /// `len_t + 0..t` (device), its pad flags cleared, and the additive mask `[B, 1, t, max_len]`
    /// over the whole capacity. Until [`Self::end_fixed_step`], `append` writes at those positions.
    /// Issues only device work (capturable); the host length is not read.
    pub fn begin_fixed_step(&mut self, t: i64, attn: ChunkAttention) -> Result<(Tensor, Tensor)> {
        let dev = self.key_pad_BM.device();
        let pos_T = Tensor::f_arange(t, (Kind::Int64, dev))?.f_add(&self.len_t)?;
        let _ = self.key_pad_BM.f_index_fill_(1, &pos_T, 0)?;
        let horizon_T = match attn {
            ChunkAttention::Causal => pos_T.f_add_scalar(1)?,
            ChunkAttention::Bidirectional => Tensor::f_full([t], t, (Kind::Int64, dev))?.f_add(&self.len_t)?,
        };
        let horizon_BT = horizon_T.f_unsqueeze(0)?.f_expand([self.batch, t], false)?;
        let mask = visibility_mask_at(&horizon_BT, &self.key_pad_BM, &pos_T)?;
        let end = self.len_t.f_add_scalar(t)?;
        self.fixed_step = Some((pos_T.shallow_clone(), end));
        Ok((pos_T, additive_mask(&mask, self.kind)?))
    }

    /// During a fixed-shape step, the first key column no row of the chunk sees (an int64
    /// scalar on the device; the step's mask hides it and every column after it).
    pub fn fixed_step_end(&self) -> Option<&Tensor> {
        self.fixed_step.as_ref().map(|(_, end)| end)
    }

    /// During a fixed-shape step: the chunk's positions `[T]` and layer `layer`'s whole key and
    /// value buffers `[B, H, M, Dh]`, for a kernel that writes the chunk into them itself
    /// (`runtime::fused_ops::qkv_decode`, in place of [`Self::append`]).
    pub fn fixed_step_slots(&self, layer: usize) -> Option<(Tensor, Tensor, Tensor)> {
        let (pos_T, _) = self.fixed_step.as_ref()?;
        Some((pos_T.shallow_clone(), self.k_BHMDh.get(layer)?.shallow_clone(), self.v_BHMDh.get(layer)?.shallow_clone()))
    }

    /// Ends a fixed-shape step (the caller commits it with [`Self::advance`]).
    pub fn end_fixed_step(&mut self) {
        self.fixed_step = None;
    }
}
