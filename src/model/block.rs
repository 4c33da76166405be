//! One Phi decoder block: a single shared pre-LayerNorm feeding attention and the MLP in
//! parallel, `x = x + attn(ln(x)) + mlp(ln(x))` (docs/MODEL.md §1). On CUDA with
//! `model.fused_kernels`, the three-way sum is one kernel (`runtime::fused_ops::add3`).
//!
//! An inference model packs the four projections of the normalised input (q, k, v and fc1)
//! into one buffer ([`DecoderLayer::pack_for_inference`], `model::packing`), and the layer runs
//! them as one `[3D + F, D]` GEMM while no gradient is recorded; `PWM_PACK_MLP=0` keeps fc1 a
//! GEMM of its own (the A/B switch of the benchmarks). The two projections whose outputs are
//! summed, attention's `dense` and the MLP's `fc2`, go side by side as one `[D, D + F]` weight:
//! the heads' output and GELU(fc1) are written next to each other and one GEMM computes
//! `dense(o) + fc2(g)` less dense's bias, which the residual sum adds (`PWM_PACK_OUTPUT=0` keeps
//! two GEMMs); in a decode step the fused q/k/v kernel writes the GELU too (`PWM_DECODE_GELU=0`
//! leaves it a kernel of its own). Both packed GEMMs of a one- or two-row step (a text token)
//! run on the few-row GEMM kernel (`runtime::row_gemv`; `PWM_ROW_GEMV=0` keeps cuBLAS), and with
//! `PWM_ROW_MMA=1` those of 9 to 32 rows (a frame) on its tensor-core sibling (opt-in: slower
//! than cuBLAS so far). At inference the residual sum can also carry the next block's LayerNorm in the
//! same kernel ([`DecoderLayer::forward_normed`], on unless `PWM_RESIDUAL_NORM=0`; `Phi::blocks`
//! chains the layers that way).
//!
//! In training the same four projections run as one autograd node
//! (`runtime::linear_grad::shared_input`): four GEMMs forward, and a backward that sums their
//! input gradients inside the GEMMs forming them instead of autograd's three adds a block
//! (`PWM_SHARED_INPUT_GRAD=0` keeps four separate layers). The same node runs the rest of the
//! MLP, GELU and fc2, with the GELU and its derivative in the epilogues of cuBLASLt's GEMMs on
//! CUDA (`runtime::gelu_gemm`; `PWM_SHARED_INPUT_MLP=0` leaves GELU and fc2 outside the node,
//! `PWM_GELU_EPILOGUE=0` keeps them in it as kernels of their own).
//!
//! Legend: B batch, L tokens, D hidden, F MLP width.

use crate::model::attention::{Attention, HeadsInto, Projection};
use crate::model::config::PhiConfig;
use crate::model::kv_cache::KvCache;
use crate::model::layers::{LayerNorm, Linear};
use crate::model::packing;
use crate::model::prefix::PrefixIndex;
use crate::model::rotary::RotaryAngles;
use crate::runtime::{fused_ops, grad_mode_enabled, linear_grad, row_gemv};
use anyhow::{Context, Result};
use tch::{nn, Tensor};

/// Whether packed layers run fc1 in their q|k|v GEMM (`PWM_PACK_MLP` not `0`; module docs).
pub fn mlp_packing_enabled() -> bool {
    crate::runtime::env_switch("PWM_PACK_MLP", true)
}

/// Whether packed layers run dense and fc2 as one GEMM (`PWM_PACK_OUTPUT` not `0`; module docs).
pub fn output_packing_enabled() -> bool {
    crate::runtime::env_switch("PWM_PACK_OUTPUT", true)
}

/// Whether a packed layer's decode steps compute the MLP's GELU in the fused decode q/k/v
/// kernel (`PWM_DECODE_GELU` not `0`), saving its own launch.
pub fn decode_gelu_enabled() -> bool {
    crate::runtime::env_switch("PWM_DECODE_GELU", true)
}

/// Which packed GEMMs a layer's forward runs now (in the current grad mode): what benchmarks
/// report, rather than how the variables lie.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PackedGemms {
    /// q|k|v as one GEMM (alone or with fc1).
    pub qkv: bool,
    /// q|k|v|fc1 as one GEMM.
    pub inputs: bool,
    /// dense|fc2 as one GEMM.
    pub outputs: bool,
}

/// The MLP branch as the input projections leave it: fc1's output still to go through GELU and
/// fc2, or (the training node with the MLP inside) the branch's output itself.
enum MlpBranch {
    Fc1Output(Tensor),
    Output(Tensor),
}

/// What a block adds to its residual stream: two summands, each of the stream's shape or (a
/// bias) one row `[D]`.
struct Update {
    a_BLD: Tensor,
    b_BLD: Tensor,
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

    /// The linear layers whose outputs the residual stream sums, in packing order: dense, fc2.
    fn output_linears(&self) -> [&Linear; 2] {
        [self.self_attn.output_projection(), &self.mlp.fc2]
    }

