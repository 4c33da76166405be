//! Building blocks of MAGVIT-v2 (taming-transformers layout, as in Show-o's `common_modules.py`)
//! and the context cross-attention of PWM's low-resolution branch.
//!
//! Key names equal the PyTorch module paths: a ResNet block has `norm1, conv1, norm2, conv2` and
//! `nin_shortcut` when its channel count changes; attention blocks have `norm, q, k, v, proj_out`;
//! the cross-attention adds `q_pos_emb` and `kv_pos_emb` (PWM's `CxAttnBlock`).
//!
//! Shape legend: B batch, T context frames, C channels, H/W query grid, H2/W2 context grid,
//! L = H·W query rows, M = T·H2·W2 key rows.
use anyhow::{bail, Context, Result};
use tch::nn;
use tch::Tensor;

use super::config::MagvitConfig;
use super::layers::{swish, Conv2d, GroupNorm};
use super::posemb::{sincos_table, PosEmbInit};

/// GroupNorm settings shared by every block of one network.
#[derive(Debug, Clone, Copy)]
pub struct NormSpec {
    /// Number of groups.
    pub groups: i64,
    /// Epsilon.
    pub eps: f64,
}

impl NormSpec {
    /// The norm of a MAGVIT config.
    pub fn of(cfg: &MagvitConfig) -> Self {
        Self { groups: cfg.norm_groups, eps: cfg.norm_eps }
    }

    fn build(&self, p: &nn::Path, channels: i64) -> Result<GroupNorm> {
        GroupNorm::new(p, self.groups, channels, self.eps)
    }
}

/// `x + conv2(drop(swish(norm2(conv1(swish(norm1(x))))))`, with a 1×1 `nin_shortcut` on `x` when
/// the channel count changes.
#[derive(Debug)]
pub struct ResnetBlock {
    norm1: GroupNorm,
    conv1: Conv2d,
    norm2: GroupNorm,
    conv2: Conv2d,
    nin_shortcut: Option<Conv2d>,
    dropout: f64,
}

impl ResnetBlock {
    /// A block `c_in → c_out` under `p`.
    pub fn new(p: &nn::Path, c_in: i64, c_out: i64, norm: NormSpec, dropout: f64) -> Result<Self> {
        Ok(Self {
            norm1: norm.build(&p.sub("norm1"), c_in)?,
            conv1: Conv2d::new(&p.sub("conv1"), c_in, c_out, 3, 1, 1, true)?,
            norm2: norm.build(&p.sub("norm2"), c_out)?,
            conv2: Conv2d::new(&p.sub("conv2"), c_out, c_out, 3, 1, 1, true)?,
            nin_shortcut: if c_in != c_out { Some(Conv2d::new(&p.sub("nin_shortcut"), c_in, c_out, 1, 1, 0, true)?) } else { None },
            dropout,
        })
    }

    /// `x_BCHW` → `[B, c_out, H, W]`.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = self.conv1.forward(&swish(&self.norm1.forward(x)?)?)?;
        let h = swish(&self.norm2.forward(&h)?)?;
        let h = if self.dropout > 0.0 { h.f_dropout(self.dropout, train)? } else { h };
        let h = self.conv2.forward(&h)?;
        let skip = match &self.nin_shortcut {
            Some(c) => c.forward(x)?,
            None => x.shallow_clone(),
        };
        Ok(skip.f_add(&h)?)
    }
}

/// Stride-2 downsample: zero pad (left 0, right 1, top 0, bottom 1), then a 3×3 conv, stride 2.
#[derive(Debug)]
pub struct Downsample {
    conv: Conv2d,
}

impl Downsample {
    /// Keeps the channel count `c`.
    pub fn new(p: &nn::Path, c: i64) -> Result<Self> {
        Ok(Self { conv: Conv2d::new(&p.sub("conv"), c, c, 3, 2, 0, true)? })
    }

    /// `[B, C, H, W]` → `[B, C, H/2, W/2]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv.forward(&x.f_constant_pad_nd([0, 1, 0, 1])?)
    }
}

/// Nearest-neighbour ×2 upsample, then a 3×3 conv.
#[derive(Debug)]
pub struct Upsample {
    conv: Conv2d,
}

impl Upsample {
    /// Keeps the channel count `c`.
    pub fn new(p: &nn::Path, c: i64) -> Result<Self> {
        Ok(Self { conv: Conv2d::new(&p.sub("conv"), c, c, 3, 1, 1, true)? })
    }

    /// `[B, C, H, W]` → `[B, C, 2H, 2W]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (h, w) = match x.size()[..] {
            [_, _, h, w] => (h, w),
            ref s => bail!("upsample expects [B, C, H, W], got {s:?}"),
        };
        self.conv.forward(&x.f_upsample_nearest2d([2 * h, 2 * w], 2.0, 2.0)?)
    }
}

