//! Show-o's qk-LayerNorm followed by Phi's partial rotary, for attention's q or k
//! (docs/MODEL.md §1): split heads → LayerNorm over the head dim → rotary on the first R dims.
//!
//! Two implementations of the same maths: [`composed`], libtorch ops one after another (the
//! reference, and what the CPU runs), and the fused CUDA kernel of `runtime::fused_ops` (one
//! read and one write of the activations each way, fp32 statistics; in bf16 it rounds once
//! where the composition rounds after each op). [`apply`] picks the fused one where it exists
//! and is switched on (`model.fused_kernels`).
//!
//! Legend: B batch, L tokens, H heads, Dh head dim, R rotary dims.

use crate::model::layers::LayerNorm;
use crate::model::rotary::{self, RotaryAngles};
use crate::runtime::fused_ops;
use anyhow::Result;
use tch::Tensor;

/// The unfused composition: `x_BLD` `[B, L, H*Dh]` → `[B, H, L, Dh]` (a strided view where R = 0).
pub fn composed(x_BLD: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64, angles: &RotaryAngles, heads: i64, rotary_dim: i64) -> Result<Tensor> {
    let s = x_BLD.size();
    let head_dim = s[2] / heads;
    let x_BHLDh = x_BLD.f_view([s[0], s[1], heads, head_dim])?.f_transpose(1, 2)?;
    let normed = x_BHLDh.f_layer_norm([head_dim], Some(weight), Some(bias), eps, true)?;
    rotary::apply(&normed, angles, rotary_dim)
}

/// qk-LayerNorm + rotary of `x_BLD` with `norm`: fused when `fused` is set and the tensors'
/// device and dtype have the kernel, else [`composed`].
pub fn apply(x_BLD: &Tensor, norm: &LayerNorm, angles: &RotaryAngles, heads: i64, rotary_dim: i64, fused: bool) -> Result<Tensor> {
    let head_dim = x_BLD.size()[2] / heads;
    if fused && fused_ops::qk_norm_rotary_supported(x_BLD, &norm.weight, head_dim) && angles.cos.kind() == x_BLD.kind() {
        return fused_ops::qk_norm_rotary(x_BLD, &norm.weight, &norm.bias, &angles.cos, &angles.sin, norm.eps(), heads, rotary_dim);
    }
    composed(x_BLD, &norm.weight, &norm.bias, norm.eps(), angles, heads, rotary_dim)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn, Device, Kind};

    #[test]
    fn composed_matches_layer_norm_then_rotary_and_apply_falls_back_on_the_cpu() {
        tch::manual_seed(3);
        let (b, l, h, dh, r) = (2, 5, 3, 8, 4);
        let vs = nn::VarStore::new(Device::Cpu);
        let norm = LayerNorm::new(&(vs.root() / "n"), dh, 1e-5).unwrap();
        tch::no_grad(|| {
            let mut w = norm.weight.shallow_clone();
            w.copy_(&Tensor::randn([dh], (Kind::Float, Device::Cpu)));
        });
        let x = Tensor::randn([b, l, h * dh], (Kind::Float, Device::Cpu));
        let pos = Tensor::arange(l, (Kind::Int64, Device::Cpu));
        let a = rotary::angles(&pos, r, 10000.0, Kind::Float).unwrap();
        let got = apply(&x, &norm, &a, h, r, true).unwrap();
        assert_eq!(got.size(), vec![b, h, l, dh]);
        // By hand: per-head statistics, then the rotation; the pass-through dims are the norm.
        let xh = x.view([b, l, h, dh]).transpose(1, 2);
        let mean = xh.mean_dim([-1i64].as_slice(), true, Kind::Float);
        let var = (&xh - &mean).square().mean_dim([-1i64].as_slice(), true, Kind::Float);
        let normed = (&xh - &mean) / (var + 1e-5).sqrt() * &norm.weight + &norm.bias;
        assert!(got.narrow(3, r, dh - r).allclose(&normed.narrow(3, r, dh - r), 1e-5, 1e-5, false));
        assert!(got.allclose(&rotary::apply(&normed, &a, r).unwrap(), 1e-5, 1e-5, false));
    }
}
