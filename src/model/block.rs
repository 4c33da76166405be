//! One Phi decoder block: a single shared pre-LayerNorm feeding attention and the MLP in
//! parallel, `x = x + attn(ln(x)) + mlp(ln(x))` (docs/MODEL.md §1). On CUDA with
//! `model.fused_kernels`, the three-way sum is one kernel (`runtime::fused_ops::add3`).
//!
//! An inference model packs the four projections of the normalised input (q, k, v and fc1)
//! into one buffer ([`DecoderLayer::pack_for_inference`], `model::packing`), and the layer runs
//! them as one `[3D + F, D]` GEMM while no gradient is recorded; `PWM_PACK_MLP=0` keeps fc1 a
//! GEMM of its own (the A/B switch of the benchmarks). At inference the residual sum can also
//! carry the next block's LayerNorm in the same kernel ([`DecoderLayer::forward_normed`],
//! on unless `PWM_RESIDUAL_NORM=0`; `Phi::blocks` chains the layers that way).
//!
//! Legend: B batch, L tokens, D hidden, F MLP width.

use crate::model::attention::{Attention, Projection};
use crate::model::config::PhiConfig;
use crate::model::kv_cache::KvCache;
use crate::model::layers::{LayerNorm, Linear};
use crate::model::packing;
use crate::model::prefix::PrefixIndex;
use crate::model::rotary::RotaryAngles;
use crate::runtime::fused_ops;
use anyhow::{Context, Result};
use tch::{nn, Tensor};

