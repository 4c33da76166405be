//! One Phi decoder block: a single shared pre-LayerNorm feeding attention and the MLP in
//! parallel, `x = x + attn(ln(x)) + mlp(ln(x))` (docs/MODEL.md §1). On CUDA with
//! `model.fused_kernels`, the three-way sum is one kernel (`runtime::fused_ops::add3`).
//!
//! Legend: B batch, L tokens, D hidden, F MLP width.

use crate::model::attention::Attention;
use crate::model::config::PhiConfig;
use crate::model::kv_cache::KvCache;
use crate::model::layers::{LayerNorm, Linear};
use crate::model::prefix::PrefixIndex;
use crate::model::rotary::RotaryAngles;
use crate::runtime::fused_ops;
use anyhow::{Context, Result};
use tch::{nn, Tensor};

/// fc1 (D→F) → GELU (tanh approximation, HF `gelu_new`) → fc2 (F→D), both with bias.
#[derive(Debug)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    /// Creates `p.fc1` and `p.fc2`.
    pub fn new(p: &nn::Path, cfg: &PhiConfig) -> Result<Self> {
        Ok(Self {
            fc1: Linear::new(&(p / "fc1"), cfg.hidden_size, cfg.intermediate_size, cfg.initializer_range)?,
            fc2: Linear::new(&(p / "fc2"), cfg.intermediate_size, cfg.hidden_size, cfg.initializer_range)?,
        })
    }

    /// `h_BLD` → `[B, L, D]`.
    pub fn forward(&self, h_BLD: &Tensor) -> Result<Tensor> {
        let a_BLF = self.fc1.forward(h_BLD)?.f_gelu("tanh")?;
        self.fc2.forward(&a_BLF)
    }
}

/// HF `model.layers.{i}`: `input_layernorm`, `self_attn`, `mlp`.
#[derive(Debug)]
pub struct DecoderLayer {
    input_layernorm: LayerNorm,
    self_attn: Attention,
    mlp: Mlp,
    index: usize,
    /// `model.fused_kernels`: the residual sum in one kernel where the device has it.
    fused: bool,
}

impl DecoderLayer {
    /// Creates the variables of layer `index` under `p` (= `model.layers.{index}`).
    pub fn new(p: &nn::Path, cfg: &PhiConfig, index: usize) -> Result<Self> {
        Ok(Self {
            input_layernorm: LayerNorm::new(&(p / "input_layernorm"), cfg.hidden_size, cfg.layer_norm_eps)?,
            self_attn: Attention::new(&(p / "self_attn"), cfg, index)?,
            mlp: Mlp::new(&(p / "mlp"), cfg)?,
            index,
            fused: cfg.fused_kernels,
        })
    }

    /// Packs the attention's q/k/v projections for inference ([`Attention::pack_qkv`]).
    pub fn pack_qkv(&self) -> Result<()> {
        self.self_attn.pack_qkv()
    }

    /// Whether the attention's q/k/v projections run as one GEMM ([`Attention::packed_qkv`]).
    pub fn qkv_packed(&self) -> bool {
        self.self_attn.packed_qkv().is_some()
    }

    /// Applies the block to the residual stream `x_BLD`.
    pub fn forward(&self, x_BLD: &Tensor, angles: &RotaryAngles, mask: Option<&Tensor>, prefix: Option<&PrefixIndex>, cache: Option<&mut KvCache>) -> Result<Tensor> {
        let run = || -> Result<Tensor> {
            let h_BLD = self.input_layernorm.forward(x_BLD)?;
            let attn_BLD = self.self_attn.forward(&h_BLD, angles, mask, prefix, cache)?;
            let mlp_BLD = self.mlp.forward(&h_BLD)?;
            if self.fused && fused_ops::add3_supported(&attn_BLD, &mlp_BLD, x_BLD) {
                // One kernel, summed in fp32 and rounded once (the same result in fp32).
                return fused_ops::add3(&attn_BLD, &mlp_BLD, x_BLD);
            }
            // Same summation order as transformers: attn + mlp + residual.
            Ok(attn_BLD.f_add(&mlp_BLD)?.f_add(x_BLD)?)
        };
        run().with_context(|| format!("decoder layer {}", self.index))
    }
}