    /// Re-points the q, k, v and fc1 variables into one weight and one bias buffer, and the
    /// dense and fc2 weights side by side into one `[D, D + F]` buffer (values unchanged), for
    /// inference; refuses variables inside a larger buffer (`model::packing`).
    pub fn pack_for_inference(&self) -> Result<()> {
        let lins = self.input_linears();
        let owner = format!("decoder layer {}", self.index);
        packing::stack_in_one_buffer(&lins.map(|l| &l.weight), &["q_proj.weight", "k_proj.weight", "v_proj.weight", "fc1.weight"], &owner)?;
        packing::stack_in_one_buffer(&lins.map(|l| &l.bias), &["q_proj.bias", "k_proj.bias", "v_proj.bias", "fc1.bias"], &owner)?;
        packing::place_side_by_side(&self.output_linears().map(|l| &l.weight), &["dense.weight", "fc2.weight"], &owner)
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

    /// The `[D, D + F]` weight of dense|fc2 where the variables lie side by side
    /// ([`Self::pack_for_inference`]).
    pub fn packed_outputs(&self) -> Option<Tensor> {
        packing::side_by_side(&self.output_linears().map(|l| &l.weight))
    }

    /// [`Self::packed_outputs`] where it runs: no gradient recorded and `PWM_PACK_OUTPUT` not `0`.
    fn packed_outputs_for_inference(&self) -> Option<Tensor> {
        output_packing_enabled().then(|| packing::side_by_side_for_inference(&self.output_linears())).flatten()
    }

    /// Which packed GEMMs a forward runs now ([`PackedGemms`]).
    pub fn runs_packed_gemms(&self) -> PackedGemms {
        let inputs = self.packed_inputs_for_inference().is_some();
        PackedGemms {
            qkv: inputs || packing::for_inference(&self.self_attn.input_projections()).is_some(),
            inputs,
            outputs: self.packed_outputs_for_inference().is_some(),
        }
    }

    /// Applies the block to the residual stream `x_BLD`.
    pub fn forward(&self, x_BLD: &Tensor, angles: &RotaryAngles, mask: Option<&Tensor>, prefix: Option<&PrefixIndex>, cache: Option<&mut KvCache>) -> Result<Tensor> {
        let run = || -> Result<Tensor> {
            let h_BLD = self.input_layernorm.forward(x_BLD)?;
            let u = self.update(&h_BLD, angles, mask, prefix, cache)?;
            self.residual_sum(&u.a_BLD, &u.b_BLD, x_BLD)
        };
        run().with_context(|| format!("decoder layer {}", self.index))
    }

    /// [`Self::forward`] given `h_BLD` = this block's LayerNorm of `x_BLD` (the previous block
    /// computed it), returning the new residual stream and `next_norm` of it: with the fused
    /// kernels at inference (unless `PWM_RESIDUAL_NORM=0`), the sum and the norm are one kernel
    /// (`fused_ops::add3_layer_norm`); in training (a gradient recorded) one autograd node with a
    /// one-pass backward (`fused_ops::add3_layer_norm_train`, unless `PWM_TRAIN_RESIDUAL_NORM=0`).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_normed(&self, x_BLD: &Tensor, h_BLD: &Tensor, next_norm: &LayerNorm, angles: &RotaryAngles, mask: Option<&Tensor>, prefix: Option<&PrefixIndex>, cache: Option<&mut KvCache>) -> Result<(Tensor, Tensor)> {
        let run = || -> Result<(Tensor, Tensor)> {
            let Update { a_BLD, b_BLD } = self.update(h_BLD, angles, mask, prefix, cache)?;
            if self.fused && fused_ops::residual_norm_enabled() && fused_ops::add3_layer_norm_supported(&a_BLD, &b_BLD, x_BLD, &next_norm.weight) {
                return fused_ops::add3_layer_norm(&a_BLD, &b_BLD, x_BLD, &next_norm.weight, &next_norm.bias, next_norm.eps());
            }
            if self.fused && fused_ops::train_residual_norm_enabled() && grad_mode_enabled() && fused_ops::add3_layer_norm_train_supported(&a_BLD, &b_BLD, x_BLD, &next_norm.weight) {
                return fused_ops::add3_layer_norm_train(&a_BLD, &b_BLD, x_BLD, &next_norm.weight, &next_norm.bias, next_norm.eps());
            }
            let x_next = self.residual_sum(&a_BLD, &b_BLD, x_BLD)?;
            let h_next = next_norm.forward(&x_next)?;
            Ok((x_next, h_next))
        };
        run().with_context(|| format!("decoder layer {}", self.index))
    }

    /// The block's LayerNorm (what [`Self::forward_normed`] expects as `h`).
    pub fn input_norm(&self) -> &LayerNorm {
        &self.input_layernorm
    }