/// Whether packed layers run fc1 in their q|k|v GEMM (`PWM_PACK_MLP` not `0`; module docs).
pub fn mlp_packing_enabled() -> bool {
    crate::runtime::env_switch("PWM_PACK_MLP", true)
}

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
        self.from_fc1_output(&self.fc1.forward(h_BLD)?)
    }

    /// GELU then fc2 of fc1's output `a_BLF` (a view of a packed GEMM's columns, or
    /// [`Self::forward`]'s own).
    pub fn from_fc1_output(&self, a_BLF: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&a_BLF.f_gelu("tanh")?)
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

    /// The linear layers that read the normalised input, in packing order: q, k, v, fc1.
    fn input_linears(&self) -> [&Linear; 4] {
        let [q, k, v] = self.self_attn.input_projections();
        [q, k, v, &self.mlp.fc1]
    }

    /// Re-points the q, k, v and fc1 variables into one weight and one bias buffer (values
    /// unchanged), for inference; refuses variables inside a larger buffer (`model::packing`).
    pub fn pack_for_inference(&self) -> Result<()> {
        let lins = self.input_linears();
        let owner = format!("decoder layer {}", self.index);
        packing::stack_in_one_buffer(&lins.map(|l| &l.weight), &["q_proj.weight", "k_proj.weight", "v_proj.weight", "fc1.weight"], &owner)?;
        packing::stack_in_one_buffer(&lins.map(|l| &l.bias), &["q_proj.bias", "k_proj.bias", "v_proj.bias", "fc1.bias"], &owner)
    }

    /// Whether the attention's q/k/v projections run as one GEMM ([`Attention::packed_qkv`]).
    pub fn qkv_packed(&self) -> bool {
        self.self_attn.packed_qkv().is_some()
    }

    /// The packed `[3D + F, D]` weight and `[3D + F]` bias of q|k|v|fc1, where the variables lie
    /// that way ([`Self::pack_for_inference`]).
    pub fn packed_inputs(&self) -> Option<(Tensor, Tensor)> {
        packing::stacked_linears(&self.input_linears())
    }

    /// [`Self::packed_inputs`] where it runs: no gradient recorded (`packing::for_inference`)
    /// and `PWM_PACK_MLP` not `0`.
    fn packed_inputs_for_inference(&self) -> Option<(Tensor, Tensor)> {
        mlp_packing_enabled().then(|| packing::for_inference(&self.input_linears())).flatten()
    }

    /// Whether a forward now (in the current grad mode) runs q|k|v|fc1 as one GEMM, and whether
    /// it runs q|k|v as one GEMM (either way): what benchmarks report, rather than how the
    /// variables lie.
    pub fn runs_packed_gemms(&self) -> (bool, bool) {
        let inputs = self.packed_inputs_for_inference().is_some();
        (inputs || packing::for_inference(&self.self_attn.input_projections()).is_some(), inputs)
    }

    /// Applies the block to the residual stream `x_BLD`.
    pub fn forward(&self, x_BLD: &Tensor, angles: &RotaryAngles, mask: Option<&Tensor>, prefix: Option<&PrefixIndex>, cache: Option<&mut KvCache>) -> Result<Tensor> {
        let run = || -> Result<Tensor> {
            let h_BLD = self.input_layernorm.forward(x_BLD)?;
            let (attn_BLD, mlp_BLD) = self.branches(&h_BLD, angles, mask, prefix, cache)?;
            self.residual_sum(&attn_BLD, &mlp_BLD, x_BLD)
        };
        run().with_context(|| format!("decoder layer {}", self.index))
    }

    /// [`Self::forward`] given `h_BLD` = this block's LayerNorm of `x_BLD` (the previous block
    /// computed it), returning the new residual stream and `next_norm` of it: with the fused
    /// kernels at inference (unless `PWM_RESIDUAL_NORM=0`), the sum and the norm are one kernel
    /// (`fused_ops::add3_layer_norm`).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_normed(&self, x_BLD: &Tensor, h_BLD: &Tensor, next_norm: &LayerNorm, angles: &RotaryAngles, mask: Option<&Tensor>, prefix: Option<&PrefixIndex>, cache: Option<&mut KvCache>) -> Result<(Tensor, Tensor)> {
        let run = || -> Result<(Tensor, Tensor)> {
            let (attn_BLD, mlp_BLD) = self.branches(h_BLD, angles, mask, prefix, cache)?;
            if self.fused && fused_ops::residual_norm_enabled() && fused_ops::add3_layer_norm_supported(&attn_BLD, &mlp_BLD, x_BLD, &next_norm.weight) {
                return fused_ops::add3_layer_norm(&attn_BLD, &mlp_BLD, x_BLD, &next_norm.weight, &next_norm.bias, next_norm.eps());
            }
            let x_next = self.residual_sum(&attn_BLD, &mlp_BLD, x_BLD)?;
            let h_next = next_norm.forward(&x_next)?;
            Ok((x_next, h_next))
        };
        run().with_context(|| format!("decoder layer {}", self.index))
    }

    /// The block's LayerNorm (what [`Self::forward_normed`] expects as `h`).
    pub fn input_norm(&self) -> &LayerNorm {
        &self.input_layernorm
    }

    /// The attention and MLP branches of the normalised input `h_BLD`.
    fn branches(&self, h_BLD: &Tensor, angles: &RotaryAngles, mask: Option<&Tensor>, prefix: Option<&PrefixIndex>, cache: Option<&mut KvCache>) -> Result<(Tensor, Tensor)> {
        match self.packed_inputs_for_inference() {
            Some((w, b)) => {
                // q|k|v|fc1 in one GEMM; attention and the MLP read strided column views.
                let y = h_BLD.f_linear(&w, Some(&b))?;
                let qkv_width = 3 * h_BLD.size()[2];
                let qkv = y.f_narrow(2, 0, qkv_width)?;
                let a_BLF = y.f_narrow(2, qkv_width, y.size()[2] - qkv_width)?;
                Ok((self.self_attn.attend(Projection::Packed(qkv), angles, mask, prefix, cache)?, self.mlp.from_fc1_output(&a_BLF)?))
            }
            None => Ok((self.self_attn.forward(h_BLD, angles, mask, prefix, cache)?, self.mlp.forward(h_BLD)?)),
        }
    }

    /// `attn + mlp + x`.
    fn residual_sum(&self, attn_BLD: &Tensor, mlp_BLD: &Tensor, x_BLD: &Tensor) -> Result<Tensor> {
        if self.fused && fused_ops::add3_supported(attn_BLD, mlp_BLD, x_BLD) {
            // One kernel, summed in fp32 and rounded once (the same result in fp32).
            return fused_ops::add3(attn_BLD, mlp_BLD, x_BLD);
        }
        // Same summation order as transformers: attn + mlp + residual.
        Ok(attn_BLD.f_add(mlp_BLD)?.f_add(x_BLD)?)
    }
}