/// `[B, C, L]`-shaped projection of a 1×1 conv output, transposed to rows `[B, L, C]`.
fn rows(x_BCHW: &Tensor) -> Result<Tensor> {
    Ok(x_BCHW.f_flatten(2, -1)?.f_transpose(1, 2)?)
}

/// Single-head attention of rows: softmax(q kᵀ/√C) v, `[B, L, C]` × `[B, M, C]` → `[B, L, C]`.
/// Runs through libtorch's fused kernel (flash / memory-efficient on GPU, exact math on CPU).
fn attend(q_BLC: &Tensor, k_BMC: &Tensor, v_BMC: &Tensor) -> Result<Tensor> {
    let out = Tensor::f_scaled_dot_product_attention(
        &q_BLC.f_unsqueeze(1)?,
        &k_BMC.f_unsqueeze(1)?,
        &v_BMC.f_unsqueeze(1)?,
        None::<Tensor>,
        0.0,
        false,
        None,
        false,
    )
    .context("attention")?;
    Ok(out.f_squeeze_dim(1)?)
}

/// Spatial self-attention block: `x + proj_out(attn(q, k, v of norm(x)))`.
#[derive(Debug)]
pub struct AttnBlock {
    norm: GroupNorm,
    q: Conv2d,
    k: Conv2d,
    v: Conv2d,
    proj_out: Conv2d,
}

impl AttnBlock {
    /// Over `c` channels.
    pub fn new(p: &nn::Path, c: i64, norm: NormSpec) -> Result<Self> {
        Ok(Self {
            norm: norm.build(&p.sub("norm"), c)?,
            q: Conv2d::new(&p.sub("q"), c, c, 1, 1, 0, true)?,
            k: Conv2d::new(&p.sub("k"), c, c, 1, 1, 0, true)?,
            v: Conv2d::new(&p.sub("v"), c, c, 1, 1, 0, true)?,
            proj_out: Conv2d::new(&p.sub("proj_out"), c, c, 1, 1, 0, true)?,
        })
    }

    /// `x_BCHW` → same shape.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let size = x.size();
        let h = self.norm.forward(x)?;
        let q = rows(&self.q.forward(&h)?)?;
        let k = rows(&self.k.forward(&h)?)?;
        let v = rows(&self.v.forward(&h)?)?;
        let o_BLC = attend(&q, &k, &v)?;
        let o = o_BLC.f_transpose(1, 2)?.f_reshape(&size)?;
        Ok(x.f_add(&self.proj_out.forward(&o)?)?)
    }
}

/// Sizes and initialisation of one cross-attention block.
#[derive(Debug, Clone, Copy)]
pub struct CrossAttnSpec {
    /// Channels of queries and context.
    pub channels: i64,
    /// Query grid `[H, W]`.
    pub query_grid: [i64; 2],
    /// Context grid `[H2, W2]` of each frame.
    pub context_grid: [i64; 2],
    /// Context frames T.
    pub frames: i64,
    /// Initial position embeddings.
    pub pos_init: PosEmbInit,
    /// Aligned-position score of the `sincos` initialisation.
    pub pos_peak_logit: f64,
}

/// Cross-attention of a query grid to T context frames (PWM's `CxAttnBlock`): one GroupNorm shared
/// by queries and every context frame, context frames concatenated along the rows (frame-major,
/// then row, then column), 1×1 convs for q/k/v/out, learned position embeddings added to q
/// (`[H·W, C]`) and k (`[T·H2·W2, C]`), single head, residual.
#[derive(Debug)]
pub struct CrossAttnBlock {
    norm: GroupNorm,
    q: Conv2d,
    k: Conv2d,
    v: Conv2d,
    proj_out: Conv2d,
    q_pos_emb: Tensor,
    kv_pos_emb: Tensor,
    query_grid: [i64; 2],
    context_grid: [i64; 2],
    frames: i64,
}

impl CrossAttnBlock {
    /// A block under `p`; position embeddings start as `spec.pos_init` says (`posemb.rs`).
    pub fn new(p: &nn::Path, norm: NormSpec, spec: CrossAttnSpec) -> Result<Self> {
        let CrossAttnSpec { channels: c, query_grid, context_grid, frames, .. } = spec;
        let l = query_grid[0] * query_grid[1];
        let m = frames * context_grid[0] * context_grid[1];
        let block = Self {
            norm: norm.build(&p.sub("norm"), c)?,
            q: Conv2d::new(&p.sub("q"), c, c, 1, 1, 0, true)?,
            k: Conv2d::new(&p.sub("k"), c, c, 1, 1, 0, true)?,
            v: Conv2d::new(&p.sub("v"), c, c, 1, 1, 0, true)?,
            proj_out: Conv2d::new(&p.sub("proj_out"), c, c, 1, 1, 0, true)?,
            q_pos_emb: p.f_zeros("q_pos_emb", &[l, c]).context("creating q_pos_emb")?,
            kv_pos_emb: p.f_zeros("kv_pos_emb", &[m, c]).context("creating kv_pos_emb")?,
            query_grid,
            context_grid,
            frames,
        };
        if spec.pos_init == PosEmbInit::Sincos {
            // The same frequencies for queries and keys, so aligned positions share a code.
            let side = query_grid.iter().chain(&context_grid).copied().max().unwrap_or(1);
            let q = sincos_table(query_grid, 1, c, side, spec.pos_peak_logit, p.device())?;
            let k = sincos_table(context_grid, frames, c, side, spec.pos_peak_logit, p.device())?;
            tch::no_grad(|| -> Result<()> {
                block.q_pos_emb.shallow_clone().f_copy_(&q)?;
                block.kv_pos_emb.shallow_clone().f_copy_(&k)?;
                Ok(())
            })
            .context("initialising cross-attention position embeddings")?;
        }
        Ok(block)
    }