    /// What the block adds to the residual stream for the normalised input `h_BLD`: the
    /// attention and MLP branches, or, with dense|fc2 packed, one GEMM's sum and dense's bias.
    fn update(&self, h_BLD: &Tensor, angles: &RotaryAngles, mask: Option<&Tensor>, prefix: Option<&PrefixIndex>, cache: Option<&mut KvCache>) -> Result<Update> {
        let (projection, mlp) = match self.packed_inputs_for_inference() {
            Some((w, b)) => {
                // q|k|v|fc1 in one GEMM; attention and the MLP read strided column views.
                let y = row_gemv::linear(h_BLD, &w, Some(&b))?;
                let qkv_width = 3 * h_BLD.size()[2];
                let qkv = y.f_narrow(2, 0, qkv_width)?;
                let a_BLF = y.f_narrow(2, qkv_width, y.size()[2] - qkv_width)?;
                (Projection::Packed(qkv), MlpBranch::Fc1Output(a_BLF))
            }
            None => match self.shared_input_projections(h_BLD)? {
                Some(([q, k, v], mlp)) => (Projection::Separate(q, k, v), mlp),
                None => (self.self_attn.project(h_BLD)?, MlpBranch::Fc1Output(self.mlp.fc1.forward(h_BLD)?)),
            },
        };
        let (w_out, a_BLF) = match (self.packed_outputs_for_inference(), mlp) {
            (Some(w_out), MlpBranch::Fc1Output(a_BLF)) => (w_out, a_BLF),
            (_, mlp) => {
                let a_BLD = self.self_attn.attend(projection, angles, mask, prefix, cache)?;
                let b_BLD = match mlp {
                    MlpBranch::Fc1Output(a_BLF) => self.mlp.from_fc1_output(&a_BLF)?,
                    MlpBranch::Output(y_BLD) => y_BLD,
                };
                return Ok(Update { a_BLD, b_BLD });
            }
        };
        // [heads | GELU(fc1)] side by side, then one GEMM against [dense | fc2]: the sum of the
        // two branches but for dense's bias.
        let (s, f) = (h_BLD.size(), a_BLF.size()[2]);
        let (bsz, len, d) = (s[0], s[1], s[2]);
        let joined = Tensor::f_empty([bsz, len, d + f], (h_BLD.kind(), h_BLD.device()))?;
        // Both write into `joined`: the GELU in the decode step's fused q/k/v kernel where that
        // runs, else on its own.
        let (heads, gelu) = (joined.f_narrow(2, 0, d)?, joined.f_narrow(2, d, f)?);
        let into = HeadsInto { heads: &heads, gelu: decode_gelu_enabled().then_some((&a_BLF, &gelu)) };
        let (_, gelu_done) = self.self_attn.attend_heads(projection, angles, mask, prefix, cache, Some(into))?;
        if !gelu_done {
            let _written = a_BLF.f_gelu_out(&gelu, "tanh")?;
        }
        let a_BLD = row_gemv::linear(&joined, &w_out, Some(&self.mlp.fc2.bias))?;
        Ok(Update { a_BLD, b_BLD: self.self_attn.output_projection().bias.shallow_clone() })
    }

    /// q, k, v and fc1 of `h_BLD` as one autograd node where a gradient is recorded
    /// (`linear_grad::shared_input`: the backward sums their input gradients inside its GEMMs),
    /// with the rest of the MLP inside too unless `PWM_SHARED_INPUT_MLP=0` (GELU in the GEMMs'
    /// epilogues on CUDA); `None` where no gradient is recorded or the switch is off.
    fn shared_input_projections(&self, h_BLD: &Tensor) -> Result<Option<([Tensor; 3], MlpBranch)>> {
        let lins = self.input_linears();
        if !(lins.iter().all(|l| l.weight.requires_grad()) && grad_mode_enabled() && linear_grad::shared_input_enabled()) {
            return Ok(None);
        }
        let fc2 = &self.mlp.fc2;
        let mlp = (linear_grad::shared_input_mlp_enabled() && fc2.weight.requires_grad()).then_some((&fc2.weight, &fc2.bias));
        let [q, k, v, last] = linear_grad::shared_input(h_BLD, lins.map(|l| (&l.weight, &l.bias)), mlp)?;
        Ok(Some(([q, k, v], if mlp.is_some() { MlpBranch::Output(last) } else { MlpBranch::Fc1Output(last) })))
    }

    /// `a + b + x` for an [`Update`]'s summands (`attn + mlp + x`).
    fn residual_sum(&self, a_BLD: &Tensor, b_BLD: &Tensor, x_BLD: &Tensor) -> Result<Tensor> {
        if self.fused && fused_ops::add3_supported(a_BLD, b_BLD, x_BLD) {
            // One kernel, summed in fp32 and rounded once (the same result in fp32).
            return fused_ops::add3(a_BLD, b_BLD, x_BLD);
        }
        // Same summation order as transformers: attn + mlp + residual (a bias `b` broadcasts).
        Ok(a_BLD.f_add(b_BLD)?.f_add(x_BLD)?)
    }
}
