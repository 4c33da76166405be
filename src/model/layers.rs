//! The two parameterised primitives of the transformer: a biased linear layer and a LayerNorm.
//!
//! Both hold shallow clones of plain VarStore variables and nothing derived from them (no cached
//! transposes or fused copies): the engine re-points every variable into one flat buffer with
//! `set_data`, which a shallow clone sees because it shares the same TensorImpl.

use crate::runtime::{grad_mode_enabled, linear_grad};
use anyhow::{Context, Result};
use tch::{nn, nn::Init, Tensor};

/// `y = x Wᵀ + b` with `W: [out, in]`, `b: [out]` (HF `nn.Linear` layout and names).
#[derive(Debug)]
pub struct Linear {
    /// Weight `[out, in]`, variable `<path>.weight`.
    pub weight: Tensor,
    /// Bias `[out]`, variable `<path>.bias`.
    pub bias: Tensor,
}

impl Linear {
    /// Creates `<p>.weight` ~ N(0, std) and `<p>.bias` = 0 (the Hugging Face init of Phi).
    pub fn new(p: &nn::Path, in_dim: i64, out_dim: i64, std: f64) -> Result<Self> {
        let weight = p
            .f_var("weight", &[out_dim, in_dim], Init::Randn { mean: 0.0, stdev: std })
            .with_context(|| format!("creating {}", p.path("weight")))?;
        let bias = p.f_zeros("bias", &[out_dim]).with_context(|| format!("creating {}", p.path("bias")))?;
        Ok(Self { weight, bias })
    }

    /// Applies the layer to `x_...I` giving `y_...O`. Where a gradient is recorded, the
    /// backward adds dW into the weight's `.grad` in its own GEMM (`runtime::linear_grad`).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // Cheapest test first: frozen weights and inference never read the switch.
        if self.weight.requires_grad() && grad_mode_enabled() && linear_grad::enabled() {
            return linear_grad::linear(x, &self.weight, Some(&self.bias));
        }
        Ok(x.f_linear(&self.weight, Some(&self.bias))?)
    }
}

/// LayerNorm over the last dimension with affine weight and bias.
///
/// libtorch's LayerNorm kernels accumulate mean and variance in fp32 for bf16/fp16 inputs, so the
/// statistics are fp32 whatever the parameter dtype (as in PyTorch's `nn.LayerNorm`).
#[derive(Debug)]
pub struct LayerNorm {
    /// Scale `[dim]`, variable `<path>.weight` (init 1).
    pub weight: Tensor,
    /// Shift `[dim]`, variable `<path>.bias` (init 0).
    pub bias: Tensor,
    dim: i64,
    eps: f64,
}

impl LayerNorm {
    /// Creates `<p>.weight` = 1 and `<p>.bias` = 0.
    pub fn new(p: &nn::Path, dim: i64, eps: f64) -> Result<Self> {
        let weight = p.f_ones("weight", &[dim]).with_context(|| format!("creating {}", p.path("weight")))?;
        let bias = p.f_zeros("bias", &[dim]).with_context(|| format!("creating {}", p.path("bias")))?;
        Ok(Self { weight, bias, dim, eps })
    }

    /// The epsilon added to the variance.
    pub fn eps(&self) -> f64 {
        self.eps
    }

    /// Normalises the last dimension of `x`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.f_layer_norm([self.dim], Some(&self.weight), Some(&self.bias), self.eps, true)?)
    }
}