    /// `x_BCHW` attends to `ctx_BTCHW`; returns `x`'s shape.
    pub fn forward(&self, x: &Tensor, ctx: &Tensor) -> Result<Tensor> {
        let (b, c) = match x.size()[..] {
            [b, c, h, w] if [h, w] == self.query_grid => (b, c),
            ref s => bail!("cross-attention query must be [B, C, {}, {}], got {s:?}", self.query_grid[0], self.query_grid[1]),
        };
        let [h2, w2] = self.context_grid;
        match ctx.size()[..] {
            [bb, t, cc, hh, ww] if bb == b && t == self.frames && cc == c && hh == h2 && ww == w2 => {}
            ref s => bail!("cross-attention context must be [{b}, {}, {c}, {h2}, {w2}], got {s:?}", self.frames),
        }
        let h = self.norm.forward(x)?;
        // Q_h may run in another dtype than Q_l (e.g. frozen fp32 next to bf16).
        let y = self.norm.forward(&ctx.f_flatten(0, 1)?.f_to_kind(x.kind())?)?; // [B·T, C, H2, W2]
        // [B, T, C, H2, W2] → [B, C, T·H2, W2]: one image whose rows are the frames stacked.
        let y = y.f_view([b, self.frames, c, h2, w2])?.f_permute([0, 2, 1, 3, 4])?.f_reshape([b, c, self.frames * h2, w2])?;
        let q_BLC = rows(&self.q.forward(&h)?)?.f_add(&self.q_pos_emb)?;
        let k_BMC = rows(&self.k.forward(&y)?)?.f_add(&self.kv_pos_emb)?;
        let v_BMC = rows(&self.v.forward(&y)?)?;
        let o_BLC = attend(&q_BLC, &k_BMC, &v_BMC)?;
        let o = o_BLC.f_transpose(1, 2)?.f_reshape(x.size())?;
        Ok(x.f_add(&self.proj_out.forward(&o)?)?)
    }
}

/// The self → cross → self attention triple PWM inserts into Q_l (`sf_att_blocks[i]`,
/// `cross_att_blocks[i]`, `post_sf_att_blocks[i]`).
#[derive(Debug)]
pub struct ContextAttention {
    pre: AttnBlock,
    cross: CrossAttnBlock,
    post: AttnBlock,
}

impl ContextAttention {
    /// Entry `i` of the three ModuleLists under `p` (an encoder or decoder path).
    pub fn new(p: &nn::Path, i: usize, norm: NormSpec, spec: CrossAttnSpec) -> Result<Self> {
        let c = spec.channels;
        Ok(Self {
            pre: AttnBlock::new(&p.sub("sf_att_blocks").sub(i), c, norm)?,
            cross: CrossAttnBlock::new(&p.sub("cross_att_blocks").sub(i), norm, spec)?,
            post: AttnBlock::new(&p.sub("post_sf_att_blocks").sub(i), c, norm)?,
        })
    }

    /// `x_BCHW` with context `ctx_BTCHW` → `x`'s shape.
    pub fn forward(&self, x: &Tensor, ctx: &Tensor) -> Result<Tensor> {
        let h = self.pre.forward(x)?;
        let h = self.cross.forward(&h, ctx)?;
        self.post.forward(&h)
    }
}

/// Mid block: ResNet, self-attention, ResNet (`mid.block_1`, `mid.attn_1`, `mid.block_2`).
#[derive(Debug)]
pub struct MidBlock {
    block_1: ResnetBlock,
    attn_1: AttnBlock,
    block_2: ResnetBlock,
}

impl MidBlock {
    /// Over `c` channels under `p` (= `.../mid`).
    pub fn new(p: &nn::Path, c: i64, norm: NormSpec, dropout: f64) -> Result<Self> {
        Ok(Self {
            block_1: ResnetBlock::new(&p.sub("block_1"), c, c, norm, dropout)?,
            attn_1: AttnBlock::new(&p.sub("attn_1"), c, norm)?,
            block_2: ResnetBlock::new(&p.sub("block_2"), c, c, norm, dropout)?,
        })
    }

    /// `x_BCHW` → same shape.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = self.block_1.forward(x, train)?;
        let h = self.attn_1.forward(&h)?;
        self.block_2.forward(&h, train)
    }
}
